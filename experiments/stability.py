"""Stability map: where the step stays finite, bounded and intersection-free, and where not.

Usage: python experiments/stability.py [--quick] [--sweeps stiffness dt_wind throw crumple]
                                       [--wind integrated|explicit] [--out DIR] [--no-plot]

Sweeps (1 thread; every cell a fresh simulator):

* ``stiffness``: the stretching and the bending stiffness multiplied by 1 to 1e4 (gray-interlock),
  a free 0.5 m cloth of 16x16 cells, no gravity, no air, no handles (unforced), started at rest
  stretched by 10% along x and bent (a 2 cm bump), dt 0.02 s, 100 steps;
* ``dt_wind``: dt from 1e-3 to 0.1 s against the wind from 0 to 100 m/s, the hanging cloth of the
  material estimation (16x16, held by two corners), 1 s;
* ``throw``: a 0.4 m cloth of 16x16 cells thrown flat into a wall at 1 to 50 m/s, dt 1e-3 to
  1e-2 s, no gravity, no air (unforced), 0.2 s;
* ``crumple``: a 64x64 cloth thrown down into the upside-down pyramid (self-contact), 500 steps
  at dt 0.02 s.

Per cell: finite or not (and the error or warning that named the cause, if any); the kinetic
plus elastic energy (:meth:`Simulator.energy`) against its start (unforced cells: at most 1.5x)
or, in forced cells, its growth (the largest over the last fifth of the run against the largest
before: at most 1.5x); the divergence guard; penetrations (:meth:`Simulator.intersections`,
every step in the throw, every 10 in the crumple); collision fallbacks; ms per step; and
whether the gradient of a loss on the last state with respect to the density is finite
(backward through the whole run, the crumple's last 10 steps).

``--wind explicit`` runs every cell with ArcSim's explicit wind force
(``ModelOptions(wind="explicit")``, the paper's) instead of the default integrated one: the map
before and after that change.

Writes ``stability.json`` and ``stability.png`` (a heat map per sweep) under ``--out`` (default
``results/``) and prints each sweep's grid and the failing cells with their reasons.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
import warnings

import torch

import diffcloth as dc
from diffcloth import obstacles
from diffcloth.builtin_scenes import pyramid_scene, wind_scene
from diffcloth.runinfo import machine_info, save_study, script_output_dir

F64 = torch.float64
FULL = dict(stiffness=(1.0, 10.0, 100.0, 1e3, 1e4), stiff_n=16, stiff_steps=100,
            dts=(1e-3, 3e-3, 1e-2, 3e-2, 0.1), winds=(0.0, 5.0, 20.0, 50.0, 100.0), wind_n=16,
            wind_time=1.0, speeds=(1.0, 5.0, 10.0, 20.0, 50.0), throw_dts=(1e-3, 5e-3, 1e-2),
            throw_n=16, throw_time=0.2, crumple_n=64, crumple_steps=500)
QUICK = dict(stiffness=(1.0, 1e4), stiff_n=8, stiff_steps=30, dts=(1e-2, 0.1), winds=(0.0, 100.0),
             wind_n=8, wind_time=0.3, speeds=(1.0, 50.0), throw_dts=(5e-3,), throw_n=8,
             throw_time=0.06, crumple_n=16, crumple_steps=60)
SWEEPS = ("stiffness", "dt_wind", "throw", "crumple")
ENERGY_LIMIT = 1.5


def _mechanical(e: dict) -> float:
    return e["kinetic"] + e["elastic"]


WIND_FORCE = ["integrated"]  # ModelOptions.wind of every cell (main's --wind)


def run_cell(scene: dc.Scene, steps: int, *, unforced: bool, grad_steps: int | None = None,
             check_every: int = 0, loss_axis: int = 2) -> dict:
    """Simulate ``steps`` steps with the density requiring grad over the last ``grad_steps``
    (all by default); returns the cell's record."""
    scene = scene.replace(model=dataclasses.replace(scene.model, wind=WIND_FORCE[0]))
    row = dict(steps=0, finite=True, error=None, warnings=[], diverging=False, fallbacks=0,
               intersections=0, checks=0, energy_start=0.0, energy_max=0.0, energy_ratio=0.0,
               grad_finite=None, ms_per_step=0.0)
    grad_steps = steps if grad_steps is None else grad_steps
    energies = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            sim = dc.Simulator(scene)
            params = sim.parameters()
            rho = params.density.detach().clone().requires_grad_()
            taped = params.replace(density=rho)
            state = sim.reset()
            energies.append(_mechanical(sim.energy(state)))
            seconds = 0.0
            for k in range(steps):
                tape = k >= steps - grad_steps
                t0 = time.perf_counter()
                with torch.set_grad_enabled(tape):
                    state = sim.step(state, params=taped if tape else params)
                seconds += time.perf_counter() - t0
                row["steps"] += 1
                s = state.status
                row["diverging"] |= bool(s.diverging)
                row["fallbacks"] += int(s.fallback)
                if not (torch.isfinite(state.x).all() and torch.isfinite(state.v).all()):
                    row["finite"] = False
                    break
                energies.append(_mechanical(sim.energy(state)))
                if check_every and ((k + 1) % check_every == 0 or k + 1 == steps):
                    row["checks"] += 1
                    row["intersections"] = max(row["intersections"],
                                               len(sim.intersections(state)))
            row["ms_per_step"] = 1e3 * seconds / max(row["steps"], 1)
            if row["finite"]:
                loss = state.x[:, loss_axis].mean()
                (g,) = torch.autograd.grad(loss, rho, allow_unused=True)
                row["grad_finite"] = bool(g is not None and torch.isfinite(g).all())
        except (RuntimeError, ValueError) as exc:  # a clear error naming the cause
            row["finite"] = False
            row["error"] = str(exc).splitlines()[0][:300]
    row["warnings"] = sorted({str(w.message).splitlines()[0][:200] for w in caught
                              if issubclass(w.category, RuntimeWarning)})
    if energies:
        e0, tail = energies[0], max(1, len(energies) // 5)
        row["energy_start"], row["energy_max"] = e0, max(energies)
        if unforced:
            row["energy_ratio"] = max(energies) / e0 if e0 > 0 else math.inf
        else:
            before = max(energies[:-tail]) if len(energies) > tail else energies[0]
            row["energy_ratio"] = max(energies[-tail:]) / before if before > 0 else 1.0
    row["energy_bounded"] = row["finite"] and row["energy_ratio"] <= ENERGY_LIMIT
    row["unforced"] = unforced
    row["ok"] = bool(row["finite"] and row["energy_bounded"] and row["intersections"] == 0
                     and row["grad_finite"] is not False and not row["diverging"])
    row["named"] = bool(row["error"] or row["warnings"])  # the cause was named to the user
    return row


def reasons(row: dict) -> list[str]:
    out = []
    if row["error"]:
        out.append(f"error: {row['error']}")
    elif not row["finite"]:
        out.append(f"non-finite after {row['steps']} steps")
    if row["finite"] and not row["energy_bounded"]:
        kind = "above its start" if row["unforced"] else "growing"
        out.append(f"energy {kind}: {row['energy_ratio']:.3g}x")
    if row["intersections"]:
        out.append(f"{row['intersections']} intersections")
    if row["diverging"]:
        out.append("divergence guard")
    if row["grad_finite"] is False:
        out.append("gradient not finite")
    out += [f"warning: {w}" for w in row["warnings"]]
    return out


# --- the sweeps -------------------------------------------------------------------------------
def stiffness_scene(stretch: float, bend: float, n: int) -> dc.Scene:
    mesh = dc.grid(n, n, size=0.5, origin=(-0.25, -0.25, 0.0))
    x = mesh.vertices
    u = (x[:, 0] + 0.25) / 0.5
    w = (x[:, 1] + 0.25) / 0.5
    bumped = torch.stack([x[:, 0] * 1.1, x[:, 1],
                          0.02 * torch.sin(math.pi * u) * torch.sin(math.pi * w)], 1)
    material = dc.Material.preset("gray-interlock", stretching_mult=stretch, bending_mult=bend)
    return dc.Scene(cloths=[dc.Cloth(mesh.with_vertices(bumped), material)],
                    gravity=torch.zeros(3, dtype=F64), wind=dc.Wind(density=0.0),
                    frame_time=0.02, frame_steps=1, disable=["collisions"],
                    self_collision=False)


def wind_cell_scene(dt: float, speed: float, n: int, duration: float) -> dc.Scene:
    return wind_scene(resolution=n, wind_speed=speed, frames=int(round(duration / dt)),
                      frame_time=dt, frame_steps=1)


def throw_scene(speed: float, dt: float, n: int) -> dc.Scene:
    """A 0.4 m cloth in the xz plane, 5 cm in front of a wall (a box face at y = 0), moving
    along +y at ``speed``."""
    cloth = dc.Cloth(dc.grid(n, n, size=0.4, plane="xz", origin=(-0.2, -0.05, -0.2)),
                     dc.Material.preset("gray-interlock"),
                     velocity=torch.tensor([0.0, speed, 0.0], dtype=F64))
    wall = dc.Obstacle(dc.Mesh(*obstacles.box((1.0, 0.1, 1.0), (0.0, 0.05, 0.0))))
    return dc.Scene(cloths=[cloth], obstacles=[wall], gravity=torch.zeros(3, dtype=F64),
                    wind=dc.Wind(density=0.0), frame_time=dt, frame_steps=1)


def sweep_stiffness(cfg) -> dict:
    cells = []
    for s in cfg["stiffness"]:
        for b in cfg["stiffness"]:
            row = run_cell(stiffness_scene(s, b, cfg["stiff_n"]), cfg["stiff_steps"],
                           unforced=True)
            cells.append(dict(row, stretching_mult=s, bending_mult=b))
            _progress("stiffness", f"stretch x{s:g}, bend x{b:g}", cells[-1])
    return dict(name="stiffness", rows=("stretching_mult", list(cfg["stiffness"])),
                cols=("bending_mult", list(cfg["stiffness"])), cells=cells)


def sweep_dt_wind(cfg) -> dict:
    cells = []
    for dt in cfg["dts"]:
        for w in cfg["winds"]:
            steps = int(round(cfg["wind_time"] / dt))
            row = run_cell(wind_cell_scene(dt, w, cfg["wind_n"], cfg["wind_time"]), steps,
                           unforced=False, loss_axis=1)
            cells.append(dict(row, dt=dt, wind=w))
            _progress("dt_wind", f"dt {dt:g}, wind {w:g} m/s", cells[-1])
    return dict(name="dt_wind", rows=("dt", list(cfg["dts"])), cols=("wind", list(cfg["winds"])),
                cells=cells)


def sweep_throw(cfg) -> dict:
    cells = []
    for dt in cfg["throw_dts"]:
        for v in cfg["speeds"]:
            steps = int(round(cfg["throw_time"] / dt))
            row = run_cell(throw_scene(v, dt, cfg["throw_n"]), steps, unforced=True,
                           check_every=1, loss_axis=1)
            cells.append(dict(row, dt=dt, speed=v))
            _progress("throw", f"dt {dt:g}, {v:g} m/s", cells[-1])
    return dict(name="throw", rows=("dt", list(cfg["throw_dts"])),
                cols=("speed", list(cfg["speeds"])), cells=cells)


def sweep_crumple(cfg) -> dict:
    n, steps = cfg["crumple_n"], cfg["crumple_steps"]
    row = run_cell(pyramid_scene(n), steps, unforced=False, grad_steps=10, check_every=10)
    cell = dict(row, n=n)
    _progress("crumple", f"{n}x{n}, {steps} steps", cell)
    return dict(name="crumple", rows=("n", [n]), cols=("steps", [steps]),
                cells=[dict(cell, steps_run=cell["steps"])])


def _progress(sweep, label, row):
    status = "ok" if row["ok"] else "FAILS: " + "; ".join(reasons(row))
    print(f"  {sweep:<9} {label:<26} energy {row['energy_ratio']:9.3g}x  "
          f"{row['ms_per_step']:8.2f} ms/step  {status}", flush=True)


# --- output -----------------------------------------------------------------------------------
def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    sweeps = [s for s in result["sweeps"] if len(s["cells"]) > 1]
    fig, axes = plt.subplots(1, max(len(sweeps), 1), figsize=(5.5 * max(len(sweeps), 1), 4.8),
                             squeeze=False)
    cmap = ListedColormap(["#4caf50", "#ffb300", "#e53935"])  # ok / named / failed silently
    for ax, sw in zip(axes[0], sweeps, strict=False):
        (rname, rvals), (cname, cvals) = sw["rows"], sw["cols"]
        grid = torch.zeros(len(rvals), len(cvals))
        for c in sw["cells"]:
            i, j = rvals.index(c[rname]), cvals.index(c[cname])
            grid[i, j] = 0 if c["ok"] else (1 if c["named"] else 2)
            text = "NaN" if not c["finite"] else f"{c['energy_ratio']:.2g}x"
            if c["intersections"]:
                text += f"\n{c['intersections']} isect"
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
        ax.imshow(grid.numpy(), cmap=cmap, vmin=0, vmax=2, origin="lower")
        ax.set_xticks(range(len(cvals)), [f"{v:g}" for v in cvals])
        ax.set_yticks(range(len(rvals)), [f"{v:g}" for v in rvals])
        ax.set(xlabel=cname, ylabel=rname,
               title=f"{sw['name']} (green ok, amber named, red silent)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small cloths, two values per axis")
    ap.add_argument("--sweeps", nargs="+", choices=SWEEPS, default=list(SWEEPS))
    ap.add_argument("--wind", choices=("integrated", "explicit"), default="integrated",
                    help="the wind force of every cell (ModelOptions.wind)")
    ap.add_argument("--out", default="results", help="folder for the JSON and the PNG")
    ap.add_argument("--no-plot", action="store_true", help="skip the picture")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    WIND_FORCE[0] = args.wind
    cfg = QUICK if args.quick else FULL
    out = script_output_dir(args.out)
    t0 = time.perf_counter()
    runners = dict(stiffness=sweep_stiffness, dt_wind=sweep_dt_wind, throw=sweep_throw,
                   crumple=sweep_crumple)
    sweeps = [runners[name](cfg) for name in args.sweeps]
    failing = [dict(sweep=sw["name"], **{k: c[k] for k in (sw["rows"][0], sw["cols"][0])
                                         if k in c}, reasons=reasons(c), named=c["named"])
               for sw in sweeps for c in sw["cells"] if not c["ok"]]
    result = dict(machine=machine_info(), threads=torch.get_num_threads(), quick=args.quick,
                  wind_force=args.wind, settings=cfg, sweeps=sweeps, failing=failing,
                  cells=sum(len(sw["cells"]) for sw in sweeps),
                  silent_failures=sum(not f["named"] for f in failing),
                  seconds=time.perf_counter() - t0)
    print(f"\n{result['cells']} cells, {len(failing)} failing "
          f"({result['silent_failures']} without an error or warning naming the cause):")
    for f in failing:
        where = ", ".join(f"{k} {v:g}" for k, v in f.items()
                          if k not in ("sweep", "reasons", "named"))
        print(f"  {f['sweep']} [{where}]: " + "; ".join(f["reasons"]))
    save_study(out, "stability", result, None if args.no_plot else plot)
    return result


if __name__ == "__main__":
    main()
