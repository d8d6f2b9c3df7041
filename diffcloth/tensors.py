"""The dtypes of the package and the checks of tensor arguments shared by its modules.

Everything is computed in float64 (:data:`DTYPE`). Tensors a user passes to a step or a rollout
(states, controls, parameters, the inputs of :class:`diffcloth.nn.ClothRollout`) may also be
float32 (or another floating-point dtype): :func:`as_float64` converts them, so their gradients
come back in their own dtype, and results are returned in :func:`caller_dtype` of the inputs.
"""

from __future__ import annotations

import torch

DTYPE = torch.float64  # every position, velocity and parameter
ITYPE = torch.int64  # every index array


def describe(t) -> str:
    """``"float32 (4, 3)"`` for a tensor, the type's name for anything else."""
    if isinstance(t, torch.Tensor):
        return f"{str(t.dtype).removeprefix('torch.')} {tuple(t.shape)}"
    return type(t).__name__


def as_float64(t, name: str, shape: tuple | None = None, finite: bool = False) -> torch.Tensor:
    """``t`` as the float64 CPU tensor the computation uses. A floating-point tensor of any
    precision (float32, float16, bfloat16) is converted with ``Tensor.to``, so gradients flow
    back to ``t`` in its own dtype; a float64 tensor is returned as it is.

    Raises ``TypeError`` for a non-tensor or a tensor of integers, booleans or complex numbers
    and ``ValueError`` for a tensor on another device (naming it), of another ``shape`` (when
    given) or, with ``finite``, holding NaN or Inf; each message names ``name``."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {describe(t)}")
    if t.device.type != "cpu":
        raise ValueError(f"{name} must be a CPU tensor, got a tensor on {t.device}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor (float64, or float32 converted "
                        f"to float64), got {describe(t)}")
    if shape is not None and tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(t.shape)}")
    t = t.to(DTYPE)
    if finite and not torch.isfinite(t.detach()).all():
        raise ValueError(f"{name} contains NaN or Inf")
    return t


def caller_dtype(*tensors) -> torch.dtype:
    """The dtype results are returned in: the floating dtypes of the given tensors (``None``
    and non-tensors skipped) promoted as PyTorch promotes them; float64 when there are
    none."""
    dtypes = [t.dtype for t in tensors if isinstance(t, torch.Tensor) and t.is_floating_point()]
    if not dtypes:
        return DTYPE
    out = dtypes[0]
    for d in dtypes[1:]:
        out = torch.promote_types(out, d)
    return out
