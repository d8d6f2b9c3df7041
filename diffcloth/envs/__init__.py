"""Tasks of the paper as reusable pieces, and (with gymnasium installed) as Gymnasium
environments.

:mod:`diffcloth.envs.basket_throw` holds the basket-throw task of the paper's Table 3 (the
scene, the corner forces, the loss); it needs nothing beyond the package. Importing this
package registers ``diffcloth/BasketThrow-v0`` with Gymnasium when gymnasium is installed
(``pip install "diffcloth[rl]"``), with its vector environment
(:class:`BasketThrowVectorEnv`, ``gymnasium.make_vec(ENV_ID, num_envs=B,
vectorization_mode="vector_entry_point")``); without it, the task is still importable and
:class:`BasketThrowEnv` raises an ``ImportError`` naming the install command.
"""

from __future__ import annotations

from .basket_throw import ThrowTask, build_scene

__all__ = ["ENV_ID", "BasketThrowEnv", "BasketThrowVectorEnv", "ThrowTask", "build_scene"]

ENV_ID = "diffcloth/BasketThrow-v0"
INSTALL_HINT = 'pip install "diffcloth[rl]"'

try:
    import gymnasium as _gym
except ImportError:  # gymnasium is optional
    _gym = None

if _gym is not None and ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="diffcloth.envs.basket_throw_env:BasketThrowEnv",
                  vector_entry_point="diffcloth.envs.basket_throw_vector:BasketThrowVectorEnv")


def __getattr__(name):
    if name in ("BasketThrowEnv", "BasketThrowVectorEnv"):
        if _gym is None:
            raise ImportError(f"{name} needs gymnasium: {INSTALL_HINT}")
        from . import basket_throw_env, basket_throw_vector

        return getattr(basket_throw_env if name == "BasketThrowEnv" else basket_throw_vector,
                       name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
