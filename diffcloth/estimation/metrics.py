"""Errors and losses of a fit: trajectory error E(X), the fitting loss, parameter errors."""

from __future__ import annotations

import torch

from ..material import Material
from ..scene import Scene

ERROR_KEYS = ("density_err", "nonlinear_stretch_err", "linear_stretch_err", "bending_err")


# --- errors -------------------------------------------------------------------------------------


def scene_size(scene: Scene) -> float:
    """Cloth size L in m: the largest side of the bounding box of the first cloth's rest shape
    (material coordinates)."""
    uv = scene.cloths[0].rest_mesh().require_material_coords().detach().reshape(-1, 2)
    return float((uv.max(0).values - uv.min(0).values).max())


def trajectory_error(X: torch.Tensor, Y: torch.Tensor, size: float) -> float:
    """``E(X) = 1/(T n L) sum_{t=1..T} sum_i |X_ti - Y_ti|`` as a fraction (not percent).

    Args:
        X, Y: ``(T+1, n, 3)`` positions in m (frame 0 the initial state, not counted).
        size: the cloth size L in m.
    """
    if X.shape != Y.shape or X.dim() != 3 or X.shape[-1] != 3:
        raise ValueError(f"X and Y must both have shape (T+1, n, 3), got {tuple(X.shape)} and "
                         f"{tuple(Y.shape)}")
    if X.shape[0] < 2:
        raise ValueError(f"need at least 2 frames, got {X.shape[0]}")
    d = (X[1:].detach() - Y[1:].detach()).norm(dim=-1)
    return float(d.sum() / (d.shape[0] * d.shape[1] * size))


def _rel(p: torch.Tensor, p0: torch.Tensor) -> float:
    return float((p.detach() - p0.detach()).norm() / p0.detach().norm())


def parameter_errors(material: Material, truth: Material) -> dict[str, float]:
    """Relative errors ``|P - P0|_F / |P0|_F`` (fractions) of ``material`` against ``truth``.

    Keys: ``density_err``, ``linear_stretch_err`` (stretching row 0), ``nonlinear_stretch_err``
    (rows 1-5), ``bending_err``. Effective values (multipliers and ``thicken`` folded in) are
    compared.
    """
    s, s0 = material.effective_stretching(), truth.effective_stretching()
    return {
        "density_err": _rel(material.effective_density(), truth.effective_density()),
        "linear_stretch_err": _rel(s[0], s0[0]),
        "nonlinear_stretch_err": _rel(s[1:], s0[1:]),
        "bending_err": _rel(material.effective_bending(), truth.effective_bending()),
    }


def trajectory_loss(X: torch.Tensor, Y: torch.Tensor, size: float) -> torch.Tensor:
    """The fitting loss: mean over frames 1..T and vertices of ``|X - Y|^2 / L^2``, scaled by
    1e4 (so a loss of 1 is an RMS error of 1% of the cloth size)."""
    return ((X[1:] - Y[1:]) ** 2).sum(-1).mean() / size**2 * 1e4
