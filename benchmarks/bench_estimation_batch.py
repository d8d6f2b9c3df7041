"""The material estimation batched against unbatched: a small fit's wall time on 1 and 2
threads.

The fit is the paper's method (:func:`diffcloth.estimation.fit_material`) on the embedded wind
scene (16x16 cells, 289 vertices): the forward-only scale search on ``--search-frames`` frames,
then SGD from its ``--starts`` best points, each with momentum 0.9 and every ``--restarts``
momentum, ``--iterations`` iterations on up to ``--frames`` frames. With ``--fabrics`` more
than one, the fabrics' fits are one batch (:func:`diffcloth.estimation.fit_materials`) against
one fit after the other. For each thread count the unbatched and the batched fit run by
turns, ``--repeats`` times; the figure is each one's least wall time. The batched fit's
numbers are checked against the unbatched fit's (the largest relative difference of the
fitted materials and losses is reported; 0 is bit for bit).

    python benchmarks/bench_estimation_batch.py [--quick] [--threads 1 2] [--out results]

``--quick``: a 4x4-cell cloth, 3 frames, 3 iterations, one repeat. Writes
``bench_estimation_batch.json`` (``_quick.json``) in the results folder (default
``results/``), with the load average before and after each run.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import torch

from diffcloth import Material, list_presets, load_scene
from diffcloth import estimation as est
from diffcloth.builtin_scenes import wind_config_path, wind_scene
from diffcloth.runinfo import (
    machine_info,
    nonnegative_int,
    positive_int,
    save_json,
    script_output_dir,
)


def _numbers(res) -> list[float]:
    """What a fit computed, flattened: its material and every run's losses."""
    m = res.material
    out = [float(m.density), *m.stretching.reshape(-1).tolist(), *m.bending.reshape(-1).tolist()]
    return out + [h["loss"] for h in res.history] + [r["best_loss"] for r in res.restarts]


def _rel(a: list[float], b: list[float]) -> float:
    worst = 0.0
    for x, y in zip(a, b, strict=True):
        if x != y:
            worst = max(worst, math.inf if math.isinf(x) or math.isinf(y) else
                        abs(x - y) / max(abs(x), abs(y)))
    return worst


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--threads", type=positive_int, nargs="+", default=[1, 2])
    p.add_argument("--fabrics", type=positive_int, default=1, help="fabrics fitted")
    p.add_argument("--frames", type=positive_int, default=6)
    p.add_argument("--iterations", type=positive_int, default=8)
    p.add_argument("--starts", type=positive_int, default=2)
    p.add_argument("--restarts", type=float, nargs="*", default=[0.95])
    p.add_argument("--search-frames", type=nonnegative_int, default=4)
    p.add_argument("--repeats", type=positive_int, default=2)
    p.add_argument("--out", default="results")
    a = p.parse_args(argv)
    out = script_output_dir(a.out)
    if a.quick:
        scene, a.frames, a.iterations, a.search_frames, a.repeats = (
            wind_scene(est.mean_material(), resolution=4), 3, 3, 2, 1)
    else:
        scene = load_scene(wind_config_path())
    problems = []
    for fabric in list_presets()[: a.fabrics]:
        s = est.with_material(scene, Material.preset(fabric))
        with torch.no_grad():
            problems.append((s, est.simulate_frames(s, a.frames)))
    starts = [est.start_material(s) for s, _ in problems]
    kw = dict(frames=a.frames, iterations=a.iterations, starts=a.starts,
              restarts=tuple(a.restarts), search_frames=a.search_frames, progress=False)

    def alone():
        return [est.fit_material(s, o, start=st, **kw) for (s, o), st in zip(problems, starts,
                                                                             strict=True)]

    def batch():
        if len(problems) == 1:
            return [est.fit_material(*problems[0], start=starts[0], batch=True, **kw)]
        return est.fit_materials(problems, start=starts, **kw)

    before_threads = torch.get_num_threads()
    rows = []
    try:
        for threads in a.threads:
            torch.set_num_threads(threads)
            runs = {"unbatched": [], "batched": []}
            results = {}
            for _ in range(a.repeats):
                for mode, fit in (("unbatched", alone), ("batched", batch)):
                    load = os.getloadavg()
                    t0 = time.perf_counter()
                    results[mode] = fit()
                    wall = time.perf_counter() - t0
                    search = sum(r.search["wall_time"] for r in results[mode] if r.search)
                    runs[mode].append({"wall_s": wall, "search_s": search,
                                       "load_before": list(load),
                                       "load_after": list(os.getloadavg())})
            diff = max(_rel(_numbers(x), _numbers(y)) for x, y in
                       zip(results["unbatched"], results["batched"], strict=True))
            best = {m: min(v, key=lambda r: r["wall_s"]) for m, v in runs.items()}
            rows.append({"threads": threads, "runs": runs,
                         "unbatched_s": best["unbatched"]["wall_s"],
                         "batched_s": best["batched"]["wall_s"],
                         "unbatched_search_s": best["unbatched"]["search_s"],
                         "batched_search_s": best["batched"]["search_s"],
                         "speedup": best["unbatched"]["wall_s"] / best["batched"]["wall_s"],
                         "max_relative_difference": diff,
                         "sgd_runs": len(results["batched"][0].restarts) * len(problems)})
    finally:
        torch.set_num_threads(before_threads)
    n = problems[0][0].cloths[0].mesh.num_vertices
    print(f"fit of {len(problems)} fabric(s), {n} vertices, {a.frames} frames, "
          f"{a.iterations} iterations, {rows[0]['sgd_runs']} SGD runs in all, search on "
          f"{a.search_frames} frames; least of {a.repeats} runs")
    print(f"{'threads':>7} {'unbatched s (search)':>21} {'batched s (search)':>19} "
          f"{'speedup':>8} {'max rel diff':>13} {'load (1 min)':>13}")
    for r in rows:
        load = r["runs"]["batched"][-1]["load_after"][0]
        print(f"{r['threads']:>7} {r['unbatched_s']:>12.2f} ({r['unbatched_search_s']:>5.2f}) "
              f"{r['batched_s']:>10.2f} ({r['batched_search_s']:>5.2f}) {r['speedup']:>8.2f} "
              f"{r['max_relative_difference']:>13.1e} {load:>13.2f}")
    result = {"options": vars(a), "vertices": n, "rows": rows, "machine": machine_info()}
    save_json(out / ("bench_estimation_batch_quick.json" if a.quick else
                     "bench_estimation_batch.json"), result)
    return result


if __name__ == "__main__":
    main()
