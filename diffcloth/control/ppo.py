"""The PPO baseline of the throw: stable-baselines3's PPO on the Gymnasium environment
``diffcloth/BasketThrow-v0``, its ``envs`` environments one vector environment
(:class:`~diffcloth.envs.basket_throw_vector.BasketThrowVectorEnv`, all stepped in one batched
call, through stable-baselines3's ``VecEnv`` interface: :class:`~diffcloth.envs.sb3_vec_env.
ThrowVecEnv`), each finished episode recorded as a sample. Needs the ``rl`` extra
(``pip install "diffcloth[rl]"``), imported when :func:`run_ppo` is called. With
``subprocesses`` each environment runs in its own process instead (stable-baselines3's
``SubprocVecEnv``, one torch thread each), which keeps every core busy with the per-step Python
that a batch runs serially."""

from __future__ import annotations

import time

import numpy as np
import torch

from ..envs.basket_throw import ThrowTask
from ..tensors import DTYPE
from .episode import CHECK_EVERY, Episode, StepCounts
from .recorder import Recorder

__all__ = ["env_kwargs", "episode_log_wrapper", "episodes_per_update", "record_episode",
           "run_ppo"]


def episode_log_wrapper(env, on_episode=None):
    """``env`` wrapped so that, when an episode ends, its record is in ``info["episode_log"]``
    as the vector environment gives it (plain numbers and lists, to cross a process
    boundary): the final positions, the error, the steps, the forward seconds, the actions and
    the counts; with ``on_episode`` the record is also handed to it (a worker's way of sending
    it to the driver)."""
    import gymnasium as gym

    class EpisodeLog(gym.Wrapper):
        def reset(self, **kw):
            self._actions, self._t = [], 0.0
            return self.env.reset(**kw)

        def step(self, action):
            t0 = time.perf_counter()
            obs, reward, term, trunc, info = self.env.step(action)
            self._t += time.perf_counter() - t0
            self._actions.append(np.clip(np.asarray(action, dtype=np.float64), -1, 1)
                                 .reshape(4, 3).tolist())
            if term or trunc:
                env = self.env.unwrapped
                log = {"final_x": env._state.x.detach().tolist(), "error": info["error"],
                       "steps": info["steps"], "forward_seconds": self._t,
                       "actions": self._actions, "counts": env.episode_counts.stats(),
                       "time": time.time()}
                info = {**info, "episode_log": log}
                if on_episode is not None:
                    on_episode(log)
            return obs, reward, term, trunc, info

    return EpisodeLog(env)


def _ppo_env(kwargs: dict):
    """One environment of a subprocess run, on one torch thread, its episodes' records in
    ``info["episode_log"]`` (:func:`episode_log_wrapper`)."""
    import gymnasium as gym

    from ..envs import ENV_ID  # registers the environment

    torch.set_num_threads(1)
    return episode_log_wrapper(gym.make(ENV_ID, **kwargs))


def env_kwargs(task: ThrowTask, max_force: float) -> dict:
    """The arguments of ``diffcloth/BasketThrow-v0`` for ``task`` (the PPO runs' environment)."""
    return dict(resolution=task.resolution, max_force=max_force,
                check_intersections_every=CHECK_EVERY, interval_steps=task.interval_steps,
                intervals=task.intervals, episode_steps=task.num_steps)


def record_episode(task: ThrowTask, rec: Recorder, e: dict, max_force: float, log=print,
                   log_every: int = 10, wall: float | None = None) -> dict:
    """Add the episode record ``e`` (:func:`episode_log_wrapper`'s) to ``rec`` as its next
    sample, logging every ``log_every``-th; returns its row."""
    x = torch.as_tensor(e["final_x"], dtype=DTYPE)
    counts = e["counts"] if isinstance(e["counts"], dict) else e["counts"].stats()
    ep = Episode(final_x=x, loss=torch.tensor(0.0), error=e["error"],
                 forward_seconds=e["forward_seconds"], steps=e["steps"],
                 counts=StepCounts(**counts))
    ep.com = task.centre_of_mass(x).tolist()
    acts = torch.tensor(e["actions"], dtype=DTYPE) * max_force
    ep.corner_forces = acts.repeat_interleave(task.interval_steps, dim=0)
    row = rec.add(ep, wall=wall)
    if row["sample"] % log_every == 0 or row["sample"] == 1:
        log(f"{rec.name} episode {row['sample']}: error {row['error']:.1f}% "
            f"(best {row['best']:.1f}%), {row['wall']:.0f} s")
    return row


def episodes_per_update(episodes: int) -> int:
    """Episodes per PPO update over all environments: 16 (the paper's budget's), fewer for a
    short run (a quarter of it, at least 2)."""
    return max(2, min(16, episodes // 4))


def run_ppo(task: ThrowTask, episodes: int, seed: int, max_force: float, log=print,
            envs: int = 1, log_every: int = 10,
            subprocesses: bool = False) -> tuple[dict, Recorder]:
    """PPO (stable-baselines3) on ``diffcloth/BasketThrow-v0`` for at least ``episodes``
    episodes; ``envs`` (>= 1) environments stepped together as one vector environment (on
    torch's threads), or, with ``subprocesses``, each in its own process. Every finished
    episode goes into the recorder."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger

    from ..envs.sb3_vec_env import ThrowVecEnv

    if isinstance(envs, bool) or not isinstance(envs, int) or envs < 1:
        raise ValueError(f"envs must be a positive integer, got {envs!r}")
    rec = Recorder("ppo")
    kwargs = env_kwargs(task, max_force)
    if subprocesses:
        from stable_baselines3.common.vec_env import SubprocVecEnv

        venv = SubprocVecEnv([lambda: _ppo_env(kwargs) for _ in range(envs)])
    else:
        venv = ThrowVecEnv(num_envs=envs, **kwargs)

    class Collect(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                e = info.get("episode_log")
                if e is not None:
                    record_episode(task, rec, e, max_force, log, log_every)
            return True

    per_update = episodes_per_update(episodes)
    n_steps = max(1, per_update // envs) * task.intervals  # per environment
    try:
        model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=n_steps * envs,
                    n_epochs=10, learning_rate=3e-4, gamma=1.0, gae_lambda=0.95, seed=seed,
                    verbose=0, device="cpu")
        # a logger with no outputs: SB3's default one creates a folder in the temporary
        # directory per run even when it writes nothing there
        model.set_logger(Logger(folder=None, output_formats=[]))
        model.learn(total_timesteps=episodes * task.intervals, callback=Collect())
    finally:
        venv.close()
    return rec.result(episodes=len(rec.curve), env_steps=len(rec.curve) * task.intervals,
                      simulator_steps=rec.steps, episodes_per_update=n_steps * envs
                      // task.intervals, n_steps=n_steps, envs=envs, seed=seed,
                      max_force=max_force, subprocesses=subprocesses), rec
