"""The basket throw (:mod:`diffcloth.envs.basket_throw`) as a Gymnasium environment.

Registered as ``diffcloth/BasketThrow-v0`` (``gymnasium.make("diffcloth/BasketThrow-v0")``
after ``import diffcloth.envs``).

* **Action** ``Box(-1, 1, (12,), float32)``: the forces on the cloth's four corners (near-left,
  far-left, near-right, far-right; x, y, z each) in units of ``max_force`` (N), held for one
  control interval (``interval_steps`` simulator steps, 1 s by default). Given as 12 numbers
  or as ``(4, 3)``, finite; another shape raises ``ValueError`` naming the expected one.
* **Observation** ``Box(-inf, inf, (6 n + 1,), float32)``: the ``n`` vertex positions relative
  to the goal (the centre of the basket's bottom, m), then their velocities (m/s), each
  flattened vertex by vertex, then the fraction of the episode elapsed.
* **Episode**: ``intervals`` actions (3); the last one also runs the rest of the episode
  without forces (to 7 s), after which the episode terminates. It never truncates.
* **Reward**: after each action, minus the distance (m) between the cloth's centre of mass
  and the goal; the last reward is the task's final distance.
* ``info``: ``distance`` (m), ``error`` (distance over the cloth size), ``steps`` (simulator
  steps so far); for the last action's steps (counted by the throw's episode loop,
  :func:`diffcloth.control.episode.simulate`): ``fallbacks`` (steps with a rigid fallback
  zone), ``fallback_zones`` (the zones that fell back), ``bounded_zones`` (zones that fell
  back because their response broke the move bound), and with ``check_intersections_every``
  = N > 0 the library's intersection check (:meth:`Simulator.intersections`) every N steps:
  ``intersections_max`` (the most edge-triangle crossings seen), ``intersection_checks``,
  ``checks_intersected``. The episode's counts so far are in the attribute
  ``episode_counts`` (a :class:`~diffcloth.control.episode.StepCounts`).

The simulation is deterministic: ``reset`` always returns the cloth flat on the table (the
seed only seeds the action space's sampling).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from ..control.episode import StepCounts, simulate
from ..tensors import DTYPE
from ..validation import check_action
from .basket_throw import (
    CLOTH_SIZE,
    CONTROL_INTERVALS,
    CONTROL_STEPS,
    EPISODE_STEPS,
    ThrowTask,
)

__all__ = ["BasketThrowEnv", "check_arguments", "observation", "step_info"]


def check_arguments(max_force, interval_steps, intervals, episode_steps) -> None:
    """``ValueError`` naming the first of the environment's arguments that is out of range."""
    if not max_force > 0:
        raise ValueError(f"max_force must be positive, got {max_force}")
    if intervals * interval_steps > episode_steps:
        raise ValueError("the control window (intervals * interval_steps) is longer than "
                         "the episode")


def spaces(task: ThrowTask) -> tuple:
    """One environment's action space (12 corner forces in [-1, 1]) and observation space
    (the positions, the velocities and the elapsed fraction)."""
    return (gym.spaces.Box(-1.0, 1.0, shape=(12,), dtype=np.float32),
            gym.spaces.Box(-np.inf, np.inf, shape=(6 * task.num_vertices + 1,),
                           dtype=np.float32))


def observation(task: ThrowTask, state) -> np.ndarray:
    """The observation of ``state`` (see the module's text), float32."""
    rel = (state.x - task.goal).reshape(-1)
    frac = torch.tensor([state.step / task.num_steps], dtype=DTYPE)
    return torch.cat([rel, state.v.reshape(-1), frac]).numpy().astype(np.float32)


def step_info(task: ThrowTask, state, counts: StepCounts | None = None) -> dict:
    """The ``info`` of ``state`` after steps that reported ``counts`` (see the module's text)."""
    com = task.centre_of_mass(state.x)
    dist = float((com - task.goal).norm())
    c = StepCounts() if counts is None else counts
    return {"distance": dist, "error": dist / CLOTH_SIZE, "steps": state.step,
            "fallbacks": c.fallback_steps, "fallback_zones": c.fallback_zones,
            "bounded_zones": c.bounded_zones, "intersections_max": c.intersections_max,
            "intersection_checks": c.intersection_checks,
            "checks_intersected": c.checks_intersected}


class BasketThrowEnv(gym.Env):
    """Throw a cloth into a basket with forces on its corners (see the module's text).

    Args:
        resolution: cloth cells per side (8: the paper's 81 vertices).
        max_force: N per corner and axis at action 1.
        interval_steps: simulator steps per action (100 = 1 s).
        intervals: actions per episode (the control window is ``intervals * interval_steps``).
        episode_steps: simulator steps per episode (700 = 7 s).
        check_intersections_every: count the intersections every this many steps (0: never).
    """

    metadata = {"render_modes": []}

    def __init__(self, resolution: int = 8, max_force: float = 1.0,
                 interval_steps: int = CONTROL_STEPS, intervals: int = CONTROL_INTERVALS,
                 episode_steps: int = EPISODE_STEPS, check_intersections_every: int = 0):
        super().__init__()
        check_arguments(max_force, interval_steps, intervals, episode_steps)
        self.task = ThrowTask(resolution=resolution, num_steps=episode_steps,
                              interval_steps=interval_steps, intervals=intervals)
        self.max_force = float(max_force)
        self.check_every = int(check_intersections_every)
        self.action_space, self.observation_space = spaces(self.task)
        self._state = None
        self._interval = 0
        self.episode_counts = StepCounts()  # the counts of the episode so far

    def _observation(self) -> np.ndarray:
        return observation(self.task, self._state)

    def _info(self, counts: StepCounts | None = None) -> dict:
        return step_info(self.task, self._state, counts)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = self.task.sim.reset()
        self._interval = 0
        self.episode_counts = StepCounts()
        return self._observation(), self._info()

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._interval >= self.task.intervals:
            raise RuntimeError("the episode has terminated; call reset()")
        a = np.clip(check_action(action, (4, 3), "the forces on the four corners, x, y, z each"),
                    -1.0, 1.0)
        task = self.task
        force = torch.from_numpy(a * self.max_force)
        self._interval += 1
        last = self._interval == task.intervals
        steps = task.num_steps - self._state.step if last else task.interval_steps
        push_end = self._state.step + task.interval_steps  # the action's forces stop here

        def control(step, state):
            return force if step < push_end else None

        counts = StepCounts()
        with torch.no_grad():
            self._state = simulate(task.sim, self._state, steps, task.corners, control, counts,
                                   self.check_every)
        self.episode_counts.add(counts)
        info = self._info(counts)
        return self._observation(), -info["distance"], last, False, info
