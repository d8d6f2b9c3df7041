"""What one detection-and-response call did: :class:`CollisionStatus` (returned by
:func:`diffcloth.collision.resolve`) and the work of its impact zones' QPs (:class:`QPWork`),
read from the ``collide`` op's result (:func:`status_of`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from ._collision_ops import CollideResult

# CollisionStatus.obstacle_trees, by the collide op's code
TREE_FITS = ("built", "refitted", "kept")


class QPWork(NamedTuple):
    """The work of the impact zones' QPs in one detection round, or summed over a step's."""

    qps: int  # QPs solved
    iterations: int  # outer iterations of their active-set method
    changes: int  # constraints that entered or left a working set one at a time
    zones_kept: int  # zones unchanged since the round before: their solution kept, no QP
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
    # per detection round: (round, impacts found, zones solved, detection s, response s);
    # round -1 is the rigid fallback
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


def status_of(out: CollideResult) -> CollisionStatus:
    """The :class:`CollisionStatus` of the ``collide`` op's result ``out``."""
    s = [int(v) for v in out.status]
    rounds = tuple((int(r[0]), int(r[1]), int(r[2]), float(r[3]), float(r[4]))
                   for r in out.rounds.tolist())
    work = tuple(QPWork(*r) for r in out.work.tolist())
    total = QPWork(*(sum(column) for column in zip(*work))) if work else NO_QP_WORK
    contacts = torch.cat([out.kind[out.settled, None], out.verts[out.settled]], dim=1)
    return CollisionStatus(s[0], s[1], s[2], bool(s[3]), bool(s[4]), s[5], s[6],
                           float(out.timing[0]), float(out.timing[1]), rounds, total, work,
                           obstacle_trees=TREE_FITS[s[7]],
                           contacts=contacts, frozen=out.frozen if bool(s[4]) else None)
