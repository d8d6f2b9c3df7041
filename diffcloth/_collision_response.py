"""The collision response rebuilt differentiably (:func:`differentiable_response`): the
impact geometry of the ``collide`` op's impacts and the impact-zone projection again, on the
autograd tape, for :func:`diffcloth.collision.resolve`."""

from __future__ import annotations

import torch

from . import _collision_ops as cops
from ._collision_ccd import EDGE_EDGE, VERTEX_FACE, impact_geometry, time_of_impact
from ._collision_ops import CollideResult


def differentiable_response(out: CollideResult, x_start, x_end, mass, obs_start, obs_end,
                             thickness, use_qr, chain: bool = True):
    """The response of ``out`` again, differentiable: the impact geometry from the positions at
    the times of impact, then the impact-zone projection of x_end (started from the active set
    found by ``collide``), with the rigid fallback's vertices at x_start.

    An impact found in a later detection round met the motion from x_start to the previous
    round's solution. With ``chain``, that solution is rebuilt as the projection of x_end on the
    impacts of the rounds before (the rounds' own QPs), so the gradient follows it too; where
    the rebuild does not reproduce the detection's positions (to 1e-9 m), or where a rigid
    fallback froze vertices, those ends are taken as constants (``chain=False``)."""
    n = x_start.shape[0]
    sel = out.in_qp.nonzero().squeeze(1)
    keep = out.frozen[:, None]
    if sel.numel() == 0:
        return torch.where(keep, x_start, x_end)
    verts, kind, t = out.verts[sel], out.kind[sel], out.t[sel]
    normal, bary, flags = out.normal[sel], out.bary[sel], out.flags[sel]
    rounds = out.iteration[sel]
    all_start = torch.cat([x_start, obs_start])
    is_obs = verts >= n
    cloth_verts = torch.where(is_obs, torch.full_like(verts, -1), verts)
    obs_end_pts = torch.cat([x_end, obs_end])[verts]  # obstacle rows: their fixed end positions
    found_ends = out.impact_x_end[sel]  # each impact's motion end as the detection saw it

    def geometry(idx, end):
        """Normals, weights and offsets of the impacts ``idx``; their cloth vertices' motion
        ends at ``end`` (n, 3), or, with None, at the detection's ends (constants)."""
        Ps = all_start[verts[idx]]
        Pe = torch.cat([x_end if end is None else end, obs_end])[verts[idx]]
        if end is None:
            later = (rounds[idx] != 0)[:, None, None] & (verts[idx] < n)[:, :, None]
            Pe = torch.where(later, found_ends[idx], Pe)
        normals = torch.zeros(idx.numel(), 3, dtype=torch.float64)
        wts = torch.zeros(idx.numel(), 4, dtype=torch.float64)
        for k in (VERTEX_FACE, EDGE_EDGE):
            sub = (kind[idx] == k).nonzero().squeeze(1)
            if sub.numel() == 0:
                continue
            j = idx[sub]
            t_k = time_of_impact(Ps[sub], Pe[sub], t[j])
            n_k, w_k, _ = impact_geometry(k, Ps[sub], Pe[sub], t_k, normal[j], bary[j],
                                          flags[j])
            normals = normals.index_put((sub,), n_k)
            wts = wts.index_put((sub,), w_k)
        h = ((wts * is_obs[idx]) * (obs_end_pts[idx] * normals[:, None, :]).sum(-1)).sum(-1)
        return normals, wts, h - thickness

    last = int(rounds.max())
    if not (chain and last > 0 and not bool(out.frozen.any())):
        normals, wts, h = geometry(torch.arange(sel.numel()), None)
    else:
        parts, end = [], x_end
        for r in range(last + 1):
            idx = (rounds == r).nonzero().squeeze(1)
            parts.append((idx, *geometry(idx, end)))
            if r == last:
                break
            done = torch.cat([p[0] for p in parts])
            nrm, w, hh = (torch.cat([p[i] for p in parts]) for i in (1, 2, 3))
            # started from the final active set's members among them (a start, not a result)
            end = cops._ops.impact_projection(x_end, mass, cloth_verts[done], nrm, w, hh,
                                              out.lam[sel][done] > 0, use_qr)[0]
            nxt = (rounds == r + 1).nonzero().squeeze(1)
            rows = verts[nxt] < n
            gap = (end.detach()[verts[nxt][rows]] - found_ends[nxt][rows]).abs()
            if gap.numel() and gap.max() > 1e-9:
                return differentiable_response(out, x_start, x_end, mass, obs_start, obs_end,
                                               thickness, use_qr, chain=False)
        order = torch.cat([p[0] for p in parts])
        inv = torch.empty_like(order)
        inv[order] = torch.arange(order.numel())
        normals, wts, h = (torch.cat([p[i] for p in parts])[inv] for i in (1, 2, 3))
    active = out.lam[sel] > 0  # the QPs were solved in collide: start from that active set
    z_qp = cops._ops.impact_projection(x_end, mass, cloth_verts, normals, wts, h,
                                       active, use_qr)[0]
    return torch.where(keep, x_start, z_qp)
