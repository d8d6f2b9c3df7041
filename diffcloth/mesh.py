"""Triangle meshes with material coordinates: the :class:`Mesh` and cloth grids.

A cloth mesh carries world positions ``vertices`` (n, 3) and material (rest-space) coordinates,
2-D and in meters. ArcSim meshes may have seams, so the canonical storage of material
coordinates is per face corner, ``face_uv`` (F, 3, 2); a per-vertex ``uv`` (n, 2) is accepted
and expanded. Obstacle meshes may have no material coordinates at all.

All positions and coordinates are float64 tensors, all index arrays int64 tensors.
"""

from __future__ import annotations

import math

import torch

from .mesh_checks import (
    MeshError,
    _as_float_tensor,
    _as_index_tensor,
    check_indices,
    coincident_vertex_groups,
    edge_topology,
    validate_mesh,
)
from .tensors import DTYPE, ITYPE

__all__ = ["Mesh", "MeshError", "grid", "grid_corners"]


class Mesh:
    """A triangle mesh: world positions, faces, optional material coordinates, cached topology.

    Args:
        vertices: ``(n, 3)`` world positions in meters, converted to float64 (autograd history
            is kept, so positions may require grad).
        faces: ``(F, 3)`` vertex indices, any integer dtype, stored as int64. Faces should be
            counter-clockwise in material space and consistently oriented.
        uv: optional ``(n, 2)`` per-vertex material coordinates in meters.
        face_uv: optional ``(F, 3, 2)`` per-corner material coordinates in meters (allows
            seams). When only ``uv`` is given, ``face_uv = uv[faces]``. When both are given,
            ``face_uv`` is the canonical one.
        velocities: optional ``(n, 3)`` node velocities in m/s (ArcSim's ``nv`` lines), the
            initial velocity of a cloth made from this mesh.
        plastic: optional ``(n, 3)`` plastic embedding (ArcSim's ``ny`` lines): the rest shape
            in world space, whose dihedral angles are the hinges' rest angles.
        validate: run :meth:`validate` (default True).

    Raises:
        MeshError: for wrong shapes or dtypes (always), and for any problem :meth:`validate`
            finds when ``validate`` is True.

    Topology (``edges``, ``hinges``, ...) is computed on first access and cached; copies made
    by :meth:`with_vertices` share it.
    """

    def __init__(self, vertices, faces, uv=None, face_uv=None, validate: bool = True,
                 velocities=None, plastic=None):
        self._vertices = _as_float_tensor(vertices, "vertices", (3,))
        self._faces = _as_index_tensor(faces, "faces")
        self._velocities = self._per_vertex(velocities, "velocities")
        self._plastic = self._per_vertex(plastic, "plastic")
        self._uv = None if uv is None else _as_float_tensor(uv, "uv", (2,))
        if self._uv is not None and self._uv.shape[0] != self._vertices.shape[0]:
            raise MeshError(
                f"uv must have shape ({self._vertices.shape[0]}, 2) to match vertices, "
                f"got {tuple(self._uv.shape)}"
            )
        if face_uv is not None:
            self._face_uv = _as_float_tensor(face_uv, "face_uv", (3, 2))
            if self._face_uv.shape[0] != self._faces.shape[0]:
                raise MeshError(
                    f"face_uv must have shape ({self._faces.shape[0]}, 3, 2) to match faces, "
                    f"got {tuple(self._face_uv.shape)}"
                )
        else:
            self._face_uv = None
        self._cache: dict = {}
        if validate:
            self.validate()

    def _per_vertex(self, value, name: str) -> torch.Tensor | None:
        if value is None:
            return None
        t = _as_float_tensor(value, name, (3,)).detach()
        if t.shape[0] != self._vertices.shape[0]:
            raise MeshError(f"{name} must have shape ({self._vertices.shape[0]}, 3) to match "
                            f"vertices, got {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise MeshError(f"{name} contains NaN or Inf")
        return t

    # --- basic data ----------------------------------------------------------------------------

    @property
    def velocities(self) -> torch.Tensor | None:
        """``(n, 3)`` float64 node velocities (m/s) read from ``nv`` lines, or None."""
        return self._velocities

    @property
    def plastic(self) -> torch.Tensor | None:
        """``(n, 3)`` float64 plastic embedding (the rest shape in world space, ``ny``), or
        None (then the rest shape is flat)."""
        return self._plastic

    @property
    def vertices(self) -> torch.Tensor:
        """``(n, 3)`` float64 world positions, meters."""
        return self._vertices

    @property
    def faces(self) -> torch.Tensor:
        """``(F, 3)`` int64 vertex indices."""
        return self._faces

    @property
    def face_uv(self) -> torch.Tensor | None:
        """``(F, 3, 2)`` float64 material coordinates per face corner (meters), or None."""
        if self._face_uv is None and self._uv is not None:
            if "face_uv" not in self._cache:
                check_indices(self._faces, self.num_vertices)
                self._cache["face_uv"] = self._uv[self._faces]
            return self._cache["face_uv"]
        return self._face_uv

    @property
    def uv(self) -> torch.Tensor | None:
        """``(n, 2)`` float64 per-vertex material coordinates (meters), or None.

        Available when given, or when ``face_uv`` assigns every vertex a single coordinate (no
        seams). A mesh with seams has only ``face_uv``.
        """
        if self._uv is not None:
            return self._uv
        if self._face_uv is None:
            return None
        if "uv" not in self._cache:
            self._cache["uv"] = self._per_vertex_uv()
        return self._cache["uv"]

    def _per_vertex_uv(self) -> torch.Tensor | None:
        n = self.num_vertices
        corners = self._face_uv.reshape(-1, 2)
        idx = self._faces.reshape(-1)
        uv = torch.zeros(n, 2, dtype=DTYPE, device=corners.device)
        uv = uv.index_copy(0, idx, corners)  # one corner per vertex wins
        if not torch.equal(uv[idx].detach(), corners.detach()):
            return None
        return uv

    @property
    def has_material_coords(self) -> bool:
        """True when the mesh has material coordinates (required for cloth)."""
        return self._face_uv is not None or self._uv is not None

    @property
    def has_seams(self) -> bool:
        """True when some vertex has different material coordinates in different faces."""
        return self.has_material_coords and self.uv is None

    @property
    def num_vertices(self) -> int:
        """Number of vertices n."""
        return int(self._vertices.shape[0])

    @property
    def num_faces(self) -> int:
        """Number of faces F."""
        return int(self._faces.shape[0])

    def __repr__(self) -> str:
        return (
            f"Mesh(num_vertices={self.num_vertices}, num_faces={self.num_faces}, "
            f"has_material_coords={self.has_material_coords})"
        )

    # --- derived quantities --------------------------------------------------------------------

    @property
    def rest_areas(self) -> torch.Tensor:
        """``(F,)`` float64 rest areas from ``face_uv``, m^2, positive (absolute values).

        Raises MeshError when the mesh has no material coordinates. Differentiable with
        respect to ``face_uv``.
        """
        if "rest_areas" not in self._cache:
            fuv = self.require_material_coords()
            d1 = fuv[:, 1] - fuv[:, 0]
            d2 = fuv[:, 2] - fuv[:, 0]
            self._cache["rest_areas"] = 0.5 * (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]).abs()
        return self._cache["rest_areas"]

    def world_areas(self, vertices: torch.Tensor | None = None) -> torch.Tensor:
        """``(F,)`` float64 world-space face areas (m^2) of ``vertices`` (default: the mesh's)."""
        x = self._vertices if vertices is None else vertices
        p = x[self._faces]
        return 0.5 * torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], dim=1).norm(dim=1)

    def _topology(self) -> dict:
        """Edges, hinges and boundary edges, computed together once and cached."""
        if "topology" not in self._cache:
            check_indices(self._faces, self.num_vertices)
            self._cache["topology"] = edge_topology(self._faces)
        return self._cache["topology"]

    @property
    def edges(self) -> torch.Tensor:
        """``(E, 2)`` int64 unique edges, each row ascending, rows lexicographically sorted."""
        return self._topology()["edges"]

    @property
    def edge_faces(self) -> torch.Tensor:
        """``(E, 2)`` int64 faces adjacent to each edge of :attr:`edges`; -1 where missing.

        For interior edges the order is that of :attr:`hinge_faces`.
        """
        return self._topology()["edge_faces"]

    @property
    def hinges(self) -> torch.Tensor:
        """``(H, 4)`` int64 interior edges as ``[x0, x1, x2, x3]``.

        Face A = ``hinge_faces[h, 0]`` traverses the edge x0 -> x1 in its cyclic vertex order
        and has opposite vertex x2; face B = ``hinge_faces[h, 1]`` traverses it x1 -> x0 and
        has opposite vertex x3. Rows follow the order of :attr:`edges` (``hinge_edges``), and
        x0 < x1.
        """
        return self._topology()["hinges"]

    @property
    def hinge_faces(self) -> torch.Tensor:
        """``(H, 2)`` int64 faces (A, B) of each hinge; see :attr:`hinges`."""
        return self._topology()["hinge_faces"]

    @property
    def hinge_edges(self) -> torch.Tensor:
        """``(H,)`` int64 index into :attr:`edges` of each hinge."""
        return self._topology()["hinge_edges"]

    @property
    def boundary_edges(self) -> torch.Tensor:
        """``(B, 2)`` int64 edges with one adjacent face, rows ascending and sorted like edges."""
        return self._topology()["boundary_edges"]

    # --- validation ----------------------------------------------------------------------------

    def require_material_coords(self) -> torch.Tensor:
        """Return ``face_uv`` (F, 3, 2); raise MeshError "missing material coordinates" if none.

        Cloth needs material coordinates; obstacles do not.
        """
        fuv = self.face_uv
        if fuv is None:
            raise MeshError(
                "missing material coordinates: a cloth mesh needs uv (n, 2) or face_uv "
                "(F, 3, 2) (OBJ 'vt' lines), got none"
            )
        return fuv

    def validate(self) -> Mesh:
        """Check the mesh; raise :class:`MeshError` naming the first problem found.

        Checks: shapes and dtypes; NaN/Inf in vertices and material coordinates; negative or
        out-of-range indices; a vertex repeated within a face; duplicate faces (same vertex set);
        zero-area faces in material space (when it exists) and in world space (area below
        1e-14 times the squared bounding-box diagonal); non-manifold edges (more than 2 faces);
        inconsistent orientation; unreferenced vertices. Returns ``self``.
        """
        validate_mesh(self)
        return self

    # --- seams ---------------------------------------------------------------------------------

    def coincident_vertices(self, tol: float | None = None) -> list[torch.Tensor]:
        """Groups of vertices at the same position that share no edge: the two (or more) sides
        of a seam left unwelded, a duplicated rim (what pattern tools export before welding).

        ``tol`` (m): the largest distance between two vertices of a group; default 1e-9 times
        the mean edge length. Returns a list of sorted ``(k,)`` int64 tensors, ``k >= 2``,
        ordered by their first vertex (empty for a mesh without seams). A simulator keeps the
        sides apart as one vertex for collisions only (docs/contact.md, "Seams"); :meth:`weld`
        merges them.
        """
        return [torch.as_tensor(g, dtype=ITYPE)
                for g in coincident_vertex_groups(self._vertices, self._faces, tol)]

    def weld(self, tol: float | None = None) -> Mesh:
        """A new mesh with each group of :meth:`coincident_vertices` merged into one vertex.

        The merged vertex takes the group's first index (the others removed, the later
        vertices renumbered down, faces renumbered); its position, velocity and plastic
        embedding are the group's mean (exactly the shared value when they agree; autograd
        flows through the positions). The material coordinates stay per face corner
        (``face_uv``, an OBJ's ``vt``): a welded seam keeps both panels' coordinates, now a
        seam of the material space only (:attr:`has_seams`). A mesh without coincident
        vertices comes back as an equal copy, so welding twice is welding once.

        Raises:
            MeshError: when merging would make a face degenerate (two of its corners within
                ``tol``), a non-manifold edge (three panels sewn along one edge), duplicate
                faces (a doubled layer), an inconsistently oriented seam (one panel flipped)
                or any other invalid mesh; the message names the face or edge.
        """
        from .mesh_weld import weld

        return weld(self, tol)

    # --- copies --------------------------------------------------------------------------------

    def with_vertices(self, vertices) -> Mesh:
        """A copy with new ``(n, 3)`` world positions (float64, meters), sharing the topology.

        ``vertices`` may require grad; it is stored as given (converted to float64).
        """
        x = _as_float_tensor(vertices, "vertices", (3,))
        if x.shape[0] != self.num_vertices:
            raise MeshError(
                f"vertices must have shape ({self.num_vertices}, 3), got {tuple(x.shape)}"
            )
        out = Mesh.__new__(Mesh)
        out._vertices = x
        out._faces = self._faces
        out._uv = self._uv
        out._face_uv = self._face_uv
        out._velocities = self._velocities
        out._plastic = self._plastic
        # Topology and rest quantities do not depend on positions.
        out._cache = dict(self._cache)
        return out

    def copy(self) -> Mesh:
        """A copy with cloned (detached) tensors and a fresh cache."""

        def c(t):
            return None if t is None else t.detach().clone()

        out = Mesh.__new__(Mesh)
        out._vertices = c(self._vertices)
        out._faces = c(self._faces)
        out._uv = c(self._uv)
        out._face_uv = c(self._face_uv)
        out._velocities = c(self._velocities)
        out._plastic = c(self._plastic)
        out._cache = {}
        return out

    def scaled_material(self, scale: float) -> Mesh:
        """A copy whose material coordinates are multiplied by ``scale`` (positions unchanged)."""
        out = self.copy()
        if out._uv is not None:
            out._uv = out._uv * scale
        if out._face_uv is not None:
            out._face_uv = out._face_uv * scale
        return out


# --- grids ---------------------------------------------------------------------------------------


def grid(
    nx: int,
    ny: int,
    size=1.0,
    plane: str = "xy",
    origin=(0.0, 0.0, 0.0),
    diagonal: str = "alternate",
) -> Mesh:
    """A rectangular cloth of ``nx`` x ``ny`` cells, two triangles per cell.

    Args:
        nx, ny: number of cells along u and v (positive ints).
        size: side lengths in meters, a float (square) or ``(sx, sy)``.
        plane: ``"xy"`` puts u on x and v on y (z = 0, normals +z); ``"xz"`` puts u on x and v
            on z (y = 0, normals -y).
        origin: ``(3,)`` offset in meters added to every position.
        diagonal: ``"alternate"`` alternates the split direction cell by cell (criss-cross);
            ``"same"`` splits every cell along the (i, j)-(i+1, j+1) diagonal.

    Returns:
        A :class:`Mesh` with ``(nx+1)*(ny+1)`` vertices; vertex ``(i, j)`` has index
        ``j*(nx+1) + i`` and uv ``(i*sx/nx, j*sy/ny)``; ``2*nx*ny`` faces counter-clockwise
        in uv.
    """
    for name, v in (("nx", nx), ("ny", ny)):
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    nx, ny = int(nx), int(ny)
    if isinstance(size, (int, float)):
        sx = sy = float(size)
    else:
        s = tuple(float(c) for c in size)
        if len(s) != 2:
            raise ValueError(f"size must be a float or (sx, sy), got {size!r}")
        sx, sy = s
    if not (sx > 0 and sy > 0 and math.isfinite(sx) and math.isfinite(sy)):
        raise ValueError(f"size must be positive and finite, got {(sx, sy)}")
    if plane not in ("xy", "xz"):
        raise ValueError(f"plane must be 'xy' or 'xz', got {plane!r}")
    if diagonal not in ("alternate", "same"):
        raise ValueError(f"diagonal must be 'alternate' or 'same', got {diagonal!r}")
    org = torch.as_tensor(origin, dtype=DTYPE)
    if org.shape != (3,):
        raise ValueError(f"origin must have shape (3,), got {tuple(org.shape)}")

    i = torch.arange(nx + 1, dtype=DTYPE)
    j = torch.arange(ny + 1, dtype=DTYPE)
    jj, ii = torch.meshgrid(j, i, indexing="ij")  # row-major over j, so index j*(nx+1)+i
    u = (ii * (sx / nx)).reshape(-1)
    v = (jj * (sy / ny)).reshape(-1)
    zero = torch.zeros_like(u)
    if plane == "xy":
        x = torch.stack([u, v, zero], dim=1)
    else:
        x = torch.stack([u, zero, v], dim=1)
    x = x + org
    uv = torch.stack([u, v], dim=1)

    ci = torch.arange(nx).repeat(ny)
    cj = torch.arange(ny).repeat_interleave(nx)
    a = cj * (nx + 1) + ci
    b = a + 1
    c = a + nx + 2
    d = a + nx + 1
    main = torch.ones(nx * ny, dtype=torch.bool)
    if diagonal == "alternate":
        main = (ci + cj) % 2 == 0
    # Split along a-c: (a, b, c), (a, c, d); along b-d: (a, b, d), (b, c, d).
    f1 = torch.where(main[:, None], torch.stack([a, b, c], 1), torch.stack([a, b, d], 1))
    f2 = torch.where(main[:, None], torch.stack([a, c, d], 1), torch.stack([b, c, d], 1))
    faces = torch.stack([f1, f2], dim=1).reshape(-1, 3).to(ITYPE)
    return Mesh(x, faces, uv=uv)


def grid_corners(nx: int, ny: int) -> dict[str, int]:
    """Vertex indices of the corners of :func:`grid` ``(nx, ny)``.

    Keys ``"bottom_left"`` (i=0, j=0), ``"bottom_right"`` (i=nx, j=0), ``"top_left"``
    (i=0, j=ny), ``"top_right"`` (i=nx, j=ny).
    """
    for name, v in (("nx", nx), ("ny", ny)):
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    w = int(nx) + 1
    return {
        "bottom_left": 0,
        "bottom_right": int(nx),
        "top_left": int(ny) * w,
        "top_right": int(ny) * w + int(nx),
    }
