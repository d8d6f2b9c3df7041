"""PyTorch modules around the simulator.

:class:`ClothRollout` makes a scene's rollout a ``torch.nn.Module`` whose inputs are the
physical quantities one wants a network to predict (material tables, forces, initial state),
so a simulation can sit inside a model and be trained end to end.
:class:`BatchClothRollout` is its batched form: the same inputs with a batch dimension first,
``B`` rollouts of one cloth mesh stepped together by a :class:`~diffcloth.BatchSimulator`,
the trajectories ``(B, T + 1, n, 3)``.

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
from collections.abc import Sequence

import torch

from .batch import BatchSimulator
from .checkpointing import check_checkpoint_every
from .scene import Scene
from .simulator import Simulator, State
from .state import detached
from .tensors import as_float64, caller_dtype
from .validation import PARAMETER_RULES, check_tensor_rule

__all__ = ["BatchClothRollout", "ClothRollout"]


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


# BatchClothRollout's inputs: (name, shape of one scene's value; "n" the vertex count)
_BATCH_INPUTS = (("density", ()), ("stretching", (6, 4)), ("bending", (3, 5)),
                 ("x0", ("n", 3)), ("v0", ("n", 3)))


class BatchClothRollout(torch.nn.Module):
    """``B`` differentiable rollouts of one cloth mesh in one module: :class:`ClothRollout`
    with a batch dimension first on every input and on the result.

    ``forward(density=None, stretching=None, bending=None, forces=None, x0=None, v0=None,
    num_steps=None)`` returns the positions ``(B, num_steps + 1, n, 3)`` (m), each scene's
    initial state first. Each given tensor overrides the scenes' values for this call, one
    row per scene, and keeps its autograd graph:

    - ``density``: ``(B,)`` kg/m^2; ``stretching``: ``(B, 6, 4)`` N/m; ``bending``:
      ``(B, 3, 5)`` N m (the first cloth's material, as :class:`ClothRollout`'s).
    - ``forces``: ``(B, num_steps, n, 3)`` N, per-step external forces (or ``(B, n, 3)``, the
      same at every step).
    - ``x0``, ``v0``: ``(B, n, 3)`` initial positions (m) and velocities (m/s).
    - ``num_steps``: steps to simulate (default: up to the first scene's ``end_time``).

    Every scene's trajectory and gradients are those of its own :class:`ClothRollout` call,
    bit for bit (:class:`~diffcloth.BatchSimulator`); the scenes run in parallel on torch's
    threads. The inputs are checked as :class:`ClothRollout` checks them, the errors naming
    the argument and the scene's row (``stretching[2]``); inputs whose batch sizes disagree,
    with each other or with the module's scenes, raise ``ValueError`` naming them.

    A scene whose step fails does not stop the others: its trajectory is NaN from the
    failure on and its status (``status.error``) is in :attr:`last_states`, one final
    :class:`~diffcloth.State` per scene (detached).

    Args:
        scene: one :class:`~diffcloth.Scene`, the same for every row (``B`` is then read from
            the inputs, or ``batch_size``), or a list of ``B`` scenes that share their cloth
            mesh, handles and obstacles (:class:`~diffcloth.BatchSimulator`'s rules), each
            row's base values coming from its own scene.
        batch_size: ``B`` for a single scene when no input gives it (e.g. a rollout of the
            scene's own values); ``None``: read from the inputs.
        keep_factors: passed to :class:`~diffcloth.BatchSimulator`.
        checkpoint_every: only ``None``. A batch keeps the whole rollout's graph (its
            rollout has no checkpointed form); ``ValueError`` otherwise (use one
            :class:`ClothRollout` per scene with ``checkpoint_every`` for bounded memory).
    """

    def __init__(self, scene: Scene | Sequence[Scene], batch_size: int | None = None,
                 keep_factors: bool = True, checkpoint_every: int | None = None):
        super().__init__()
        check_checkpoint_every(checkpoint_every)
        if checkpoint_every is not None:
            raise ValueError("BatchClothRollout: checkpoint_every is not supported for a batch "
                             "(BatchSimulator.rollout keeps the whole graph); use one "
                             "ClothRollout(checkpoint_every=k) per scene for bounded memory")
        if batch_size is not None and (isinstance(batch_size, bool) or not
                                       isinstance(batch_size, int) or batch_size < 1):
            raise ValueError(f"batch_size must be a positive integer or None, got "
                             f"{batch_size!r}")
        self.keep_factors = keep_factors
        self._simulators: dict[int, BatchSimulator] = {}
        if isinstance(scene, Scene):
            self.scenes = None
            self.scene = scene
            self.batch_size = batch_size
        else:
            scenes = list(scene)
            if batch_size is not None and batch_size != len(scenes):
                raise ValueError(f"batch_size {batch_size} disagrees with the {len(scenes)} "
                                 "scenes given")
            self.scenes, self.batch_size = scenes, len(scenes)
            self.scene = scenes[0] if scenes else None
            self._simulator(len(scenes))  # checks the scenes at once
        self.last_states = None

    def _simulator(self, batch: int) -> BatchSimulator:
        """The batch simulator of ``batch`` rows (one per batch size for a single scene)."""
        if batch not in self._simulators:
            scenes = self.scenes if self.scenes is not None else [self.scene] * batch
            self._simulators[batch] = BatchSimulator(scenes, keep_factors=self.keep_factors)
        return self._simulators[batch]

    def _batch_size(self, given: dict) -> int:
        """``B`` from the inputs' first dimensions (all equal, and equal to the module's)."""
        sizes = {}
        for name, t in given.items():
            if not isinstance(t, torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
            if t.dim() == 0:
                raise ValueError(f"{name} must have the batch dimension first, got a 0-d "
                                 "tensor")
            sizes[name] = int(t.shape[0])
        if self.batch_size is not None:
            sizes = {"the module's batch_size": self.batch_size, **sizes}
        if not sizes:
            raise ValueError("BatchClothRollout: no input gives the batch size; pass "
                             "batch_size= to the module or a batched input")
        first, b = next(iter(sizes.items()))
        for name, size in sizes.items():
            if size != b:
                raise ValueError(f"batch sizes disagree: {first} is {b}, {name} is {size}")
        return b

    @torch.compiler.disable  # the simulator runs eagerly inside a compiled model
    def forward(self, density=None, stretching=None, bending=None, forces=None, x0=None,
                v0=None, num_steps: int | None = None) -> torch.Tensor:
        raw = {"density": density, "stretching": stretching, "bending": bending,
               "forces": forces, "x0": x0, "v0": v0}
        given = {k: t for k, t in raw.items() if t is not None}
        B = self._batch_size(given)
        bsim = self._simulator(B)
        n = bsim.num_vertices
        scene0 = bsim.simulators[0].scene
        if num_steps is None:
            if scene0.end_time is None:
                raise ValueError("num_steps is required when the scene has no end_time")
            num_steps = int(round(scene0.end_time / scene0.dt))
        dtype = caller_dtype(*given.values())
        inputs = {}
        for name, shape in _BATCH_INPUTS:
            if raw[name] is not None:
                shape = (B, *(n if d == "n" else d for d in shape))
                t = as_float64(raw[name], name, shape, finite=True)
                check_tensor_rule(t, PARAMETER_RULES.get(name, "finite"), name)
                inputs[name] = t
        controls = None
        if forces is not None:
            forces = as_float64(forces, "forces", finite=True)
            if tuple(forces.shape) == (B, n, 3):
                forces = forces[:, None].expand(B, num_steps, n, 3)
            if tuple(forces.shape) != (B, num_steps, n, 3):
                raise ValueError(f"forces must have shape ({B}, {num_steps}, {n}, 3) or "
                                 f"({B}, {n}, 3), got {tuple(forces.shape)}")
            controls = forces
        states, params = [], []
        for b, sim in enumerate(bsim.simulators):
            state = sim.reset()
            if "x0" in inputs or "v0" in inputs:
                state = State(x=inputs["x0"][b] if "x0" in inputs else state.x,
                              v=inputs["v0"][b] if "v0" in inputs else state.v)
            states.append(state)
            cloths = sim.scene.cloths
            changes = {k: inputs[k][b] for k in ("density", "stretching", "bending")
                       if k in inputs}
            material = cloths[0].material
            materials = [dataclasses.replace(material, **changes) if changes else material,
                         *(c.material for c in cloths[1:])]
            params.append(sim.parameters(materials))
        X = bsim.rollout(num_steps, states=states, controls=controls, params=params)
        self.last_states = [detached(s, obstacles=True) for s in bsim.last_states]
        return X.to(dtype)
