"""Dataclass fields filled on their first read.

A step's status carries details (per-stage seconds and counts, per-round rows, the QPs' work)
that a loop over many steps rarely reads, and building them is a measurable part of a small
scene's step. :func:`deferred_fields` lets a dataclass's instances be made with those fields
missing and a *fill* pending: the first read of a missing field runs the instance's pending
fills, in the order they were added, and each sets the fields it owns. An instance made by
the class's own constructor has every field in its ``__dict__`` and never reaches this code.
Equality, ``repr``, :func:`dataclasses.replace`, :func:`dataclasses.asdict`, ``copy`` and
``pickle`` see the filled values (the fields are read through ``getattr``, and pickling
completes the instance first).
"""

from __future__ import annotations

import dataclasses

__all__ = ["complete", "defer", "deferred_fields", "make_deferred", "set_missing"]

_PENDING = "_pending_fills"


class _DeferredField:
    """A non-data descriptor standing for field ``name``: the instance's ``__dict__`` takes
    precedence, so it is reached only when the field is missing there."""

    __slots__ = ("default", "factory", "name")

    def __init__(self, name: str, default, factory):
        self.name, self.default, self.factory = name, default, factory

    def __get__(self, obj, cls=None):
        if obj is None:
            return self.default
        complete(obj)
        d = obj.__dict__
        if self.name not in d:  # no fill set it: its default
            d[self.name] = self.default if self.factory is None else self.factory()
        return d[self.name]


def deferred_fields(cls: type, names) -> type:
    """Let the fields ``names`` of dataclass ``cls`` be filled on their first read (for
    instances made by :func:`make_deferred` or given a fill by :func:`defer`); ``cls``
    gains a ``__getstate__`` that completes an instance before it is copied or pickled."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in names:
        f = fields[name]
        factory = None if f.default_factory is dataclasses.MISSING else f.default_factory
        default = None if f.default is dataclasses.MISSING else f.default
        setattr(cls, name, _DeferredField(name, default, factory))

    def __getstate__(self):
        complete(self)
        return dict(self.__dict__)

    cls.__getstate__ = __getstate__
    return cls


def make_deferred(cls: type, values: dict, fill) -> object:
    """An instance of ``cls`` with the fields ``values`` set and ``fill(instance)`` pending:
    it must set, through :func:`set_missing`, the deferred fields it owns (those not in
    ``values``; a deferred field no fill sets reads as its default)."""
    obj = cls.__new__(cls)
    obj.__dict__.update(values)
    obj.__dict__[_PENDING] = [fill]
    return obj


def defer(obj, owned, fill) -> None:
    """Make ``obj``'s deferred fields ``owned`` wait for ``fill(obj)``, which sets them
    (after the fills already pending). A value given to one of them afterwards is kept."""
    d = obj.__dict__
    for name in owned:
        d.pop(name, None)
    d.setdefault(_PENDING, []).append(fill)


def set_missing(obj, **values) -> None:
    """For a fill: set the fields of ``values`` that were not given a value since."""
    d = obj.__dict__
    for name, value in values.items():
        d.setdefault(name, value)


def complete(obj) -> None:
    """Run ``obj``'s pending fills (none: nothing), first added first. Each leaves the
    others pending while it runs, so that a field it reads from a later one is that one's."""
    d = obj.__dict__
    while pending := d.get(_PENDING):
        fill = pending.pop(0)
        if not pending:
            del d[_PENDING]
        fill(obj)
