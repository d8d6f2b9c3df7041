"""The throw's episode loop, the one that the experiment's methods, the Gymnasium environment
(:class:`diffcloth.envs.basket_throw_env.BasketThrowEnv`) and PPO's episodes all run.

:func:`simulate` advances a state through steps with corner forces from a controller, counts
the steps' rigid fallbacks and, every ``check_every`` steps, the library's intersection check
(:class:`StepCounts`); :func:`run_episode` runs a whole episode of a
:class:`~diffcloth.envs.basket_throw.ThrowTask` with it and returns an :class:`Episode`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, fields

import torch

from ..envs.basket_throw import ThrowTask
from ..tensors import DTYPE

__all__ = ["CHECK_EVERY", "IN_BASKET", "Episode", "StepCounts", "interval_controller",
           "replay_controller", "run_episode", "simulate"]

IN_BASKET = 0.5  # error below which the cloth lies in the basket
CHECK_EVERY = 10  # steps between intersection checks


@dataclass
class StepCounts:
    """What the steps of a stretch of simulation reported: steps with a rigid fallback zone,
    the zones that fell back, the zones that fell back for breaking the move bound, and the
    intersection checks (the most edge-triangle crossings one found, how many ran, how many
    found any; the seconds they took, left out of the forward's time)."""

    fallback_steps: int = 0
    fallback_zones: int = 0
    bounded_zones: int = 0
    intersections_max: int = 0
    intersection_checks: int = 0
    checks_intersected: int = 0
    check_seconds: float = 0.0

    def add(self, other: StepCounts) -> StepCounts:
        """Adds ``other``'s counts to these (the most crossings: the larger); returns self."""
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            setattr(self, f.name, max(a, b) if f.name == "intersections_max" else a + b)
        return self

    def stats(self) -> dict:
        """The counts as a dict (the seconds left out)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "check_seconds"}


def simulate(sim, state, num_steps: int, corners: torch.Tensor, controller=None,
             counts: StepCounts | None = None, check_every: int = 0,
             on_step=None):
    """Advance ``state`` by ``num_steps`` steps of ``sim``, returning the last state.

    ``controller(step, state)`` (``step`` the state's step index, from 0 at the episode's
    start) returns the ``(4, 3)`` forces (N) on the vertices ``corners`` for that step, a
    tensor that may require grad, or ``None`` (no force). The steps' fallbacks and, after
    each step whose index is a multiple of ``check_every`` (0: never), the intersection check
    (:meth:`Simulator.intersections`) are added to ``counts``; the fallbacks' warnings are
    silenced (they are counted instead). ``on_step(state, force)`` is called after each step
    with its new state and the step's corner forces (or ``None``)."""
    n = sim.num_vertices
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fallbacks are counted instead
        for _ in range(num_steps):
            f = None if controller is None else controller(state.step, state)
            force = None
            if f is not None:
                force = torch.zeros((n, 3), dtype=DTYPE).index_copy(0, corners, f)
            state = sim.step(state, force)
            if counts is not None:
                st = state.status
                counts.fallback_steps += int(st.fallback)
                counts.fallback_zones += st.fallback_zones
                counts.bounded_zones += st.bounded_zones
                if check_every and state.step % check_every == 0:
                    c0 = time.perf_counter()
                    hits = len(sim.intersections(state))
                    counts.check_seconds += time.perf_counter() - c0
                    counts.intersection_checks += 1
                    counts.checks_intersected += int(hits > 0)
                    counts.intersections_max = max(counts.intersections_max, hits)
            if on_step is not None:
                on_step(state, f)
    return state


@dataclass
class Episode:
    """One full simulation: the final state, its loss and error, what the steps reported."""

    final_x: torch.Tensor
    loss: torch.Tensor
    error: float
    forward_seconds: float
    steps: int
    counts: StepCounts = field(default_factory=StepCounts)
    corner_forces: torch.Tensor | None = None  # (steps, 4, 3) as applied, detached
    frames: list = field(default_factory=list)  # (x, v) every frame_steps steps
    backward_seconds: float = 0.0
    com: list | None = None  # the final centre of mass (m)

    def stats(self) -> dict:
        return self.counts.stats()


def run_episode(task: ThrowTask, controller, record: bool = False,
                check_every: int = CHECK_EVERY) -> Episode:
    """Simulate one episode of ``task`` from its initial state with :func:`simulate` (the
    controller's forces on the cloth's corners); with ``record``, keeps positions and
    velocities every ``frame_steps`` steps."""
    sim = task.sim
    state = sim.reset()
    applied = torch.zeros((task.num_steps, 4, 3), dtype=DTYPE)
    frames = []
    frame_steps = task.scene.frame_steps
    if record:
        frames.append((state.x.detach().clone(), state.v.detach().clone()))

    def on_step(s, f):
        if f is not None:
            applied[s.step - 1] = f.detach()
        if record and s.step % frame_steps == 0:
            frames.append((s.x.detach().clone(), s.v.detach().clone()))

    counts = StepCounts()
    t0 = time.perf_counter()
    state = simulate(sim, state, task.num_steps, task.corners, controller, counts,
                     check_every, on_step)
    seconds = time.perf_counter() - t0 - counts.check_seconds
    return Episode(final_x=state.x, loss=task.loss(state.x), error=task.error(state.x),
                   forward_seconds=seconds, steps=task.num_steps, counts=counts,
                   corner_forces=applied, frames=frames,
                   com=task.centre_of_mass(state.x.detach()).tolist())


def interval_controller(task: ThrowTask, u: torch.Tensor):
    """The controller of per-interval corner forces ``u`` ``(K, 4, 3)``."""
    window = u.shape[0] * task.interval_steps

    def control(step, state):
        return u[step // task.interval_steps] if step < window else None

    return control


def replay_controller(forces: torch.Tensor):
    """The controller that applies recorded per-step corner forces ``(steps, 4, 3)``."""
    active = forces.detach().abs().sum(dim=(1, 2)) > 0

    def control(step, state):
        return forces[step] if step < forces.shape[0] and bool(active[step]) else None

    return control
