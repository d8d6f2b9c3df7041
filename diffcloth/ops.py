"""The only module that touches ``torch.ops.diffcloth``: autograd and fake-tensor registration.

Users call :class:`diffcloth.Simulator`; :func:`implicit_step` is the differentiable primitive
underneath, documented for those who build their own loop.
"""

from __future__ import annotations

import itertools

import torch

from . import _C  # noqa: F401  (loads the operator library)

_ops = torch.ops.diffcloth

# Tensor inputs of implicit_step, in schema order.
STEP_TENSORS = (
    "x", "v", "faces", "face_material", "dm_inv", "face_area", "hinges", "hinge_material",
    "hinge_data", "density", "stretching", "bending", "damping", "gravity", "wind_velocity",
    "wind_density", "wind_drag", "external_force", "handle_nodes", "handle_targets",
    "handle_stiffness",
)  # fmt: skip
# The differentiable ones, in the order of implicit_step_backward's outputs.
STEP_DIFFERENTIABLE = (
    "x", "v", "density", "stretching", "bending", "damping", "gravity", "wind_velocity",
    "wind_density", "wind_drag", "external_force", "handle_targets", "handle_stiffness",
)  # fmt: skip
_DIFF_POSITION = tuple(STEP_TENSORS.index(name) for name in STEP_DIFFERENTIABLE)
_NUM_TENSORS = len(STEP_TENSORS)

_topology_keys = itertools.count()


def new_topology_key() -> int:
    """A fresh key under which the C++ side caches a mesh's pattern and CHOLMOD analysis."""
    return next(_topology_keys)


def release_topology(key: int) -> None:
    _ops.release_topology(key)


def factor_memory() -> dict:
    """Memory held by factorizations kept for backward passes: bytes, count, limit (bytes)."""
    held, count, limit = _ops.factor_memory()
    return {"bytes": held, "factors": count, "limit_bytes": limit}


def set_factor_memory_limit(num_bytes: int) -> None:
    """Cap the memory of kept factorizations; past it, backward passes refactor instead."""
    _ops.set_factor_memory_limit(int(num_bytes))


class _FactorRef:
    """Frees a kept factorization when the autograd graph that needs it is freed."""

    __slots__ = ("factor_id",)

    def __init__(self, factor_id: torch.Tensor):
        self.factor_id = factor_id

    def release(self) -> None:
        if self.factor_id is not None:
            _ops.release_factor(self.factor_id)
            self.factor_id = None

    def __del__(self):
        try:
            self.release()
        except Exception:  # interpreter shutdown
            pass


@torch.library.register_fake("diffcloth::implicit_step")
def _implicit_step_fake(x, v, *args):
    return torch.empty_like(x), torch.empty_like(v), x.new_empty((), dtype=torch.long)


@torch.library.register_fake("diffcloth::implicit_step_backward")
def _implicit_step_backward_fake(grad_x_new, grad_v_new, x, v, v_new, *args):
    tensors = (x, v) + tuple(args[:_NUM_TENSORS - 2])
    mask = args[-1]
    return [
        torch.empty_like(tensors[pos]) if want else x.new_empty((0,))
        for pos, want in zip(_DIFF_POSITION, mask, strict=True)
    ]


def _setup_context(ctx, inputs, output):
    x_new, v_new, factor_id = output
    ctx.save_for_backward(*inputs[:_NUM_TENSORS], v_new, factor_id)
    ctx.dt = inputs[_NUM_TENSORS]
    ctx.topology_key = inputs[_NUM_TENSORS + 1]
    ctx.factor = _FactorRef(factor_id) if type(factor_id) is torch.Tensor else None


def _backward(ctx, grad_x_new, grad_v_new, _grad_factor):
    saved = ctx.saved_tensors
    tensors, v_new, factor_id = saved[:_NUM_TENSORS], saved[_NUM_TENSORS], saved[-1]
    x = tensors[0]
    if grad_x_new is None:
        grad_x_new = torch.zeros_like(x)
    if grad_v_new is None:
        grad_v_new = torch.zeros_like(x)
    mask = [bool(ctx.needs_input_grad[pos]) for pos in _DIFF_POSITION]
    grads = _ops.implicit_step_backward(
        grad_x_new, grad_v_new, x, tensors[1], v_new, *tensors[2:], ctx.dt, ctx.topology_key,
        factor_id, mask,
    )
    if ctx.factor is not None:
        ctx.factor.release()  # a second backward (retain_graph) refactors
    result = [None] * (_NUM_TENSORS + 3)
    for pos, want, g in zip(_DIFF_POSITION, mask, grads, strict=True):
        if want:
            result[pos] = g
    return tuple(result)


torch.library.register_autograd(
    "diffcloth::implicit_step", _backward, setup_context=_setup_context
)


def implicit_step(*, x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                  hinge_data, density, stretching, bending, damping, gravity, wind_velocity,
                  wind_density, wind_drag, external_force, handle_nodes, handle_targets,
                  handle_stiffness, dt: float, topology_key: int, keep_factor: bool | None = None):
    """One linearized implicit Euler step; returns ``(x_new, v_new)``, both ``(n, 3)`` float64.

    Shapes are those of the ``diffcloth::implicit_step`` schema (see ``csrc/ops/registration.cpp``).
    ``keep_factor`` keeps the step's Cholesky factor for the backward (default: when autograd
    will need it); ``False`` trades that memory for a refactorization in the backward.
    """
    args = (x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material, hinge_data,
            density, stretching, bending, damping, gravity, wind_velocity, wind_density,
            wind_drag, external_force, handle_nodes, handle_targets, handle_stiffness)
    if keep_factor is None:
        keep_factor = True
    needs_grad = torch.is_grad_enabled() and any(
        a.requires_grad for a in args if isinstance(a, torch.Tensor)
    )
    x_new, v_new, _ = _ops.implicit_step(*args, float(dt), int(topology_key),
                                         bool(keep_factor and needs_grad))
    return x_new, v_new


def implicit_step_profile(*, repeats: int = 10, **step_arguments) -> list[float]:
    """Seconds for the parts of one forward step: assembly, factorization, one solve."""
    names = STEP_TENSORS
    args = [step_arguments[k] for k in names]
    return _ops.implicit_step_profile(*args, float(step_arguments["dt"]),
                                      int(step_arguments["topology_key"]), int(repeats))
