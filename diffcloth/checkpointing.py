"""The loop of :meth:`Simulator.rollout <diffcloth.Simulator.rollout>`, and its rollouts in
bounded memory: gradient checkpointing of the steps.

A rollout differentiated as it is keeps every step's autograd graph until the backward,
each step's Cholesky factor with it (:func:`diffcloth.ops.factor_memory`): memory grows with
the number of steps. ``rollout(..., checkpoint_every=k)`` cuts the rollout into segments of
``k`` steps (the last one shorter when ``k`` does not divide the steps) and runs each under
``torch.utils.checkpoint.checkpoint(..., use_reentrant=False)``: of a segment only its start
state and its frames are kept; the backward runs the segment's steps again from that state,
factors included, just before it needs them, and frees them when it is through. The last
segment keeps its graph (the backward starts there: nothing to recompute), so
``k >= num_steps`` is the plain rollout. The memory is then that of ``num_steps / k``
states, the frames and one segment's steps, for one more forward of every step but the last
segment's in the backward (whose cost is mostly the factorization).

The recomputation reads the simulator, the scene and the controls and parameters as they are
at the backward: change none of them in place between the rollout and its backward (the
whole graph's backward would refuse a changed saved tensor; a recomputation cannot tell).

The recomputation gives the forward's values to the bit: it starts from the same state
(positions, velocities, geometry, obstacles and the contacts hint), with the same controls
and parameters, and the step is deterministic (the proximity pairs and impacts come in a
canonical order, whatever the broad phase's trees kept from other steps). Its side effects
happen once: the progress bar and the final state's status come from the first run; a
recomputation warns nothing (its warnings are ignored: the first run gave them) and logs no
collision status (:func:`diffcloth.collision.record_status`); the gradient monitor records
each step once (the original steps' backward runs, with the recomputed steps' saved
tensors). The first run keeps no factor; each recomputed step's factor is handed to the
backward of its original step (:func:`diffcloth.ops.hand_over_factors`), which frees it.
``torch.utils.checkpoint``'s default determinism check (the saved tensors' shapes and
dtypes) stays on.
"""

from __future__ import annotations

import contextlib
import numbers
import warnings

import torch
from torch.utils.checkpoint import checkpoint

from . import collision, ops
from . import state as states
from .state import State

__all__ = ["check_checkpoint_every", "run_rollout"]


def check_checkpoint_every(checkpoint_every) -> int | None:
    """``checkpoint_every`` checked: ``None`` or an integer >= 1 (``ValueError`` naming it
    otherwise, a float or a bool included)."""
    if checkpoint_every is None:
        return None
    if (isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, numbers.Integral)
            or checkpoint_every < 1):
        raise ValueError(f"checkpoint_every must be a positive integer or None, got "
                         f"{checkpoint_every!r}")
    return int(checkpoint_every)


def run_rollout(sim, state: State, controls, params, num_steps: int, *,
                gradient_horizon: int | None = None, checkpoint_every: int | None = None,
                progress: bool = False) -> tuple[torch.Tensor, State]:
    """The steps of :meth:`Simulator.rollout <diffcloth.Simulator.rollout>` from ``state``
    (float64, checked, like ``params``): ``(frames, final state)``, the frames
    ``(num_steps + 1, n, 3)`` float64, the initial positions first. ``controls``: the
    caller's (``None``, a tensor or a list, one per step). ``gradient_horizon``: the state
    detached every that many steps, after its frame. ``checkpoint_every``: checkpointed
    segments of that many steps (:func:`check_checkpoint_every`; ``None``: the whole graph
    kept)."""
    checkpoint_every = check_checkpoint_every(checkpoint_every)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=num_steps, desc="simulating", leave=False)
    try:
        checkpointed = checkpoint_every is not None and torch.is_grad_enabled()
        every = checkpoint_every if checkpointed else max(num_steps, 1)
        pieces = [state.x[None]]
        for start in range(0, num_steps, every):
            stop = min(start + every, num_steps)
            segment = _Segment(sim, controls, params, start, stop, gradient_horizon, bar)
            # the last segment keeps its graph: the backward starts with it, no recompute
            frames, state = segment.run(state) if stop < num_steps else segment.plain(state)
            pieces.append(frames)
    finally:
        if bar is not None:
            bar.close()
    return torch.cat(pieces), state


class _Scope:
    """The context of a segment's first run (``recompute`` false: no factor kept, the steps'
    factor owners recorded) or of its recomputations (factors kept as the simulator keeps
    them and handed to the first run's owners on exit; no warning and no collision status
    log, the first run gave them). Entered once per run, as ``torch.utils.checkpoint``'s
    ``context_fn`` contexts are; a recomputation's context may be entered again (a second
    backward through a retained graph)."""

    def __init__(self, segment: _Segment, recompute: bool):
        self.segment, self.recompute = segment, recompute
        self._stack = None

    def __enter__(self):
        seg = self.segment
        self._owners = [] if self.recompute else seg.owners
        self._stack = contextlib.ExitStack()
        self._stack.enter_context(ops.recording_factors(self._owners, keep=self.recompute))
        if self.recompute:
            self._stack.enter_context(warnings.catch_warnings())
            warnings.simplefilter("ignore")
            self._stack.enter_context(collision.unlogged_status())
        seg.recomputing = self.recompute
        return self

    def __exit__(self, *exc):
        try:
            return self._stack.__exit__(*exc)
        finally:
            if self.recompute:
                ops.hand_over_factors(self.segment.owners, self._owners)
            self.segment.recomputing = False
            self._stack = self._owners = None


class _Segment:
    """Steps ``start`` to ``stop`` (global indices) of a rollout."""

    def __init__(self, sim, controls, params, start: int, stop: int,
                 gradient_horizon: int | None, bar):
        self.sim, self.controls, self.params = sim, controls, params
        self.start, self.stop, self.horizon, self.bar = start, stop, gradient_horizon, bar
        self.owners: list = []  # the factor owners of the first run's steps, in order
        self.recomputing = False
        self.begin = self.end = None  # (time, step) at the start; the final State's fields

    def plain(self, state: State) -> tuple[torch.Tensor, State]:
        """The steps with their whole graph: ``(frames (stop - start, n, 3), final state)``."""
        state, frames = self._steps(state)
        return torch.stack(frames), state

    def run(self, state: State) -> tuple[torch.Tensor, State]:
        """The steps checkpointed: ``(frames, final state)``, the final state rebuilt around
        the checkpointed tensors (its time, step and status from the first run)."""
        self.begin = (state.time, state.step)
        frames, x, v, geometry, obstacles, contacts = checkpoint(
            self._tensors, state.x, state.v, state.geometry_x, state.obstacle_x,
            state.contacts, use_reentrant=False,
            context_fn=lambda: (_Scope(self, False), _Scope(self, True)))
        time, step, status = self.end
        return frames, State(x=x, v=v, time=time, step=step, obstacle_x=obstacles,
                             status=status, geometry_x=geometry, contacts=contacts)

    def _tensors(self, x, v, geometry, obstacles, contacts):
        """The checkpointed function: the steps from the state of these tensors, returning the
        frames and the final state's tensors."""
        time, step = self.begin
        state = State(x=x, v=v, time=time, step=step, obstacle_x=obstacles,
                      geometry_x=geometry, contacts=contacts)
        state, frames = self._steps(state)
        if not self.recomputing:
            self.end = (state.time, state.step, state.status)
        return (torch.stack(frames), state.x, state.v, state.geometry_x, state.obstacle_x,
                state.contacts)

    def _steps(self, state: State) -> tuple[State, list]:
        sim, controls, horizon = self.sim, self.controls, self.horizon
        frames = []
        for k in range(self.start, self.stop):
            state = sim._advance(state, sim._control(None if controls is None else controls[k]),
                                 self.params)
            frames.append(state.x)
            if horizon is not None and (k + 1) % horizon == 0:
                state = states.detached(state)
            if self.bar is not None and not self.recomputing:
                self.bar.update()
        return state, frames
