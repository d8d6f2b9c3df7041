"""Material estimation from an observed cloth trajectory (the paper's Table 2).

Given a scene (mesh, handles, wind, gravity, time step) and an observed trajectory of the cloth,
estimate the material: the areal density, the 6x4 stretching table and the 3x5 bending table
of the Wang 2011 model (40 numbers).

Methods:

- :func:`fit_material`: the paper's method. Gradient descent (SGD with momentum) through the
  differentiable simulator on the squared position error of the first ``frames`` frames, with
  a curriculum: the fit starts on a few frames and adds one frame each time the loss falls
  below a threshold. Starts from the mean of the ten Wang 2011 fabrics.
- :func:`physical_estimate`: the simple physical baseline. Density from the total external
  force over the observed acceleration at the start, an isotropic stretching stiffness from the
  largest vertical deformation at the end, the mean bending table.
- :func:`fit_material_lbfgs_fd`: L-BFGS (``torch.optim.LBFGS``) on central finite-difference
  gradients of the same loss, with the same parameterization.

Parameterization (:class:`LogMaterial`, 45 numbers): log-multipliers of the start
material, in two levels. A few scale factors (the density; one log-scale per stretching
column c11, c12, c22, c33; one for the bending table) keep the start's relative structure
over the samples; per-entry log-deviations (24 stretching, 15 bending) refine it. Density
stays positive and no c11/c22/c33/bending entry changes sign whatever the optimizer does (the
Wang tables hold negative entries, e.g. some c33 values); c12 is written as a correlation,
``c12 = sqrt(c11 c22) tanh(.)``, so ``c11 c22 > c12^2`` holds for every stretching sample and
the implicit step matrix cannot become indefinite through c12. A unit step in a parameter is
the same relative change for every entry, which puts quantities of very different scales
(N/m versus 1e-5 N m) on one footing.

Fitting (:func:`fit_material`): ``torch.optim.SGD`` with momentum and three parameter groups
(density; the scale factors; the entries), each group's gradient normalized to unit norm
before the step (so the learning rate is a step length in log units; the density's gradient
is 10-100 times the others' and its curvature near the fit far larger, which made one
learning rate for all either useless for the tables or unstable for the density). The
entries are frozen during the first quarter of the iterations (the scales first), and a small
penalty ``0.1 sum(entries^2)`` pulls the weakly identified entries towards the start's
structure. The frame curriculum of the paper: the loss starts on 5 frames and a frame is added
each time the loss falls below a threshold (or after a patience). The learning rates follow a
cosine decay. Before SGD, a forward-only grid search over the density and c11/c22 log-scales
on the first 8 frames (:func:`scale_search`) picks the starting points of the SGD runs; the
run with the lowest loss on the fitted frames is kept.

Errors (:func:`trajectory_error`, :func:`parameter_errors`): trajectory
``E(X) = 1/(T n L) sum_t sum_i |X_ti - Y_ti|`` (L the cloth size, |.| Euclidean, frames 1..T);
parameters ``|P - P0|_F / |P0|_F`` for the density, the linear stretching part (row 0 of the
table), the non-linear part (rows 1-5) and the bending table.

Runtime: ``runtime_per_step_iter`` is the method's wall time (everything it ran, searches and
all runs included) divided by its optimizer iterations and by the time steps of the fitted
window (frames x steps per frame): the cost of one iteration per simulated step of the
trajectory it fits. An SGD iteration is one rollout with its backward pass; an L-BFGS
iteration on finite differences is 2 x 45 + 1 rollouts and its line search.
``seconds_per_simulated_step`` is the wall time over all time steps simulated.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from .material import Material, list_presets
from .scene import DTYPE, Cloth, Scene
from .simulator import Simulator

__all__ = [
    "FitResult", "LogMaterial", "fit_material", "fit_material_lbfgs_fd", "mean_material",
    "parameter_errors", "physical_estimate", "scale_search", "scene_size", "simulate_frames",
    "trajectory_error", "trajectory_loss",
]  # fmt: skip

ERROR_KEYS = ("density_err", "nonlinear_stretch_err", "linear_stretch_err", "bending_err")


# --- errors -------------------------------------------------------------------------------------


def scene_size(scene: Scene) -> float:
    """Cloth size L in m: the largest side of the bounding box of the first cloth's rest shape
    (material coordinates)."""
    uv = scene.cloths[0].mesh.require_material_coords().detach().reshape(-1, 2)
    return float((uv.max(0).values - uv.min(0).values).max())


def trajectory_error(X: torch.Tensor, Y: torch.Tensor, size: float) -> float:
    """``E(X) = 1/(T n L) sum_{t=1..T} sum_i |X_ti - Y_ti|`` as a fraction (not percent).

    Args:
        X, Y: ``(T+1, n, 3)`` positions in m (frame 0 the initial state, not counted).
        size: the cloth size L in m.
    """
    if X.shape != Y.shape or X.dim() != 3 or X.shape[-1] != 3:
        raise ValueError(f"X and Y must both have shape (T+1, n, 3), got {tuple(X.shape)} and "
                         f"{tuple(Y.shape)}")
    if X.shape[0] < 2:
        raise ValueError(f"need at least 2 frames, got {X.shape[0]}")
    d = (X[1:].detach() - Y[1:].detach()).norm(dim=-1)
    return float(d.sum() / (d.shape[0] * d.shape[1] * size))


def _rel(p: torch.Tensor, p0: torch.Tensor) -> float:
    return float((p.detach() - p0.detach()).norm() / p0.detach().norm())


def parameter_errors(material: Material, truth: Material) -> dict[str, float]:
    """Relative errors ``|P - P0|_F / |P0|_F`` (fractions) of ``material`` against ``truth``.

    Keys: ``density_err``, ``linear_stretch_err`` (stretching row 0), ``nonlinear_stretch_err``
    (rows 1-5), ``bending_err``. Effective values (multipliers and ``thicken`` folded in) are
    compared.
    """
    s, s0 = material.effective_stretching(), truth.effective_stretching()
    return {
        "density_err": _rel(material.effective_density(), truth.effective_density()),
        "linear_stretch_err": _rel(s[0], s0[0]),
        "nonlinear_stretch_err": _rel(s[1:], s0[1:]),
        "bending_err": _rel(material.effective_bending(), truth.effective_bending()),
    }


# --- parameterization ---------------------------------------------------------------------------


def mean_material(names: Sequence[str] | None = None) -> Material:
    """The element-wise mean of the presets ``names`` (default: all ten Wang 2011 fabrics)."""
    return Material.mean([Material.preset(n) for n in (names or list_presets())])


class LogMaterial:
    """The structured log-parameterization of a reference material (module docstring).

    ``params`` is ``[a (), sigma (4,), s (6, 4), beta (), b (3, 5)]`` (float64, zero at the
    reference, leaves that require grad); for column j of stretching sample (row) i::

        density          = d0 * exp(a)
        c11, c22, c33    = S0_ij * exp(sigma_j + s_ij)       (same sign as S0_ij)
        c12              = sqrt(c11 c22) * tanh(atanh(r0_i) + sigma_1 + s_i1),
                           r0_i = S0_i,12 / sqrt(S0_i,11 S0_i,22)
        bending          = B0 * exp(beta + b)

    ``sigma`` (one log-scale per stretching column: c11, c12 (as a correlation), c22, c33)
    and ``beta`` (one for the bending table) are the few scale factors: they keep the
    reference's relative structure over the samples. The Wang fabrics differ mostly by such
    column scales (c11 and c22 span 12 to 2000 N/m while c33 spans 14 to 105), which a single
    scale cannot follow. ``s`` and ``b`` are the per-entry log-deviations from that
    structure. The c12 form
    keeps ``c11 c22 > c12^2`` for every stretching sample, so no iterate can make the implicit
    step matrix indefinite through c12 (c12 may change sign, as it does across the Wang
    fabrics). :attr:`groups` names the parameter groups (``density``, ``scales``,
    ``entries``); :meth:`material` builds the :class:`Material` (differentiable in
    ``params``); :meth:`vector` / :meth:`set_vector` flatten them to :attr:`num_params` (45).
    """

    def __init__(self, reference: Material):
        self.reference = reference
        d0 = reference.effective_density().detach()
        s0 = reference.effective_stretching().detach()
        b0 = reference.effective_bending().detach()
        self._ref = (d0, s0, b0)
        prod = s0[:, 0] * s0[:, 2]
        self._c12_tanh = bool((prod > 0).all())
        if self._c12_tanh:
            r0 = (s0[:, 1] / prod.sqrt()).clamp(-0.999, 0.999)
            self._z0 = torch.atanh(r0)
        zeros = [torch.zeros((), dtype=d0.dtype), torch.zeros(4, dtype=d0.dtype),
                 torch.zeros_like(s0), torch.zeros((), dtype=d0.dtype), torch.zeros_like(b0)]
        self.params = [t.requires_grad_(True) for t in zeros]
        a, sigma, s, beta, b = self.params
        self.groups = {"density": [a], "scales": [sigma, beta], "entries": [s, b]}

    @property
    def num_params(self) -> int:
        return sum(p.numel() for p in self.params)

    def material(self, params: Sequence[torch.Tensor] | None = None) -> Material:
        a, sigma, s, beta, b = self.params if params is None else params
        d0, s0, b0 = self._ref
        scaled = s0 * torch.exp(sigma + s)
        if self._c12_tanh:
            c12 = (scaled[:, 0] * scaled[:, 2]).sqrt() * torch.tanh(self._z0 + sigma[1]
                                                                    + s[:, 1])
            stretching = torch.stack([scaled[:, 0], c12, scaled[:, 2], scaled[:, 3]], dim=1)
        else:
            stretching = scaled
        return Material(density=d0 * torch.exp(a), stretching=stretching,
                        bending=b0 * torch.exp(beta + b), name="estimate")

    def vector(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.params])

    def unflatten(self, vec: torch.Tensor) -> list[torch.Tensor]:
        out, k = [], 0
        for p in self.params:
            out.append(vec[k:k + p.numel()].reshape(p.shape))
            k += p.numel()
        return out

    def set_vector(self, vec: torch.Tensor) -> None:
        with torch.no_grad():
            for p, v in zip(self.params, self.unflatten(vec), strict=True):
                p.copy_(v)


# --- simulation ---------------------------------------------------------------------------------


def _with_material(scene: Scene, material: Material) -> Scene:
    """A shallow copy of ``scene`` whose first cloth has ``material`` (the scene is untouched)."""
    c = scene.cloths[0]
    cloth = Cloth(mesh=c.mesh, material=material, transform=c.transform, velocity=c.velocity)
    return scene.replace(cloths=[cloth, *scene.cloths[1:]])


def simulate_frames(scene: Scene, num_frames: int, material: Material | None = None,
                    simulator: Simulator | None = None) -> torch.Tensor:
    """Positions ``(num_frames + 1, n, 3)`` at frames 0..num_frames (every ``frame_steps``-th
    step), differentiable in the material's tensors. ``material`` replaces the first cloth's
    material (``scene`` itself is not modified)."""
    if material is not None:
        scene = _with_material(scene, material)
    sim = Simulator(scene) if simulator is None else simulator
    if simulator is not None and material is not None:
        sim.scene = scene
    X = sim.rollout(num_frames * scene.frame_steps)
    return X[:: scene.frame_steps]


def trajectory_loss(X: torch.Tensor, Y: torch.Tensor, size: float) -> torch.Tensor:
    """The fitting loss: mean over frames 1..T and vertices of ``|X - Y|^2 / L^2``, scaled by
    1e4 (so a loss of 1 is an RMS error of 1% of the cloth size)."""
    return ((X[1:] - Y[1:]) ** 2).sum(-1).mean() / size**2 * 1e4


@dataclass
class FitResult:
    """What an estimation method returns.

    Attributes:
        method: its name.
        material: the estimated :class:`Material` (detached tensors).
        wall_time: seconds the method took.
        steps_simulated: time steps simulated over all iterations.
        iterations: optimizer iterations (0 for the physical estimate).
        history: one dict per iteration: ``iteration``, ``loss``, ``frames`` (frames in the
            loss), ``wall`` (s since the start), and the ``params`` vector (the 45
            :class:`LogMaterial` parameters).
        restarts: for :func:`fit_material`, one dict per run (``run``, ``start`` (index of
            the search candidate), ``init``, ``momentum``, ``best_loss`` on the fitted frames,
            ``steps``, ``wall_time``, ``chosen``).
        search: for :func:`fit_material`, the :func:`scale_search` result (or None).
        window_steps: time steps of the fitted window (frames x steps per frame).
    """

    method: str
    material: Material
    wall_time: float
    steps_simulated: int
    iterations: int
    history: list[dict] = field(default_factory=list)
    restarts: list[dict] = field(default_factory=list)
    search: dict | None = None
    window_steps: int = 0

    @property
    def runtime_per_step_iter(self) -> float | None:
        """Wall time / (iterations * window steps); None without iterations."""
        if not (self.iterations and self.window_steps):
            return None
        return self.wall_time / (self.iterations * self.window_steps)

    @property
    def seconds_per_simulated_step(self) -> float | None:
        """Wall time / time steps simulated; None without steps."""
        return self.wall_time / self.steps_simulated if self.steps_simulated else None


def _check_observed(scene: Scene, observed: torch.Tensor, frames: int) -> torch.Tensor:
    observed = torch.as_tensor(observed, dtype=DTYPE)
    n = scene.cloths[0].mesh.num_vertices
    if observed.dim() != 3 or observed.shape[1:] != (n, 3):
        raise ValueError(f"observed must have shape (T+1, {n}, 3), got {tuple(observed.shape)}")
    if observed.shape[0] < frames + 1:
        raise ValueError(f"observed has {observed.shape[0]} frames, fitting {frames} frames "
                         f"needs {frames + 1} (frame 0 included)")
    return observed.detach()


def _progress(total: int, desc: str, enabled: bool):
    import sys

    from tqdm import tqdm

    # quiet unless stdout and stderr are terminals (logs, pools): a bar floods a log
    on_terminal = sys.stdout.isatty() and sys.stderr.isatty()
    return tqdm(total=total, desc=desc, leave=False, disable=not (enabled and on_terminal))


# --- the paper's method -------------------------------------------------------------------------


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


# --- baselines ----------------------------------------------------------------------------------


def physical_estimate(scene: Scene, observed: torch.Tensor, frames: int = 25,
                      start: Material | None = None) -> FitResult:
    """The simple physical baseline (no simulation of the candidate material).

    - Density: at the start the cloth is flat and at rest, so no internal force acts and
      ``rho * A_i * (a_i - g) = f_wind,i`` for each free vertex (A_i its lumped rest area,
      a_i the observed acceleration ``2 (x_1 - x_0) / h^2`` over the first frame from rest,
      f_wind on the initial geometry); least squares over the free vertices gives rho.
    - Stretching: isotropic. The held top edge carries the weight and the vertical wind load,
      ``W = |rho L^2 g| + |f_wind,z|``, over the width L; with the largest vertical Green strain
      ``e`` of the observed cloth in frames 1..frames, ``k = W / (L e)`` and the table holds
      ``k/2`` for c11, c22 and c33 (the simulator uses twice the table value), 0 for c12, in
      every row.
    - Bending: that of ``start`` (default: the mean of the ten fabrics).
    """
    observed = _check_observed(scene, observed, frames)
    t0 = time.perf_counter()
    sim = Simulator(scene)
    m = sim.model
    h = scene.frame_time
    free = torch.ones(m.num_vertices, dtype=torch.bool)
    free[sim._handle_nodes] = False
    area = torch.zeros(m.num_vertices, dtype=DTYPE)
    area.index_add_(0, m.faces.reshape(-1), (m.face_area / 3).repeat_interleave(3))
    g = scene.gravity.detach()

    def wind_force(x, v):
        f = torch.zeros_like(x)
        tri = x[m.faces]
        nrm = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nrm = nrm / nrm.norm(dim=1, keepdim=True).clamp_min(1e-300)
        vrel = scene.wind.velocity.detach() - v[m.faces].mean(1)
        vn = (nrm * vrel).sum(1, keepdim=True)
        ff = scene.wind.density.detach() * m.face_area[:, None] * (
            vn.abs() * vn * nrm) + scene.wind.drag.detach() * m.face_area[:, None] * (
            vrel - vn * nrm)
        f.index_add_(0, m.faces.reshape(-1), (ff / 3).repeat_interleave(3, dim=0))
        return f

    # From rest (the initial velocity of the observed scene is zero), x1 - x0 = a h^2 / 2.
    x0, x1 = observed[0], observed[1]
    acc = 2 * (x1 - x0) / h**2
    fw = wind_force(x0, torch.zeros_like(x0))
    r = acc - g
    # least squares over the free vertices of rho * A_i * r_i = f_wind,i
    ar = area[free, None] * r[free]
    den = float((ar**2).sum())
    rho = float((ar * fw[free]).sum()) / den if den > 0 else float(mean_material().density)
    rho = max(rho, 1e-2)
    # largest vertical strain: edges whose rest direction is vertical (along v)
    uv = m.face_uv.reshape(-1, 2)
    fcorner = m.faces.reshape(-1)
    vert_uv = torch.zeros(m.num_vertices, 2, dtype=DTYPE)
    vert_uv[fcorner] = uv
    e = m.edges
    du = vert_uv[e[:, 1]] - vert_uv[e[:, 0]]
    vertical = (du[:, 0].abs() < 1e-9) & (du[:, 1].abs() > 0)
    rest = du[vertical].norm(dim=1)
    cur = (observed[1:frames + 1][:, e[vertical, 1]] - observed[1:frames + 1][:, e[vertical, 0]]
           ).norm(dim=-1)
    strain = float(((cur / rest) ** 2 - 1).max() / 2)
    size = scene_size(scene)
    fw_end = wind_force(observed[frames], (observed[frames] - observed[frames - 1]) / h)
    weight = rho * float(area.sum()) * float(g.norm()) + float(fw_end[:, 2].abs().sum())
    k = weight / (size * max(strain, 1e-6))
    row = torch.tensor([k / 2, 0.0, k / 2, k / 2], dtype=DTYPE)
    mean = mean_material() if start is None else start
    material = Material(density=torch.tensor(rho, dtype=DTYPE), stretching=row.repeat(6, 1),
                        bending=mean.effective_bending().detach().clone(), name="physical")
    return FitResult("baseline (force/accel.)", material, time.perf_counter() - t0, 0, 0, [])


def fit_material_lbfgs_fd(scene: Scene, observed: torch.Tensor, frames: int = 25,
                          iterations: int = 3, eps: float = 1e-4, start: Material | None = None,
                          lr: float = 1.0, history_size: int = 10, progress: bool = True
                          ) -> FitResult:
    """L-BFGS (``torch.optim.LBFGS``, strong-Wolfe line search) on central finite-difference
    gradients of :func:`trajectory_loss` on all ``frames`` frames, in the parameterization of
    :class:`LogMaterial`, from the same start as :func:`fit_material`.

    Each gradient costs ``2 * 45`` rollouts (plus one for the loss) of ``frames`` frames, which
    is why few iterations are affordable: the experiment gives it 2 iterations, a wall time of
    the order of the SGD fit's 150 iterations. ``iterations`` counts L-BFGS iterations; every
    function evaluation (line-search ones included) is recorded in ``history``.
    """
    observed = _check_observed(scene, observed, frames)
    size = scene_size(scene)
    param = LogMaterial(start if start is not None else mean_material())
    sim = Simulator(scene)
    target = observed[: frames + 1]
    history, steps = [], 0
    t0 = time.perf_counter()
    n = param.num_params
    bar = _progress(iterations * (2 * n + 1), "fit (L-BFGS, FD)", progress)

    def loss_at(vec):
        nonlocal steps
        steps += frames * scene.frame_steps
        bar.update(1)
        try:
            with torch.no_grad():
                X = simulate_frames(scene, frames, param.material(param.unflatten(vec)),
                                    simulator=sim)
        except RuntimeError:  # outside the positive-definite range: a wall for the search
            return 1e6
        return float(trajectory_loss(X, target, size))

    x = torch.zeros(n, dtype=DTYPE, requires_grad=True)
    with torch.no_grad():
        x.copy_(param.vector())
    opt = torch.optim.LBFGS([x], lr=lr, max_iter=1, history_size=history_size,
                            line_search_fn="strong_wolfe")

    def closure():
        vec = x.detach().clone()
        f = loss_at(vec)
        grad = torch.zeros(n, dtype=DTYPE)
        for i in range(n):
            e = torch.zeros(n, dtype=DTYPE)
            e[i] = eps
            grad[i] = (loss_at(vec + e) - loss_at(vec - e)) / (2 * eps)
        x.grad = grad
        history.append({"iteration": len(history), "loss": f, "frames": frames,
                        "wall": time.perf_counter() - t0, "params": vec.tolist()})
        bar.set_postfix(loss=f"{f:.3g}")
        return torch.tensor(f, dtype=DTYPE)

    for _ in range(iterations):
        opt.step(closure)
    bar.close()
    # the best evaluated point (L-BFGS may end on a line-search trial)
    best = min(history, key=lambda r: r["loss"])
    param.set_vector(torch.tensor(best["params"], dtype=DTYPE))
    material = param.material().clone()
    return FitResult("L-BFGS, finite diff.", material, time.perf_counter() - t0, steps,
                     iterations, history, window_steps=frames * scene.frame_steps)
