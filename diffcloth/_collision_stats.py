"""Per-QP records of the collision backward passes, for timing the QR and dense KKT routes.
Public through :mod:`diffcloth.collision`.

Recording is off by default: the backward passes then neither time themselves nor keep
anything. :func:`record_stats` (or the :func:`recording_stats` block) switches it on; records
go to a ring buffer of ``capacity`` records, so a long run keeps the newest ones and counts
the others in :func:`collision_stats_info`'s ``dropped``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch

from . import _collision_ops as cops

COMPARE_MAX_SIZE = 6000  # kCompareMaxSize in csrc/core/collision/stats.h
DEFAULT_STATS_CAPACITY = 1 << 20  # kDefaultRecordCapacity in csrc/core/collision/stats.h


@dataclass(frozen=True)
class StatsInfo:
    """State of the per-QP backward records (see :func:`collision_stats_info`)."""

    recording: bool  # records are being kept
    capacity: int  # the most records held; the newest are kept
    records: int  # records held now
    dropped: int  # records overwritten (or cut by a smaller capacity) since the last reset


def collision_stats_info() -> StatsInfo:
    """Whether records are kept, how many are held and how many were dropped."""
    recording, capacity, records, dropped = cops._ops.collision_stats_info()
    return StatsInfo(bool(recording), int(capacity), int(records), int(dropped))


def record_stats(on: bool = True, *, capacity: int | None = None) -> bool:
    """Switch the per-QP backward records on or off; returns whether they were on.

    Args:
        on: keep a record of every QP backward from now on (False: keep none).
        capacity: the most records held (the newest are kept, the count of the others is
            :attr:`StatsInfo.dropped`); None keeps the current one (initially
            :data:`DEFAULT_STATS_CAPACITY`).
    """
    if capacity is not None and (not isinstance(capacity, int) or capacity < 1):
        raise ValueError(f"capacity: expected a positive int, got {capacity!r}")
    was = collision_stats_info().recording
    cops._ops.collision_stats_configure(bool(on), -1 if capacity is None else capacity)
    return was


@contextlib.contextmanager
def recording_stats(capacity: int | None = None):
    """Keep per-QP backward records inside the ``with`` block (see :func:`record_stats`); the
    previous setting is restored afterwards. The records stay readable after the block."""
    was = record_stats(True, capacity=capacity)
    try:
        yield
    finally:
        record_stats(was)


def collision_stats() -> torch.Tensor:
    """The records held, oldest first, as a (R, 4) float64 tensor; one row per QP backward
    run while recording was on (see :func:`record_stats`) since the last reset.

    Columns: kind (0 = QR, 1 = KKT), size (QR: active rank; KKT: n + m unknowns), n (QP
    variables), seconds (wall time of the factorization and solves).
    """
    return cops._ops.collision_stats()


def reset_collision_stats() -> None:
    """Clear the per-QP backward records and the dropped count (recording stays as it is)."""
    cops._ops.collision_stats_reset()


@contextlib.contextmanager
def compare_backwards():
    """Inside the block, while records are kept (:func:`recording_stats`), every impact zone's
    QR backward is followed by the dense KKT backward of the same QP (run after all the QR
    backwards of the step, so that neither disturbs the other's timing; recorded right after
    its QR in :func:`collision_stats`, its result unused), so the two routes are timed on the
    same QPs. Zones with more than :data:`COMPARE_MAX_SIZE` KKT unknowns (n + m) skip the dense
    KKT (its matrix grows as (n + m)^2): their KKT record has seconds = NaN."""
    cops._ops.collision_compare_backwards(True)
    try:
        yield
    finally:
        cops._ops.collision_compare_backwards(False)


@contextlib.contextmanager
def capture_zone_backwards():
    """Collect every impact-zone backward call made inside the ``with`` block (by the
    backward of :func:`diffcloth.collision.resolve`) into the list it yields, as
    :class:`ZoneBackwardCall` objects whose ``replay()`` runs the same backward again (e.g. to
    time it once more)."""
    log: list[cops.ZoneBackwardCall] = []
    cops.ZONE_BACKWARD_LOGS.append(log)
    try:
        yield log
    finally:
        cops.ZONE_BACKWARD_LOGS.remove(log)


ZoneBackwardCall = cops.ZoneBackwardCall
