"""Motion control, the paper's Table 3: throw a cloth over a wall into a basket.

A 0.7 m cloth (8x8 cells) lies on a table; forces on its four corners, one 3-vector per corner
for each of the first three seconds, must put its centre of mass at the bottom of a basket
3 m away, behind a wall, at the end of a 7 s episode (700 steps of 10 ms, collisions and
self-collision on). The scene is :func:`build_scene` (:mod:`diffcloth.envs.basket_throw`). Four
methods:

* ``point_mass``: the cloth as one point mass, obstacles ignored; at every step of the control
  window the force that steers it to the goal at the end of the episode (the minimum-effort
  control of the point mass under gravity, forces only in the window, recomputed each step
  on the point-mass model); that force, a quarter on each corner, drives the cloth in the
  simulator. The variant that brings the point mass to rest at the goal at the end of the
  window is reported beside it.
* ``ours``: the 36 corner forces optimized through the simulator, by a trust region on the
  point-mass model of the throw (the loss's analytic gradient, the model's Gauss-Newton
  curvature, the step cut to a trust radius that follows the ratio of the actual to the
  predicted decrease; ``--optimizer adam``: the earlier method, Adam on the norm-clipped
  gradient), starting from the point-mass plan with one force per interval
  (``--start point_mass``, the least-norm piecewise-constant force that takes the point mass
  to the goal, found in closed form without a simulation) or from the forces that carry the
  cloth's weight (``--start weight``).
* ``ours_fc``: a two-layer fully connected network maps the mesh state (positions relative to
  the goal, velocities, the interval) at the start of each control interval to the corner
  forces, trained through the simulator end to end (the same trust region, its steps on the
  corner forces carried to the weights by the least-norm change); its output is added to the
  same start.
* ``ppo``: PPO (stable-baselines3) on the Gymnasium environment ``diffcloth/BasketThrow-v0``
  (:mod:`diffcloth.envs`), one action per control interval.
* ``ppo_rllib`` (not run unless named): the same PPO on Ray RLlib, as the paper ran it, its
  environments stepped by ``--rllib-env-runners`` env runners (Ray workers of a local
  instance, or of the cluster of ``--address``); the ``rllib`` extra. Its checkpoint is kept in
  ``--out``'s ``ppo_rllib_checkpoint`` every 25 training iterations: ``--resume`` continues
  an interrupted run from it.

With ``--optimizer adam``, once a sample has put the cloth in the basket (error under 50%), a
sample that does worse than the best so far goes back to the best controls and halves the
step. ``--seed`` / ``--seeds S1 S2 ...``: the start of both gradient methods plus 0.01 N
(``--noise``) of seeded Gaussian noise on each force, seed 0 the unperturbed start, and ours +
FC's network initialized from the seed. ``--seeds`` runs ours and ours + FC once per seed and
writes ``motion_control_seeds.json`` and
``motion_control_seeds.md``, the samples to reach ``--target-ours`` / ``--target-fc`` (%)
per seed and their median (no pictures). The methods, the episode loop and the pictures
live in :mod:`diffcloth.control`; this script runs them, writes the table and merges runs.
Writes ``motion_control.json``, ``motion_control.md``, ``errors_vs_samples.png``,
``best_throw_filmstrip.png``, ``best_throw.gif`` (side and 3-D views), ``best_throw_3d.gif``
(diffcloth.viz's animation with the obstacles) and ``best_throw_frames/*.obj`` into ``--out``.

Examples::

    python experiments/motion_control.py --quick
    python experiments/motion_control.py --methods point_mass ours ours_fc --samples 100
    python experiments/motion_control.py --methods ppo --ppo-episodes 300 --out results/ppo
    python experiments/motion_control.py --methods ppo_rllib --ppo-episodes 10000 \
        --out results/ppo_rllib
    python experiments/motion_control.py --merge results/full/motion_control.json \
        results/ppo/motion_control.json --out results/table3
    python experiments/motion_control.py --methods ours --seeds 0 1 2 3 4 --samples 53 \
        --target-ours 17 --out results/seeds_ours
    python experiments/motion_control.py --methods ours_fc --seeds 0 1 2 3 4 --samples 108 \
        --target-fc 39 --out results/seeds_fc
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

from diffcloth import distributed, viz
from diffcloth.control import (
    CHECK_EVERY,
    IN_BASKET,
    LABELS,
    METHODS,
    OPTIMIZERS,
    START_NOISE,
    STARTS,
    run_ours,
    run_ours_fc,
    run_point_mass,
)
from diffcloth.control.pictures import write_best_throw
from diffcloth.control.recorder import peak_rss_mb
from diffcloth.envs.basket_throw import BASKET_BOTTOM, CLOTH_SIZE, ThrowTask
from diffcloth.runinfo import machine_info, positive_int, save_json, script_output_dir

__all__ = ["METHODS", "PAPER_TABLE", "main"]

# The paper's Table 3: error (%) and samples (full simulations) to reach it; None = "-".
PAPER_TABLE = {"point_mass": (111, None), "ppo": (432, 10000), "ppo_rllib": (432, 10000),
               "ours": (17, 53), "ours_fc": (39, 108)}
# the methods a run without --methods runs (ppo_rllib needs the rllib extra: named only)
DEFAULT_METHODS = ("point_mass", "ours", "ours_fc", "ppo")


def run_ppo(*args, **kwargs):
    """PPO (:func:`diffcloth.control.ppo.run_ppo`; stable-baselines3, the ``rl`` extra)."""
    from diffcloth.control.ppo import run_ppo as ppo

    return ppo(*args, **kwargs)


def run_ppo_rllib(*args, **kwargs):
    """PPO on Ray RLlib (:func:`diffcloth.control.ppo_rllib.run_ppo_rllib`; the ``rllib``
    extra)."""
    from diffcloth.control.ppo_rllib import run_ppo_rllib as ppo

    return ppo(*args, **kwargs)


# --- pictures ----------------------------------------------------------------------------------
def plot_curves(results: dict, path: Path) -> Path:
    colours = {"point_mass": "tab:gray", "ours": "tab:blue", "ours_fc": "tab:green",
               "ppo": "tab:red", "ppo_rllib": "tab:purple"}

    def paper_mark(axes, name, colour):  # the paper's figure: a star
        paper = PAPER_TABLE[name]
        if paper[1] is not None:
            axes[0].plot([paper[1]], [paper[0]], "*", color=colour, ms=10)

    return viz.plot_progress(results, path, colours=colours, goal=100 * IN_BASKET, decimals=0,
                             ylabel="error (% of the cloth size)", mark=paper_mark,
                             title="best error so far (line), each sample (dots); * the paper")



# --- report ------------------------------------------------------------------------------------
def _fmt(v, spec=".3g"):
    return "-" if v is None else format(v, spec)


def format_table(results: dict) -> str:
    head = ("| method | error % | samples | first in basket | wall s | s/step fwd | "
            "s/step fwd+bwd | fallback steps / bounded zones | intersections (max; checks "
            "hit) | paper error % | paper samples |")
    lines = [head, "|" + "---|" * 11]
    for name in METHODS:
        if name not in results:
            continue
        r = results[name]
        p = PAPER_TABLE[name]
        lines.append(
            f"| {r['label']} | {_fmt(r['best_error'], '.1f')} | {r['samples_to_best']} "
            f"(of {r['samples']}) | {_fmt(r['first_in_basket'], 'd')} | "
            f"{r['wall_time']:.0f} | {_fmt(r['seconds_per_step_forward'], '.2e')} | "
            f"{_fmt(r['seconds_per_step_forward_backward'], '.2e')} | "
            f"{r['fallback_steps']} / {r['bounded_zones']} | {r['intersections_max']}; "
            f"{r['checks_intersected']}/{r['intersection_checks']} | {p[0]} | "
            f"{_fmt(p[1], ',')} |")
    return "\n".join(lines)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), choices=METHODS)
    p.add_argument("--samples", type=positive_int, default=100,
                   help="full simulations for each gradient method (the budget)")
    p.add_argument("--fc-samples", type=positive_int, default=None,
                   help="ours + FC's budget (default: --samples)")
    p.add_argument("--optimizer", default="trust_region", choices=OPTIMIZERS,
                   help="the gradient methods' optimizer: the trust region on the point-mass "
                        "model, or Adam on the clipped gradient (the earlier method)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S",
                   help="run ours and ours + FC once per seed (the start perturbed by seeded "
                        "noise, seed 0 unperturbed; ours + FC's network initialized from it); "
                        "the table: samples to the targets, median over the seeds")
    p.add_argument("--noise", type=float, default=START_NOISE,
                   help="N: the spread of the perturbed start on each force")
    p.add_argument("--target-ours", type=float, default=None, metavar="PERCENT",
                   help="ours stops at the first sample whose error is at or below it")
    p.add_argument("--target-fc", type=float, default=None, metavar="PERCENT",
                   help="ours + FC stops at the first sample whose error is at or below it")
    p.add_argument("--ppo-episodes", type=positive_int, default=300, help="PPO's budget")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the gradient methods' start perturbation (0: none), of the "
                        "network and of PPO")
    p.add_argument("--lr", type=float, default=0.01,
                   help="Adam step of ours (N; --optimizer adam)")
    p.add_argument("--start", default="point_mass", choices=sorted(STARTS),
                   help="start of both gradient methods (ours' forces, ours + FC's base): the "
                        "point-mass plan's per-interval forces, or the forces that carry the "
                        "cloth's weight")
    p.add_argument("--fc-lr", type=float, default=1e-3,
                   help="Adam step of ours + FC (--optimizer adam)")
    p.add_argument("--clip", type=float, default=1.0,
                   help="gradient norm clip (--optimizer adam)")
    p.add_argument("--hidden", type=positive_int, default=64, help="hidden units of the FC")
    p.add_argument("--ppo-envs", type=positive_int, default=1,
                   help="PPO's environments, stepped together as one vector environment "
                        "(diffcloth/BasketThrow-v0's, on --threads torch threads)")
    p.add_argument("--ppo-subprocesses", action="store_true",
                   help="run each of PPO's environments in its own process instead "
                        "(stable-baselines3's SubprocVecEnv, one thread each)")
    p.add_argument("--rllib-env-runners", type=positive_int, default=2,
                   help="ppo_rllib's env runners (Ray workers of one CPU, one environment "
                        "each)")
    p.add_argument("--ppo-max-force", type=float, default=1.0,
                   help="N per corner and axis at PPO's action 1")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    p.add_argument("--gif-every", type=positive_int, default=2,
                   help="frames (40 ms each) between GIF frames")
    p.add_argument("--out", default="results", help="results folder")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="only merge these motion_control.json files (e.g. a run without PPO "
                        "and a PPO run) into --out: one table, one plot of all methods")
    p.add_argument("--quick", action="store_true",
                   help="a 2 s episode (three 0.5 s intervals), few samples, a few PPO "
                        "episodes: the pipeline in about a minute")
    distributed.add_arguments(p, "--seeds runs (each method and seed a task)")
    args = p.parse_args(argv)
    rllib_resume = args.resume and args.methods == ["ppo_rllib"] and args.seeds is None
    if (args.backend == "ray" or args.resume) and args.seeds is None and not rllib_resume:
        p.error("--backend ray and --resume run --seeds (each method and seed a task); "
                "--resume also continues --methods ppo_rllib alone from its checkpoint")
    return args


def merge_runs(paths, out: Path) -> dict:
    """Merge ``motion_control.json`` files: their methods (a later file's method replaces an
    earlier one's), one table and one plot of all; the best throw is the best file's (its
    pictures stay in that file's folder)."""
    runs = []
    for path in paths:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise SystemExit(f"--merge: cannot read '{path}': {e}") from None
        if not isinstance(data, dict) or "methods" not in data or "best_throw" not in data:
            raise SystemExit(f"--merge: '{path}' is not a motion_control.json file")
        runs.append((Path(path), data))
    methods = {}
    for _, data in runs:
        methods.update(data["methods"])
    best_path, best_run = min(runs, key=lambda r: r[1]["best_throw"]["error"])
    memory = next((d["memory"] for _, d in runs if "rss_after_forward_mb" in d["memory"]),
                  runs[0][1]["memory"])
    curves = plot_curves(methods, out / "errors_vs_samples.png")
    payload = {
        "settings": {"merged": [str(p) for p, _ in runs],
                     "runs": {str(p): d["settings"] for p, d in runs}},
        "machine": {str(p): d["machine"] for p, d in runs},
        "wall_time": sum(d["wall_time"] for _, d in runs),
        "memory": memory,
        "methods": methods,
        "paper": runs[0][1]["paper"],
        "best_throw": {**best_run["best_throw"], "folder": str(best_path.parent)},
        "figures": {"errors_vs_samples": curves.name},
    }
    _write_results(out, payload, methods)
    return payload


def _write_results(out, payload: dict, methods) -> None:
    """motion_control.json and motion_control.md (the table, also printed)."""
    save_json(out / "motion_control.json", payload)
    table = format_table(methods)
    (out / "motion_control.md").write_text(
        "# Motion control (paper, Table 3)\n\n" + table + "\n", encoding="utf-8")
    print(table)


def main(argv=None) -> dict:
    args = parse_args(argv)
    out = script_output_dir(args.out)  # fail now rather than after the run
    if args.merge:
        return merge_runs(args.merge, out)
    torch.set_num_threads(args.threads)
    task_kw = {}
    samples, ppo_episodes, gif_every = args.samples, args.ppo_episodes, args.gif_every
    if args.quick:
        task_kw = {"num_steps": 200, "interval_steps": 50}
        samples, ppo_episodes, gif_every = min(samples, 5), min(ppo_episodes, 4), 5
    fc_samples = samples if args.fc_samples is None or args.quick else args.fc_samples
    task = ThrowTask(**task_kw)
    if args.seeds is not None:
        return run_seeds(args, task, samples, fc_samples, out, task_kw)
    t0 = time.perf_counter()
    results, recs, memory = {}, {}, {}
    log = lambda s: print(s, flush=True)  # noqa: E731
    for name in [m for m in METHODS if m in args.methods]:
        if name == "point_mass":
            results[name], recs[name] = run_point_mass(task, log)
        elif name == "ours":
            results[name], recs[name] = run_ours(task, samples, args.lr, args.clip, log,
                                                 memory, start=args.start, seed=args.seed,
                                                 noise=args.noise, optimizer=args.optimizer,
                                                 target=args.target_ours)
        elif name == "ours_fc":
            results[name], recs[name] = run_ours_fc(task, fc_samples, args.fc_lr, args.clip,
                                                    args.hidden, args.seed, log, args.start,
                                                    optimizer=args.optimizer,
                                                    target=args.target_fc, noise=args.noise)
        elif name == "ppo":
            results[name], recs[name] = run_ppo(task, ppo_episodes, args.seed,
                                                args.ppo_max_force, log, envs=args.ppo_envs,
                                                log_every=10 if ppo_episodes < 2000 else 100,
                                                subprocesses=args.ppo_subprocesses)
        elif name == "ppo_rllib":
            results[name], recs[name] = run_ppo_rllib(
                task, ppo_episodes, args.seed, args.ppo_max_force, log,
                env_runners=args.rllib_env_runners,
                log_every=10 if ppo_episodes < 2000 else 100, address=args.address,
                checkpoint=out / "ppo_rllib_checkpoint", resume=args.resume)
    best_name = min(results, key=lambda k: results[k]["best_error"])
    best = write_best_throw(task, best_name, recs[best_name].best.corner_forces, out,
                            gif_every, log)
    for name, rec in recs.items():
        results[name]["best_corner_forces"] = _interval_forces(task, rec.best.corner_forces)
    curves = plot_curves(results, out / "errors_vs_samples.png")
    payload = {
        "settings": {"quick": args.quick, "methods": list(results), "samples": samples,
                     "fc_samples": fc_samples, "optimizer": args.optimizer,
                     "target_ours": args.target_ours, "target_fc": args.target_fc,
                     "ppo_episodes": ppo_episodes, "ppo_envs": args.ppo_envs,
                     "ppo_subprocesses": args.ppo_subprocesses,
                     "rllib_env_runners": args.rllib_env_runners,
                     "seed": args.seed, "noise": args.noise, "lr": args.lr,
                     "fc_lr": args.fc_lr, "clip": args.clip, "hidden": args.hidden,
                     "threads": args.threads, "dt": task.sim.dt, "num_steps": task.num_steps,
                     "interval_steps": task.interval_steps, "intervals": task.intervals,
                     "resolution": task.resolution, "cloth_mass": task.total_mass,
                     "goal": list(BASKET_BOTTOM), "cloth_size": CLOTH_SIZE,
                     "check_every": CHECK_EVERY},
        "machine": machine_info(),
        "wall_time": time.perf_counter() - t0,
        "memory": {**memory, "peak_rss_mb": peak_rss_mb()} if memory else {
            "peak_rss_mb": peak_rss_mb()},
        "methods": results,
        "paper": {k: {"error": v[0], "samples": v[1]} for k, v in PAPER_TABLE.items()},
        "best_throw": best,
        "figures": {"errors_vs_samples": curves.name},
    }
    _write_results(out, payload, results)
    print(f"wall time {payload['wall_time']:.0f} s; wrote {out / 'motion_control.json'}")
    return payload


# --- several seeds: samples to the target ------------------------------------------------------
SEED_METHODS = ("ours", "ours_fc")


def seed_summary(entry: dict) -> dict:
    """The median over the seeds of ``entry["seeds"]`` (one result per seed): of the samples
    to the target (a seed that did not reach it counts as more than its budget; the median is
    ``None`` when the middle seed did not reach it) and of the best error."""
    runs = list(entry["seeds"].values())
    to = [math.inf if r["samples_to_target"] is None else r["samples_to_target"] for r in runs]
    med = statistics.median(to) if to else math.inf
    return {"samples_to_target": {k: r["samples_to_target"] for k, r in entry["seeds"].items()},
            "median_samples_to_target": None if math.isinf(med) else med,
            "reached": sum(not math.isinf(t) for t in to),
            "best_error": {k: r["best_error"] for k, r in entry["seeds"].items()},
            "median_best_error": statistics.median(r["best_error"] for r in runs)
            if runs else None,
            "samples_run": sum(r["samples"] for r in runs),
            "wall_time": sum(r["wall_time"] for r in runs)}


def format_seed_table(methods: dict) -> str:
    head = ("| method | optimizer | target % | budget | samples to target, per seed | median "
            "| best error %, per seed | median best % | samples run | wall s | paper |")
    lines = [head, "|" + "---|" * 11]
    for name in SEED_METHODS:
        if name not in methods:
            continue
        e = methods[name]
        s = seed_summary(e)
        budget = e["budget"]
        per = ", ".join(f"{k}: {'>' + str(budget) if v is None else v}"
                        for k, v in s["samples_to_target"].items())
        best = ", ".join(f"{k}: {v:.1f}" for k, v in s["best_error"].items())
        med = s["median_samples_to_target"]
        p = PAPER_TABLE[name]
        lines.append(
            f"| {LABELS[name]} | {e['optimizer']} | {_fmt(e['target'], 'g')} | {budget} | "
            f"{per} | {'>' + str(budget) if med is None else format(med, 'g')} | {best} | "
            f"{_fmt(s['median_best_error'], '.1f')} | {s['samples_run']} | "
            f"{s['wall_time']:.0f} | {p[0]}% in {p[1]} |")
    return "\n".join(lines)


def _seed_job(job: dict) -> dict:
    """One method and seed of ``--seeds`` (a task of its own): the method's result."""
    args, name, seed = job["args"], job["name"], job["seed"]
    torch.set_num_threads(args.threads)
    task = job["task"] if "task" in job else ThrowTask(**job["task_kw"])
    log = job.get("log") or (lambda s: None)
    log(f"--- {name}, seed {seed} (budget {job['budget']}, target {job['target']})")
    if name == "ours":
        res, _ = run_ours(task, job["budget"], args.lr, args.clip, log, start=args.start,
                          seed=seed, noise=args.noise, optimizer=args.optimizer,
                          target=job["target"])
    else:
        res, _ = run_ours_fc(task, job["budget"], args.fc_lr, args.clip, args.hidden, seed,
                             log, args.start, optimizer=args.optimizer, target=job["target"],
                             noise=args.noise)
    return res


def _finished_seeds(args, path: Path, settings: dict) -> dict:
    """``--resume``: ``{(method, seed): result}`` of the runs in ``path``."""
    try:
        data = distributed.read_partial(path, settings)
    except ValueError as e:
        raise SystemExit(f"motion_control.py: error: {e}") from None
    done = {(name, int(seed)): res for name, entry in (data or {}).get("methods", {}).items()
            for seed, res in entry.get("seeds", {}).items()}
    print(f"--resume: {len(done)} finished", flush=True)
    return done


def run_seeds(args, task: ThrowTask, samples: int, fc_samples: int, out: Path,
              task_kw: dict | None = None) -> dict:
    """``--seeds``: ours and ours + FC (those of ``--methods``) once per seed, each stopping at
    its target; ``motion_control_seeds.json`` and ``.md`` rewritten after every run. With
    ``--backend ray`` each method and seed is a Ray task; ``--resume`` skips the runs in
    ``--out``'s JSON."""
    t0 = time.perf_counter()
    log = lambda s: print(s, flush=True)  # noqa: E731
    payload = {
        "settings": {"quick": args.quick, "seeds": args.seeds, "optimizer": args.optimizer,
                     "samples": samples, "fc_samples": fc_samples, "noise": args.noise,
                     "target_ours": args.target_ours, "target_fc": args.target_fc,
                     "start": args.start, "hidden": args.hidden, "lr": args.lr,
                     "fc_lr": args.fc_lr, "clip": args.clip, "num_steps": task.num_steps,
                     "interval_steps": task.interval_steps},
        "threads": torch.get_num_threads(),
        "machine": machine_info(),
        "methods": {},
        "paper": {k: {"error": v[0], "samples": v[1]} for k, v in PAPER_TABLE.items()},
    }
    jobs = []
    for name in [m for m in SEED_METHODS if m in args.methods]:
        target = args.target_ours if name == "ours" else args.target_fc
        budget = samples if name == "ours" else fc_samples
        payload["methods"][name] = {"optimizer": args.optimizer, "target": target,
                                    "budget": budget, "seeds": {}}
        jobs += [dict(name=name, seed=seed, target=target, budget=budget) for seed in args.seeds]
    settings = {k: v for k, v in payload["settings"].items() if k != "seeds"}
    done = (_finished_seeds(args, out / "motion_control_seeds.json", settings) if args.resume
            else {})
    runs = {}

    def finished(job, res):
        name, seed = job["name"], job["seed"]
        runs[name, seed] = res
        for m, entry in payload["methods"].items():  # in the plan's order, whatever the end's
            entry["seeds"] = {str(s): runs[m, s] for s in args.seeds if (m, s) in runs}
            if entry["seeds"]:
                entry.update(seed_summary(entry))
        payload["wall_time"] = time.perf_counter() - t0
        save_json(out / "motion_control_seeds.json", payload)
        table = format_seed_table(payload["methods"])
        (out / "motion_control_seeds.md").write_text(
            "# Motion control (paper, Table 3): samples to the target over seeds\n\n"
            + table + "\n", encoding="utf-8")
        log(f"{name} seed {seed}: samples to target {res['samples_to_target']}, best "
            f"{res['best_error']:.1f}% in {res['samples']} samples")

    for j in jobs:
        if (j["name"], j["seed"]) in done:
            finished(j, done[j["name"], j["seed"]])
    todo = [j for j in jobs if (j["name"], j["seed"]) not in done]
    if args.backend == "ray":
        tasks = [dict(j, args=args, task_kw=task_kw or {}) for j in todo]
        try:
            distributed.run_tasks(_seed_job, tasks,
                                  [f"{LABELS[j['name']]}, seed {j['seed']}" for j in todo],
                                  threads=args.threads, address=args.address,
                                  max_retries=args.max_retries,
                                  on_result=lambda i, res: finished(todo[i], res))
        except distributed.TaskError as e:
            raise SystemExit(f"motion_control.py: error: {e} (the finished runs are in "
                             f"{out / 'motion_control_seeds.json'}; --resume runs the rest)"
                             ) from None
    else:
        for j in todo:
            finished(j, _seed_job(dict(j, args=args, task=task, log=log)))
    print(format_seed_table(payload["methods"]))
    print(f"wall time {time.perf_counter() - t0:.0f} s; wrote "
          f"{out / 'motion_control_seeds.json'}")
    return payload


def _interval_forces(task: ThrowTask, forces: torch.Tensor):
    """The recorded per-step corner forces as per-interval lists where they are constant over
    each interval (ours, ours + FC, PPO), else ``None`` (the point mass's change every step)."""
    k = task.intervals
    f = forces[: k * task.interval_steps].reshape(k, task.interval_steps, 4, 3)
    if bool((f == f[:, :1]).all()):
        return f[:, 0].tolist()
    return None


if __name__ == "__main__":
    main(sys.argv[1:])
