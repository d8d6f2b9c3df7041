"""Contact benchmark: proximity constraints (repulsion + friction in the implicit solve) against
the impact-zone response alone, on cloth draped over a sphere, dropped on a box and dropped into
a basket, with and without self-collision, next to the free step of the same cloth.

Cases (all run in one process and reported together):

* ``sphere``: a 1 m cloth of NxN cells 5 cm above a sphere of radius 0.25 m (16 rings, 32
  segments) at the origin (cloth at z = 0.30), dt 0.02 s, gray-interlock;
* ``box``: the same cloth 5 cm above the top of a 0.6 m cube (top at z = 0.25);
* ``basket``: a 0.7 m cloth of 8x8 cells dropped from z = 0.75 into an open box of
  0.98 x 0.98 x 1.4 m centred at the origin (bottom at z = -0.7, rim at 0.7), the size of the
  motion-control task's basket; the air slows it to about 1.35 m/s, it reaches the bottom at
  about step 58 and lies there: these cases (and their free reference) run ``--basket-frames``
  steps (100);
* each with self-collision on (``self``) and off (``noself``), with the proximity constraints on
  (``prox``, the default) and off (``imp``: every contact through continuous collision detection
  and the impact-zone QPs, the behaviour before proximity);
* ``free``: the same cloth hanging by two corner handles, no obstacle, no self-collision (no
  collision handling at all): the reference of the ``x free`` ratios;
* friction: the 32x32 sphere drape (self, prox) with obstacle_friction 0.3 (default) and 0;
* threads: forward only (no autograd tape), with each ``--threads`` count: the 64x64 sphere
  drape (self, prox), and the ``--imp-grid`` (32) sphere drape with impacts only (self, imp),
  where the impact zones' QPs dominate; that one also once without the previous step's contacts
  as the QPs' warm start (``nohint``: each state's ``contacts`` dropped), with the first thread
  count. Every other case runs its forward with the tape, the initial velocity requiring grad,
  as a differentiable rollout does.

Per case: forward ms per step over the run (and over steps 5-34 of the drapes, 0-based, where
the cloth is settling on the obstacle), backward ms per step (one loss, the squared final
positions, backward through the whole rollout, or its last ``--backward-steps`` steps), impacts
per step (mean, max), proximity pairs per step, the profile from StepStatus (proximity pairs,
implicit solve, detection and response ms), the impact zones' QP work per step (QPs,
active-set iterations, working-set changes, QPs first solved from a guessed start and those
solved again, constraints hinted by the previous step's contacts, zones kept from the round
before), fallback steps, edge-triangle intersections (collision.intersections through
Simulator.intersections: the kinds the scene handles) at the start, every 10 steps and at the end,
the largest speed, and the ratios to the free step. A case whose forward passes
``--case-seconds`` of wall time stops there (``capped`` in the table and the JSON).

    python benchmarks/bench_contact.py [--quick] [--frames 50] [--grids 16 32 64]
                                       [--threads 1 2] [--imp-grid 32] [--out results]
                                       [--no-backward]
                                       [--backward-steps K] [--cases sphere box ...]
                                       [--basket-frames 100] [--case-seconds 240]

``--quick``: 16x16 only (the basket stays 8x8 and 100 steps, the friction pair at 16x16), 10
frames, no thread sweep (about 10 s). Writes ``bench_contact.json`` (``bench_contact_quick.json``
with ``--quick``) in the results folder (default ``results/``).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import resource
import statistics
import time
import warnings
from pathlib import Path

import torch

import diffcloth as dc
from diffcloth import obstacles
from diffcloth.mesh import grid_corners
from diffcloth.runinfo import machine_info, positive_int, save_json, script_output_dir

RESULTS = Path(__file__).resolve().parents[1] / "results"
# The environment that sets how OpenMP's and OpenBLAS's threads wait (recorded with the results).
THREAD_VARIABLES = ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                    "OPENBLAS_THREAD_TIMEOUT")
KINDS = ("free", "sphere", "box", "basket", "friction", "threads")
DRAPE_WINDOW = (5, 35)  # 0-based steps [5, 35): the cloth meets the obstacle at about step 5
CHECK_EVERY = 10  # intersection check every 10 steps
SPEED_FLAG = 5.0  # m/s: flagged (the drops reach about 2.4 m/s, falling cloth 2 m/s)
BASKET_N, BASKET_SIZE, BASKET_Z = 8, 0.7, 0.75


def material():
    return dc.Material.preset("gray-interlock")


def cloth(n: int, size: float, z: float) -> dc.Cloth:
    return dc.Cloth(dc.grid(n, n, size=size, origin=(-size / 2, -size / 2, z)), material())


def obstacle_scene(kind: str, n: int, self_collision: bool, proximity: bool,
                   obstacle_friction: float = 0.3) -> dc.Scene:
    if kind == "sphere":
        mesh, c = obstacles.uv_sphere(radius=0.25, rings=16, segments=32), cloth(n, 1.0, 0.30)
    elif kind == "box":
        mesh = obstacles.box((0.6, 0.6, 0.6), center=(0.0, 0.0, -0.05))  # top at z = 0.25
        c = cloth(n, 1.0, 0.30)
    elif kind == "basket":
        mesh = obstacles.open_box((0.98, 0.98, 1.4), center=(0.0, 0.0, 0.0))
        c = cloth(n, BASKET_SIZE, BASKET_Z)
    else:
        raise ValueError(kind)
    return dc.Scene(cloths=[c], obstacles=[dc.Obstacle(dc.Mesh(*mesh))], frame_time=0.02,
                    frame_steps=1, self_collision=self_collision, proximity=proximity,
                    obstacle_friction=obstacle_friction)


def free_scene(n: int, size: float, z: float) -> dc.Scene:
    corners = grid_corners(n, n)
    return dc.Scene(cloths=[cloth(n, size, z)],
                    handles=[dc.Handle([corners["bottom_left"], corners["bottom_right"]])],
                    frame_time=0.02, frame_steps=1, self_collision=False, proximity=False)


def plan(args) -> list[dict]:
    """The cases to run, in order: name, scene, grid and what the case is compared with."""
    cases = []
    want = set(args.cases)
    free_keys = set()

    def add(name, kind, scene, n, free, **extra):
        cases.append({"name": name, "kind": kind, "scene": scene, "n": n, "free": free,
                      **extra})

    def add_free(n, size, z, **extra):
        key = f"free_{n}" + ("" if size == 1.0 else f"_{size:g}m")
        if key not in free_keys:
            free_keys.add(key)
            add(key, "free", free_scene(n, size, z), n, None, **extra)
        return key

    variants = [(s, p) for s in (True, False) for p in (True, False)]
    for kind in ("sphere", "box"):
        if kind not in want:
            continue
        for n in args.grids:
            free = add_free(n, 1.0, 0.30)
            for s, p in variants:
                name = f"{kind}_{n}_{'self' if s else 'noself'}_{'prox' if p else 'imp'}"
                add(name, kind, obstacle_scene(kind, n, s, p), n, free, self_collision=s,
                    proximity=p)
    if "basket" in want:
        # the falling cloth is slowed by the air to about 1.35 m/s: it reaches the bottom
        # after about 58 steps, so the basket cases (and their reference) run longer
        frames = args.basket_frames
        free = add_free(BASKET_N, BASKET_SIZE, BASKET_Z, frames=frames)
        for s, p in variants:
            name = f"basket_{BASKET_N}_{'self' if s else 'noself'}_{'prox' if p else 'imp'}"
            add(name, "basket", obstacle_scene("basket", BASKET_N, s, p), BASKET_N, free,
                self_collision=s, proximity=p, frames=frames)
    if "friction" in want:
        n = 32 if 32 in args.grids else min(args.grids)
        free = add_free(n, 1.0, 0.30)
        for mu in (0.3, 0.0):
            add(f"sphere_{n}_self_prox_mu{mu:g}", "friction",
                obstacle_scene("sphere", n, True, True, obstacle_friction=mu), n, free,
                self_collision=True, proximity=True, obstacle_friction=mu)
    if "free" not in want:  # the references are still run (the ratios need them) but say so
        for c in cases:
            if c["kind"] == "free":
                c["reference_only"] = True
    return cases


def _intersections(sim: dc.Simulator, state: dc.State) -> int:
    return len(sim.intersections(state))


def run_case(case: dict, frames: int, backward: bool, backward_steps: int | None,
             case_seconds: float, threads: int) -> dict:
    """Roll the case out, timing each step; then the backward of one loss on the final
    positions. ``case["hint"]`` False: each state's contacts (the next step's QP warm start)
    are dropped."""
    hint = case.get("hint", True)
    torch.set_num_threads(threads)
    frames = case.get("frames", frames)
    if backward_steps is not None and backward_steps >= frames:
        backward_steps = None
    scene = case["scene"]
    sim = dc.Simulator(scene)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        state = sim.reset()
        tracked = backward and (backward_steps is None or backward_steps >= frames)
        if tracked:
            state = dc.State(x=state.x, v=state.v.clone().requires_grad_(),
                             obstacle_x=state.obstacle_x)
        leaf = state.v if tracked else None
        tracked_from = 0
        checks = {0: _intersections(sim, state)}
        fwd, stats, speeds = [], [], []
        gc.collect()
        base_factor = dc.ops.factor_memory()["bytes"]
        t_case = time.perf_counter()
        capped = False
        for k in range(frames):
            if backward and not tracked and k == frames - backward_steps:
                state = dc.State(x=state.x.detach(), v=state.v.detach().requires_grad_(),
                                 time=state.time, step=state.step,
                                 obstacle_x=state.obstacle_x)
                leaf, tracked, tracked_from = state.v, True, k
            if not hint:
                state = dataclasses.replace(state, contacts=None)
            with torch.set_grad_enabled(tracked):
                t0 = time.perf_counter()
                state = sim.step(state)
                fwd.append(time.perf_counter() - t0)
            st = state.status
            stats.append(st)
            speeds.append(float(state.v.detach().norm(dim=1).max()))
            if (k + 1) % CHECK_EVERY == 0:
                checks[k + 1] = _intersections(sim, state)
            if time.perf_counter() - t_case > case_seconds and k + 1 < frames:
                capped = True
                break
        steps = len(fwd)
        if steps not in checks:
            checks[steps] = _intersections(sim, state)
        factor_bytes = dc.ops.factor_memory()["bytes"] - base_factor
        bwd_s = grad_finite = None
        grad_steps = 0
        if backward and leaf is not None:
            grad_steps = steps - tracked_from
            loss = state.x.square().sum()
            t0 = time.perf_counter()
            loss.backward()
            bwd_s = (time.perf_counter() - t0) / grad_steps
            grad_finite = bool(torch.isfinite(leaf.grad).all())
            del loss
    x = state.x.detach()
    del state, leaf
    gc.collect()
    lo, hi = DRAPE_WINDOW
    window = fwd[lo:hi] if case["kind"] in ("sphere", "box", "friction", "threads") else []
    impacts = [st.impacts for st in stats]
    prox = [st.proximity for st in stats]
    row = {
        "case": case["name"], "kind": case["kind"], "mesh": f"{case['n']}x{case['n']}",
        "vertices": sim.num_vertices, "threads": threads,
        "self_collision": bool(scene.self_collision), "proximity": bool(sim.proximity_enabled),
        "obstacle_friction": float(scene.obstacle_friction), "steps": steps,
        "frames_asked": frames, "capped": capped,
        "forward_ms": 1e3 * statistics.mean(fwd),
        "forward_median_ms": 1e3 * statistics.median(fwd), "forward_max_ms": 1e3 * max(fwd),
        "forward_window_ms": 1e3 * statistics.mean(window) if window else None,
        "forward_window_median_ms": 1e3 * statistics.median(window) if window else None,
        "window_steps": [lo, min(hi, steps)] if window else None,
        "backward_ms": None if bwd_s is None else 1e3 * bwd_s,
        "backward_steps": grad_steps, "grad_finite": grad_finite,
        "impacts_mean": statistics.mean(impacts), "impacts_max": max(impacts),
        "proximity_mean": statistics.mean(prox), "proximity_max": max(prox),
        "iterations_max": max(st.iterations for st in stats),
        "detection_ms": 1e3 * statistics.mean(st.detection_seconds for st in stats),
        "response_ms": 1e3 * statistics.mean(st.response_seconds for st in stats),
        "proximity_ms": 1e3 * statistics.mean(st.proximity_seconds for st in stats),
        "solve_ms": 1e3 * statistics.mean(st.solve_seconds for st in stats),
        "hint": hint,
        # the QPs' work (StepStatus.qp_work) per step (mean), the guessed starts in all
        "qp_work": {name: (sum if name in ("guessed", "retried") else statistics.mean)(
            getattr(st.qp_work, name) for st in stats) for name in dc.collision.QPWork._fields},
        "fallback_steps": sum(int(st.fallback) for st in stats),
        "fallback_zones": sum(st.fallback_zones for st in stats),
        "unconverged_steps": sum(int(not st.converged) for st in stats),
        "intersections_end": checks[steps],
        "intersections_every_10": {str(k): v for k, v in sorted(checks.items())},
        "max_speed": max(speeds), "final_speed_max": speeds[-1],
        "final_z": [float(x[:, 2].min()), float(x[:, 2].max())],
        "final_radius_mean": float(x[:, :2].norm(dim=1).mean()),  # horizontal spread
        "factor_mb_kept": factor_bytes / 2**20,
        "load_average": list(os.getloadavg()),  # at the end of the case
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "warnings": sorted({f"{w.category.__name__}: {w.message}"[:160] for w in caught}),
        "warning_count": len(caught),
        "per_step": {"forward_ms": [1e3 * t for t in fwd], "impacts": impacts,
                     "proximity": prox, "max_speed": speeds,
                     "qp_iterations": [st.qp_work.iterations for st in stats]},
        "_x": x,
    }
    return row


def fmt(value, spec, width):
    return f"{'-':>{width}}" if value is None else f"{value:{width}{spec}}"


HEADER = (f"{'case':<26} {'verts':>5} {'steps':>5} {'fwd ms':>8} {'f5-35':>8} {'bwd ms':>8} "
          f"{'imp avg':>7} {'imp max':>7} {'prox':>6} {'det ms':>7} {'resp ms':>7} {'qp it':>6} "
          f"{'fb':>3} {'isect':>5} {'vmax':>6} {'xfree f':>7} {'xfree b':>7} {'load':>4}")


def line(r: dict) -> str:
    name = r["case"] + (" CAP" if r["capped"] else "")
    return (f"{name:<26} {r['vertices']:>5} {r['steps']:>5} {r['forward_ms']:8.2f} "
            f"{fmt(r['forward_window_ms'], '.2f', 8)} {fmt(r['backward_ms'], '.2f', 8)} "
            f"{r['impacts_mean']:7.0f} {r['impacts_max']:7d} {r['proximity_mean']:6.0f} "
            f"{r['detection_ms']:7.2f} {r['response_ms']:7.2f} "
            f"{r['qp_work']['iterations']:6.0f} {r['fallback_steps']:>3} "
            f"{r['intersections_end']:>5} {r['max_speed']:6.2f} "
            f"{fmt(r.get('forward_x_free'), '.2f', 7)} {fmt(r.get('backward_x_free'), '.2f', 7)} "
            f"{r['load_average'][0]:4.1f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="16x16 only, 10 frames, no thread sweep (well under a minute)")
    ap.add_argument("--frames", type=positive_int, default=None, help="steps per case (50)")
    ap.add_argument("--grids", type=positive_int, nargs="+", default=None,
                    help="cells per side of the 1 m cloth (16 32 64)")
    ap.add_argument("--threads", type=positive_int, nargs="+", default=[1, 2],
                    help="torch threads: the first for every case, all for the 64x64 sweep")
    ap.add_argument("--imp-grid", type=positive_int, default=32,
                    help="cells per side of the impacts-only drape of the thread sweep (32)")
    ap.add_argument("--cases", nargs="+", choices=KINDS, default=list(KINDS),
                    help="which groups to run (the free references always run)")
    ap.add_argument("--no-backward", action="store_true", help="forward only")
    ap.add_argument("--backward-steps", type=positive_int, default=None,
                    help="differentiate only the last K steps (default: the whole rollout)")
    ap.add_argument("--basket-frames", type=positive_int, default=100,
                    help="steps of the basket cases and their free reference (100: the cloth "
                    "reaches the bottom at about step 58)")
    ap.add_argument("--case-seconds", type=float, default=240.0,
                    help="stop a case's forward after this wall time (reported as capped)")
    ap.add_argument("--out", type=Path, default=None, help="results folder (default results/)")
    args = ap.parse_args(argv)
    if args.quick:
        args.grids = args.grids or [16]
        args.frames = args.frames or 10
        args.cases = [c for c in args.cases if c != "threads"]
    args.grids = args.grids or [16, 32, 64]
    args.frames = args.frames or 50
    out = script_output_dir(args.out or RESULTS)
    backward = not args.no_backward
    horizon = ("none" if not backward else "whole rollout" if args.backward_steps is None
               else f"last {args.backward_steps} steps")
    print(f"{args.frames} frames per case ({args.basket_frames} for the basket), dt 0.02 s, "
          f"{args.threads[0]} torch thread(s), "
          f"backward: {horizon}, load average {[round(v, 2) for v in os.getloadavg()]}")

    rows = []
    print(HEADER, flush=True)
    for case in plan(args):
        r = run_case(case, args.frames, backward, args.backward_steps, args.case_seconds,
                     args.threads[0])
        r["free_case"] = case["free"]
        if case.get("reference_only"):
            r["reference_only"] = True
        ref = next((x for x in rows if x["case"] == case["free"]), None)
        if ref is not None:
            r["forward_x_free"] = r["forward_ms"] / ref["forward_ms"]
            if r["backward_ms"] is not None and ref["backward_ms"]:
                r["backward_x_free"] = r["backward_ms"] / ref["backward_ms"]
        rows.append(r)
        print(line(r), flush=True)

    sweep = []
    if "threads" in args.cases and 64 in args.grids and not args.quick:
        m = args.imp_grid
        groups = [(64, True, True), (m, False, True), (m, False, False)]
        for n, prox, hint in groups:
            counts = args.threads if hint else args.threads[:1]
            for th in counts:
                name = (f"sphere_{n}_self_{'prox' if prox else 'imp'}"
                        f"{'' if hint else '_nohint'}_t{th}")
                case = {"name": name, "kind": "threads", "n": n, "hint": hint,
                        "scene": obstacle_scene("sphere", n, True, prox), "free": None}
                sweep.append(run_case(case, args.frames, False, None, args.case_seconds, th))
        print(f"\nthread sweep, forward only (no tape), {args.frames} steps (profile per "
              "step: proximity pairs, implicit solve, detection, response, ms):")
        for r in sweep:
            w = r["qp_work"]
            print(f"  {r['case']:<30} {r['forward_ms']:9.2f} ms/step, steps 5-34 "
                  f"{fmt(r['forward_window_ms'], '.2f', 0)}; {r['proximity_ms']:.1f} / "
                  f"{r['solve_ms']:.1f} / {r['detection_ms']:.1f} / {r['response_ms']:.1f}; "
                  f"QP iterations {w['iterations']:.0f}, changes {w['changes']:.0f}, guessed "
                  f"{w['guessed']} (again {w['retried']}), from the round before's factor "
                  f"{w['reused']:.0f}; load after it "
                  f"{[round(v, 2) for v in r['load_average']]}")
        by = {r["case"]: r for r in sweep}
        for n, prox, _ in groups[:2]:
            base = f"sphere_{n}_self_{'prox' if prox else 'imp'}"
            runs = [by[f"{base}_t{th}"] for th in args.threads]
            for r in runs[1:]:
                if runs[0]["forward_window_ms"] and r["forward_window_ms"]:
                    speedup = runs[0]["forward_window_ms"] / r["forward_window_ms"]
                    median = (runs[0]["forward_window_median_ms"]
                              / r["forward_window_median_ms"])
                    print(f"  {base}: {r['threads']} threads {speedup:.2f}x as fast as "
                          f"{runs[0]['threads']} over steps 5-34 (mean step), {median:.2f}x "
                          "(median step)")
        torch.set_num_threads(args.threads[0])

    # proximity on vs off, per scene
    print("\nproximity on vs impacts only (fwd ms, bwd ms, impacts/step, isect at end):")
    by_name = {r["case"]: r for r in rows}
    for r in rows:
        if r["kind"] in ("sphere", "box", "basket") and r["proximity"]:
            o = by_name.get(r["case"].replace("_prox", "_imp"))
            if o is None:
                continue
            sp = o["forward_ms"] / r["forward_ms"]
            print(f"  {r['case'].replace('_prox', ''):<22} fwd {r['forward_ms']:8.2f} vs "
                  f"{o['forward_ms']:8.2f} ({sp:5.2f}x)  bwd {fmt(r['backward_ms'], '.2f', 8)} vs "
                  f"{fmt(o['backward_ms'], '.2f', 8)}  impacts {r['impacts_mean']:6.0f} vs "
                  f"{o['impacts_mean']:6.0f}  isect {r['intersections_end']} vs "
                  f"{o['intersections_end']}" + ("  (impacts-only capped)" if o["capped"] else ""))
    fr = [r for r in rows if r["kind"] == "friction"]
    if len(fr) == 2:
        a, b = fr
        print(f"\nfriction cost ({a['mesh']} sphere, self, prox): obstacle_friction 0.3 "
              f"{a['forward_ms']:.2f} ms fwd / {fmt(a['backward_ms'], '.2f', 0)} ms bwd, 0: "
              f"{b['forward_ms']:.2f} / {fmt(b['backward_ms'], '.2f', 0)} "
              f"(fwd ratio {a['forward_ms'] / b['forward_ms']:.2f}); final positions differ by "
              f"up to {float((a['_x'] - b['_x']).norm(dim=1).max()) * 1e3:.2f} mm, mean "
              f"horizontal radius {a['final_radius_mean']:.4f} vs {b['final_radius_mean']:.4f} m")
    bad = [r for r in rows + sweep if r["fallback_steps"] or r["intersections_end"] > 0
           or r["capped"] or r["grad_finite"] is False or r["warning_count"]
           or r["max_speed"] > SPEED_FLAG]
    if bad:
        print("\nto look at:")
        for r in bad:
            notes = []
            if r["capped"]:
                notes.append(f"capped at {r['steps']} of {r['frames_asked']} steps")
            if r["fallback_steps"]:
                notes.append(f"{r['fallback_steps']} fallback step(s)")
            if r["intersections_end"] > 0:
                notes.append(f"intersections {r['intersections_every_10']}")
            if r["max_speed"] > SPEED_FLAG:
                k = max(range(r["steps"]), key=r["per_step"]["max_speed"].__getitem__)
                notes.append(f"a vertex at {r['max_speed']:.1f} m/s after step {k}")
            if r["grad_finite"] is False:
                notes.append("non-finite gradient")
            if r["warning_count"]:
                notes.append(f"{r['warning_count']} warning(s): {r['warnings'][:2]}")
            print(f"  {r['case']}: " + "; ".join(notes))

    for r in rows + sweep:
        r.pop("_x", None)
    info = machine_info()
    name = "bench_contact_quick.json" if args.quick else "bench_contact.json"
    path = save_json(out / name, {
        "machine": info, "torch_threads": args.threads[0], "frames": args.frames,
        "thread_environment": {k: os.environ.get(k) for k in THREAD_VARIABLES},
        "basket_frames": args.basket_frames, "dt": 0.02, "grids": args.grids,
        "backward": horizon, "quick": args.quick,
        "case_seconds": args.case_seconds, "drape_window": list(DRAPE_WINDOW),
        "rows": rows, "thread_sweep": sweep})
    print(f"wrote {path}")
    return {"rows": rows, "thread_sweep": sweep, "path": str(path)}


if __name__ == "__main__":
    main()
