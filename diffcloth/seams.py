"""Seams left unwelded in a simulation: vertices coincident at rest that share no edge
(:meth:`diffcloth.Mesh.coincident_vertices`, a garment's panels before welding), and what the
simulator does with them (docs/contact.md, "Seams").

Coincident vertices are separate vertices of the elastic model (the panels are not sewn) and
of the collision handling, which keeps the panels from passing through each other as it keeps
any two sheets apart. Contact needs a distance, and theirs is zero: a simulator that handles
self-collision therefore opens each seam by a hairline at the start (:func:`open_seams`, twice
the collision thickness, each side moved towards its own panel); from there the sides are two
sheets touching along a line. Vertices still coincident (those the opening cannot move, a
doubled layer) are collision aliases (:func:`collision_aliases`): one vertex for the collision
topology while they touch.
"""

from __future__ import annotations

import torch

__all__ = ["alias_map", "collision_aliases", "open_seams"]


def alias_map(n: int, groups) -> torch.Tensor | None:
    """``(n,)`` int64: each vertex's representative, the first vertex of its group (itself when
    in none); None without groups."""
    if not groups:
        return None
    rep = torch.arange(n, dtype=torch.long)
    for g in groups:
        rep[g] = g[0]
    return rep


def collision_aliases(x: torch.Tensor, aliases: torch.Tensor | None, tol: float):
    """The collision aliases at positions ``x`` (n, 3): ``aliases`` (:func:`alias_map`) less the
    vertices farther than ``tol`` (m) from their representative, which no longer touch it; None
    when none is left."""
    if aliases is None:
        return None
    x = x.detach()
    touching = (x - x[aliases]).norm(dim=1) <= tol
    touching &= aliases != torch.arange(aliases.shape[0])
    if not bool(touching.any()):
        return None
    return torch.where(touching, aliases, torch.arange(aliases.shape[0]))


def open_seams(x: torch.Tensor, edges: torch.Tensor, groups, gap: float) -> torch.Tensor:
    """Positions ``x`` (n, 3) with each group of coincident vertices moved apart by ``gap`` (m):
    every vertex of a group by ``gap / 2`` along the direction to its own neighbours (the sum
    of its edges, ``edges`` (E, 2)) less the group's mean direction, so that the sides of a
    seam part across it, each towards its own panel (at most a tenth of its shortest edge). A
    vertex whose direction is the group's (a doubled layer) stays. Returns a new tensor, ``x``
    plus the (constant) opening: gradients flow to ``x`` unchanged."""
    if not groups:
        return x
    x0 = x
    x = x.detach()
    n = x.shape[0]
    d = x[edges[:, 1]] - x[edges[:, 0]]
    toward = torch.zeros(n, 3, dtype=x.dtype).index_add(0, edges[:, 0], d)
    toward = toward.index_add(0, edges[:, 1], -d)
    length = d.norm(dim=1)
    shortest = torch.full((n,), float("inf"), dtype=x.dtype)
    shortest = shortest.scatter_reduce(0, edges[:, 0], length, "amin")
    shortest = shortest.scatter_reduce(0, edges[:, 1], length, "amin")
    unit = toward / toward.norm(dim=1, keepdim=True).clamp_min(1e-300)
    opening = torch.zeros_like(x)
    for g in groups:
        w = unit[g] - unit[g].mean(0)
        size = w.norm(dim=1, keepdim=True)
        step = torch.minimum(torch.full_like(size, gap / 2), 0.1 * shortest[g][:, None])
        move = torch.where(size > 1e-3, w / size.clamp_min(1e-300) * step, torch.zeros_like(w))
        opening[g] += move
    return x0 + opening
