"""Benchmark of a rollout's memory with and without gradient checkpointing.

The hanging cloth in wind of ``bench_step.py``: a rollout of ``--steps`` steps with the
density, stretching and bending tables requiring grad, then the backward of the summed squared
positions, either with the whole graph kept (each step's Cholesky factor with it) or with
``Simulator.rollout(checkpoint_every=k)``. Each configuration runs in a fresh Python process,
which reports its peak resident set (``resource.getrusage(RUSAGE_SELF).ru_maxrss`` at the
end) less the one after its set-up (scene, simulator, 10 steps without the tape), the forward
and backward seconds (wall clock, and the process's CPU time, which other processes on the
machine disturb less), the factors' memory held after the forward
(:func:`diffcloth.ops.factor_memory`) and the density's gradient. A mesh's configurations run
back to back (on a shared machine, compare times within a mesh); the table gives each
checkpointed run's memory and time against the mesh's run without checkpointing. Writes
``results/bench_memory.json`` (``--quick``: ``bench_memory_quick.json``).

    python benchmarks/bench_memory.py [--sizes 32 64] [--steps 100] [--every 0 10]
        [--refactor] [--large 128] [--large-every 10] [--threads 1] [--repeats 1] [--quick]

``--every``: the ``checkpoint_every`` values run at every size (0: the whole graph);
``--refactor``: also ``Simulator(keep_factors=False)`` (no factor kept, each refactored in the
backward), without checkpointing and with each ``--every``; ``--large``: sizes run with
``--large-every`` only (no run without checkpointing); ``--repeats``: rounds of each mesh's
configurations, the ratios taken against the round's own run without checkpointing, their
medians in ``summary``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results"
SRC = Path(__file__).resolve().parents[1]


def child(n: int, steps: int, every: int, threads: int, keep: int = 1) -> dict:
    """One configuration, in this process: ``n`` x ``n`` cells, ``steps`` steps,
    ``checkpoint_every=every`` (0: None), ``threads`` torch threads,
    ``Simulator(keep_factors=bool(keep))``; the figures of :func:`run` (kB of ``ru_maxrss``
    turned into MiB)."""
    import torch

    import diffcloth as dc

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_step import wind_scene

    torch.set_num_threads(threads)
    scene = wind_scene(n)
    sim = dc.Simulator(scene, keep_factors=bool(keep))
    state = sim.reset()
    with torch.no_grad():  # a deformed cloth, as in bench_step.py
        for _ in range(10):
            state = sim.step(state)
    start = dc.State(x=state.x.detach(), v=state.v.detach(), time=state.time)
    material = scene.cloths[0].material
    for t in (material.density, material.stretching, material.bending):
        t.requires_grad_(True)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0, c0 = time.perf_counter(), time.process_time()
    traj = sim.rollout(steps, state=start, checkpoint_every=every or None)
    t1, c1 = time.perf_counter(), time.process_time()
    held = dc.ops.factor_memory()
    loss = traj.square().sum()
    loss.backward()
    t2, c2 = time.perf_counter(), time.process_time()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"mesh": f"{n}x{n}", "vertices": sim.num_vertices, "steps": steps,
            "checkpoint_every": every or None, "keep_factors": bool(keep), "threads": threads,
            "peak_rss_mib": (peak - base) / 1024, "baseline_rss_mib": base / 1024,
            "forward_s": t1 - t0, "backward_s": t2 - t1, "total_s": t2 - t0,
            "forward_cpu_s": c1 - c0, "backward_cpu_s": c2 - c1, "total_cpu_s": c2 - c0,
            "factors_after_forward": held["factors"],
            "factor_mib_after_forward": held["bytes"] / 2**20,
            "grad_density": float(material.density.grad)}


def run(n: int, steps: int, every: int, threads: int, keep: int = 1) -> dict:
    """:func:`child` in a fresh Python process (its own peak memory)."""
    import diffcloth

    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(n), str(steps),
           str(every), str(threads), str(keep)]
    # the child imports the package this process imported
    paths = [str(Path(diffcloth.__file__).resolve().parents[1]), os.environ.get("PYTHONPATH")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in paths if p)}
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=SRC, env=env)
    if out.returncode:
        raise RuntimeError(f"the run of {n}x{n}, checkpoint_every={every}, keep_factors={keep} "
                           f"failed:\n"
                           f"{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _label(r: dict) -> str:
    k = r["checkpoint_every"]
    return ("-" if k is None else str(k)) + ("" if r["keep_factors"] else " refactor")


def _ratio(value, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:{width}.{digits}f}"


def _median(values):
    values = sorted(values)
    m = len(values) // 2
    return values[m] if len(values) % 2 else 0.5 * (values[m - 1] + values[m])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="*", default=[32, 64])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--every", type=int, nargs="+", default=[0, 10],
                    help="checkpoint_every values at every size (0: the whole graph)")
    ap.add_argument("--refactor", action="store_true",
                    help="also Simulator(keep_factors=False), without checkpointing and with "
                         "each --every, at every size")
    ap.add_argument("--large", type=int, nargs="*", default=[128],
                    help="sizes run with --large-every only")
    ap.add_argument("--large-every", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=1,
                    help="rounds of a mesh's configurations, back to back")
    ap.add_argument("--quick", action="store_true",
                    help="8x8 (k = 0, 3) and 12x12 (k = 3), 10 steps")
    ap.add_argument("--out", type=Path, default=None, help="results folder (default results/)")
    ap.add_argument("--child", type=int, nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(*args.child)))
        return None
    if args.quick:
        args.sizes, args.steps, args.every, args.large, args.large_every = [8], 10, [0, 3], [12], 3
    if (any(k < 0 for k in args.every) or min(args.large_every, args.steps, args.repeats,
                                               args.threads) < 1):
        ap.error("--every must be >= 0; --large-every, --steps, --repeats and --threads >= 1")

    from diffcloth.runinfo import machine_info, output_dir, save_json

    out = output_dir(args.out or RESULTS)
    refactor = sorted({0, *args.every}) if args.refactor else []
    meshes = [(n, [(k, 1) for k in args.every] + [(k, 0) for k in refactor])
              for n in args.sizes]
    meshes += [(n, [(args.large_every, 1)]) for n in args.large]
    print(f"{'mesh':>8} {'k':>12} {'peak MiB':>9} {'fwd s':>8} {'bwd s':>8} {'total s':>8} "
          f"{'cpu s':>8} {'factors':>8} {'x memory':>9} {'x time':>7} {'x cpu':>6}", flush=True)
    rows = []
    for n, configs in meshes:
        for repeat in range(args.repeats):
            plain = None
            for k, keep in configs:
                r = run(n, args.steps, k, args.threads, keep)
                r["repeat"] = repeat
                if r["checkpoint_every"] is None and r["keep_factors"]:
                    plain = r
                elif plain is not None:  # against the run just before, on the same machine
                    # (None where the run without checkpointing raised no peak: tiny meshes)
                    r["memory_over_plain"] = (r["peak_rss_mib"] / plain["peak_rss_mib"]
                                              if plain["peak_rss_mib"] > 0 else None)
                    r["time_over_plain"] = r["total_s"] / plain["total_s"]
                    r["cpu_time_over_plain"] = r["total_cpu_s"] / plain["total_cpu_s"]
                    r["grad_density_relative_difference"] = (
                        abs(r["grad_density"] - plain["grad_density"])
                        / abs(plain["grad_density"]))
                rows.append(r)
                ratio = (f"{_ratio(r['memory_over_plain'], 9, 3)} "
                         f"{_ratio(r['time_over_plain'], 7, 2)} "
                         f"{_ratio(r['cpu_time_over_plain'], 6, 2)}"
                         if "memory_over_plain" in r else "")
                print(f"{r['mesh']:>8} {_label(r):>12} {r['peak_rss_mib']:9.1f} "
                      f"{r['forward_s']:8.2f} {r['backward_s']:8.2f} {r['total_s']:8.2f} "
                      f"{r['total_cpu_s']:8.2f} {r['factors_after_forward']:8d} {ratio}",
                      flush=True)
    summary = []
    for n, configs in meshes:
        for k, keep in configs:
            runs = [r for r in rows if r["mesh"] == f"{n}x{n}" and r["keep_factors"] == bool(keep)
                    and r["checkpoint_every"] == (k or None)]
            entry = {"mesh": f"{n}x{n}", "checkpoint_every": k or None,
                     "keep_factors": bool(keep), "runs": len(runs),
                     "peak_rss_mib": _median([r["peak_rss_mib"] for r in runs]),
                     "total_s": _median([r["total_s"] for r in runs]),
                     "total_cpu_s": _median([r["total_cpu_s"] for r in runs])}
            for key in ("memory_over_plain", "time_over_plain", "cpu_time_over_plain"):
                if all(r.get(key) is not None for r in runs):
                    entry[key] = _median([r[key] for r in runs])
            summary.append(entry)
    if args.repeats > 1:
        print("medians over the repeats:")
        for e in summary:
            ratio = "".join(f", x{e[key]:.{d}f} {what}" for key, d, what in (
                ("memory_over_plain", 3, "memory"), ("time_over_plain", 2, "time"),
                ("cpu_time_over_plain", 2, "CPU time")) if key in e)
            print(f"  {e['mesh']} {_label(e)}: {e['peak_rss_mib']:.1f} MiB, "
                  f"{e['total_s']:.2f} s ({e['total_cpu_s']:.2f} s CPU){ratio}")
    name = "bench_memory_quick.json" if args.quick else "bench_memory.json"
    path = save_json(out / name, {"machine": machine_info(), "steps": args.steps,
                                  "threads": args.threads, "repeats": args.repeats,
                                  "rows": rows, "summary": summary})
    print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
