"""Stress scenes for contact: long and harsh runs, each checked at every step.

Usage: python experiments/stress.py [--quick] [--scenes NAME ...] [--steps N] [--out DIR]
                                    [--no-gradients]

Scenes (``SCENES``): a 32x32 cloth dropped into an upside-down pyramid (300 steps), a 64x64
cloth draped on a sphere (300 steps), two cloths stacked on a box, a cloth thrown edge-on into a
wall at 20 m/s and flat onto a box at 50 m/s, a cloth twisted by two handles turning opposite
ways, and the collision thickness swept from 1e-4 to 1e-1 m for a cloth released above a box.
Every step is checked for edges crossing triangles (:func:`diffcloth.collision.intersections`,
cloth-cloth and cloth-obstacle), non-finite values and speed: no vertex may move faster than
twice the largest speed the scene's forces and initial state allow (the initial speed, the
handles' speed and the speed of a free fall from the cloth's highest start point to the lowest
point any vertex reaches). The rigid fallbacks, the zones whose response broke the move bound
and the vertices whose response velocity was bounded are counted.

Then the gradient of the mean final height with respect to the density after 200 to 1000 steps
of a cloth resting on a box, with the material's damping 0 (the preset) and 0.01 s, against the
same gradient with collisions disabled (``gradient_growth``).

Prints a table and writes ``stress.json`` (machine, threads, every figure) under ``--out``
(default ``results/``). ``--quick``: the smaller scenes, 40 steps each, horizons 100 and 200.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from typing import NamedTuple

import torch

import diffcloth as dc
from diffcloth import obstacles
from diffcloth.runinfo import (
    machine_info,
    nonnegative_int,
    positive_float,
    positive_int,
    save_json,
    script_output_dir,
)

F64 = torch.float64


class StressScene(NamedTuple):
    scene: dc.Scene
    steps: int
    handle_targets: object = None  # time -> (K, 3) targets, or None
    handle_speed: float = 0.0  # largest speed of a handle target (m/s)


def _cloth(n, size, origin, velocity=(0.0, 0.0, 0.0), plane="xy", thicken=1):
    mat = dc.Material.preset("gray-interlock", thicken=thicken)
    return dc.Cloth(dc.grid(n, n, size=size, origin=origin, plane=plane), mat,
                    velocity=torch.tensor(velocity, dtype=F64))


def _obstacle(mesh):
    return dc.Obstacle(dc.Mesh(*mesh))


def pyramid_drop(n=32):
    """A 0.6 m cloth, thicken 2, dropped from 0.15 m above the rim of an upside-down pyramid
    (1 m rim, 0.5 m deep, apex at the origin), dt 0.01 s."""
    depth = 0.5
    scene = dc.Scene(cloths=[_cloth(n, 0.6, (-0.3, -0.3, depth + 0.15), thicken=2)],
                     obstacles=[_obstacle(obstacles.inverted_pyramid(1.0, depth))],
                     frame_time=0.01, frame_steps=1)
    return StressScene(scene, 300)


def sphere_drape(n=64):
    """A 1 m cloth dropped from 5 cm above a sphere of radius 0.25 m, dt 0.02 s."""
    scene = dc.Scene(cloths=[_cloth(n, 1.0, (-0.5, -0.5, 0.30))],
                     obstacles=[_obstacle(obstacles.uv_sphere(0.25, rings=16, segments=32))],
                     frame_time=0.02, frame_steps=1)
    return StressScene(scene, 300)


def stacked_on_box(n=16):
    """Two 0.6 m cloths released 5 and 10 cm above a 0.4 m box, dt 0.01 s."""
    scene = dc.Scene(cloths=[_cloth(n, 0.6, (-0.3, -0.3, 0.05)),
                             _cloth(n, 0.6, (-0.28, -0.32, 0.10))],
                     obstacles=[_obstacle(obstacles.box((0.4, 0.4, 0.4), (0.0, 0.0, -0.2)))],
                     frame_time=0.01, frame_steps=1)
    return StressScene(scene, 200)


def thrown_at_wall(n=16):
    """A 0.4 m horizontal cloth thrown edge-on (along its own plane) at 20 m/s into a wall at
    x = 0, dt 0.005 s, air off."""
    scene = dc.Scene(cloths=[_cloth(n, 0.4, (-0.5, -0.2, 0.0), velocity=(20.0, 0.0, 0.0))],
                     obstacles=[_obstacle(obstacles.box((0.1, 1.0, 1.0), (0.05, 0.0, 0.0)))],
                     wind=dc.Wind(density=0.0), frame_time=0.005, frame_steps=1)
    return StressScene(scene, 100)


def thrown_at_box(n=16):
    """A 0.6 m cloth thrown flat at 50 m/s onto a 0.6 m box from 0.3 m above it, dt 0.005 s,
    air off."""
    scene = dc.Scene(cloths=[_cloth(n, 0.6, (-0.3, -0.3, 0.3), velocity=(0.0, 0.0, -50.0))],
                     obstacles=[_obstacle(obstacles.box((0.6, 0.6, 0.6), (0.0, 0.0, -0.3)))],
                     wind=dc.Wind(density=0.0), frame_time=0.005, frame_steps=1)
    return StressScene(scene, 100)


def twisted(n=16, turns_per_second=0.5):
    """A 0.5 m vertical cloth held along its left and right edges, the two edges turning
    opposite ways about the horizontal axis through them (``turns_per_second`` each), dt 0.01
    s: the cloth wrings itself into self-contact."""
    size = 0.5
    cloth = _cloth(n, size, (-size / 2, 0.0, -size / 2), plane="xz")
    x = cloth.mesh.vertices
    left = (x[:, 0] < -size / 2 + 1e-9).nonzero().squeeze(1).tolist()
    right = (x[:, 0] > size / 2 - 1e-9).nonzero().squeeze(1).tolist()
    scene = dc.Scene(cloths=[cloth], handles=[dc.Handle(left), dc.Handle(right)],
                     frame_time=0.01, frame_steps=1)
    rest = torch.cat([x[left], x[right]])
    sign = torch.cat([torch.full((len(left),), 1.0), torch.full((len(right),), -1.0)]).to(F64)
    omega = 2 * math.pi * turns_per_second

    def targets(t):
        a = sign * omega * t  # about the x axis, opposite ways
        y, z = rest[:, 1], rest[:, 2]
        return torch.stack([rest[:, 0], y * torch.cos(a) - z * torch.sin(a),
                            y * torch.sin(a) + z * torch.cos(a)], 1)

    return StressScene(scene, 200, targets, omega * size / 2)


def released_above_box(thickness, n=16):
    """A 0.8 m cloth released at rest 5 cm above a 0.6 m box, collision (projection)
    thickness ``thickness``, dt 0.01 s."""
    scene = dc.Scene(cloths=[_cloth(n, 0.8, (-0.4, -0.4, 0.05))],
                     obstacles=[_obstacle(obstacles.box((0.6, 0.6, 0.6), (0.0, 0.0, -0.3)))],
                     magic=dc.Magic(projection_thickness=thickness),
                     frame_time=0.01, frame_steps=1)
    return StressScene(scene, 100)


SCENES = {
    "pyramid 32x32": pyramid_drop,
    "sphere 64x64": sphere_drape,
    "stacked on box": stacked_on_box,
    "wall 20 m/s": thrown_at_wall,
    "box 50 m/s": thrown_at_box,
    "twist": twisted,
    **{f"thickness {t:g}": (lambda t=t: released_above_box(t)) for t in (1e-4, 1e-3, 1e-2, 1e-1)},
}
QUICK = ["stacked on box", "wall 20 m/s", "box 50 m/s", "twist", "thickness 0.01"]


def run(name: str, steps: int | None = None, check_every: int = 1) -> dict:
    """One stress scene: the counts and the pass/fail of its checks."""
    case = SCENES[name]()
    steps = case.steps if steps is None else steps
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)  # fallbacks are counted instead
        sim = dc.Simulator(case.scene)
        state = sim.reset()
    # a thickness past half the shortest edge: self-collision has no solution (the warning)
    too_thick = any("collision thickness" in str(w.message) for w in caught)
    start_hits = len(sim.intersections(state))
    g = float(case.scene.gravity.norm())
    top = float(state.x[:, 2].max())
    v0 = float(state.v.norm(dim=1).max())
    row = dict(scene=name, vertices=sim.num_vertices, steps=0, checked=0, intersections=0,
               start_intersections=start_hits, max_speed=0.0, speed_limit=0.0, finite=True,
               fallbacks=0, fallback_zones=0, bounded_zones=0, velocity_bounded=0,
               impacts_mean=0.0, impacts_max=0, proximity_mean=0.0, too_thick=too_thick)
    lowest = float(state.x[:, 2].min())
    t0 = time.perf_counter()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in range(steps):
            control = None
            if case.handle_targets is not None:
                control = dc.Control(handle_targets=case.handle_targets(state.time + sim.dt))
            state = sim.step(state, control)
            s = state.status
            row["steps"] += 1
            if not (torch.isfinite(state.x).all() and torch.isfinite(state.v).all()):
                row["finite"] = False
                break
            if (k + 1) % check_every == 0 or k + 1 == steps:
                row["checked"] += 1
                row["intersections"] += len(sim.intersections(state))
            row["max_speed"] = max(row["max_speed"], float(state.v.norm(dim=1).max()))
            lowest = min(lowest, float(state.x[:, 2].min()))
            row["fallbacks"] += int(s.fallback)
            row["fallback_zones"] += s.fallback_zones
            row["bounded_zones"] += s.bounded_zones
            row["velocity_bounded"] += s.velocity_bounded
            row["impacts_mean"] += s.impacts
            row["impacts_max"] = max(row["impacts_max"], s.impacts)
            row["proximity_mean"] += s.proximity
    row["seconds_per_step"] = (time.perf_counter() - t0) / max(row["steps"], 1)
    row["impacts_mean"] /= max(row["steps"], 1)
    row["proximity_mean"] /= max(row["steps"], 1)
    fall = math.sqrt(2 * g * max(top - lowest, 0.0))
    row["speed_limit"] = 2 * (v0 + case.handle_speed + fall) + 1e-9  # rounding at rest
    row["ok"] = (row["finite"] and row["intersections"] == 0 and row["steps"] == steps
                 and (too_thick or row["max_speed"] <= row["speed_limit"]))
    return row


def _resting_on_box(damping: float, collisions: bool, perturbation: float = 0.0,
                    seed: int = 0) -> dc.Simulator:
    mesh = dc.grid(10, 10, size=0.5, origin=(-0.25, -0.25, 0.05))
    velocity = None
    if perturbation:  # seeded noise on every vertex's initial velocity
        gen = torch.Generator().manual_seed(seed)
        velocity = perturbation * torch.randn(mesh.vertices.shape, generator=gen, dtype=F64)
    cloth = dc.Cloth(mesh, dc.Material.preset("gray-interlock", damping=damping),
                     velocity=velocity)
    scene = dc.Scene(cloths=[cloth],
                     obstacles=[_obstacle(obstacles.box((0.4, 0.4, 0.4), (0.0, 0.0, -0.2)))],
                     frame_time=0.01, frame_steps=1, self_collision=False,
                     disable=[] if collisions else ["collisions"])
    return dc.Simulator(scene)


def resting_gradient(steps: int, damping: float, collisions: bool = True,
                     perturbation: float = 0.0, seed: int = 0) -> dict:
    """d(mean final height)/d(density) after ``steps`` steps of a 0.5 m cloth dropped 5 cm onto
    a 0.4 m box and left resting (or falling freely with collisions disabled); with
    ``perturbation`` (m/s), each vertex starts at a seeded normal velocity of that spread."""
    sim = _resting_on_box(damping, collisions, perturbation, seed)
    params = sim.parameters()
    rho = params.density.detach().clone().requires_grad_()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        x = sim.rollout(steps, params=params.replace(density=rho))
    height = x[-1][:, 2].mean()
    (grad,) = torch.autograd.grad(height, rho)
    return dict(steps=steps, damping=damping, collisions=collisions, gradient=float(grad),
                height=float(height.detach()), perturbation=perturbation, seed=seed)


def gradient_growth(horizons, dampings=(0.0, 0.01)) -> list[dict]:
    rows = []
    for damping in dampings:
        for steps in horizons:
            on = resting_gradient(steps, damping)
            off = resting_gradient(steps, damping, collisions=False)
            on["gradient_collisions_off"] = off["gradient"]
            on["ratio"] = abs(on["gradient"]) / max(abs(off["gradient"]), 1e-300)
            rows.append(on)
    return rows


def perturbed_gradients(horizons, seeds, perturbation: float,
                        dampings=(0.0, 0.01)) -> list[dict]:
    """The resting contact's gradients (collisions on) from perturbed starts, one per seed."""
    return [resting_gradient(steps, damping, perturbation=perturbation, seed=seed)
            for seed in seeds for damping in dampings for steps in horizons]


def print_table(rows, grads):
    head = (f"{'scene':<16} {'steps':>5} {'inters.':>7} {'max v':>8} {'limit':>7} "
            f"{'fallb.':>6} {'bound.':>6} {'v-bnd':>6} {'impacts':>9} {'prox':>6} "
            f"{'s/step':>7}  ok")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['scene']:<16} {r['steps']:>5} {r['intersections']:>7} {r['max_speed']:>8.2f} "
              f"{r['speed_limit']:>7.2f} {r['fallbacks']:>6} {r['bounded_zones']:>6} "
              f"{r['velocity_bounded']:>6} {r['impacts_mean']:>5.0f}/{r['impacts_max']:<4}"
              f"{r['proximity_mean']:>6.0f} {r['seconds_per_step']:>7.3f}  "
              f"{'yes' if r['ok'] else 'NO'}")
    if grads:
        print()
        print(f"{'damping s':>9} {'steps':>6} {'dh/drho':>12} {'collisions off':>15} {'ratio':>9}")
        for g in grads:
            print(f"{g['damping']:>9g} {g['steps']:>6} {g['gradient']:>12.4g} "
                  f"{g['gradient_collisions_off']:>15.4g} {g['ratio']:>9.3g}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small scenes, 40 steps each")
    ap.add_argument("--scenes", nargs="*", choices=list(SCENES), default=None,
                    help="the scenes (default: all; none with an empty list)")
    ap.add_argument("--steps", type=positive_int, default=None, help="steps per scene")
    ap.add_argument("--no-gradients", action="store_true", help="skip the gradient study")
    ap.add_argument("--perturb", type=nonnegative_int, default=0, metavar="N",
                    help="the gradient study also from N perturbed starts (seeds 1..N)")
    ap.add_argument("--perturb-size", type=positive_float, default=1e-12, metavar="M/S",
                    help="the spread of each vertex's initial velocity in a perturbed start")
    ap.add_argument("--out", default="results", help="folder for stress.json")
    args = ap.parse_args(argv)
    out = script_output_dir(args.out)
    names = args.scenes if args.scenes is not None else (QUICK if args.quick else list(SCENES))
    steps = args.steps or (40 if args.quick else None)
    rows = []
    for name in names:
        rows.append(run(name, steps))
        print(f"  {name}: done in {rows[-1]['seconds_per_step'] * rows[-1]['steps']:.1f} s",
              flush=True)
    grads, perturbed = [], []
    horizons = (100, 200) if args.quick else (200, 300, 400, 1000)
    if not args.no_gradients:
        grads = gradient_growth(horizons)
        perturbed = perturbed_gradients(horizons, range(1, args.perturb + 1), args.perturb_size)
    print_table(rows, grads)
    save_json(out / "stress.json", dict(machine=machine_info(), threads=torch.get_num_threads(),
                                        scenes=rows, gradient_growth=grads,
                                        gradient_growth_perturbed=perturbed))
    print(f"wrote {out / 'stress.json'}")
    return rows, grads


if __name__ == "__main__":
    main()
