"""Continuous collision detection of moving pairs, and the impact geometry at the time of impact,
differentiable in the positions. Public through :mod:`diffcloth.collision`."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import _collision_ops as cops

VERTEX_FACE, EDGE_EDGE = 0, 1
_GENERIC_NORMAL, _INTERIOR_CONTACT = 1, 2


@dataclass
class CCDResult:
    """Impacts of a batch of B moving pairs (see :func:`vertex_face_ccd`)."""

    hit: torch.Tensor  # (B,) bool
    t: torch.Tensor  # (B,) time of impact in [0, 1], inf on a miss; differentiable
    normal: torch.Tensor  # (B, 3) unit, start side positive; differentiable
    weights: torch.Tensor  # (B, 4) constraint weights; differentiable
    bary: torch.Tensor  # (B, 2) VF: barycentrics of b, c; EE: edge parameters (a, b)


def _cross(a, b):
    return torch.linalg.cross(a, b, dim=-1)


def _dot(a, b):
    return (a * b).sum(-1)


def impact_geometry(kind, x_start, x_end, t, normal, bary, flags):
    """Normal, weights and barycentrics at the time of impact, differentiable in the positions.

    ``t`` (B,) must come from :func:`time_of_impact` (or be constant); ``normal``, ``bary``,
    ``flags`` are the detection results. Where the detection clamped the contact point to the
    boundary (a vertex beside a face, edges meeting near an end), the point is recomputed on
    that edge or end from the positions (:func:`_clamped_contact`); where it fell back from the
    face normal (near-zero area, parallel edges), its normal and coordinates are used as
    constants (they are undefined there).
    """
    P = x_start + t[:, None, None] * (x_end - x_start)
    generic = (flags & _GENERIC_NORMAL) != 0
    interior = (flags & _INTERIOR_CONTACT) != 0
    if kind == VERTEX_FACE:
        p, a, b, c = P.unbind(1)
        e1, e2, ap = b - a, c - a, p - a
        n_raw = _cross(e1, e2)
        n2 = _dot(n_raw, n_raw).clamp_min(1e-300)
        v = _dot(_cross(ap, e2), n_raw) / n2
        w = _dot(_cross(e1, ap), n_raw) / n2
        bary_t = torch.stack([v, w], -1)
    else:
        p0, p1, q0, q1 = P.unbind(1)
        e1, e2, r = p1 - p0, q1 - q0, p0 - q0
        n_raw = _cross(e1, e2)
        a11, a12, a22 = _dot(e1, e1), _dot(e1, e2), _dot(e2, e2)
        det = (a11 * a22 - a12 * a12).clamp_min(1e-300)
        b1, b2 = -_dot(e1, r), _dot(e2, r)
        s = (a22 * b1 + a12 * b2) / det
        q = (a12 * b1 + a11 * b2) / det
        bary_t = torch.stack([s, q], -1)
    sign = torch.sign(_dot(n_raw, normal)).detach()
    n_t = n_raw * (sign / _dot(n_raw, n_raw).clamp_min(1e-300).sqrt())[:, None]
    normal = torch.where(generic[:, None], n_t, normal)
    clamped = _clamped_contact(kind, P, bary)
    bary = torch.where((interior & generic)[:, None], bary_t,
                       torch.where((generic & ~interior)[:, None], clamped, bary))
    one = torch.ones_like(bary[:, 0])
    if kind == VERTEX_FACE:
        v, w = bary.unbind(1)
        weights = torch.stack([one, -(1 - v - w), -v, -w], -1)
    else:
        s, q = bary.unbind(1)
        weights = torch.stack([1 - s, s, -(1 - q), -q], -1)
    return normal, weights, bary


def _clamp01(x):
    return x.clamp(0.0, 1.0)


def _clamped_contact(kind, P, bary):
    """The contact point on a primitive's boundary as the detection finds it (ccd.cpp,
    ``point_triangle_closest`` and ``segment_segment_closest``), differentiable in the
    positions ``P`` (B, 4, 3): the branch is read from the detection's values ``bary`` (which
    edge of the face, which parameter is clamped), the coordinate along it recomputed. Only
    its values matter where the contact is clamped; elsewhere the result is unused."""
    if kind == VERTEX_FACE:
        p, a, b, c = P.unbind(1)
        v0, w0 = bary.unbind(1)

        def along(x0, x1):  # the clamped parameter of p's projection on x0 -> x1
            d = x1 - x0
            return _clamp01(_dot(p - x0, d) / _dot(d, d).clamp_min(1e-300))

        s_ab, s_bc, s_ca = along(a, b), along(b, c), along(c, a)
        on_ab = (w0 == 0)[:, None]  # uvw = (1 - s, s, 0)
        on_ca = (v0 == 0)[:, None]  # uvw = (s, 0, 1 - s)
        zero = torch.zeros_like(s_ab)
        return torch.where(on_ab, torch.stack([s_ab, zero], -1),
                           torch.where(on_ca, torch.stack([zero, 1 - s_ca], -1),
                                       torch.stack([1 - s_bc, s_bc], -1)))
    p0, p1, q0, q1 = P.unbind(1)
    e1, e2, r = p1 - p0, q1 - q0, p0 - q0
    a11, a12, a22 = _dot(e1, e1), _dot(e1, e2), _dot(e2, e2)
    s0, q0_ = bary.unbind(1)
    r_clamped = (q0_ == 0) | (q0_ == 1)
    # the second edge's end that is closest: the first edge's parameter from its projection
    s_r = _clamp01((q0_ * a12 - _dot(e1, r)) / a11.clamp_min(1e-300))
    # the first edge's parameter clamped (or the edges parallel): the second's is free
    q_s = (s0 * a12 + _dot(e2, r)) / a22.clamp_min(1e-300)
    return torch.where(r_clamped[:, None], torch.stack([s_r, q0_], -1),
                       torch.stack([s0, q_s], -1))


def time_of_impact(x_start, x_end, t):
    """``t`` (B,) unchanged, with the gradient of the time of impact of the pairs
    ``x_start -> x_end`` (B, 4, 3) (implicit differentiation of the coplanarity cubic)."""
    return cops._ops.time_of_impact(x_start, x_end, t)


def _ccd(kind, x_start, x_end, thickness):
    cops.check_tensor(x_start, "x_start", 3)
    cops.check_tensor(x_end, "x_end", 3)
    out = cops.ccd(x_start.detach(), x_end.detach(), kind, float(thickness))
    if not (x_start.requires_grad or x_end.requires_grad) or not bool(out.hit.any()):
        return CCDResult(out.hit, out.t, out.normal, out.weights, out.bary)
    idx = out.hit.nonzero().squeeze(1)
    xs, xe = x_start[idx], x_end[idx]
    t_hit = time_of_impact(xs, xe, out.t[idx])
    n_hit, w_hit, b_hit = impact_geometry(
        kind, xs, xe, t_hit, out.normal[idx], out.bary[idx], out.flags[idx]
    )
    return CCDResult(
        out.hit,
        out.t.index_put((idx,), t_hit),
        out.normal.index_put((idx,), n_hit),
        out.weights.index_put((idx,), w_hit),
        out.bary.index_put((idx,), b_hit),
    )


def vertex_face_ccd(x_start, x_end, thickness=0.0) -> CCDResult:
    """Continuous vertex-face collision detection for B pairs.

    Args:
        x_start, x_end: (B, 4, 3) float64 positions (m) at t = 0 and t = 1 of (p, a, b, c),
            vertex p against triangle abc, moving on straight lines.
        thickness: pairs within this distance (m) at a coplanarity time count as impacts.

    Returns:
        CCDResult; t, normal and weights carry gradients to x_start and x_end (t by implicit
        differentiation of the coplanarity cubic). Weights are (1, -u, -v, -w).
    """
    return _ccd(VERTEX_FACE, x_start, x_end, thickness)


def edge_edge_ccd(x_start, x_end, thickness=0.0) -> CCDResult:
    """Continuous edge-edge collision detection for B pairs ``(p0, p1, q0, q1)``.

    Same conventions as :func:`vertex_face_ccd`; weights are (1 - a, a, -(1 - b), -b) with a,
    b the parameters of the closest points on p0p1 and q0q1.
    """
    return _ccd(EDGE_EDGE, x_start, x_end, thickness)
