"""Cloth folding: fold a cloth in half on a table, corners on corners, by two of its corners.

The task is :class:`diffcloth.tasks.fold.FoldTask`: a 0.5 m square cloth (32x32 cells,
gray-interlock) lies flat on a table (a box obstacle, friction 0.3; cloth-cloth 0.6,
self-collision on) at the repulsion's equilibrium; a handle holds the two corners of the edge
``y = 0.25`` for the first 2 s (200 steps of 0.01 s) along targets given per step, then lets
go, and the cloth settles until 3 s (300 steps).

**The mirror target and the fold error.** The fold line is ``y = 0`` (grid row ``j = 16``).
Vertex ``(i, j)`` of the moving half (``j > 16``) has as target the final position of vertex
``(i, 32 - j)`` of the fixed half (``j < 16``), its mirror image across the fold line, raised
by one repulsion thickness (1 mm along z, where the upper layer rests on the lower one). The
fold error is the mean distance of the moving half's vertices to their targets at the end,
in % of the cloth's size (0.5 m).

**Parameters.** Each corner's target is the semicircle lift (the corner turned about the fold
line on a half circle, smoothstep-timed, from rest to rest) plus a cubic Hermite offset spline
through 4 keyframe offsets per corner (at 0.5, 1, 1.5, 2 s; zero at 0 s; zero velocity at both
ends): ``(4, 2, 3)`` = 24 numbers in metres; zero is the scripted fold.

**Loss.** The mean squared distance of the moving half to its targets over the size squared,
plus the final kinetic energy over ``M g size`` (M the cloth's mass): the cloth must be folded
and at rest.

**Methods** (the same parameters, the same start, ``--start``: ``scripted``, zero, the
default, or ``half``, the fold that goes half-way (:meth:`FoldTask.start_parameters`); one full
simulation = one sample):

* ``scripted``: the semicircle lift itself (one sample).
* ``ours``: gradient descent through the simulator on the loss's exact gradient through all
  300 steps (a gradient sample is a forward with the tape plus the backward):
  ``--optimizer ngd`` (default) steps ``--step`` metres along the normalized gradient from the
  best parameters so far and halves the step after a sample worse than the best;
  ``--optimizer adam`` is Adam (``--lr``).
* ``cmaes``: CMA-ES (the ``cma`` package) on the loss, ``--sigma`` metres, its default
  population (13 for 24 parameters).
* ``--horizons K ...``: ours again with truncated backpropagation
  (``Simulator.rollout(gradient_horizon=K)``'s cut: the state detached every K steps),
  reported as ``ours_hK``.

Every episode counts the edge-triangle intersections (``Simulator.intersections``) every 10
steps and at the end. Writes ``fold.json`` (settings, machine, threads, per method the curve
and totals, the goals, the figures), ``fold.md`` (the table), ``errors_vs_samples.png``,
``best_fold_filmstrip.png`` and ``best_fold.gif`` (drawn by :mod:`diffcloth.viz`) into ``--out``
(default ``results/fold``); ``fold.json`` and ``fold.md`` after every sample too, so a run cut
short keeps its samples. ``--resolution``, ``--steps``, ``--fold-steps`` and ``--keyframes``
change the task (docs/fold.md reports a 16x16 run).

``--jobs N`` runs the methods side by side, each in its own process of this script (into
``OUT/parts/METHOD``, at most N at once), and merges their results into ``OUT`` (the best fold's
pictures from re-simulating its parameters); ``--merge DIR ...`` merges runs made apart.

Examples::

    python experiments/fold.py --quick
    python experiments/fold.py --samples 20 --cma-samples 60 --horizons 150
    python experiments/fold.py --jobs 2 --samples 15 --cma-samples 26
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch

import diffcloth as dc
from diffcloth import viz
from diffcloth.runinfo import (
    machine_info,
    nonnegative_float,
    output_dir,
    positive_float,
    positive_int,
    save_json,
    script_output_dir,
)
from diffcloth.tasks.fold import (
    FOLD_STEPS,
    KEYFRAMES,
    NUM_STEPS,
    RESOLUTION,
    STARTS,
    FoldTask,
)

METHODS = ("scripted", "ours", "cmaes")
GOAL_ERROR = 2.0  # %
CHECK_EVERY = 10  # steps between intersection checks


@dataclass
class Episode:
    """One full simulation: the loss and error of its end state and what its steps reported."""

    loss: torch.Tensor
    error: float  # fraction of the size
    kinetic_energy: float  # J, at the end
    max_speed: float  # m/s, at the end
    fixed_drift: float  # m
    forward_seconds: float
    backward_seconds: float = 0.0
    intersections_max: int = 0
    intersection_checks: int = 0
    checks_intersected: int = 0
    fallback_steps: int = 0
    newton_iterations: int = 0
    gradient_growth: float | None = None
    frames: list = field(default_factory=list)

    def stats(self) -> dict:
        return {k: getattr(self, k) for k in (
            "kinetic_energy", "max_speed", "fixed_drift", "forward_seconds",
            "backward_seconds", "intersections_max", "intersection_checks",
            "checks_intersected", "fallback_steps", "newton_iterations", "gradient_growth")}


def run_episode(task: FoldTask, params: torch.Tensor, gradient_horizon: int | None = None,
                check_every: int = CHECK_EVERY, ke_weight: float = 1.0) -> Episode:
    """Simulate the fold of ``params`` ``(K, 2, 3)`` (taped where they require grad), keeping
    a frame every ``frame_steps`` steps. ``gradient_horizon``: the state is cut from the graph
    every that many steps, as ``Simulator.rollout(gradient_horizon=...)`` cuts it."""
    sim = task.sim
    targets = task.targets(params)
    state = sim.reset()
    frames = [state.x.detach().clone()]
    c = dict(intersections_max=0, intersection_checks=0, checks_intersected=0,
             fallback_steps=0, newton_iterations=0)
    check_s = 0.0
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fallbacks are counted instead
        for k in range(task.num_steps):
            control = dc.Control(handle_targets=targets[k]) if k < task.fold_steps else None
            state = sim.step(state, control)
            c["fallback_steps"] += int(state.status.fallback)
            c["newton_iterations"] += state.status.newton_iterations
            if (gradient_horizon is not None and (k + 1) % gradient_horizon == 0
                    and k + 1 < task.num_steps):
                state = dataclasses.replace(state, x=state.x.detach(), v=state.v.detach())
            if check_every and ((k + 1) % check_every == 0 or k + 1 == task.num_steps):
                c0 = time.perf_counter()
                hits = len(sim.intersections(state))
                check_s += time.perf_counter() - c0
                c["intersection_checks"] += 1
                c["checks_intersected"] += int(hits > 0)
                c["intersections_max"] = max(c["intersections_max"], hits)
            if (k + 1) % task.scene.frame_steps == 0:
                frames.append(state.x.detach().clone())
    x, v = state.x, state.v
    return Episode(loss=task.loss(x, v, ke_weight), error=task.error(x),
                   kinetic_energy=float(task.kinetic_energy(v.detach())),
                   max_speed=float(v.detach().norm(dim=1).max()),
                   fixed_drift=task.fixed_drift(x),
                   forward_seconds=time.perf_counter() - t0 - check_s, frames=frames, **c)


class Recorder:
    """The learning curve and totals of one method; keeps its best episode and parameters.
    ``on_add(recorder)`` is called after each sample (the report written as it goes)."""

    def __init__(self, name: str, label: str, on_add=None):
        self.name, self.label, self.on_add = name, label, on_add
        self.t0 = time.perf_counter()
        self.curve: list[dict] = []
        self.best: Episode | None = None
        self.best_params = None
        self.best_sample = 0

    def add(self, ep: Episode, params: torch.Tensor, log=print, **extra) -> dict:
        sample = len(self.curve) + 1
        if self.best is None or ep.error < self.best.error:
            self.best, self.best_sample = ep, sample
            self.best_params = params.detach().clone()
        row = {"sample": sample, "error": 100 * ep.error, "best": 100 * self.best.error,
               "loss": float(ep.loss.detach()), "wall": time.perf_counter() - self.t0,
               **ep.stats(), **extra}
        self.curve.append(row)
        log(f"{self.name} sample {sample}: error {row['error']:.2f}% (best {row['best']:.2f}%)"
            f", KE {ep.kinetic_energy:.1e} J, intersections {ep.intersections_max}, "
            f"{ep.forward_seconds:.1f} s + {ep.backward_seconds:.1f} s"
            + "".join(f", {k} {v:.3g}" for k, v in extra.items() if isinstance(v, float)))
        if self.on_add is not None:
            self.on_add(self)
        return row

    def result(self, **extra) -> dict:
        c = self.curve
        first = next((r["sample"] for r in c if r["error"] <= GOAL_ERROR), None)
        grad = [r for r in c if r["backward_seconds"] > 0]
        fwd = [r for r in c if r["backward_seconds"] == 0]
        mean = lambda rows, k: (sum(r[k] for r in rows) / len(rows)) if rows else None  # noqa: E731
        b = self.best
        return {"label": self.label, "best_error": 100 * b.error, "samples_to_best":
                self.best_sample, "samples": len(c), f"samples_to_{GOAL_ERROR:g}pct": first,
                "wall_time": c[-1]["wall"],
                "forward_seconds_per_sample": mean(fwd, "forward_seconds"),
                "gradient_sample_forward_seconds": mean(grad, "forward_seconds"),
                "gradient_sample_backward_seconds": mean(grad, "backward_seconds"),
                "intersections_max": max(r["intersections_max"] for r in c),
                "intersection_checks": sum(r["intersection_checks"] for r in c),
                "checks_intersected": sum(r["checks_intersected"] for r in c),
                "fallback_steps": sum(r["fallback_steps"] for r in c),
                "best_episode": {"error": 100 * b.error, **b.stats()},
                "best_parameters": self.best_params.tolist(), "curve": c, **extra}


# --- the methods -------------------------------------------------------------------------------
def run_scripted(task: FoldTask, log=print, on_add=None) -> Recorder:
    rec = Recorder("scripted", "scripted fold (semicircle)", on_add)
    p = task.zero_parameters()
    with torch.no_grad():
        rec.add(run_episode(task, p), p, log)
    return rec


def start_point(task: FoldTask, start: str = "scripted", perturb: float = 0.0,
                seed: int = 0) -> torch.Tensor:
    """Where ours and CMA-ES start: :meth:`FoldTask.start_parameters` plus, with ``perturb``
    > 0, a normal offset of that standard deviation (m) per parameter drawn with ``seed``."""
    p = task.start_parameters(start)
    if perturb > 0:
        g = torch.Generator().manual_seed(seed)
        p = p + perturb * torch.randn(p.shape, generator=g, dtype=p.dtype)
    return p


def _reached(rec: Recorder, stop_at: float | None) -> bool:
    return stop_at is not None and 100 * rec.best.error <= stop_at


def run_ours(task: FoldTask, samples: int, optimizer: str, step: float, lr: float,
             horizon: int | None = None, log=print, on_add=None, backtrack: bool = False, *,
             x0: torch.Tensor, stop_at: float | None = None) -> Recorder:
    """Gradient descent on the loss through the simulator (see the module's text), from
    ``x0`` (:func:`start_point`), at most ``samples`` simulations, stopping once the best
    fold error is at most ``stop_at`` (%)."""
    name = "ours" if horizon is None else f"ours_h{horizon}"
    label = "ours" if horizon is None else f"ours, gradient_horizon={horizon}"
    rec = Recorder(name, label, on_add)
    p = x0.clone().requires_grad_(True)
    adam = torch.optim.Adam([p], lr=lr) if optimizer == "adam" else None
    best = (math.inf, None, None)  # loss, parameters, gradient
    for _ in range(samples):
        ep = run_episode(task, p, gradient_horizon=horizon)
        loss = float(ep.loss.detach())
        t0 = time.perf_counter()
        p.grad = None
        if ep.loss.requires_grad:  # a truncated gradient can miss the handle's steps
            ep.loss.backward()
        ep.backward_seconds = time.perf_counter() - t0
        ep.gradient_growth = task.sim.gradient_monitor.growth
        ep.loss = ep.loss.detach()
        g = torch.zeros_like(p) if p.grad is None else p.grad.detach().clone()
        extra = {"step": step} if adam is None else {"lr": adam.param_groups[0]["lr"]}
        rec.add(ep, p, log, grad_norm=float(g.norm()), **extra)
        if _reached(rec, stop_at):
            break
        with torch.no_grad():
            if adam is not None and not backtrack:
                adam.step()
                continue
            if loss < best[0]:
                best = (loss, p.detach().clone(), g)
            elif adam is not None:
                for group in adam.param_groups:  # worse: back to the best, half the step
                    group["lr"] /= 2
            else:
                step /= 2  # worse than the best: halve the step, from the best
            gb = best[2]
            if adam is not None:  # on from the best, along its gradient
                p.copy_(best[1])
                p.grad = gb.clone()
                adam.step()
                continue
            p.copy_(best[1] - step * gb / gb.norm().clamp_min(1e-300))
    return rec


def run_cmaes(task: FoldTask, samples: int, sigma: float, seed: int, popsize: int | None,
              log=print, on_add=None, *, x0: torch.Tensor,
              stop_at: float | None = None) -> Recorder:
    """CMA-ES on the loss, from ``x0`` (:func:`start_point`), at most ``samples``
    simulations, stopping once the best fold error is at most ``stop_at`` (%)."""
    import cma

    rec = Recorder("cmaes", "CMA-ES", on_add)
    shape = x0.shape
    opts = {"seed": seed + 1, "verbose": -9, "maxfevals": samples}
    if popsize is not None:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(x0.reshape(-1).numpy(), sigma, opts)
    while len(rec.curve) < samples:
        xs = es.ask()
        fs = []
        for x in xs[: samples - len(rec.curve)]:
            p = torch.tensor(x, dtype=torch.float64).reshape(shape)
            with torch.no_grad():
                ep = run_episode(task, p)
            rec.add(ep, p, log, sigma=float(es.sigma))
            fs.append(float(ep.loss))
            if _reached(rec, stop_at):
                return rec
        if len(fs) < len(xs):
            break
        es.tell(xs, fs)
    return rec


# --- pictures ----------------------------------------------------------------------------------
COLOURS = {"scripted": "tab:gray", "ours": "tab:blue", "cmaes": "tab:red"}  # ours_hK: the cycle


def plot_curves(results: dict, path: Path) -> Path:
    return viz.plot_progress(results, path, colours=COLOURS, goal=GOAL_ERROR, decimals=2,
                             ylabel="fold error (% of the cloth size)",
                             title="best so far (line), each sample (dots); dashed: 2%")


PANELS = (0, 0.2, 0.35, 0.5, 0.6, 0.75, 1.0)  # the filmstrip's frames, fractions of the episode


def write_best_fold(task: FoldTask, frames, label: str, error: float, out: Path,
                    gif_every: int) -> dict:
    """The best fold's filmstrip (side view along y and 3-D panels) and GIF, drawn by
    :func:`diffcloth.viz.save_filmstrip` and :func:`diffcloth.viz.save_side_gif`."""
    last = len(frames) - 1
    panels = sorted({min(last, round(f * last)) for f in PANELS})
    com = torch.stack([(task.masses[:, None] * x).sum(0) / task.total_mass for x in frames])
    ft = task.scene.frame_time
    strip = viz.save_filmstrip(out / "best_fold_filmstrip.png", task.sim, frames, panels, com,
                               ft, f"best fold: {label}, error {100 * error:.2f}%", side="y",
                               headroom=0.6 * task.size)
    gif = viz.save_side_gif(out / "best_fold.gif", task.sim, frames, ft, label, gif_every,
                            side="y", headroom=0.6 * task.size)
    return {"best_fold_filmstrip": strip.name, "best_fold_gif": gif.name}


# --- report ------------------------------------------------------------------------------------
def _fmt(v, spec=".3g"):
    return "-" if v is None else format(v, spec)


def format_table(results: dict) -> str:
    lines = ["| method | fold error % | samples (to best; to <= 2%) | wall s | s per sample "
             "(fwd; fwd + bwd) | intersections (max; checks hit / checks) | final KE J | "
             "fixed half drift mm |", "|" + "---|" * 8]
    for r in results.values():
        b = r["best_episode"]
        fb = (f"{_fmt(r['gradient_sample_forward_seconds'], '.1f')} + "
              f"{_fmt(r['gradient_sample_backward_seconds'], '.1f')}"
              if r["gradient_sample_forward_seconds"] else "-")
        lines.append(
            f"| {r['label']} | {r['best_error']:.2f} | {r['samples_to_best']} of "
            f"{r['samples']}; {_fmt(r[f'samples_to_{GOAL_ERROR:g}pct'], 'd')} | "
            f"{r['wall_time']:.0f} | {_fmt(r['forward_seconds_per_sample'], '.1f')}; {fb} | "
            f"{r['intersections_max']}; {r['checks_intersected']} / "
            f"{r['intersection_checks']} | {b['kinetic_energy']:.1e} | "
            f"{1e3 * b['fixed_drift']:.1f} |")
    return "\n".join(lines)


def goals(results: dict) -> dict:
    """Ours within 2% in at most 100 samples and in at most a third of CMA-ES's samples to
    the same error; the same ratio at the error CMA-ES reached (its samples to its best over
    ours' first sample at or under it); no intersection in any episode."""
    key = f"samples_to_{GOAL_ERROR:g}pct"
    ours = results.get("ours", {}).get(key)
    out = {"ours_samples_to_2pct": ours, "ours_within_100": ours is not None and ours <= 100}
    if "cmaes" in results:
        c = results["cmaes"]
        cma_s = c[key]
        out["cmaes_samples_to_2pct"] = cma_s
        out["cmaes_samples"] = c["samples"]
        # a CMA-ES run that never got there needs more than its budget
        need = cma_s if cma_s is not None else c["samples"] + 1
        out["ratio_at_least"] = None if ours is None else need / ours
        out["ratio_3x"] = ours is not None and need >= 3 * ours
        # the same comparison at the error CMA-ES reached: ours' samples to CMA-ES's best
        if "ours" in results:
            level = c["best_error"]
            first = next((r["sample"] for r in results["ours"]["curve"]
                          if r["error"] <= level), None)
            out["cmaes_best_error"] = level
            out["cmaes_samples_to_best"] = c["samples_to_best"]
            out["ours_samples_to_cmaes_best"] = first
            out["ratio_at_cmaes_best"] = (None if first is None
                                          else c["samples_to_best"] / first)
    out["zero_intersections"] = all(r["intersections_max"] == 0 for r in results.values())
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--resolution", type=positive_int, default=RESOLUTION,
                   help="cells per side of the cloth (even)")
    p.add_argument("--steps", type=positive_int, default=NUM_STEPS, help="steps of 0.01 s")
    p.add_argument("--fold-steps", type=positive_int, default=FOLD_STEPS,
                   help="steps the handle holds the corners")
    p.add_argument("--keyframes", type=positive_int, default=KEYFRAMES,
                   help="keyframe offsets per corner")
    p.add_argument("--samples", type=positive_int, default=20, help="ours' simulations")
    p.add_argument("--cma-samples", type=positive_int, default=60, help="CMA-ES's simulations")
    p.add_argument("--horizons", type=positive_int, nargs="*", default=[],
                   help="gradient horizons K: ours again with truncated backpropagation")
    p.add_argument("--horizon-samples", type=positive_int, default=None,
                   help="simulations of each truncated run (default: --samples)")
    p.add_argument("--start", default="scripted", choices=STARTS,
                   help="where ours and CMA-ES start: the scripted fold (zero) or the fold "
                        "that goes half-way")
    p.add_argument("--optimizer", default="ngd", choices=("ngd", "adam"))
    p.add_argument("--backtrack", action="store_true",
                   help="adam: after a sample worse than the best, on from the best with the "
                        "step halved (ngd always does)")
    p.add_argument("--step", type=positive_float, default=0.05,
                   help="ngd: the first step along the normalized gradient (m)")
    p.add_argument("--lr", type=positive_float, default=0.01,
                   help="adam: its step (m)")
    p.add_argument("--sigma", type=positive_float, default=0.02, help="CMA-ES sigma0 (m)")
    p.add_argument("--popsize", type=positive_int, default=None, help="CMA-ES population")
    p.add_argument("--seed", type=int, default=0,
                   help="CMA-ES's seed, and the start offset's (--perturb)")
    p.add_argument("--perturb", type=nonnegative_float, default=None, metavar="M",
                   help="a normal offset of this standard deviation (m) added to the start of "
                        "ours and CMA-ES, drawn with --seed (default: 0; with --seeds 0.001)")
    p.add_argument("--stop-at", type=positive_float, default=None, metavar="PERCENT",
                   help="stop each method once its best fold error is at most this (default: "
                        "run the budget; with --seeds 2)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S",
                   help="ours and CMA-ES (those of --methods) once per seed, each from the "
                        "start plus the seed's --perturb offset and stopping at --stop-at: "
                        "fold_seeds.json, the samples to the error, median over the seeds")
    p.add_argument("--resume", action="store_true",
                   help="--seeds: keep the runs of OUT/seeds/ that finished with the same "
                        "settings")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    p.add_argument("--gif-every", type=positive_int, default=2, help="frames per GIF frame")
    p.add_argument("--out", default="results/fold", help="results folder")
    p.add_argument("--jobs", type=positive_int, default=1,
                   help="methods run side by side, each in its own process (into "
                        "OUT/parts/METHOD), merged into OUT at the end")
    p.add_argument("--merge", nargs="+", metavar="DIR", default=None,
                   help="merge the results folders of runs made apart (one task, different "
                        "methods) into --out, and draw the pictures; runs nothing else")
    p.add_argument("--no-figures", action="store_true",
                   help="write fold.json and fold.md only (the parts of --jobs)")
    p.add_argument("--quick", action="store_true",
                   help="8x8 cloth, 60 steps, 3 samples per method: the pipeline in seconds")
    return p.parse_args(argv)


def write_report(args, task: FoldTask, results: dict, best: tuple, out: Path, wall: float,
                 final: bool, plots: bool = True, **settings) -> dict:
    """Writes ``fold.json`` and ``fold.md`` of the methods' ``results`` (name: the
    :meth:`Recorder.result` dict), with ``plots`` their curves, with ``final`` the best fold's
    filmstrip and GIF too; ``best`` is ``(method name, Episode)``, the best episode with its
    frames."""
    figures = {}
    if plots or final:
        figures["errors_vs_samples"] = plot_curves(results, out / "errors_vs_samples.png").name
    best_name, ep = best
    if final:
        figures.update(write_best_fold(task, ep.frames, results[best_name]["label"], ep.error,
                                       out, args.gif_every))
    table = format_table(results)
    g = goals(results)
    payload = {
        "settings": {**{k: v for k, v in vars(args).items() if k not in ("out", "merge")},
                     **settings, "resolution": task.resolution, "num_steps": task.num_steps,
                     "fold_steps": task.fold_steps, "keyframes": task.keyframes,
                     "dt": task.sim.dt, "size": task.size, "cloth_mass": task.total_mass,
                     "check_every": CHECK_EVERY},
        "machine": machine_info(), "threads": torch.get_num_threads(),
        "wall_time": wall, "complete": final, "methods": results,
        "goals": g, "best_fold": {"method": best_name, "error": 100 * ep.error,
                                  **ep.stats()},
        "figures": figures, "table": table,
    }
    save_json(out / "fold.json", payload)
    (out / "fold.md").write_text("# Cloth folding\n\n" + table + "\n\ngoals: " + ", ".join(
        f"{k} {v}" for k, v in g.items()) + "\n", encoding="utf-8")
    return payload


def report_recorders(args, task: FoldTask, recs: dict, out: Path, t0: float, final: bool,
                     plots: bool = True, **settings) -> dict:
    """:func:`write_report` of the recorders of this process."""
    results = {k: r.result() for k, r in recs.items()}
    best_name = min(recs, key=lambda k: recs[k].best.error)
    return write_report(args, task, results, (best_name, recs[best_name].best), out,
                        time.perf_counter() - t0, final, plots, **settings)


# --- methods side by side: one process each, merged -----------------------------------------
TASK_SETTINGS = ("resolution", "num_steps", "fold_steps", "keyframes", "start")


def part_arguments(args, method: str, out: Path) -> list[str]:
    """The command line of one method's own process (every setting of ``args``)."""
    a = ["--methods", method, "--out", str(out), "--resolution", str(args.resolution),
         "--steps", str(args.steps), "--fold-steps", str(args.fold_steps),
         "--keyframes", str(args.keyframes), "--samples", str(args.samples),
         "--cma-samples", str(args.cma_samples), "--start", args.start,
         "--optimizer", args.optimizer, *(["--backtrack"] if args.backtrack else []),
         "--step", repr(args.step), "--lr", repr(args.lr),
         "--sigma", repr(args.sigma), "--seed", str(args.seed), "--threads", str(args.threads),
         "--gif-every", str(args.gif_every), "--no-figures"]
    if args.perturb is not None:
        a += ["--perturb", repr(args.perturb)]
    if args.stop_at is not None:
        a += ["--stop-at", repr(args.stop_at)]
    if args.horizons and method == "ours":
        a += ["--horizons", *map(str, args.horizons)]
    if args.horizon_samples is not None:
        a += ["--horizon-samples", str(args.horizon_samples)]
    if args.popsize is not None:
        a += ["--popsize", str(args.popsize)]
    if args.quick:
        a.append("--quick")
    return a


def run_parts(args, out: Path) -> list[Path]:
    """Runs each method of ``args.methods`` as its own process of this script, ``args.jobs``
    at a time, into ``out/parts/<method>``; returns the part folders that finished."""
    from concurrent.futures import ThreadPoolExecutor

    methods = [m for m in METHODS if m in args.methods]
    folders = {m: out / "parts" / m for m in methods}

    def run(m):
        cmd = [sys.executable, str(Path(__file__).resolve()), *part_arguments(args, m,
                                                                              folders[m])]
        return m, subprocess.run(cmd, check=False).returncode

    with ThreadPoolExecutor(args.jobs) as pool:
        codes = dict(pool.map(run, methods))
    failed = [f"{m} (exit status {c})" for m, c in codes.items() if c != 0]
    done = [folders[m] for m in methods if codes[m] == 0]
    if failed:
        print(f"fold.py: these methods failed: {', '.join(failed)}; merging the others",
              file=sys.stderr)
    return done


def merge_parts(args, folders: list[Path], out: Path, wall: float | None = None) -> dict:
    """Merges the ``fold.json`` of runs made apart (the same task, different methods) into
    one report in ``out``; the best fold's pictures come from re-simulating its parameters."""
    import json

    parts = []
    for f in folders:
        path = Path(f) / "fold.json"
        try:
            parts.append(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError) as e:
            raise SystemExit(f"fold.py: cannot read {path}: {e}") from None
    if not parts:
        raise SystemExit("fold.py: no method finished: nothing to merge")
    ref = parts[0]["settings"]
    for f, p in zip(folders, parts):
        diff = [k for k in TASK_SETTINGS if p["settings"].get(k) != ref.get(k)]
        if diff:
            raise SystemExit(f"fold.py: {f} ran another task ({', '.join(diff)} differ from "
                             f"{folders[0]}); only runs of one task merge")
    results = {}
    for f, p in zip(folders, parts):
        for name, r in p["methods"].items():
            if name in results:
                raise SystemExit(f"fold.py: method {name} appears twice ({f})")
            results[name] = r
    for k in ("resolution", "steps", "fold_steps", "keyframes", "start"):
        setattr(args, k, ref["num_steps"] if k == "steps" else ref[k])
    task = FoldTask(resolution=ref["resolution"], num_steps=ref["num_steps"],
                    fold_steps=ref["fold_steps"], keyframes=ref["keyframes"])
    best_name = min(results, key=lambda k: results[k]["best_error"])
    params = torch.tensor(results[best_name]["best_parameters"], dtype=torch.float64)
    with torch.no_grad():
        ep = run_episode(task, params)
    wall = wall if wall is not None else max(p["wall_time"] for p in parts)
    settings = {k: ref[k] for k in ("samples", "cma_samples", "horizons", "horizon_samples")
                if k in ref}
    settings["parts"] = [str(f) for f in folders]
    return write_report(args, task, results, (best_name, ep), out, wall, True, **settings)


def main(argv=None) -> dict:
    args = parse_args(argv)
    out = script_output_dir(args.out)  # fail now rather than after the run
    torch.set_num_threads(args.threads)
    samples, cma_samples = args.samples, args.cma_samples
    h_samples = args.horizon_samples or samples
    task_kw = {"resolution": args.resolution, "num_steps": args.steps,
               "fold_steps": args.fold_steps, "keyframes": args.keyframes}
    horizons = list(args.horizons)
    if args.quick:
        task_kw.update(resolution=8, num_steps=60, fold_steps=40)
        samples, cma_samples, h_samples = (min(s, 3) for s in (samples, cma_samples, h_samples))
        horizons = [h for h in horizons if h < 60] or [30]
    if task_kw["fold_steps"] > task_kw["num_steps"]:
        raise SystemExit(f"--fold-steps ({task_kw['fold_steps']}) must not exceed --steps "
                         f"({task_kw['num_steps']})")
    if task_kw["resolution"] % 2:
        raise SystemExit(f"--resolution must be even (a row of vertices on the fold line), "
                         f"got {task_kw['resolution']}")
    bad = [h for h in horizons if h >= task_kw["num_steps"]]
    if bad:
        raise SystemExit(f"--horizons must be below --steps ({task_kw['num_steps']}), got {bad}")
    if args.seeds is not None:
        if args.merge or args.horizons or not set(args.methods) & {"ours", "cmaes"}:
            raise SystemExit("--seeds runs ours and CMA-ES (--methods), without --merge or "
                             "--horizons")
        if len(set(args.seeds)) < len(args.seeds):
            raise SystemExit(f"--seeds repeats a seed: {args.seeds}")
        return run_seeds(args, out, task_kw)
    if args.resume:
        raise SystemExit("--resume continues a --seeds run")
    if args.merge:
        payload = merge_parts(args, [Path(d) for d in args.merge], out)
        return _finish(payload, out)
    if args.jobs > 1:
        t0 = time.perf_counter()
        done = run_parts(args, out)
        payload = merge_parts(args, done, out, wall=time.perf_counter() - t0)
        if len(done) < len(args.methods):
            _finish(payload, out)
            raise SystemExit(1)
        return _finish(payload, out)
    task = FoldTask(**task_kw)
    x0 = start_point(task, args.start, args.perturb or 0.0, args.seed)
    log = lambda s: print(s, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    settings = {"samples": samples, "cma_samples": cma_samples, "horizons": horizons,
                "horizon_samples": h_samples}
    recs = {}

    def on_add(rec):  # the report as it goes: a run cut short keeps its samples
        report_recorders(args, task, {**recs, rec.name: rec}, out, t0, False, plots=False,
                         **settings)

    runs = [m for m in METHODS if m in args.methods]
    if "ours" in runs:
        runs += [f"ours_h{h}" for h in horizons]  # the truncated gradients last
    for name in runs:
        if name == "scripted":
            recs[name] = run_scripted(task, log, on_add)
        elif name == "ours":
            recs[name] = run_ours(task, samples, args.optimizer, args.step, args.lr, log=log,
                                  on_add=on_add, backtrack=args.backtrack, x0=x0,
                                  stop_at=args.stop_at)
        elif name == "cmaes":
            popsize = min(args.popsize or 99, cma_samples) if args.quick else args.popsize
            recs[name] = run_cmaes(task, cma_samples, args.sigma, args.seed, popsize, log,
                                   on_add, x0=x0, stop_at=args.stop_at)
        else:
            h = int(name.removeprefix("ours_h"))
            recs[name] = run_ours(task, h_samples, args.optimizer, args.step, args.lr,
                                  horizon=h, log=log, on_add=on_add, backtrack=args.backtrack,
                                  x0=x0, stop_at=args.stop_at)
        if name != runs[-1]:
            report_recorders(args, task, recs, out, t0, False, plots=not args.no_figures,
                             **settings)
    payload = report_recorders(args, task, recs, out, t0, not args.no_figures,
                               plots=not args.no_figures, **settings)
    if args.no_figures:  # a part of a --jobs run: complete, its pictures drawn by the merge
        payload["complete"] = True
        save_json(out / "fold.json", payload)
    return _finish(payload, out)


# --- several seeds: samples to the error ----------------------------------------------------
SEED_SETTINGS = ("start", "perturb", "stop_at", "optimizer", "backtrack", "step", "lr", "sigma",
                 "popsize", "threads", "quick")


def _median(values: list) -> float | None:
    """The median of ``values``, ``None`` (not reached) counting as more than any number;
    ``None`` for no values."""
    v = sorted(math.inf if x is None else x for x in values)
    if not v:
        return None
    m = len(v) // 2
    return v[m] if len(v) % 2 else (v[m - 1] + v[m]) / 2


def seed_entry(run: dict, method: str, target: float) -> dict:
    """One method and seed of ``--seeds``: from its run's ``fold.json``."""
    r = run["methods"][method]
    to = next((c["sample"] for c in r["curve"] if c["error"] <= target), None)
    return {"samples_to_target": to, "best_error": r["best_error"], "samples": r["samples"],
            "wall_time": r["wall_time"], "intersections_max": r["intersections_max"],
            "checks_intersected": r["checks_intersected"],
            "intersection_checks": r["intersection_checks"],
            "fallback_steps": r["fallback_steps"],
            "first_error": r["curve"][0]["error"]}


def seeds_summary(methods: dict, target: float) -> dict:
    """Per method the median, min and max over its seeds of the samples to ``target`` (a
    seed that did not get there counts as more than its budget), and the goals: ours at most
    ``target`` within 100 samples and in at most a third of CMA-ES's samples, on the medians
    (a CMA-ES median not reached counts as its budget plus one)."""
    goals = {}
    for m in methods.values():
        to = [e["samples_to_target"] for e in m["seeds"].values()]
        med = _median(to)
        reached = [t for t in to if t is not None]
        m["median_samples_to_target"] = None if med is None or math.isinf(med) else med
        m["min_samples_to_target"] = min(reached) if reached else None
        m["max_samples_to_target"] = (max(reached) if reached and len(reached) == len(to)
                                      else None)
        m["seeds_reached"] = len(reached)
        m["median_best_error"] = _median([e["best_error"] for e in m["seeds"].values()])
    ours, cma = methods.get("ours"), methods.get("cmaes")
    if ours is not None:
        o = ours["median_samples_to_target"]
        goals["ours_median_samples"] = o
        goals["ours_within_100"] = o is not None and o <= 100
        if cma is not None:
            c = cma["median_samples_to_target"]
            need = c if c is not None else cma["budget"] + 1
            goals["cmaes_median_samples"] = c
            goals["ratio_of_medians_at_least"] = None if o is None else need / o
            goals["ratio_3x"] = o is not None and need >= 3 * o
    goals["zero_intersections"] = all(e["intersections_max"] == 0 for m in methods.values()
                                      for e in m["seeds"].values())
    goals["target"] = target
    return goals


def format_seeds_table(payload: dict) -> str:
    target = payload["settings"]["stop_at"]
    seeds = payload["settings"]["seeds"]
    lines = [f"| method | budget | samples to {target:g}%, seeds {', '.join(map(str, seeds))} | "
             "median (min-max) | best error %, per seed | intersections |",
             "|---|---|---|---|---|---|"]
    for m in payload["methods"].values():
        per = [m["seeds"].get(str(s)) for s in seeds]
        to = ", ".join("..." if e is None else "-" if e["samples_to_target"] is None
                       else str(e["samples_to_target"]) for e in per)
        err = ", ".join("..." if e is None else f"{e['best_error']:.2f}" for e in per)
        med = m.get("median_samples_to_target")
        span = (f"{m.get('min_samples_to_target')}-{m.get('max_samples_to_target')}"
                if m.get("max_samples_to_target") is not None else "not all reached")
        hits = sum(e["checks_intersected"] for e in m["seeds"].values())
        checks = sum(e["intersection_checks"] for e in m["seeds"].values())
        lines.append(f"| {m['label']} | {m['budget']} | {to} | "
                     f"{'-' if med is None else f'{med:g}'} ({span}) | {err} | "
                     f"{hits} of {checks} checks |")
    return "\n".join(lines)


def run_seeds(args, out: Path, task_kw: dict) -> dict:
    """``--seeds``: ours and CMA-ES once per seed, each in its own process of this script
    (``args.jobs`` at a time, into ``OUT/seeds/METHOD_SEED``), from the start plus the
    seed's offset, stopping at the target; ``fold_seeds.json`` and ``.md`` rewritten after
    every run."""
    import json
    import threading
    from concurrent.futures import ThreadPoolExecutor

    args.perturb = 1e-3 if args.perturb is None else args.perturb
    args.stop_at = GOAL_ERROR if args.stop_at is None else args.stop_at
    methods = [m for m in ("ours", "cmaes") if m in args.methods]
    budget = {"ours": args.samples, "cmaes": args.cma_samples}
    if args.quick:
        budget = {k: min(v, 3) for k, v in budget.items()}
    # what a run's fold.json records (the task as run, its budgets): a kept run must match
    settings = {**task_kw, **{k: getattr(args, k) for k in SEED_SETTINGS},
                "samples": budget["ours"], "cma_samples": budget["cmaes"]}
    labels = {"ours": "ours", "cmaes": "CMA-ES"}
    payload = {"settings": {**settings, "seeds": args.seeds}, "machine": machine_info(),
               "threads": args.threads, "complete": False, "wall_time": 0.0,
               "methods": {m: {"label": labels[m], "budget": budget[m], "seeds": {}}
                           for m in methods}}
    lock, t0 = threading.Lock(), time.perf_counter()

    def folder(m, seed):
        return out / "seeds" / f"{m}_{seed}"

    def finished(m, seed):
        try:
            run = json.loads((folder(m, seed) / "fold.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        same = all(run["settings"].get(k) == v for k, v in settings.items())
        ok = (run.get("complete") and same and run["settings"].get("seed") == seed
              and m in run["methods"])
        return run if ok else None

    def save():
        for m in payload["methods"].values():
            m["seeds"] = dict(sorted(m["seeds"].items(), key=lambda kv: int(kv[0])))
        payload["goals"] = seeds_summary(payload["methods"], args.stop_at)
        payload["wall_time"] = time.perf_counter() - t0
        payload["table"] = format_seeds_table(payload)
        save_json(out / "fold_seeds.json", payload)
        (out / "fold_seeds.md").write_text(
            "# Cloth folding over seeds\n\n" + payload["table"] + "\n\ngoals: " + ", ".join(
                f"{k} {v}" for k, v in payload["goals"].items()) + "\n", encoding="utf-8")

    def record(m, seed, run):
        with lock:
            payload["methods"][m]["seeds"][str(seed)] = seed_entry(run, m, args.stop_at)
            save()

    todo = []
    for seed in args.seeds:
        for m in methods:
            run = finished(m, seed) if args.resume else None
            if run is not None:
                print(f"fold.py: {m}, seed {seed}: kept from {folder(m, seed)}", flush=True)
                record(m, seed, run)
            else:
                todo.append((m, seed))

    def one(job):
        m, seed = job
        f = output_dir(folder(m, seed))
        a = argparse.Namespace(**{**vars(args), "seed": seed})
        cmd = [sys.executable, str(Path(__file__).resolve()), *part_arguments(a, m, f)]
        print(f"fold.py: {m}, seed {seed} -> {f}", flush=True)
        with open(f / "log.txt", "w", encoding="utf-8") as logf:
            rc = subprocess.run(cmd, stdout=logf, stderr=subprocess.STDOUT,
                                check=False).returncode
        run = finished(m, seed) if rc == 0 else None
        if run is None:
            return f"{m}, seed {seed} (exit status {rc}, see {f / 'log.txt'})"
        record(m, seed, run)
        return None

    with lock:
        save()
    with ThreadPoolExecutor(args.jobs) as pool:
        failed = [e for e in pool.map(one, todo) if e is not None]
    payload["complete"] = not failed
    save()
    print(payload["table"])
    print("goals:", payload["goals"])
    print(f"wall time {payload['wall_time']:.0f} s; wrote {out / 'fold_seeds.json'}")
    if failed:
        raise SystemExit(f"fold.py: these runs failed: {'; '.join(failed)}")
    return payload


def _finish(payload: dict, out: Path) -> dict:
    print(payload["table"])
    print("goals:", payload["goals"])
    print(f"wall time {payload['wall_time']:.0f} s; wrote {out / 'fold.json'}")
    return payload


if __name__ == "__main__":
    main(sys.argv[1:])
