"""Python overhead per step: the wall time of a step less the time its compiled parts report.

The scene is the throw of the motion-control task (an 8x8-cell, 81-vertex cloth, corner forces
of 0.3 N per axis for the first 100 steps, collisions with the basket, ``--steps`` steps (700,
an episode), no autograd tape, one thread). For each step the overhead is its wall time less
the sum of its ``StepStatus.stage_seconds`` (the step op's assembly, factorization, solve and
contact work, the proximity pairs, the collision detection and response): argument checks,
the step inputs, the statuses, the divergence check and the autograd wrapper. Each of
``--repeats`` episodes reports its mean per step, and its compiled time per stage
(``stage_ms``); the smallest overhead is the figure (the least disturbed by other work on the
machine), printed with that episode's stages.

``--batch B`` (default 8; 0: none) measures the same for a :class:`~diffcloth.BatchSimulator`
of ``B`` throw scenes stepped together on one thread: the overhead per scene and step is the
batch's wall time less the sum of its scenes' compiled stages, over ``B``.

``--threads T`` (default 2; 1: none) also times the batch's episodes on ``T`` torch threads,
by turns with one thread (each of ``--repeats`` rounds runs one episode on 1 thread and one on
``T``, the order alternating, so that the machine's drift stays out of each round's ratio):
the wall time per scene and step on each, and each round's 1-thread over ``T``-thread ratio
with their median.

    python benchmarks/bench_overhead.py [--quick] [--steps 700] [--repeats 5] [--batch 8]
        [--threads 2] [--out results]

``--quick``: 50 steps, 2 repeats, a batch of 2. Writes ``bench_overhead.json``
(``bench_overhead_quick.json``) in the results folder (default ``results/``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings

import torch

from diffcloth.batch import BatchSimulator
from diffcloth.envs.basket_throw import ThrowTask, build_scene
from diffcloth.runinfo import machine_info, positive_int, save_json, script_output_dir
from diffcloth.tensors import DTYPE


def _timed(task: ThrowTask, steps: int, reset, advance, scenes: int) -> dict:
    """Mean wall time, compiled time and overhead per scene and step (ms) of ``steps`` calls
    of ``advance(states, push or None)`` from ``reset()`` (``scenes`` states per call)."""
    push = torch.zeros((task.num_vertices, 3), dtype=DTYPE).index_copy(
        0, task.corners, torch.full((4, 3), 0.3, dtype=DTYPE))
    wall = 0.0
    stages: dict = {}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        states = reset()
        for k in range(steps):
            t0 = time.perf_counter()
            states = advance(states, push if k < 100 else None)
            wall += time.perf_counter() - t0
            for s in states:
                for name, sec in s.status.stage_seconds.items():
                    stages[name] = stages.get(name, 0.0) + sec
    per = 1e3 / (steps * scenes)
    compiled = sum(stages.values())
    return {"wall_ms": per * wall, "compiled_ms": per * compiled,
            "overhead_ms": per * (wall - compiled),
            "stage_ms": {name: per * sec for name, sec in
                         sorted(stages.items(), key=lambda kv: -kv[1]) if sec > 0}}


def episode(task: ThrowTask, steps: int) -> dict:
    """One episode's mean wall time, compiled time and overhead per step (ms)."""
    sim = task.sim
    return _timed(task, steps, lambda: [sim.reset()],
                  lambda states, push: [sim.step(states[0], push)], 1)


def batch_episode(task: ThrowTask, batch: BatchSimulator, steps: int) -> dict:
    """:func:`episode` for the ``B`` scenes of ``batch``: mean milliseconds per scene and step."""
    b = batch.batch_size
    return _timed(task, steps, batch.reset,
                  lambda states, push: batch.step(states, [push] * b), b)


def thread_rounds(task: ThrowTask, batch: BatchSimulator, steps: int, rounds: int,
                  threads: int) -> dict:
    """``rounds`` rounds of one batch episode on 1 thread and one on ``threads`` (the order
    alternating); per round the wall ms per scene and step on each and their ratio."""
    rows = []
    for r in range(rounds):
        wall = {}
        for t in ((1, threads) if r % 2 == 0 else (threads, 1)):
            torch.set_num_threads(t)
            wall[t] = batch_episode(task, batch, steps)["wall_ms"]
        rows.append({"wall_ms_1": wall[1], f"wall_ms_{threads}": wall[threads],
                     "ratio": wall[1] / wall[threads]})
    torch.set_num_threads(1)
    ratios = sorted(row["ratio"] for row in rows)
    return {"threads": threads, "rounds": rows, "median_ratio": statistics.median(ratios),
            "min_ratio": ratios[0], "max_ratio": ratios[-1]}


def _table(runs: list[dict]) -> None:
    print(f"{'episode':>8} {'wall ms':>9} {'compiled ms':>12} {'overhead ms':>12}")
    for i, r in enumerate(runs):
        print(f"{i:>8} {r['wall_ms']:>9.3f} {r['compiled_ms']:>12.3f} {r['overhead_ms']:>12.3f}")
    best = min(runs, key=lambda r: r["overhead_ms"])
    print("  compiled stages of that episode, ms: " + ", ".join(
        f"{name} {ms:.3f}" for name, ms in best["stage_ms"].items()))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--steps", type=positive_int, default=700)
    p.add_argument("--repeats", type=positive_int, default=5)
    p.add_argument("--batch", type=int, default=8, help="scenes of the batch (0: none)")
    p.add_argument("--threads", type=positive_int, default=2,
                   help="also time the batch on this many threads, by turns with 1 (1: not)")
    p.add_argument("--out", default="results")
    a = p.parse_args(argv)
    if a.batch < 0:
        p.error(f"--batch must be >= 0, got {a.batch}")
    out = script_output_dir(a.out)
    steps, repeats = (50, 2) if a.quick else (a.steps, a.repeats)
    size = min(a.batch, 2) if a.quick else a.batch
    torch.set_num_threads(1)
    task = ThrowTask(resolution=8)
    episode(task, min(steps, 20))  # warm-up: the topology's analysis, the trees
    runs = [episode(task, steps) for _ in range(repeats)]
    best = min(runs, key=lambda r: r["overhead_ms"])
    print(f"throw, {task.num_vertices} vertices, {steps} steps, {repeats} episodes, 1 thread")
    _table(runs)
    print(f"overhead per step: {best['overhead_ms']:.3f} ms (the least of the episodes)")
    result = {"scene": "throw", "vertices": task.num_vertices, "steps": steps,
              "threads": 1, "episodes": runs, "overhead_ms": best["overhead_ms"],
              "batch": size, "batch_episodes": [], "batch_overhead_ms": None,
              "batch_threads": None,
              "load_average": list(os.getloadavg()), "machine": machine_info()}
    if size:
        batch = BatchSimulator([build_scene(8) for _ in range(size)])
        batch_episode(task, batch, min(steps, 20))
        bruns = [batch_episode(task, batch, steps) for _ in range(repeats)]
        bbest = min(bruns, key=lambda r: r["overhead_ms"])
        print(f"batch of {size}, per scene and step:")
        _table(bruns)
        print(f"batch overhead per scene and step: {bbest['overhead_ms']:.3f} ms")
        result.update(batch_episodes=bruns, batch_overhead_ms=bbest["overhead_ms"])
        if a.threads > 1:
            t = a.threads
            scaling = thread_rounds(task, batch, steps, repeats, t)
            print(f"batch of {size}, wall ms per scene and step, 1 thread and {t}, by turns:")
            for i, row in enumerate(scaling["rounds"]):
                print(f"{i:>8} {row['wall_ms_1']:>9.3f} {row[f'wall_ms_{t}']:>9.3f} "
                      f"{row['ratio']:>6.2f}x")
            print(f"{t} threads over 1: median {scaling['median_ratio']:.2f}x "
                  f"({scaling['min_ratio']:.2f}-{scaling['max_ratio']:.2f})")
            result["batch_threads"] = scaling
    save_json(out / ("bench_overhead_quick.json" if a.quick else "bench_overhead.json"), result)
    return result


if __name__ == "__main__":
    main()
