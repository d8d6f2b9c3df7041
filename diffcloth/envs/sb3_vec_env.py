"""The basket throw's vector environment (:class:`~diffcloth.envs.basket_throw_vector.
BasketThrowVectorEnv`) as a stable-baselines3 ``VecEnv``: :class:`ThrowVecEnv`.

stable-baselines3 resets a sub-environment in the step that ended its episode and hands the
last observation over in ``info["terminal_observation"]`` (``info["TimeLimit.truncated"]``
when the episode was cut short): the vector environment's ``SAME_STEP`` autoreset, which
:class:`ThrowVecEnv` asks for. Each sub-environment's info is a dict, its episode's record
(``final_records``) in ``info["episode_log"]`` when its episode ended. Needs the ``rl`` extra.
"""

from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv

from .basket_throw_vector import BasketThrowVectorEnv

__all__ = ["ThrowVecEnv", "unbatch_info"]


def unbatch_info(infos: dict, b: int) -> dict:
    """Sub-environment ``b``'s info from Gymnasium's vector infos (each key with its mask)."""
    out = {}
    for key, value in infos.items():
        if key.startswith("_") or not infos.get(f"_{key}", np.zeros(b + 1, bool))[b]:
            continue
        out[key] = unbatch_info(value, b) if isinstance(value, dict) else value[b]
    return out


class ThrowVecEnv(VecEnv):
    """``env`` (a :class:`BasketThrowVectorEnv` in ``SAME_STEP`` autoreset, built from
    ``kwargs`` when ``env`` is None) through stable-baselines3's ``VecEnv`` interface."""

    def __init__(self, env: BasketThrowVectorEnv | None = None, **kwargs):
        if env is None:
            env = BasketThrowVectorEnv(autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)
        elif kwargs:
            raise TypeError("give either a BasketThrowVectorEnv or its arguments, not both")
        if not isinstance(env, BasketThrowVectorEnv):
            raise TypeError(f"env must be a BasketThrowVectorEnv, got {type(env).__name__}")
        if env.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError("ThrowVecEnv needs the vector environment's SAME_STEP autoreset, got "
                             f"{env.autoreset_mode.value}")
        self.env = env
        self._actions = None
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)

    def reset(self) -> np.ndarray:
        seed = self._seeds[0]
        obs, infos = self.env.reset(seed=seed)
        self.reset_infos = [unbatch_info(infos, b) for b in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        actions, self._actions = self._actions, None
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        out = []
        for b in range(self.num_envs):
            info = unbatch_info(infos, b)
            if terms[b] or truncs[b]:
                final = info.pop("final_info")
                info = {**final, "terminal_observation": info.pop("final_obs"),
                        "TimeLimit.truncated": bool(truncs[b] and not terms[b]),
                        "episode_log": self.env.final_records[b]}
                self.reset_infos[b] = {k: v for k, v in unbatch_info(infos, b).items()
                                       if k not in ("final_info", "final_obs")}
            out.append(info)
        return obs, rewards.astype(np.float32), terms | truncs, out

    def close(self) -> None:
        self.env.close()

    def _indices(self, indices) -> list[int]:
        return list(self._get_indices(indices))

    def get_attr(self, attr_name: str, indices=None) -> list:
        """The vector environment's attribute, once per index (``render_mode``: None)."""
        value = getattr(self.env, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        raise NotImplementedError("the sub-environments share one BatchSimulator: set "
                                  f"{attr_name!r} on ThrowVecEnv.env")

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        raise NotImplementedError("the sub-environments share one BatchSimulator: call "
                                  f"{method_name!r} on ThrowVecEnv.env")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._indices(indices)]
