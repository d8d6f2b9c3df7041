"""Checks and conversions of mesh data: dtypes and shapes, indices, edge topology (edges,
hinges, boundaries; manifoldness and orientation) and the full validation of a mesh."""

from __future__ import annotations

import math

import numpy as np
import torch

from .tensors import DTYPE, ITYPE

# A face whose area is below this fraction of the squared mesh size counts as degenerate.
_AREA_TOLERANCE = 1e-14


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


def edge_topology(faces: torch.Tensor) -> dict:
    """Edges, hinges, boundary edges and edge faces of ``faces`` (F, 3), computed together
    (numpy on the CPU); raises :class:`MeshError` for non-manifold edges and inconsistent
    orientation."""
    f = faces.detach().cpu().numpy()
    nf = len(f)
    device = faces.device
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
    return topo


def check_indices(f: torch.Tensor, n: int) -> None:
    """Raise :class:`MeshError` for a negative or out-of-range vertex index in faces ``f``."""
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


def _check_areas(areas: np.ndarray, points: np.ndarray, space: str, where) -> None:
    """Raise for the first face whose area is at most 1e-14 times the squared extent of
    ``points``; ``where(i)`` describes face i."""
    tol = _AREA_TOLERANCE * _extent_squared(points)
    small = np.nonzero(areas <= tol)[0]
    if len(small):
        i = int(small[0])
        raise MeshError(f"zero-area face {i} in {space}: area {areas[i]:.3g} m^2, expected "
                        f"above {tol:.3g} ({where(i)})")


# Limits of the model's geometry in metres (see check_coordinates).
MAX_COORDINATE = 1e9
MIN_EXTENT = 1e-6
MIN_RELATIVE_EDGE = 1e-8
# Rest faces whose area is below this fraction of their longest edge squared are slivers
# (an equilateral triangle has 0.433): their stiffness outgrows float64's precision.
MIN_SLIVER_RATIO = 1e-8


def check_coordinates(x: np.ndarray, faces: np.ndarray, what: str = "the mesh") -> None:
    """Raise :class:`MeshError` unless the points ``x`` of ``faces`` are of a size and at a
    distance from the origin that float64 resolves: every coordinate within 1e9 m, the mesh
    at least 1e-6 m across, and its shortest edge at least 1e-8 of the largest coordinate."""
    if len(x) == 0:
        return
    far = float(np.abs(x).max())
    if far > MAX_COORDINATE:
        raise MeshError(f"{what} has vertex coordinates up to {far:.3g} m, expected within "
                        f"{MAX_COORDINATE:.0e} m of the origin (the model works in metres)")
    extent = math.sqrt(_extent_squared(x))
    if extent < MIN_EXTENT:
        raise MeshError(f"{what} is {extent:.3g} m across, expected at least {MIN_EXTENT:.0e} m "
                        "(the model works in metres)")
    if len(faces):
        p = x[faces]
        edges = np.linalg.norm(p - p[:, [1, 2, 0]], axis=2)
        shortest = float(edges.min())
        if 0 < shortest < MIN_RELATIVE_EDGE * far:
            raise MeshError(f"{what} lies {far:.3g} m from the origin, where float64 cannot "
                            f"resolve its shortest edge ({shortest:.3g} m, below "
                            f"{MIN_RELATIVE_EDGE:.0e} of the distance); move it nearer the "
                            "origin")


def _check_slivers(corners: np.ndarray, space: str) -> None:
    """Raise for the first triangle of ``corners`` (F, 3, 2) whose area is below
    MIN_SLIVER_RATIO of its longest edge squared."""
    d = corners - corners[:, [1, 2, 0]]
    longest2 = (d**2).sum(-1).max(1)
    ratio = np.abs(_triangle_areas_2d(corners)) / np.where(longest2 > 0, longest2, 1.0)
    bad = np.nonzero(ratio < MIN_SLIVER_RATIO)[0]
    if len(bad):
        i = int(bad[0])
        raise MeshError(f"sliver face {i} in {space}: its area is {ratio[i]:.3g} of its longest "
                        f"edge squared, expected at least {MIN_SLIVER_RATIO:.0e} (angles this "
                        "close to 0 or 180 degrees make its stretching stiffness exceed what "
                        f"float64 resolves; remesh it) (uv {corners[i].tolist()})")


def validate_mesh(mesh) -> None:
    """Check the mesh; raise :class:`MeshError` naming the first problem found.

    Checks: shapes and dtypes; NaN/Inf in vertices and material coordinates; negative or
    out-of-range indices; a vertex repeated within a face; duplicate faces (same vertex set);
    zero-area faces in material space (when it exists) and in world space (area below
    1e-14 times the squared bounding-box diagonal); non-manifold edges (more than 2 faces);
    inconsistent orientation; unreferenced vertices.
    """
    x = _as_float_tensor(mesh.vertices, "vertices", (3,))
    f = _as_index_tensor(mesh.faces, "faces")
    xn = x.detach().cpu().numpy()
    if not np.isfinite(xn).all():
        i = int(np.nonzero(~np.isfinite(xn).all(axis=1))[0][0])
        raise MeshError(f"vertices must be finite, vertex {i} is {xn[i].tolist()}")
    if mesh._uv is not None:
        uvn = mesh._uv.detach().cpu().numpy()
        if not np.isfinite(uvn).all():
            i = int(np.nonzero(~np.isfinite(uvn).all(axis=1))[0][0])
            raise MeshError(f"uv must be finite, vertex {i} has uv {uvn[i].tolist()}")
    if mesh._face_uv is not None:
        fuvn = mesh._face_uv.detach().cpu().numpy()
        if not np.isfinite(fuvn).all():
            i = int(np.nonzero(~np.isfinite(fuvn).all(axis=(1, 2)))[0][0])
            raise MeshError(f"face_uv must be finite, face {i} has {fuvn[i].tolist()}")
    check_indices(mesh.faces, mesh.num_vertices)
    fn = f.cpu().numpy()
    if len(fn) == 0:
        if mesh.num_vertices:
            raise MeshError(
                f"unreferenced vertex 0: the mesh has {mesh.num_vertices} vertices and no "
                "faces"
            )
        return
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
    fuv = mesh.face_uv
    if fuv is not None:
        corners = fuv.detach().cpu().numpy()
        check_coordinates(np.concatenate([corners.reshape(-1, 2),
                                          np.zeros((corners.shape[0] * 3, 1))], 1),
                          np.zeros((0, 3), dtype=np.int64), "the mesh's material space")
        _check_areas(np.abs(_triangle_areas_2d(corners)), corners.reshape(-1, 2),
                     "material space", lambda i: f"uv {corners[i].tolist()}")
        _check_slivers(corners, "material space")
    check_coordinates(xn, fn)
    _check_areas(_triangle_areas_3d(xn, fn), xn, "world space",
                 lambda i: f"vertices {fn[i].tolist()}")
    mesh._topology()  # raises for non-manifold edges and inconsistent orientation
    used = np.zeros(mesh.num_vertices, dtype=bool)
    used[fn.reshape(-1)] = True
    if not used.all():
        i = int(np.nonzero(~used)[0][0])
        raise MeshError(
            f"unreferenced vertex {i}: not used by any face "
            f"({int((~used).sum())} unreferenced in all)"
        )
    return


# Vertices closer than this fraction of the mean edge length count as coincident (seams).
COINCIDENT_TOLERANCE = 1e-9


def _groups_from_pairs(n: int, pairs: np.ndarray) -> list[np.ndarray]:
    """The connected components (size >= 2, each sorted, ordered by their first vertex) of the
    graph of ``pairs`` (P, 2) on n vertices."""
    if len(pairs) == 0:
        return []
    label = np.arange(n)
    while True:  # min-label propagation: groups are small, a few sweeps
        a, b = label[pairs[:, 0]], label[pairs[:, 1]]
        low = np.minimum(a, b)
        new = label.copy()
        np.minimum.at(new, pairs[:, 0], low)
        np.minimum.at(new, pairs[:, 1], low)
        new = new[new]
        if np.array_equal(new, label):
            break
        label = new
    members = np.nonzero(label != np.arange(n))[0]
    roots = np.unique(label[members])
    order = np.argsort(label, kind="stable")
    sorted_labels = label[order]
    out = []
    for r in roots:
        lo, hi = np.searchsorted(sorted_labels, [r, r + 1])
        out.append(np.sort(order[lo:hi]))
    return out


def coincident_tolerance(x, faces) -> float:
    """The default distance (m) within which two vertices of the mesh ``x`` (n, 3), ``faces``
    (F, 3) count as coincident: :data:`COINCIDENT_TOLERANCE` times its mean edge length (over
    the faces' sides; its extent without faces)."""
    xn = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    fn = faces.cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
    if len(fn):
        p = xn[fn]
        return COINCIDENT_TOLERANCE * float(np.linalg.norm(p - p[:, [1, 2, 0]], axis=2).mean())
    return COINCIDENT_TOLERANCE * math.sqrt(_extent_squared(xn))


def coincident_vertex_groups(x, faces, tol: float | None = None) -> list[np.ndarray]:
    """Groups of vertices of the mesh ``x`` (n, 3), ``faces`` (F, 3) that lie within ``tol`` (m)
    of each other and share no edge: the two sides of a seam left unwelded, a duplicated rim.

    ``tol`` defaults to :data:`COINCIDENT_TOLERANCE` (1e-9) times the mean edge length. Found
    with a hash grid of cell ``tol`` (a sort, not all pairs): vertices in the same or a
    neighbouring cell are compared. Two vertices joined by an edge are never grouped (that is a
    degenerate edge, not a seam); a group is a connected set of such pairs. Returns a list of
    sorted int64 arrays of at least two vertices, ordered by their first vertex.

    Raises:
        MeshError: a negative or non-finite ``tol``.
    """
    xn = _as_float_tensor(x, "vertices", (3,)).detach().cpu().numpy()
    fn = _as_index_tensor(faces, "faces").cpu().numpy()
    n = len(xn)
    if n < 2:
        return []
    tol = float(coincident_tolerance(xn, fn) if tol is None else tol)
    if not (math.isfinite(tol) and tol >= 0):
        raise MeshError(f"tol must be a finite distance >= 0 (m), got {tol!r}")
    if not np.isfinite(xn).all():
        raise MeshError("vertices must be finite to find coincident ones")
    cell = tol if tol > 0 else 1.0
    keys = np.floor(xn / cell).astype(np.int64) if tol > 0 else None
    if tol == 0:  # exact duplicates only
        _, inv = np.unique(xn, axis=0, return_inverse=True)
        keys = np.stack([inv.reshape(-1), np.zeros(n, np.int64), np.zeros(n, np.int64)], 1)
    # Sorted cells; each vertex's neighbour cells found by a lexicographic search.
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    rows = np.ascontiguousarray(keys[order])
    kind = np.dtype([("a", np.int64), ("b", np.int64), ("c", np.int64)])
    table = rows.view(kind).reshape(-1)
    pairs = []
    offsets = [(0, 0, 0)] if tol == 0 else [
        (i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)]
    for off in offsets:
        target = np.ascontiguousarray(keys + np.array(off, dtype=np.int64)).view(kind).reshape(-1)
        lo = np.searchsorted(table, target, side="left")
        hi = np.searchsorted(table, target, side="right")
        count = hi - lo
        if not count.any():
            continue
        src = np.repeat(np.arange(n), count)
        start = np.repeat(lo, count)
        step = np.arange(len(src)) - np.repeat(np.cumsum(count) - count, count)
        dst = order[start + step]
        keep = src < dst
        pairs.append(np.stack([src[keep], dst[keep]], 1))
    pairs = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)
    if len(pairs):
        pairs = np.unique(pairs, axis=0)
        d = np.linalg.norm(xn[pairs[:, 0]] - xn[pairs[:, 1]], axis=1)
        pairs = pairs[d <= tol]
    if len(pairs) and len(fn):  # not joined by an edge
        e = np.concatenate([fn[:, [0, 1]], fn[:, [1, 2]], fn[:, [2, 0]]])
        e = np.sort(e, axis=1)
        base = np.int64(n)
        edge_keys = np.unique(e[:, 0] * base + e[:, 1])
        pairs = pairs[~np.isin(pairs[:, 0] * base + pairs[:, 1], edge_keys)]
    return _groups_from_pairs(n, pairs)

