"""Figures that tests measure (errors against references), printed after the run by the
``pytest_terminal_summary`` hook in conftest.py: ``record(section, line)``. The figures that
documents' tables show are also kept as values, ``figure(table, key, **values)``, and written
to JSON by ``pytest --figures PATH`` (experiments/test_figures.py)."""

from __future__ import annotations

SECTIONS: dict[str, list[str]] = {}
FIGURES: dict[str, dict[str, dict]] = {}


def record(section: str, line: str) -> None:
    """Add ``line`` to the summary under ``section`` (a heading)."""
    SECTIONS.setdefault(section, []).append(line)


def figure(table: str, key: str, **values) -> None:
    """Keep the measured ``values`` (numbers, lists, strings) of one case, ``key``, of a
    document's table ``table``."""
    FIGURES.setdefault(table, {})[key] = values
