"""CHOLMOD's OpenMP regions inline against through libgomp (csrc/core/cholmod_openmp.h): the
wind scene's forward (no tape) on one simulator at each of ``--sizes``, and on a batch of
``--batch`` scenes at the sizes up to 32x32, with each of ``--threads`` torch thread counts.

Both modes run in one process by turns (:func:`diffcloth.ops.set_cholmod_inline_regions`;
each of ``--rounds`` rounds times one rollout in each mode, the order alternating), so that a
drift of the machine's speed enters both; the figure is the median over the rounds of each
mode, and their ratio (inline over libgomp). The last positions of both modes are compared bit
for bit. Prints a table, writes ``bench_regions.json`` (``bench_regions_quick.json``) in the
results folder (default ``results/``) with the machine.

    python benchmarks/bench_regions.py [--sizes 16 32 64] [--batch 8] [--threads 1 2]
        [--rounds 12] [--quick] [--out results]

``--quick``: 8x8 and 16x16, a batch of 2, 1 thread, 2 rounds.
"""

from __future__ import annotations

import statistics
import time

import torch

import diffcloth as dc
from diffcloth import ops
from diffcloth.builtin_scenes import wind_scene
from diffcloth.runinfo import (
    ArgumentParser,
    machine_info,
    positive_int,
    save_json,
    script_output_dir,
)

BATCH_MAX_SIZE = 32  # the batch runs at the sizes up to this one


def steps_for(resolution: int) -> int:
    """Steps per timed rollout: about 10-20 ms of work at 16x16, more above."""
    return 10 if resolution <= 16 else 4 if resolution <= 32 else 2


def by_turns(rollout, rounds: int) -> dict:
    """Median seconds of ``rollout()`` with the regions inline and through libgomp, by turns,
    and whether both modes' last results are equal bit for bit."""
    seconds = {True: [], False: []}
    last = {}
    try:
        for r in range(rounds):
            for on in ((True, False) if r % 2 == 0 else (False, True)):
                ops.set_cholmod_inline_regions(on)
                t = time.perf_counter()
                last[on] = rollout()
                seconds[on].append(time.perf_counter() - t)
    finally:
        ops.set_cholmod_inline_regions(True)
    inline, libgomp = statistics.median(seconds[True]), statistics.median(seconds[False])
    return {"inline_s": inline, "libgomp_s": libgomp, "ratio": inline / libgomp,
            "same_bits": bool(torch.equal(last[True], last[False]))}


def measure(kind: str, resolution: int, threads: int, batch: int, rounds: int) -> dict:
    torch.set_num_threads(threads)
    steps = steps_for(resolution)
    if kind == "single":
        sim = dc.Simulator(wind_scene(resolution=resolution))
        scenes = 1
    else:
        sim = dc.BatchSimulator([wind_scene(resolution=resolution, wind_speed=3.0 + 0.5 * b)
                                 for b in range(batch)])
        scenes = batch
    with torch.no_grad():
        sim.rollout(1)  # warm: the analysis, the spare factors

        def rollout():
            return sim.rollout(steps)[..., -1, :, :].clone()

        row = by_turns(rollout, rounds)
    per = 1e3 / (steps * scenes)
    return {"kind": kind, "resolution": resolution, "threads": threads, "scenes": scenes,
            "steps": steps, "rounds": rounds, **row,
            "inline_ms_per_scene_step": per * row["inline_s"],
            "libgomp_ms_per_scene_step": per * row["libgomp_s"]}


def main(argv=None) -> dict:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=positive_int, nargs="+", default=[16, 32, 64])
    p.add_argument("--batch", type=int, default=8, help="scenes of the batch (0: none)")
    p.add_argument("--threads", type=positive_int, nargs="+", default=[1, 2])
    p.add_argument("--rounds", type=positive_int, default=12)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default="results")
    a = p.parse_args(argv)
    if a.batch < 0:
        p.error(f"--batch must be >= 0, got {a.batch}")
    out = script_output_dir(a.out)
    sizes, batch, threads, rounds = (([8, 16], 2, [1], 2) if a.quick
                                     else (a.sizes, a.batch, a.threads, a.rounds))
    saved_threads = torch.get_num_threads()
    regions = ops.cholmod_openmp_regions()
    rows = []
    print(f"CHOLMOD's regions: {regions}; wind scene forward, ms per scene and step, "
          f"median of {rounds} rounds by turns")
    print(f"{'kind':>6} {'mesh':>7} {'threads':>7} {'libgomp':>9} {'inline':>9} {'ratio':>6} "
          f"{'bits':>5}")
    try:
        for t in threads:
            for kind in ("single", "batch"):
                for n in sizes:
                    if kind == "batch" and (not batch or n > BATCH_MAX_SIZE):
                        continue
                    row = measure(kind, n, t, batch, rounds)
                    rows.append(row)
                    print(f"{kind:>6} {f'{n}x{n}':>7} {t:>7} "
                          f"{row['libgomp_ms_per_scene_step']:>9.3f} "
                          f"{row['inline_ms_per_scene_step']:>9.3f} {row['ratio']:>5.3f}x "
                          f"{'same' if row['same_bits'] else 'DIFF':>5}")
    finally:
        torch.set_num_threads(saved_threads)
    result = {"regions": regions, "rows": rows, "machine": machine_info()}
    path = save_json(out / ("bench_regions_quick.json" if a.quick else "bench_regions.json"),
                     result)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
