"""Whole simulations with contact: no cloth edge passes through an obstacle triangle or a
non-adjacent cloth triangle after any step (checked by an independent segment-triangle test
written here), in a cloth dropped on a box, over a sphere, crumpled into an upside-down pyramid
(32x32, heavy self-contact) and thrown at a wall at 20 m/s; a rollout gradient through contact
against central finite differences; scenes without contact run no collision code; regressions
of flat cloth in contact with itself at rest; the obstacle meshes' orientation.

The pyramid runs here for the first steps of heavy contact only (the whole fall is in
experiments/ablation_pyramid.py). The counts are printed by the last test.
"""

import warnings

import numpy as np
import pytest
import summary
import torch

import diffcloth as dc
from diffcloth import collision, obstacles

f64 = torch.float64
SECTION = "collision scenes: impacts, rounds and penetration checks"


# --- independent intersection test ---------------------------------------------------------


def _edges(faces):
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return torch.unique(torch.sort(e, dim=1).values, dim=0)


def segment_triangle_crossings(P, edges, Q, tris, skip_shared=False, chunk=512):
    """Number of (segment, triangle) pairs where segment P[e0] P[e1] crosses triangle
    Q[tris] (Moller-Trumbore with a bounding-box prefilter). With ``skip_shared``, pairs that
    share a vertex index are ignored (P and Q the same mesh)."""
    if len(edges) == 0 or len(tris) == 0:
        return 0
    T = Q[tris]  # (F, 3, 3)
    tlo, thi = T.min(1).values, T.max(1).values
    count = 0
    for s in range(0, len(edges), chunk):
        e = edges[s:s + chunk]
        p0, p1 = P[e[:, 0]], P[e[:, 1]]
        elo, ehi = torch.minimum(p0, p1), torch.maximum(p0, p1)
        near = ((elo[:, None] <= thi[None]) & (tlo[None] <= ehi[:, None])).all(-1)
        if skip_shared:
            near &= ~(e[:, None, :, None] == tris[None, :, None, :]).any((2, 3))
        ei, ti = near.nonzero(as_tuple=True)
        if len(ei) == 0:
            continue
        o, d = p0[ei], p1[ei] - p0[ei]
        a, b, c = T[ti, 0], T[ti, 1], T[ti, 2]
        e1, e2 = b - a, c - a
        h = torch.linalg.cross(d, e2)
        det = (e1 * h).sum(-1)
        ok = det.abs() > 1e-18
        inv = torch.where(ok, 1 / torch.where(ok, det, torch.ones_like(det)), torch.zeros_like(det))
        sv = o - a
        u = (sv * h).sum(-1) * inv
        q = torch.linalg.cross(sv, e1)
        v = (d * q).sum(-1) * inv
        t = (e2 * q).sum(-1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)
        count += int(hit.sum())
    return count


def intersections(x, faces, obs_x=None, obs_faces=None):
    """Cloth edges through non-adjacent cloth triangles, cloth edges through obstacle
    triangles, obstacle edges through cloth triangles."""
    x = x.detach()
    edges = _edges(faces)
    n = segment_triangle_crossings(x, edges, x, faces, skip_shared=True)
    if obs_x is not None and len(obs_faces):
        obs_x = obs_x.detach()
        n += segment_triangle_crossings(x, edges, obs_x, obs_faces)
        n += segment_triangle_crossings(obs_x, _edges(obs_faces), x, faces)
    return n


def test_intersection_test_finds_a_crossing():
    tri = torch.tensor([[0, 0, 0.0], [1, 0, 0], [0, 1, 0]], dtype=f64)
    P = torch.tensor([[0.2, 0.2, -1.0], [0.2, 0.2, 1.0], [2, 2, -1.0], [2, 2, 1.0]], dtype=f64)
    edges = torch.tensor([[0, 1], [2, 3]])
    assert segment_triangle_crossings(P, edges, tri, torch.tensor([[0, 1, 2]])) == 1


# --- scenes --------------------------------------------------------------------------------


def _scene(mesh, obstacle, material="gray-interlock", velocity=(0.0, 0.0, 0.0), dt=0.01,
           self_collision=True, proximity=True):
    v = torch.tensor(velocity, dtype=f64)
    return dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset(material), velocity=v)],
                    obstacles=[] if obstacle is None else [dc.Obstacle(dc.Mesh(*obstacle))],
                    frame_time=dt, frame_steps=1, self_collision=self_collision,
                    proximity=proximity)


SCENES = {
    # name: (scene factory, steps)
    "box": (lambda: _scene(dc.grid(10, 10, size=0.8, origin=(-0.4, -0.4, 0.05)),
                           obstacles.box((0.4, 0.4, 0.4), center=(0.0, 0.0, -0.2)),
                           velocity=(0.0, 0.0, -1.0)), 40),
    "sphere": (lambda: _scene(dc.grid(10, 10, size=0.8, origin=(-0.4, -0.4, 0.33)),
                              obstacles.uv_sphere(0.3, rings=8, segments=12),
                              velocity=(0.0, 0.0, -1.0)), 40),
    # 32x32 cloth falling into an upside-down square pyramid (the paper's Table 1 scene):
    # the steps from first contact to heavy self-contact.
    "pyramid_32x32": (lambda: _scene(dc.grid(32, 32, size=0.9, origin=(-0.45, -0.45, 0.48)),
                                     obstacles.inverted_pyramid(1.0, 0.5),
                                     velocity=(0.0, 0.0, -3.0), dt=0.02), 10),
    # thrown sideways at 20 m/s against a box (0.2 m per step)
    "thrown_20ms": (lambda: _scene(dc.grid(8, 8, size=0.4, plane="xz", origin=(-0.6, 0.0, 0.0)),
                                   obstacles.box((0.1, 0.8, 0.8), center=(0.0, 0.0, 0.2)),
                                   velocity=(20.0, 0.0, 0.0)), 12),
}


@pytest.mark.parametrize("proximity", [True, False], ids=["proximity", "impacts-only"])
@pytest.mark.parametrize("name", list(SCENES))
def test_no_penetration(name, proximity):
    """Every scene with the proximity constraints (the default) and with the impact response
    alone (``proximity=False``), which then takes all the contact."""
    factory, steps = SCENES[name]
    sim = dc.Simulator(factory().replace(proximity=proximity))
    faces, obs_faces = sim.model.faces, sim.obstacle_faces
    s = sim.reset()
    assert intersections(s.x, faces, s.obstacle_x, obs_faces) == 0
    counts = dict(steps=0, intersections=0, impacts=0, fallbacks=0, max_step_impacts=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fallbacks are counted instead
        with torch.no_grad():
            for _ in range(steps):
                s = sim.step(s)
                counts["steps"] += 1
                counts["intersections"] += intersections(s.x, faces, s.obstacle_x, obs_faces)
                counts["impacts"] += s.status.impacts
                counts["max_step_impacts"] = max(counts["max_step_impacts"], s.status.impacts)
                counts["fallbacks"] += int(s.status.fallback)
                assert torch.isfinite(s.x).all()
    summary.record(SECTION, f"{name:>16} {'proximity' if proximity else 'impacts':>9}: {counts}")
    assert counts["intersections"] == 0
    assert counts["impacts"] > 0
    if name == "pyramid_32x32" and not proximity:
        assert counts["max_step_impacts"] > 1000  # heavy contact
    if name == "thrown_20ms":
        assert float(s.x[:, 0].max()) < -0.05 + 1e-9  # stopped by the wall's face at x = -0.05


# --- gradient through contact ----------------------------------------------------------------


def _drop_on_plane(density=None):
    mesh = dc.grid(3, 3, size=0.3, origin=(-0.15, -0.15, 0.012))
    mat = dc.Material.preset("gray-interlock")
    if density is not None:
        mat.density = density
    scene = dc.Scene(
        cloths=[dc.Cloth(mesh, mat)],
        obstacles=[dc.Obstacle(dc.Mesh(*obstacles.plane(1.0, resolution=1)))],
        frame_time=0.01, frame_steps=1, self_collision=False, proximity=False)
    return dc.Simulator(scene)


def test_still_obstacles_are_one_tensor_and_moving_ones_are_not():
    sim = _drop_on_plane()
    s0 = sim.reset()
    s1 = sim.step(s0)
    # no motion: one tensor at every time, its velocity zero, the same step as with a copy
    assert s1.obstacle_x is s0.obstacle_x is sim.obstacle_positions(0.7)
    start, velocity = sim.obstacles.motion(s1, sim.obstacle_positions(0.02), sim.dt)
    assert start is s1.obstacle_x and not velocity.any()
    copied = sim.step(dc.State(x=s0.x, v=s0.v, obstacle_x=s0.obstacle_x.clone()))
    assert torch.equal(copied.x, s1.x) and torch.equal(copied.v, s1.v)
    # changed in place: built anew from the obstacle's own positions
    rest = sim.obstacle_positions(0.0)
    kept = rest.clone()
    rest += 1.0
    again = sim.obstacle_positions(0.0)
    assert again is not rest and torch.equal(again, kept)
    start, velocity = sim.obstacles.motion(dc.State(x=s0.x, v=s0.v, obstacle_x=rest), again,
                                           sim.dt)
    assert torch.allclose(velocity, torch.full_like(velocity, -1.0 / sim.dt))
    # a motion set afterwards moves it
    ob = sim.scene.obstacles[0]
    ob.motion = dc.Motion([(0.0, dc.Transform()), (1.0, dc.Transform(translate=(0.0, 0.0, 1.0)))])
    moved = sim.obstacle_positions(0.5)
    assert moved is not again
    assert torch.allclose(moved[:, 2] - again[:, 2], torch.full_like(moved[:, 2], 0.5))


STEPS = 5


def _rollout(sim, v0, plane_dz, record=None):
    s = sim.reset()
    s = dc.State(x=s.x, v=v0, obstacle_x=s.obstacle_x)
    base = s.obstacle_x.detach()
    shift = torch.zeros(1, 3, dtype=f64)
    loss = 0
    for _ in range(STEPS):
        pos = base + plane_dz * torch.tensor([[0.0, 0.0, 1.0]], dtype=f64) + shift
        s = sim.step(s, dc.Control(obstacle_positions=pos))
        if record is not None:
            record.append(s.status.impacts)
        loss = loss + (s.x * torch.linspace(0.5, 1.5, s.x.numel(), dtype=f64).reshape(s.x.shape)
                       ).sum() + 0.1 * (s.v ** 2).sum()
    return loss


def test_gradient_through_contact_matches_finite_differences():
    base_sim = _drop_on_plane()
    n = base_sim.num_vertices
    gen = torch.Generator().manual_seed(0)
    v_base = torch.tensor([0.0, 0.0, -1.5], dtype=f64).expand(n, 3) + 0.05 * torch.randn(
        n, 3, generator=gen, dtype=f64)
    rho0 = base_sim.scene.cloths[0].material.density.detach().clone()

    v0 = v_base.clone().requires_grad_()
    dz = torch.zeros((), dtype=f64, requires_grad=True)
    rho = rho0.clone().requires_grad_()
    impacts = []
    loss = _rollout(_drop_on_plane(rho), v0, dz, impacts)
    assert all(k > 0 for k in impacts)  # in contact at every step
    g_v, g_dz, g_rho = torch.autograd.grad(loss, (v0, dz, rho))

    direction = torch.randn(n, 3, generator=gen, dtype=f64)
    checks = {
        "initial velocity": (float((g_v * direction).sum()),
                             lambda e: _rollout(_drop_on_plane(), v_base + e * direction,
                                                torch.zeros((), dtype=f64), impacts_fd)),
        "obstacle position": (float(g_dz),
                              lambda e: _rollout(_drop_on_plane(), v_base,
                                                 torch.tensor(e, dtype=f64), impacts_fd)),
        "density": (float(g_rho), lambda e: _rollout(_drop_on_plane(rho0 + e), v_base,
                                                     torch.zeros((), dtype=f64), impacts_fd)),
    }
    errors = {}
    with torch.no_grad():
        for name, (analytic, f) in checks.items():
            eps = 1e-6 if name != "density" else 1e-4 * float(rho0)  # FD noise on a small value
            impacts_fd = []
            fp, fm = float(f(eps)), float(f(-eps))
            # the contact set is the same under the perturbation
            assert impacts_fd[:STEPS] == impacts and impacts_fd[STEPS:] == impacts, name
            fd = (fp - fm) / (2 * eps)
            errors[name] = abs(fd - analytic) / max(abs(fd), 1e-8)
            assert analytic == pytest.approx(fd, rel=1e-4, abs=1e-7), name
    summary.record(SECTION, "gradient vs FD: "
                   + ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))


# --- status -----------------------------------------------------------------------------------


def test_scene_without_contact_runs_no_collision_code():
    mesh = dc.grid(4, 4, size=0.5, plane="xz")
    scene = dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock"))],
                     handles=[dc.Handle([20, 24])], self_collision=False)
    sim = dc.Simulator(scene)
    assert not sim.collisions_enabled
    s = sim.reset()
    with collision.record_status() as log:
        for _ in range(3):
            s = sim.step(s)
            assert not s.status.collisions and s.status.impacts == 0
    assert log == []


def test_collision_scene_reports_impacts():
    sim = dc.Simulator(SCENES["box"][0]())
    assert sim.collisions_enabled
    s = sim.reset()
    with collision.record_status() as log, torch.no_grad():
        for _ in range(10):
            s = sim.step(s)
            assert s.status.collisions
    assert len(log) == 10
    assert sum(st.impacts for st in log) > 0
    assert [st.impacts for st in log][-1] == s.status.impacts
    assert all(st.detection_seconds > 0 for st in log)


# --- regressions: pairs in contact at rest ----------------------------------------------------


def _hanging(mesh, held, velocity=None, wind=(0.0, 0.0, 0.0)):
    from diffcloth import Cloth, Handle, Material, Scene, Wind

    cloth = Cloth(mesh, Material.preset("11oz-black-denim"), velocity=velocity)
    return Scene(cloths=[cloth], handles=[Handle(held)], wind=Wind(velocity=wind),
                 gravity=(0.0, 0.0, -9.8), frame_time=0.01, frame_steps=1)


def test_flat_sliver_cloth_has_no_self_impacts():
    # A vertical square with a sliver triangle of height 1e-4 (= the thickness): its apex is
    # within the thickness of the base edge's neighbours in the same plane. Blown out of its
    # plane, the cloth must not collide with itself (it used to: an infeasible QP and a
    # fallback reported with 0 zones).
    from diffcloth import Mesh, Simulator

    uv = torch.tensor([[0, 0], [1, 0], [0.5, 1e-4], [1, 1], [0, 1]], dtype=f64)
    x = torch.stack([uv[:, 0], torch.zeros(5, dtype=f64), uv[:, 1]], dim=1)
    faces = torch.tensor([[0, 1, 2], [0, 2, 4], [2, 1, 3], [2, 3, 4]])
    sim = Simulator(_hanging(Mesh(x, faces, uv=uv), [3, 4], wind=(0.0, 5.0, 0.0)))
    s = sim.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for _ in range(20):
            s = sim.step(s)
            assert s.status.collisions and s.status.impacts == 0 and not s.status.fallback


def test_in_plane_fold_keeps_its_constraint_side_across_rounds():
    # A flat cloth thrown along its own plane folds over itself within that plane: edges touch
    # at t = 0 and the response moves them apart along the plane normal. A later round sees
    # the pair moving the other way; its constraint must keep the first round's side
    # (a flipped one made the zone infeasible and fell back).
    from diffcloth import Simulator
    from diffcloth import grid as dc_grid
    from diffcloth.mesh import grid_corners

    c = grid_corners(4, 4)
    scene = _hanging(dc_grid(4, 4, size=1.0, plane="xz"), [c["top_left"], c["top_right"]],
                     velocity=torch.tensor([20.0, 0.0, 0.0], dtype=f64))
    sim = Simulator(scene)
    s = sim.reset()
    impacts = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for _ in range(30):
            s = sim.step(s)
            impacts += s.status.impacts
            assert s.status.converged and not s.status.fallback
    assert impacts > 0


@pytest.mark.parametrize("name", ["plane", "box", "open_box", "inverted_pyramid", "uv_sphere"])
def test_obstacle_generators(name):
    v, f = getattr(obstacles, name)()
    assert v.dtype == f64 and f.dtype == torch.int64 and v.shape[1] == 3 and f.shape[1] == 3
    assert int(f.min()) == 0 and int(f.max()) == v.shape[0] - 1
    n = torch.linalg.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (n.norm(dim=1) > 0).all()
    if name in ("box", "uv_sphere"):  # closed: every edge in exactly two faces, normals out
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        assert (counts == 2).all()
        outward = (n * (v[f].mean(1) - v.mean(0))).sum(1)
        assert (outward > 0).all()
    if name in ("open_box", "inverted_pyramid", "plane"):  # normals face the cloth's side
        assert (n[:, 2] >= 0).all() and (n[:, 2] > 0).any()


def test_collision_thickness_over_half_an_edge_warns():
    """Self-collision at a thickness over half the shortest edge has no solution: the simulator
    says so when it is built, not after every step has fallen back."""
    mesh = dc.grid(4, 4, size=0.4, origin=(-0.2, -0.2, 0.0))  # 0.1 m edges
    thick = dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock"))],
                     magic=dc.Magic(projection_thickness=0.06))
    with pytest.warns(RuntimeWarning, match="exceeds half the cloth's shortest edge"):
        dc.Simulator(thick)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        dc.Simulator(thick.replace(magic=dc.Magic(projection_thickness=0.04)))
        dc.Simulator(thick.replace(self_collision=False))
