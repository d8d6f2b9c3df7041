"""The growth of the gradient backwards through a simulator's steps, watched during the backward
pass: a rollout whose gradient with respect to its early states grows a millionfold over the
horizon is so sensitive to them (chaotic motion, stiff contact) that its exact gradient need
not predict the loss's change under any finite perturbation, and the simulator says so instead
of returning it silently.

Each :class:`~diffcloth.Simulator` owns a :class:`GradientMonitor`. Its steps tag the step
operator's autograd context with the monitor and the step's index (:func:`stepping`); the
operator's backward reports the norm of the gradient it passes to the step's start state
(positions and velocities), and the monitor compares it with the one that entered the backward
pass at its last step.
"""

from __future__ import annotations

import contextlib
import math
import threading
import warnings

# A gradient this many times larger at an earlier state than at the rollout's end is reported.
GROWTH_LIMIT = 1e6

_local = threading.local()


class GradientMonitor:
    """The gradient's growth backwards through one simulator's steps, in the last backward
    pass: ``growth`` (the largest ratio of the gradient's norm at a step's start state to its
    norm at the last step the pass entered), ``steps`` (how many steps the pass went back),
    ``history`` (each step's ``(step, norm)``, from the last step back; a step whose start
    state needs no gradient, such as the first of a rollout from the scene's initial state,
    reports none) and whether it has warned (once per monitor, a ``RuntimeWarning``)."""

    def __init__(self, limit: float = GROWTH_LIMIT):
        self.limit = float(limit)
        self.growth = 1.0
        self.steps = 0
        self.warned = False
        self.history: list[tuple[int, float]] = []  # (step, norm) of the last pass, in order
        self._end = None  # (step, norm) where the current pass entered
        self._last_step = None

    def record(self, step: int, norm: float) -> None:
        """The norm of the gradient at the start state of step ``step`` (0-based)."""
        if self._last_step is None or step >= self._last_step:  # a new backward pass
            self._end = (step, norm)
            self.growth, self.steps = 1.0, 0
            self.history = []
        self._last_step = step
        self.history.append((step, norm))
        end_step, end_norm = self._end
        if not (end_norm > 0 and math.isfinite(norm)):
            return
        growth = norm / end_norm
        self.steps = end_step - step + 1
        self.growth = max(self.growth, growth)
        if growth > self.limit and not self.warned:
            self.warned = True
            warnings.warn(
                f"the gradient grew {growth:.1e}-fold backwards over {self.steps} steps (from "
                f"step {end_step} back to step {step}): the rollout is that sensitive to its "
                "earlier states (chaotic motion, or stiff contact such as ArcSim's linearized "
                "one), and an exact gradient over such a horizon need not predict the loss's "
                "change under any finite perturbation. Shorten the horizon the gradient sees "
                "(Simulator.rollout(gradient_horizon=K), truncated backpropagation), add "
                "damping, or compare with finite differences (this warning is given once per "
                "Simulator; Simulator.gradient_monitor.growth holds the last pass's growth).",
                RuntimeWarning, stacklevel=2)


@contextlib.contextmanager
def stepping(monitor: GradientMonitor | None, step: int):
    """Tags the step operator called inside with ``(monitor, step)`` for its backward."""
    previous = getattr(_local, "current", None)
    _local.current = None if monitor is None else (monitor, step)
    try:
        yield
    finally:
        _local.current = previous


def current():
    """The ``(monitor, step)`` of the step being taken on this thread, or None."""
    return getattr(_local, "current", None)
