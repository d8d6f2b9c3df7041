"""Tests for diffcloth.mesh: grids, topology conventions, validation errors, OBJ files."""

import numpy as np
import pytest
import torch

from diffcloth.mesh import Mesh, MeshError, grid, grid_corners
from diffcloth.mesh_io import load_obj, save_obj

D = torch.float64


def square():
    """Two triangles forming the unit square, counter-clockwise."""
    x = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=D)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    return x, f, x[:, :2].clone()


def check_hinge_convention(mesh):
    faces = mesh.faces.tolist()
    for (x0, x1, x2, x3), (fa, fb) in zip(mesh.hinges.tolist(), mesh.hinge_faces.tolist()):
        a, b = faces[fa], faces[fb]
        ka = a.index(x0)
        assert a[(ka + 1) % 3] == x1 and a[(ka + 2) % 3] == x2
        kb = b.index(x1)
        assert b[(kb + 1) % 3] == x0 and b[(kb + 2) % 3] == x3


# --- grid ------------------------------------------------------------------------------------


@pytest.mark.parametrize("diagonal", ["alternate", "same"])
def test_grid_counts_indices_areas(diagonal):
    nx, ny = 4, 3
    m = grid(nx, ny, size=(2.0, 1.5), diagonal=diagonal)
    assert m.num_vertices == (nx + 1) * (ny + 1)
    assert m.num_faces == 2 * nx * ny
    assert m.vertices.dtype == D and m.faces.dtype == torch.int64
    i, j = 3, 2
    k = j * (nx + 1) + i
    assert torch.allclose(m.uv[k], torch.tensor([i * 2.0 / nx, j * 1.5 / ny], dtype=D))
    assert torch.allclose(m.vertices[k], torch.tensor([i * 0.5, j * 0.5, 0.0], dtype=D))
    assert torch.allclose(m.rest_areas, torch.full((m.num_faces,), 2.0 * 1.5 / (2 * nx * ny),
                                                   dtype=D))
    # counter-clockwise in uv
    fuv = m.face_uv
    d1, d2 = fuv[:, 1] - fuv[:, 0], fuv[:, 2] - fuv[:, 0]
    assert (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0] > 0).all()
    # edges: E = V + F - 1 for a disk (Euler characteristic 1)
    assert m.edges.shape[0] == m.num_vertices + m.num_faces - 1
    assert m.boundary_edges.shape[0] == 2 * (nx + ny)
    assert m.hinges.shape[0] == m.edges.shape[0] - m.boundary_edges.shape[0]


def test_grid_diagonals_differ():
    a = grid(2, 2, diagonal="alternate").faces
    s = grid(2, 2, diagonal="same").faces
    assert not torch.equal(a, s)
    # "same": every cell split along (i, j)-(i+1, j+1)
    assert s[0].tolist() == [0, 1, 4] and s[1].tolist() == [0, 4, 3]
    # "alternate": the second cell uses the other diagonal
    assert a[2].tolist() == [1, 2, 4] and a[3].tolist() == [2, 5, 4]


def test_grid_xz_plane_and_origin():
    m = grid(2, 2, size=1.0, plane="xz", origin=(1.0, 2.0, 3.0))
    top = grid_corners(2, 2)["top_right"]
    assert torch.allclose(m.vertices[top], torch.tensor([2.0, 2.0, 4.0], dtype=D))
    assert torch.allclose(m.vertices[:, 1], torch.full((9,), 2.0, dtype=D))


def test_grid_corners():
    c = grid_corners(3, 2)
    assert c == {"bottom_left": 0, "bottom_right": 3, "top_left": 8, "top_right": 11}
    m = grid(3, 2)
    assert m.uv[c["top_left"]].tolist() == [0.0, 1.0]


def test_grid_bad_arguments():
    with pytest.raises(ValueError, match="nx"):
        grid(0, 2)
    with pytest.raises(ValueError, match="plane"):
        grid(2, 2, plane="yz")
    with pytest.raises(ValueError, match="diagonal"):
        grid(2, 2, diagonal="x")
    with pytest.raises(ValueError, match="size"):
        grid(2, 2, size=-1.0)


# --- topology --------------------------------------------------------------------------------


def test_edges_sorted_unique():
    m = grid(3, 3)
    e = m.edges
    assert (e[:, 0] < e[:, 1]).all()
    keys = e[:, 0] * m.num_vertices + e[:, 1]
    assert (keys[1:] > keys[:-1]).all()  # unique and lexicographically sorted
    assert e.dtype == torch.int64


def test_hinge_convention_grid():
    m = grid(4, 3)
    check_hinge_convention(m)
    assert (m.hinges[:, 0] < m.hinges[:, 1]).all()
    assert torch.equal(m.edges[m.hinge_edges], m.hinges[:, :2])


def test_hinge_convention_random_mesh():
    # Delaunay triangulation of random points, oriented counter-clockwise, vertices shuffled
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(0)
    p = rng.random((40, 2))
    tri = Delaunay(p).simplices
    d1, d2 = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
    flip = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0] < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    perm = rng.permutation(40)
    inv = np.argsort(perm)
    x = np.c_[p[perm], rng.random(40) * 0.1]
    faces = inv[tri]
    m = Mesh(torch.tensor(x), torch.tensor(faces), uv=torch.tensor(p[perm]))
    check_hinge_convention(m)
    assert m.hinges.shape[0] + m.boundary_edges.shape[0] == m.edges.shape[0]


def test_topology_is_cached_and_shared():
    m = grid(2, 2)
    assert m.edges is m.edges
    m2 = m.with_vertices(m.vertices + 1.0)
    assert m2.edges is m.edges
    assert torch.allclose(m2.vertices, m.vertices + 1.0)
    c = m.copy()
    assert torch.equal(c.edges, m.edges) and c.vertices is not m.vertices


def test_with_vertices_keeps_grad():
    m = grid(1, 1)
    x = m.vertices.clone().requires_grad_(True)
    m2 = m.with_vertices(x)
    m2.world_areas().sum().backward()
    assert x.grad is not None
    with pytest.raises(MeshError, match="vertices"):
        m.with_vertices(torch.zeros(3, 3, dtype=D))


# --- validation ------------------------------------------------------------------------------


def test_valid_square():
    x, f, uv = square()
    m = Mesh(x, f, uv=uv)
    assert m.has_material_coords
    # face 1 = (0, 2, 3) runs 0 -> 2, face 0 = (0, 1, 2) runs 2 -> 0
    assert m.hinges.tolist() == [[0, 2, 3, 1]] and m.hinge_faces.tolist() == [[1, 0]]


@pytest.mark.parametrize(
    "make, pattern",
    [
        (lambda x, f, uv: (x, f.double(), uv), "faces must have an integer dtype"),
        (lambda x, f, uv: (x[:, :2], f, uv), r"vertices must have shape \(N, 3\)"),
        (lambda x, f, uv: (x, f[:, :2], uv), r"faces must have shape \(F, 3\)"),
        (lambda x, f, uv: (x, f, uv[:3]), "uv must have shape"),
        (lambda x, f, uv: (x, torch.tensor([[0, 1, 4], [0, 2, 3]]), uv), "out of range in face 0"),
        (lambda x, f, uv: (x, torch.tensor([[0, 1, 2], [-1, 2, 3]]), uv),
         "negative vertex index in face 1"),
        (lambda x, f, uv: (x, torch.tensor([[0, 1, 2], [0, 2, 2]]), uv),
         "repeated vertex in face 1"),
    ],
)
def test_validation_errors_basic(make, pattern):
    x, f, uv = make(*square())
    with pytest.raises(MeshError, match=pattern):
        Mesh(x, f, uv=uv)


def test_duplicate_faces():
    x, f, uv = square()
    f = torch.tensor([[0, 1, 2], [0, 2, 3], [2, 0, 1]])
    with pytest.raises(MeshError, match="duplicate faces 0 and 2"):
        Mesh(x, f, uv=uv)


def test_zero_area_material_space():
    x, f, uv = square()
    uv[2] = torch.tensor([0.5, 0.0], dtype=D)  # vertex 2 on the segment 0-1 in uv
    with pytest.raises(MeshError, match="zero-area face 0 in material space"):
        Mesh(x, f, uv=uv)


def test_zero_area_world_space():
    x, f, uv = square()
    x[2] = torch.tensor([0.5, 0.0, 0.0], dtype=D)
    with pytest.raises(MeshError, match="zero-area face 0 in world space"):
        Mesh(x, f, uv=uv)


def test_non_manifold_edge():
    x = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], dtype=D)
    f = torch.tensor([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(MeshError, match="non-manifold edge .* shared by 3 faces"):
        Mesh(x, f)


def test_inconsistent_orientation():
    x, f, uv = square()
    f = torch.tensor([[0, 1, 2], [0, 3, 2]])
    with pytest.raises(MeshError, match="inconsistent orientation: faces 0 and 1"):
        Mesh(x, f)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite(bad):
    x, f, uv = square()
    x2 = x.clone()
    x2[3, 1] = bad
    with pytest.raises(MeshError, match="vertices must be finite, vertex 3"):
        Mesh(x2, f, uv=uv)
    uv2 = uv.clone()
    uv2[1, 0] = bad
    with pytest.raises(MeshError, match="uv must be finite, vertex 1"):
        Mesh(x, f, uv=uv2)


def test_unreferenced_vertex():
    x, f, uv = square()
    x = torch.cat([x, torch.tensor([[5.0, 5.0, 5.0]], dtype=D)])
    with pytest.raises(MeshError, match="unreferenced vertex 4"):
        Mesh(x, f)


def test_missing_material_coords():
    x, f, _ = square()
    m = Mesh(x, f)  # fine for an obstacle
    assert not m.has_material_coords and m.face_uv is None
    with pytest.raises(MeshError, match="missing material coordinates"):
        m.require_material_coords()
    with pytest.raises(MeshError, match="missing material coordinates"):
        _ = m.rest_areas


def test_validate_false_defers_checks():
    x, f, uv = square()
    m = Mesh(x, torch.tensor([[0, 1, 2], [0, 2, 2]]), uv=uv, validate=False)
    with pytest.raises(MeshError, match="repeated vertex"):
        m.validate()


# --- OBJ -------------------------------------------------------------------------------------


def test_obj_round_trip(tmp_path):
    m = grid(3, 2, size=(1.0, 0.7))
    x = m.vertices + torch.randn(m.num_vertices, 3, dtype=D) * 0.01
    p = tmp_path / "g.obj"
    save_obj(p, m, vertices=x)
    m2 = load_obj(p)
    assert torch.equal(m2.vertices, x)
    assert torch.equal(m2.faces, m.faces)
    assert torch.equal(m2.face_uv, m.face_uv)
    assert torch.equal(m2.uv, m.uv)


def test_obj_seams(tmp_path):
    # Two triangles sharing edge 0-2 in the world but cut apart in material space.
    text = """# seam
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 2 0
vt 3 1
vt 2 1
f 1/1 2/2 3/3
f 1/4 3/5 4/6
"""
    p = tmp_path / "seam.obj"
    p.write_text(text)
    m = load_obj(p)
    assert m.has_material_coords and m.has_seams and m.uv is None
    assert m.face_uv[1, 0].tolist() == [2.0, 0.0]
    assert torch.allclose(m.rest_areas, torch.tensor([0.5, 0.5], dtype=D))
    q = tmp_path / "seam2.obj"
    save_obj(q, m)
    m2 = load_obj(q)
    assert torch.equal(m2.face_uv, m.face_uv)
    assert q.read_text().count("\nvt ") == 6


def test_obj_forms_and_polygons(tmp_path):
    text = """
# a quad with normals, and relative indices
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vn 0 0 1
vt 0 0
vt 1 0
vt 1 1
vt 0 1
o thing
s off
f 1/1/1 2/2/1 3/3/1 4/4/1
"""
    p = tmp_path / "quad.obj"
    p.write_text(text)
    m = load_obj(p)
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1//1 2//1 3//1\n")
    m = load_obj(p)
    assert not m.has_material_coords
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n")
    assert load_obj(p).faces.tolist() == [[0, 1, 2]]


@pytest.mark.parametrize(
    "text, pattern",
    [
        ("v 0 0\n", r":1: 'v' needs 3 numbers"),
        ("v 0 0 0\nv 1 x 0\n", r":2: malformed 'v' line"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", r":4: a face needs at least 3 corners"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", r":4: vertex index 7 out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", r":4: vertex index 0 is invalid"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 a\n", r":4: vertex index 'a' is not an integer"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3\n", r":5: some corners"),
        ("nv 0 0 0\nv 0 0 0\n", r":1: 'nv' before any 'v' line"),
        ("v 0 0 0\nnv 0 0\n", r":2: 'nv' needs 3 numbers"),
        ("v 0 0 0\nny 0 x 0\n", r":2: malformed 'ny' line"),
        ("v 0 0 0\nnv 0 nan 0\n", r":2: 'nv' must be finite"),
    ],
)
def test_malformed_obj(tmp_path, text, pattern):
    p = tmp_path / "bad.obj"
    p.write_text(text)
    with pytest.raises(MeshError, match=pattern) as info:
        load_obj(p)
    assert "bad.obj" in str(info.value)


def test_missing_obj(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        load_obj(tmp_path / "nope.obj")


def test_obj_node_velocities_and_plastic_round_trip(tmp_path):
    """ArcSim's per-node lines: nv (velocity) and ny (plastic embedding) follow their v line;
    nodes without one take zero velocity / their own position; save_obj writes them back."""
    text = "\n".join([
        "vt 0 0", "vt 1 0", "vt 0 1", "vt 1 1",
        "v 0 0 0", "ny 0 0 0", "nv 0.5 -1 2",
        "v 1 0 0.1",
        "v 0 1 0", "nv 0 0 -3",
        "v 1 1 0", "ny 1 1 0.2",
        "f 1/1 2/2 3/3", "f 2/2 4/4 3/3"]) + "\n"
    path = tmp_path / "frame.obj"
    path.write_text(text)
    m = load_obj(path)
    torch.testing.assert_close(m.velocities, torch.tensor(
        [[0.5, -1, 2], [0, 0, 0], [0, 0, -3], [0, 0, 0]], dtype=D))
    torch.testing.assert_close(m.plastic, torch.tensor(
        [[0, 0, 0], [1, 0, 0.1], [0, 1, 0], [1, 1, 0.2]], dtype=D))
    x = m.vertices + 0.25
    v = torch.arange(12, dtype=D).reshape(4, 3) / 7
    out = tmp_path / "saved.obj"
    save_obj(out, m, x, velocities=v)
    back = load_obj(out)
    assert torch.equal(back.vertices, x) and torch.equal(back.velocities, v)
    assert torch.equal(back.plastic, m.plastic)
    plain = tmp_path / "plain.obj"
    save_obj(plain, grid(2, 2))
    g = load_obj(plain)
    assert g.velocities is None and g.plastic is None
    assert "nv" not in plain.read_text() and "ny" not in plain.read_text()


def test_mesh_velocities_shape_is_checked():
    g = grid(2, 2)
    with pytest.raises(MeshError, match=r"velocities must have shape \(9, 3\)"):
        Mesh(g.vertices, g.faces, face_uv=g.face_uv, velocities=torch.zeros(8, 3, dtype=D))


# --- seams: coincident vertices, weld ------------------------------------------------------------


def _seam_grid(**kw):
    import seam_meshes

    return seam_meshes.seam_grid(**kw)


def test_coincident_vertices_of_a_cut_grid():
    m = _seam_grid()
    groups = m.coincident_vertices()
    assert [g.tolist() for g in groups] == [[9 * j + 4, 81 + j] for j in range(9)]
    assert grid(8, 8).coincident_vertices() == []
    # the tolerance: 1e-9 of the mean edge by default, or given in metres
    x = m.vertices.clone()
    x[81:] += torch.tensor([1e-6, 0.0, 0.0], dtype=D)
    moved = m.with_vertices(x)
    assert moved.coincident_vertices() == []
    assert len(moved.coincident_vertices(tol=1e-5)) == 9
    with pytest.raises(MeshError, match="tol must be a finite distance"):
        m.coincident_vertices(tol=-1.0)


def test_coincident_vertices_joined_by_an_edge_are_no_seam():
    from diffcloth.mesh_checks import coincident_vertex_groups

    x = torch.tensor([[0, 0, 0], [0, 0, 0], [1, 0, 0]], dtype=D)
    assert coincident_vertex_groups(x, torch.tensor([[0, 1, 2]])) == []
    # three at one point, two of them joined: one group through the third
    x = torch.tensor([[0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 1, 0], [1, 1, 0]],
                     dtype=D)
    groups = coincident_vertex_groups(x, torch.tensor([[0, 1, 2], [3, 5, 4]]))
    assert [g.tolist() for g in groups] == [[0, 1, 3]]


def test_coincident_vertices_in_cells_of_the_hash_grid():
    """Vertices within the tolerance across a cell boundary of the hash grid are found, any
    scale, and a large mesh without seams has none."""
    from diffcloth.mesh_checks import coincident_vertex_groups

    g = grid(40, 40)
    x = torch.cat([g.vertices, g.vertices[:3] + torch.tensor([0.3e-10, -0.2e-10, 0.1e-10],
                                                            dtype=D)])
    faces = torch.cat([g.faces, torch.tensor([[1681, 1682, 1683]])])
    groups = coincident_vertex_groups(x, faces, tol=1e-10)
    assert [gr.tolist() for gr in groups] == [[0, 1681], [1, 1682], [2, 1683]]
    scaled = coincident_vertex_groups(x * 1e4, faces, tol=1e-6)
    assert [gr.tolist() for gr in scaled] == [gr.tolist() for gr in groups]
    assert coincident_vertex_groups(g.vertices, g.faces) == []


def test_weld_a_cut_grid():
    m = _seam_grid()
    w = m.weld()
    g = grid(8, 8, size=0.6, origin=(-0.3, -0.3, 0.05))
    assert (m.num_vertices, w.num_vertices, w.num_faces) == (90, 81, 128)
    assert torch.equal(w.vertices, g.vertices)  # the duplicates were the last vertices
    assert torch.equal(w.faces, g.faces)
    assert torch.equal(w.face_uv, m.face_uv)  # per corner, as they were
    assert w.coincident_vertices() == []
    again = w.weld()  # idempotent
    assert torch.equal(again.vertices, w.vertices) and torch.equal(again.faces, w.faces)
    assert torch.equal(again.face_uv, w.face_uv)
    assert w.hinges.shape[0] == g.hinges.shape[0] > m.hinges.shape[0]  # the seam bends again


def test_weld_keeps_material_seams_and_merges_node_data():
    """Two panels of different material coordinates sewn along a line: the welded mesh has a
    seam of its material space only; velocities and plastic positions take the group mean."""
    x = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0]],
                     dtype=D)
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]])
    face_uv = torch.tensor([[[0, 0], [1, 0], [1, 1]], [[5, 0], [6, 0], [5, 1]]], dtype=D)
    vel = torch.zeros(6, 3, dtype=D)
    vel[1], vel[3] = torch.tensor([1.0, 0, 0]), torch.tensor([3.0, 0, 0])
    m = Mesh(x, faces, face_uv=face_uv, velocities=vel, plastic=x + 0.5)
    assert [g.tolist() for g in m.coincident_vertices()] == [[1, 3], [2, 5]]
    w = m.weld()
    assert w.faces.tolist() == [[0, 1, 2], [1, 3, 2]]
    assert torch.equal(w.face_uv, face_uv) and w.has_seams
    assert w.velocities[1].tolist() == [2.0, 0.0, 0.0]
    assert torch.equal(w.plastic, w.vertices + 0.5)
    assert w.hinges.tolist() == [[1, 2, 0, 3]]


def test_weld_tolerance_and_gradient():
    m = _seam_grid()
    x = m.vertices.clone()
    x[81:] += torch.tensor([0.0, 0.0, 1e-6], dtype=D)
    apart = m.with_vertices(x)
    assert apart.weld().num_vertices == 90  # 1 um apart: not coincident at 1e-9 of an edge
    w = apart.weld(tol=1e-5)
    assert w.num_vertices == 81
    assert float(w.vertices[4, 2] - x[4, 2]) == pytest.approx(0.5e-6, rel=1e-6)  # the mean
    xg = x.clone().requires_grad_()
    m.with_vertices(xg).weld(tol=1e-5).vertices[4, 2].backward()
    assert xg.grad[4, 2] == 0.5 and xg.grad[81, 2] == 0.5


def test_weld_errors():
    # a doubled layer: the same triangle twice
    x = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=D)
    doubled = Mesh(torch.cat([x, x]), torch.tensor([[0, 1, 2], [3, 4, 5]]),
                   uv=torch.cat([x, x])[:, :2])
    with pytest.raises(MeshError, match=r"weld would make an invalid mesh .*duplicate faces"):
        doubled.weld()
    # three panels sewn along one line: a non-manifold edge
    p = torch.tensor([[0, 0, 0], [0, 1, 0]], dtype=D)
    wings = torch.tensor([[1, 0.5, 0], [-1, 0.5, 0], [0, 0.5, 1]], dtype=D)
    xs = torch.cat([p, wings[:1], p, wings[1:2], p, wings[2:]])
    faces = torch.tensor([[0, 2, 1], [3, 4, 5][::-1], [6, 7, 8]])
    corner_uv = torch.tensor([[0, 0], [1, 0], [0, 1]], dtype=D)
    three = Mesh(xs, faces, face_uv=corner_uv.expand(3, 3, 2), validate=False)
    with pytest.raises(MeshError, match=r"weld would make an invalid mesh .*non-manifold edge"):
        three.weld()
    # a face whose two corners are coincident through a third vertex
    x = torch.tensor([[0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 1, 0], [1, 1, 0]],
                     dtype=D)
    bad = Mesh(x, torch.tensor([[0, 1, 2], [3, 5, 4]]), validate=False)
    with pytest.raises(MeshError, match=r"weld would make face 0 .* degenerate"):
        bad.weld()


def test_obj_with_an_unwelded_seam_warns(tmp_path):
    p = tmp_path / "panels.obj"
    save_obj(p, _seam_grid())
    with pytest.warns(UserWarning, match=r"panels\.obj: 18 vertices in 9 group\(s\) lie at the "
                                         r"same position without sharing an edge .*"
                                         r"load_obj\(path, weld=True\) or mesh\.weld\(\)"):
        m = load_obj(p)
    assert m.num_vertices == 90
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        w = load_obj(p, weld=True)
        save_obj(tmp_path / "plain.obj", grid(3, 3))
        load_obj(tmp_path / "plain.obj")
    assert w.num_vertices == 81 and torch.equal(w.face_uv, m.face_uv)
