"""Collision response for a cloth step: no penetration after random drops (checked by an
independent segment-triangle intersection test), status and fallback, op checks, the broad
phase's trees kept across calls, the impact rules and collision aliases (the gradients:
tests/test_collide_gradients.py)."""

import threading
import warnings

import numpy as np
import pytest
import torch
from collide_scenes import (
    OBSTACLES,
    f64,
    grid,
    penetrations,
    random_rotation,
    segment_triangle_hits,
    tiny_scene,
)

from diffcloth import _collision_ops, collision, obstacles


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("name", list(OBSTACLES))
def test_random_drop_onto_obstacle_does_not_penetrate(name, seed):
    rng = np.random.default_rng(seed)
    ov, of = OBSTACLES[name]()
    v, faces = grid(6, 0.7)
    R = random_rotation(rng, 0.4)
    xs = v.numpy() @ R.T + np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.0])
    xs[:, 2] += 0.03 - xs[:, 2].min()  # every obstacle's top is at z = 0
    xe = xs + np.array([0.0, 0.0, -rng.uniform(0.15, 0.4)]) + rng.normal(0, 0.02, xs.shape)
    xs, xe = torch.tensor(xs), torch.tensor(xe)
    assert penetrations(xs, faces, (ov, of)) == 0
    mass = torch.full((xs.shape[0],), 0.01, dtype=f64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        z, status = collision.resolve(xs, xe, faces, mass, (ov, ov, of), thickness=1e-3)
    assert status.impacts > 0
    assert penetrations(z, faces, (ov, of)) == 0
    inside = INSIDE.get(name)
    if inside is not None:  # tunnelling would show as vertices inside the solid
        assert inside(xe.numpy()).any()
        assert not inside(z.numpy()).any()


INSIDE = {
    "plane": lambda p: p[:, 2] < 0,
    "box": lambda p: (np.abs(p[:, :2]) < 0.3).all(1) & (p[:, 2] < 0) & (p[:, 2] > -0.4),
}


@pytest.mark.parametrize("seed", range(3))
def test_sheet_falling_through_sheet_does_not_penetrate(seed):
    rng = np.random.default_rng(seed)
    v, f = grid(5, 0.6)
    top = v.numpy() @ random_rotation(rng, 0.3).T + np.array([0.05, 0.0, 0.1])
    bottom = v.numpy()
    xs = np.concatenate([top, bottom])
    faces = torch.cat([f, f + v.shape[0]])
    xe = xs.copy()
    xe[: len(top)] += np.array([0.0, 0.0, -0.25]) + rng.normal(0, 0.01, top.shape)
    xe[len(top) :] += np.array([0.0, 0.0, -0.05]) + rng.normal(0, 0.01, bottom.shape)
    xs, xe = torch.tensor(xs), torch.tensor(xe)
    assert penetrations(xs, faces) == 0
    n_top = len(top)

    def top_vertices_below_bottom(x):
        # vertical rays up from the top sheet's vertices that cross the bottom sheet
        x = np.asarray(x)
        P = np.concatenate([x[:n_top], x[:n_top] + [0.0, 0.0, 10.0]])
        rays = np.stack([np.arange(n_top), np.arange(n_top) + n_top], 1)
        return len(segment_triangle_hits(P, rays, x, np.asarray(f) + n_top))

    assert top_vertices_below_bottom(xs) == 0
    assert top_vertices_below_bottom(xe) > 0  # the candidate step tunnels through
    mass = torch.full((xs.shape[0],), 0.01, dtype=f64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        z, status = collision.resolve(xs, xe, faces, mass, thickness=1e-3)
    assert status.impacts > 0
    assert penetrations(z, faces) == 0
    assert top_vertices_below_bottom(z) == 0


def _tiny_scene_collide():
    xs, xe, faces, mass, os_, oe, of = tiny_scene()
    return _collision_ops.collide(xs, xe, faces, collision.mesh_edges(faces), mass, os_, oe, of,
                                  collision.mesh_edges(of), True, 1e-3, 30)


def test_collide_names_its_outputs():
    assert tuple(torch.ops.diffcloth.collide_fields()) == collision.CollideResult._fields
    out = _tiny_scene_collide()
    assert isinstance(out, collision.CollideResult)
    xs, xe, faces, mass, os_, oe, of = tiny_scene()
    z, status = collision.resolve(xs, xe, faces, mass, (os_, oe, of), thickness=1e-3)
    assert torch.equal(out.z, z) and out.counts()[:3] == (1, 4, status.zones)
    assert out.verts.shape == (4, 4) and out.impact_x_end.shape == (4, 4, 3)
    assert out.in_qp.all() and (out.lam > 0).any() and not out.frozen.any()
    assert out.kind.tolist() == [collision.VERTEX_FACE] * 4 and out.timing.shape == (2,)


def test_infeasible_pinch_falls_back_with_a_warning():
    # A vertex starts between a floor and a ceiling closer than the thickness and moves down.
    floor = torch.tensor([[-1, -1, 0.0], [1, -1, 0.0], [0, 1, 0.0]], dtype=f64)
    ceiling = floor + torch.tensor([0, 0, 1e-4], dtype=f64)
    ov = torch.cat([floor, ceiling])
    of = torch.tensor([[0, 1, 2], [3, 5, 4]])
    xs = torch.tensor([[0, 0, 5e-5], [0.1, 0, 5e-5], [0, 0.1, 5e-5]], dtype=f64)
    xe = xs - torch.tensor([0, 0, 0.1], dtype=f64)
    faces = torch.tensor([[0, 1, 2]])
    with pytest.warns(RuntimeWarning, match="fell back"):
        z, status = collision.resolve(
            xs, xe, faces, torch.ones(3, dtype=f64), (ov, ov, of), thickness=1e-3
        )
    assert status.fallback and not status.converged and status.fallback_zones >= 1
    torch.testing.assert_close(z, xs)  # the rigid zone keeps its start positions


def test_validation_errors():
    xs, xe, faces, mass, os_, oe, of = tiny_scene()
    with pytest.raises(ValueError, match="faces"):
        collision.resolve(xs, xe, faces + 10, mass)
    with pytest.raises(ValueError, match="x_end"):
        collision.resolve(xs, xe[:3], faces, mass)
    with pytest.raises(ValueError, match="mass"):
        collision.resolve(xs, xe, faces, -mass)
    with pytest.raises(ValueError, match="thickness"):
        collision.resolve(xs, xe, faces, mass, thickness=-1.0)
    with pytest.raises(TypeError, match="x_start"):
        collision.resolve(xs.float(), xe, faces, mass)


@pytest.mark.parametrize("max_iterations,fallback", [(1, True), (2, True), (30, False)])
def test_iteration_limit_falls_back_without_penetration(max_iterations, fallback):
    # A shrinking, falling, noisy sheet with self-collision needs three rounds.
    v, faces = grid(17, 1.0)
    rng = np.random.default_rng(0)
    xs = v.clone()
    xs[:, 2] = 0.01
    xe = xs * torch.tensor([0.6, 0.6, 1.0], dtype=f64) - torch.tensor([0, 0, 0.15], dtype=f64)
    xe = xe + torch.tensor(rng.normal(0, 0.03, xe.shape))
    assert penetrations(xs, faces) == 0 and penetrations(xe, faces) > 0
    mass = torch.full((len(v),), 1e-3, dtype=f64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        z, status = collision.resolve(
            xs, xe, faces, mass, thickness=1e-3, max_iterations=max_iterations
        )
    assert penetrations(z, faces) == 0
    assert status.iterations <= max_iterations
    assert status.fallback == any(issubclass(w.category, RuntimeWarning) for w in caught)
    assert status.converged != status.fallback
    assert status.fallback == fallback and status.impacts > 100


# --- regressions: fallback zone count ----------------------------------------------------------


def test_fallback_reports_its_zones():
    # Two triangles pinched apart: every vertex's impacts (vertex - floor, vertex - ceiling)
    # share no cloth vertex with another's, so each of the 6 vertices is its own rigid zone.
    floor = torch.tensor([[-1, -1, 0.0], [1, -1, 0.0], [0, 1, 0.0]], dtype=f64)
    ceiling = floor + torch.tensor([0, 0, 1e-4], dtype=f64)
    one = torch.cat([floor, ceiling])
    ov = torch.cat([one, one + torch.tensor([5.0, 0, 0], dtype=f64)])
    of = torch.tensor([[0, 1, 2], [3, 5, 4], [6, 7, 8], [9, 11, 10]])
    tri = torch.tensor([[0, 0, 5e-5], [0.1, 0, 5e-5], [0, 0.1, 5e-5]], dtype=f64)
    xs = torch.cat([tri, tri + torch.tensor([5.0, 0, 0], dtype=f64)])
    xe = xs - torch.tensor([0, 0, 0.1], dtype=f64)
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]])
    with pytest.warns(RuntimeWarning, match="fell back to 6 rigid"):
        z, status = collision.resolve(
            xs, xe, faces, torch.ones(6, dtype=f64), (ov, ov, of), thickness=1e-3
        )
    assert status.fallback and status.fallback_zones == 6
    torch.testing.assert_close(z, xs)


# --- broad-phase trees kept across calls ---------------------------------------------------------


def _collide_args(scene):
    rng = np.random.default_rng(0)
    if scene == "drop":  # a sheet dropped onto a plane
        ov, of = obstacles.plane(2.0, resolution=3)
        v, faces = grid(6, 0.7)
        xs = v.numpy() @ random_rotation(rng, 0.4).T
        xs[:, 2] += 0.03 - xs[:, 2].min()
        xe = xs + np.array([0.0, 0.0, -0.3]) + rng.normal(0, 0.02, xs.shape)
    else:  # a sheet falling through another one, no obstacle
        v, f = grid(5, 0.6)
        top = v.numpy() @ random_rotation(rng, 0.3).T + np.array([0.05, 0.0, 0.1])
        xs = np.concatenate([top, v.numpy()])
        faces = torch.cat([f, f + v.shape[0]])
        xe = xs.copy()
        xe[: len(top)] += np.array([0.0, 0.0, -0.25]) + rng.normal(0, 0.01, top.shape)
        xe[len(top) :] += np.array([0.0, 0.0, -0.05]) + rng.normal(0, 0.01, top.shape)
        ov, of = torch.zeros(0, 3, dtype=f64), torch.zeros(0, 3, dtype=torch.long)
    mass = torch.full((xs.shape[0],), 0.01, dtype=f64)
    return (torch.tensor(xs), torch.tensor(xe), faces, collision.mesh_edges(faces), mass, ov,
            ov, of, collision.mesh_edges(of), True, 1e-3, 30)


def _impacts(out):
    kind, verts, iteration = out.kind.tolist(), out.verts.tolist(), out.iteration.tolist()
    return sorted(zip(kind, map(tuple, verts), iteration))


def test_two_meshes_alternating_on_one_thread_match_fresh_results():
    args = {s: _collide_args(s) for s in ("drop", "sheets")}

    def fresh(scene):  # on a new thread: no trees kept from earlier calls
        box = []
        collide = _collision_ops.collide
        thread = threading.Thread(target=lambda: box.append(collide(*args[scene])))
        thread.start()
        thread.join()
        return box[0]

    expected = {s: fresh(s) for s in args}
    assert all(expected[s].counts().impacts > 0 for s in args)  # impacts in both scenes
    for scene in ["drop", "sheets"] * 3:
        out = _collision_ops.collide(*args[scene])
        assert _impacts(out) == _impacts(expected[scene])
        # impacts in an order independent of the trees: the same results, bit for bit
        for name in collision.CollideResult._fields:
            if name not in ("timing", "rounds"):  # wall times
                assert torch.equal(getattr(out, name), getattr(expected[scene], name)), name
        counts = [r[:3] for r in out.round_rows()]  # the rest are wall times
        assert counts == [r[:3] for r in expected[scene].round_rows()]


def _vertex_past_triangle(px):
    """A triangle in z = 0 and a second one whose vertex p moves from z = 0.1 to z = -0.1 at
    x = px, y = 0.5 (the triangle's edge is at x = 0); its other corners are far out at x < 0."""
    xs = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                       [px, 0.5, 0.1], [-2, 0.5, 1], [-2, 1, 1]], dtype=torch.float64)
    xe = xs.clone()
    xe[3, 2] = -0.1
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]])
    return xs, xe, faces, torch.full((6,), 0.01, dtype=torch.float64)


@pytest.mark.parametrize("rules", ["thickness", "arcsim"])
def test_rules_resolve_a_crossing(rules):
    xs, xe, faces, m = _vertex_past_triangle(0.2)
    z, st = collision.resolve(xs, xe, faces, m, thickness=5e-4, rules=rules)
    assert st.impacts >= 1 and st.converged
    n = torch.linalg.cross(z[1] - z[0], z[2] - z[0])
    gap = float(((z[3] - z[0]) * n).sum() / n.norm())
    assert gap >= 5e-4 - 1e-6  # on its side, at the thickness (along the normal at impact)


def test_arcsim_rules_leave_a_near_miss_to_the_repulsion():
    """Passing 0.3 mm outside the triangle's edge is an impact under the thickness rule (closer
    than 0.5 mm at the coplanarity time) but not under ArcSim's (the vertex never meets the
    face, and no edges cross)."""
    xs, xe, faces, m = _vertex_past_triangle(-3e-4)
    z, st = collision.resolve(xs, xe, faces, m, thickness=5e-4, rules="thickness")
    assert st.impacts >= 1 and not torch.equal(z, xe)
    z, st = collision.resolve(xs, xe, faces, m, thickness=5e-4, rules="arcsim")
    assert st.impacts == 0 and torch.equal(z, xe)
    with pytest.raises(ValueError, match="rules: expected one of"):
        collision.resolve(xs, xe, faces, m, rules="ArcSim")


@pytest.mark.parametrize("shift", [2.0, 5.0])
def test_self_impacts_depend_on_the_relative_motion_only(shift):
    """The self queries' broad phase sweeps the motion less its mean displacement when that is
    longer than two mean edges and halves the mean motion (a fast-flying cloth): the same
    impacts as the motion with that displacement taken out, which the world-frame trees
    handle, and the response moved by it."""
    args = list(_collide_args("sheets"))
    xs, xe = args[0], args[1]
    xe = xe + torch.tensor([shift, -0.5 * shift, 0.0], dtype=f64)  # flying: 5 m in one step
    d = (xe - xs).mean(0)
    edges = args[3]
    mean_edge = float((xs[edges[:, 0]] - xs[edges[:, 1]]).norm(dim=1).mean())
    assert float(d.norm()) > 2 * mean_edge  # the cloth's own frame
    assert float((xe - xs - d).norm(dim=1).mean()) < 0.5 * float((xe - xs).norm(dim=1).mean())
    flying = _collision_ops.collide(*[xs, xe] + args[2:])
    still = _collision_ops.collide(*[xs, xe - d] + args[2:])  # no mean displacement
    assert still.counts().impacts > 0
    assert _impacts(flying) == _impacts(still)
    torch.testing.assert_close(flying.t, still.t, rtol=0, atol=1e-9)
    torch.testing.assert_close(flying.z, still.z + d, rtol=0, atol=1e-9)


# --- collision aliases (seams) -------------------------------------------------------------------


def test_collide_skips_impacts_sharing_an_alias():
    """The cut grid of tests/seam_meshes.py, its right side 5e-5 m above the left (closer than
    the thickness), falling onto itself folded: without the aliases the seam's sides make
    impacts with each other, with them none shares a representative, and the identity map is
    no map at all."""
    from seam_meshes import seam_grid

    mesh = seam_grid()
    m_aliases = torch.arange(90)
    m_aliases[81:] = torch.arange(9) * 9 + 4
    xs = mesh.vertices.clone()
    xs[81:, 2] += 5e-5
    xe = xs + torch.tensor([0.0, 0.0, -0.01], dtype=f64)
    xe[81:, 2] -= 1e-4  # the right side's seam passes through the left's
    faces, edges = mesh.faces, collision.mesh_edges(mesh.faces)
    mass = torch.full((90,), 1e-3, dtype=f64)
    none = torch.zeros(0, 3, dtype=f64)
    args = [xs, xe, faces, edges, mass, none, none, torch.zeros(0, 3, dtype=torch.int64),
            torch.zeros(0, 2, dtype=torch.int64), True, 1e-4, 30, 0, None, True, True]
    plain = _collision_ops.collide(*args, None)
    same = _collision_ops.collide(*args, torch.arange(90))
    assert torch.equal(plain.z, same.z) and torch.equal(plain.verts, same.verts)
    rep = m_aliases[plain.verts]

    def shared(rep, kind):
        vf = kind == collision.VERTEX_FACE
        return torch.where(vf, (rep[:, :1] == rep[:, 1:]).any(1),
                           (rep[:, :2, None] == rep[:, None, 2:]).any((1, 2)))

    assert shared(rep, plain.kind).any()
    aliased = _collision_ops.collide(*args, m_aliases)
    assert not shared(m_aliases[aliased.verts], aliased.kind).any()
    with pytest.raises(ValueError, match=r"collide: aliases: expected shape \(90,\)"):
        _collision_ops.collide(*args, torch.arange(89))
    z, status = collision.resolve(xs, xe, faces, mass, edges=edges, thickness=1e-4,
                                  aliases=m_aliases)
    assert torch.equal(z, aliased.z) and status.impacts == aliased.counts().impacts
