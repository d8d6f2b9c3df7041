"""Fields filled on their first read (diffcloth._deferred): the mechanism on a small dataclass,
and the statuses of a batch's steps, whose details are read from the ops' results only when
asked for and then equal a single simulator's."""

import copy
import dataclasses
import pickle
import warnings

import pytest
import torch
from test_batch import drop_scene, drop_states

import diffcloth as dc
from diffcloth import _deferred

D = torch.float64


@dataclasses.dataclass
class Record:
    a: int = 0
    b: float = 1.5
    c: dict = dataclasses.field(default_factory=dict)
    d: str = "d"


_deferred.deferred_fields(Record, ("b", "c", "d"))


def make_record(calls):
    def first(r):
        calls.append("first")
        _deferred.set_missing(r, b=2.5)

    def second(r):
        calls.append("second")
        _deferred.set_missing(r, c={"b seen": r.b})

    r = _deferred.make_deferred(Record, {"a": 7}, first)
    _deferred.defer(r, ("c",), second)
    return r


def test_fills_run_once_in_order_on_the_first_read():
    calls = []
    r = make_record(calls)
    assert calls == [] and r.a == 7 and calls == []  # a given field needs no fill
    assert r.c == {"b seen": 2.5}  # the second fill reads the first's field
    assert calls == ["first", "second"]
    assert r.b == 2.5 and r.d == "d"  # a field no fill sets: its default
    assert calls == ["first", "second"]
    assert r == Record(7, 2.5, {"b seen": 2.5}, "d")


def test_a_field_read_from_a_later_fill_is_that_fills():
    calls = []
    r = _deferred.make_deferred(Record, {}, lambda r: _deferred.set_missing(r, c={"d": r.d}))
    _deferred.defer(r, ("d",), lambda r: _deferred.set_missing(r, d="later"))
    assert r.c == {"d": "later"} and r.d == "later" and calls == []


def test_a_value_given_before_the_fill_is_kept():
    r = make_record([])
    r.b = -1.0
    r.c = {"mine": 1}
    assert r.b == -1.0 and r.c == {"mine": 1}
    assert Record(a=3).b == 1.5  # the constructor's instances are untouched


@pytest.mark.parametrize("how", ["pickle", "copy", "deepcopy", "replace", "asdict", "repr"])
def test_copies_and_views_see_the_filled_values(how):
    want = Record(7, 2.5, {"b seen": 2.5}, "d")
    r = make_record([])
    if how == "pickle":
        out = pickle.loads(pickle.dumps(r))
        assert "_pending_fills" not in vars(out)
    elif how == "copy":
        out = copy.copy(r)
    elif how == "deepcopy":
        out = copy.deepcopy(r)
    elif how == "replace":
        out = dataclasses.replace(r)
    elif how == "asdict":
        assert dataclasses.asdict(r) == dataclasses.asdict(want)
        return
    else:
        assert repr(r) == repr(want)
        return
    assert out == want


# the fields that are wall times (they differ from run to run)
_TIMES = ("detection_seconds", "response_seconds", "proximity_seconds", "solve_seconds",
          "stage_seconds")


def _drop(sims, states, steps, batch=None):
    """Every step's states (``steps`` lists of them)."""
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(steps):
            states = (batch.step(states) if batch is not None
                      else [sim.step(s) for sim, s in zip(sims, states, strict=True)])
            out.append(states)
    return out


def test_a_batch_steps_status_is_filled_when_read_and_equals_a_single_simulators():
    torch.set_num_threads(1)
    scenes = [drop_scene() for _ in range(3)]
    batch = dc.BatchSimulator(scenes, max_collision_iterations=2)
    sims = [dc.Simulator(s, max_collision_iterations=2) for s in scenes]
    start = drop_states(sims[0])
    out_b = [s for step in _drop(batch.simulators, start, 3, batch=batch) for s in step]
    out_s = [s for step in _drop(sims, start, 3) for s in step]
    assert any(s.status.fallback for s in out_b) and any(s.status.impacts for s in out_b)
    for b in range(len(out_b)):
        st_b, st_s = out_b[b].status, out_s[b].status
        assert "_pending_fills" in vars(st_b)  # nothing read its details yet
        kept = pickle.loads(pickle.dumps(st_b))
        for f in dataclasses.fields(dc.StepStatus):
            got, want = getattr(st_b, f.name), getattr(st_s, f.name)
            if f.name == "rounds":  # (round, impacts, zones, detection s, response s)
                assert [r[:3] for r in got] == [r[:3] for r in want]
            elif f.name == "stage_seconds":
                assert sorted(got) == sorted(want) and all(v >= 0 for v in got.values())
            elif f.name not in _TIMES:
                assert got == want, f.name
        assert "_pending_fills" not in vars(st_b)
        assert kept == st_b
        assert st_b.stage_counts["impacts"] == st_b.impacts
        assert st_b.stage_seconds["collision detection"] == st_b.detection_seconds


def test_a_batch_steps_status_keeps_a_value_set_before_its_details_are_read():
    torch.set_num_threads(1)
    scenes = [drop_scene() for _ in range(2)]
    batch = dc.BatchSimulator(scenes)
    start = drop_states(dc.Simulator(scenes[0]))[:2]
    st = _drop(batch.simulators, start, 2, batch=batch)[-1][1].status
    st.stage_seconds = {"mine": 1.0}
    assert st.newton_iterations == 1 and st.stage_counts["impacts"] == st.impacts
    assert st.stage_seconds == {"mine": 1.0}


def test_a_status_from_a_collision_status_equals_the_constructors():
    """``StepStatus.from_collision`` builds its status without the constructor's call: its
    fields equal those of ``StepStatus(collisions=True, ...)`` with the collision status's
    values, each instance with dicts of its own, with or without fills pending."""
    from diffcloth._collision_status import CollisionStatus

    full = CollisionStatus(iterations=2, impacts=5, zones=1, converged=False, fallback=True,
                           fallback_zones=1, bounded_zones=1, detection_seconds=0.25,
                           rounds=((0, 5, 1, 0.1, 0.2),))
    pending = _deferred.make_deferred(
        CollisionStatus, {"iterations": 1, "impacts": 0, "zones": 0, "converged": True,
                          "fallback": False, "fallback_zones": 0, "bounded_zones": 0},
        lambda cs: _deferred.set_missing(cs, detection_seconds=0.5, rounds=((0, 0, 0, 0.5,
                                                                               0.0),)))
    for cs in (full, pending):
        shared = [f.name for f in dataclasses.fields(dc.StepStatus)
                  if f.name in {g.name for g in dataclasses.fields(CollisionStatus)}]
        message = ("1 zone(s) fell back to rigid motion, 1 of them because their response "
                   "would have moved the cloth past the move bound") if cs.fallback else ""
        got = dc.StepStatus.from_collision(cs)
        want = dc.StepStatus(collisions=True, message=message,
                             **{name: getattr(cs, name) for name in shared})
        assert got == want and vars(got).keys() <= vars(want).keys() | {"_pending_fills"}
        assert got.stage_seconds == {} and got.stage_seconds is not want.stage_seconds
        other = dc.StepStatus.from_collision(cs)
        assert other.stage_counts is not got.stage_counts
