"""Collision handling: projection QP layer, continuous collision detection, impact zones.

All tensors are float64 on the CPU; positions are ``(n, 3)`` in metres, indices int64.
The QP backward runs in C++ (``backward="qr"``: SPQR on the active constraints, the paper's
method; ``backward="kkt"``: the dense full-KKT baseline).

The public API, by part:
  * projection layer: :func:`project`;
  * continuous collision detection: :func:`vertex_face_ccd`, :func:`edge_edge_ccd`,
    :class:`CCDResult`, :func:`impact_geometry`, :func:`time_of_impact`;
  * one cloth step's detection and response: :func:`resolve`, :class:`CollisionStatus`,
    :func:`record_status`, :func:`mesh_edges`, :func:`feature_edges`;
  * static intersection check of one configuration: :func:`intersections`,
    :class:`Intersections`;
  * per-QP backward records (off by default): :func:`record_stats`,
    :func:`recording_stats`, :func:`collision_stats`, :func:`collision_stats_info`,
    :func:`reset_collision_stats`, :func:`compare_backwards`, :func:`capture_zone_backwards`.
The ops underneath, their autograd formulas and named results are in
``diffcloth._collision_ops``; the status of a :func:`resolve` call is read from its result in
``diffcloth._collision_status``, and its response rebuilt differentiably in
``diffcloth._collision_response``.
"""

from __future__ import annotations

import contextlib
import threading
import warnings
from typing import NamedTuple

import torch

from . import _collision_ops as cops
from ._collision_ccd import (  # noqa: F401  (public API)
    EDGE_EDGE,
    VERTEX_FACE,
    CCDResult,
    edge_edge_ccd,
    impact_geometry,
    time_of_impact,
    vertex_face_ccd,
)
from ._collision_ops import CollideCounts, CollideResult, RoundRow  # noqa: F401  (public API)
from ._collision_response import differentiable_response
from ._collision_stats import (  # noqa: F401  (public API)
    COMPARE_MAX_SIZE,
    DEFAULT_STATS_CAPACITY,
    StatsInfo,
    ZoneBackwardCall,
    capture_zone_backwards,
    collision_stats,
    collision_stats_info,
    compare_backwards,
    record_stats,
    recording_stats,
    reset_collision_stats,
)
from ._collision_status import (  # noqa: F401  (public API)
    NO_QP_WORK,
    CollisionStatus,
    QPWork,
    status_of,
)
from .tensors import as_float64, caller_dtype

_BACKWARDS = ("qr", "kkt")
# Collision rules and the bits of the collide op's `arcsim_rules` (1: independent impacts per
# round, 2: ArcSim's narrow phase).
_RULES = {"thickness": 0, "arcsim": 3}


def project(x, mass, G, h, backward: str = "qr"):
    """Project ``x`` onto ``{z : G z + h >= 0}`` in the mass metric.

    Solves ``min_z 1/2 (z - x)^T W (z - x)  s.t.  G z + h >= 0`` with ``W = diag(mass)``
    exactly (active set), and differentiates the solution.

    Args:
        x: positions of any shape, N = x.numel() (e.g. (n, 3) in m).
        mass: (N,) positive diagonal of W (kg; repeat vertex masses over xyz), differentiable
            like the others.
        G: (m, N) constraint matrix.
        h: (m,) constraint offsets.

    The tensors are float64, or float32 (any floating-point dtype), converted: the projection
    is computed in float64 and ``z`` returned in the dtype of ``x``, ``G`` and ``h``
    (promoted), gradients reaching each in its own dtype.
        backward: ``"qr"`` (QR of W^-1/2 G_A^T with SPQR) or ``"kkt"`` (dense KKT baseline).

    Returns:
        z shaped like x. Gradients flow to x, G and h.

    Raises:
        TypeError / ValueError for wrong dtypes, shapes, NaN, non-positive mass or an
        infeasible constraint set.
    """
    if backward not in _BACKWARDS:
        raise ValueError(f"backward: expected one of {_BACKWARDS}, got {backward!r}")
    dtype = caller_dtype(x, G, h)
    x, mass, G, h = (as_float64(t, name) for t, name in ((x, "x"), (mass, "mass"), (G, "G"),
                                                          (h, "h")))
    cops.check_tensor(x, "x")
    cops.check_tensor(mass, "mass", 1)
    cops.check_tensor(G, "G", 2)
    cops.check_tensor(h, "h", 1)
    return cops._ops.project(x, mass, G, h, backward == "qr")[0].to(dtype)


# ---------------------------------------------------------------------------------------------
# Detection and response for one cloth step
# ---------------------------------------------------------------------------------------------


def mesh_edges(faces):
    """Unique undirected edges (E, 2) int64 of a triangle list (F, 3)."""
    e = torch.sort(torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), dim=1).values
    if e.numel() == 0:
        return e.reshape(0, 2)
    # unique rows (lexicographic order, as torch.unique(dim=0)) through one int64 key per row
    base = int(e.max()) + 1
    keys = torch.unique(e[:, 0] * base + e[:, 1])
    return torch.stack([keys // base, keys % base], dim=1)


def feature_edges(vertices, faces, tol: float = 1e-9):
    """The edges (E, 2) of :func:`mesh_edges` less the flat ones: an edge between exactly two
    faces whose unit normals agree to ``tol`` (the diagonal of a box's side, of a plane's quad)
    is no feature of the surface, and the vertex-face contacts of the faces around it hold
    everything that meets it, where an edge-edge contact with it would take its normal from the
    cross product of two nearly parallel lines of that plane."""
    edges = mesh_edges(faces)
    if edges.numel() == 0:
        return edges
    x = vertices.detach().to(torch.float64)
    n = torch.linalg.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
    n = n / n.norm(dim=1, keepdim=True).clamp(min=1e-300)
    base = int(faces.max()) + 1
    sides = torch.sort(torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), dim=1)
    keys = sides.values[:, 0] * base + sides.values[:, 1]
    keys, order = torch.sort(keys, stable=True)
    owner = torch.arange(faces.shape[0]).repeat(3)[order]
    unique, counts = torch.unique_consecutive(keys, return_counts=True)
    first = torch.cumsum(counts, 0) - counts  # each edge's first side in the sorted keys
    two = counts == 2
    f0, f1 = owner[first[two]], owner[first[two] + 1]
    flat = ((n[f0] * n[f1]).sum(1) > 0) & (torch.linalg.cross(n[f0], n[f1]).norm(dim=1) < tol)
    flat_keys = unique[two][flat]
    return edges[~torch.isin(edges[:, 0] * base + edges[:, 1], flat_keys)]


_STATUS_LOGS: list[list] = []
_UNLOGGED = threading.local()  # .on: this thread's resolve calls go to no log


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


@contextlib.contextmanager
def unlogged_status():
    """Inside the block, :func:`resolve` calls on this thread go to no :func:`record_status`
    log: for steps recomputed in the backward (:mod:`diffcloth.checkpointing`), whose
    status the first run logged."""
    previous = getattr(_UNLOGGED, "on", False)
    _UNLOGGED.on = True
    try:
        yield
    finally:
        _UNLOGGED.on = previous


_EMPTY_F = torch.zeros(0, 3, dtype=torch.int64)
_EMPTY_E = torch.zeros(0, 2, dtype=torch.int64)


def _check_choices(backward, rules) -> None:
    if backward not in _BACKWARDS:
        raise ValueError(f"backward: expected one of {_BACKWARDS}, got {backward!r}")
    if rules not in _RULES:
        raise ValueError(f"rules: expected one of {tuple(_RULES)}, got {rules!r}")


def _check_hint(hint) -> None:
    if hint is None:
        return
    if not isinstance(hint, torch.Tensor) or hint.dtype != torch.int64:
        raise TypeError("hint: expected None or an int64 tensor, got "
                        f"{getattr(hint, 'dtype', type(hint).__name__)}")
    if hint.dim() != 2 or hint.shape[1] != 5:
        raise ValueError(f"hint: expected shape (K, 5), got {tuple(hint.shape)}")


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
    hint=None,
    aliases=None,
):
    """Resolve the collisions of one cloth step x_start -> x_end.

    Detection (BVH + CCD, cloth-cloth if ``self_collision``, cloth-obstacle if ``obstacle``)
    on straight-line motions, impact zones and one QP per zone, repeated until no impact
    remains; then, if needed, rigid fallback zones kept at their start-of-step positions
    (a ``RuntimeWarning`` is issued and the status says so). A zone whose QP solution would
    move a vertex by more than twice (the zone's largest motion over the step + twice the
    thickness + the obstacles' largest motion) is such a zone too (``bounded_zones``): nearly
    contradicting impacts would otherwise throw cloth far away.

    Args:
        x_start, x_end: (n, 3) float64 cloth positions (m) at the start and end of the step.
        faces: (F, 3) int64 cloth triangles. edges: (E, 2) int64, default from the faces.
        mass: (n,) float64 vertex masses (kg), differentiable (the QPs' metric).
        obstacle: None or ``(obs_start, obs_end, obs_faces)`` (no, 3), (no, 3), (Fo, 3);
            obstacle vertices are fixed in the QP. A fourth entry, ``mesh_edges(obs_faces)``,
            saves computing the edges on every call.
        thickness: collision thickness delta (m): each impact gives ``sum w n . z >= delta``.
        backward: ``"qr"`` (SPQR per zone) or ``"kkt"`` (dense KKT baseline).
        rules: ``"thickness"``: a pair closer than the thickness at a coplanarity time is an
            impact, and every impact of a round is resolved; ``"arcsim"``: ArcSim's rules
            (collision.cpp): only pairs that meet (the vertex inside the face, the edges
            crossing) are impacts, and a round resolves, earliest first, the impacts that share
            no cloth vertex with an earlier one.
        hint: None or (K, 5) int64 rows (kind, the four global vertex indices) of impacts
            expected to be active, e.g. ``status.contacts`` of the previous step: the first
            round's QPs start from the impacts among them. The result does not depend on it,
            only the work (``status.qp_iterations``, ``status.qp_changes``).
        aliases: None or (n,) int64, each cloth vertex's representative (the collision aliases
            of a seam, ``ClothModel.aliases``): cloth pairs sharing one are skipped.

    Returns:
        (z, status): z (n, 3) differentiable with respect to x_end, x_start, the masses and
        the obstacle positions (through the impact normals, weights, times of impact and
        obstacle offsets, and, for impacts found on a later round, the intermediate solution
        their motion ended at: the projection on the earlier rounds' impacts, rebuilt);
        status a :class:`CollisionStatus`.
    """
    _check_choices(backward, rules)
    for t, name in ((x_start, "x_start"), (x_end, "x_end"), (mass, "mass")):
        cops.check_tensor(t, name)
    if edges is None:
        edges = mesh_edges(faces)
    if obstacle is None:
        obs_start = obs_end = x_start.new_zeros(0, 3)
        obs_faces, obs_edges = _EMPTY_F, _EMPTY_E
    else:
        if len(obstacle) == 4:  # the edges given (mesh_edges(obs_faces), kept by the caller)
            obs_start, obs_end, obs_faces, obs_edges = obstacle
        else:
            obs_start, obs_end, obs_faces = obstacle
            obs_edges = mesh_edges(obs_faces) if obs_faces.numel() else _EMPTY_E
        cops.check_tensor(obs_start, "obs_start")
        cops.check_tensor(obs_end, "obs_end")
    _check_hint(hint)
    out = cops.collide(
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
        hint,
        True,
        True,
        aliases,
    )
    return _resolved(out, x_start, x_end, mass, obs_start, obs_end, thickness, backward)


def _resolved(out, x_start, x_end, mass, obs_start, obs_end, thickness, backward,
              stacklevel: int = 3):
    """:func:`resolve`'s result from the ``collide`` op's ``out``: the status (logged, a
    fallback warned of) and z, differentiable where an input requires grad."""
    status = status_of(out)
    for log in () if getattr(_UNLOGGED, "on", False) else _STATUS_LOGS:
        log.append(status)
    if status.fallback:
        warnings.warn(
            f"collision response fell back to {status.fallback_zones} rigid impact zone(s) "
            f"after {status.iterations} iteration(s) ({status.impacts} impacts)",
            RuntimeWarning,
            stacklevel=stacklevel,
        )
    tracked = (x_start, x_end, mass, obs_start, obs_end)
    if not (torch.is_grad_enabled() and any(v.requires_grad for v in tracked)):
        return out.z, status
    z = differentiable_response(out, x_start, x_end, mass, obs_start, obs_end, thickness,
                                backward == "qr")
    # The same values as without autograd (the rebuild can differ in the last bit, which
    # contact thresholds would amplify over a rollout), with the rebuild's gradient.
    return z + (out.z - z).detach(), status


def resolve_batch(x_start, x_end, faces, mass, obstacles=None, *, edges=None,
                  self_collision=True, thickness=1e-4, max_iterations=30, backward="qr",
                  rules="thickness", hints=None, aliases=None, x_start_stack=None,
                  x_end_stack=None):
    """:func:`resolve` for ``B`` scenes of one cloth mesh (and one obstacle mesh), their
    detection and responses in one call of the ``collide_batch`` op (the scenes in parallel on
    torch's threads): scene ``b``'s ``(z, status)`` is ``resolve``'s on its inputs, bit for bit.

    Args:
        x_start, x_end, mass: ``B`` tensors each, as for :func:`resolve`.
        obstacles: None or ``(obs_faces, obs_edges, [(obs_start, obs_end)] * B)``.
        max_iterations, backward: one value for all or ``B`` values.
        hints, aliases: None or ``B`` entries (each None or as for :func:`resolve`).
        x_start_stack, x_end_stack: optional ``(B, n, 3)`` tensors of the positions already
            stacked (their values those of ``x_start`` and ``x_end``), to save the copy.

    Returns ``B`` entries: ``(z, status)``, or a ``RuntimeError`` for a scene whose response
    failed (the others go on). Input errors raise ``ValueError``/``TypeError`` naming the
    scene.
    """
    count = len(x_start)
    if not (len(x_end) == len(mass) == count >= 1):
        raise ValueError(f"resolve_batch: x_start, x_end and mass must hold the same number "
                         f"(>= 1) of scenes, got {count}, {len(x_end)} and {len(mass)}")
    per = {}
    for name, value in (("max_iterations", max_iterations), ("backward", backward),
                        ("hints", hints), ("aliases", aliases)):
        per[name] = list(value) if isinstance(value, (list, tuple)) else [value] * count
        if len(per[name]) != count:
            raise ValueError(f"resolve_batch: {name} must hold {count} entries, got "
                             f"{len(per[name])}")
    for b in per["backward"]:
        _check_choices(b, rules)
    iterations = []
    for b, it in enumerate(per["max_iterations"]):
        if isinstance(it, bool) or int(it) != it or it < 1:
            raise ValueError(f"scene {b}: max_iterations: expected a positive integer, got "
                             f"{it!r}")
        iterations.append(int(it))
    n = x_start[0].shape[0] if isinstance(x_start[0], torch.Tensor) and x_start[0].dim() else 0
    for b, (xs, xe, m) in enumerate(zip(x_start, x_end, mass, strict=True)):
        try:
            for t, name in ((xs, "x_start"), (xe, "x_end"), (m, "mass")):
                cops.check_tensor(t, name)
            _check_hint(per["hints"][b])
        except (TypeError, ValueError) as e:
            raise type(e)(f"scene {b}: {e}") from e
        if xs.shape != (n, 3) or xe.shape != (n, 3) or m.shape != (n,):
            raise ValueError(f"scene {b}: resolve_batch: every scene's positions must have "
                             f"shape ({n}, 3) and its masses ({n},), got {tuple(xs.shape)}, "
                             f"{tuple(xe.shape)} and {tuple(m.shape)}")
    if edges is None:
        edges = mesh_edges(faces)
    if obstacles is not None:
        obs_faces, obs_edges, motions = obstacles
        if len(motions) != count:
            raise ValueError(f"resolve_batch: obstacles must hold {count} motions, got "
                             f"{len(motions)}")
        for b, (os_, oe) in enumerate(motions):
            try:
                cops.check_tensor(os_, "obs_start")
                cops.check_tensor(oe, "obs_end")
            except (TypeError, ValueError) as e:
                raise type(e)(f"scene {b}: {e}") from e
    return _resolve_batch(x_start, x_end, faces, edges, mass, obstacles, self_collision,
                          thickness, iterations, per["backward"], rules, per["hints"],
                          per["aliases"], x_start_stack, x_end_stack)


def _resolve_batch(x_start, x_end, faces, edges, mass, obstacles, self_collision, thickness,
                   iterations, backward, rules, hints, aliases, x_start_stack=None,
                   x_end_stack=None, mass_stack=None, obstacle_stacks=None):
    """:func:`resolve_batch` of inputs known good (checked there, or a
    :class:`~diffcloth.BatchSimulator`'s own): ``iterations``, ``backward``, ``hints`` and
    ``aliases`` one entry per scene; ``mass_stack`` and ``obstacle_stacks`` (the obstacles'
    start and end positions) the masses and motions already stacked, if at hand."""
    count = len(x_start)
    if obstacles is None:
        obs_faces, obs_edges = _EMPTY_F, _EMPTY_E
        starts = ends = [x_start[0].new_zeros(0, 3)] * count
        obs_s = obs_e = x_start[0].new_zeros(count, 0, 3)
    else:
        obs_faces, obs_edges, motions = obstacles
        starts, ends = [m[0] for m in motions], [m[1] for m in motions]
        if obstacle_stacks is not None:
            obs_s, obs_e = (t.detach() for t in obstacle_stacks)
        else:
            obs_s = torch.stack([t.detach() for t in starts])
            obs_e = torch.stack([t.detach() for t in ends])
    xs = (x_start_stack if x_start_stack is not None
          else torch.stack([t.detach() for t in x_start])).detach()
    xe = (x_end_stack if x_end_stack is not None
          else torch.stack([t.detach() for t in x_end])).detach()
    ms = (mass_stack if mass_stack is not None
          else torch.stack([m.detach() for m in mass])).detach()
    outputs, errors = cops._ops.collide_batch(
        xs, xe, faces, edges, ms, obs_s, obs_e, obs_faces, obs_edges, bool(self_collision),
        float(thickness), iterations, _RULES[rules], hints, True, True, aliases)
    k = len(cops.CollideResult._fields)
    results = []
    for b in range(count):
        if errors[b]:
            results.append(RuntimeError(f"collide: {errors[b]}"))
            continue
        out = cops.CollideResult(*outputs[k * b:k * (b + 1)])
        results.append(_resolved(out, x_start[b], x_end[b], mass[b], starts[b], ends[b],
                                 thickness, backward[b]))
    return results


# ---------------------------------------------------------------------------------------------
# Static intersection check
# ---------------------------------------------------------------------------------------------

CLOTH_CLOTH = 0  # cloth edge through a cloth triangle (sharing no vertex)
CLOTH_EDGE_OBSTACLE_FACE = 1  # cloth edge through an obstacle triangle
OBSTACLE_EDGE_CLOTH_FACE = 2  # obstacle edge through a cloth triangle


class _IntersectionFields(NamedTuple):
    edge: torch.Tensor  # (I,) int64: row of the cloth edges (kinds 0, 1) or of
    #                     mesh_edges(obstacle faces) (kind 2)
    face: torch.Tensor  # (I,) int64: row of the cloth faces (kinds 0, 2) or obstacle faces (1)
    kind: torch.Tensor  # (I,) int64: CLOTH_CLOTH, CLOTH_EDGE_OBSTACLE_FACE or
    #                     OBSTACLE_EDGE_CLOTH_FACE


class Intersections(_IntersectionFields):
    """The crossings found by :func:`intersections` (I of them), sorted by kind, edge, face:
    a NamedTuple ``(edge, face, kind)`` of (I,) int64 tensors.

    ``len()`` (and ``bool()``) is the number of crossings, :attr:`count`; unpacking gives the
    three tensors.
    """

    __slots__ = ()

    @property
    def count(self) -> int:
        """The number of crossings."""
        return int(self.edge.shape[0])

    def __len__(self) -> int:
        return self.count

    # NamedTuple's versions check len() == 3.
    @classmethod
    def _make(cls, iterable):
        return cls(*iterable)

    def _replace(self, **changes):
        return type(self)(**{**self._asdict(), **changes})


def _check_array(t, name, dtype, k, rows="*"):
    """``t`` if it is a CPU tensor of ``dtype`` and shape (rows, k), else ``ValueError``."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {t.dtype}")
    if t.device.type != "cpu":
        raise ValueError(f"{name}: expected a CPU tensor, got device {t.device}")
    if t.dim() != 2 or t.shape[1] != k:
        raise ValueError(f"{name}: expected shape ({rows}, {k}), got {tuple(t.shape)}")
    return t


def _check_positions(t, name):
    _check_array(t, name, torch.float64, 3, rows="n")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    return t.detach()


def _check_indices(t, name, k, n):
    _check_array(t, name, torch.int64, k)
    if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n):
        raise ValueError(f"{name}: expected vertex indices in [0, {n}), got values in "
                         f"[{int(t.min())}, {int(t.max())}]")
    return t


def intersections(x, faces, obstacles=None, edges=None, aliases=None) -> Intersections:
    """Every edge that properly crosses a triangle in one configuration (no motion).

    Checks cloth edges against cloth triangles (pairs that share a vertex are skipped), cloth
    edges against obstacle triangles and obstacle edges against cloth triangles, with a BVH
    broad phase. A crossing is a segment through the triangle's open interior with its end
    points strictly on either side of the plane; each orientation determinant counts as zero
    within a relative tolerance of 1e-12 of the product of its vectors' lengths, so touching
    contacts (an end point on the triangle, the segment through a triangle edge, coplanar or
    degenerate primitives) are not reported. Not differentiable (inputs are detached).

    Args:
        x: (n, 3) float64 cloth positions (m).
        faces: (F, 3) int64 cloth triangles.
        obstacles: None or ``(positions, faces)``: (m, 3) float64 and (k, 3) int64 (an obstacle
            mesh, or several concatenated).
        edges: (E, 2) int64 cloth edges; default :func:`mesh_edges` of ``faces``. The obstacle
            edges are always ``mesh_edges(obstacle faces)``.
        aliases: None or (n,) int64, each cloth vertex's representative (a seam's collision
            aliases, ``ClothModel.aliases``): a cloth edge and a cloth face that share one touch
            at it, like a pair sharing a vertex, and are no crossing.

    Returns:
        An :class:`Intersections` (edge, face, kind), sorted by kind, edge, face.

    Raises:
        ValueError for a wrong type, dtype, device or shape, non-finite positions or indices
        out of range.
    """
    x = _check_positions(x, "x")
    n = x.shape[0]
    faces = _check_indices(faces, "faces", 3, n)
    edges = mesh_edges(faces) if edges is None else edges
    edges = _check_indices(edges, "edges", 2, n)
    if obstacles is None:
        obs_x, obs_faces = x.new_zeros(0, 3), _EMPTY_F
    else:
        if not isinstance(obstacles, (tuple, list)) or len(obstacles) != 2:
            raise ValueError("obstacles: expected None or a pair (positions, faces)")
        obs_x = _check_positions(obstacles[0], "obstacle positions")
        obs_faces = _check_indices(obstacles[1], "obstacle faces", 3, obs_x.shape[0])
    return Intersections(*cops._ops.intersections(x, faces, edges, obs_x, obs_faces, aliases))
