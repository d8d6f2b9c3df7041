"""Collision handling: projection QP layer, continuous collision detection, impact zones.

All tensors are float64 on the CPU; positions are ``(n, 3)`` in metres, indices int64.
The QP backward runs in C++ (``backward="qr"``: SPQR on the active constraints, the paper's
method; ``backward="kkt"``: the dense full-KKT baseline).
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass

import torch

from . import _C  # noqa: F401  (registers torch.ops.diffcloth)

_ops = torch.ops.diffcloth
_BACKWARDS = ("qr", "kkt")
# Collision rules and the bits of the collide op's `arcsim_rules` (1: independent impacts per
# round, 2: ArcSim's narrow phase).
_RULES = {"thickness": 0, "arcsim": 3}

# ---------------------------------------------------------------------------------------------
# Projection layer
# ---------------------------------------------------------------------------------------------


@torch.library.register_fake("diffcloth::project")
def _project_fake(x, mass, G, h):
    return torch.empty_like(x), h.new_empty(h.shape)


def _project_backward_fake(grad_z, mass, G, h, z, lam):
    return torch.empty_like(z), torch.empty_like(G), torch.empty_like(h)


torch.library.register_fake("diffcloth::project_backward_qr")(_project_backward_fake)
torch.library.register_fake("diffcloth::project_backward_kkt")(_project_backward_fake)


def _make_project_setup(kind: str):
    def setup_context(ctx, inputs, output):
        x, mass, G, h = inputs
        z, lam = output
        ctx.save_for_backward(mass, G, h, z, lam)

    def backward(ctx, grad_z, grad_lam):
        mass, G, h, z, lam = ctx.saved_tensors
        if grad_z is None:
            grad_z = torch.zeros_like(z)
        op = _ops.project_backward_qr if kind == "qr" else _ops.project_backward_kkt
        gx, gG, gh = op(grad_z.contiguous(), mass, G, h, z, lam)
        # mass is treated as a constant: no gradient flows to it.
        return gx, None, gG, gh

    return setup_context, backward


_project_setup, _project_backward = _make_project_setup("qr")
torch.library.register_autograd(
    "diffcloth::project", _project_backward, setup_context=_project_setup
)


class _KKTProject(torch.autograd.Function):
    """The same projection with the dense KKT backward (the baseline of the ablation)."""

    @staticmethod
    def forward(ctx, x, mass, G, h):
        z, lam = _ops.project(x, mass, G, h)
        ctx.save_for_backward(mass, G, h, z, lam)
        return z

    @staticmethod
    def backward(ctx, grad_z):
        mass, G, h, z, lam = ctx.saved_tensors
        gx, gG, gh = _ops.project_backward_kkt(grad_z.contiguous(), mass, G, h, z, lam)
        return gx, None, gG, gh


def _check_tensor(t, name, dim=None):
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.dtype != torch.float64:
        raise TypeError(f"{name}: expected dtype torch.float64, got {t.dtype}")
    if dim is not None and t.dim() != dim:
        raise ValueError(f"{name}: expected {dim} dimensions, got shape {tuple(t.shape)}")


def project(x, mass, G, h, backward: str = "qr"):
    """Project ``x`` onto ``{z : G z + h >= 0}`` in the mass metric.

    Solves ``min_z 1/2 (z - x)^T W (z - x)  s.t.  G z + h >= 0`` with ``W = diag(mass)``
    exactly (active set), and differentiates the solution.

    Args:
        x: positions of any shape, N = x.numel() (e.g. (n, 3) in m), float64.
        mass: (N,) positive diagonal of W (kg; repeat vertex masses over xyz). Treated as a
            constant: no gradient flows to it.
        G: (m, N) constraint matrix, float64.
        h: (m,) constraint offsets, float64.
        backward: ``"qr"`` (QR of W^-1/2 G_A^T with SPQR) or ``"kkt"`` (dense KKT baseline).

    Returns:
        z shaped like x. Gradients flow to x, G and h.

    Raises:
        TypeError / ValueError for wrong dtypes, shapes, NaN, non-positive mass or an
        infeasible constraint set.
    """
    if backward not in _BACKWARDS:
        raise ValueError(f"backward: expected one of {_BACKWARDS}, got {backward!r}")
    _check_tensor(x, "x")
    _check_tensor(mass, "mass", 1)
    _check_tensor(G, "G", 2)
    _check_tensor(h, "h", 1)
    if backward == "kkt":
        return _KKTProject.apply(x, mass, G, h)
    return _ops.project(x, mass, G, h)[0]


# ---------------------------------------------------------------------------------------------
# Continuous collision detection
# ---------------------------------------------------------------------------------------------

VERTEX_FACE, EDGE_EDGE = 0, 1
_GENERIC_NORMAL, _INTERIOR_CONTACT = 1, 2


@torch.library.register_fake("diffcloth::ccd")
def _ccd_fake(x_start, x_end, kind, thickness):
    B = x_start.shape[0]
    f = x_start.new_empty
    return (
        torch.empty(B, dtype=torch.bool),
        f(B),
        f(B, 3),
        f(B, 4),
        f(B, 2),
        torch.empty(B, dtype=torch.int64),
    )


@torch.library.register_fake("diffcloth::time_of_impact")
def _toi_fake(x_start, x_end, t):
    return torch.empty_like(t)


@torch.library.register_fake("diffcloth::time_of_impact_backward")
def _toi_backward_fake(grad_t, x_start, x_end, t):
    return torch.empty_like(x_start), torch.empty_like(x_end)


def _toi_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _toi_backward(ctx, grad_t):
    x_start, x_end, t = ctx.saved_tensors
    gs, ge = _ops.time_of_impact_backward(grad_t.contiguous(), x_start, x_end, t)
    return gs, ge, None


torch.library.register_autograd(
    "diffcloth::time_of_impact", _toi_backward, setup_context=_toi_setup
)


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
    boundary, or fell back from the face normal (near-zero area, parallel edges), those values
    are used as constants (they are piecewise constant or undefined there).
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
    bary = torch.where((interior & generic)[:, None], bary_t, bary)
    one = torch.ones_like(bary[:, 0])
    if kind == VERTEX_FACE:
        v, w = bary.unbind(1)
        weights = torch.stack([one, -(1 - v - w), -v, -w], -1)
    else:
        s, q = bary.unbind(1)
        weights = torch.stack([1 - s, s, -(1 - q), -q], -1)
    return normal, weights, bary


def _ccd(kind, x_start, x_end, thickness):
    _check_tensor(x_start, "x_start", 3)
    _check_tensor(x_end, "x_end", 3)
    hit, t, normal, weights, bary, flags = _ops.ccd(
        x_start.detach(), x_end.detach(), kind, float(thickness)
    )
    if not (x_start.requires_grad or x_end.requires_grad) or not bool(hit.any()):
        return CCDResult(hit, t, normal, weights, bary)
    idx = hit.nonzero().squeeze(1)
    xs, xe = x_start[idx], x_end[idx]
    t_hit = _ops.time_of_impact(xs, xe, t[idx])
    n_hit, w_hit, b_hit = impact_geometry(kind, xs, xe, t_hit, normal[idx], bary[idx], flags[idx])
    return CCDResult(
        hit,
        t.index_put((idx,), t_hit),
        normal.index_put((idx,), n_hit),
        weights.index_put((idx,), w_hit),
        bary.index_put((idx,), b_hit),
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


# ---------------------------------------------------------------------------------------------
# Detection and response for one cloth step
# ---------------------------------------------------------------------------------------------


@dataclass
class CollisionStatus:
    """Outcome of :func:`resolve`, returned as data (nothing is printed)."""

    iterations: int  # detection-and-solve rounds
    impacts: int  # impacts found in all rounds
    zones: int  # impact zones at the end
    converged: bool  # the QPs resolved every impact
    fallback: bool  # some zones fell back to rigid zones kept at their start positions
    fallback_zones: int
    detection_seconds: float = 0.0  # broad and narrow phase, all rounds (wall time)
    response_seconds: float = 0.0  # impact zones, QPs and the rigid fallback (wall time)


@torch.library.register_fake("diffcloth::impact_projection")
def _impact_projection_fake(x, mass, verts, normal, weights, h, active=None):
    return torch.empty_like(x), h.new_empty(h.shape)


@torch.library.register_fake("diffcloth::impact_projection_backward")
def _impact_projection_backward_fake(grad_z, mass, verts, normal, weights, h, z, lam, use_qr):
    return (
        torch.empty_like(z),
        torch.empty_like(normal),
        torch.empty_like(weights),
        torch.empty_like(h),
    )


def _ip_setup(ctx, inputs, output):
    x, mass, verts, normal, weights, h = inputs[:6]
    ctx.save_for_backward(mass, verts, normal, weights, h, *output)


def _ip_backward(ctx, grad_z, grad_lam):
    mass, verts, normal, weights, h, z, lam = ctx.saved_tensors
    if grad_z is None:
        grad_z = torch.zeros_like(z)
    gx, gn, gw, gh = _ops.impact_projection_backward(
        grad_z.contiguous(), mass, verts, normal, weights, h, z, lam, True
    )
    return gx, None, None, gn, gw, gh, None


torch.library.register_autograd(
    "diffcloth::impact_projection", _ip_backward, setup_context=_ip_setup
)


class _KKTImpactProjection(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, mass, verts, normal, weights, h, active):
        z, lam = _ops.impact_projection(x, mass, verts, normal, weights, h, active)
        ctx.save_for_backward(mass, verts, normal, weights, h, z, lam)
        return z

    @staticmethod
    def backward(ctx, grad_z):
        mass, verts, normal, weights, h, z, lam = ctx.saved_tensors
        gx, gn, gw, gh = _ops.impact_projection_backward(
            grad_z.contiguous(), mass, verts, normal, weights, h, z, lam, False
        )
        return gx, None, None, gn, gw, gh, None


def mesh_edges(faces):
    """Unique undirected edges (E, 2) int64 of a triangle list (F, 3)."""
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return torch.unique(torch.sort(e, dim=1).values, dim=0)


_STATUS_LOGS: list[list] = []


@contextlib.contextmanager
def record_status():
    """Collect the :class:`CollisionStatus` of every :func:`resolve` call made inside the
    ``with`` block (e.g. by :meth:`Simulator.step`) into the list it yields, for timing and
    counting."""
    log: list = []
    _STATUS_LOGS.append(log)
    try:
        yield log
    finally:
        _STATUS_LOGS.remove(log)


_EMPTY_F = torch.zeros(0, 3, dtype=torch.int64)
_EMPTY_E = torch.zeros(0, 2, dtype=torch.int64)


def resolve(
    x_start,
    x_end,
    faces,
    mass,
    obstacle=None,
    *,
    edges=None,
    self_collision=True,
    thickness=1e-4,
    max_iterations=30,
    backward="qr",
    rules="thickness",
):
    """Resolve the collisions of one cloth step x_start -> x_end.

    Detection (BVH + CCD, cloth-cloth if ``self_collision``, cloth-obstacle if ``obstacle``)
    on straight-line motions, impact zones and one QP per zone, repeated until no impact
    remains; then, if needed, rigid fallback zones kept at their start-of-step positions
    (a ``RuntimeWarning`` is issued and the status says so).

    Args:
        x_start, x_end: (n, 3) float64 cloth positions (m) at the start and end of the step.
        faces: (F, 3) int64 cloth triangles. edges: (E, 2) int64, default from the faces.
        mass: (n,) float64 vertex masses (kg), treated as constants.
        obstacle: None or ``(obs_start, obs_end, obs_faces)`` (no, 3), (no, 3), (Fo, 3);
            obstacle vertices are fixed in the QP.
        thickness: collision thickness delta (m): each impact gives ``sum w n . z >= delta``.
        backward: ``"qr"`` (SPQR per zone) or ``"kkt"`` (dense KKT baseline).
        rules: ``"thickness"``: a pair closer than the thickness at a coplanarity time is an
            impact, and every impact of a round is resolved; ``"arcsim"``: ArcSim's rules
            (collision.cpp): only pairs that meet (the vertex inside the face, the edges
            crossing) are impacts, and a round resolves, earliest first, the impacts that share
            no cloth vertex with an earlier one.

    Returns:
        (z, status): z (n, 3) differentiable with respect to x_end, x_start and the obstacle
        positions (through the impact normals, weights, times of impact and obstacle offsets);
        status a :class:`CollisionStatus`. Impacts found on a later round (motion from
        x_start to an intermediate solution) take that intermediate end as a constant.
    """
    if backward not in _BACKWARDS:
        raise ValueError(f"backward: expected one of {_BACKWARDS}, got {backward!r}")
    if rules not in _RULES:
        raise ValueError(f"rules: expected one of {tuple(_RULES)}, got {rules!r}")
    for t, name in ((x_start, "x_start"), (x_end, "x_end"), (mass, "mass")):
        _check_tensor(t, name)
    if edges is None:
        edges = mesh_edges(faces)
    if obstacle is None:
        obs_start = obs_end = x_start.new_zeros(0, 3)
        obs_faces, obs_edges = _EMPTY_F, _EMPTY_E
    else:
        obs_start, obs_end, obs_faces = obstacle
        _check_tensor(obs_start, "obs_start")
        _check_tensor(obs_end, "obs_end")
        obs_edges = mesh_edges(obs_faces) if obs_faces.numel() else _EMPTY_E
    out = _ops.collide(
        x_start.detach(),
        x_end.detach(),
        faces,
        edges,
        mass.detach(),
        obs_start.detach(),
        obs_end.detach(),
        obs_faces,
        obs_edges,
        bool(self_collision),
        float(thickness),
        int(max_iterations),
        _RULES[rules],
    )
    (z, kind, verts, t, normal, weights, bary, flags, ixe, iteration, lam, in_qp, frozen, st,
     tm) = out
    s = [int(v) for v in st]
    status = CollisionStatus(s[0], s[1], s[2], bool(s[3]), bool(s[4]), s[5], float(tm[0]),
                             float(tm[1]))
    for log in _STATUS_LOGS:
        log.append(status)
    if status.fallback:
        warnings.warn(
            f"collision response fell back to {status.fallback_zones} rigid impact zone(s) "
            f"after {status.iterations} iteration(s) ({status.impacts} impacts)",
            RuntimeWarning,
            stacklevel=2,
        )
    tracked = (x_start, x_end, obs_start, obs_end)
    if not (torch.is_grad_enabled() and any(v.requires_grad for v in tracked)):
        return z, status

    n = x_start.shape[0]
    sel = in_qp.nonzero().squeeze(1)
    keep = frozen[:, None]
    if sel.numel() == 0:
        return torch.where(keep, x_start, x_end), status
    verts, kind, t = verts[sel], kind[sel], t[sel]
    all_start = torch.cat([x_start, obs_start])
    all_end = torch.cat([x_end, obs_end])
    Ps = all_start[verts]
    Pe = all_end[verts]
    later = (iteration[sel] != 0)[:, None, None] & (verts < n)[:, :, None]
    Pe = torch.where(later, ixe[sel], Pe)  # later rounds: their intermediate end is constant
    normals = torch.zeros(sel.numel(), 3, dtype=torch.float64)
    wts = torch.zeros(sel.numel(), 4, dtype=torch.float64)
    for k in (VERTEX_FACE, EDGE_EDGE):
        idx = (kind == k).nonzero().squeeze(1)
        if idx.numel() == 0:
            continue
        t_k = _ops.time_of_impact(Ps[idx], Pe[idx], t[idx])
        n_k, w_k, _ = impact_geometry(
            k, Ps[idx], Pe[idx], t_k, normal[sel][idx], bary[sel][idx], flags[sel][idx]
        )
        normals = normals.index_put((idx,), n_k)
        wts = wts.index_put((idx,), w_k)
    is_obs = verts >= n
    obs_end_pts = all_end[verts]  # the fixed obstacle positions at the end of the step
    h = (wts * is_obs * (obs_end_pts * normals[:, None, :]).sum(-1)).sum(-1) - thickness
    cloth_verts = torch.where(is_obs, torch.full_like(verts, -1), verts)
    active = lam[sel] > 0  # the QPs were solved above: start them from that active set
    if backward == "qr":
        z_qp = _ops.impact_projection(x_end, mass.detach(), cloth_verts, normals, wts, h,
                                      active)[0]
    else:
        z_qp = _KKTImpactProjection.apply(x_end, mass.detach(), cloth_verts, normals, wts, h,
                                          active)
    return torch.where(keep, x_start, z_qp), status


def collision_stats():
    """Per-QP backward records since the last reset, as a (R, 4) float64 tensor.

    Columns: kind (0 = QR, 1 = KKT), size (QR: active rank; KKT: n + m unknowns), n (QP
    variables), seconds (wall time of the factorization and solves).
    """
    return _ops.collision_stats()


COMPARE_MAX_SIZE = 6000  # kCompareMaxSize in csrc/core/collision/stats.h


@contextlib.contextmanager
def compare_backwards():
    """Inside the block, every impact zone's QR backward is followed by the dense KKT
    backward of the same QP (run after all the QR backwards of the step, so that neither
    disturbs the other's timing; recorded right after its QR in :func:`collision_stats`, its
    result unused), so the two routes are timed on the same QPs. Zones with more than
    :data:`COMPARE_MAX_SIZE` KKT unknowns (n + m) skip the dense KKT (its matrix grows as
    (n + m)^2): their KKT record has seconds = NaN."""
    _ops.collision_compare_backwards(True)
    try:
        yield
    finally:
        _ops.collision_compare_backwards(False)


def reset_collision_stats():
    """Clear the per-QP backward records."""
    _ops.collision_stats_reset()
