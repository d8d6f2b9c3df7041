"""The collision ops of ``torch.ops.diffcloth``: fake-tensor and autograd registrations, and
named results of the multi-output ops.

Every differentiable collision op gets its autograd formula here, by
``torch.library.register_autograd`` with a ``setup_context``: ``project`` and
``impact_projection`` (their ``use_qr`` argument picks the QR or the dense KKT backward op),
and ``time_of_impact`` (the implicit derivative of the coplanarity cubic). ``collide`` and
``ccd`` are not differentiable; :func:`collide` and :func:`ccd` call them and name their
outputs. The public API is :mod:`diffcloth.collision`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from . import _C  # noqa: F401  (registers torch.ops.diffcloth)

_ops = torch.ops.diffcloth


def check_tensor(t, name, dim=None):
    """TypeError unless ``t`` is a float64 tensor; ValueError unless it has ``dim`` dims."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.dtype != torch.float64:
        raise TypeError(f"{name}: expected dtype torch.float64, got {t.dtype}")
    if dim is not None and t.dim() != dim:
        raise ValueError(f"{name}: expected {dim} dimensions, got shape {tuple(t.shape)}")


# ---------------------------------------------------------------------------------------------
# Named results
# ---------------------------------------------------------------------------------------------


class CollideResult(NamedTuple):
    """The outputs of the ``collide`` op (I impacts, n cloth vertices); none carry gradients."""

    z: torch.Tensor  # (n, 3) resolved cloth positions
    kind: torch.Tensor  # (I,) int64: 0 vertex-face, 1 edge-edge
    verts: torch.Tensor  # (I, 4) int64 global indices (cloth < n <= obstacle n + j)
    t: torch.Tensor  # (I,) time of impact
    normal: torch.Tensor  # (I, 3)
    weights: torch.Tensor  # (I, 4)
    bary: torch.Tensor  # (I, 2)
    flags: torch.Tensor  # (I,) int64, as for ccd
    impact_x_end: torch.Tensor  # (I, 4, 3) end positions of the motion the impact was found on
    iteration: torch.Tensor  # (I,) int64 round that found it (-1: during the fallback)
    lam: torch.Tensor  # (I,) multiplier (0 outside the QP)
    in_qp: torch.Tensor  # (I,) bool: its zone was solved by the QP
    frozen: torch.Tensor  # (n,) bool: kept at x_start by the rigid fallback
    status: torch.Tensor  # int64, one value per field of CollideCounts (see counts())
    timing: torch.Tensor  # (2,) float64 seconds: detection, response
    # (R, fields of RoundRow) float64: one row per detection round (see round_rows())
    rounds: torch.Tensor
    # (R, fields of QPWork) int64: the work of each round's QPs (see work_rows())
    work: torch.Tensor
    # (I,) bool: active in a zone whose QP solution is strict (the start a later QP reaches
    # from anywhere): the impacts to hint in the next step
    settled: torch.Tensor


    def counts(self) -> CollideCounts:
        """``status``, named."""
        return CollideCounts._make(self.status.tolist())  # int64: Python ints

    def round_rows(self) -> tuple:
        """``rounds``, one :class:`RoundRow` per detection round."""
        return self.round_rows_of(self.rounds)

    @staticmethod
    def round_rows_of(rounds: torch.Tensor) -> tuple:
        """:meth:`round_rows` of a ``rounds`` tensor."""
        return tuple(RoundRow(int(r[0]), int(r[1]), int(r[2]), r[3], r[4])
                     for r in rounds.tolist())

    def work_rows(self) -> tuple:
        """``work``, one :class:`QPWork` per detection round."""
        return tuple(QPWork(*r) for r in self.work.tolist())


class CollideCounts(NamedTuple):
    """The ``status`` values of the ``collide`` op."""

    iterations: int  # detection-and-solve rounds
    impacts: int  # impacts found in all rounds
    zones: int  # impact zones at the end
    converged: int  # 1: the QPs resolved every impact
    fallback: int  # 1: some zones fell back to rigid zones kept at their start positions
    fallback_zones: int
    bounded_zones: int  # zones whose QP solution broke the move bound (then rigid)
    obstacle_trees: int  # 0 built, 1 refitted, 2 kept as they were


class RoundRow(NamedTuple):
    """One detection round of the ``collide`` op (a row of ``rounds``)."""

    round: int  # -1: the rigid fallback
    impacts: int  # impacts found by its detection
    zones: int  # impact zones solved after it
    detection_seconds: float  # its broad and narrow phase (wall time)
    response_seconds: float  # its zones and QPs (wall time)


class QPWork(NamedTuple):
    """The work of the impact zones' QPs in one detection round, or summed over a step's."""

    qps: int  # QPs solved
    iterations: int  # outer iterations of their active-set method
    changes: int  # constraints that entered or left a working set one at a time
    kept: int  # zones unchanged since the round before: their solution kept, no QP
    started: int  # constraints the QPs started from (warm starts)
    hinted: int  # constraints that were active in the previous step (the hint), in them
    # QPs solved first from a guessed start (the hint, a merged zone's new impacts), and those
    # of them solved again from their own start: the guess's solution was not strict, so it
    # might have differed in its last digits
    guessed: int
    retried: int
    # constraints whose start came factored from the round before (a merged zone's previous
    # working set, updated in place instead of factored again)
    reused: int


NO_QP_WORK = QPWork(*(0,) * len(QPWork._fields))


def _check_fields(names, cls) -> None:  # the C++ tables are the reference
    if tuple(names) != cls._fields:
        raise ImportError(f"diffcloth._C's {cls.__name__} fields {tuple(names)} do not match "
                          f"{cls._fields}: rebuild the extension")


_check_fields(_ops.collide_fields(), CollideResult)
for _names, _cls in zip(_ops.collide_row_fields(), (CollideCounts, RoundRow, QPWork)):
    _check_fields(_names, _cls)


def collide(*args) -> CollideResult:
    """The ``collide`` op (arguments as in csrc/ops/collision_ops_zones.cpp), named."""
    return CollideResult(*_ops.collide(*args))


class CCDOutput(NamedTuple):
    """The outputs of the ``ccd`` op for B pairs; none carry gradients."""

    hit: torch.Tensor  # (B,) bool
    t: torch.Tensor  # (B,) time of impact in [0, 1], inf on a miss
    normal: torch.Tensor  # (B, 3)
    weights: torch.Tensor  # (B, 4)
    bary: torch.Tensor  # (B, 2)
    flags: torch.Tensor  # (B,) int64: bit 0 generic normal, bit 1 interior contact


def ccd(x_start, x_end, kind: int, thickness: float) -> CCDOutput:
    """The ``ccd`` op, named."""
    return CCDOutput(*_ops.ccd(x_start, x_end, kind, thickness))


# ---------------------------------------------------------------------------------------------
# Fake tensors (shapes for torch.compile / opcheck)
# ---------------------------------------------------------------------------------------------


@torch.library.register_fake("diffcloth::project")
def _project_fake(x, mass, G, h, use_qr=True):
    return torch.empty_like(x), h.new_empty(h.shape)


def _project_backward_fake(grad_z, mass, G, h, z, lam):
    return torch.empty_like(z), torch.empty_like(G), torch.empty_like(h)


torch.library.register_fake("diffcloth::project_backward_qr")(_project_backward_fake)
torch.library.register_fake("diffcloth::project_backward_kkt")(_project_backward_fake)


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


@torch.library.register_fake("diffcloth::intersections")
def _intersections_fake(x, faces, edges, obstacle_x, obstacle_faces, aliases=None):
    # The number of crossings depends on the data.
    ctx = torch.library.get_ctx()
    count = ctx.new_dynamic_size()
    return tuple(torch.empty(count, dtype=torch.int64) for _ in range(3))


@torch.library.register_fake("diffcloth::impact_projection")
def _impact_projection_fake(x, mass, verts, normal, weights, h, active=None, use_qr=True):
    return torch.empty_like(x), h.new_empty(h.shape)


@torch.library.register_fake("diffcloth::impact_projection_backward")
def _impact_projection_backward_fake(grad_z, mass, verts, normal, weights, h, z, lam, use_qr):
    return (
        torch.empty_like(z),
        torch.empty_like(normal),
        torch.empty_like(weights),
        torch.empty_like(h),
    )


# ---------------------------------------------------------------------------------------------
# Autograd formulas
# ---------------------------------------------------------------------------------------------


def _mass_gradient(gx, z, x, mass):
    """dL/d(mass) of a projection ``z = argmin 1/2 sum m (z - x)^2`` on its constraints, from
    its dL/dx: with the active set's KKT system ``M (z - x) = G^T lam, G z = h``, the adjoint
    ``a`` of ``z`` gives ``dL/dx = M a`` and ``dL/dm = -a (z - x)`` (coordinate by coordinate;
    summed over a vertex's three when ``mass`` is per vertex)."""
    g = -(gx / (mass if gx.dim() == 1 else mass[:, None])) * (z - x)
    return g if g.dim() == 1 else g.sum(1)


def _project_setup(ctx, inputs, output):
    x, mass, G, h, use_qr = inputs
    z, lam = output
    ctx.use_qr = use_qr
    ctx.save_for_backward(x, mass, G, h, z, lam)


def _project_backward(ctx, grad_z, grad_lam):
    x, mass, G, h, z, lam = ctx.saved_tensors
    if grad_z is None:
        grad_z = torch.zeros_like(z)
    op = _ops.project_backward_qr if ctx.use_qr else _ops.project_backward_kkt
    gx, gG, gh = op(grad_z.contiguous(), mass, G, h, z, lam)
    gm = _mass_gradient(gx, z, x, mass) if ctx.needs_input_grad[1] else None
    return gx, gm, gG, gh, None


torch.library.register_autograd(
    "diffcloth::project", _project_backward, setup_context=_project_setup
)


def _toi_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _toi_backward(ctx, grad_t):
    x_start, x_end, t = ctx.saved_tensors
    gs, ge = _ops.time_of_impact_backward(grad_t.contiguous(), x_start, x_end, t)
    return gs, ge, None


torch.library.register_autograd(
    "diffcloth::time_of_impact", _toi_backward, setup_context=_toi_setup
)


@dataclass(frozen=True)
class ZoneBackwardCall:
    """The arguments of one ``impact_projection_backward`` call, kept to time it again."""

    args: tuple

    def replay(self):
        """Runs the same backward again; returns (grad_x, grad_normal, grad_weights, grad_h)."""
        return _ops.impact_projection_backward(*self.args)


# Lists that collect every impact_projection backward call (see capture_zone_backwards).
ZONE_BACKWARD_LOGS: list[list[ZoneBackwardCall]] = []


def _ip_setup(ctx, inputs, output):
    x, mass, verts, normal, weights, h, active, use_qr = inputs
    ctx.use_qr = use_qr
    ctx.save_for_backward(x, mass, verts, normal, weights, h, *output)


def _ip_backward(ctx, grad_z, grad_lam):
    x, mass, verts, normal, weights, h, z, lam = ctx.saved_tensors
    if grad_z is None:
        grad_z = torch.zeros_like(z)
    args = (grad_z.contiguous(), mass, verts, normal, weights, h, z, lam, ctx.use_qr)
    for log in ZONE_BACKWARD_LOGS:
        log.append(ZoneBackwardCall(args))
    gx, gn, gw, gh = _ops.impact_projection_backward(*args)
    gm = _mass_gradient(gx, z, x, mass) if ctx.needs_input_grad[1] else None
    return gx, gm, None, gn, gw, gh, None, None


torch.library.register_autograd(
    "diffcloth::impact_projection", _ip_backward, setup_context=_ip_setup
)
