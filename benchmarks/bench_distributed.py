"""The material estimation on the paper's sequences (Table 2, ``--reference``) as Ray tasks on
a local cluster of ``--nodes`` nodes with one CPU each, against the same run in one process
(``--jobs 1``): the results' difference, the per-task overhead and the throughput ratio.

* Equality: the largest difference of any number of the two runs' records (materials,
  parameter errors, losses, E(X)), the timings left out.
* Overhead per task: the node-seconds of the Ray run not spent inside the jobs, over the
  tasks (``(nodes * wall - sum of the jobs' seconds) / tasks``: the transfers, the scheduling,
  and the nodes left idle at the end), on workers started before (a warm-up task on each node
  first: a cluster's workers outlive the tasks; the warm-up's time, ``cold_start``, is the
  one-off start of a worker process and its import of torch and diffcloth); and the round trip
  of an empty task (``--noop`` of them).
* Throughput: the one-process wall time over the cluster's.

``--split-starts`` among the estimation's options splits the Ray run's jobs (each sequence's
scale search and each SGD run a task, then the scoring); the one process runs as always.

The load average of the machine before and after each run is saved with it (the work inside
each task slows when other processes share the cores: ``job_seconds`` beside the one-process
run's per-sequence times shows by how much).

Usage: python benchmarks/bench_distributed.py [--quick] [--nodes 2] [--address HOST:PORT]
                                              [--out DIR] [-- material_estimation options]

Writes ``bench_distributed.json`` (``bench_distributed_quick.json``) under ``--out``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

from diffcloth import distributed
from diffcloth.estimation import experiment as ex
from diffcloth.runinfo import machine_info, positive_int, save_json, script_output_dir

ROOT = Path(__file__).resolve().parents[1]
QUICK = ["--sequences", "camel", "navy", "--frames", "3", "--score-frames", "5",
         "--iterations", "3", "--starts", "1", "--search-frames", "2"]
TIMING_KEYS = {"wall", "wall_time", "runtime_per_step_iter", "seconds_per_simulated_step",
               "machine"}


def _script():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "material_estimation", ROOT / "experiments" / "material_estimation.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def largest_difference(a, b, path="") -> float:
    """The largest absolute difference of the numbers of two JSON-like values (timings left
    out); a difference of structure raises ``ValueError`` naming where."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            raise ValueError(f"{path}: keys differ ({sorted(set(a) ^ set(b))})")
        return max([largest_difference(a[k], b[k], f"{path}.{k}") for k in a
                    if k not in TIMING_KEYS and not k.startswith("_")], default=0.0)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            raise ValueError(f"{path}: lengths differ ({len(a)} and {len(b)})")
        return max([largest_difference(x, y, f"{path}[{i}]") for i, (x, y) in
                    enumerate(zip(a, b))], default=0.0)
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, int | float):
        if a != b:
            raise ValueError(f"{path}: {a!r} against {b!r}")
        return 0.0
    if a == b:  # inf == inf
        return 0.0
    return abs(float(a) - float(b))


def _noop(task: dict) -> int:
    import diffcloth.estimation.experiment  # noqa: F401  (the jobs' module, as a warm-up)

    time.sleep(task.get("sleep", 0.0))  # long enough that each node takes one
    return task["i"]


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def run(est_argv: list[str], nodes: int, address: str | None, noop: int) -> dict:
    me = _script()
    args = me.build_parser().parse_args(["--reference", "--methods", "sgd", *est_argv])
    names = args.sequences
    fit = dict(frames=args.frames, score_frames=args.score_frames, iterations=args.iterations,
               lr=args.lr, momentum=args.momentum, threshold=args.threshold,
               fd_iterations=args.fd_iterations, fd_eps=args.fd_eps,
               restarts=list(args.restarts), starts=args.starts,
               search_frames=args.search_frames)
    common = dict(methods=args.methods, threads=1, names=names, **fit)
    out = {"estimation": {"argv": ["--reference", "--methods", "sgd", *est_argv], **fit},
           "nodes": nodes, "cpus_per_node": 1, "threads": 1,
           "split_starts": args.split_starts}
    load0 = _load()
    t0 = time.perf_counter()
    local = ex.run_reference(args.reference, jobs=1, **common)
    out["one_process"] = {"wall": time.perf_counter() - t0, "load_before": load0,
                          "load_after": _load(),
                          "sequence_seconds": {p["fabric"]: p["methods"]["sgd"]["wall_time"]
                                               for p in local["fabrics"]}}
    cluster = None
    ray = distributed.require_ray()
    joined = ray.is_initialized()  # a connection made before stays
    if address is None:
        from ray.cluster_utils import Cluster

        cluster = Cluster(initialize_head=True, head_node_args={
            "num_cpus": 1, "object_store_memory": 100 * 2**20})
        for _ in range(nodes - 1):
            cluster.add_node(num_cpus=1, object_store_memory=100 * 2**20)
        address = cluster.address
    try:
        distributed.connect(address)
        t0 = time.perf_counter()
        warm: list[distributed.TaskTiming] = []
        distributed.run_tasks(_noop, [{"i": i, "sleep": 2.0} for i in range(nodes)],
                              [f"warm-up {i}" for i in range(nodes)], timings=warm)
        out["cold_start"] = {"wall": time.perf_counter() - t0 - 2.0,
                             "setup": [t.setup for t in warm],
                             "nodes_used": len({t.node for t in warm})}
        timings: list[distributed.TaskTiming] = []
        runner = distributed.make_runner("ray", label=ex.job_label("sequence"),
                                         timings=timings)
        load0 = _load()
        t0 = time.perf_counter()
        remote = ex.run_reference(args.reference, jobs=1, runner=runner,
                                  split_starts=args.split_starts, **common)
        wall = time.perf_counter() - t0
        work = sum(t.seconds for t in timings)
        out["ray"] = {"wall": wall, "load_before": load0, "load_after": _load(),
                      "tasks": [vars(t) for t in timings],
                      "job_seconds": {t.label: t.seconds for t in timings},
                      "nodes_used": len({t.node for t in timings}),
                      "overhead_per_task": (nodes * wall - work) / len(timings)}
        t0 = time.perf_counter()
        distributed.run_tasks(_noop, [{"i": i} for i in range(noop)],
                              [f"noop {i}" for i in range(noop)])
        out["noop_round_trip"] = (time.perf_counter() - t0) / noop
    finally:
        if not joined:
            ray.shutdown()
        if cluster is not None:
            cluster.shutdown()
    out["largest_difference"] = largest_difference(
        [p["methods"] for p in local["fabrics"]], [p["methods"] for p in remote["fabrics"]])
    out["throughput_ratio"] = out["one_process"]["wall"] / out["ray"]["wall"]
    return out


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    est_argv = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="two sequences, a few iterations")
    ap.add_argument("--nodes", type=positive_int, default=2, help="local cluster's nodes")
    ap.add_argument("--address", default=None, help="a running cluster instead")
    ap.add_argument("--noop", type=positive_int, default=8, help="empty tasks timed")
    ap.add_argument("--out", default="results", help="results folder")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out_dir = script_output_dir(args.out)
    result = {"machine": machine_info(), "quick": args.quick,
              **run((QUICK if args.quick else []) + est_argv, args.nodes, args.address,
                    args.noop)}
    one, ray = result["one_process"], result["ray"]
    print(f"one process: {one['wall']:.1f} s (load {one['load_before']} -> {one['load_after']})")
    print(f"ray, {result['nodes']} nodes x 1 CPU: {ray['wall']:.1f} s (load "
          f"{ray['load_before']} -> {ray['load_after']}), on {ray['nodes_used']} node(s)")
    print(f"cold start (workers started, torch and diffcloth imported) "
          f"{result['cold_start']['wall']:.1f} s")
    print(f"throughput ratio {result['throughput_ratio']:.2f}x; overhead per task "
          f"{ray['overhead_per_task']:.2f} s; empty task round trip "
          f"{result['noop_round_trip']:.3f} s; largest difference "
          f"{result['largest_difference']:.3g}")
    name = "bench_distributed_quick.json" if args.quick else "bench_distributed.json"
    print(f"wrote {save_json(out_dir / name, result)}")
    return result


if __name__ == "__main__":
    main()
