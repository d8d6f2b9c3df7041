"""The dtypes of the package and the checks of tensor arguments shared by its modules."""

from __future__ import annotations

import torch

DTYPE = torch.float64  # every position, velocity and parameter
ITYPE = torch.int64  # every index array


def describe(t) -> str:
    """``"float32 (4, 3)"`` for a tensor, the type's name for anything else."""
    if isinstance(t, torch.Tensor):
        return f"{str(t.dtype).removeprefix('torch.')} {tuple(t.shape)}"
    return type(t).__name__


def check_tensor(t, name: str, shape: tuple, dtype: torch.dtype = DTYPE,
                 finite: bool = False) -> torch.Tensor:
    """Return ``t`` if it is a CPU tensor of ``dtype`` and ``shape``, else raise ``ValueError``
    naming ``name``, the expected and the actual dtype and shape; with ``finite``, NaN or Inf
    raise too."""
    if (not isinstance(t, torch.Tensor) or t.dtype != dtype or tuple(t.shape) != tuple(shape)
            or t.device.type != "cpu"):
        where = "" if not isinstance(t, torch.Tensor) or t.device.type == "cpu" else \
            f" on {t.device}"
        raise ValueError(f"{name} must be a {str(dtype).removeprefix('torch.')} CPU tensor of "
                         f"shape {tuple(shape)}, got {describe(t)}{where}")
    if finite and not torch.isfinite(t.detach()).all():
        raise ValueError(f"{name} contains NaN or Inf")
    return t
