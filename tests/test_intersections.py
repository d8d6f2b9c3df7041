"""The static intersection check (diffcloth.collision.intersections): hand-made crossings and
near misses, flat and folded cloth without crossings, a crumpled grid (with a crumpled
obstacle) against a brute-force segment-triangle test of every pair, the op under opcheck,
argument checks, and a cloth dropped on a box, free of crossings at every step."""

import numpy as np
import pytest
import torch

import diffcloth as dc
from diffcloth import collision, obstacles

f64 = torch.float64
TRI = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=f64)
FACE = torch.tensor([[0, 1, 2]])


def _one(segment, tri=TRI):
    """Intersections of a two-vertex edge (cloth) against one triangle (obstacle)."""
    p = torch.tensor(segment, dtype=f64)
    return collision.intersections(p, torch.zeros(0, 3, dtype=torch.int64),
                                   obstacles=(tri, FACE), edges=torch.tensor([[0, 1]]))


def _triples(r):
    return set(zip(r.edge.tolist(), r.face.tolist(), r.kind.tolist()))


# --- hand-made cases ---------------------------------------------------------------------------


def test_edge_through_triangle_is_found():
    r = _one([[0.2, 0.2, -1.0], [0.25, 0.2, 1.0]])
    assert len(r) == r.count == 1
    assert _triples(r) == {(0, 0, collision.CLOTH_EDGE_OBSTACLE_FACE)}
    edge, face, kind = r  # unpacks as a tuple
    assert edge.dtype == face.dtype == kind.dtype == torch.int64


@pytest.mark.parametrize("segment", [
    [[0.6, 0.6, -1.0], [0.6, 0.6, 1.0]],  # beside the hypotenuse
    [[0.2, 0.2, 1e-9], [0.2, 0.2, 1.0]],  # ends just above the plane
    [[0.2, 0.2, -1.0], [0.2, 0.2, -1e-9]],  # ends just below
    [[-1e-9, 0.5, -1.0], [-1e-9, 0.5, 1.0]],  # just outside the edge x = 0
    [[0.2, 0.2, 0.0], [0.2, 0.2, 1.0]],  # touches the interior at an end point
    [[0.0, 0.5, -1.0], [0.0, 0.5, 1.0]],  # through the triangle's edge
    [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]],  # through a vertex
    [[-0.5, 0.2, 0.0], [1.5, 0.2, 0.0]],  # coplanar
])
def test_just_missing_or_touching_is_not_found(segment):
    assert len(_one(segment)) == 0
    assert not _one(segment)


def test_crossing_just_inside_is_found():
    assert len(_one([[1e-6, 0.5, -1.0], [1e-6, 0.5, 1.0]])) == 1
    assert len(_one([[0.2, 0.2, -1e-6], [0.2, 0.2, 1.0]])) == 1


def test_scale_free():
    for s in (1e-6, 1e6):
        assert len(_one([[0.2 * s, 0.2 * s, -s], [0.2 * s, 0.2 * s, s]], TRI * s)) == 1
        assert len(_one([[0.6 * s, 0.6 * s, -s], [0.6 * s, 0.6 * s, s]], TRI * s)) == 0


def _two_triangles(apex):
    """Cloth of triangle (0, 1, 2) in z = 0 and triangle (0, 3, 4): vertex 0 shared, edge
    3-4 given by ``apex`` (the positions of 3 and 4)."""
    x = torch.cat([TRI, torch.tensor(apex, dtype=f64)])
    return x, torch.tensor([[0, 1, 2], [0, 3, 4]])


def test_cloth_cloth_crossing_and_shared_vertex():
    # edge 3-4 goes through triangle 0-1-2; the triangles share vertex 0.
    x, faces = _two_triangles([[0.3, 0.3, -1.0], [0.3, 0.3, 1.0]])
    r = collision.intersections(x, faces)
    edges = collision.mesh_edges(faces).tolist()
    assert _triples(r) == {(edges.index([3, 4]), 0, collision.CLOTH_CLOTH)}
    # edges 0-3 and 0-4 go through triangle 0 at vertex 0, which they share with it: skipped
    x, faces = _two_triangles([[0.3, -0.3, -1.0], [-0.3, 0.3, 1.0]])
    assert len(collision.intersections(x, faces)) == 0
    # a vertical triangle sharing vertex 0 whose edge 3-4 pierces triangle 0
    x = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -0.2, -1], [0.5, 0.5, 1]],
                     dtype=f64)
    faces = torch.tensor([[0, 1, 2], [3, 4, 0]])
    r = collision.intersections(x, faces)
    edges = collision.mesh_edges(faces).tolist()
    assert _triples(r) == {(edges.index([3, 4]), 0, collision.CLOTH_CLOTH)}


def test_obstacle_kinds():
    # cloth: a triangle in z = 0 plus a far edge; obstacle: a steep triangle whose edges 0-1
    # and 1-2 pierce the cloth triangle, and a triangle the cloth's far edge pierces.
    cloth_x = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5.2, 0.2, -1], [5.2, 0.2, 1]],
                           dtype=f64)
    cloth_f = torch.tensor([[0, 1, 2]])
    cloth_e = torch.tensor([[0, 1], [0, 2], [1, 2], [3, 4]])
    obs_x = torch.tensor([[0.3, 0.3, 2.0], [0.2, 0.2, -1.0], [0.3, 0.2, 1.0],
                          [5.0, 0, 0], [6, 0, 0], [5, 1, 0]], dtype=f64)
    obs_f = torch.tensor([[0, 1, 2], [3, 4, 5]])
    r = collision.intersections(cloth_x, cloth_f, obstacles=(obs_x, obs_f), edges=cloth_e)
    obs_e = collision.mesh_edges(obs_f).tolist()
    assert _triples(r) == {
        (3, 1, collision.CLOTH_EDGE_OBSTACLE_FACE),
        (obs_e.index([0, 1]), 0, collision.OBSTACLE_EDGE_CLOTH_FACE),
        (obs_e.index([1, 2]), 0, collision.OBSTACLE_EDGE_CLOTH_FACE),
    }
    assert r.kind.tolist() == [1, 2, 2]  # sorted by kind
    assert len(r._replace(kind=r.kind + 0)) == 3


# --- meshes without crossings ------------------------------------------------------------------


def test_flat_grid_has_none():
    m = dc.grid(16, 12, size=(1.0, 0.7))
    assert len(collision.intersections(m.vertices, m.faces)) == 0


def test_folded_and_stacked_grids_have_none():
    m = dc.grid(20, 10, size=(1.0, 0.5))
    u = m.vertices[:, 0].clone()
    # folded around a cylinder of radius 5 mm at u = 0.5: the halves 1 cm apart
    r, L = 0.005, 0.5
    angle = ((u - L) / r).clamp(0, np.pi)
    along = torch.where(u < L, u, L + r * torch.sin(angle) - (u - L - r * np.pi).clamp(min=0))
    z = torch.where(u < L, torch.zeros_like(u), r - r * torch.cos(angle))
    folded = torch.stack([along, m.vertices[:, 1], z], 1)
    assert float(folded[:, 2].max()) == pytest.approx(2 * r)
    assert len(collision.intersections(folded, m.faces)) == 0
    # two grids 1 mm apart, as one cloth and as cloth and obstacle
    n = m.vertices.shape[0]
    top = m.vertices + torch.tensor([0.0, 0.0, 1e-3], dtype=f64)
    x2 = torch.cat([m.vertices, top])
    f2 = torch.cat([m.faces, m.faces + n])
    assert len(collision.intersections(x2, f2)) == 0
    assert len(collision.intersections(m.vertices, m.faces, obstacles=(top, m.faces))) == 0
    # the same pair tilted through each other crosses (shifted off the same xy projection, on
    # which every crossing would be through an edge)
    tilted = top + torch.tensor([0.017, 0.013, 0.0], dtype=f64)
    tilted[:, 2] += 0.2 * (tilted[:, 0] - 0.5)
    r = collision.intersections(m.vertices, m.faces, obstacles=(tilted, m.faces))
    assert len(r) > 0 and set(r.kind.tolist()) == {1, 2}


# --- brute force ----------------------------------------------------------------------------


def _brute_force(P, edges, Q, tris, skip_shared):
    """(edge, face) pairs where segment P[e] crosses triangle Q[t] strictly inside
    (Moller-Trumbore, every pair)."""
    P, Q = P.numpy(), Q.numpy()
    edges, tris = edges.numpy(), tris.numpy()
    ei, ti = np.meshgrid(np.arange(len(edges)), np.arange(len(tris)), indexing="ij")
    ei, ti = ei.ravel(), ti.ravel()
    if skip_shared:
        shared = (edges[ei][:, :, None] == tris[ti][:, None, :]).any((1, 2))
        ei, ti = ei[~shared], ti[~shared]
    o, d = P[edges[ei, 0]], P[edges[ei, 1]] - P[edges[ei, 0]]
    a, b, c = (Q[tris[ti, k]] for k in range(3))
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = (e1 * h).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1 / det
        s = o - a
        u = (s * h).sum(-1) * inv
        q = np.cross(s, e1)
        v = (d * q).sum(-1) * inv
        t = (e2 * q).sum(-1) * inv
    hit = (det != 0) & (u > 0) & (v > 0) & (u + v < 1) & (t > 0) & (t < 1)
    return set(zip(ei[hit].tolist(), ti[hit].tolist()))


def _crumpled(nx, ny, seed, scale):
    m = dc.grid(nx, ny, size=1.0)
    g = torch.Generator().manual_seed(seed)
    return m.vertices + scale * torch.randn(m.vertices.shape, generator=g, dtype=f64), m.faces


def test_crumpled_grid_matches_brute_force():
    x, faces = _crumpled(10, 10, 0, 0.08)
    obs_x, obs_f = _crumpled(5, 5, 1, 0.08)
    obs_x = obs_x * 0.8 + 0.1
    edges = collision.mesh_edges(faces)
    r = collision.intersections(x, faces, obstacles=(obs_x, obs_f))
    found = _triples(r)
    expected = {(e, f, 0) for e, f in _brute_force(x, edges, x, faces, True)}
    expected |= {(e, f, 1) for e, f in _brute_force(x, edges, obs_x, obs_f, False)}
    expected |= {(e, f, 2) for e, f in
                 _brute_force(obs_x, collision.mesh_edges(obs_f), x, faces, False)}
    counts = [sum(k == kind for *_, k in expected) for kind in range(3)]
    assert min(counts) > 10, counts  # crumpled enough to test something
    assert found == expected
    assert len(r) == len(found)  # no duplicates
    keys = list(zip(r.kind.tolist(), r.edge.tolist(), r.face.tolist()))
    assert keys == sorted(keys)


# --- the op ------------------------------------------------------------------------------------


def test_opcheck():
    x, faces = _crumpled(4, 4, 2, 0.2)
    obs_x, obs_f = _crumpled(2, 2, 3, 0.2)
    edges = collision.mesh_edges(faces)
    op = torch.ops.diffcloth.intersections.default
    for args in [(x, faces, edges, obs_x, obs_f),
                 (x, faces, edges, x.new_zeros(0, 3), torch.zeros(0, 3, dtype=torch.int64))]:
        assert op(*args)[0].numel() > 0
        torch.library.opcheck(op, args)


def test_op_rejects_bad_indices():
    x, faces = _crumpled(2, 2, 0, 0.0)
    bad = faces.clone()
    bad[0, 0] = 99
    with pytest.raises(ValueError, match="faces"):
        torch.ops.diffcloth.intersections(x, bad, collision.mesh_edges(faces), x.new_zeros(0, 3),
                                          torch.zeros(0, 3, dtype=torch.int64))


# --- argument checks ---------------------------------------------------------------------------


def _bad_inputs():
    x, faces = _crumpled(2, 2, 0, 0.0)
    obs = (x.clone(), faces.clone())
    nan = x.clone()
    nan[1, 2] = float("nan")
    out = faces.clone()
    out[2, 1] = x.shape[0]
    neg = faces.clone()
    neg[0, 0] = -1
    yield "dtype torch.float64", dict(x=x.float(), faces=faces)
    yield "torch.Tensor", dict(x=x.numpy(), faces=faces)
    yield r"shape \(n, 3\)", dict(x=x[:, :2], faces=faces)
    yield "finite", dict(x=nan, faces=faces)
    yield "int64", dict(x=x, faces=faces.int())
    yield r"shape \(\*, 3\)", dict(x=x, faces=faces[:, :2])
    yield r"in \[0, 9\)", dict(x=x, faces=out)
    yield r"in \[0, 9\)", dict(x=x, faces=neg)
    yield "edges", dict(x=x, faces=faces, edges=torch.tensor([[0, 9]]))
    yield r"edges: expected shape \(\*, 2\)", dict(x=x, faces=faces, edges=faces)
    yield "pair", dict(x=x, faces=faces, obstacles=obs[0])
    yield "obstacle positions", dict(x=x, faces=faces, obstacles=(nan, faces))
    yield "obstacle faces", dict(x=x, faces=faces, obstacles=(x[:4], faces))


@pytest.mark.parametrize("message, kwargs", list(_bad_inputs()))
def test_bad_inputs_raise(message, kwargs):
    with pytest.raises(ValueError, match=message):
        collision.intersections(**kwargs)


def test_requires_grad_positions_accepted():
    p = TRI.clone().requires_grad_()
    assert len(collision.intersections(p, FACE)) == 0


# --- simulation ------------------------------------------------------------------------------


def test_cloth_dropped_on_box_never_intersects():
    mesh = dc.grid(10, 10, size=0.8, origin=(-0.4, -0.4, 0.05))
    box = obstacles.box((0.4, 0.4, 0.4), center=(0.0, 0.0, -0.2))
    scene = dc.Scene(
        cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock"),
                         velocity=torch.tensor([0.0, 0.0, -1.0], dtype=f64))],
        obstacles=[dc.Obstacle(dc.Mesh(*box))], frame_time=0.01, frame_steps=1,
        self_collision=True)
    sim = dc.Simulator(scene)
    faces, obs_faces = sim.model.faces, sim.obstacle_faces
    s = sim.reset()
    counts, impacts = [], 0
    with torch.no_grad():
        for _ in range(40):
            counts.append(len(collision.intersections(s.x, faces, (s.obstacle_x, obs_faces))))
            s = sim.step(s)
            impacts += s.status.impacts
        counts.append(len(collision.intersections(s.x, faces, (s.obstacle_x, obs_faces))))
    assert impacts > 0  # in contact with the box
    assert counts == [0] * 41
    # and the check is live here: the cloth's last state pushed 1 cm into the box's top
    sunk = s.x - torch.tensor([0.0, 0.0, 0.01], dtype=f64)
    assert len(collision.intersections(sunk, faces, (s.obstacle_x, obs_faces))) > 0


def test_simulator_reports_intersections_and_warns_on_an_intersected_start():
    import warnings

    import diffcloth as dc

    box = dc.Mesh(*dc.obstacles.box(size=(0.3, 0.3, 0.2), center=(0.0, 0.0, 0.1)))

    def scene(z):
        cloth = dc.grid(6, 6, size=0.5, origin=(-0.25, -0.25, z))
        return dc.Scene(cloths=[dc.Cloth(cloth, dc.Material.preset("gray-interlock"))],
                        obstacles=[dc.Obstacle(box)], frame_time=0.01, frame_steps=1)

    sim = dc.Simulator(scene(0.21), check_intersections=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean start: no warning
        state = sim.reset()
    counts = []
    for _ in range(5):
        state = sim.step(state)
        counts.append(state.status.intersections)
    assert counts == [0] * 5
    assert dc.Simulator(scene(0.21)).step(state).status.intersections == -1  # not checked
    through = dc.Simulator(scene(0.1))  # the cloth cuts through the box at mid-height
    with pytest.warns(RuntimeWarning, match=r"starts intersected: \d+ edge\(s\) cross a "
                                            r"triangle \(0 cloth-cloth, \d+ cloth-obstacle\)"):
        state = through.reset()
    assert len(through.intersections(state)) > 0


# --- collision aliases (seams; the scenes are in test_seams.py) --------------------------------


def test_aliases_skip_the_pairs_that_touch_at_an_alias():
    """Two triangles of a seam (vertices 1 and 3 coincident at the apex of the first, unjoined):
    the second's edge from 3 that dips through the first is a crossing of a pair sharing no
    vertex, and, with 3 an alias of 1, of a pair touching at it; the map's identity changes
    nothing, and a crossing of a pair without the alias is still found."""
    x = torch.tensor([[0, 0, 0], [0.5, 0.5, 0.0], [1, 0, 0], [0.5, 0.5, 1e-9],
                      [0.3, 0.2, -0.1], [0.1, 0.1, -1.0]], dtype=f64)
    faces = torch.tensor([[0, 2, 1], [3, 4, 5]])
    edges = torch.tensor([[3, 4], [4, 5]])
    plain = collision.intersections(x, faces, edges=edges)
    assert plain.edge.tolist() == [0]  # [3, 4] through face 0, near its corner 1
    same = collision.intersections(x, faces, edges=edges, aliases=torch.arange(6))
    assert torch.equal(same.edge, plain.edge)
    alias = torch.tensor([0, 1, 2, 1, 4, 5])
    assert len(collision.intersections(x, faces, edges=edges, aliases=alias)) == 0
    x2 = x.clone()
    x2[5] = torch.tensor([0.4, 0.3, 1.0], dtype=f64)  # [4, 5] through face 0 as well
    hits = collision.intersections(x2, faces, edges=edges, aliases=alias)
    assert hits.edge.tolist() == [1]


def test_aliases_are_checked():
    x, faces = _crumpled(2, 2, 0, 0.0)
    n = x.shape[0]
    not_own = torch.arange(n)
    not_own[0], not_own[1] = 1, 2
    for a, err, msg in [(torch.arange(n).float(), TypeError, "expected dtype int64"),
                        (torch.arange(n)[None], ValueError, r"aliases: expected shape \(9,\)"),
                        (torch.full((n,), -1), ValueError, "entry 0 is -1"),
                        (not_own, ValueError, "representative 1 of vertex 0 is not its own")]:
        with pytest.raises(err, match=msg):
            collision.intersections(x, faces, aliases=a)
    op = torch.ops.diffcloth.intersections.default
    torch.library.opcheck(op, (x, faces, collision.mesh_edges(faces), x.new_zeros(0, 3),
                               torch.zeros(0, 3, dtype=torch.int64), torch.arange(n)))
