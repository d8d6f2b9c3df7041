"""Observed trajectories from files: a ``.npy`` array or a folder of OBJ frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..mesh_io import load_obj
from ..tensors import DTYPE


def load_observed(path) -> torch.Tensor:
    """An observed trajectory: a ``.npy`` array ``(T, n, 3)`` (m) or a folder of OBJ frames
    (sorted by name, one mesh per frame). Returns float64 ``(T, n, 3)``."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.obj"))
        if not files:
            raise FileNotFoundError(f"no .obj frames in '{path}'")
        return load_observed_files(files)
    if path.suffix == ".npy":
        arr = np.load(path)
        if arr.ndim != 3 or arr.shape[-1] != 3:
            raise ValueError(f"observed array must have shape (T, n, 3), got {arr.shape}")
        return torch.as_tensor(arr, dtype=DTYPE)
    raise ValueError(f"observed must be a .npy file or a folder of OBJ frames, got '{path}'")


def load_observed_files(files) -> torch.Tensor:
    """Positions ``(T, n, 3)`` of OBJ frames, in the given order."""
    return torch.stack([load_obj(f).vertices for f in files]).to(DTYPE)
