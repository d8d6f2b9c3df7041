"""PyTorch modules around the simulator.

:class:`ClothRollout` makes a scene's rollout a ``torch.nn.Module`` whose inputs are the
physical quantities one wants a network to predict (material tables, forces, initial state),
so a simulation can sit inside a model and be trained end to end.
"""

from __future__ import annotations

import dataclasses

import torch

from .scene import Scene
from .simulator import Simulator, State
from .tensors import DTYPE

__all__ = ["ClothRollout"]


class ClothRollout(torch.nn.Module):
    """A differentiable rollout of ``scene`` with overridable inputs.

    ``forward(density=None, stretching=None, bending=None, forces=None, x0=None, v0=None,
    num_steps=None)`` returns the positions ``(num_steps + 1, n, 3)`` (float64, m), the initial
    state first. Each given tensor overrides the scene's value for this call only and keeps its
    autograd graph, so gradients of anything computed from the trajectory reach it:

    - ``density``: ``()`` kg/m^2, the first cloth's areal density (before ``thicken`` and
      ``density_mult``, like :attr:`Material.density`).
    - ``stretching``: ``(6, 4)`` N/m, the first cloth's stretching table.
    - ``bending``: ``(3, 5)`` N m, the first cloth's bending table.
    - ``forces``: ``(num_steps, n, 3)`` N, per-step external forces on the vertices (or
      ``(n, 3)``, the same at every step).
    - ``x0``, ``v0``: ``(n, 3)`` initial positions (m) and velocities (m/s).
    - ``num_steps``: steps to simulate (default: up to ``scene.end_time``).

    The scene is not modified permanently: the material tensors are swapped in for the call
    and the scene's own tensors put back afterwards (also when the simulation raises). Not
    thread-safe for one module shared between threads.

    Args:
        scene: the scene.
        keep_factors: passed to :class:`Simulator`.
    """

    def __init__(self, scene: Scene, keep_factors: bool = True):
        super().__init__()
        self.scene = scene
        self.simulator = Simulator(scene, keep_factors=keep_factors)

    @staticmethod
    def _check(name, t, shape):
        if t is None:
            return None
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if tuple(t.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(t.shape)}")
        return t.to(DTYPE)

    def forward(self, density=None, stretching=None, bending=None, forces=None, x0=None,
                v0=None, num_steps: int | None = None) -> torch.Tensor:
        sim = self.simulator
        n = sim.num_vertices
        if num_steps is None:
            if self.scene.end_time is None:
                raise ValueError("num_steps is required when the scene has no end_time")
            num_steps = int(round(self.scene.end_time / self.scene.dt))
        density = self._check("density", density, ())
        stretching = self._check("stretching", stretching, (6, 4))
        bending = self._check("bending", bending, (3, 5))
        x0 = self._check("x0", x0, (n, 3))
        v0 = self._check("v0", v0, (n, 3))
        controls = None
        if forces is not None:
            if not isinstance(forces, torch.Tensor):
                raise TypeError(f"forces must be a torch.Tensor, got {type(forces).__name__}")
            forces = forces.to(DTYPE)
            if tuple(forces.shape) == (n, 3):
                forces = forces.expand(num_steps, n, 3)
            if tuple(forces.shape) != (num_steps, n, 3):
                raise ValueError(f"forces must have shape ({num_steps}, {n}, 3) or ({n}, 3), "
                                 f"got {tuple(forces.shape)}")
            controls = forces
        state = sim.reset()
        if x0 is not None or v0 is not None:
            state = State(x=state.x if x0 is None else x0, v=state.v if v0 is None else v0)
        material = self.scene.cloths[0].material
        changes = {k: t for k, t in (("density", density), ("stretching", stretching),
                                     ("bending", bending)) if t is not None}
        materials = [dataclasses.replace(material, **changes) if changes else material,
                     *(c.material for c in self.scene.cloths[1:])]
        return sim.rollout(num_steps, state=state, controls=controls,
                           params=sim.parameters(materials))
