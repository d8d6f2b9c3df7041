"""What one detection-and-response call did: :class:`CollisionStatus` (returned by
:func:`diffcloth.collision.resolve`) and the work of its impact zones' QPs (:class:`QPWork`),
read from the ``collide`` op's result (:func:`status_of`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._collision_ops import NO_QP_WORK, CollideResult, QPWork
from ._deferred import deferred_fields, make_deferred, set_missing

# CollisionStatus.obstacle_trees, by the collide op's code
TREE_FITS = ("built", "refitted", "kept")


@dataclass
class CollisionStatus:
    """Outcome of :func:`resolve`, returned as data (nothing is printed)."""

    iterations: int  # detection-and-solve rounds
    impacts: int  # impacts found in all rounds
    zones: int  # impact zones at the end
    converged: bool  # the QPs resolved every impact
    fallback: bool  # some zones fell back to rigid zones kept at their start positions
    fallback_zones: int
    # zones whose QP solution moved a vertex past the move bound (twice the zone's motion over
    # the step plus twice the thickness and the obstacles' motion), made rigid instead
    bounded_zones: int = 0
    detection_seconds: float = 0.0  # broad and narrow phase, all rounds (wall time)
    response_seconds: float = 0.0  # impact zones, QPs and the rigid fallback (wall time)
    # per detection round, a RoundRow (round, impacts, zones, detection_seconds,
    # response_seconds); round -1 is the rigid fallback
    rounds: tuple = ()
    # the work of the zones' QPs: their sums over the rounds, and per detection round
    qp_work: QPWork = NO_QP_WORK
    round_work: tuple = ()  # of QPWork
    # how the broad phase met the obstacle's trees: "built" (a new mesh, or reuse_trees off),
    # "refitted" (it moved), "kept" (it did not move since the previous call on this thread)
    obstacle_trees: str = "built"
    # (K, 5) int64: kind and vertices of the impacts the response held active (lam > 0) in
    # zones whose QP solution is strict (see CollideResult.settled), the ``hint`` of the next
    # step's resolve
    contacts: torch.Tensor | None = None
    # (n,) bool: the cloth vertices the rigid fallback kept at their start positions (None when
    # it did not act)
    frozen: torch.Tensor | None = None


# The details that a loop of many steps rarely reads, filled on their first read (_deferred).
_DETAILS = ("detection_seconds", "response_seconds", "rounds", "qp_work", "round_work")
deferred_fields(CollisionStatus, _DETAILS)


_NO_CONTACTS = torch.zeros((0, 5), dtype=torch.int64)


def status_of(out: CollideResult) -> CollisionStatus:
    """The :class:`CollisionStatus` of the ``collide`` op's result ``out``; its timings, rounds
    and the QPs' work are read from ``out`` when first asked for."""
    c = out.counts()
    if out.settled.shape[0] and out.settled.numpy().any():
        contacts = torch.cat([out.kind[out.settled, None], out.verts[out.settled]], dim=1)
    else:  # no contacts: one (0, 5) tensor for all (it has no values to change)
        contacts = _NO_CONTACTS
    timing, rounds, work = out.timing, out.rounds, out.work

    def details(status):
        rows = tuple(QPWork(*r) for r in work.tolist())
        seconds = timing.tolist()
        set_missing(
            status, detection_seconds=seconds[0], response_seconds=seconds[1],
            rounds=CollideResult.round_rows_of(rounds),
            qp_work=QPWork(*(sum(column) for column in zip(*rows))) if rows else NO_QP_WORK,
            round_work=rows)

    return make_deferred(CollisionStatus, dict(
        iterations=c.iterations, impacts=c.impacts, zones=c.zones,
        converged=bool(c.converged), fallback=bool(c.fallback),
        fallback_zones=c.fallback_zones, bounded_zones=c.bounded_zones,
        obstacle_trees=TREE_FITS[c.obstacle_trees], contacts=contacts,
        frozen=out.frozen if c.fallback else None), details)
