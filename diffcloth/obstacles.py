"""Procedural obstacle meshes.

Each generator returns ``(vertices, faces)``: vertices (n, 3) float64 in metres, faces (F, 3)
int64, counter-clockwise seen from outside (normals point out of solids, up for the plane and
into the cavity of containers, where the cloth is). Wrap them with ``Mesh(vertices, faces)``.
"""

from __future__ import annotations

import math
import numbers

import torch

from .scene_checks import check_device, check_vec3

f64, i64 = torch.float64, torch.int64


def _out(vertices, faces, center):
    v = torch.as_tensor(vertices, dtype=f64) + check_vec3(center, "center")
    return v, torch.as_tensor(faces, dtype=i64).reshape(-1, 3)


def _length(value, name: str) -> float:
    """A finite length > 0 in metres."""
    if isinstance(value, torch.Tensor) and value.dim() == 0:
        value = value.item()
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        raise ValueError(f"{name} must be a number (metres), got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be finite and > 0, got {v}")
    return v


def _count(value, name: str, minimum: int) -> int:
    """An integer >= minimum (a float with a fractional part, or a bool, is an error)."""
    if isinstance(value, torch.Tensor) and value.dim() == 0:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {value}")
    return int(value)


def _sizes(size, name: str = "size") -> torch.Tensor:
    """(x, y, z) extents: one length for all three or three lengths, each finite and > 0."""
    if isinstance(size, numbers.Real) or (isinstance(size, torch.Tensor) and size.dim() == 0):
        s = _length(size, name)
        return torch.full((3,), s, dtype=f64)
    check_device(size, name)
    try:
        t = torch.as_tensor(size, dtype=f64)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{name} must be one length or three (x, y, z), got {size!r}") from e
    if tuple(t.shape) != (3,):
        raise ValueError(f"{name} must be one length or three (x, y, z), got shape "
                         f"{tuple(t.shape)}")
    for k, c in zip("xyz", t.tolist(), strict=True):
        _length(c, f"{name}[{k}]")
    return t


def plane(size=2.0, resolution=1, center=(0.0, 0.0, 0.0)):
    """Square in the plane z = center[2], side ``size``, split in ``resolution``^2 squares."""
    size = _length(size, "size")
    r = _count(resolution, "resolution", 1)
    s = torch.linspace(-size / 2, size / 2, r + 1, dtype=f64)
    X, Y = torch.meshgrid(s, s, indexing="ij")
    v = torch.stack([X.reshape(-1), Y.reshape(-1), torch.zeros((r + 1) ** 2, dtype=f64)], 1)
    faces = []
    for i in range(r):
        for j in range(r):
            a, b, c, d = (
                i * (r + 1) + j,
                (i + 1) * (r + 1) + j,
                (i + 1) * (r + 1) + j + 1,
                i * (r + 1) + j + 1,
            )
            faces += [[a, b, c], [a, c, d]]
    return _out(v, faces, center)


# Corners of the unit cube [-1/2, 1/2]^3 and its six faces as outward quads.
_CUBE = [[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)]
_QUADS = {
    "bottom": [0, 2, 3, 1],
    "top": [4, 5, 7, 6],
    "front": [0, 1, 5, 4],
    "back": [2, 6, 7, 3],
    "left": [0, 4, 6, 2],
    "right": [1, 3, 7, 5],
}


def _quads_to_faces(quads, flip=False):
    faces = []
    for a, b, c, d in quads:
        tri = [[a, b, c], [a, c, d]]
        faces += [[t[0], t[2], t[1]] for t in tri] if flip else tri
    return faces


def box(size=(1.0, 1.0, 1.0), center=(0.0, 0.0, 0.0)):
    """Closed box with the given (x, y, z) extents (or one for a cube), outward normals."""
    size = _sizes(size)
    v = torch.tensor(_CUBE, dtype=f64) * size
    return _out(v, _quads_to_faces(_QUADS.values()), center)


def open_box(size=(1.0, 1.0, 0.5), center=(0.0, 0.0, 0.0)):
    """Box without its top face (a basket), normals pointing into the cavity; ``size`` as for
    :func:`box`."""
    size = _sizes(size)
    v = torch.tensor(_CUBE, dtype=f64) * size
    quads = [q for name, q in _QUADS.items() if name != "top"]
    return _out(v, _quads_to_faces(quads, flip=True), center)


def inverted_pyramid(width=1.0, depth=0.5, center=(0.0, 0.0, 0.0)):
    """Upside-down square pyramid (open at the top): a square rim of side ``width`` at
    z = center[2] + depth and the apex at ``center``; normals point into the cavity."""
    width, depth = _length(width, "width"), _length(depth, "depth")
    h = width / 2
    v = [[-h, -h, depth], [h, -h, depth], [h, h, depth], [-h, h, depth], [0.0, 0.0, 0.0]]
    faces = [[4, 0, 1], [4, 1, 2], [4, 2, 3], [4, 3, 0]]
    return _out(v, faces, center)


def uv_sphere(radius=0.5, rings=8, segments=16, center=(0.0, 0.0, 0.0)):
    """Latitude-longitude sphere with ``rings`` bands and ``segments`` around, outward normals."""
    radius = _length(radius, "radius")
    rings, segments = _count(rings, "rings", 2), _count(segments, "segments", 3)
    verts = [[0.0, 0.0, radius]]
    for i in range(1, rings):
        th = math.pi * i / rings
        for j in range(segments):
            ph = 2 * math.pi * j / segments
            verts.append(
                [
                    radius * math.sin(th) * math.cos(ph),
                    radius * math.sin(th) * math.sin(ph),
                    radius * math.cos(th),
                ]
            )
    verts.append([0.0, 0.0, -radius])
    south = len(verts) - 1
    ring = lambda i, j: 1 + (i - 1) * segments + j % segments  # noqa: E731
    faces = []
    for j in range(segments):
        faces.append([0, ring(1, j), ring(1, j + 1)])
        faces.append([south, ring(rings - 1, j + 1), ring(rings - 1, j)])
    for i in range(1, rings - 1):
        for j in range(segments):
            a, b, c, d = ring(i, j), ring(i + 1, j), ring(i + 1, j + 1), ring(i, j + 1)
            faces += [[a, b, c], [a, c, d]]
    return _out(verts, faces, center)
