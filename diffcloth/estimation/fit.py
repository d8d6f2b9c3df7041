"""The paper's method: SGD through the simulator, with a forward-only scale search first."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import torch

from ..material import Material
from ..scene import Scene
from ..simulator import Simulator
from ..tensors import DTYPE
from .metrics import scene_size, trajectory_loss
from .parametrization import LogMaterial, mean_material
from .rollout import FitResult, _check_observed, _progress, simulate_frames


def fit_material(scene: Scene, observed: torch.Tensor, frames: int = 25, iterations: int = 150,
                 lr: float = 0.05, momentum: float = 0.9, start: Material | None = None,
                 start_frames: int = 5, threshold: float = 1.0, entries_lr: float = 1.0,
                 entries_from: float = 0.25, regularization: float = 0.1,
                 density_lr: float = 0.01,
                 final_lr: float = 0.05, restarts: Sequence[float] = (),
                 search_frames: int = 8, starts: int = 1,
                 progress: bool = True,
                 callback: Callable[[int, dict], None] | None = None) -> FitResult:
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
        callback: called as ``callback(iteration, record)`` after each iteration.

    Returns:
        :class:`FitResult` with the best material seen (lowest loss on all ``frames``; the last
        one if the curriculum never reached them). ``history`` is that of the chosen run
        (``wall`` counted from the start of the first run); ``restarts`` lists every run's
        start, initial vector, momentum, best loss, wall time and steps; ``search`` is
        :func:`scale_search`'s result (None without a search).
    """
    t_start = time.perf_counter()
    runs, steps_total = [], 0
    search = None
    inits = [None]
    if search_frames > 0:
        search = scale_search(scene, observed, frames=min(search_frames, frames), start=start,
                              keep=max(1, starts))
        steps_total += search["steps"]
        inits = [torch.tensor(c["params"], dtype=DTYPE) for c in search["candidates"]]
    plan = [(j, v, mom) for j, v in enumerate(inits) for mom in (momentum, *restarts)]
    for i, (j, init, mom) in enumerate(plan):
        offset = time.perf_counter() - t_start
        vec, best_loss, history, steps = _fit_sgd_run(
            scene, observed, frames=frames, iterations=iterations, lr=lr, momentum=mom,
            start=start, start_frames=start_frames, threshold=threshold, entries_lr=entries_lr,
            entries_from=entries_from, regularization=regularization, density_lr=density_lr,
            final_lr=final_lr, progress=progress, callback=callback, wall_offset=offset,
            desc="fit (SGD)" if len(plan) == 1 else f"fit (SGD, run {i + 1})", init=init)
        steps_total += steps
        runs.append({"run": i, "start": j, "momentum": mom, "best_loss": best_loss,
                     "steps": steps, "wall_time": time.perf_counter() - t_start - offset,
                     "init": None if init is None else init.tolist(), "_vec": vec,
                     "_history": history})
    chosen = min(runs, key=lambda r: r["best_loss"])  # ties (and all inf): the first run
    param = LogMaterial(start if start is not None else mean_material())
    param.set_vector(chosen["_vec"])
    material = param.material().clone()
    summary = [{k: v for k, v in r.items() if not k.startswith("_")} | {"chosen": r is chosen}
               for r in runs]
    return FitResult("paper (SGD)", material, time.perf_counter() - t_start, steps_total,
                     iterations * len(runs), chosen["_history"], summary, search,
                     window_steps=frames * scene.frame_steps)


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
                 refine_rounds: int = 2) -> dict:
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
    """
    observed = _check_observed(scene, observed, frames)
    size = scene_size(scene)
    param = LogMaterial(start if start is not None else mean_material())
    sim = Simulator(scene)
    t0 = time.perf_counter()
    grid, steps = [], 0

    def loss_at(vec):
        nonlocal steps
        steps += frames * scene.frame_steps
        try:
            with torch.no_grad():
                X = simulate_frames(scene, frames, param.material(param.unflatten(vec)),
                                    simulator=sim)
            loss = float(trajectory_loss(X, observed[: frames + 1], size))
        except RuntimeError:  # outside the positive-definite range
            return math.inf
        return loss if math.isfinite(loss) else math.inf

    for a in density:
        for t in stretch:
            vec = param.vector().clone()
            vec[0], vec[1], vec[3] = a, t, t  # a, sigma_11, sigma_22
            grid.append((a, t, loss_at(vec), vec))
    da, dt = (min((abs(x - y) for x, y in zip(v[1:], v[:-1], strict=False)), default=1.0)
              for v in (density, stretch))
    chosen = []
    for a, t, loss, vec in sorted(grid, key=lambda g: g[2]):
        if len(chosen) >= keep:
            break
        if all(abs(a - c[0]) > 1.5 * da or abs(t - c[1]) > 1.5 * dt for c in chosen):
            chosen.append((a, t, loss, vec))
    out = []
    for a, t, loss, vec in chosen:
        grid_loss = loss
        for r in range(refine_rounds):
            for i, step in SEARCH_REFINE:
                for sign in (1.0, -1.0):
                    trial = vec.clone()
                    trial[i] += sign * step * 0.5**r
                    lt = loss_at(trial)
                    if lt < loss:
                        vec, loss = trial, lt
                        break
        out.append({"a": a, "t": t, "grid_loss": grid_loss, "loss": loss,
                    "params": vec.tolist()})
    return {"frames": frames, "steps": steps, "wall_time": time.perf_counter() - t0,
            "grid": [[a, t, loss] for a, t, loss, _ in grid], "candidates": out}


def _fit_sgd_run(scene, observed, frames, iterations, lr, momentum, start, start_frames,
                 threshold, entries_lr, entries_from, regularization, density_lr, final_lr,
                 progress, callback, wall_offset=0.0, desc="fit (SGD)", init=None):
    """One SGD run of :func:`fit_material` from the parameter vector ``init`` (default: zero,
    the start material itself); returns ``(best vector, best loss on all frames (inf if never
    reached), history, steps simulated)``."""
    observed = _check_observed(scene, observed, frames)
    size = scene_size(scene)
    param = LogMaterial(start if start is not None else mean_material())
    if init is not None:
        param.set_vector(torch.as_tensor(init, dtype=DTYPE))
    g = param.groups
    groups = [{"params": g["density"], "lr": density_lr, "name": "density"},
              {"params": g["scales"], "lr": lr, "name": "scales"},
              {"params": g["entries"], "lr": lr * entries_lr, "name": "entries"}]
    opt = torch.optim.SGD(groups, lr=lr, momentum=momentum)
    base = [grp["lr"] for grp in opt.param_groups]
    scale = 1.0  # halved at each failure
    sim = Simulator(scene)
    k = min(max(1, start_frames), frames)
    patience = max(1, (2 * iterations) // (3 * max(1, frames)))
    unfreeze = int(entries_from * iterations)
    since_added = 0
    history, steps, failures = [], 0, 0
    stage_best = (math.inf, None)
    best = (math.inf, None)
    t0 = time.perf_counter()
    bar = _progress(iterations, desc, progress)
    prev = param.vector().clone()

    def fail(to):
        nonlocal scale, failures
        param.set_vector(to)
        opt.state.clear()
        scale *= 0.5
        failures += 1

    for it in range(iterations):
        cos = final_lr + (1 - final_lr) * 0.5 * (1 + math.cos(math.pi * it / max(1, iterations)))
        for grp, b0 in zip(opt.param_groups, base, strict=True):
            grp["lr"] = b0 * cos * scale * (0.0 if grp["name"] == "entries" and it < unfreeze
                                            else 1.0)
        opt.zero_grad()
        try:
            X = simulate_frames(scene, k, param.material(), simulator=sim)
        except RuntimeError:
            # The step left the range where the implicit system is positive definite: back to
            # the previous iterate, no momentum, half the learning rate.
            fail(prev)
            X = simulate_frames(scene, k, param.material(), simulator=sim)
        prev = param.vector().clone()
        loss = trajectory_loss(X, observed[: k + 1], size)
        lv = float(loss.detach())
        total = loss
        if regularization > 0:
            total = total + regularization * sum((p**2).sum() for p in g["entries"])
        total.backward()
        steps += k * scene.frame_steps
        for grp in opt.param_groups:  # per-group normalized gradient
            norm = torch.sqrt(sum((p.grad**2).sum() for p in grp["params"]))
            if norm > 0:
                for p in grp["params"]:
                    p.grad /= norm
        reverted = lv > 2 * stage_best[0] and stage_best[1] is not None
        if reverted:
            # Diverging on the current frames: back to the best iterate of this stage.
            fail(stage_best[1])
            prev = stage_best[1].clone()
            for p in param.params:
                p.grad = None
        elif lv < stage_best[0]:
            stage_best = (lv, param.vector().clone())
        rec = {"iteration": it, "loss": lv, "frames": k,
               "wall": wall_offset + time.perf_counter() - t0,
               "params": param.vector().tolist(), "failures": failures}
        if k == frames and lv < best[0] and not reverted:
            best = (lv, param.vector().clone())
        opt.step()
        history.append(rec)
        since_added += 1
        if k < frames and (lv < threshold or since_added >= patience):
            k += 1
            since_added = 0
            stage_best = (math.inf, None)
        bar.update(1)
        bar.set_postfix(loss=f"{lv:.3g}", frames=k)
        if callback is not None:
            callback(it, rec)
    bar.close()
    vec = best[1] if best[1] is not None else param.vector().clone()
    return vec, best[0], history, steps
