"""A dense, pure-PyTorch reference of one implicit cloth step (no C++, no sparse solver).

The model is the ArcSim cloth model with the Wang 2011 materials, as the C++ core implements it:

* stretching: Green strain per face, stiffness ``k(C)`` from the 6x4 table (bilinear in
  direction and strain level, clamped, ``max(0, 2 value)``), ArcSim's force
  ``f = -a (k0 G00 fuu + k2 G11 fvv + k1 (G00 fvv + G11 fuu) + k3 G01 fuv)`` with ``k`` treated
  as constant, and ArcSim's Jacobian with the ``max(G, 0)`` clamps;
* bending: dihedral angle ``theta`` of each hinge, ``ke`` from the 3x5 table at
  ``kappa = |theta| l / (aA + aB)`` (the smaller of the two faces' materials), force
  ``-ke l^2/(4 (aA+aB)) (theta - theta0) grad(theta)`` and the Gauss-Newton Jacobian
  ``-ke l^2/(4 (aA+aB)) grad(theta) grad(theta)^T``;
* gravity, per-face wind (rest area, current unit normal, no Jacobian), external forces;
* handles: springs ``-k_h (x - target)``, ``dt^2 k_h`` on the diagonal of ``A``;
* ``A = M - dt^2 J_ext - sum_e dt (dt + d_e) J_e``, ``b = dt f + sum_e dt (dt + d_e) J_e v``,
  with ``d_e`` the face's material damping or, for a hinge, the mean of its two faces'.

Everything is written with differentiable torch ops on dense ``(3n, 3n)`` matrices and solved
with ``torch.linalg.solve``; gradients come from autograd, including the derivative of the
stiffness tables' interpolation with respect to the strain and of ``grad(theta)`` (obtained
here by double backward rather than the C++ closed form).
"""

from __future__ import annotations

import math

import torch

__all__ = ["reference_forces", "reference_step", "stretching_stiffness", "bending_stiffness"]


def _safe_sqrt(z: torch.Tensor) -> torch.Tensor:
    """sqrt with a zero derivative where the argument is not positive (as the C++ safe_sqrt)."""
    pos = z > 0
    safe = torch.where(pos, z, torch.ones_like(z))
    return torch.where(pos, torch.sqrt(safe), torch.zeros_like(z))


def stretching_stiffness(C00, C11, C01, table):
    """``(F, 4)`` stiffness ``k`` at ``C = F^T F`` for per-face tables ``(F, 6, 4)``."""
    diff = C00 - C11
    root = _safe_sqrt(4 * C01 * C01 + diff * diff)
    w = 0.5 * (C00 + C11 + root)
    phi_general = torch.atan2(C01, w - C11).abs()
    phi_axis = torch.where(C00 >= C11, torch.zeros_like(C00), torch.full_like(C00, math.pi / 2))
    phi = torch.where(C01 == 0, phi_axis, phi_general)
    s = (6 * (_safe_sqrt(w) - 1)).clamp(0.0, 1.0)
    a = (phi * (8 / math.pi)).clamp(0.0, 4.0)
    ia = a.detach().floor().clamp(max=3).long()
    fa = a - ia.to(a.dtype)
    w0, w1, w2 = 1 - s, s * (1 - fa), s * fa
    rows = torch.arange(table.shape[0])
    val = (w0[:, None] * table[:, 0] + w1[:, None] * table[rows, 1 + ia]
           + w2[:, None] * table[rows, 2 + ia])
    return torch.where(val > 0, 2 * val, torch.zeros_like(val))


def bending_stiffness(kappa_index, bias, table):
    """``(H,)`` ``ke`` for curvature index ``kappa / (10 1/m)``, direction ``bias`` in [0, 2]
    (units of 45 degrees) and per-hinge tables ``(H, 3, 5)``."""
    c = kappa_index.clamp(0.0, 4.0)
    ic = c.detach().floor().clamp(max=3).long()
    fc = c - ic.to(c.dtype)
    b = bias.clamp(0.0, 2.0)
    ib = b.floor().clamp(max=1).long()
    fb = b - ib.to(b.dtype)
    rows = torch.arange(table.shape[0])
    val = ((1 - fb) * (1 - fc) * table[rows, ib, ic] + (1 - fb) * fc * table[rows, ib, ic + 1]
           + fb * (1 - fc) * table[rows, ib + 1, ic] + fb * fc * table[rows, ib + 1, ic + 1])
    return torch.where(val > 0, val, torch.zeros_like(val))


def _dihedral(X: torch.Tensor) -> torch.Tensor:
    """Signed dihedral angles ``(H,)`` of hinges ``(H, 4, 3)``: edge x0-x1, x2 in face A =
    (x0, x1, x2), x3 in face B = (x1, x0, x3)."""
    x0, x1, x2, x3 = X.unbind(1)
    e = x1 - x0
    nA = torch.linalg.cross(e, x2 - x0)
    nB = torch.linalg.cross(x3 - x0, e)
    el = e.norm(dim=1)
    sin_part = (torch.linalg.cross(nA, nB) * e).sum(1) / el
    return torch.atan2(sin_part, (nA * nB).sum(1))


def _scatter_matrix(A, idx, blocks):
    """``A[idx_i, idx_j] += blocks`` for element index rows ``idx (E, k)`` (coordinates)."""
    E, k = idx.shape
    rows = idx[:, :, None].expand(E, k, k)
    cols = idx[:, None, :].expand(E, k, k)
    return A.index_put((rows.reshape(-1), cols.reshape(-1)), blocks.reshape(-1), accumulate=True)


def _coords(vertex_idx: torch.Tensor) -> torch.Tensor:
    """``(E, 3k)`` coordinate indices of element vertex indices ``(E, k)``."""
    return (3 * vertex_idx[:, :, None] + torch.arange(3)).reshape(vertex_idx.shape[0], -1)


def _internal(x, faces, face_material, dm_inv, face_area, hinges, hinge_material, hinge_data,
              stretching, bending, damping, dt):
    """Internal (stretching + bending) forces ``(n, 3)`` and ``sum_e c_e J_e`` ``(3n, 3n)``
    (``c_e = dt (dt + d_e)``; with ``dt = None`` the plain ``sum_e J_e``)."""
    n = x.shape[0]
    F = faces.shape[0]
    dtype = x.dtype
    f_int = torch.zeros((n, 3), dtype=dtype)
    CJ = torch.zeros((3 * n, 3 * n), dtype=dtype)
    eye3 = torch.eye(3, dtype=dtype)

    # --- stretching ---
    d00, d01, d10, d11 = dm_inv[:, 0, 0], dm_inv[:, 0, 1], dm_inv[:, 1, 0], dm_inv[:, 1, 1]
    du = torch.stack([-(d00 + d10), d00, d10], 1)  # xu = sum_a du[a] x_a
    dv = torch.stack([-(d01 + d11), d01, d11], 1)
    X = x[faces]  # (F, 3, 3)
    xu = (du[:, :, None] * X).sum(1)
    xv = (dv[:, :, None] * X).sum(1)
    C00, C11, C01 = (xu * xu).sum(1), (xv * xv).sum(1), (xu * xv).sum(1)
    G00, G11, G01 = (C00 - 1) / 2, (C11 - 1) / 2, C01 / 2
    k = stretching_stiffness(C00, C11, C01, stretching[face_material])
    k0, k1, k2, k3 = k.unbind(1)
    Du = (du[:, None, :, None] * eye3[None, :, None, :]).reshape(F, 3, 9)  # (F, 3, 9)
    Dv = (dv[:, None, :, None] * eye3[None, :, None, :]).reshape(F, 3, 9)
    fuu = torch.einsum("frk,fr->fk", Du, xu)
    fvv = torch.einsum("frk,fr->fk", Dv, xv)
    fuv = torch.einsum("frk,fr->fk", Du, xv) + torch.einsum("frk,fr->fk", Dv, xu)
    a = face_area
    f_face = -a[:, None] * (k0[:, None] * G00[:, None] * fuu + k2[:, None] * G11[:, None] * fvv
                            + k1[:, None] * (G00[:, None] * fvv + G11[:, None] * fuu)
                            + k3[:, None] * G01[:, None] * fuv)
    G00p, G11p = G00.clamp(min=0), G11.clamp(min=0)
    DuDu = Du.transpose(1, 2) @ Du
    DvDv = Dv.transpose(1, 2) @ Dv

    def outer(p, q):
        return p[:, :, None] * q[:, None, :]

    def sc(t):
        return t[:, None, None]

    J_face = -sc(a) * (sc(k0) * (outer(fuu, fuu) + sc(G00p) * DuDu)
                       + sc(k2) * (outer(fvv, fvv) + sc(G11p) * DvDv)
                       + sc(k1) * (outer(fuu, fvv) + outer(fvv, fuu) + sc(G00p) * DvDv
                                   + sc(G11p) * DuDu)
                       + sc(k3) / 2 * outer(fuv, fuv))
    c_face = damping[face_material]
    c_face = torch.ones_like(a) if dt is None else dt * (dt + c_face)
    fidx = _coords(faces)
    f_int = f_int.reshape(-1).index_add(0, fidx.reshape(-1), f_face.reshape(-1)).reshape(n, 3)
    CJ = _scatter_matrix(CJ, fidx, sc(c_face) * J_face)

    # --- bending ---
    H = hinges.shape[0]
    if H:
        with torch.enable_grad():
            Xh = x[hinges]  # (H, 4, 3)
            if not Xh.requires_grad:
                Xh = Xh.detach().requires_grad_(True)
            theta = _dihedral(Xh)
            (g,) = torch.autograd.grad(theta.sum(), Xh, create_graph=True)
        g = g.reshape(H, 12)
        coeff, kappa, bias, theta0 = hinge_data.unbind(1)
        kidx = theta.abs() * kappa
        mA, mB = hinge_material[:, 0], hinge_material[:, 1]
        keA = bending_stiffness(kidx, bias, bending[mA])
        keB = bending_stiffness(kidx, bias, bending[mB])
        ke = torch.where((mA == mB) | (keA <= keB), keA, keB)
        f_h = -(ke * coeff * (theta - theta0))[:, None] * g
        J_h = -sc(ke * coeff) * outer(g, g)
        dh = 0.5 * (damping[mA] + damping[mB])
        c_h = torch.ones_like(coeff) if dt is None else dt * (dt + dh)
        hidx = _coords(hinges)
        f_int = f_int.reshape(-1).index_add(0, hidx.reshape(-1), f_h.reshape(-1)).reshape(n, 3)
        CJ = _scatter_matrix(CJ, hidx, sc(c_h) * J_h)
    return f_int, CJ


def vertex_masses(n, faces, face_material, face_area, density):
    mf = density[face_material] * face_area / 3
    return torch.zeros(n, dtype=face_area.dtype).index_add(0, faces.reshape(-1),
                                                            mf.repeat_interleave(3))


def wind_forces(x, v, faces, face_area, wind_velocity, wind_density, wind_drag):
    """``(n, 3)`` wind forces: per face ``rho a |vn| vn n + drag a (vrel - vn n)``, a third to
    each vertex (``a`` the rest area, ``n`` the current unit normal)."""
    X = x[faces]
    nr = torch.linalg.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
    nrm = nr / nr.norm(dim=1, keepdim=True)
    vrel = wind_velocity - v[faces].mean(1)
    vn = (nrm * vrel).sum(1, keepdim=True)
    a = face_area[:, None]
    fw = wind_density * a * vn.abs() * vn * nrm + wind_drag * a * (vrel - vn * nrm)
    per_vertex = (fw / 3)[:, None, :].expand(-1, 3, -1).reshape(-1, 3)
    return torch.zeros_like(x).index_add(0, faces.reshape(-1), per_vertex)


def reference_forces(*, x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                     hinge_data, density, stretching, bending, damping, gravity, wind_velocity,
                     wind_density, wind_drag, external_force, handle_nodes, handle_targets,
                     handle_stiffness, **_ignored):
    """Total force ``(n, 3)`` per vertex: internal + gravity + wind + external + handles."""
    f, _, _ = _forces(x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                      hinge_data, density, stretching, bending, damping, gravity, wind_velocity,
                      wind_density, wind_drag, external_force, handle_nodes, handle_targets,
                      handle_stiffness, None)
    return f


def _forces(x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material, hinge_data,
            density, stretching, bending, damping, gravity, wind_velocity, wind_density,
            wind_drag, external_force, handle_nodes, handle_targets, handle_stiffness, dt):
    """(total force (n, 3), internal force Jacobian term (None without dt), vertex masses)."""
    n = x.shape[0]
    f_int, CJ = _internal(x, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                          hinge_data, stretching, bending, damping, dt)
    m = vertex_masses(n, faces, face_material, face_area, density)
    f = f_int + m[:, None] * gravity + external_force
    f = f + wind_forces(x, v, faces, face_area, wind_velocity, wind_density, wind_drag)
    if handle_nodes.numel():
        f = f.index_add(0, handle_nodes, -handle_stiffness * (x[handle_nodes] - handle_targets))
    return f, CJ, m


def reference_step(*, x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                   hinge_data, density, stretching, bending, damping, gravity, wind_velocity,
                   wind_density, wind_drag, external_force, handle_nodes, handle_targets,
                   handle_stiffness, dt, **_ignored):
    """One step, same arguments as :func:`diffcloth.ops.implicit_step`; returns ``(x', v')``."""
    n = x.shape[0]
    f, CJ, m = _forces(x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                       hinge_data, density, stretching, bending, damping, gravity, wind_velocity,
                       wind_density, wind_drag, external_force, handle_nodes, handle_targets,
                       handle_stiffness, dt)
    diag = m.repeat_interleave(3)
    if handle_nodes.numel():
        hd = torch.zeros(n, dtype=x.dtype).index_add(
            0, handle_nodes, (dt * dt * handle_stiffness).expand(handle_nodes.shape[0]))
        diag = diag + hd.repeat_interleave(3)
    A = torch.diag(diag) - CJ
    b = dt * f.reshape(-1) + CJ @ v.reshape(-1)
    dv = torch.linalg.solve(A, b).reshape(n, 3)
    v_new = v + dv
    return x + dt * v_new, v_new
