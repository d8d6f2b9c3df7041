"""A dense, pure-PyTorch reference of the continuous proximity pairs and of the implicit contact
(csrc/core/proximity.h, csrc/core/contact.h), used by tests/reference_step.py.

* ``pair_geometry``: normal, weights, distance and mollifier of proximity pairs of every kind:
  ArcSim's vertex-face and edge-edge (kinds 0 and 1, reference_step.proximity_geometry), the
  point-triangle distance to the closest point of the triangle (kind 2) and the
  segment-segment distance between the closest points of the segments, with IPC's mollifier
  ``(c / e)(2 - c / e)`` for ``c = |e_a x e_b|^2 < e = 1e-3 |e_a|^2 |e_b|^2`` (kind 3). Both
  written region by region (Ericson, Real-Time Collision Detection, 5.1.5 and 5.1.9) with
  ``torch.where``, independently of the C++ code.
* ``implicit_contact``: the end-of-step potential ``1/2 dv^T A dv - b^T dv + sum E(r - d_end)
  + dt sum mu f_n f0(|u_t|)`` minimized by dense Newton iterations with a backtracking line
  search, and differentiated by one Newton step taken with autograd at the (detached)
  solution: ``dv* - H^-1 G(dv*)``, whose derivative is the implicit function theorem's.
"""

from __future__ import annotations

import torch


def _dot(a, b):
    return (a * b).sum(-1)


def _safe_div(num, den, use):
    """``num / den`` where ``use``, 0 elsewhere, with no NaN in either branch's gradient."""
    num = torch.where(use, num, torch.zeros_like(num))
    return num / torch.where(use, den, torch.ones_like(den))


def point_triangle_geometry(X):
    """``X (P, 4, 3)``: the point, then the triangle. Returns ``(n, w, d, ok)``."""
    p, a, b, c = X.unbind(1)
    ab, ac, ap = b - a, c - a, p - a
    bp, cp = p - b, p - c
    d1, d2, d3, d4 = _dot(ab, ap), _dot(ac, ap), _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    taken = torch.zeros_like(d1, dtype=torch.bool)
    regions = []
    for cond in ((d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3),
                 (vc <= 0) & (d1 >= 0) & (d3 <= 0), (d6 >= 0) & (d5 <= d6),
                 (vb <= 0) & (d2 >= 0) & (d6 <= 0),
                 (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)):
        regions.append(cond & ~taken)
        taken = taken | cond
    r_a, r_b, r_ab, r_c, r_ac, r_bc = regions
    interior = ~taken
    one, zero = torch.ones_like(d1), torch.zeros_like(d1)
    s_ab = _safe_div(d1, d1 - d3, r_ab)
    s_ac = _safe_div(d2, d2 - d6, r_ac)
    s_bc = _safe_div(d4 - d3, (d4 - d3) + (d5 - d6), r_bc)
    den = va + vb + vc
    i1, i2 = _safe_div(vb, den, interior), _safe_div(vc, den, interior)
    b0 = torch.where(r_a, one, torch.where(r_ab, 1 - s_ab, torch.where(r_ac, 1 - s_ac, zero)))
    b1 = torch.where(r_b, one, torch.where(r_ab, s_ab, torch.where(r_bc, 1 - s_bc, zero)))
    b2 = torch.where(r_c, one, torch.where(r_ac, s_ac, torch.where(r_bc, s_bc, zero)))
    b1 = torch.where(interior, i1, b1)
    b2 = torch.where(interior, i2, b2)
    b0 = torch.where(interior, 1 - i1 - i2, b0)
    q = a * b0[:, None] + b * b1[:, None] + c * b2[:, None]
    nf = torch.linalg.cross(ab, ac)
    nu = nf / nf.norm(dim=1, keepdim=True)
    h = _dot(ap, nu)
    n_in = nu * torch.where(h < 0, -1.0, 1.0).to(h.dtype)[:, None]
    diff = p - q
    dist = diff.norm(dim=1)
    n_out = diff / torch.where(interior, torch.ones_like(dist), dist)[:, None]
    n = torch.where(interior[:, None], n_in, n_out)
    d = torch.where(interior, h.abs(), dist)
    w = torch.stack([one, -b0, -b1, -b2], 1)
    scale2 = _dot(ab, ab) + _dot(ac, ac)
    ok = (_dot(nf, nf) > 1e-12 * scale2**2) & (d * d > 1e-24 * scale2)
    return n, w, d, ok


def segment_segment_geometry(X):
    """``X (P, 4, 3)``: the two segments. Returns ``(n, w, d, m, ok)``."""
    p0, p1, q0, q1 = X.unbind(1)
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = _dot(d1, d1), _dot(d2, d2), _dot(d2, r)
    c, b = _dot(d1, r), _dot(d1, d2)
    cr = torch.linalg.cross(d1, d2)
    c2 = _dot(cr, cr)
    eps = 1e-3 * a * e
    q = c2 / eps
    m = torch.where(c2 < eps, q * (2 - q), torch.ones_like(q))
    denom = a * e - b * b
    s = _safe_div(b * f - c * e, denom, denom > 0).clamp(0, 1)
    t = (b * s + f) / e
    low, high = t < 0, t > 1
    s = torch.where(low, (-c / a).clamp(0, 1), torch.where(high, ((b - c) / a).clamp(0, 1), s))
    t = t.clamp(0, 1)
    diff = (p0 + d1 * s[:, None]) - (q0 + d2 * t[:, None])
    d = diff.norm(dim=1)
    n = diff / d[:, None]
    w = torch.stack([1 - s, s, t - 1, -t], 1)
    scale2 = a + e
    ok = (a > 1e-24 * scale2) & (e > 1e-24 * scale2) & (m > 0) & (d * d > 1e-24 * scale2)
    return n, w, d, m, ok


def pair_geometry(kind, X):
    """``(n (P, 3), w (P, 4), d (P,), m (P,))`` of pairs of any kind (0-3)."""
    from reference_step import proximity_geometry

    n0, w0, d0 = proximity_geometry(kind, X)
    n2, w2, d2, _ = point_triangle_geometry(X)
    n3, w3, d3, m3, _ = segment_segment_geometry(X)
    k = kind[:, None]
    n = torch.where(k == 2, n2, torch.where(k == 3, n3, n0))
    w = torch.where(k == 2, w2, torch.where(k == 3, w3, w0))
    d = torch.where(kind == 2, d2, torch.where(kind == 3, d3, d0))
    m = torch.where(kind == 3, m3, torch.ones_like(d))
    return n, w, d, m


def penalty(u, k, r, h):
    """The implicit contact's penalty energy of depth ``u``: ArcSim's ``k u^3 / (6 r)`` up to
    ``h``, its C2 continuation with the stiffness ``k h / r`` beyond (``h = 0``: the cubic)."""
    u = u.clamp(min=0)
    cubic = k * u**3 / (6 * r)
    if h <= 0:
        return cubic
    e = (u - h).clamp(min=0)
    linear = k * (h**3 / 6 + h**2 / 2 * e) / r + k * e**2 * h / (2 * r)
    return torch.where(u <= h, cubic, linear)


def _f0(s, eps):
    """IPC's smoothed friction potential per unit mu f_n (its slope f1 = 2s/e - s^2/e^2)."""
    return torch.where(s >= eps, s - eps / 3, s * s / eps - s**3 / (3 * eps * eps))


def _potential(dv, A, b, pairs, dt):
    """The step's end-of-step potential at ``dv (3n,)``."""
    e = 0.5 * dv @ (A @ dv) - b @ dv
    if pairs is None:
        return e
    n = dv.shape[0] // 3
    D = torch.cat([dv.reshape(n, 3), torch.zeros(pairs["num_obstacle"], 3, dtype=dv.dtype)])
    Dp = D[pairs["verts"]]  # (P, 4, 3): obstacle nodes do not move with dv
    d_end = pairs["d_start"] + dt * (pairs["w"][:, :, None] * Dp).sum(1).mul(pairs["n"]).sum(1)
    e = e + penalty(pairs["r"] - d_end, pairs["k"], pairs["r"], pairs["h"]).sum()
    u = pairs["u_start"] + (pairs["w"][:, :, None] * Dp).sum(1)
    ut = u - pairs["n"] * _dot(pairs["n"], u)[:, None]
    s = (_dot(ut, ut) + 1e-300).sqrt()
    fr = pairs["mu_fn"] > 0
    eps = torch.where(fr, pairs["eps"], torch.ones_like(pairs["eps"]))
    return e + dt * torch.where(fr, pairs["mu_fn"] * _f0(s, eps), torch.zeros_like(s)).sum()


def implicit_contact(A, b, x, v, xa, va, ma, verts, kind, stiffness, r, h, mu, dt, cap):
    """``dv (n, 3)`` of the implicit contact (csrc/core/contact.h). ``A (3n, 3n)``, ``b (3n,)``:
    the step without the proximity terms; ``xa, va, ma``: positions, velocities and masses of
    cloth and obstacle nodes (obstacles with infinite mass); ``mu (P,)`` per pair."""
    n = x.shape[0]
    nrm, w, d0, m = pair_geometry(kind, xa[verts])
    k = stiffness * m
    X, V = xa[verts], va[verts]
    d_start = _dot(nrm, (w[:, :, None] * (X + dt * V)).sum(1))
    u_start = (w[:, :, None] * V).sum(1)
    viol0 = (r - d0).clamp(min=0)
    fn = k * viol0**2 / (2 * r)
    if h > 0:
        fn = torch.where(viol0 <= h, fn, k * (h**2 / (2 * r) + (viol0 - h) * h / r))
    invm = (w**2 / ma[verts]).sum(1)
    mu_fn = mu * fn
    eps = 2 * mu_fn / (cap / (dt * invm))
    pairs = dict(verts=verts, n=nrm, w=w, k=k, r=r, h=h, d_start=d_start, u_start=u_start,
                 mu_fn=torch.where(eps > 0, mu_fn, torch.zeros_like(mu_fn)), eps=eps,
                 num_obstacle=xa.shape[0] - n)

    def phi(z, prm):
        return _potential(z, A, b, prm, dt)

    detached = {k_: (t.detach() if torch.is_tensor(t) else t) for k_, t in pairs.items()}
    Ad, bd = A.detach(), b.detach()
    z = -v.detach().reshape(-1).clone()
    for _ in range(100):
        g = torch.func.grad(lambda q: _potential(q, Ad, bd, detached, dt))(z)
        H = torch.func.hessian(lambda q: _potential(q, Ad, bd, detached, dt))(z)
        step = -torch.linalg.solve(H, g)
        f0, alpha = float(phi(z, detached)), 1.0
        slope = float(g @ step)
        while alpha > 1e-12 and (float(_potential(z + alpha * step, Ad, bd, detached, dt))
                                 > f0 + 1e-4 * alpha * slope + 1e-13 * abs(f0)):
            alpha *= 0.5
        z = z + alpha * step
        if float(g.norm()) <= 1e-13 * float(bd.norm()):
            break
    # one Newton step with autograd at the solution: the implicit function theorem's gradient
    H = torch.func.hessian(lambda q: _potential(q, Ad, bd, detached, dt))(z)
    z = z.detach().requires_grad_(True)
    g = torch.autograd.grad(phi(z, pairs), z, create_graph=True)[0]
    return (z.detach() - torch.linalg.solve(H, g)).reshape(n, 3)
