"""The SGD runs of :func:`~diffcloth.estimation.fit_material`, one at a time or as one batch.

An :class:`SGDRun` holds one run's state (its :class:`LogMaterial`, optimizer, curriculum,
best iterates, history) and splits an iteration in three: :meth:`SGDRun.begin` (the learning
rates, the material to simulate), :meth:`SGDRun.loss` (the loss of the simulated frames) and,
after the backward, :meth:`SGDRun.end` (the normalized step and the curriculum).
:func:`run_alone` simulates each iteration with a :class:`~diffcloth.Simulator`;
:func:`run_batch` simulates the iterations of ``B`` runs (of one or several observed
sequences on one cloth mesh) as one :class:`~diffcloth.BatchSimulator` rollout and one
backward. A batched run gives the numbers of the same run alone: each scene of a batch is
stepped as its own simulator steps it, bit for bit; the batch simulates the frames of the run
that has the most in its loss, and a run's loss reads its own first frames only (the later
frames reach its gradient as zeros).

:class:`BatchLosses` scores many parameter vectors forward only (the scale search) in
batched rollouts.
"""

from __future__ import annotations

import math
import time

import torch

from ..batch import BatchSimulator
from ..simulator import Simulator
from ..tensors import DTYPE
from .metrics import scene_size, trajectory_loss
from .parametrization import LogMaterial, mean_material
from .rollout import _check_observed, _progress, simulate_frames


class SGDRun:
    """One SGD run of :func:`~diffcloth.estimation.fit_material` on ``(scene, observed)``
    from the parameter vector ``init`` (default: zero, the start material itself); the other
    arguments are :func:`fit_material`'s. After the iterations, :meth:`result` is ``(best
    vector, best loss on all frames (inf if never reached), history, steps simulated)``."""

    def __init__(self, scene, observed, frames, iterations, lr, momentum, start, start_frames,
                 threshold, entries_lr, entries_from, regularization, density_lr, final_lr,
                 wall_offset=0.0, init=None):
        self.scene, self.frames, self.iterations = scene, frames, iterations
        self.observed = _check_observed(scene, observed, frames)
        self.size = scene_size(scene)
        self.threshold, self.regularization, self.final_lr = threshold, regularization, final_lr
        self.wall_offset = wall_offset
        self.param = param = LogMaterial(start if start is not None else mean_material())
        if init is not None:
            param.set_vector(torch.as_tensor(init, dtype=DTYPE))
        g = param.groups
        groups = [{"params": g["density"], "lr": density_lr, "name": "density"},
                  {"params": g["scales"], "lr": lr, "name": "scales"},
                  {"params": g["entries"], "lr": lr * entries_lr, "name": "entries"}]
        self.opt = torch.optim.SGD(groups, lr=lr, momentum=momentum)
        self.base = [grp["lr"] for grp in self.opt.param_groups]
        self.scale = 1.0  # halved at each failure
        self._simulator = None
        self.k = min(max(1, start_frames), frames)
        self.patience = max(1, (2 * iterations) // (3 * max(1, frames)))
        self.unfreeze = int(entries_from * iterations)
        self.since_added = 0
        self.history, self.steps, self.failures = [], 0, 0
        self.stage_best = (math.inf, None)
        self.best = (math.inf, None)
        self.t0 = time.perf_counter()
        self.prev = param.vector().clone()
        self._lv = None

    @property
    def simulator(self) -> Simulator:
        """This run's own simulator (made when first needed)."""
        if self._simulator is None:
            self._simulator = Simulator(self.scene)
        return self._simulator

    def begin(self, it: int):
        """Iteration ``it``'s learning rates set and gradients zeroed; the material to
        simulate (on the graph of the parameters)."""
        iterations, final_lr = self.iterations, self.final_lr
        cos = final_lr + (1 - final_lr) * 0.5 * (1 + math.cos(math.pi * it / max(1, iterations)))
        for grp, b0 in zip(self.opt.param_groups, self.base, strict=True):
            grp["lr"] = b0 * cos * self.scale * (
                0.0 if grp["name"] == "entries" and it < self.unfreeze else 1.0)
        self.opt.zero_grad()
        return self.param.material()

    def _fail(self, to):
        self.param.set_vector(to)
        self.opt.state.clear()
        self.scale *= 0.5
        self.failures += 1

    def retry(self):
        """The step left the range where the implicit system is positive definite: back to
        the previous iterate, no momentum, half the learning rate; the material to simulate
        instead."""
        self._fail(self.prev)
        return self.param.material()

    def loss(self, X: torch.Tensor) -> torch.Tensor:
        """The loss to differentiate (the fit loss plus the entries' penalty) of the frames
        ``X`` ``(k + 1, n, 3)`` simulated from this iteration's material."""
        self.prev = self.param.vector().clone()
        loss = trajectory_loss(X, self.observed[: self.k + 1], self.size)
        self._lv = float(loss.detach())
        total = loss
        if self.regularization > 0:
            total = total + self.regularization * sum(
                (p**2).sum() for p in self.param.groups["entries"])
        return total

    def end(self, it: int) -> dict:
        """After the backward: the per-group normalized step, the reverts and the curriculum;
        returns the iteration's history record."""
        param, lv, opt = self.param, self._lv, self.opt
        self.steps += self.k * self.scene.frame_steps
        for grp in opt.param_groups:  # per-group normalized gradient
            norm = torch.sqrt(sum((p.grad**2).sum() for p in grp["params"]))
            if norm > 0:
                for p in grp["params"]:
                    p.grad /= norm
        reverted = lv > 2 * self.stage_best[0] and self.stage_best[1] is not None
        if reverted:
            # Diverging on the current frames: back to the best iterate of this stage.
            self._fail(self.stage_best[1])
            self.prev = self.stage_best[1].clone()
            for p in param.params:
                p.grad = None
        elif lv < self.stage_best[0]:
            self.stage_best = (lv, param.vector().clone())
        rec = {"iteration": it, "loss": lv, "frames": self.k,
               "wall": self.wall_offset + time.perf_counter() - self.t0,
               "params": param.vector().tolist(), "failures": self.failures}
        if self.k == self.frames and lv < self.best[0] and not reverted:
            self.best = (lv, param.vector().clone())
        opt.step()
        self.history.append(rec)
        self.since_added += 1
        if self.k < self.frames and (lv < self.threshold or self.since_added >= self.patience):
            self.k += 1
            self.since_added = 0
            self.stage_best = (math.inf, None)
        return rec

    def result(self) -> tuple:
        vec = self.best[1] if self.best[1] is not None else self.param.vector().clone()
        return vec, self.best[0], self.history, self.steps


def run_alone(run: SGDRun, progress: bool, callback, desc: str) -> tuple:
    """The iterations of ``run``, each one rollout of its own simulator; its result."""
    bar = _progress(run.iterations, desc, progress)
    for it in range(run.iterations):
        material = run.begin(it)
        try:
            X = simulate_frames(run.scene, run.k, material, simulator=run.simulator)
        except RuntimeError:
            X = simulate_frames(run.scene, run.k, run.retry(), simulator=run.simulator)
        run.loss(X).backward()
        rec = run.end(it)
        bar.update(1)
        bar.set_postfix(loss=f"{rec['loss']:.3g}", frames=run.k)
        if callback is not None:
            callback(it, rec)
    bar.close()
    return run.result()


def check_batchable(scenes) -> int:
    """The scenes' common ``frame_steps`` (``ValueError`` when they differ); their other
    shared parts are :class:`~diffcloth.BatchSimulator`'s to check."""
    steps = {s.frame_steps for s in scenes}
    if len(steps) != 1:
        raise ValueError(f"a batch of fits needs one frame_steps for all its scenes, got "
                         f"{sorted(steps)}")
    return steps.pop()


def _parameters(sim: Simulator, material):
    return sim.parameters([material, *(c.material for c in sim.scene.cloths[1:])])


def run_batch(runs: list[SGDRun], progress: bool, callback, desc: str = "fit (SGD, batch)"
              ) -> list[tuple]:
    """The iterations of all ``runs`` (their scenes on one cloth mesh, one ``frame_steps``,
    and the same number of iterations), each iteration one batched rollout of the frames
    that the runs' losses need and one backward; each run's result, as :func:`run_alone`
    gives it. A run whose rollout fails within its frames is retried alone, as
    :func:`run_alone` retries it. ``callback(run index, iteration, record)``."""
    fs = check_batchable([r.scene for r in runs])
    iterations = {r.iterations for r in runs}
    if len(iterations) != 1:
        raise ValueError(f"the runs of a batch need one number of iterations, got "
                         f"{sorted(iterations)}")
    bsim = BatchSimulator.from_simulators([r.simulator for r in runs])
    iterations = iterations.pop()
    bar = _progress(iterations, desc, progress)
    for it in range(iterations):
        params = [_parameters(sim, r.begin(it)) for r, sim in zip(runs, bsim.simulators,
                                                                   strict=True)]
        X = bsim.rollout(max(r.k for r in runs) * fs, params=params)
        totals = []
        for b, r in enumerate(runs):
            Xb = X[b, : r.k * fs + 1 : fs]
            if not bool(torch.isfinite(Xb.detach()).all()):  # failed within its own frames
                Xb = simulate_frames(r.scene, r.k, r.retry(), simulator=r.simulator)
            totals.append(r.loss(Xb))
        sum(totals).backward()  # each run's parameters get their own loss's gradient
        for b, r in enumerate(runs):
            rec = r.end(it)
            if callback is not None:
                callback(b, it, rec)
        bar.update(1)
        bar.set_postfix(loss=f"{min(r.history[-1]['loss'] for r in runs):.3g}",
                        frames=max(r.k for r in runs))
    bar.close()
    return [r.result() for r in runs]


# BatchLosses' largest batch: per scene, a batch of 8 steps a 16x16 or 32x32 mesh in 0.78-0.85
# of the time of one scene alone (bench_batch); larger batches gain little more, and each
# slot costs a simulator.
MAX_BATCH = 8


class BatchLosses:
    """Forward-only fit losses of many ``(problem, parameter vector)`` items, in batched
    rollouts of at most ``max_batch`` scenes. ``problems``: ``(scene, observed)`` pairs on
    one cloth mesh; ``params``: each problem's :class:`LogMaterial` (what its vectors
    parameterize); ``frames``: the frames simulated and scored. A scene that fails (or is
    not finite) scores ``inf``, as a failing single rollout does in the scale search. The
    batches are composed from a pool of simulators per problem
    (:meth:`~diffcloth.BatchSimulator.from_simulators`), made as a batch first needs them."""

    def __init__(self, problems, params: list[LogMaterial], frames: int,
                 max_batch: int = MAX_BATCH):
        self.problems, self.params, self.frames = problems, params, frames
        self.fs = check_batchable([s for s, _ in problems])
        self.size = [scene_size(s) for s, _ in problems]
        self.max_batch = max_batch
        self.pools: list[list[Simulator]] = [[Simulator(s)] for s, _ in problems]
        BatchSimulator.from_simulators([pool[0] for pool in self.pools])  # shared: checked

    def __call__(self, items: list[tuple[int, torch.Tensor]]) -> list[float]:
        out = []
        for i in range(0, len(items), self.max_batch):
            out += self._chunk(items[i:i + self.max_batch])
        return out

    def _chunk(self, items) -> list[float]:
        sims, used = [], [0] * len(self.problems)
        for p, _ in items:  # the j-th item of problem p on its j-th simulator
            pool = self.pools[p]
            if used[p] == len(pool):
                pool.append(Simulator(self.problems[p][0]))
            sims.append(pool[used[p]])
            used[p] += 1
        bsim = BatchSimulator.from_simulators(sims)
        fs, frames = self.fs, self.frames
        with torch.no_grad():
            params = [_parameters(sim, self.params[p].material(self.params[p].unflatten(v)))
                      for sim, (p, v) in zip(bsim.simulators, items, strict=True)]
            X = bsim.rollout(frames * fs, params=params)[:, ::fs]
        out = []
        for b, (p, _) in enumerate(items):
            loss = float(trajectory_loss(X[b], self.problems[p][1][: frames + 1],
                                         self.size[p]))
            out.append(loss if math.isfinite(loss) else math.inf)
        return out
