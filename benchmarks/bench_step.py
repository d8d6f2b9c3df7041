"""Benchmark of the implicit step: hanging cloth in wind at several resolutions and threads.

For each resolution and torch thread count: forward time per step, backward time per step,
the parts of the forward (assembly, CHOLMOD factorization alone, one solve) and the memory the
kept factorizations hold per step for the backward. Prints a table, writes
``results/bench_step.json``. The paper's own code, measured on a 2-core machine like this one
with 1 thread on its 289-vertex (16x16) wind scene: 0.45-0.65 s forward, about 1.5 s backward.

    python benchmarks/bench_step.py [--sizes 16 32 64] [--threads 1 2] [--steps 20]
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import diffcloth as dc  # noqa: E402
from common import machine, save  # noqa: E402
from diffcloth.mesh import grid_corners  # noqa: E402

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


def measure(n: int, threads: int, steps: int, repeats: int) -> dict:
    torch.set_num_threads(threads)
    scene = wind_scene(n)
    material = scene.cloths[0].material
    sim = dc.Simulator(scene)
    state = sim.reset()
    with torch.no_grad():  # move away from the flat start so the timing sees a deformed cloth
        for _ in range(10):
            state = sim.step(state)
    start = dc.State(x=state.x.detach(), v=state.v.detach(), time=state.time)
    parts = sim.profile_step(start, repeats=repeats)

    fwd, bwd, held = [], [], []
    for _ in range(repeats):
        material.density.requires_grad_(True)
        material.stretching.requires_grad_(True)
        material.bending.requires_grad_(True)
        gc.collect()
        base = dc.ops.factor_memory()["bytes"]
        t0 = time.perf_counter()
        traj = sim.rollout(steps, state=start)
        t1 = time.perf_counter()
        held.append((dc.ops.factor_memory()["bytes"] - base) / steps)
        loss = traj.square().sum()
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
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
        "forward_s": statistics.median(fwd),
        "backward_s": statistics.median(bwd),
        "assembly_s": parts["assembly"],
        "factorization_s": parts["factorization"],
        "solve_s": parts["solve"],
        "factor_bytes_per_step": statistics.median(held),
    }
    row["forward_over_factorization"] = row["forward_s"] / row["factorization_s"]
    row["backward_over_forward"] = row["backward_s"] / row["forward_s"]
    if n == 16:
        row["speedup_vs_paper_forward"] = [p / row["forward_s"] for p in PAPER_FORWARD_S]
        row["speedup_vs_paper_backward"] = PAPER_BACKWARD_S / row["backward_s"]
        paper_total = (sum(PAPER_FORWARD_S) / 2 + PAPER_BACKWARD_S)
        row["speedup_vs_paper_step"] = paper_total / (row["forward_s"] + row["backward_s"])
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=20, help="steps per timed rollout")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None, help="results folder (default results/)")
    args = ap.parse_args(argv)

    rows = []
    header = (f"{'mesh':>6} {'thr':>3} {'fwd ms':>8} {'bwd ms':>8} {'asm ms':>7} {'fact ms':>8} "
              f"{'solve ms':>8} {'fwd/fact':>8} {'bwd/fwd':>7} {'MB/step':>8}")
    print(header)
    for n in args.sizes:
        for th in args.threads:
            r = measure(n, th, args.steps, args.repeats)
            rows.append(r)
            print(f"{r['mesh']:>6} {th:>3} {1e3 * r['forward_s']:8.2f} {1e3 * r['backward_s']:8.2f} "
                  f"{1e3 * r['assembly_s']:7.2f} {1e3 * r['factorization_s']:8.2f} "
                  f"{1e3 * r['solve_s']:8.3f} {r['forward_over_factorization']:8.2f} "
                  f"{r['backward_over_forward']:7.2f} {r['factor_bytes_per_step'] / 2**20:8.2f}")
    for r in rows:
        if "speedup_vs_paper_step" in r:
            lo, hi = r["speedup_vs_paper_forward"]
            print(f"16x16, {r['threads']} thread(s): forward {lo:.0f}-{hi:.0f}x, backward "
                  f"{r['speedup_vs_paper_backward']:.0f}x, whole step "
                  f"{r['speedup_vs_paper_step']:.0f}x faster than the paper's code")
    path = save("bench_step.json", {"machine": machine(), "steps": args.steps,
                                    "repeats": args.repeats, "rows": rows}, args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
