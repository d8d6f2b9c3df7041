"""Meshes with seams of duplicated vertices for the tests: a grid cut along a column of
vertices, the column duplicated at the same positions (a garment pattern's OBJ before welding),
and the scene of the seam issue (that grid dropped on a box)."""

from __future__ import annotations

import torch

import diffcloth as dc
from diffcloth import obstacles

f64 = torch.float64


def seam_grid(n=8, size=0.6, origin=(-0.3, -0.3, 0.05), cut=None):
    """:func:`diffcloth.grid` ``(n, n)`` cut along its vertex column ``i = cut`` (default the
    middle): the faces right of the cut take duplicates of the column's n + 1 vertices,
    appended as vertices ``(n + 1)^2 + j`` (j the row); material coordinates unchanged."""
    g = dc.grid(n, n, size=size, origin=origin)
    cut = n // 2 if cut is None else cut
    w = n + 1
    seam = torch.arange(n + 1) * w + cut
    dup = torch.arange(g.num_vertices)
    dup[seam] = g.num_vertices + torch.arange(n + 1)
    i = g.faces % w
    right = ((i >= cut).all(1) & (i > cut).any(1))[:, None]
    faces = torch.where(right & (i == cut), dup[g.faces], g.faces)
    return dc.Mesh(torch.cat([g.vertices, g.vertices[seam]]), faces, face_uv=g.face_uv)


def seam_column(n=8, cut=None):
    """The seam's pairs ``(n + 1, 2)``: the left side's vertex and its duplicate."""
    cut = n // 2 if cut is None else cut
    w = n + 1
    left = torch.arange(n + 1) * w + cut
    return torch.stack([left, w * w + torch.arange(n + 1)], 1)


def box_scene(mesh, dt=0.01):
    """``mesh`` dropped at rest onto a 0.4 m box (top at z = 0), self-collision on."""
    box = obstacles.box((0.4, 0.4, 0.4), center=(0.0, 0.0, -0.2))
    return dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock"))],
                    obstacles=[dc.Obstacle(dc.Mesh(*box))], frame_time=dt, frame_steps=1,
                    self_collision=True)
