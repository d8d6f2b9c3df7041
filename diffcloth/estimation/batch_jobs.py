"""The experiment's ``batch`` option: the SGD fits of all its sequences as one batch.

:func:`batch_sgd` takes the jobs of :func:`~diffcloth.estimation.experiment.run_experiment`
or :func:`~diffcloth.estimation.experiment.run_reference` (one per fabric or sequence), makes
each job's problem (its scene and observed frames: the fabric's ground truth simulated, as
:func:`~diffcloth.estimation.experiment.run_fabric` simulates it, or the sequence read), fits
all of them with :func:`~diffcloth.estimation.fit_materials` (every start and momentum of
every sequence in one :class:`~diffcloth.BatchSimulator` rollout per iteration) and hands
each job its problem and its fit (``sgd_result``), so that ``run_fabric`` runs the other
methods and scores the fit as it would have fitted it alone.
"""

from __future__ import annotations

import inspect

import torch

from ..builtin_scenes import wind_config_path
from ..material import Material
from ..scene_config import load_scene
from .fit import fit_materials
from .parametrization import start_material
from .rollout import simulate_frames, with_material


def check_batch(batch: bool, jobs: int) -> None:
    """``ValueError`` for a batch asked of more than one process."""
    if batch and jobs != 1:
        raise ValueError(f"batch fits every sequence in one process: jobs must be 1, got "
                         f"{jobs}")


def batch_sgd(jobs_args: list[dict], run_fabric) -> list[dict]:
    """Each job's arguments for ``run_fabric`` with ``observed``, ``scene``, ``truth`` and
    ``sgd_result`` set (the input dicts are not changed). The jobs' scenes must share their
    cloth mesh (:class:`~diffcloth.BatchSimulator`), and their fits the number of fitted
    frames; ``ValueError`` otherwise."""
    defaults = {k: p.default for k, p in inspect.signature(run_fabric).parameters.items()}
    out = []
    for a in jobs_args:
        a = dict(a)

        def get(k, a=a):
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
        out.append(a)
    first = out[0]
    frames = set()
    for a in out:  # the fitted frames as run_fabric counts them for an observed trajectory
        score = min(a.get("score_frames", defaults["score_frames"]),
                    a["observed"].shape[0] - 1)
        frames.add(min(a.get("frames", defaults["frames"]), score))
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
