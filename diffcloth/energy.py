"""The cloth's energies: kinetic, elastic (stretching and bending) and gravitational.

:func:`energies` evaluates them for a state of a :class:`~diffcloth.Simulator`'s cloths
(:meth:`Simulator.energy <diffcloth.Simulator.energy>`). The elastic energies are ArcSim's,
whose derivatives with the stiffness held fixed are the model's forces:

* stretching, per face: ``a/2 (k0 G00^2 + k2 G11^2 + 2 k1 G00 G11 + 2 k3 G01^2)`` with the
  Green strain ``G`` and the stiffness ``k`` read from the material's table at the current
  strain (ArcSim's cache of it under ``ModelOptions(stretching_lookup="grid")``);
* bending, per hinge: ``ke coeff (theta - theta0)^2 / 2``, ``coeff = l^2 / (4 (aA + aB))``,
  ``ke`` read at the hinge's curvature (the smaller of its two faces' materials).

The tabulated stiffness makes the model's forces not exactly conservative (``k`` changes with
the strain, and the force treats it as constant), so these energies are a measure of the state
(for example of the stability of a run) rather than a quantity the step conserves.

The stiffness lookups are written with differentiable torch operations.
"""

from __future__ import annotations

import math

import torch

__all__ = ["bending_stiffness", "dihedral_angles", "energies", "stretching_stiffness",
           "stretching_stiffness_grid"]


def _index(t: torch.Tensor, top: int) -> torch.Tensor:
    """The table cell ``floor(t)`` in ``[0, top]`` (0 where ``t`` is NaN: the value stays NaN)."""
    return torch.nan_to_num(t.detach(), nan=0.0).floor().clamp(0, top).long()


def _safe_sqrt(z: torch.Tensor) -> torch.Tensor:
    """sqrt with a zero derivative where the argument is not positive (as the C++ safe_sqrt)."""
    pos = z > 0
    safe = torch.where(pos, z, torch.ones_like(z))
    return torch.where(pos, torch.sqrt(safe), torch.zeros_like(z))


def _atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """atan2 with a zero derivative at the origin (as the C++ atan2_value)."""
    origin = (y == 0) & (x == 0)
    return torch.where(origin, torch.zeros_like(y),
                       torch.atan2(torch.where(origin, torch.ones_like(y), y), x))


def stretching_stiffness(C00, C11, C01, table):
    """``(F, 4)`` stiffness ``k`` at ``C = F^T F`` for per-face tables ``(F, 6, 4)``."""
    diff = C00 - C11
    root = _safe_sqrt(4 * C01 * C01 + diff * diff)
    w = 0.5 * (C00 + C11 + root)
    # the largest principal stretch's direction |atan2(C01, w - C11)| as the principal axis'
    # angle (csrc/core/cloth_model.h): the same value, no cancellation in w - C11
    phi = 0.5 * _atan2(2 * C01, diff).abs()
    s = (6 * (_safe_sqrt(w) - 1)).clamp(0.0, 1.0)
    a = (phi * (8 / math.pi)).clamp(0.0, 4.0)
    ia = _index(a, 3)
    fa = a - ia.to(a.dtype)
    # near an isotropic strain the directional samples blend into their mean over directions
    # (csrc/core/cloth_model.h, kIsotropyScale)
    d2 = 4 * C01 * C01 + diff * diff
    beta = d2 / (d2 + ISOTROPY_SCALE**2)
    w0, w1, w2, wm = 1 - s, s * beta * (1 - fa), s * beta * fa, s * (1 - beta)
    rows = torch.arange(table.shape[0])
    mean = (table[:, 1:] * _DIRECTION_MEAN[:, None].to(table.dtype)).sum(1)
    val = (w0[:, None] * table[:, 0] + w1[:, None] * table[rows, 1 + ia]
           + w2[:, None] * table[rows, 2 + ia] + wm[:, None] * mean)
    return torch.where(val > 0, 2 * val, torch.zeros_like(val))


# The stiffness's blend near an isotropic strain: its scale in lambda_1 - lambda_2 of C, and the
# trapezoidal mean of the five directional rows over 0-90 degrees.
ISOTROPY_SCALE = 1e-4
_DIRECTION_MEAN = torch.tensor([0.125, 0.25, 0.25, 0.25, 0.125], dtype=torch.float64)


def stretching_samples(table):
    """ArcSim's cache of the stiffness, ``(4, 30, 30, 30)``, for one ``(6, 4)`` table, built as
    the paper's code builds it (dde.cpp, evaluate_stretching_samples): ``grid_sample`` of the
    ``(4, 2, 5)`` table (row 0 at strain level 0, rows 1-5 at level 1) at each sample's
    direction and strain level, then ``max(0, 2 .)``."""
    n = 30
    i, j, k = torch.meshgrid(*(torch.arange(n, dtype=table.dtype),) * 3, indexing="ij")
    a, b, c = 0.5 + i * 2 / n, 0.5 + j * 2 / n, k * 2 / n
    w = 0.5 * (a + b + torch.sqrt(4 * c * c + (a - b) ** 2))
    v1, v0 = c, w - b
    on_axis = k == 0
    v1 = torch.where(on_axis, torch.where(i >= j, 0.0, 1.0).to(table.dtype), v1)
    v0 = torch.where(on_axis, torch.where(i >= j, 1.0, 0.0).to(table.dtype), v0)
    angle = (torch.atan2(v1, v0) / math.pi).abs() * 8
    strain = (torch.sqrt(w) - 1) * 6
    grid = torch.stack([angle / 2 - 1, strain * 2 - 1], -1).reshape(1, n * n, n, 2)
    data = torch.cat([table[0][:, None, None].expand(4, 1, 5),
                      table[1:].T[:, None, :]], dim=1)  # (4, 2, 5)
    out = torch.nn.functional.grid_sample(data[None], grid, mode="bilinear",
                                          padding_mode="border", align_corners=True)
    return torch.relu(2 * out.reshape(4, n, n, n))


def stretching_stiffness_grid(C00, C11, C01, tables, face_material):
    """``(F, 4)`` stiffness read trilinearly from each face's material cache at (G00, G11,
    |G01|), clamped to the grid (dde.cpp, stretching_stiffness)."""
    n = 30
    G00, G11, G01 = (C00 - 1) / 2, (C11 - 1) / 2, C01 / 2
    coords = torch.stack([G01.abs(), G11 + 0.25, G00 + 0.25], -1) * (n * 2 / (n - 1.0)) - 1
    k = torch.zeros(C00.shape[0], 4, dtype=C00.dtype)
    for m in range(tables.shape[0]):
        sel = face_material == m
        if not sel.any():
            continue
        samples = stretching_samples(tables[m])
        out = torch.nn.functional.grid_sample(samples[None], coords[sel].reshape(1, 1, 1, -1, 3),
                                              mode="bilinear", padding_mode="border",
                                              align_corners=True)
        k = k.index_put((sel.nonzero().squeeze(1),), out.reshape(4, -1).T)
    return k


def bending_stiffness(kappa_index, bias, table):
    """``(H,)`` ``ke`` for curvature index ``kappa / (10 1/m)``, direction ``bias`` in [0, 2]
    (units of 45 degrees) and per-hinge tables ``(H, 3, 5)``."""
    c = kappa_index.clamp(0.0, 4.0)
    ic = _index(c, 3)
    fc = c - ic.to(c.dtype)
    b = bias.clamp(0.0, 2.0)
    ib = _index(b, 1)
    fb = b - ib.to(b.dtype)
    rows = torch.arange(table.shape[0])
    val = ((1 - fb) * (1 - fc) * table[rows, ib, ic] + (1 - fb) * fc * table[rows, ib, ic + 1]
           + fb * (1 - fc) * table[rows, ib + 1, ic] + fb * fc * table[rows, ib + 1, ic + 1])
    return torch.where(val > 0, val, torch.zeros_like(val))


def dihedral_angles(X: torch.Tensor) -> torch.Tensor:
    """Signed dihedral angles ``(H,)`` of hinges ``(H, 4, 3)``: edge x0-x1, x2 in face A =
    (x0, x1, x2), x3 in face B = (x1, x0, x3)."""
    x0, x1, x2, x3 = X.unbind(1)
    e = x1 - x0
    nA = torch.linalg.cross(e, x2 - x0)
    nB = torch.linalg.cross(x3 - x0, e)
    el = e.norm(dim=1)
    sin_part = (torch.linalg.cross(nA, nB) * e).sum(1) / el
    return torch.atan2(sin_part, (nA * nB).sum(1))


def _strains(x, dm_inv, faces):
    """``C00, C11, C01`` of ``C = F^T F`` per face."""
    d00, d01, d10, d11 = dm_inv[:, 0, 0], dm_inv[:, 0, 1], dm_inv[:, 1, 0], dm_inv[:, 1, 1]
    X = x[faces]
    xu = (torch.stack([-(d00 + d10), d00, d10], 1)[:, :, None] * X).sum(1)
    xv = (torch.stack([-(d01 + d11), d01, d11], 1)[:, :, None] * X).sum(1)
    return (xu * xu).sum(1), (xv * xv).sum(1), (xu * xv).sum(1)


def energies(simulator, x: torch.Tensor, v: torch.Tensor | None = None,
             params=None) -> dict[str, torch.Tensor]:
    """The energies (J) of positions ``x`` (and velocities ``v``) of ``simulator``'s cloths.

    Returns ``kinetic`` (0 without ``v``), ``stretching``, ``bending`` and ``gravity`` (``-sum
    m g . x``, zero at the origin) as 0-dim float64 tensors, differentiable in ``x``, ``v``
    and ``params`` (default: the scene's, :meth:`Simulator.parameters`).
    """
    model = simulator.model
    params = simulator.parameters() if params is None else params
    x = torch.as_tensor(x, dtype=torch.float64)
    n = model.num_vertices
    if x.shape != (n, 3):
        raise ValueError(f"x must have shape ({n}, 3), got {tuple(x.shape)}")
    if v is not None:
        v = torch.as_tensor(v, dtype=torch.float64)
        if v.shape != (n, 3):
            raise ValueError(f"v must have shape ({n}, 3), got {tuple(v.shape)}")
    options = simulator.scene.model
    mass = simulator.masses(params)
    C00, C11, C01 = _strains(x, model.dm_inv, model.faces)
    if options.stretching_lookup == "grid":
        k = stretching_stiffness_grid(C00, C11, C01, params.stretching, model.face_material)
    else:
        k = stretching_stiffness(C00, C11, C01, params.stretching[model.face_material])
    G00, G11, G01 = (C00 - 1) / 2, (C11 - 1) / 2, C01 / 2
    stretch = 0.5 * model.face_area * (k[:, 0] * G00 ** 2 + k[:, 2] * G11 ** 2
                                       + 2 * k[:, 1] * G00 * G11 + 2 * k[:, 3] * G01 ** 2)
    bend = x.new_zeros(())
    if model.hinges.shape[0]:
        theta = dihedral_angles(x[model.hinges])
        coeff, kappa, bias, theta0 = model.hinge_data.unbind(1)
        kidx = (-theta) * kappa if options.bending_angle == "signed" else theta.abs() * kappa
        mA, mB = model.hinge_material[:, 0], model.hinge_material[:, 1]
        keA = bending_stiffness(kidx, bias, params.bending[mA])
        keB = bending_stiffness(kidx, bias, params.bending[mB])
        ke = torch.where((mA == mB) | (keA <= keB), keA, keB)
        bend = (0.5 * ke * coeff * (theta - theta0) ** 2).sum()
    kinetic = x.new_zeros(()) if v is None else 0.5 * (mass[:, None] * v * v).sum()
    gravity = -(mass[:, None] * x * params.gravity).sum()
    return dict(kinetic=kinetic, stretching=stretch.sum(), bending=bend, gravity=gravity)


def energy_values(simulator, state, params) -> dict[str, float]:
    """:meth:`Simulator.energy`: the :func:`energies` of ``state`` (float64, checked) for
    ``params`` as floats (J), with ``elastic``, stretching plus bending."""
    with torch.no_grad():
        e = {k: float(t) for k, t in energies(simulator, state.x, state.v, params).items()}
    e["elastic"] = e["stretching"] + e["bending"]
    return e
