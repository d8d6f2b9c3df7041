"""Parallel and warm-started contact handling gives the same results, bit for bit: the impact
zones, the detection and the proximity pairs with 1 and 2 torch threads, the response with and
without the previous step's contacts as a hint and with and without guessed starts for merged
zones, and the broad phase with its trees kept, refitted or built anew. The work counters show
that the hints and the kept trees were used."""

import dataclasses

import pytest
import torch

import diffcloth as dc
from diffcloth import _collision_ops, collision, obstacles, ops

f64 = torch.float64
# the outputs that are results (timing, rounds: wall times; status: its last entry says how the
# obstacle's trees were met; work: the work)
OUTPUTS = [f for f in collision.CollideResult._fields
           if f not in ("timing", "rounds", "status", "work")]


@pytest.fixture
def threads():
    """Sets torch's thread count for a test and restores it afterwards."""
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)


def grid_cloth(cells, size, z):
    s = torch.linspace(-size / 2, size / 2, cells + 1, dtype=f64)
    X, Y = torch.meshgrid(s, s, indexing="ij")
    x = torch.stack([X.ravel(), Y.ravel(), torch.full_like(X.ravel(), z)], 1)
    m = cells + 1
    faces = []
    for a in range(cells):
        for b in range(cells):
            p, q, r, t = a * m + b, (a + 1) * m + b, (a + 1) * m + b + 1, a * m + b + 1
            faces += [[p, q, r], [p, r, t]]
    return x, torch.tensor(faces)


def box_field(k=3, spacing=0.4):
    """k x k boxes of 0.22 m with their tops at z = 0, `spacing` apart."""
    vs, fs, offset = [], [], 0
    for i in range(k):
        for j in range(k):
            center = ((i - (k - 1) / 2) * spacing, (j - (k - 1) / 2) * spacing, -0.1)
            v, f = obstacles.box((0.22, 0.22, 0.2), center=center)
            vs.append(v)
            fs.append(f + offset)
            offset += v.shape[0]
    return torch.cat(vs), torch.cat(fs)


def many_zones_args(cells=36, k=3):
    """A cloth 1 cm above a field of boxes moving 3 cm down (with noise) in one step: every
    box top holds many small impact zones."""
    ov, of = box_field(k)
    xs, faces = grid_cloth(cells, 1.2, 0.01)
    g = torch.Generator().manual_seed(0)
    xe = xs + torch.tensor([0.0, 0.0, -0.03], dtype=f64)
    xe = xe + 0.002 * torch.randn(xs.shape, generator=g, dtype=f64)
    mass = torch.full((xs.shape[0],), 1e-3, dtype=f64)
    return (xs, xe, faces, collision.mesh_edges(faces), mass, ov, ov, of,
            collision.mesh_edges(of), True, 1e-3, 30, 0)


def assert_same_but_work(a, b):
    for name in OUTPUTS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert a.counts()._replace(obstacle_trees=0) == b.counts()._replace(obstacle_trees=0)
    # the rounds' counts (the rest are wall times)
    assert [r[:3] for r in a.round_rows()] == [r[:3] for r in b.round_rows()]


def assert_same(a, b):
    assert_same_but_work(a, b)
    assert a.work_rows() == b.work_rows()


def test_zones_detection_and_work_are_the_same_with_one_and_two_threads(threads):
    args = many_zones_args()
    threads(1)
    one = _collision_ops.collide(*args)
    threads(2)
    two = _collision_ops.collide(*args)
    assert_same(one, two)
    assert one.counts().converged == 1
    # many zones, and enough constraints for the parallel solve
    assert one.counts().zones >= 50 and one.work_rows()[0].qps >= 50
    assert one.round_rows()[0].impacts >= 256


def test_response_gradient_is_the_same_with_one_and_two_threads(threads):
    xs, xe, faces, _, mass, ov, _, of, *_ = many_zones_args()
    grads = []
    for n in (1, 2):
        threads(n)
        end = xe.clone().requires_grad_()
        obs = ov.clone().requires_grad_()
        z, status = collision.resolve(xs, end, faces, mass, (obs, obs, of), thickness=1e-3)
        (z * torch.linspace(0.5, 1.5, z.numel(), dtype=f64).reshape(z.shape)).sum().backward()
        grads.append((z.detach(), end.grad, obs.grad))
    assert status.zones >= 50
    for a, b in zip(*grads):
        assert torch.equal(a, b)


def confetti(count=300):
    """`count` separate small triangles 4-6 mm above a plane, moving 1 cm down (with noise),
    away from the plane's diagonal edge: one impact zone per vertex, all found in the first
    round."""
    g = torch.Generator().manual_seed(0)
    ov, of = obstacles.plane(2.0, resolution=1)
    c = (torch.rand(3 * count, 1, 2, generator=g, dtype=f64) - 0.5) * 1.6
    c = c[(c[:, 0, 0] - c[:, 0, 1]).abs() > 0.06][:count]
    tri = torch.tensor([[0.0, 0.0], [0.02, 0.0], [0.0, 0.02]], dtype=f64)
    xy = (c + tri).reshape(-1, 2)
    z = 0.004 + 0.002 * torch.rand(3 * count, 1, generator=g, dtype=f64)
    xs = torch.cat([xy, z], 1)
    xe = xs + torch.tensor([0.0, 0.0, -0.01], dtype=f64)
    xe = xe + 0.001 * torch.randn(xs.shape, generator=g, dtype=f64)
    faces = torch.arange(3 * count).reshape(count, 3)
    return xs, xe, faces, torch.full((3 * count,), 1e-3, dtype=f64), ov, of


def test_gradcheck_through_many_zones_on_two_threads(threads):
    # The response's derivative along one direction of the end positions and one of the
    # obstacle's, through 900 zones solved in parallel.
    threads(2)
    xs, xe, faces, mass, ov, of = confetti()
    g = torch.Generator().manual_seed(1)
    d_end, d_obs, w = (torch.randn(t.shape, generator=g, dtype=f64) for t in (xe, ov, xe))

    def loss(t):
        end = xe + 1e-3 * t[0] * d_end
        obs = ov + 1e-3 * t[1] * d_obs
        z, _ = collision.resolve(xs, end, faces, mass, (obs, obs, of), thickness=1e-3,
                                 self_collision=False)
        return (z * w).sum()

    _, status = collision.resolve(xs, xe, faces, mass, (ov, ov, of), thickness=1e-3,
                                  self_collision=False)
    assert status.zones == 900 and status.iterations == 1 and status.converged
    t = torch.zeros(2, dtype=f64, requires_grad=True)
    assert torch.autograd.gradcheck(loss, (t,), eps=1e-6, atol=1e-8, rtol=1e-5)


def sphere_scene(cells, proximity):
    mesh = obstacles.uv_sphere(radius=0.25, rings=16, segments=32)
    cloth = dc.Cloth(dc.grid(cells, cells, size=1.0, origin=(-0.5, -0.5, 0.3)),
                     dc.Material.preset("gray-interlock"))
    return dc.Scene(cloths=[cloth], obstacles=[dc.Obstacle(dc.Mesh(*mesh))], frame_time=0.02,
                    frame_steps=1, self_collision=True, proximity=proximity)


def test_previous_contacts_change_the_work_not_the_rollout():
    # The impacts-only drape: each step's QPs start from the previous step's contacts; a twin
    # rollout that drops them (State.contacts = None) must stay identical.
    sim = dc.Simulator(sphere_scene(16, proximity=False))
    hinted = plain = sim.reset()
    work = {"hinted": 0, "plain": 0}
    used = 0
    with torch.no_grad():
        for _ in range(22):
            hinted = sim.step(hinted)
            plain = sim.step(dataclasses.replace(plain, contacts=None))
            assert torch.equal(hinted.x, plain.x) and torch.equal(hinted.v, plain.v)
            work["hinted"] += hinted.status.qp_work.iterations
            work["plain"] += plain.status.qp_work.iterations
            used += hinted.status.qp_work.hinted > 0 and hinted.status.qp_work.guessed > 0
            assert plain.status.qp_work.hinted == 0
    assert hinted.status.impacts > 1000 and hinted.contacts.shape[1] == 5
    assert used >= 10
    assert work["hinted"] < 0.7 * work["plain"], work


def test_guessed_starts_of_merged_zones_change_nothing_but_the_work():
    args = many_zones_args()
    guessed = _collision_ops.collide(*args, None, True)
    own = _collision_ops.collide(*args, None, False)
    assert_same_but_work(guessed, own)
    assert sum(w.guessed for w in guessed.work_rows()) >= 1
    assert sum(w.guessed for w in own.work_rows()) == 0
    # a later round found new impacts next to solved ones
    assert len(guessed.round_rows()) >= 3 and guessed.round_rows()[1].impacts > 0


def test_hint_from_collide_gives_the_same_response():
    # The settled impacts of one solve, as the hint of the same solve: same outputs but the
    # work, and the QPs start from them.
    args = many_zones_args()
    first = _collision_ops.collide(*args)
    hint = torch.cat([first.kind[first.settled, None], first.verts[first.settled]], 1)
    assert hint.shape[0] > 100
    again = _collision_ops.collide(*args, hint)
    assert_same_but_work(first, again)
    # the first round's QPs saw every settled impact of the first round as hinted
    work = again.work_rows()[0]
    assert work.hinted == int((first.settled & (first.iteration == 0)).sum())
    assert work.started > 0 and work.guessed > 0


def moving_box(step):
    v, f = obstacles.box((0.6, 0.6, 0.4), center=(0.0, 0.0, -0.2))
    return v + torch.tensor([0.001 * step, 0.0, 0.0], dtype=f64), f


def test_obstacle_trees_kept_refitted_or_built_give_the_same_impacts():
    xs, faces = grid_cloth(12, 0.8, 0.005)
    xe = xs + torch.tensor([0.0, 0.0, -0.02], dtype=f64)
    mass = torch.full((xs.shape[0],), 1e-3, dtype=f64)
    edges = collision.mesh_edges(faces)

    def collide(start, end, of, reuse):
        return _collision_ops.collide(xs, xe, faces, edges, mass, start, end, of,
                                      collision.mesh_edges(of), True, 1e-3, 30, 0, None, True,
                                      reuse)

    fits = []
    for _ in range(4):  # static: the same obstacle call after call
        ov, of = moving_box(0)
        kept = collide(ov, ov, of, True)
        fresh = collide(ov, ov, of, False)
        assert_same_but_work(kept, fresh)
        assert fresh.counts().obstacle_trees == 0
        fits.append(kept.counts().obstacle_trees)
    assert fits[1:] == [2, 2, 2] and kept.counts().impacts > 0  # kept as they were, with impacts
    fits = []
    for step in range(4):  # moving: a new position every call
        (o0, of), (o1, _) = moving_box(step), moving_box(step + 1)
        kept = collide(o0, o1, of, True)
        fits.append(kept.counts().obstacle_trees)
        fresh = collide(o0, o1, of, False)
        assert_same_but_work(kept, fresh)
    assert fits[1:] == [1, 1, 1] and kept.counts().impacts > 0  # refitted
    ov, of = obstacles.uv_sphere(0.3, rings=6, segments=10, center=(0.0, 0.0, -0.3))
    assert collide(ov, ov, of, True).counts().obstacle_trees == 0  # another mesh: built anew


@pytest.mark.parametrize("moving", [False, True])
def test_proximity_pairs_with_kept_trees_and_two_threads_match_fresh_trees(threads, moving):
    sim = dc.Simulator(sphere_scene(24, proximity=True))
    m = sim.model
    state = sim.reset()
    base = state.obstacle_x
    checked = 0
    with torch.no_grad():
        for step in range(20):
            obstacle_x = base + (0.002 * step if moving else 0.0)
            obs = (obstacle_x, sim.obstacle_faces, *sim.obstacles.edges)
            results = []
            for n, reuse in ((1, True), (2, True), (1, False)):
                threads(n)
                results.append(ops.proximity_pairs(
                    state.x, state.x, m.faces, m.proximity_edges, m.proximity_edge_faces,
                    m.face_area, m.vertex_area, m.edge_area, 1e-3, obstacles=obs,
                    reuse_trees=reuse))
            for other in results[1:]:
                assert all(torch.equal(a, b) for a, b in zip(results[0], other))
            checked += results[0][0].shape[0]
            threads(1)
            state = sim.step(state)
    assert checked > 150  # pairs near the sphere
