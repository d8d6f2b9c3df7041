"""``B`` basket throws (:mod:`diffcloth.envs.basket_throw_env`) as one Gymnasium vector
environment, stepped together by a :class:`~diffcloth.BatchSimulator`.

``gymnasium.make_vec("diffcloth/BasketThrow-v0", num_envs=B,
vectorization_mode="vector_entry_point")`` (after ``import diffcloth.envs``) returns a
:class:`BasketThrowVectorEnv`. Each sub-environment is the single environment
(:class:`~diffcloth.envs.basket_throw_env.BasketThrowEnv`: its spaces, rewards, episode and
``info`` keys); ``B`` of them run with the same actions give the same observations, rewards and
infos, bit for bit on one thread. One call of :meth:`~BasketThrowVectorEnv.step` runs every
sub-environment's action; their simulator steps go through one batched call per step (the
scenes in parallel on torch's threads), a sub-environment whose action is shorter (the
episode's last action runs on to the end) leaving the batch when it is done.

* **Autoreset** (``autoreset_mode``, Gymnasium's :class:`~gymnasium.vector.AutoresetMode`, in
  ``metadata["autoreset_mode"]``): ``NEXT_STEP`` (the default, Gymnasium's): the step after a
  sub-environment's episode ended resets it (its action ignored, reward 0, its info the
  reset's); ``SAME_STEP``: it is reset in the step that ended the episode, the last observation
  and info in ``info["final_obs"]`` and ``info["final_info"]``; ``DISABLED``: the caller resets
  it, ``reset(options={"reset_mask": mask})``.
* **Infos**: a dict of arrays, each key with its mask ``"_key"`` (Gymnasium's vector infos).
* **A failing sub-environment**: when its simulator step fails (``StepStatus.error``: a matrix
  not positive definite, a non-finite state, a collision response that raised), its episode
  ends truncated at the last good state, ``info["failure"]`` naming the failure; the others go
  on unchanged. Rigid fallbacks are counted per sub-environment, as the single one does.
* **Episode records**: when a sub-environment's episode ends, ``final_records[b]`` holds its
  record (final positions, error, steps, the actions, the counts, the forward seconds: the
  batched steps' wall time shared among the sub-environments they stepped); ``None`` otherwise.
  ``episode_counts[b]`` is its episode's counts so far.
"""

from __future__ import annotations

import time
import warnings

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from ..batch import BatchSimulator
from ..control.episode import StepCounts
from ..tensors import DTYPE
from ..validation import check_action
from .basket_throw import (
    CONTROL_INTERVALS,
    CONTROL_STEPS,
    EPISODE_STEPS,
    ThrowTask,
    build_scene,
)
from .basket_throw_env import BasketThrowEnv, check_arguments, observation, spaces, step_info

__all__ = ["BasketThrowVectorEnv"]

_ACTION = "the forces on the four corners, x, y, z each"


def _autoreset_mode(mode) -> AutoresetMode:
    try:
        return AutoresetMode(mode.value if isinstance(mode, AutoresetMode) else mode)
    except ValueError:
        names = ", ".join(m.value for m in AutoresetMode)
        raise ValueError(f"autoreset_mode must be an AutoresetMode or one of {names}, got "
                         f"{mode!r}") from None


class BasketThrowVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` basket throws stepped together (see the module's text).

    Args:
        num_envs: ``B >= 1`` sub-environments.
        autoreset_mode: Gymnasium's autoreset mode (an ``AutoresetMode`` or its value).
        The others: :class:`~diffcloth.envs.basket_throw_env.BasketThrowEnv`'s, for every
        sub-environment.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, resolution: int = 8, max_force: float = 1.0,
                 interval_steps: int = CONTROL_STEPS, intervals: int = CONTROL_INTERVALS,
                 episode_steps: int = EPISODE_STEPS, check_intersections_every: int = 0,
                 autoreset_mode=AutoresetMode.NEXT_STEP):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)):
            raise TypeError(f"num_envs must be an integer, got {type(num_envs).__name__}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        check_arguments(max_force, interval_steps, intervals, episode_steps)
        self.num_envs = int(num_envs)
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.task = ThrowTask(resolution=resolution, num_steps=episode_steps,
                              interval_steps=interval_steps, intervals=intervals)
        self.batch = BatchSimulator([build_scene(resolution) for _ in range(self.num_envs)])
        self.max_force = float(max_force)
        self.check_every = int(check_intersections_every)
        self.single_action_space, self.single_observation_space = spaces(self.task)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._states = [None] * self.num_envs
        self._interval = np.zeros(self.num_envs, dtype=np.int64)
        self._done = np.zeros(self.num_envs, dtype=np.bool_)
        self._actions = [[] for _ in range(self.num_envs)]
        self._seconds = np.zeros(self.num_envs)
        self.episode_counts = [StepCounts() for _ in range(self.num_envs)]
        self.final_records: list[dict | None] = [None] * self.num_envs

    # --- one sub-environment ----------------------------------------------------------------
    def _reset_one(self, b: int) -> tuple[np.ndarray, dict]:
        self._states[b] = self.batch.simulators[b].reset()
        self._interval[b] = 0
        self._done[b] = False
        self._actions[b] = []
        self._seconds[b] = 0.0
        self.episode_counts[b] = StepCounts()
        return observation(self.task, self._states[b]), step_info(self.task, self._states[b])

    def _stack(self, obs: list[np.ndarray]) -> np.ndarray:
        return np.stack(obs).astype(np.float32, copy=False)

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict | None = None):
        """Resets every sub-environment, or those of ``options["reset_mask"]`` (a ``(B,)``
        bool array); returns the observations ``(B, 6 n + 1)`` and the infos. The simulation
        is deterministic: ``seed`` (an int or ``B`` of them) seeds the spaces' sampling."""
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"seed must be an int or a list of {self.num_envs}, got "
                                 f"{len(seed)}")
            seed = seed[0]
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
            self.observation_space.seed(seed)
        mask = np.ones(self.num_envs, dtype=np.bool_)
        if options is not None and "reset_mask" in options:
            mask = options["reset_mask"]
            if (not isinstance(mask, np.ndarray) or mask.dtype != np.bool_
                    or mask.shape != (self.num_envs,)):
                raise ValueError(f"options['reset_mask'] must be a bool array of shape "
                                 f"({self.num_envs},), got {mask!r}")
        obs, infos = [], {}
        for b in range(self.num_envs):
            if mask[b] or self._states[b] is None:
                o, info = self._reset_one(b)
                if mask[b]:
                    infos = self._add_info(infos, info, b)
            else:
                o = observation(self.task, self._states[b])
            obs.append(o)
        return self._stack(obs), infos

    def _check_actions(self, actions) -> np.ndarray:
        expected = f"({self.num_envs}, 12) or ({self.num_envs}, 4, 3) ({_ACTION})"
        try:
            a = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"actions must be numbers of shape {expected}, got "
                             f"{actions!r}") from e
        if a.shape not in ((self.num_envs, 12), (self.num_envs, 4, 3)):
            raise ValueError(f"actions must have shape {expected}, got shape {a.shape}")
        out = np.empty((self.num_envs, 4, 3))
        for b in range(self.num_envs):
            try:
                out[b] = check_action(a[b], (4, 3), _ACTION)
            except ValueError as e:
                raise ValueError(f"sub-environment {b}: {e}") from e
        return np.clip(out, -1.0, 1.0)

    def step(self, actions):
        """Runs each sub-environment's action (``(B, 12)`` or ``(B, 4, 3)``); returns
        observations, rewards, terminations, truncations and infos (see the module's text)."""
        if any(s is None for s in self._states):
            raise RuntimeError("call reset() before step()")
        a = self._check_actions(actions)
        if self.autoreset_mode == AutoresetMode.DISABLED and self._done.any():
            ended = np.flatnonzero(self._done).tolist()
            raise RuntimeError(f"the episodes of sub-environments {ended} have ended; reset them "
                               "(reset(options={'reset_mask': mask}))")
        task, n = self.task, self.task.num_vertices
        rewards = np.zeros(self.num_envs)
        terms = np.zeros(self.num_envs, dtype=np.bool_)
        truncs = np.zeros(self.num_envs, dtype=np.bool_)
        obs, per_env = [None] * self.num_envs, [None] * self.num_envs
        self.final_records = [None] * self.num_envs
        remaining = np.zeros(self.num_envs, dtype=np.int64)
        push_end = np.zeros(self.num_envs, dtype=np.int64)
        forces, last = [None] * self.num_envs, np.zeros(self.num_envs, dtype=np.bool_)
        for b in range(self.num_envs):
            if self._done[b]:  # NEXT_STEP: this step resets it
                obs[b], per_env[b] = self._reset_one(b)
                continue
            self._interval[b] += 1
            last[b] = self._interval[b] == task.intervals
            state = self._states[b]
            remaining[b] = task.num_steps - state.step if last[b] else task.interval_steps
            push_end[b] = state.step + task.interval_steps
            force = torch.from_numpy(a[b] * self.max_force)
            forces[b] = torch.zeros((n, 3), dtype=DTYPE).index_copy(0, task.corners, force)
            self._actions[b].append(a[b].tolist())
        counts = [StepCounts() for _ in range(self.num_envs)]
        failures = self._run(remaining, push_end, forces, counts)
        for b in range(self.num_envs):
            if obs[b] is not None:
                continue
            self.episode_counts[b].add(counts[b])
            info = step_info(task, self._states[b], counts[b])
            if failures[b]:
                info["failure"] = failures[b]
            obs[b], rewards[b], per_env[b] = observation(task, self._states[b]), \
                -info["distance"], info
            terms[b], truncs[b] = last[b] and not failures[b], bool(failures[b])
            if terms[b] or truncs[b]:
                self._done[b] = True
                self.final_records[b] = self._record(b, info, obs[b])
        infos = {}
        for b in range(self.num_envs):
            if self.autoreset_mode == AutoresetMode.SAME_STEP and self._done[b]:
                infos = self._add_info(infos, {"final_obs": obs[b], "final_info": per_env[b]}, b)
                obs[b], per_env[b] = self._reset_one(b)
            infos = self._add_info(infos, per_env[b], b)
        return self._stack(obs), rewards, terms, truncs, infos

    def _run(self, remaining, push_end, forces, counts) -> list[str]:
        """The simulator steps of one vector step: every sub-environment with steps left in
        one batched step, until none has. Returns each one's failure ('' if none)."""
        states, batch = self._states, self.batch
        failures = [""] * self.num_envs
        # The controls and parameters checked once for all the steps (as BatchSimulator.step
        # checks them at each): the forces are the actions' (float64, finite), the parameters
        # the scenes' own, and the states after the first step the batch's own.
        pushes, free, params = batch._checked_inputs(forces)
        first = True
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # fallbacks are counted instead
            while (remaining > 0).any():
                active = remaining > 0
                ctl = [pushes[b] if active[b] and states[b].step < push_end[b] else free[b]
                       for b in range(self.num_envs)]
                t0 = time.perf_counter()
                new = batch._advance(states, ctl, params, trusted=not first,
                                     active=active.tolist())
                first = False
                self._seconds[active] += (time.perf_counter() - t0) / int(active.sum())
                for b in np.flatnonzero(active).tolist():
                    remaining[b] -= 1
                    st = new[b].status
                    if st.error:
                        failures[b], remaining[b] = st.error, 0
                        continue
                    states[b] = new[b]
                    self._count(b, new[b], counts[b])
        return failures

    def _count(self, b: int, state, c: StepCounts) -> None:
        """The step's fallbacks and, every ``check_every`` steps, the intersection check (as
        :func:`diffcloth.control.episode.simulate` counts them)."""
        st = state.status
        c.fallback_steps += int(st.fallback)
        c.fallback_zones += st.fallback_zones
        c.bounded_zones += st.bounded_zones
        if self.check_every and state.step % self.check_every == 0:
            c0 = time.perf_counter()
            hits = len(self.batch.simulators[b].intersections(state))
            c.check_seconds += time.perf_counter() - c0
            c.intersection_checks += 1
            c.checks_intersected += int(hits > 0)
            c.intersections_max = max(c.intersections_max, hits)

    def _record(self, b: int, info: dict, obs: np.ndarray) -> dict:
        return {"final_x": self._states[b].x.detach().clone(), "error": info["error"],
                "steps": info["steps"], "forward_seconds": float(self._seconds[b]),
                "actions": list(self._actions[b]), "counts": self.episode_counts[b],
                "info": info, "obs": obs, "failure": info.get("failure", "")}

    def single_env(self) -> BasketThrowEnv:
        """A single environment of the same arguments (for comparison)."""
        t = self.task
        return BasketThrowEnv(resolution=t.resolution, max_force=self.max_force,
                              interval_steps=t.interval_steps, intervals=t.intervals,
                              episode_steps=t.num_steps, check_intersections_every=self.check_every)
