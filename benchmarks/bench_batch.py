"""Benchmark of the batched step: throughput (scene-steps per second) of B hanging cloths in
wind (``diffcloth.builtin_scenes.wind_scene``, wind speeds differing) stepped by one
:class:`diffcloth.BatchSimulator`, against the loop over B separate :class:`diffcloth.Simulator`
as the baseline, at several resolutions, batch sizes and torch thread counts; forward only
(no tape) and forward + backward (a loss on the last positions, gradients to every scene's
density). The cores the run could have (two processes spinning, before and after) are
measured too. Each figure is the best of ``--repeats`` runs, batch and baseline by turns (the
machine may be shared: the load average before and after goes into the JSON, and the CPU
seconds beside the wall seconds: ``cpu/wall`` the cores the batch's run had, ``split`` its
threads' CPU seconds over its busiest thread's, the most that free cores could speed it
up). The goal's 2-thread ratio is also measured by turns (``--turns R``, default 5: one batch
at each size and the largest B, each round timing it on 1 thread and on 2, so that a drift of
the machine's speed between the table's rows does not enter the ratio; each round's ratio
and their median, min and max; and, from the scenes' statuses, the milliseconds per scene of
the last step's assembly, factorization and solve on each thread count, with the median
growth from 1 thread to 2: a stage that two threads slow down shows there). Prints a table
and the goals' ratios, writes ``results/bench_batch.json`` (with machine info) and, with
matplotlib, ``results/bench_batch.png``.

    python benchmarks/bench_batch.py [--sizes 16 32] [--batches 1 2 4 8] [--threads 1 2]
                                     [--steps 5] [--repeats 5] [--turns 5] [--quick]
                                     [--out DIR]
"""

from __future__ import annotations

import multiprocessing
import os
import statistics
import time
from pathlib import Path

import torch

import diffcloth as dc
from diffcloth import ops
from diffcloth.builtin_scenes import wind_scene
from diffcloth.runinfo import ArgumentParser, machine_info, positive_int, save_json

RESULTS = Path(__file__).resolve().parents[1] / "results"


def scenes(resolution: int, batch: int) -> list:
    return [wind_scene(resolution=resolution, wind_speed=3.0 + 0.5 * b) for b in range(batch)]


def _run_batch(bsim, steps, backward):
    params = bsim.parameters()
    if backward:
        params = [p.replace(density=p.density.detach().clone().requires_grad_(True))
                  for p in params]
    with torch.set_grad_enabled(backward):
        traj = bsim.rollout(steps, params=params)
        if backward:
            traj[:, -1].sum().backward()


def _run_separate(sims, steps, backward):
    for sim in sims:
        params = sim.parameters()
        if backward:
            params = params.replace(density=params.density.detach().clone().requires_grad_(True))
        with torch.set_grad_enabled(backward):
            traj = sim.rollout(steps, params=params)
            if backward:
                traj[-1].sum().backward()


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def available_cores(workers: int = 2, seconds: float = 1.0) -> float:
    """The cores this process can have at once now: ``workers`` processes spin for
    ``seconds`` and their CPU seconds are divided by the wall seconds (2.0 on an idle 2-core
    machine; other jobs' load lowers it, and with it the most that 2 threads can gain)."""
    before = os.times()
    start = time.perf_counter()
    procs = [multiprocessing.Process(target=_spin, args=(seconds,)) for _ in range(workers)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    after = os.times()
    cpu = (after.children_user + after.children_system) - (before.children_user
                                                           + before.children_system)
    return cpu / (time.perf_counter() - start)


def _thread_cpu() -> dict:
    """CPU seconds of each of this process's threads (Linux; empty elsewhere)."""
    out = {}
    try:
        tick = os.sysconf("SC_CLK_TCK")
        for t in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{t}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            out[t] = (int(fields[11]) + int(fields[12])) / tick
    except (OSError, ValueError, IndexError):
        return {}
    return out


def _timed(fn):
    """Wall and CPU seconds of ``fn()``, and the CPU seconds' split: all threads' over the
    busiest thread's (the most that free cores could speed the run up; None without /proc)."""
    before = _thread_cpu()
    w, c = time.perf_counter(), time.process_time()
    fn()
    w, c = time.perf_counter() - w, time.process_time() - c
    after = _thread_cpu()
    spent = [after[t] - before.get(t, 0.0) for t in after]
    split = sum(spent) / max(spent) if spent and max(spent) > 0 else None
    return w, c, split


def measure(resolution, batch, threads, steps, repeats, backward) -> dict:
    """The best (least) wall seconds of ``repeats`` runs of ``steps`` steps of the batch and of
    the separate loop, run by turns (the machine is shared: the best run is the one least
    disturbed), as scene-steps per second; with the median and the best CPU seconds."""
    torch.set_num_threads(threads)
    sc = scenes(resolution, batch)
    bsim = dc.BatchSimulator(sc)
    sims = [dc.Simulator(s) for s in sc]
    _run_batch(bsim, 1, backward), _run_separate(sims, 1, backward)  # warm: analyses, trees
    tb, ts = [], []
    for k in range(repeats):
        runs = [(tb, lambda: _run_batch(bsim, steps, backward)),
                (ts, lambda: _run_separate(sims, steps, backward))]
        for out, fn in runs[::1 if k % 2 == 0 else -1]:
            out.append(_timed(fn))
    best_b, best_s = min(tb), min(ts)
    b, s = best_b[0], best_s[0]
    return {"resolution": resolution, "batch": batch, "threads": threads,
            "mode": "forward+backward" if backward else "forward", "steps": steps,
            "repeats": repeats, "batch_s": b, "separate_s": s,
            "batch_median_s": statistics.median(w for w, _, _ in tb),
            "separate_median_s": statistics.median(w for w, _, _ in ts),
            "batch_cpu_s": best_b[1], "separate_cpu_s": best_s[1],
            "batch_thread_split": best_b[2], "separate_thread_split": best_s[2],
            "batch_throughput": batch * steps / b, "separate_throughput": batch * steps / s}


def threads_by_turns(resolution, batch, steps, rounds, backward) -> dict:
    """The goal's ratio measured by turns: one batch of ``batch`` scenes, each of ``rounds``
    rounds timing its rollout on 1 thread and on 2 (in alternating order), so that both
    figures of a round meet the same state of a shared machine; returns each round's ratio of
    2 threads' throughput over 1 thread's, their median, min and max, and the ratio of the
    best times."""
    sc = scenes(resolution, batch)
    bsim = dc.BatchSimulator(sc)
    for th in (1, 2):
        torch.set_num_threads(th)
        _run_batch(bsim, 1, backward)  # warm: analyses, the replicas of the topology
    times, stages = {1: [], 2: []}, {1: [], 2: []}
    for k in range(rounds):
        for th in (1, 2)[::1 if k % 2 == 0 else -1]:
            torch.set_num_threads(th)
            times[th].append(_timed(lambda: _run_batch(bsim, steps, backward))[0])
            stages[th].append(last_step_stages(bsim))
    ratios = [one / two for one, two in zip(times[1], times[2], strict=True)]
    growth = {name: statistics.median(two[name] / one[name] for one, two in
                                      zip(stages[1], stages[2], strict=True) if one[name] > 0)
              for name in STAGE_GROUPS if any(one[name] > 0 for one in stages[1])}
    return {"resolution": resolution, "batch": batch, "mode":
            "forward+backward" if backward else "forward", "steps": steps, "rounds": rounds,
            "seconds_1_thread": times[1], "seconds_2_threads": times[2], "ratios": ratios,
            "median": statistics.median(ratios), "min": min(ratios), "max": max(ratios),
            "best": min(times[1]) / min(times[2]),
            "stage_ms_1_thread": stages[1], "stage_ms_2_threads": stages[2],
            "stage_growth": growth}


# The stages of a scene's step that the by-turns rounds report, from its StepStatus: the
# energies' assembly summed, the factorization, the solve.
STAGE_GROUPS = ("assembly", "factorization", "solve")


def last_step_stages(bsim) -> dict:
    """The milliseconds per scene of the last step of ``bsim``'s last rollout in each of
    :data:`STAGE_GROUPS`, as its scenes' statuses report them (each scene's stage timed on the
    thread that ran it, so a stage that two threads slow down, sharing a lock or the memory,
    takes longer on 2 threads than on 1)."""
    statuses = [s.status for s in bsim.last_states]
    out = dict.fromkeys(STAGE_GROUPS, 0.0)
    for st in statuses:
        for name, sec in st.stage_seconds.items():
            if name in ops.STEP_ENERGIES:
                out["assembly"] += sec
            elif name in out:
                out[name] += sec
    return {k: 1e3 * v / len(statuses) for k, v in out.items()}


def goals(rows) -> list[dict]:
    """The goals' ratios: at the largest batch, 2 threads' throughput over 1 thread's; on 1
    thread, the largest batch's cost per scene over B = 1's."""
    out = []
    key = {(r["resolution"], r["batch"], r["threads"], r["mode"]): r for r in rows}
    bmax = max(r["batch"] for r in rows)
    for (res, b, th, mode), r in sorted(key.items()):
        if b != bmax or th != 1:
            continue
        two = key.get((res, b, 2, mode))
        one = key.get((res, 1, 1, mode))
        if two:
            out.append({"goal": f"B={b} 2 threads / 1 thread", "resolution": res, "mode": mode,
                        "ratio": two["batch_throughput"] / r["batch_throughput"],
                        "target": ">= 1.85"})
        if one and b > 1:
            out.append({"goal": f"1 thread: B={b} cost per scene / B=1", "resolution": res,
                        "mode": mode, "ratio": one["batch_throughput"] / r["batch_throughput"],
                        "target": "<= 0.9"})
    return out


def plot(rows, path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    combos = sorted({(r["resolution"], r["mode"]) for r in rows})
    fig, axes = plt.subplots(1, len(combos), figsize=(4 * len(combos), 3.2), squeeze=False)
    for ax, (res, mode) in zip(axes[0], combos, strict=True):
        for th in sorted({r["threads"] for r in rows}):
            sel = sorted((r for r in rows if (r["resolution"], r["mode"], r["threads"])
                          == (res, mode, th)), key=lambda r: r["batch"])
            bs = [r["batch"] for r in sel]
            ax.plot(bs, [r["batch_throughput"] for r in sel], "o-", label=f"batch, {th} thr")
            ax.plot(bs, [r["separate_throughput"] for r in sel], "x--",
                    label=f"separate, {th} thr")
        ax.set_title(f"{res}x{res}, {mode}", fontsize=9)
        ax.set_xlabel("B (scenes)")
        ax.set_ylabel("scene-steps / s")
        ax.set_xscale("log", base=2)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def main(argv=None):
    ap = ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", type=positive_int, nargs="+", default=[16, 32])
    ap.add_argument("--batches", type=positive_int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--threads", type=positive_int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=positive_int, default=5, help="steps per timed rollout")
    ap.add_argument("--repeats", type=positive_int, default=5)
    ap.add_argument("--turns", type=int, default=5, metavar="R",
                    help="rounds of the 2-thread goal measured by turns, 1 and 2 threads in "
                         "each round, at each size and the largest batch (0: none)")
    ap.add_argument("--quick", action="store_true", help="a 4x4 cloth, B 1 and 2, 1 thread")
    ap.add_argument("--out", type=Path, default=None, help="results folder (default results/)")
    args = ap.parse_args(argv)
    if args.turns < 0:
        ap.error(f"--turns must be >= 0, got {args.turns}")
    if args.quick:
        args.sizes, args.batches, args.threads, args.steps, args.repeats = [4], [1, 2], [1], 2, 1
    out = args.out or RESULTS
    threads0 = torch.get_num_threads()
    load_before = machine_info()["load_average"]
    cores_before = available_cores(seconds=0.2 if args.quick else 1.0)
    print(f"cores available to this run: {cores_before:.2f} (2 processes spinning)")
    rows, turns = [], []
    print(f"{'mesh':>6} {'mode':>16} {'thr':>3} {'B':>3} {'batch/s':>9} {'separate/s':>10} "
          f"{'speedup':>7} {'cpu/wall':>8} {'split':>5}")
    try:
        for res in args.sizes:
            for backward in (False, True):
                for th in args.threads:
                    for b in args.batches:
                        r = measure(res, b, th, args.steps, args.repeats, backward)
                        rows.append(r)
                        print(f"{res:>3}x{res:<2} {r['mode']:>16} {th:>3} {b:>3} "
                              f"{r['batch_throughput']:9.1f} {r['separate_throughput']:10.1f} "
                              f"{r['batch_throughput'] / r['separate_throughput']:7.2f} "
                              f"{r['batch_cpu_s'] / r['batch_s']:8.2f} "
                              f"{r['batch_thread_split'] or 0:5.2f}")
        if args.turns and 2 in args.threads and max(args.batches) > 1:
            for res in args.sizes:
                for backward in (False, True):
                    turns.append(threads_by_turns(res, max(args.batches), args.steps,
                                                  args.turns, backward))
    finally:
        torch.set_num_threads(threads0)
    ratios = goals(rows)
    for g in ratios:
        print(f"{g['resolution']}x{g['resolution']} {g['mode']}: {g['goal']} = "
              f"{g['ratio']:.2f} (goal {g['target']})")
    for t in turns:
        print(f"{t['resolution']}x{t['resolution']} {t['mode']}: B={t['batch']} 2 threads / 1 "
              f"thread by turns, {t['rounds']} rounds: median {t['median']:.2f} (min "
              f"{t['min']:.2f}, max {t['max']:.2f}; best times {t['best']:.2f}; goal >= 1.85)")
        one = {k: statistics.median(r[k] for r in t["stage_ms_1_thread"]) for k in STAGE_GROUPS}
        two = {k: statistics.median(r[k] for r in t["stage_ms_2_threads"]) for k in STAGE_GROUPS}
        print("  a scene's last step, ms on 1 / 2 threads (median; median growth): " + ", ".join(
            f"{k} {one[k]:.3f} / {two[k]:.3f} (x{t['stage_growth'][k]:.2f})"
            for k in STAGE_GROUPS if k in t["stage_growth"]))
    info = machine_info()
    info["load_average_before"] = load_before
    info["available_cores_before"] = cores_before
    info["available_cores_after"] = available_cores(seconds=0.2 if args.quick else 1.0)
    print(f"cores available after the run: {info['available_cores_after']:.2f}; load average "
          f"before {load_before}, after {info['load_average']}")
    path = save_json(out / "bench_batch.json", {"machine": info, "options": vars(args) | {
        "out": str(out)}, "rows": rows, "goals": ratios, "threads_by_turns": turns})
    print(f"wrote {path}")
    if not args.quick and plot(rows, out / "bench_batch.png"):
        print(f"wrote {out / 'bench_batch.png'}")
    return rows


if __name__ == "__main__":
    main()
