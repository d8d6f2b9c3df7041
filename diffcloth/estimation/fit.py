"""The paper's method: SGD through the simulator, with a forward-only scale search first."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import torch

from ..batch import BatchSimulator
from ..material import Material
from ..scene import Scene
from ..simulator import Simulator
from ..tensors import DTYPE
from .metrics import scene_size, trajectory_loss
from .parametrization import LogMaterial, mean_material
from .rollout import FitResult, _check_observed, simulate_frames
from .sgd import BatchLosses, SGDRun, check_batchable, run_alone, run_batch


def fit_material(scene: Scene, observed: torch.Tensor, frames: int = 25, iterations: int = 150,
                 lr: float = 0.05, momentum: float = 0.9, start: Material | None = None,
                 start_frames: int = 5, threshold: float = 1.0, entries_lr: float = 1.0,
                 entries_from: float = 0.25, regularization: float = 0.1,
                 density_lr: float = 0.01,
                 final_lr: float = 0.05, restarts: Sequence[float] = (),
                 search_frames: int = 8, starts: int = 1,
                 progress: bool = True,
                 callback: Callable[[int, dict], None] | None = None,
                 batch: bool = False) -> FitResult:
    """Estimate the material by SGD with momentum through the simulator (paper, Table 2).

    The optimizer is ``torch.optim.SGD`` (momentum) on the :class:`LogMaterial` parameters,
    with three parameter groups and a per-group normalized gradient: before each step the
    gradient of each group is divided by its norm, so ``lr`` is the length of a step in
    log units whatever the scale of the loss (the density's gradient is 10-100 times the
    stretching's at the start, and its curvature far larger near the fit).

    Args:
        scene: the scene (its first cloth's material is ignored; the scene is not modified).
        observed: ``(T+1, n, 3)`` observed positions at frames 0..T (T >= ``frames``), m.
        frames: number of frames fitted (the curriculum's last stage).
        iterations: SGD iterations.
        lr, momentum: the learning rate of the ``scales`` group (the five log-scales of the
            tables) and the momentum of all groups.
        density_lr: the learning rate of the ``density`` group. Smaller than ``lr``: the
            loss is far more curved in the density, and with momentum 0.9 a larger step makes
            the density oscillate by tens of percent while frames are being added.
        start: the initial material (default: :func:`mean_material`).
        start_frames: frames in the loss at the first iteration.
        threshold: curriculum: one frame is added when the loss (:func:`trajectory_loss`)
            falls below it (and at least once every ``2 iterations / (3 frames)``
            iterations, so the last third of the budget fits all ``frames``). When the loss
            on the current frames exceeds twice its best, the iterate goes back to that best
            and the learning rate is halved.
        entries_lr: the learning rate of the ``entries`` group (the 39 per-entry
            log-deviations) as a fraction of ``lr``; the entries are frozen during the first
            ``entries_from`` fraction of the iterations, so the scales are fitted first.
        regularization: weight of ``sum(entries^2)`` added to the loss (a pull towards the
            start's table structure for the weakly identified entries).
        final_lr: the learning rates decay to ``final_lr`` times their start (cosine), so the
            iterate settles instead of oscillating.
        restarts: further momenta to run the whole fit with, from every start, after the
            run with ``momentum`` (e.g. ``(0.95,)``: two runs a start). The result is the run
            with the lowest loss on the ``frames`` fitted frames (the fit loss only: neither
            later frames nor the true material enter the choice). Every run's time and
            simulated steps, and the search's, count in :attr:`FitResult.wall_time` and
            ``steps_simulated`` (so ``runtime_per_step_iter`` covers all of them);
            ``iterations`` is the total over runs.
        search_frames: before SGD, :func:`scale_search` on the first ``search_frames``
            frames (forward only) moves the density and c11/c22 log-scales from ``start`` to
            the best points of a coarse grid; each SGD run starts there. 0: no search, SGD
            from ``start`` itself.
        starts: how many distinct search points to start SGD runs from (each with
            ``momentum`` and every ``restarts`` momentum).
        progress: show a tqdm progress bar (only when stdout and stderr are terminals).
        callback: called as ``callback(iteration, record)`` after each iteration (of each
            run).
        batch: fit all the runs (every start, every momentum) as one batch: each SGD
            iteration is one :class:`~diffcloth.BatchSimulator` rollout and one backward for
            all of them, and the scale search's grid one batched rollout
            (:func:`fit_materials`). The same numbers as ``batch=False`` (the fitted material,
            every run's history, losses and steps); only the times differ, each run's
            ``wall_time`` being its share of the batch's.

    Returns:
        :class:`FitResult` with the best material seen (lowest loss on all ``frames``; the last
        one if the curriculum never reached them). ``history`` is that of the chosen run
        (``wall`` counted from the start of the first run); ``restarts`` lists every run's
        start, initial vector, momentum, best loss, wall time and steps; ``search`` is
        :func:`scale_search`'s result (None without a search).
    """
    if batch:
        return fit_materials([(scene, observed)], frames=frames, iterations=iterations, lr=lr,
                             momentum=momentum, start=start, start_frames=start_frames,
                             threshold=threshold, entries_lr=entries_lr,
                             entries_from=entries_from, regularization=regularization,
                             density_lr=density_lr, final_lr=final_lr, restarts=restarts,
                             search_frames=search_frames, starts=starts, progress=progress,
                             callback=None if callback is None else
                             (lambda p, r, it, rec: callback(it, rec)))[0]
    t_start = time.perf_counter()
    search, plan, steps_total = fit_plan(scene, observed, frames=frames, start=start,
                                         search_frames=search_frames, starts=starts,
                                         momentum=momentum, restarts=restarts)
    settings = dict(frames=frames, iterations=iterations, lr=lr, start=start,
                    start_frames=start_frames, threshold=threshold, entries_lr=entries_lr,
                    entries_from=entries_from, regularization=regularization,
                    density_lr=density_lr, final_lr=final_lr)
    runs = []
    for i, (j, init, mom) in enumerate(plan):
        rec = fit_run(scene, observed, i, j, init, mom, settings, progress=progress,
                      callback=callback, wall_offset=time.perf_counter() - t_start,
                      desc="fit (SGD)" if len(plan) == 1 else f"fit (SGD, run {i + 1})")
        steps_total += rec["steps"]
        runs.append(rec)
    return _fit_result(scene.frame_steps, start, runs, search, steps_total, iterations, frames,
                       time.perf_counter() - t_start)


def fit_plan(scene: Scene, observed: torch.Tensor, frames: int, start: Material | None,
             search_frames: int, starts: int, momentum: float,
             restarts: Sequence[float] = ()) -> tuple[dict | None, list, int]:
    """:func:`fit_material`'s first part: the scale search (when ``search_frames`` > 0) and
    the runs it plans, ``(search, [(start index, initial vector or None, momentum)], steps
    the search simulated)``. With :func:`fit_run` for each planned run and
    :func:`fit_combine`, the same fit run by run (the experiment's ``split_starts``)."""
    search, inits, steps = None, [None], 0
    if search_frames > 0:
        search = scale_search(scene, observed, frames=min(search_frames, frames), start=start,
                              keep=max(1, starts))
        steps = search["steps"]
        inits = _inits(search)
    return search, [(j, v, mom) for j, v in enumerate(inits) for mom in (momentum, *restarts)], \
        steps


def fit_run(scene: Scene, observed: torch.Tensor, i: int, j: int, init, momentum: float,
            settings: dict, progress: bool = False, callback=None, wall_offset: float = 0.0,
            desc: str = "fit (SGD)") -> dict:
    """Run ``i`` of a :func:`fit_plan` (from start ``j`` at ``init``, with ``momentum``):
    the run's record (best loss, steps, wall time, and its vector and history)."""
    t0 = time.perf_counter()
    run = SGDRun(scene, observed, momentum=momentum, wall_offset=wall_offset, init=init,
                 **settings)
    vec, best_loss, history, steps = run_alone(run, progress, callback, desc)
    return _run_record(i, j, momentum, best_loss, steps, time.perf_counter() - t0, init, vec,
                       history)


def fit_combine(frame_steps: int, start: Material | None, runs: list[dict],
                search: dict | None, steps_total: int, iterations: int, frames: int,
                wall: float) -> FitResult:
    """The :class:`FitResult` of the runs of one fit (:func:`fit_run`'s records, in plan
    order; ``frame_steps`` the scene's steps per frame): the run with the lowest loss on the
    fitted frames."""
    return _fit_result(frame_steps, start, runs, search, steps_total, iterations, frames, wall)


def fit_materials(problems, frames: int = 25, iterations: int = 150, lr: float = 0.05,
                  momentum: float = 0.9, start: Material | Sequence[Material] | None = None,
                  start_frames: int = 5,
                  threshold: float = 1.0, entries_lr: float = 1.0, entries_from: float = 0.25,
                  regularization: float = 0.1, density_lr: float = 0.01,
                  final_lr: float = 0.05, restarts: Sequence[float] = (),
                  search_frames: int = 8, starts: int = 1, progress: bool = True,
                  callback: Callable[[int, int, int, dict], None] | None = None
                  ) -> list[FitResult]:
    """:func:`fit_material` of several observed sequences, all their SGD runs fitted as one
    batch: each iteration is one :class:`~diffcloth.BatchSimulator` rollout of every run of
    every sequence and one backward; the scale searches' grids and refinements are batched
    rollouts too (:class:`~diffcloth.estimation.sgd.BatchLosses`).

    Args:
        problems: ``(scene, observed)`` pairs, each as :func:`fit_material` takes them. The
            scenes must share the cloth mesh, handles, obstacles, time step and
            ``frame_steps`` (:class:`~diffcloth.BatchSimulator`; ``ValueError`` names what
            differs); they may differ in materials, wind and the like.
        start: the start material of every sequence, or a list of one per sequence.
        callback: called as ``callback(problem, run, iteration, record)``.
        The other arguments are :func:`fit_material`'s, for every sequence.

    Returns:
        one :class:`FitResult` per problem, the numbers of ``fit_material(scene, observed,
        ...)`` on its own (materials, histories, losses, steps). The batch's wall time is
        shared out: each problem's ``wall_time`` is the whole batch's over the number of
        problems, each run's its share of the SGD batch's.
    """
    problems = [(s, _check_observed(s, o, frames)) for s, o in problems]
    if not problems:
        raise ValueError("fit_materials needs at least one (scene, observed) problem")
    begin = list(start) if isinstance(start, (list, tuple)) else [start] * len(problems)
    if len(begin) != len(problems):
        raise ValueError(f"start: one material per problem ({len(problems)}), got "
                         f"{len(begin)}")
    t_start = time.perf_counter()
    check_batchable([s for s, _ in problems])
    if len(problems) > 1:  # what the scenes must share, checked before any work
        BatchSimulator([s for s, _ in problems])
    searches = [None] * len(problems)
    inits = [[None]] * len(problems)
    if search_frames > 0:
        searches = _search(problems, min(search_frames, frames), begin, SEARCH_DENSITY,
                           SEARCH_STRETCH, max(1, starts), 2, batch=True)
        inits = [_inits(s) for s in searches]
    settings = dict(frames=frames, iterations=iterations, lr=lr, start_frames=start_frames,
                    threshold=threshold, entries_lr=entries_lr, entries_from=entries_from,
                    regularization=regularization, density_lr=density_lr, final_lr=final_lr)
    plan = [(p, i, j, v, mom) for p in range(len(problems))
            for i, (j, v, mom) in enumerate((j, v, mom) for j, v in enumerate(inits[p])
                                            for mom in (momentum, *restarts))]
    offset = time.perf_counter() - t_start
    runs = [SGDRun(*problems[p], momentum=mom, start=begin[p], wall_offset=offset, init=v,
                   **settings)
            for p, _, _, v, mom in plan]
    t1 = time.perf_counter()
    done = run_batch(runs, progress, None if callback is None else
                     (lambda b, it, rec: callback(plan[b][0], plan[b][1], it, rec)))
    share = (time.perf_counter() - t1) / len(runs)
    wall = (time.perf_counter() - t_start) / len(problems)
    out = []
    for p, (scene, _) in enumerate(problems):
        records, steps_total = [], searches[p]["steps"] if searches[p] else 0
        for (q, i, j, init, mom), (vec, best_loss, history, steps) in zip(plan, done,
                                                                           strict=True):
            if q == p:
                steps_total += steps
                records.append(_run_record(i, j, mom, best_loss, steps, share, init, vec,
                                           history))
        out.append(_fit_result(scene.frame_steps, begin[p], records, searches[p], steps_total,
                               iterations, frames, wall))
    return out


def _inits(search: dict) -> list[torch.Tensor]:
    return [torch.tensor(c["params"], dtype=DTYPE) for c in search["candidates"]]


def _run_record(i, j, momentum, best_loss, steps, wall_time, init, vec, history) -> dict:
    return {"run": i, "start": j, "momentum": momentum, "best_loss": best_loss,
            "steps": steps, "wall_time": wall_time,
            "init": None if init is None else init.tolist(), "_vec": vec, "_history": history}


def _fit_result(frame_steps, start, runs, search, steps_total, iterations, frames, wall
                ) -> FitResult:
    """The :class:`FitResult` of a fit's runs: the run with the lowest loss on the fitted
    frames (ties, and all inf: the first)."""
    chosen = min(runs, key=lambda r: r["best_loss"])
    param = LogMaterial(start if start is not None else mean_material())
    param.set_vector(chosen["_vec"])
    material = param.material().clone()
    summary = [{k: v for k, v in r.items() if not k.startswith("_")} | {"chosen": r is chosen}
               for r in runs]
    return FitResult("paper (SGD)", material, wall, steps_total, iterations * len(runs),
                     chosen["_history"], summary, search,
                     window_steps=frames * frame_steps)


# The coarse grid of :func:`scale_search`: density log-scale ``a`` and one common log-scale
# ``t`` of the c11 and c22 columns. It spans the ten Wang fabrics as seen from their mean
# (density x0.52 to x1.5, c11/c22 column scales x0.1 to x4).
SEARCH_DENSITY = (-0.8, -0.6, -0.4, -0.2, 0.0, 0.2, 0.4)
SEARCH_STRETCH = (-3.0, -2.5, -2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)
# Coordinate refinement after the grid: (index in the 45-vector, first step) for a, sigma_11,
# sigma_22, sigma_33 and beta; each round tries +-step per coordinate, then halves the steps.
SEARCH_REFINE = ((0, 0.1), (1, 0.25), (3, 0.25), (4, 0.25), (29, 0.5))


def scale_search(scene: Scene, observed: torch.Tensor, frames: int = 8,
                 start: Material | None = None, density: Sequence[float] = SEARCH_DENSITY,
                 stretch: Sequence[float] = SEARCH_STRETCH, keep: int = 1,
                 refine_rounds: int = 2, batch: bool = False) -> dict:
    """A forward-only grid search over the two dominant log-scales, before the SGD fit.

    For every pair ``(a, t)`` of ``density`` x ``stretch`` the :class:`LogMaterial` of
    ``start`` with ``a`` = a, ``sigma_11 = sigma_22 = t`` (all else zero, i.e. the start's
    structure, c33 and bending scales) is simulated over the first ``frames`` frames without
    gradients, and scored by :func:`trajectory_loss` on those frames. Over 5-10 frames the
    loss is smooth in the scales (over 25 it is rough, which traps a gradient fit that starts
    far off in stretching, e.g. tango-red-jet-set from the mean material).

    Returns ``{"frames", "steps" (simulated), "wall_time", "grid": [[a, t, loss], ...],
    "candidates": [{"params" (45-vector), "loss", "a", "t"}, ...]}``: the ``keep`` lowest
    grid points, each at least two grid cells from the ones before it (``keep`` > 1 gives
    distinct starts). Candidates use only the observed frames 0..``frames``.

    ``batch``: the grid's rollouts as one batch (:class:`~diffcloth.BatchSimulator`), and
    each refinement trial of every candidate together; the same result but the wall time.
    """
    observed = _check_observed(scene, observed, frames)
    return _search([(scene, observed)], frames, [start], density, stretch, keep, refine_rounds,
                   batch)[0]


def _search(problems, frames, begin, density, stretch, keep, refine_rounds, batch) -> list:
    """:func:`scale_search` of every ``(scene, observed)`` problem (checked) from its start
    material in ``begin``, its rollouts one at a time or (``batch``) in batches over the grid
    points, problems and candidates."""
    params = [LogMaterial(s if s is not None else mean_material()) for s in begin]
    param = params[0]  # the grid's vectors (every start's parameters are zero there)
    t0 = time.perf_counter()
    steps = [0] * len(problems)
    if batch:
        batched = BatchLosses(problems, params, frames)
    else:
        sims = [Simulator(s) for s, _ in problems]

    def losses(items):
        """The loss of each ``(problem, vector)``; inf outside the positive-definite range."""
        for p, _ in items:
            steps[p] += frames * problems[p][0].frame_steps
        if batch:
            return batched(items)
        return [_loss_at(problems[p], sims[p], params[p], frames, vec) for p, vec in items]

    grid = []
    for a in density:
        for t in stretch:
            vec = param.vector().clone()
            vec[0], vec[1], vec[3] = a, t, t  # a, sigma_11, sigma_22
            grid.append((a, t, vec))
    items = [(p, vec) for p in range(len(problems)) for _, _, vec in grid]
    scores = iter(losses(items))
    grids = [[(a, t, next(scores), vec) for a, t, vec in grid] for _ in problems]
    da, dt = (min((abs(x - y) for x, y in zip(v[1:], v[:-1], strict=False)), default=1.0)
              for v in (density, stretch))
    # the candidates of every problem: [problem, a, t, grid loss, loss, vec]
    cands = []
    for p, pgrid in enumerate(grids):
        chosen = []
        for a, t, loss, vec in sorted(pgrid, key=lambda g: g[2]):
            if len(chosen) >= keep:
                break
            if all(abs(a - c[1]) > 1.5 * da or abs(t - c[2]) > 1.5 * dt for c in chosen):
                chosen.append([p, a, t, loss, loss, vec])
        cands += chosen
    # Coordinate refinement: per coordinate, +step first and -step only where it did not
    # lower the loss (each candidate's trials are those of a search of it alone).
    for r in range(refine_rounds):
        for i, step in SEARCH_REFINE:
            pending = list(range(len(cands)))
            for sign in (1.0, -1.0):
                trials = []
                for c in pending:
                    trial = cands[c][5].clone()
                    trial[i] += sign * step * 0.5**r
                    trials.append(trial)
                lts = losses([(cands[c][0], trial) for c, trial in zip(pending, trials,
                                                                       strict=True)])
                still = []
                for c, trial, lt in zip(pending, trials, lts, strict=True):
                    if lt < cands[c][4]:
                        cands[c][4], cands[c][5] = lt, trial
                    else:
                        still.append(c)
                pending = still
    wall = (time.perf_counter() - t0) / len(problems)
    return [{"frames": frames, "steps": steps[p], "wall_time": wall,
             "grid": [[a, t, loss] for a, t, loss, _ in grids[p]],
             "candidates": [{"a": a, "t": t, "grid_loss": gl, "loss": loss,
                             "params": vec.tolist()}
                            for q, a, t, gl, loss, vec in cands if q == p]}
            for p in range(len(problems))]


def _loss_at(problem, sim, param, frames, vec) -> float:
    """The fit loss over ``frames`` frames of the material at ``vec`` (forward only); inf
    outside the positive-definite range."""
    scene, observed = problem
    try:
        with torch.no_grad():
            X = simulate_frames(scene, frames, param.material(param.unflatten(vec)),
                                simulator=sim)
        loss = float(trajectory_loss(X, observed[: frames + 1], scene_size(scene)))
    except RuntimeError:  # outside the positive-definite range
        return math.inf
    return loss if math.isfinite(loss) else math.inf
