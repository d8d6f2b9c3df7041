"""Observed trajectories from files: a ``.npy`` array or a folder of OBJ frames, and the checks
that they fit a scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..mesh_io import load_obj
from ..tensors import DTYPE

__all__ = ["check_observed", "load_observed", "load_observed_files"]


def load_observed(path) -> torch.Tensor:
    """An observed trajectory: a ``.npy`` array ``(T, n, 3)`` (m) or a folder of OBJ frames
    (sorted by name, one mesh per frame). Returns float64 ``(T, n, 3)``.

    Raises:
        FileNotFoundError: no such file or folder, or a folder without ``.obj`` files.
        ValueError: not a ``.npy`` file or a folder, an array that is not ``(T, n, 3)`` real
            numbers, frames with different vertex counts, or a malformed OBJ file
            (:class:`~diffcloth.MeshError`).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"observed trajectory not found: '{path}'")
    if path.is_dir():
        files = sorted(path.glob("*.obj"))
        if not files:
            raise FileNotFoundError(f"no .obj frames in '{path}'")
        return load_observed_files(files)
    if path.suffix != ".npy" or not path.is_file():
        raise ValueError(f"observed must be a .npy file or a folder of OBJ frames, got '{path}'")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise ValueError(f"'{path}' is not a NumPy array file: {e}") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        what = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
        raise ValueError(f"observed array '{path}' must hold real numbers, got {what}")
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"observed array must have shape (T, n, 3), got {arr.shape}")
    return torch.as_tensor(arr, dtype=DTYPE)


def load_observed_files(files) -> torch.Tensor:
    """Positions ``(T, n, 3)`` of OBJ frames, in the given order; ``ValueError`` naming the
    first frame whose vertex count differs from the first file's."""
    frames = []
    for f in files:
        x = load_obj(f).vertices
        if frames and x.shape != frames[0].shape:
            raise ValueError(f"the OBJ frame '{f}' has {x.shape[0]} vertices, the first frame "
                             f"'{files[0]}' {frames[0].shape[0]}")
        frames.append(x)
    return torch.stack(frames).to(DTYPE)


def check_observed(observed: torch.Tensor, scene, source) -> torch.Tensor:
    """Return ``observed`` if it is a trajectory of ``scene``'s first cloth: at least 2 frames
    of ``(n, 3)`` finite positions; ``ValueError`` naming ``source`` (the file) otherwise."""
    n = scene.cloths[0].mesh.num_vertices
    if tuple(observed.shape[1:]) != (n, 3) or observed.shape[0] < 2:
        raise ValueError(f"expected at least 2 frames of ({n}, 3) positions (the scene's "
                         f"cloth), got shape {tuple(observed.shape)}")
    if not bool(torch.isfinite(observed).all()):
        raise ValueError(f"'{source}' holds NaN or Inf")
    return observed
