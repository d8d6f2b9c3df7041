"""The meshes, motions and checks of the collision tests (tests/test_collide.py,
tests/test_collide_gradients.py): grids, an independent segment-triangle intersection test,
random rotations, the obstacles and a tiny scene whose contact set is stable."""

import numpy as np
import torch

from diffcloth import obstacles

f64 = torch.float64


def grid(nx, size, z=0.0):
    s = np.linspace(-size / 2, size / 2, nx)
    X, Y = np.meshgrid(s, s, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.full(nx * nx, z)], 1)
    faces = []
    for i in range(nx - 1):
        for j in range(nx - 1):
            a, b, c, d = i * nx + j, (i + 1) * nx + j, (i + 1) * nx + j + 1, i * nx + j + 1
            faces += [[a, b, c], [a, c, d]]
    return torch.tensor(v), torch.tensor(faces)


def edges_of(faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, 1), axis=0)


def segment_triangle_hits(P, edges, Q, tris, skip_shared=False):
    """Pairs (edge, triangle) whose segment crosses the triangle (Moller-Trumbore, numpy)."""
    p0, p1 = P[edges[:, 0]][:, None], P[edges[:, 1]][:, None]
    a, b, c = (Q[tris[:, k]][None] for k in range(3))
    d = p1 - p0
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = (e1 * h).sum(-1)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
    s = p0 - a
    u = (s * h).sum(-1) * inv
    q = np.cross(s, e1)
    v = (d * q).sum(-1) * inv
    t = (e2 * q).sum(-1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)
    if skip_shared:
        shared = (edges[:, None, :, None] == tris[None, :, None, :]).any((2, 3))
        hit &= ~shared
    return np.argwhere(hit)


def penetrations(z, faces, obs=None):
    z = np.asarray(z)
    faces = np.asarray(faces)
    edges = edges_of(faces)
    count = len(segment_triangle_hits(z, edges, z, faces, skip_shared=True))
    if obs is not None:
        ov, of = (np.asarray(t) for t in obs)
        count += len(segment_triangle_hits(z, edges, ov, of))
        count += len(segment_triangle_hits(ov, edges_of(of), z, faces))
    return count


def random_rotation(rng, tilt):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(-tilt, tilt)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


OBSTACLES = {
    "plane": lambda: obstacles.plane(2.0, resolution=3),
    "box": lambda: obstacles.box((0.6, 0.6, 0.4), center=(0.0, 0.0, -0.2)),
    "sphere": lambda: obstacles.uv_sphere(0.3, rings=6, segments=10, center=(0.0, 0.0, -0.3)),
    "pyramid": lambda: obstacles.inverted_pyramid(0.9, 0.6, center=(0.0, 0.0, -0.6)),
}


def tiny_scene():
    # Two cloth triangles falling onto a tilted, moving obstacle triangle: only vertex-face
    # impacts, well inside the face, so the contact set is stable under small perturbations.
    obs_start = torch.tensor([[-2, -2, 0.0], [2, -2, 0.05], [0, 2, -0.05]], dtype=f64)
    obs_end = obs_start + torch.tensor([0, 0, 0.02], dtype=f64)
    obs_faces = torch.tensor([[0, 1, 2]])
    xs = torch.tensor(
        [[-0.3, -0.3, 0.1], [0.3, -0.3, 0.11], [0.3, 0.3, 0.12], [-0.3, 0.3, 0.1]], dtype=f64
    )
    xe = xs.clone()
    xe[:, 2] -= torch.tensor([0.2, 0.15, 0.3, 0.25], dtype=f64)
    xe[:, 0] += 0.05
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    mass = torch.tensor([1.0, 2.0, 1.5, 1.0], dtype=f64)
    return xs, xe, faces, mass, obs_start, obs_end, obs_faces
