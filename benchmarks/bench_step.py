"""Benchmark of the implicit step: hanging cloth in wind at several resolutions and threads.

For each resolution and torch thread count: forward time per step, backward time per step,
the parts of the forward (assembly, CHOLMOD factorization alone, one solve) and the memory the
kept factorizations hold per step for the backward. Prints a table, writes
``results/bench_step.json``. The paper's own code, measured on a 2-core machine like this one
with 1 thread on its 289-vertex (16x16) wind scene: 0.45-0.65 s forward, about 1.5 s backward.

With ``--collisions``, collision scenes instead: the pyramid (cloth falling into an
upside-down square pyramid, self-contact), a cloth dropped on a box, and the hanging cloth with
self-collision on and nothing colliding; per step the physics, detection, response and
backward times separately (detection and response from the collision status).

``--solvers direct reuse`` (the default both, in the same run) measures each with
``ModelOptions(linear_solver=...)``: the conjugate gradients' iterations per solve and the
factorizations per step, forward and backward, beside the times. With ``--drape``, the sphere
drape of benchmarks/bench_contact.py instead (cloth of NxN cells falling onto a sphere,
self-collision and proximity on, the implicit contact): per solver, ms per step forward (with
the tape) and backward over steps 11-20, the median of ``--repeats`` rounds run by turns.

With ``--newton``, the converged step against the linearized one on the same hanging cloth:
``Simulator(newton_iterations=N, newton_tol=tol)`` for each ``--newton-tols`` (default 1e-8)
and ``--newton-iterations`` N (default 100), steps 11-50 forward without the tape, mean and
median ms per step, the iterations and the largest residual left
(``results/bench_step_newton.json``).

    python benchmarks/bench_step.py [--sizes 16 32 64] [--threads 1 2] [--steps 20]
                                    [--solvers direct reuse]
    python benchmarks/bench_step.py --drape [--sizes 32 64] [--steps 10] [--repeats 3]
    python benchmarks/bench_step.py --collisions [--sizes 16 32] [--steps 20]
    python benchmarks/bench_step.py --newton [--sizes 16 32] [--newton-tols 1e-4 1e-8]
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import statistics
import time
from pathlib import Path

import torch

import diffcloth as dc
from diffcloth.builtin_scenes import pyramid_scene
from diffcloth.mesh import grid_corners
from diffcloth.runinfo import machine_info, save_json

RESULTS = Path(__file__).resolve().parents[1] / "results"

PAPER_FORWARD_S = (0.45, 0.65)
PAPER_BACKWARD_S = 1.5


def wind_scene(n: int) -> dc.Scene:
    mesh = dc.grid(n, n, size=1.0, plane="xz")
    c = grid_corners(n, n)
    return dc.Scene(
        cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock"))],
        handles=[dc.Handle(nodes=[c["top_left"], c["top_right"]])],
        wind=dc.Wind(velocity=[0.0, 5.0, 0.0]),
        frame_time=0.04, frame_steps=2, disable=["collisions"],
    )


def with_solver(scene: dc.Scene, solver: str) -> dc.Scene:
    if solver == "direct":  # the default (and the only solve of builds before the setting)
        return scene
    return dataclasses.replace(scene, model=dataclasses.replace(scene.model,
                                                                linear_solver=solver))


def counts_since(before: dict, backward: bool, steps: int) -> dict:
    """Per step: factorizations, preconditioned solves and their iterations since ``before``
    (nothing with a build that does not count them: ``before`` None)."""
    if before is None:
        return {}
    now = dc.ops.solver_totals(backward)
    d = {k: now[k] - before[k] for k in now}
    side = "backward" if backward else "forward"
    return {f"{side}_factorizations_per_step": d["factorizations"] / steps,
            f"{side}_cg_per_solve": d["cg_iterations"] / max(d["pcg_solves"], 1),
            # the implicit contact's Newton directions count their iterations, not solves
            f"{side}_cg_per_step": d["cg_iterations"] / steps,
            f"{side}_fallbacks": d["fallbacks"]}


def solver_totals():
    """The solver counts forward and backward, or None from a build without them (the drape
    runs on earlier builds too: benchmarks/bench_builds.py --drape)."""
    if not hasattr(dc.ops, "solver_totals"):
        return None, None
    return dc.ops.solver_totals(False), dc.ops.solver_totals(True)


def measure(n: int, threads: int, steps: int, repeats: int, solver: str = "direct") -> dict:
    torch.set_num_threads(threads)
    scene = with_solver(wind_scene(n), solver)
    material = scene.cloths[0].material
    sim = dc.Simulator(scene)
    state = sim.reset()
    with torch.no_grad():  # move away from the flat start so the timing sees a deformed cloth
        for _ in range(10):
            state = sim.step(state)
    start = dc.State(x=state.x.detach(), v=state.v.detach(), time=state.time)
    # The parts of the forward are timed in every repeat, next to the rollout they are compared
    # with, so that a change of machine speed between the two (shared hosts) cancels out.
    part_runs = []

    fwd, bwd, held, counts = [], [], [], {}
    for _ in range(repeats):
        part_runs.append(sim.profile_step(start, repeats=steps))
        material.density.requires_grad_(True)
        material.stretching.requires_grad_(True)
        material.bending.requires_grad_(True)
        gc.collect()
        base = dc.ops.factor_memory()["bytes"]
        totals = solver_totals()
        t0 = time.perf_counter()
        traj = sim.rollout(steps, state=start)
        t1 = time.perf_counter()
        held.append((dc.ops.factor_memory()["bytes"] - base) / steps)
        loss = traj.square().sum()
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        counts = {**counts_since(totals[0], False, steps), **counts_since(totals[1], True, steps)}
        fwd.append((t1 - t0) / steps)
        bwd.append((t3 - t2) / steps)
        for p in (material.density, material.stretching, material.bending):
            p.grad = None
            p.requires_grad_(False)
        del traj, loss
    row = {
        "mesh": f"{n}x{n}",
        "vertices": sim.num_vertices,
        "threads": threads,
        "solver": solver,
        "forward_s": statistics.median(fwd),
        "backward_s": statistics.median(bwd),
        "assembly_s": statistics.median(p["assembly"] for p in part_runs),
        "factorization_s": statistics.median(p["factorization"] for p in part_runs),
        "solve_s": statistics.median(p["solve"] for p in part_runs),
        "factor_bytes_per_step": statistics.median(held),
        **counts,
    }
    row["forward_over_factorization"] = row["forward_s"] / row["factorization_s"]
    row["backward_over_forward"] = row["backward_s"] / row["forward_s"]
    if n == 16:
        row["speedup_vs_paper_forward"] = [p / row["forward_s"] for p in PAPER_FORWARD_S]
        row["speedup_vs_paper_backward"] = PAPER_BACKWARD_S / row["backward_s"]
        paper_total = (sum(PAPER_FORWARD_S) / 2 + PAPER_BACKWARD_S)
        row["speedup_vs_paper_step"] = paper_total / (row["forward_s"] + row["backward_s"])
    return row


def collision_scenes(n: int) -> dict:
    box = dc.Scene(
        cloths=[dc.Cloth(dc.grid(n, n, size=0.8, origin=(-0.4, -0.4, 0.05)),
                         dc.Material.preset("gray-interlock"),
                         velocity=torch.tensor([0.0, 0.0, -1.0]))],
        obstacles=[dc.Obstacle(dc.Mesh(*dc.obstacles.box((0.4, 0.4, 0.4), center=(0, 0, -0.2))))],
        frame_time=0.01, frame_steps=1)
    hanging = wind_scene(n)
    hanging.disable = []
    hanging.self_collision = True
    return {"pyramid": pyramid_scene(n), "cloth_on_box": box, "hanging_self_collision": hanging}


def measure_collisions(name: str, scene: dc.Scene, n: int, steps: int) -> dict:
    import warnings

    from diffcloth import collision

    sim = dc.Simulator(scene)
    s0 = sim.reset()
    v0 = s0.v.clone().requires_grad_()
    state = dc.State(x=s0.x, v=v0, obstacle_x=s0.obstacle_x)
    fwd = []
    with warnings.catch_warnings(), collision.record_status() as log:
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(steps):
            t0 = time.perf_counter()
            state = sim.step(state)
            fwd.append(time.perf_counter() - t0)
    loss = state.x.square().sum() + state.v.square().sum()
    collision.reset_collision_stats()
    t0 = time.perf_counter()
    with collision.recording_stats():  # the per-QP backward times
        loss.backward()
    bwd = time.perf_counter() - t0
    qp_bwd = float(collision.collision_stats()[:, 3].sum())
    det = sum(st.detection_seconds for st in log) / steps
    resp = sum(st.response_seconds for st in log) / steps
    forward = sum(fwd) / steps
    return {"scene": name, "mesh": f"{n}x{n}", "steps": steps, "forward_s": forward,
            "detection_s": det, "response_s": resp,
            "physics_and_rest_s": forward - det - resp,
            "backward_s": bwd / steps, "qp_backward_s": qp_bwd / steps,
            "impacts_per_step": sum(st.impacts for st in log) / steps,
            "fallback_steps": sum(int(st.fallback) for st in log),
            "detection_fraction": det / forward}


def main_collisions(args):
    rows = []
    print(f"{'scene':>24} {'mesh':>6} {'fwd ms':>8} {'detect':>8} {'respond':>8} {'rest':>8} "
          f"{'bwd ms':>8} {'QP bwd':>8} {'impacts':>8} {'det/fwd':>7}")
    torch.set_num_threads(args.threads[0])
    for n in args.sizes:
        for name, scene in collision_scenes(n).items():
            r = measure_collisions(name, scene, n, args.steps)
            rows.append(r)
            print(f"{name:>24} {r['mesh']:>6} {1e3 * r['forward_s']:8.2f} "
                  f"{1e3 * r['detection_s']:8.2f} {1e3 * r['response_s']:8.2f} "
                  f"{1e3 * r['physics_and_rest_s']:8.2f} {1e3 * r['backward_s']:8.2f} "
                  f"{1e3 * r['qp_backward_s']:8.2f} {r['impacts_per_step']:8.0f} "
                  f"{r['detection_fraction']:7.2f}", flush=True)
    _save(args, "bench_step_collisions.json", {"steps": args.steps, "rows": rows})


def drape_scene(n: int) -> dc.Scene:
    """bench_contact.py's sphere drape: a 1 m cloth 5 cm above a sphere of radius 0.25 m."""
    sphere = dc.obstacles.uv_sphere(radius=0.25, rings=16, segments=32)
    cloth = dc.Cloth(dc.grid(n, n, size=1.0, origin=(-0.5, -0.5, 0.30)),
                     dc.Material.preset("gray-interlock"))
    return dc.Scene(cloths=[cloth], obstacles=[dc.Obstacle(dc.Mesh(*sphere))], frame_time=0.02,
                    frame_steps=1, self_collision=True, proximity=True)


def measure_drape(n: int, solver: str, steps: int, skip: int = 10) -> dict:
    """ms per step of the sphere drape, forward with the tape and backward, after ``skip``
    untaped steps (the cloth on the sphere by then)."""
    import warnings

    sim = dc.Simulator(with_solver(drape_scene(n), solver))
    state = sim.reset()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(skip):
            state = sim.step(state)
        start_v = state.v.clone().requires_grad_()
        state = dataclasses.replace(state, v=start_v)
    totals = solver_totals()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t0 = time.perf_counter()
        for _ in range(steps):
            state = sim.step(state)
        t1 = time.perf_counter()
        loss = state.x.square().sum()
        loss.backward()
        t2 = time.perf_counter()
    return {"mesh": f"{n}x{n}", "solver": solver, "steps": f"{skip + 1}-{skip + steps}",
            "forward_s": (t1 - t0) / steps, "backward_s": (t2 - t1) / steps,
            "x_sum": float(state.x.detach().sum()), "grad_sum": float(start_v.grad.sum()),
            **counts_since(totals[0], False, steps), **counts_since(totals[1], True, steps)}


def main_drape(args):
    """Each size: the solvers' rollouts by turns, ``--repeats`` rounds; the median times of
    each solver's rounds (the counts are the same in every round)."""
    torch.set_num_threads(args.threads[0])
    rows = []
    for n in args.sizes:
        rounds = {solver: [] for solver in args.solvers}
        for _ in range(args.repeats):
            for solver in args.solvers:
                rounds[solver].append(measure_drape(n, solver, args.steps))
        for solver, runs in rounds.items():
            r = dict(runs[0])
            for key in ("forward_s", "backward_s"):
                r[key + "_rounds"] = [x[key] for x in runs]
                r[key] = statistics.median(r[key + "_rounds"])
            rows.append(r)
            nan = float("nan")
            print(f"drape {r['mesh']} {solver:>6}: forward {1e3 * r['forward_s']:.1f} ms, "
                  f"backward {1e3 * r['backward_s']:.1f} ms; factorizations per step "
                  f"{r.get('forward_factorizations_per_step', nan):.2f} / "
                  f"{r.get('backward_factorizations_per_step', nan):.2f}, CG iterations per "
                  f"step {r.get('forward_cg_per_step', nan):.1f} / "
                  f"{r.get('backward_cg_per_step', nan):.1f}", flush=True)
    _ratios(rows)
    _save(args, "bench_step_drape.json", {"threads": args.threads[0], "rows": rows})


def _ratios(rows: list[dict]) -> None:
    """Prints and records each reuse row's times over its direct row's (same run)."""
    direct = {(r["mesh"], r.get("threads")): r for r in rows if r["solver"] == "direct"}
    for r in rows:
        d = direct.get((r["mesh"], r.get("threads")))
        if r["solver"] != "direct" and d:
            r["forward_x_direct"] = r["forward_s"] / d["forward_s"]
            r["backward_x_direct"] = r["backward_s"] / d["backward_s"]
            print(f"{r['mesh']} {r['solver']} / direct: forward {r['forward_x_direct']:.2f}x, "
                  f"backward {r['backward_x_direct']:.2f}x")


NEWTON_ITERATIONS, NEWTON_TOL = 100, 1e-8  # the defaults of --newton


def _save(args, name: str, payload: dict) -> None:
    """``payload`` with the machine's facts, as ``name`` in the results folder."""
    path = save_json((args.out or RESULTS) / name, {"machine": machine_info(), **payload})
    print(f"wrote {path}")


def measure_newton(n: int, options: dict, steps: int = 50, skip: int = 10) -> dict:
    """ms per step of the hanging cloth with ``options`` (forward, no tape) over steps
    ``skip``..``steps``; the Newton iterations and residuals of those steps."""
    sim = dc.Simulator(wind_scene(n), **options)
    state = sim.reset()
    times, iterations, residuals = [], [], []
    with torch.no_grad():
        for k in range(steps):
            t0 = time.perf_counter()
            state = sim.step(state)
            if k >= skip:
                times.append(time.perf_counter() - t0)
                iterations.append(state.status.newton_iterations)
                residuals.append(state.status.newton_residual)
    return {"mesh": f"{n}x{n}", "setting": "converged" if options else "linearized", **options,
            "mean_ms": 1e3 * statistics.mean(times), "median_ms": 1e3 * statistics.median(times),
            "iterations_mean": statistics.mean(iterations), "iterations_max": max(iterations),
            "largest_residual": max(residuals), "steps": f"{skip + 1}-{steps}"}


def main_newton(args):
    torch.set_num_threads(args.threads[0])
    rows = []
    for n in args.sizes:
        base = measure_newton(n, {})
        rows.append(base)
        print(f"{n}x{n}: linearized {base['mean_ms']:.1f} ms (median {base['median_ms']:.1f})",
              flush=True)
        for tol in args.newton_tols:
            r = measure_newton(n, {"newton_iterations": args.newton_iterations,
                                   "newton_tol": tol})
            r["x_linearized"] = r["mean_ms"] / base["mean_ms"]
            rows.append(r)
            print(f"{n}x{n}: converged to {tol:g} {r['mean_ms']:.1f} ms (median "
                  f"{r['median_ms']:.1f}; {r['x_linearized']:.1f}x), iterations "
                  f"{r['iterations_mean']:.1f} (at most {r['iterations_max']}), largest "
                  f"residual left {r['largest_residual']:.2g}", flush=True)
    _save(args, "bench_step_newton.json",
          {"threads": args.threads[0], "newton_iterations": args.newton_iterations,
           "newton_tols": args.newton_tols, "rows": rows})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=20, help="steps per timed rollout")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None, help="results folder (default results/)")
    ap.add_argument("--collisions", action="store_true", help="the collision scenes instead")
    ap.add_argument("--newton", action="store_true",
                    help="the converged (Newton) step against the linearized one")
    ap.add_argument("--newton-tols", type=float, nargs="+", default=[NEWTON_TOL],
                    help="with --newton: the tolerances of the converged steps")
    ap.add_argument("--newton-iterations", type=int, default=NEWTON_ITERATIONS,
                    help="with --newton: the most iterations of a converged step")
    ap.add_argument("--solvers", nargs="+", default=["direct", "reuse"],
                    choices=["direct", "reuse"], help="ModelOptions.linear_solver values")
    ap.add_argument("--drape", action="store_true", help="the sphere drape instead")
    args = ap.parse_args(argv)
    if args.collisions:
        return main_collisions(args)
    if args.drape:
        return main_drape(args)
    if args.newton:
        return main_newton(args)

    rows = []
    header = (f"{'mesh':>6} {'thr':>3} {'solver':>6} {'fwd ms':>8} {'bwd ms':>8} {'asm ms':>7} "
              f"{'fact ms':>8} {'solve ms':>8} {'fwd/fact':>8} {'bwd/fwd':>7} {'MB/step':>8} "
              f"{'fact/step':>9} {'CG/solve':>8}")
    print(header)
    for n in args.sizes:
        for th in args.threads:
            for solver in args.solvers:
                r = measure(n, th, args.steps, args.repeats, solver)
                rows.append(r)
                print(f"{r['mesh']:>6} {th:>3} {solver:>6} {1e3 * r['forward_s']:8.2f} "
                      f"{1e3 * r['backward_s']:8.2f} "
                      f"{1e3 * r['assembly_s']:7.2f} {1e3 * r['factorization_s']:8.2f} "
                      f"{1e3 * r['solve_s']:8.3f} {r['forward_over_factorization']:8.2f} "
                      f"{r['backward_over_forward']:7.2f} "
                      f"{r['factor_bytes_per_step'] / 2**20:8.2f} "
                      f"{r['forward_factorizations_per_step']:9.2f} "
                      f"{r['forward_cg_per_solve']:8.1f}", flush=True)
    _ratios(rows)
    for r in rows:
        if "speedup_vs_paper_step" in r:
            lo, hi = r["speedup_vs_paper_forward"]
            print(f"16x16, {r['threads']} thread(s): forward {lo:.0f}-{hi:.0f}x, backward "
                  f"{r['speedup_vs_paper_backward']:.0f}x, whole step "
                  f"{r['speedup_vs_paper_step']:.0f}x faster than the paper's code")
    _save(args, "bench_step.json", {"steps": args.steps, "repeats": args.repeats, "rows": rows})


if __name__ == "__main__":
    main()
