"""Welding a mesh's coincident vertices (:meth:`diffcloth.Mesh.weld`): every group of
:func:`~diffcloth.mesh_checks.coincident_vertex_groups` merged into one vertex."""

from __future__ import annotations

import torch

from .mesh_checks import MeshError, coincident_vertex_groups
from .tensors import ITYPE

__all__ = ["weld"]


def _merged(t: torch.Tensor, keep: torch.Tensor, groups, rows: torch.Tensor) -> torch.Tensor:
    """Per-vertex data ``t`` (n, 3) of the kept vertices; each group's row (``rows``) is its
    representative's plus the mean offset of the group's vertices from it (exactly the
    representative's when they are equal)."""
    out = t[keep]
    shift = torch.stack([(t[torch.as_tensor(g)] - t[int(g[0])]).sum(0) / len(g) for g in groups])
    return out.index_put((rows,), out[rows] + shift)


def weld(mesh, tol: float | None = None):
    """A new mesh with each group of coincident vertices merged (see :meth:`Mesh.weld`)."""
    from .mesh import Mesh

    groups = coincident_vertex_groups(mesh.vertices, mesh.faces, tol)
    n = mesh.num_vertices
    new_index = torch.arange(n, dtype=ITYPE)
    for g in groups:
        new_index[torch.as_tensor(g)] = int(g[0])
    keep = new_index == torch.arange(n, dtype=ITYPE)  # representatives and lone vertices
    compact = torch.cumsum(keep.to(ITYPE), 0) - 1
    new_index = compact[new_index]
    faces = new_index[mesh.faces]
    repeated = ((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2])
                | (faces[:, 0] == faces[:, 2]))
    if repeated.any():
        i = int(torch.nonzero(repeated)[0, 0])
        raise MeshError(f"weld would make face {i} (vertices {mesh.faces[i].tolist()}) "
                        f"degenerate: two of its corners are coincident (within the weld "
                        "tolerance); pass a smaller tol or remesh it")
    face_uv = mesh.face_uv  # the material coordinates stay per corner (a seam keeps its sides)
    per_vertex = {}
    rows = compact[torch.as_tensor([int(g[0]) for g in groups], dtype=ITYPE)]
    for name, t in (("vertices", mesh.vertices), ("velocities", mesh.velocities),
                    ("plastic", mesh.plastic)):
        if t is None or not groups:
            per_vertex[name] = None if t is None else t.clone()
        else:
            per_vertex[name] = _merged(t, keep, groups, rows)
    try:
        return Mesh(per_vertex["vertices"], faces, face_uv=face_uv,
                    velocities=per_vertex["velocities"], plastic=per_vertex["plastic"])
    except MeshError as e:
        raise MeshError(f"weld would make an invalid mesh ({len(groups)} group(s) of coincident "
                        f"vertices merged): {e}") from e
