"""PyTorch modules around the simulator.

:class:`ClothRollout` makes a scene's rollout a ``torch.nn.Module`` whose inputs are the
physical quantities one wants a network to predict (material tables, forces, initial state),
so a simulation can sit inside a model and be trained end to end.

**In a float32 model.** Every tensor input may be float32 (or another floating-point dtype);
the simulation itself runs in float64 throughout (the implicit solve needs it, and no state is
rounded between steps). The trajectory is returned in the dtype of the tensors given (float32
for float32 inputs; PyTorch's promotion for a mix; float64 when none is given), and gradients
reach each input in its own dtype, so the layer sits in a float32 network as it is, without
``.double()``. Against the same inputs in float64, a float32 trajectory differs by its
rounding only (about 1e-7 relative) and so do the gradients. Integer tensors raise
``TypeError``, tensors on another device (CUDA, ``meta``) ``ValueError`` naming the device.

**Under torch.compile.** :meth:`ClothRollout.forward` (like :meth:`Simulator.step` and
:meth:`Simulator.rollout`) is wrapped in ``torch.compiler.disable``: a compiled model that
calls the layer breaks its graph there, once, and runs the rollout eagerly between the
compiled parts before and after it; its outputs and gradients are eager mode's.
``fullgraph=True`` therefore fails. Measured with torch 2.13 on CPU (a 3-16-1 float32 MLP
predicting the density of a 4x4-cell cloth, 4 steps): the backends ``eager``, ``aot_eager``
and ``inductor`` all give eager's gradients; the first call takes 0.3 s, 1.6 s and 4-5 s
(tracing and compiling the network), later calls about 5 ms, as fast as eager. Traced into
instead, the simulator gave 18 graph breaks in 4 steps (its Python-side step status and
data-dependent branches), no speed-up, and under ``inductor`` a compiled backward that did not
release the Cholesky factors kept for it (12 held after 3 calls): hence the wrapping.
"""

from __future__ import annotations

import dataclasses

import torch

from .checkpointing import check_checkpoint_every
from .scene import Scene
from .simulator import Simulator, State
from .tensors import as_float64, caller_dtype
from .validation import PARAMETER_RULES, check_tensor_rule

__all__ = ["ClothRollout"]


class ClothRollout(torch.nn.Module):
    """A differentiable rollout of ``scene`` with overridable inputs.

    ``forward(density=None, stretching=None, bending=None, forces=None, x0=None, v0=None,
    num_steps=None)`` returns the positions ``(num_steps + 1, n, 3)`` (m), the initial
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

    Each is checked before the rollout (finite; the material's rules of
    :data:`diffcloth.validation.PARAMETER_RULES`: ``density > 0``, the stretching table's
    signs and definiteness, ``bending >= 0``), the error naming the argument.

    The tensors may be float32 (see the module's notes): the result is then float32 too.

    The scene is not modified permanently: the material tensors are swapped in for the call
    and the scene's own tensors put back afterwards (also when the simulation raises). Not
    thread-safe for one module shared between threads.

    Args:
        scene: the scene.
        keep_factors: passed to :class:`Simulator`.
        checkpoint_every: passed to :meth:`Simulator.rollout`: ``None`` (the default) keeps
            the whole rollout's graph for the backward; ``k`` keeps only every k-th state
            and recomputes the steps between in the backward (the same trajectory and
            gradients in bounded memory, :mod:`diffcloth.checkpointing`). ``ValueError``
            unless ``None`` or a positive integer.
    """

    def __init__(self, scene: Scene, keep_factors: bool = True,
                 checkpoint_every: int | None = None):
        super().__init__()
        self.scene = scene
        self.simulator = Simulator(scene, keep_factors=keep_factors)
        self.checkpoint_every = check_checkpoint_every(checkpoint_every)

    @staticmethod
    def _input(name, t, shape):
        """``t`` in float64 of ``shape``, finite, its material rule
        (:data:`diffcloth.validation.PARAMETER_RULES`) checked: errors name ``name``."""
        if t is None:
            return None
        t = as_float64(t, name, shape, finite=True)
        check_tensor_rule(t, PARAMETER_RULES.get(name, "finite"), name)
        return t

    @torch.compiler.disable  # the simulator runs eagerly inside a compiled model
    def forward(self, density=None, stretching=None, bending=None, forces=None, x0=None,
                v0=None, num_steps: int | None = None) -> torch.Tensor:
        sim = self.simulator
        n = sim.num_vertices
        if num_steps is None:
            if self.scene.end_time is None:
                raise ValueError("num_steps is required when the scene has no end_time")
            num_steps = int(round(self.scene.end_time / self.scene.dt))
        dtype = caller_dtype(density, stretching, bending, forces, x0, v0)
        density = self._input("density", density, ())
        stretching = self._input("stretching", stretching, (6, 4))
        bending = self._input("bending", bending, (3, 5))
        x0 = self._input("x0", x0, (n, 3))
        v0 = self._input("v0", v0, (n, 3))
        controls = None
        if forces is not None:
            forces = as_float64(forces, "forces", finite=True)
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
        X = sim.rollout(num_steps, state=state, controls=controls,
                        params=sim.parameters(materials), checkpoint_every=self.checkpoint_every)
        return X.to(dtype)
