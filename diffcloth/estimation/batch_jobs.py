"""The experiment's ``batch`` and ``split_starts`` options: the SGD fits of all its sequences
as one batch, or each run of each fit (every start and momentum) as a task of its own.

:func:`batch_sgd` takes the jobs of :func:`~diffcloth.estimation.experiment.run_experiment`
or :func:`~diffcloth.estimation.experiment.run_reference` (one per fabric or sequence), makes
each job's problem (its scene and observed frames: the fabric's ground truth simulated, as
:func:`~diffcloth.estimation.experiment.run_fabric` simulates it, or the sequence read), fits
all of them with :func:`~diffcloth.estimation.fit_materials` (every start and momentum of
every sequence in one :class:`~diffcloth.BatchSimulator` rollout per iteration) and hands
each job its problem and its fit (``sgd_result``), so that ``run_fabric`` runs the other
methods and scores the fit as it would have fitted it alone.

:func:`split_sgd` hands each job its fit too, made by a job dispatcher
(:func:`diffcloth.distributed.make_runner`) in two rounds of tasks: the scale search of every
job (:func:`~diffcloth.estimation.fit.fit_plan`), then every run it plans
(:func:`~diffcloth.estimation.fit.fit_run`), combined in the caller
(:func:`~diffcloth.estimation.fit.fit_combine`): the same numbers as the fit of one process, in
more, shorter tasks than one per sequence.
"""

from __future__ import annotations

import inspect
import time

import torch

from ..builtin_scenes import wind_config_path
from ..material import Material
from ..scene_config import load_scene
from .fit import fit_combine, fit_material, fit_materials, fit_plan, fit_run
from .parametrization import start_material
from .rollout import simulate_frames, with_material


def check_batch(batch: bool, jobs: int) -> None:
    """``ValueError`` for a batch asked of more than one process."""
    if batch and jobs != 1:
        raise ValueError(f"batch fits every sequence in one process: jobs must be 1, got "
                         f"{jobs}")


def _defaults(fn) -> dict:
    """The default of each parameter of ``fn``."""
    return {k: p.default for k, p in inspect.signature(fn).parameters.items()}


def _problem(a: dict, defaults: dict) -> dict:
    """``a`` (a copy) with its ``scene`` and ``observed`` (and ``truth`` for a fabric), as
    ``run_fabric`` makes them."""
    a = dict(a)

    def get(k):
        return a.get(k, defaults.get(k))

    if get("observed") is None:
        truth = Material.preset(a["fabric"])
        scene = get("scene")
        if scene is None:
            scene = load_scene(get("config") or wind_config_path(),
                               convention=get("convention"))
        scene = with_material(scene, truth)
        with torch.no_grad():
            observed = simulate_frames(scene, get("score_frames"))
        a.update(observed=observed, scene=scene, truth=truth)
    elif get("scene") is None:
        a["scene"] = load_scene(get("config") or wind_config_path(),
                                convention=get("convention"))
    return a


def _fitted_frames(a: dict, defaults: dict) -> int:
    """The frames ``run_fabric`` fits for the problem ``a`` (an observed trajectory)."""
    score = min(a.get("score_frames", defaults["score_frames"]), a["observed"].shape[0] - 1)
    return min(a.get("frames", defaults["frames"]), score)


def batch_sgd(jobs_args: list[dict], run_fabric) -> list[dict]:
    """Each job's arguments for ``run_fabric`` with ``observed``, ``scene``, ``truth`` and
    ``sgd_result`` set (the input dicts are not changed). The jobs' scenes must share their
    cloth mesh (:class:`~diffcloth.BatchSimulator`), and their fits the number of fitted
    frames; ``ValueError`` otherwise."""
    defaults = _defaults(run_fabric)
    out = [_problem(a, defaults) for a in jobs_args]
    first = out[0]
    frames = {_fitted_frames(a, defaults) for a in out}
    if len(frames) != 1:
        raise ValueError(f"batch: the sequences fit different numbers of frames "
                         f"({sorted(frames)}); fit them without batch")

    def get(k):
        return first.get(k, defaults.get(k))

    fits = fit_materials(
        [(a["scene"], a["observed"]) for a in out], frames=frames.pop(),
        iterations=get("iterations"), lr=get("lr"), momentum=get("momentum"),
        threshold=get("threshold"), start=[start_material(a["scene"]) for a in out],
        restarts=tuple(get("restarts")), starts=get("starts"),
        search_frames=get("search_frames"), progress=get("progress"))
    for a, fit in zip(out, fits, strict=True):
        a["sgd_result"] = fit
    return out


def _fit_arguments(task: dict):
    """A split task's problem and fit settings, made in the task's process (``prepare``
    reads a reference sequence): ``(scene, observed, start, settings, plan arguments)``."""
    defaults = task["defaults"]
    a = _problem(task["prepare"](task["job"]) if task["prepare"] else task["job"], defaults)

    def get(k):
        return a.get(k, defaults.get(k))

    scene, observed = a["scene"], a["observed"]
    start = start_material(scene)
    frames = _fitted_frames(a, defaults)
    fit_defaults = _defaults(fit_material)
    settings = {k: fit_defaults[k] for k in ("start_frames", "entries_lr", "entries_from",
                                             "regularization", "density_lr", "final_lr")}
    settings.update(frames=frames, iterations=get("iterations"), lr=get("lr"), start=start,
                    threshold=get("threshold"))
    plan_kw = dict(frames=frames, start=start, search_frames=get("search_frames"),
                   starts=get("starts"), momentum=get("momentum"),
                   restarts=tuple(get("restarts")))
    return scene, observed, start, settings, plan_kw


def _search_task(task: dict) -> dict:
    t0 = time.perf_counter()
    scene, observed, start, settings, plan_kw = _fit_arguments(task)
    search, plan, steps = fit_plan(scene, observed, **plan_kw)
    return {"search": search, "plan": plan, "steps": steps, "start": start,
            "frame_steps": scene.frame_steps, "frames": settings["frames"],
            "iterations": settings["iterations"], "seconds": time.perf_counter() - t0}


def _run_task(task: dict) -> dict:
    scene, observed, _, settings, _ = _fit_arguments(task)
    i, (j, init, mom) = task["run"]
    return fit_run(scene, observed, i, j, init, mom, settings)


def split_sgd(jobs_args: list[dict], run_fabric, runner, label, prepare=None) -> list[dict]:
    """Each job's arguments with ``sgd_result`` set, its fit made by ``runner`` (a
    :func:`diffcloth.distributed.make_runner` dispatcher) in two rounds of tasks: every job's
    scale search, then every run the searches plan (start and momentum). Each task makes its
    job's problem itself (``prepare(job)``, e.g. reading a reference sequence, then the
    ground truth simulated as ``run_fabric`` does), so a task carries the job's arguments
    only. ``label(job)`` names the job (its tasks are "<label> search" and "<label> run k");
    the jobs ``runner.done`` holds already (``--resume``) are left as they are."""
    defaults = _defaults(run_fabric)
    done = getattr(runner, "done", {}) or {}
    todo = [k for k, a in enumerate(jobs_args) if label(a) not in done]
    if not todo:
        return list(jobs_args)

    def task(a, name, **extra):
        return {"job": a, "prepare": prepare, "defaults": defaults, "label": name, **extra}

    searches = runner(_search_task, [task(jobs_args[k], f"{label(jobs_args[k])} search")
                                     for k in todo])
    runs = [(n, i, item) for n, s in enumerate(searches) for i, item in enumerate(s["plan"])]
    records = runner(_run_task, [task(jobs_args[todo[n]], f"{label(jobs_args[todo[n]])} run "
                                      f"{i + 1}", run=(i, item)) for n, i, item in runs])
    out = list(jobs_args)
    for n, s in enumerate(searches):
        mine = [r for (m, _, _), r in zip(runs, records, strict=True) if m == n]
        steps = s["steps"] + sum(r["steps"] for r in mine)
        wall = s["seconds"] + sum(r["wall_time"] for r in mine)
        fit = fit_combine(s["frame_steps"], s["start"], mine, s["search"], steps,
                          s["iterations"], s["frames"], wall)
        out[todo[n]] = {**jobs_args[todo[n]], "sgd_result": fit}
    return out
