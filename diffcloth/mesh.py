"""Triangle meshes with material coordinates: topology, validation, grids and OBJ files.

A cloth mesh carries world positions ``vertices`` (n, 3) and material (rest-space) coordinates,
2-D and in meters. ArcSim meshes may have seams, so the canonical storage of material
coordinates is per face corner, ``face_uv`` (F, 3, 2); a per-vertex ``uv`` (n, 2) is accepted
and expanded. Obstacle meshes may have no material coordinates at all.

All positions and coordinates are float64 tensors, all index arrays int64 tensors.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

DTYPE = torch.float64
ITYPE = torch.int64

# A face whose area is below this fraction of the squared mesh size counts as degenerate.
_AREA_TOLERANCE = 1e-14

__all__ = ["Mesh", "MeshError", "grid", "grid_corners", "load_obj", "save_obj"]


class MeshError(ValueError):
    """A mesh is malformed: wrong shapes, bad indices, degenerate or non-manifold geometry."""


def _describe(x) -> str:
    if isinstance(x, torch.Tensor):
        return f"tensor of shape {tuple(x.shape)} and dtype {x.dtype}"
    if isinstance(x, np.ndarray):
        return f"array of shape {x.shape} and dtype {x.dtype}"
    return type(x).__name__


def _to_tensor(x, name: str, kind: str) -> torch.Tensor:
    """numpy arrays and sequences to a tensor (tensors pass through, keeping autograd)."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x)
    if isinstance(x, torch.Tensor):
        return x
    try:
        return torch.as_tensor(x)
    except (TypeError, ValueError, RuntimeError) as e:
        raise MeshError(f"{name} must be an array of {kind}, got {_describe(x)}") from e


def _as_float_tensor(x, name: str, trailing: tuple[int, ...]) -> torch.Tensor:
    """Convert to a float64 tensor of shape (N, *trailing), keeping autograd history."""
    x = _to_tensor(x, name, "numbers")
    if x.dtype == torch.bool or x.is_complex():
        raise MeshError(f"{name} must have a real floating dtype (float64), got {x.dtype}")
    expected = "(N, " + ", ".join(str(t) for t in trailing) + ")"
    if x.dim() != 1 + len(trailing) or tuple(x.shape[1:]) != trailing:
        raise MeshError(f"{name} must have shape {expected}, got {tuple(x.shape)}")
    return x.to(DTYPE)


def _as_index_tensor(x, name: str) -> torch.Tensor:
    x = _to_tensor(x, name, "integers")
    if x.dtype.is_floating_point or x.is_complex() or x.dtype == torch.bool:
        raise MeshError(f"{name} must have an integer dtype (int64), got {x.dtype}")
    if x.numel() == 0 and x.dim() == 1:
        x = x.reshape(0, 3)
    if x.dim() != 2 or x.shape[1] != 3:
        raise MeshError(f"{name} must have shape (F, 3), got {tuple(x.shape)}")
    return x.to(ITYPE)


def _triangle_areas_2d(corners: np.ndarray) -> np.ndarray:
    """Signed areas of (F, 3, 2) triangles."""
    d1 = corners[:, 1] - corners[:, 0]
    d2 = corners[:, 2] - corners[:, 0]
    return 0.5 * (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])


def _triangle_areas_3d(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned areas of the triangles ``faces`` of points ``x``."""
    p = x[faces]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def _extent_squared(points: np.ndarray) -> float:
    if len(points) == 0:
        return 0.0
    span = points.max(axis=0) - points.min(axis=0)
    return float(np.dot(span, span))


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
                self._check_indices()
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
        """Edges, hinges and boundary edges, computed together once (numpy on the CPU)."""
        if "topology" in self._cache:
            return self._cache["topology"]
        self._check_indices()
        f = self._faces.detach().cpu().numpy()
        nf = len(f)
        device = self._faces.device
        if nf == 0:
            empty2 = torch.zeros(0, 2, dtype=ITYPE, device=device)
            topo = dict(
                edges=empty2,
                hinges=torch.zeros(0, 4, dtype=ITYPE, device=device),
                hinge_faces=empty2.clone(),
                hinge_edges=torch.zeros(0, dtype=ITYPE, device=device),
                boundary_edges=empty2.clone(),
                edge_faces=empty2.clone(),
            )
            self._cache["topology"] = topo
            return topo
        # Half-edge k of face i runs from corner k to corner k+1; corner k+2 is opposite.
        src = f.reshape(-1)
        dst = f[:, [1, 2, 0]].reshape(-1)
        opp = f[:, [2, 0, 1]].reshape(-1)
        face_of = np.repeat(np.arange(nf), 3)
        key = np.stack([np.minimum(src, dst), np.maximum(src, dst)], axis=1)
        edges, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
        bad = np.nonzero(counts > 2)[0]
        if len(bad):
            e = bad[0]
            faces_here = np.unique(face_of[inverse == e]).tolist()
            raise MeshError(
                f"non-manifold edge {e} (vertices {edges[e].tolist()}): shared by "
                f"{counts[e]} faces {faces_here}, expected at most 2"
            )
        order = np.argsort(inverse, kind="stable")
        first = np.zeros(len(edges), dtype=np.int64)
        first[1:] = np.cumsum(counts)[:-1]
        h0 = order[first]  # first half-edge of every edge
        interior = np.nonzero(counts == 2)[0]
        ha = h0[interior]
        hb = order[first[interior] + 1]
        same = src[ha] == src[hb]
        if same.any():
            k = np.nonzero(same)[0][0]
            e = interior[k]
            raise MeshError(
                f"inconsistent orientation: faces {face_of[ha[k]]} and {face_of[hb[k]]} both "
                f"traverse edge {e} (vertices {edges[e].tolist()}) as {src[ha[k]]} -> "
                f"{dst[ha[k]]}, expected opposite directions"
            )
        # Face A traverses the hinge edge in ascending vertex order (x0 < x1).
        swap = src[ha] > dst[ha]
        ha, hb = np.where(swap, hb, ha), np.where(swap, ha, hb)
        hinges = np.stack([src[ha], dst[ha], opp[ha], opp[hb]], axis=1)
        hinge_faces = np.stack([face_of[ha], face_of[hb]], axis=1)
        edge_faces = np.full((len(edges), 2), -1, dtype=np.int64)
        edge_faces[:, 0] = face_of[h0]
        edge_faces[interior] = hinge_faces
        boundary = np.nonzero(counts == 1)[0]

        def t(a):
            return torch.as_tensor(np.ascontiguousarray(a), dtype=ITYPE, device=device)

        topo = dict(
            edges=t(edges),
            hinges=t(hinges.reshape(-1, 4)),
            hinge_faces=t(hinge_faces.reshape(-1, 2)),
            hinge_edges=t(interior),
            boundary_edges=t(edges[boundary].reshape(-1, 2)),
            edge_faces=t(edge_faces),
        )
        self._cache["topology"] = topo
        return topo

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

    def _check_indices(self) -> None:
        f = self._faces
        n = self.num_vertices
        if f.numel() == 0:
            return
        neg = (f < 0).any(dim=1)
        if neg.any():
            i = int(torch.nonzero(neg)[0, 0])
            raise MeshError(
                f"negative vertex index in face {i}: {f[i].tolist()}, expected indices in "
                f"[0, {n - 1}]"
            )
        big = (f >= n).any(dim=1)
        if big.any():
            i = int(torch.nonzero(big)[0, 0])
            raise MeshError(
                f"vertex index out of range in face {i}: {f[i].tolist()}, expected indices in "
                f"[0, {n - 1}] (n = {n} vertices)"
            )

    def validate(self) -> Mesh:
        """Check the mesh; raise :class:`MeshError` naming the first problem found.

        Checks: shapes and dtypes; NaN/Inf in vertices and material coordinates; negative or
        out-of-range indices; a vertex repeated within a face; duplicate faces (same vertex set);
        zero-area faces in material space (when it exists) and in world space (area below
        1e-14 times the squared bounding-box diagonal); non-manifold edges (more than 2 faces);
        inconsistent orientation; unreferenced vertices. Returns ``self``.
        """
        x = _as_float_tensor(self._vertices, "vertices", (3,))
        f = _as_index_tensor(self._faces, "faces")
        xn = x.detach().cpu().numpy()
        if not np.isfinite(xn).all():
            i = int(np.nonzero(~np.isfinite(xn).all(axis=1))[0][0])
            raise MeshError(f"vertices must be finite, vertex {i} is {xn[i].tolist()}")
        if self._uv is not None:
            uvn = self._uv.detach().cpu().numpy()
            if not np.isfinite(uvn).all():
                i = int(np.nonzero(~np.isfinite(uvn).all(axis=1))[0][0])
                raise MeshError(f"uv must be finite, vertex {i} has uv {uvn[i].tolist()}")
        if self._face_uv is not None:
            fuvn = self._face_uv.detach().cpu().numpy()
            if not np.isfinite(fuvn).all():
                i = int(np.nonzero(~np.isfinite(fuvn).all(axis=(1, 2)))[0][0])
                raise MeshError(f"face_uv must be finite, face {i} has {fuvn[i].tolist()}")
        self._check_indices()
        fn = f.cpu().numpy()
        if len(fn) == 0:
            if self.num_vertices:
                raise MeshError(
                    f"unreferenced vertex 0: the mesh has {self.num_vertices} vertices and no "
                    "faces"
                )
            return self
        rep = (fn[:, 0] == fn[:, 1]) | (fn[:, 1] == fn[:, 2]) | (fn[:, 0] == fn[:, 2])
        if rep.any():
            i = int(np.nonzero(rep)[0][0])
            raise MeshError(
                f"repeated vertex in face {i}: {fn[i].tolist()}, expected 3 distinct vertices"
            )
        key = np.sort(fn, axis=1)
        _, first, inv, counts = np.unique(
            key, axis=0, return_index=True, return_inverse=True, return_counts=True
        )
        inv = inv.reshape(-1)
        if (counts > 1).any():
            dup = np.nonzero(counts[inv] > 1)[0]
            i = int(first[inv[dup[0]]])
            j = int(dup[dup != i][0])
            raise MeshError(
                f"duplicate faces {i} and {j}: both use vertices {sorted(fn[i].tolist())}"
            )
        fuv = self.face_uv
        if fuv is not None:
            corners = fuv.detach().cpu().numpy()
            areas = np.abs(_triangle_areas_2d(corners))
            tol = _AREA_TOLERANCE * _extent_squared(corners.reshape(-1, 2))
            small = areas <= tol
            if small.any():
                i = int(np.nonzero(small)[0][0])
                raise MeshError(
                    f"zero-area face {i} in material space: area {areas[i]:.3g} m^2, expected "
                    f"above {tol:.3g} (uv {corners[i].tolist()})"
                )
        areas = _triangle_areas_3d(xn, fn)
        tol = _AREA_TOLERANCE * _extent_squared(xn)
        small = areas <= tol
        if small.any():
            i = int(np.nonzero(small)[0][0])
            raise MeshError(
                f"zero-area face {i} in world space: area {areas[i]:.3g} m^2, expected above "
                f"{tol:.3g} (vertices {fn[i].tolist()})"
            )
        self._topology()  # raises for non-manifold edges and inconsistent orientation
        used = np.zeros(self.num_vertices, dtype=bool)
        used[fn.reshape(-1)] = True
        if not used.all():
            i = int(np.nonzero(~used)[0][0])
            raise MeshError(
                f"unreferenced vertex {i}: not used by any face "
                f"({int((~used).sum())} unreferenced in all)"
            )
        return self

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


# --- OBJ files -----------------------------------------------------------------------------------


def _obj_index(token: str, count: int, what: str, where: str) -> int:
    try:
        k = int(token)
    except ValueError:
        raise MeshError(f"{where}: {what} index {token!r} is not an integer") from None
    if k > 0:
        idx = k - 1
    elif k < 0:
        idx = count + k  # OBJ relative index: -1 is the latest one
    else:
        raise MeshError(f"{where}: {what} index 0 is invalid (OBJ indices start at 1)")
    if not 0 <= idx < count:
        raise MeshError(
            f"{where}: {what} index {k} out of range, {count} defined so far"
        )
    return idx


def load_obj(path) -> Mesh:
    """Read a triangle mesh from a Wavefront OBJ file.

    Reads ``v x y z`` (meters), ``vt u v`` (material coordinates, meters) and ``f`` lines in the
    forms ``v``, ``v/vt``, ``v/vt/vn``, ``v//vn`` (negative relative indices allowed), and
    ArcSim's per-node lines, which follow their ``v`` line: ``nv x y z`` (velocity, m/s;
    ``Mesh.velocities``, zero for nodes without one) and ``ny x y z`` (plastic embedding,
    ``Mesh.plastic``; the position itself for nodes without one). Polygons are
    fan-triangulated; comments (``#``), blank lines and other statements (``vn``, ``o``,
    ``g``, ``s``, ``usemtl``, ArcSim's labels ...) are skipped. When every face has ``vt``
    indices the mesh gets per-corner material coordinates ``face_uv``; when none has, it
    has none (an obstacle).

    Raises:
        FileNotFoundError: the file does not exist.
        MeshError: a malformed line (with path and line number), faces mixing corners with
            and without ``vt``, or a mesh that fails :meth:`Mesh.validate`.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"OBJ file not found: '{path}'")
    verts: list[list[float]] = []
    node_v: dict[int, list[float]] = {}
    node_y: dict[int, list[float]] = {}
    tex: list[list[float]] = []
    faces: list[list[int]] = []
    fuv: list[list[int]] = []
    with_vt = without_vt = 0
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            tag, args = parts[0], parts[1:]
            where = f"{path}:{lineno}"
            if tag in ("v", "vt"):
                need = 3 if tag == "v" else 2
                if len(args) < need:
                    raise MeshError(
                        f"{where}: '{tag}' needs {need} numbers, got {len(args)}: {raw.strip()!r}"
                    )
                try:
                    nums = [float(a) for a in args[:need]]
                except ValueError:
                    raise MeshError(f"{where}: malformed '{tag}' line {raw.strip()!r}") from None
                (verts if tag == "v" else tex).append(nums)
            elif tag in ("nv", "ny"):
                if not verts:
                    raise MeshError(f"{where}: '{tag}' before any 'v' line")
                if len(args) < 3:
                    raise MeshError(
                        f"{where}: '{tag}' needs 3 numbers, got {len(args)}: {raw.strip()!r}"
                    )
                try:
                    nums = [float(a) for a in args[:3]]
                except ValueError:
                    raise MeshError(f"{where}: malformed '{tag}' line {raw.strip()!r}") from None
                if not all(math.isfinite(a) for a in nums):
                    raise MeshError(f"{where}: '{tag}' must be finite, got {raw.strip()!r}")
                (node_v if tag == "nv" else node_y)[len(verts) - 1] = nums
            elif tag == "f":
                if len(args) < 3:
                    raise MeshError(
                        f"{where}: a face needs at least 3 corners, got {len(args)}: "
                        f"{raw.strip()!r}"
                    )
                vi, ti = [], []
                for tok in args:
                    sub = tok.split("/")
                    if len(sub) > 3 or sub[0] == "":
                        raise MeshError(f"{where}: malformed face corner {tok!r}")
                    vi.append(_obj_index(sub[0], len(verts), "vertex", where))
                    if len(sub) >= 2 and sub[1] != "":
                        ti.append(_obj_index(sub[1], len(tex), "texture", where))
                if ti and len(ti) != len(vi):
                    raise MeshError(f"{where}: some corners of this face have vt, some do not")
                if ti:
                    with_vt += 1
                else:
                    without_vt += 1
                if with_vt and without_vt:
                    raise MeshError(
                        f"{where}: faces mix corners with and without texture (vt) indices; "
                        "expected all or none"
                    )
                for k in range(1, len(vi) - 1):
                    faces.append([vi[0], vi[k], vi[k + 1]])
                    if ti:
                        fuv.append([ti[0], ti[k], ti[k + 1]])
    v = torch.tensor(verts, dtype=DTYPE).reshape(-1, 3)
    f = torch.tensor(faces, dtype=ITYPE).reshape(-1, 3)
    velocities = plastic = None
    if node_v:
        velocities = torch.zeros_like(v)
        for i, nums in node_v.items():
            velocities[i] = torch.tensor(nums, dtype=DTYPE)
    if node_y:
        plastic = v.clone()
        for i, nums in node_y.items():
            plastic[i] = torch.tensor(nums, dtype=DTYPE)
    face_uv = None
    if with_vt:
        t = torch.tensor(tex, dtype=DTYPE).reshape(-1, 2)
        face_uv = t[torch.tensor(fuv, dtype=ITYPE)]
    try:
        return Mesh(v, f, face_uv=face_uv, velocities=velocities, plastic=plastic)
    except MeshError as e:
        raise MeshError(f"{path}: {e}") from e


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same float64


def save_obj(path, mesh: Mesh, vertices=None, velocities=None) -> None:
    """Write ``mesh`` to a Wavefront OBJ file (readable by ArcSim and :func:`load_obj`).

    Writes ``v`` lines (``vertices`` (n, 3) if given, else ``mesh.vertices``; meters, full
    float64 precision), each followed by ArcSim's ``ny`` line (``mesh.plastic``, when the mesh
    has one) and ``nv`` line (``velocities`` (n, 3) m/s if given, else ``mesh.velocities``,
    when there is one), ``vt`` lines for the distinct per-corner material coordinates (when
    the mesh has them) and ``f v/vt`` lines (1-based; ``f v`` without material coordinates).
    A state saved with its velocities is the start of a new simulation.
    """
    x = mesh.vertices if vertices is None else _as_float_tensor(vertices, "vertices", (3,))
    if x.shape[0] != mesh.num_vertices:
        raise MeshError(f"vertices must have shape ({mesh.num_vertices}, 3), got {tuple(x.shape)}")
    vel = (mesh.velocities if velocities is None
           else _as_float_tensor(velocities, "velocities", (3,)))
    if vel is not None and vel.shape[0] != mesh.num_vertices:
        raise MeshError(
            f"velocities must have shape ({mesh.num_vertices}, 3), got {tuple(vel.shape)}")
    xn = x.detach().cpu().numpy()
    yn = None if mesh.plastic is None else mesh.plastic.detach().cpu().numpy()
    vn = None if vel is None else vel.detach().cpu().numpy()
    fn = mesh.faces.detach().cpu().numpy()
    lines = [f"# diffcloth mesh: {mesh.num_vertices} vertices, {mesh.num_faces} faces"]
    for i, p in enumerate(xn):
        lines.append(f"v {_fmt(p[0])} {_fmt(p[1])} {_fmt(p[2])}")
        if yn is not None:
            lines.append(f"ny {_fmt(yn[i, 0])} {_fmt(yn[i, 1])} {_fmt(yn[i, 2])}")
        if vn is not None:
            lines.append(f"nv {_fmt(vn[i, 0])} {_fmt(vn[i, 1])} {_fmt(vn[i, 2])}")
    if mesh.has_material_coords:
        corners = mesh.face_uv.detach().cpu().numpy().reshape(-1, 2)
        uniq, inv = np.unique(corners, axis=0, return_inverse=True)
        inv = inv.reshape(-1, 3)
        lines += [f"vt {_fmt(t[0])} {_fmt(t[1])}" for t in uniq]
        for face, tf in zip(fn, inv):
            lines.append("f " + " ".join(f"{a + 1}/{b + 1}" for a, b in zip(face, tf)))
    else:
        lines += ["f " + " ".join(str(a + 1) for a in face) for face in fn]
    tmp = Path(str(path) + ".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    os.replace(tmp, path)
