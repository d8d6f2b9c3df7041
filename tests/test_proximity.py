"""Tests of the proximity detection (ArcSim's repulsion constraints) against a brute-force
NumPy transcription of ArcSim's rules (proximity.cpp), on folded frames of the reference
sequences, and of the repulsion's effect in a simulation."""

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

import diffcloth as dc
from diffcloth import ops

DATA = Path(__file__).parent / "data" / "arcsim_wind"
FRAMES = np.load(DATA / "frames.npz")


def _cross(a, b):
    return np.cross(a, b)


def _dot(a, b):
    return (a * b).sum(-1)


def _stp(u, v, w):
    return _dot(u, _cross(v, w))


def _unit(a):
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def brute_force(x, gx, faces, face_area, r):
    """Every pair tested, no tree: (kind, verts, area) of the constraints ArcSim makes."""
    n, F = len(x), len(faces)
    edges, edge_faces, index = [], [], {}
    for f, (a, b, c) in enumerate(faces):
        for p, q in ((a, b), (b, c), (c, a)):
            key = (min(p, q), max(p, q))
            if key not in index:
                index[key] = len(edges)
                edges.append((p, q))
                edge_faces.append([f, -1])
            elif edges[index[key]][0] == p:
                edge_faces[index[key]][0] = f
            else:
                edge_faces[index[key]][1] = f
    edges, edge_faces = np.array(edges), np.array(edge_faces)
    vertex_area = np.zeros(n)
    np.add.at(vertex_area, faces.reshape(-1), np.repeat(face_area / 3, 3))
    edge_area = np.where(edge_faces >= 0, face_area[np.maximum(edge_faces, 0)] / 3, 0).sum(1)
    fn = _unit(_cross(gx[faces[:, 1]] - gx[faces[:, 0]], gx[faces[:, 2]] - gx[faces[:, 0]]))
    nn = np.zeros_like(x)
    for k in range(3):
        p = gx[faces[:, k]]
        e1, e2 = gx[faces[:, (k + 1) % 3]] - p, gx[faces[:, (k + 2) % 3]] - p
        np.add.at(nn, faces[:, k], _cross(e1, e2) / (2 * _dot(e1, e1) * _dot(e2, e2))[:, None])
    nn = _unit(nn)
    best = {}

    def add(key, d, other):
        if key not in best or d < best[key][0]:
            best[key] = (d, other)

    for f in range(F):
        a, b, c = faces[f]
        y0, y1, y2 = x[a] - x, x[b] - x, x[c] - x
        nraw = _cross(y1 - y0, y2 - y0)
        deg = _dot(nraw, nraw) < 1e-6
        nf = _unit(nraw)
        h = -_dot(y0, nf)
        b0, b1, b2 = _stp(y1, y2, nf), _stp(y2, y0, nf), _stp(y0, y1, nf)
        s = b0 + b1 + b2
        ok = ~deg & (np.abs(h) <= 2 * r) & (np.minimum(np.minimum(b0, b1), b2) / s >= -1e-6)
        ok[[a, b, c]] = False
        for i in np.nonzero(ok)[0]:
            d = abs(h[i])
            add(("n", i, 0 if _dot(nf[i], nn[i]) >= 0 else 1), d, f)
            add(("f", f, 0 if _dot(-nf[i], fn[f]) >= 0 else 1), d, i)

    def in_wedge(s, ea, eb):
        p = (1 - s) * x[edges[ea, 0]] + s * x[edges[ea, 1]]
        for side in range(2):
            f = edge_faces[eb, side]
            if f < 0:
                continue
            x0, x1 = x[edges[eb, side]], x[edges[eb, 1 - side]]
            if not _stp(x1 - x0, fn[f], p - x0) >= 0:
                return False
        return True

    E = len(edges)
    for ea in range(E):
        p0, p1 = edges[ea]
        eb = np.arange(ea + 1, E)
        q0, q1 = edges[eb, 0], edges[eb, 1]
        shared = (q0 == p0) | (q0 == p1) | (q1 == p0) | (q1 == p1)
        nraw = _cross(x[p1] - x[p0], x[q1] - x[q0])
        deg = _dot(nraw, nraw) < 1e-6
        ne = _unit(nraw)
        h = -_dot(x[q0] - x[p0], ne)
        a0, a1 = _stp(x[q1] - x[p1], x[q0] - x[p1], ne), _stp(x[q0] - x[p0], x[q1] - x[p0], ne)
        c0, c1 = _stp(x[q1] - x[p1], x[q1] - x[p0], ne), _stp(x[q0] - x[p0], x[q0] - x[p1], ne)
        w1, w3 = a1 / (a0 + a1), -c1 / (c0 + c1)
        inside = np.minimum(np.minimum(a0 / (a0 + a1), w1),
                            np.minimum(c0 / (c0 + c1), -w3)) >= -1e-6
        ok = ~shared & ~deg & (np.abs(h) <= 2 * r) & inside
        for j in np.nonzero(ok)[0]:
            b = eb[j]
            if not (in_wedge(w1[j], ea, b) and in_wedge(-w3[j], b, ea)):
                continue
            d = abs(h[j])
            add(("e", ea, 0 if _dot(ne[j], nn[p0] + nn[p1]) >= 0 else 1), d, b)
            add(("e", b, 0 if _dot(-ne[j], nn[q0[j]] + nn[q1[j]]) >= 0 else 1), d, ea)
    out = []
    for (kind, i, _), (_d, o) in best.items():
        if kind == "n":
            out.append((0, (i, *faces[o]), min(vertex_area[i], face_area[o])))
        elif kind == "f":
            out.append((0, (o, *faces[i]), min(vertex_area[o], face_area[i])))
        else:
            out.append((1, (*edges[i], *edges[o]), min(edge_area[i], edge_area[o])))
    return out


def detect(x, gx, r=5e-3):
    mesh = dc.load_obj(DATA / "demo_wind.obj")
    sim = dc.Simulator(dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset("camel-ponte-roma"))],
                                disable=["collisions"]))
    m = sim.model
    xt, gt = torch.tensor(x, dtype=torch.float64), torch.tensor(gx, dtype=torch.float64)
    verts, kind, area = ops.proximity_pairs(xt, gt, m.faces, m.proximity_edges,
                                            m.proximity_edge_faces, m.face_area, m.vertex_area,
                                            m.edge_area, r)
    got = [(int(k), tuple(int(v) for v in vs), float(a))
           for k, vs, a in zip(kind, verts, area, strict=True)]
    return got, m.faces.numpy(), m.face_area.numpy()


@pytest.mark.parametrize("name,frame", [("navy", 14), ("royal", 38), ("white-dots", 41),
                                        ("white-dots", 50), ("camel", 47)])
def test_matches_brute_force_on_folded_frames(name, frame):
    x = FRAMES[name][frame].astype(np.float64)
    gx = FRAMES[name][frame - 1].astype(np.float64)  # side labels from lagging normals
    got, faces, face_area = detect(x, gx)
    want = brute_force(x, gx, faces, face_area, 5e-3)
    assert len(got) >= 4 and any(k == 1 for k, _, _ in got)
    assert Counter((k, v) for k, v, _ in got) == Counter((k, tuple(int(a) for a in v))
                                                         for k, v, _ in want)
    areas = {(k, v): a for k, v, a in got}
    for k, v, a in want:
        assert areas[(k, tuple(int(b) for b in v))] == pytest.approx(a, rel=1e-12)


def test_flat_cloth_has_no_pairs():
    x = FRAMES["camel"][0].astype(np.float64)
    got, _, _ = detect(x, x)
    assert got == []


def test_repulsion_keeps_layers_apart():
    """Two sheets falling onto each other: with proximity on, the upper stays at least about
    the repulsion thickness above the lower, which it does not without."""
    lower = dc.grid(4, 4, size=0.4, plane="xy", origin=(0.0, 0.0, 0.0))
    upper = dc.grid(4, 4, size=0.4, plane="xy", origin=(0.05, 0.05, 0.008))
    gaps = {}
    for prox in (True, False):
        scene = dc.Scene(cloths=[dc.Cloth(lower, dc.Material.preset("gray-interlock")),
                                 dc.Cloth(upper, dc.Material.preset("gray-interlock"),
                                          velocity=torch.tensor([0.0, 0.0, -0.3]))],
                         handles=[dc.Handle(nodes=list(range(25)))], gravity=[0, 0, -9.8],
                         wind=dc.Wind(density=0.0), frame_time=0.01, frame_steps=1,
                         proximity=prox, magic=dc.Magic(repulsion_thickness=5e-3,
                                                        collision_stiffness=1e6))
        sim = dc.Simulator(scene)
        state = sim.reset()
        with torch.no_grad():
            for _ in range(30):
                state = sim.step(state)
        gaps[prox] = float((state.x[25:, 2] - state.x[:25, 2].mean()).min())
        if prox:
            assert state.status.proximity > 0
    assert gaps[True] > 3e-3 > 1e-3 > gaps[False]


# --- collision aliases (seams) -------------------------------------------------------------------


def _seam_pairs(aliases, continuous):
    """The proximity pairs of the cut grid (seam_meshes.seam_grid) with its seam slightly
    crossed (the right side 0.2 mm up and 1 mm over the left) and a sheet 1 mm above its left
    half."""
    from seam_meshes import seam_grid

    mesh = seam_grid()
    top = dc.grid(4, 8, size=(0.3, 0.6), origin=(-0.3, -0.3, 0.051))
    sim = dc.Simulator(dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock")),
                                        dc.Cloth(top, dc.Material.preset("gray-interlock"))]))
    m = sim.model
    x = m.x0.clone()
    x[81:90] += torch.tensor([-1e-3, 0.0, 2e-4], dtype=torch.float64)
    a = {None: None, "identity": torch.arange(m.num_vertices), "model": m.aliases}[aliases]
    verts, kind, area = ops.proximity_pairs(x, x, m.faces, m.proximity_edges,
                                            m.proximity_edge_faces, m.face_area, m.vertex_area,
                                            m.edge_area, 1e-3, continuous=continuous, aliases=a)
    return m, verts, kind, area


def _share_a_representative(aliases, verts, kind):
    """(P,) bool: the pair's two primitives (vertex | face, or edge | edge) have a common
    representative."""
    rep = aliases[verts]
    vf = (kind == 0) | (kind == 2)
    return torch.where(vf, (rep[:, :1] == rep[:, 1:]).any(1),
                       (rep[:, :2, None] == rep[:, None, 2:]).any((1, 2)))


@pytest.mark.parametrize("continuous", [True, False], ids=["continuous", "arcsim"])
def test_pairs_sharing_an_alias_are_skipped(continuous):
    m, v0, k0, a0 = _seam_pairs(None, continuous)
    _, v1, k1, a1 = _seam_pairs("identity", continuous)
    assert torch.equal(v0, v1) and torch.equal(k0, k1) and torch.equal(a0, a1)
    _, va, ka, aa = _seam_pairs("model", continuous)
    assert not _share_a_representative(m.aliases, va, ka).any()
    seam0 = _share_a_representative(m.aliases, v0, k0)
    assert seam0.any()  # without the aliases the seam's sides repel each other
    if not continuous:
        return  # ArcSim's closest pair per primitive may then be another one
    keep = [tuple(r) for r in v0[~seam0].tolist()]
    assert [tuple(r) for r in va.tolist()] == keep  # the others are the same pairs
    assert (ka != k0[~seam0]).sum() == 0 and torch.equal(aa, a0[~seam0])


def test_proximity_aliases_are_checked():
    m, *_ = _seam_pairs(None, True)
    x = m.x0
    args = (x, x, m.faces, m.proximity_edges, m.proximity_edge_faces, m.face_area,
            m.vertex_area, m.edge_area, 1e-3)
    n = m.num_vertices
    bad_rep = torch.arange(n)
    bad_rep[5], bad_rep[6] = 6, 7  # 6 maps to 7: not a representative
    for a, err, msg in [(torch.arange(n).int(), TypeError, "aliases: expected dtype int64"),
                        (torch.arange(n - 1), ValueError, rf"aliases: expected shape \({n},\)"),
                        (torch.full((n,), n), ValueError, "entry 0 is"),
                        (bad_rep, ValueError, "representative 6 of vertex 5 is not its own")]:
        with pytest.raises(err, match=msg):
            ops.proximity_pairs(*args, aliases=a)
