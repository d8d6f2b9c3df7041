"""Manipulation tasks as reusable pieces: :mod:`diffcloth.tasks.fold`, folding a cloth in
half on a table (the scene, the corners' trajectories, the fold metric)."""

from .fold import FoldTask

__all__ = ["FoldTask"]
