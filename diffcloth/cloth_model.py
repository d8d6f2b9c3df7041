"""The static data of a scene's cloths (:class:`ClothModel`): merged mesh, rest shape, hinges,
material indices and the proximity topology, registered once with the C++ step."""

from __future__ import annotations

import math
import weakref

import torch

from . import ops
from .mesh_checks import coincident_tolerance
from .scene import Scene
from .seams import alias_map
from .tensors import DTYPE

__all__ = ["ClothModel"]


def _rest_data(face_uv: torch.Tensor):
    """Inverse rest matrices ``(F, 2, 2)`` and rest areas ``(F,)`` from ``(F, 3, 2)`` uv."""
    dm = torch.stack([face_uv[:, 1] - face_uv[:, 0], face_uv[:, 2] - face_uv[:, 0]], dim=2)
    det = dm[:, 0, 0] * dm[:, 1, 1] - dm[:, 0, 1] * dm[:, 1, 0]
    # row-major, as the step ops read it (linalg.inv's result is column-major: each step would
    # copy it)
    return torch.linalg.inv(dm).contiguous(), det.abs() / 2


def _fold_direction(du: torch.Tensor) -> torch.Tensor:
    """Edge direction in material space folded into [0, 90] degrees, in units of 45 degrees."""
    a = torch.atan2(du[:, 1], du[:, 0]).abs() * (4 / math.pi)  # [0, 4]
    a = torch.where(a > 2, 4 - a, a)
    return a


class ClothModel:
    """Static data of a scene's cloths, merged into one mesh (one material per cloth).

    Attributes (all tensors float64 / int64):
        x0, v0: ``(n, 3)`` initial positions and velocities.
        faces ``(F, 3)``, face_material ``(F,)``, dm_inv ``(F, 2, 2)``, face_area ``(F,)`` m^2.
        hinges ``(H, 4)``, hinge_material ``(H, 2)``, hinge_data ``(H, 4)``:
            ``l^2 / (4 (aA + aB))``, ``l / (10 (aA + aB))``, direction bias, rest angle.
        vertex_offsets: first vertex of each cloth (list of ints), plus the total.
        edges ``(E, 2)`` of the merged mesh.
        seams: the groups of coincident vertices that share no edge of each cloth's mesh
            (:meth:`Mesh.coincident_vertices`, merged indices): a list of ``(k,)`` tensors.
        aliases: ``(n,)`` int64, each vertex's representative (the first of its seam group,
            itself when in none), :func:`diffcloth.seams.alias_map`; None without seams.
        alias_tolerance: the distance (m) within which a seam's vertices still touch (the
            smallest of the cloths' coincidence tolerances).
    """

    def __init__(self, scene: Scene):
        if not scene.cloths:
            raise ValueError("the scene has no cloth")
        xs, vs, faces, fmat, fuv, hinges, hmat, hdata = [], [], [], [], [], [], [], []
        edges, seams, tolerances = [], [], []
        offset = 0
        self.vertex_offsets = []
        for ci, cloth in enumerate(scene.cloths):
            mesh = cloth.mesh
            mesh.validate()
            face_uv = mesh.require_material_coords()
            x = cloth.transform.apply(mesh.vertices.detach())
            n = x.shape[0]
            if cloth.velocity is None:
                # A mesh read from a saved frame carries its node velocities (nv lines).
                v = (torch.zeros_like(x) if mesh.velocities is None
                     else mesh.velocities.clone() @ cloth.transform.rotation_matrix().T)
            else:
                v = torch.as_tensor(cloth.velocity, dtype=DTYPE).expand(n, 3).clone()
            xs.append(x)
            vs.append(v)
            faces.append(mesh.faces + offset)
            fmat.append(torch.full((mesh.num_faces,), ci, dtype=torch.long))
            fuv.append(face_uv.detach())
            h = mesh.hinges
            hinges.append(h + offset)
            hmat.append(torch.full((h.shape[0], 2), ci, dtype=torch.long))
            _, area = _rest_data(face_uv.detach())
            hd = _hinge_data(mesh, face_uv.detach(), area)
            if mesh.plastic is not None and h.shape[0]:
                # Rest angles: the dihedral angles of the plastic embedding (ArcSim's ny).
                hd[:, 3] = _dihedral_angles(cloth.transform.apply(mesh.plastic)[h])
            hdata.append(hd)
            edges.append(mesh.edges + offset)
            groups = mesh.coincident_vertices()
            if groups:
                seams += [g + offset for g in groups]
                tolerances.append(coincident_tolerance(x, mesh.faces))
            self.vertex_offsets.append(offset)
            offset += n
        self.vertex_offsets.append(offset)
        self.num_vertices = offset
        self.x0 = torch.cat(xs)
        self.v0 = torch.cat(vs)
        self.faces = torch.cat(faces).contiguous()
        self.face_material = torch.cat(fmat)
        self.face_uv = torch.cat(fuv)
        self.dm_inv, self.face_area = _rest_data(self.face_uv)
        self.hinges = torch.cat(hinges).contiguous()
        self.hinge_material = torch.cat(hmat)
        self.edges = torch.cat(edges)
        self.hinge_data = torch.cat(hdata)
        self.seams = seams
        self.aliases = alias_map(offset, seams)
        self.alias_tolerance = min(tolerances, default=0.0)
        self._proximity_topology()
        self.topology_key = ops.new_topology_key()
        weakref.finalize(self, ops.release_topology, self.topology_key)
        self._kept_masses = None  # (densities, vertex masses) of the last masses without grad

    def vertex_masses(self, density: torch.Tensor) -> torch.Tensor:
        """``(n,)`` lumped vertex masses (kg): a third of each face's mass (``density`` ``(M,)``
        kg/m^2 per material, times the face's rest area) on each of its vertices.
        Differentiable in ``density`` where it requires grad; otherwise the masses of the last
        densities seen are reused while they are equal (a shared tensor: do not modify it in
        place)."""
        tracked = torch.is_grad_enabled() and density.requires_grad
        kept = self._kept_masses
        if not tracked and kept is not None and torch.equal(kept[0], density.detach()):
            return kept[1]
        face_mass = density[self.face_material] * self.face_area / 3
        masses = torch.zeros(self.num_vertices, dtype=DTYPE).index_add_(
            0, self.faces.reshape(-1), face_mass.repeat_interleave(3))
        if not tracked:
            self._kept_masses = (density.detach().clone(), masses)
        return masses

    def _proximity_topology(self):
        """Edges as ArcSim holds them (:func:`arcsim_edges`) and the areas of vertices and
        edges (a third of their adjacent rest faces), for the proximity detection."""
        self.proximity_edges, self.proximity_edge_faces = arcsim_edges(self.faces)
        third = self.face_area / 3
        self.vertex_area = torch.zeros(self.num_vertices, dtype=DTYPE).index_add_(
            0, self.faces.reshape(-1), third.repeat_interleave(3))
        ef = self.proximity_edge_faces
        self.edge_area = torch.where(ef >= 0, third[ef.clamp(min=0)],
                                     torch.zeros((), dtype=DTYPE)).sum(1)


def arcsim_edges(faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The edges of a triangle mesh ``faces (F, 3)`` as ArcSim holds them: ``(E, 2)`` oriented
    as in the first face that holds each, and ``(E, 2)`` the face running along it and the
    other (-1 on the boundary)."""
    index: dict[tuple[int, int], int] = {}
    edges: list[list[int]] = []
    edge_faces: list[list[int]] = []
    for f, (a, b, c) in enumerate(faces.tolist()):
        for p, q in ((a, b), (b, c), (c, a)):
            key = (p, q) if p < q else (q, p)
            e = index.get(key)
            if e is None:
                index[key] = len(edges)
                edges.append([p, q])
                edge_faces.append([f, -1])
            elif edges[e][0] == p:
                edge_faces[e][0] = f
            else:
                edge_faces[e][1] = f
    return (torch.tensor(edges, dtype=torch.long).reshape(-1, 2),
            torch.tensor(edge_faces, dtype=torch.long).reshape(-1, 2))


def _dihedral_angles(X: torch.Tensor) -> torch.Tensor:
    """Signed dihedral angles ``(H,)`` of hinges ``(H, 4, 3)`` in the step's convention (edge
    x0 x1, x2 in face A = (x0, x1, x2), x3 in face B = (x1, x0, x3))."""
    x0, x1, x2, x3 = X.unbind(1)
    e = x1 - x0
    nA = torch.linalg.cross(e, x2 - x0)
    nB = torch.linalg.cross(x3 - x0, e)
    sin_part = (torch.linalg.cross(nA, nB) * e).sum(1) / e.norm(dim=1)
    return torch.atan2(sin_part, (nA * nB).sum(1))


def _hinge_data(mesh, face_uv: torch.Tensor, face_area: torch.Tensor) -> torch.Tensor:
    """``(H, 4)`` per-hinge constants of one mesh (local indices)."""
    hinges, hinge_faces = mesh.hinges, mesh.hinge_faces
    if hinges.shape[0] == 0:
        return torch.zeros((0, 4), dtype=DTYPE)
    fa, fb = hinge_faces[:, 0], hinge_faces[:, 1]
    corners = mesh.faces[fa]  # (H, 3)
    c0 = (corners == hinges[:, :1]).to(torch.int8).argmax(dim=1)
    c1 = (corners == hinges[:, 1:2]).to(torch.int8).argmax(dim=1)
    du = face_uv[fa, c1] - face_uv[fa, c0]  # rest edge in material space
    length = du.norm(dim=1)
    area = face_area[fa] + face_area[fb]
    return torch.stack([length**2 / (4 * area), length / (10 * area), _fold_direction(du),
                        torch.zeros_like(length)], dim=1)
