"""Figures that tests measure (errors against references), printed after the run by the
``pytest_terminal_summary`` hook in conftest.py: ``record(section, line)``."""

from __future__ import annotations

SECTIONS: dict[str, list[str]] = {}


def record(section: str, line: str) -> None:
    """Add ``line`` to the summary under ``section`` (a heading)."""
    SECTIONS.setdefault(section, []).append(line)
