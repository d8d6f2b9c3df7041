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
* gravity, per-face wind (rest area, current unit normal, no Jacobian), integrated over the
  step (the explicit force over ``1 + rho |vn| dt / sigma``, the drag times
  ``(1 - exp(-c dt)) / (c dt)``, ``c = drag / sigma``) or, with ``model_flags`` bit 16,
  explicit; external forces;
* handles: springs ``-k_h (x - target)``, implicit: ``dt^2 k_h`` on the diagonal of ``A`` and
  ``-dt^2 k_h v`` in ``b``;
* ``A = M - sum_e c_e J_e``, ``b = dt f + sum_e c_e J_e v``, with ``c_e = dt (dt + d_e)`` for
  stretching and bending (``d_e`` the face's material damping or, for a hinge, the mean of its
  two faces') and ``c_e = dt^2`` for handles and proximity;
* the model options: the stretching stiffness read from ArcSim's 30^3 cache with
  ``torch.nn.functional.grid_sample`` as the paper's code does (``model_flags`` bit 1); the
  bending table read at minus the signed angle (bit 2); wind normals and the bending table's
  angle at ``geometry_x`` when it is not empty;
* proximity constraints: ``E = k v^3 / (6 r)``, ``v = max(r - d, 0)``, with ArcSim's normal,
  weights and distance d at x; friction ``-w_i (f/v) T v_rel`` with ``f/v = min(mu f_n / |T
  v_rel|, 1 / (dt sum w^2/m))``, implicit in v; pairs closer than the projection thickness
  moved apart after the solve, ``x' = x + P(x) + dt v'``.

Everything is written with differentiable torch ops on dense ``(3n, 3n)`` matrices and solved
with ``torch.linalg.solve``; gradients come from autograd, including the derivative of the
stiffness tables' interpolation with respect to the strain and of ``grad(theta)`` (obtained
here by double backward rather than the C++ closed form).
"""

from __future__ import annotations

import torch
from reference_contact import implicit_contact, pair_geometry

from diffcloth.energy import bending_stiffness, stretching_stiffness, stretching_stiffness_grid
from diffcloth.energy import dihedral_angles as _dihedral

__all__ = ["reference_forces", "reference_step", "stretching_stiffness", "bending_stiffness"]


def _scatter_matrix(A, idx, blocks):
    """``A[idx_i, idx_j] += blocks`` for element index rows ``idx (E, k)`` (coordinates)."""
    E, k = idx.shape
    rows = idx[:, :, None].expand(E, k, k)
    cols = idx[:, None, :].expand(E, k, k)
    return A.index_put((rows.reshape(-1), cols.reshape(-1)), blocks.reshape(-1), accumulate=True)


def _coords(vertex_idx: torch.Tensor) -> torch.Tensor:
    """``(E, 3k)`` coordinate indices of element vertex indices ``(E, k)``."""
    return (3 * vertex_idx[:, :, None] + torch.arange(3)).reshape(vertex_idx.shape[0], -1)


def internal_forces(x, faces, face_material, dm_inv, face_area, hinges, hinge_material, hinge_data,
              stretching, bending, damping, dt, model_flags=0, geometry_x=None):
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
    if model_flags & 1:
        k = stretching_stiffness_grid(C00, C11, C01, stretching, face_material)
    else:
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
        look = theta if geometry_x is None else _dihedral(geometry_x[hinges])
        kidx = (-look) * kappa if model_flags & 2 else look.abs() * kappa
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


def wind_forces(x, v, faces, face_area, wind_velocity, wind_density, wind_drag, sigma=None,
                relax=0.0):
    """``(n, 3)`` wind forces: per face ``rho a |vn| vn n + drag a (vrel - vn n)``, a third to
    each vertex (``a`` the rest area, ``n`` the current unit normal); with ``relax > 0`` the
    mean over ``relax`` seconds of that force on the face's own mass ``sigma a``."""
    X = x[faces]
    nr = torch.linalg.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
    nrm = nr / nr.norm(dim=1, keepdim=True)
    vrel = wind_velocity - v[faces].mean(1)
    vn = (nrm * vrel).sum(1, keepdim=True)
    a = face_area[:, None]
    pressure = wind_density * a * vn.abs() * vn
    drag = wind_drag * a * (vrel - vn * nrm)
    if relax > 0:
        s = sigma[:, None]
        pressure = pressure / (1 + wind_density / s * vn.abs() * relax)
        z = wind_drag / s * relax
        drag = drag * -torch.expm1(-z) / z if float(wind_drag) > 0 else drag
    fw = pressure * nrm + drag
    per_vertex = (fw / 3)[:, None, :].expand(-1, 3, -1).reshape(-1, 3)
    return torch.zeros_like(x).index_add(0, faces.reshape(-1), per_vertex)


def _stp(u, v, w):
    return (u * torch.linalg.cross(v, w)).sum(-1)


def proximity_geometry(kind, X):
    """ArcSim's normal ``(P, 3)`` (turned so that the distance is positive), weights ``(P, 4)``
    and distance ``(P,)`` of proximity pairs ``X (P, 4, 3)`` (kind 0: vertex-face, 1: edge-edge;
    geometry.cpp, signed_vf_distance / signed_ee_distance)."""
    p, a, b, c = X.unbind(1)
    # vertex-face
    y0, y1, y2 = a - p, b - p, c - p
    nf = torch.linalg.cross(y1 - y0, y2 - y0)
    nf = nf / nf.norm(dim=1, keepdim=True)
    hf = -(y0 * nf).sum(1)
    b0, b1, b2 = _stp(y1, y2, nf), _stp(y2, y0, nf), _stp(y0, y1, nf)
    s = b0 + b1 + b2
    wf = torch.stack([torch.ones_like(s), -b0 / s, -b1 / s, -b2 / s], 1)
    # edge-edge: (p, a) against (b, c)
    ne = torch.linalg.cross(a - p, c - b)
    ne = ne / ne.norm(dim=1, keepdim=True)
    he = -((b - p) * ne).sum(1)
    a0, a1 = _stp(c - a, b - a, ne), _stp(b - p, c - p, ne)
    e0, e1 = _stp(c - a, c - p, ne), _stp(b - p, b - a, ne)
    we = torch.stack([a0 / (a0 + a1), a1 / (a0 + a1), -e0 / (e0 + e1), -e1 / (e0 + e1)], 1)
    vf = (kind == 0)[:, None]
    n = torch.where(vf, nf, ne)
    h = torch.where(vf[:, 0], hf, he)
    w = torch.where(vf, wf, we)
    sign = torch.where(h < 0, -1.0, 1.0).to(h.dtype).detach()
    return n * sign[:, None], w, h * sign


def _proximity(x, v, mass, verts, kind, stiffness, r, mu, dt, cap_scale=1.0):
    """Proximity forces (n, 3), the dt^2 J term (3n, 3n) and the friction's velocity matrix W
    (3n, 3n; A += dt W, b += dt f_fric) of constraints (P, 4) with coefficients mu (P,).
    Obstacle vertices are rows of x and v with infinite mass: the caller keeps the cloth's
    part of the results."""
    n3 = 3 * x.shape[0]
    f = torch.zeros_like(x)
    CJ = torch.zeros((n3, n3), dtype=x.dtype)
    Wf = torch.zeros((n3, n3), dtype=x.dtype)
    if verts.shape[0] == 0:
        return f, CJ, Wf
    nrm, w, d, mollifier = pair_geometry(kind, x[verts])
    stiffness = stiffness * mollifier
    viol = (r - d).clamp(min=0)
    g = -stiffness * viol**2 / (2 * r)
    hh = stiffness * viol / r
    grad = (w[:, :, None] * nrm[:, None, :]).reshape(-1, 12)  # (P, 12)
    idx = _coords(verts)
    f = f.reshape(-1).index_add(0, idx.reshape(-1), (-g[:, None] * grad).reshape(-1))
    f = f.reshape(x.shape)
    outer = grad[:, :, None] * grad[:, None, :]
    CJ = _scatter_matrix(CJ, idx, -(dt * dt) * hh[:, None, None] * outer)
    if bool((mu > 0).any()):
        vrel = (w[:, :, None] * v[verts]).sum(1)
        invm = (w**2 / mass[verts]).sum(1)
        T = torch.eye(3, dtype=x.dtype) - nrm[:, :, None] * nrm[:, None, :]
        tv = (T @ vrel[:, :, None])[..., 0]
        vt = tv.norm(dim=1)
        cap = cap_scale / (dt * invm)
        fbv = torch.where(vt > 0, torch.minimum(mu * (-g) / vt.clamp(min=1e-300), cap), cap)
        fbv = torch.where((viol > 0) & (mu > 0), fbv, torch.zeros_like(fbv))
        ff = -(w[:, :, None] * (fbv[:, None] * tv)[:, None, :]).reshape(-1, 12)
        f = f.reshape(-1).index_add(0, idx.reshape(-1), ff.reshape(-1)).reshape(x.shape)
        blocks = (w[:, :, None, None, None] * w[:, None, :, None, None]
                  * (fbv[:, None, None] * T)[:, None, None])  # (P, 4, 4, 3, 3)
        Wf = _scatter_matrix(Wf, idx, blocks.permute(0, 1, 3, 2, 4).reshape(-1, 12, 12))
    return f, CJ, Wf


def projection(x, mass, verts, kind, pt):
    """ArcSim's project_outside: the displacement (n, 3) of pairs closer than ``pt``."""
    if verts.shape[0] == 0:
        return torch.zeros_like(x)
    nrm, w, d, _ = pair_geometry(kind, x[verts])
    dd = d - pt
    close = dd < 0
    invm = (w**2 / mass[verts]).sum(1)
    dx = -(w / mass[verts] / invm[:, None])[:, :, None] * nrm[:, None, :] * dd[:, None, None]
    dx = dx * close[:, None, None]
    wn = (dx * dx).sum(-1)  # (P, 4)
    n = x.shape[0]
    wsum = torch.zeros(n, dtype=x.dtype).index_add(0, verts.reshape(-1), wn.reshape(-1))
    num = torch.zeros_like(x).index_add(0, verts.reshape(-1), (wn[:, :, None] * dx).reshape(-1, 3))
    avg = num / wsum.clamp(min=1e-300)[:, None]
    return torch.where(wsum[:, None] > 0, avg, torch.zeros_like(x))


# The model flags whose effect on the step's forward the reference models (stretching grid,
# signed bending, no handle velocity, explicit wind, implicit contact), and those that do not
# change it (the degenerate pairs' threshold acts where the pairs are found, the approximate
# backward on the backward only).
MODELLED_FLAGS = 1 | 2 | 4 | 16 | 64
FORWARD_NEUTRAL_FLAGS = 8 | 32
# Inputs of the op that carry no physics: a cache key and the Newton iterations' stop.
NO_PHYSICS = {"topology_key", "newton_tol"}
# The step's contact and time inputs, which the forces alone do not take.
STEP_ONLY = {"dt", "proximity_verts", "proximity_kind", "proximity_stiffness",
             "repulsion_thickness", "repulsion_linear_depth", "projection_thickness",
             "friction", "obstacle_friction", "obstacle_x", "obstacle_v", "friction_cap",
             "newton_iterations"}


def _refuse_unmodelled(where, rest, model_flags, allowed):
    """The reference computes what it models or nothing: an input it does not know, a model
    flag it does not model and Newton iterations past the linearized step raise."""
    unknown = sorted(set(rest) - allowed)
    if unknown:
        raise TypeError(f"{where}: inputs it does not model: {', '.join(unknown)}")
    extra = int(model_flags) & ~(MODELLED_FLAGS | FORWARD_NEUTRAL_FLAGS)
    if extra:
        raise ValueError(f"{where}: model flags it does not model: {extra:#x}")
    if int(rest.get("newton_iterations", 1)) != 1:
        raise ValueError(f"{where}: models the linearized step only (newton_iterations 1), got "
                         f"{rest['newton_iterations']}")


def reference_forces(*, x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                     hinge_data, density, stretching, bending, damping, gravity, wind_velocity,
                     wind_density, wind_drag, external_force, handle_nodes, handle_targets,
                     handle_stiffness, model_flags=0, geometry_x=None, **rest):
    """Total force ``(n, 3)`` per vertex: internal + gravity + wind + external + handles (the
    step's other inputs are accepted and left out; unknown ones raise)."""
    _refuse_unmodelled("reference_forces", rest, model_flags, NO_PHYSICS | STEP_ONLY)
    f, _, _ = _forces(x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                      hinge_data, density, stretching, bending, damping, gravity, wind_velocity,
                      wind_density, wind_drag, external_force, handle_nodes, handle_targets,
                      handle_stiffness, None, model_flags, _geometry(geometry_x, x))
    return f


def _geometry(geometry_x, x):
    return None if geometry_x is None or geometry_x.shape[0] == 0 else geometry_x


def _forces(x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material, hinge_data,
            density, stretching, bending, damping, gravity, wind_velocity, wind_density,
            wind_drag, external_force, handle_nodes, handle_targets, handle_stiffness, dt,
            model_flags=0, geometry_x=None):
    """(total force (n, 3), internal force Jacobian term (None without dt), vertex masses)."""
    n = x.shape[0]
    f_int, CJ = internal_forces(x, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                          hinge_data, stretching, bending, damping, dt, model_flags, geometry_x)
    m = vertex_masses(n, faces, face_material, face_area, density)
    f = f_int + m[:, None] * gravity + external_force
    xw = x if geometry_x is None else geometry_x
    relax = dt if dt is not None and not model_flags & 16 else 0.0
    f = f + wind_forces(xw, v, faces, face_area, wind_velocity, wind_density, wind_drag,
                        density[face_material], relax)
    if handle_nodes.numel():
        f = f.index_add(0, handle_nodes, -handle_stiffness * (x[handle_nodes] - handle_targets))
    return f, CJ, m


def reference_step(*, x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                   hinge_data, density, stretching, bending, damping, gravity, wind_velocity,
                   wind_density, wind_drag, external_force, handle_nodes, handle_targets,
                   handle_stiffness, dt, geometry_x=None, model_flags=0, proximity_verts=None,
                   proximity_kind=None, proximity_stiffness=None, repulsion_thickness=1e-3,
                   projection_thickness=0.0, friction=0.0, obstacle_friction=0.0,
                   obstacle_x=None, obstacle_v=None, friction_cap=1.0,
                   repulsion_linear_depth=0.0, **rest):
    """One step, same arguments as :func:`diffcloth.ops.implicit_step`; returns ``(x', v')``.
    Proximity indices from n on are obstacle vertices (rows of ``obstacle_x``, ``obstacle_v``),
    fixed and without mass in the solve. Inputs, model flags or Newton iterations it does not
    model raise."""
    _refuse_unmodelled("reference_step", rest, model_flags, NO_PHYSICS | {"newton_iterations"})
    n = x.shape[0]
    geometry_x = _geometry(geometry_x, x)
    f, CJ, m = _forces(x, v, faces, face_material, dm_inv, face_area, hinges, hinge_material,
                       hinge_data, density, stretching, bending, damping, gravity, wind_velocity,
                       wind_density, wind_drag, external_force, handle_nodes, handle_targets,
                       handle_stiffness, dt, model_flags, geometry_x)
    A_extra = torch.zeros_like(CJ)
    if handle_nodes.numel():
        hd = torch.zeros(n, dtype=x.dtype).index_add(
            0, handle_nodes, (dt * dt * handle_stiffness).expand(handle_nodes.shape[0]))
        if model_flags & 4:  # no dt^2 J v for the handles: A only
            A_extra = torch.diag(hd.repeat_interleave(3))
        else:
            CJ = CJ - torch.diag(hd.repeat_interleave(3))
    Wf = torch.zeros_like(CJ)
    contact = proximity_verts is not None and proximity_verts.shape[0]
    implicit = contact and model_flags & 64  # ModelFlag.CONTACT_IMPLICIT
    if contact:
        if obstacle_x is None:
            obstacle_x = obstacle_v = torch.zeros((0, 3), dtype=x.dtype)
        xa, va = torch.cat([x, obstacle_x]), torch.cat([v, obstacle_v])
        ma = torch.cat([m, torch.full((obstacle_x.shape[0],), torch.inf, dtype=x.dtype)])
        with_obstacle = (proximity_verts >= n).any(1)
        mu = torch.where(with_obstacle, torch.as_tensor(obstacle_friction, dtype=x.dtype),
                         torch.as_tensor(friction, dtype=x.dtype))
    if contact and not implicit:
        fp, CJp, Wf = _proximity(xa, va, ma, proximity_verts, proximity_kind, proximity_stiffness,
                                 repulsion_thickness, mu, dt, friction_cap)
        f, CJ, Wf = f + fp[:n], CJ + CJp[:3 * n, :3 * n], Wf[:3 * n, :3 * n]
    A = torch.diag(m.repeat_interleave(3)) - CJ + dt * Wf + A_extra
    b = dt * f.reshape(-1) + CJ @ v.reshape(-1)
    if implicit:
        dv = implicit_contact(A, b, x, v, xa, va, ma, proximity_verts, proximity_kind,
                              proximity_stiffness, repulsion_thickness,
                              float(repulsion_linear_depth), mu, dt,
                              friction_cap)
    else:
        dv = torch.linalg.solve(A, b).reshape(n, 3)
    v_new = v + dv
    x_start = x
    if contact:
        x_start = x + projection(xa, ma, proximity_verts, proximity_kind,
                                 projection_thickness)[:n]
    return x_start + dt * v_new, v_new
