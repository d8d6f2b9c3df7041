"""Projection QP layer: solution vs OSQP, exact KKT conditions, gradients, op checks, the
per-QP backward records; the impact-zone projection op of the collision response."""

import numpy as np
import osqp
import pytest
import scipy.sparse as sp
import torch

from diffcloth import collision

f64 = torch.float64


def random_problem(seed, n=12, m=8, duplicates=0, dependent=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, dtype=f64, generator=g)
    mass = torch.rand(n, dtype=f64, generator=g) + 0.2
    G = torch.randn(m, n, dtype=f64, generator=g)
    # Offsets so that roughly half the constraints are violated at x.
    h = -(G @ x) + torch.randn(m, dtype=f64, generator=g)
    rows, offs = [G], [h]
    for i in range(duplicates):
        rows.append(G[i : i + 1])
        offs.append(h[i : i + 1])
    for i in range(dependent):
        # a convex combination of two constraints, violated where both are: dependent rows
        a, b = G[2 * i], G[2 * i + 1]
        rows.append((0.3 * a + 0.7 * b)[None])
        offs.append((0.3 * h[2 * i] + 0.7 * h[2 * i + 1])[None])
    return x, mass, torch.cat(rows), torch.cat(offs)


def osqp_reference(x, mass, G, h):
    W = sp.diags(mass.numpy())
    solver = osqp.OSQP()
    solver.setup(
        P=sp.csc_matrix(W),
        q=-(mass * x).numpy(),
        A=sp.csc_matrix(G.numpy()),
        l=-h.numpy(),
        u=np.full(h.shape[0], np.inf),
        eps_abs=1e-12,
        eps_rel=1e-12,
        max_iter=200000,
        polishing=True,
        verbose=False,
    )
    return solver.solve(raise_error=False).x


def kkt_residuals(x, mass, G, h, z, lam):
    slack = G @ z + h
    scale = max(1.0, float(slack.abs().max()), float((G @ x + h).abs().max()))
    violation = float((-slack).clamp(min=0).max()) / scale
    complementarity = float((lam * slack.abs()).max()) / (scale * max(1.0, float(lam.max())))
    stationarity = float((mass * (z - x) - G.T @ lam).abs().max()) / (
        scale * max(1.0, float(mass.max()))
    )
    return violation, complementarity, stationarity


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("duplicates,dependent", [(0, 0), (3, 0), (0, 2), (2, 2)])
def test_solution_matches_osqp(seed, duplicates, dependent):
    x, mass, G, h = random_problem(seed, duplicates=duplicates, dependent=dependent)
    z, lam = torch.ops.diffcloth.project(x, mass, G, h)
    ref = osqp_reference(x, mass, G, h)
    np.testing.assert_allclose(z.numpy(), ref, atol=1e-6)
    violation, complementarity, stationarity = kkt_residuals(x, mass, G, h, z, lam)
    assert violation < 1e-10
    assert complementarity < 1e-10
    assert stationarity < 1e-8
    assert (lam >= 0).all()


def test_feasible_point_is_unchanged_and_empty_constraints():
    x, mass, G, h = random_problem(0)
    h = -(G @ x) + 1.0
    z, lam = torch.ops.diffcloth.project(x, mass, G, h)
    assert torch.equal(z, x) and torch.all(lam == 0)
    z, lam = torch.ops.diffcloth.project(x, mass, G[:0], h[:0])
    assert torch.equal(z, x) and lam.shape == (0,)


def test_positions_keep_their_shape():
    x = torch.randn(4, 3, dtype=f64)
    G = torch.zeros(1, 12, dtype=f64)
    G[0, 2] = 1.0
    h = torch.tensor([1.0 - float(x[0, 2])], dtype=f64) - 2.0  # z_0z >= x_0z + 1
    z = collision.project(x, torch.ones(12, dtype=f64), G, h)
    assert z.shape == (4, 3)
    assert z[0, 2] == pytest.approx(float(x[0, 2]) + 1.0)


def inputs_with_grad(seed, **kw):
    x, mass, G, h = random_problem(seed, n=8, m=5, **kw)
    return x.requires_grad_(), mass, G.requires_grad_(), h.requires_grad_()


@pytest.mark.parametrize("backward", ["qr", "kkt"])
@pytest.mark.parametrize("seed", range(3))
def test_gradcheck(backward, seed):
    x, mass, G, h = inputs_with_grad(seed)
    assert torch.autograd.gradcheck(
        lambda x, G, h: collision.project(x, mass, G, h, backward=backward), (x, G, h)
    )


@pytest.mark.parametrize("backward", ["qr", "kkt"])
@pytest.mark.parametrize("seed", range(3))
def test_gradcheck_mass(backward, seed):
    """The projection's metric: the gradient reaches the masses too."""
    x, mass, G, h = inputs_with_grad(seed)
    mass = mass.clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda x, m, G, h: collision.project(x, m, G, h, backward=backward), (x, mass, G, h)
    )


def grads(backward, x, mass, G, h, weights):
    for t in (x, G, h):
        t.grad = None
    (collision.project(x, mass, G, h, backward=backward) * weights).sum().backward()
    return x.grad.clone(), G.grad.clone(), h.grad.clone()


@pytest.mark.parametrize("seed", range(5))
def test_qr_and_kkt_backward_agree(seed):
    x, mass, G, h = inputs_with_grad(seed)
    weights = torch.randn(x.shape, dtype=f64)
    qr, kkt = grads("qr", x, mass, G, h, weights), grads("kkt", x, mass, G, h, weights)
    for a, b in zip(qr, kkt, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_rank_deficient_active_set(seed):
    # Duplicated and dependent active constraints: multipliers are not unique, but dL/dx is,
    # and the QR route must give a G gradient that reproduces the same directional derivative
    # for perturbations of the independent constraints.
    x, mass, G, h = inputs_with_grad(seed, duplicates=2, dependent=1)
    weights = torch.randn(x.shape, dtype=f64)
    gx_qr, _, _ = grads("qr", x, mass, G, h, weights)
    gx_kkt, _, _ = grads("kkt", x, mass, G, h, weights)
    torch.testing.assert_close(gx_qr, gx_kkt, atol=1e-9, rtol=1e-9)
    # directional derivative along x by central differences
    d = torch.randn(x.shape, dtype=f64)
    eps = 1e-6
    with torch.no_grad():
        fp = (collision.project(x + eps * d, mass, G, h) * weights).sum()
        fm = (collision.project(x - eps * d, mass, G, h) * weights).sum()
    assert float((fp - fm) / (2 * eps)) == pytest.approx(float(gx_qr @ d), rel=1e-5, abs=1e-8)


def test_opcheck():
    x, mass, G, h = inputs_with_grad(1)
    torch.library.opcheck(torch.ops.diffcloth.project.default, (x, mass, G, h))
    torch.library.opcheck(torch.ops.diffcloth.project.default, (x, mass, G, h, False))
    z, lam = torch.ops.diffcloth.project(x.detach(), mass, G.detach(), h.detach())
    g = torch.randn_like(z)
    args = (g, mass, G.detach(), h.detach(), z, lam)
    torch.library.opcheck(torch.ops.diffcloth.project_backward_qr.default, args)
    torch.library.opcheck(torch.ops.diffcloth.project_backward_kkt.default, args)


def test_validation_errors():
    x, mass, G, h = random_problem(0)
    with pytest.raises(TypeError, match="x must be a floating-point tensor"):
        collision.project(x.long(), mass, G, h)
    with pytest.raises(ValueError, match="mass"):
        collision.project(x, mass[:-1], G, h)
    with pytest.raises(ValueError, match="G"):
        collision.project(x, mass, G[:, :-1], h)
    with pytest.raises(ValueError, match="h"):
        collision.project(x, mass, G, h[:-1])
    bad = x.clone()
    bad[0] = float("nan")
    with pytest.raises(ValueError, match="x: expected finite"):
        collision.project(bad, mass, G, h)
    with pytest.raises(ValueError, match="mass: expected positive"):
        collision.project(x, -mass, G, h)
    with pytest.raises(ValueError, match="backward"):
        collision.project(x, mass, G, h, backward="lu")
    # z_0 >= 1 and -z_0 >= 0 cannot both hold
    G2 = torch.zeros(2, x.numel(), dtype=f64)
    G2[0, 0], G2[1, 0] = 1.0, -1.0
    with pytest.raises(ValueError, match="infeasible"):
        collision.project(x, mass, G2, torch.tensor([-1.0, 0.0], dtype=f64))


def test_backward_stats_are_recorded():
    collision.reset_collision_stats()
    with collision.recording_stats():
        for backward in ("qr", "kkt"):
            x, mass, G, h = inputs_with_grad(2)
            collision.project(x, mass, G, h, backward=backward).sum().backward()
    stats = collision.collision_stats()
    assert stats.shape == (2, 4)
    assert stats[0, 0] == 0 and stats[1, 0] == 1
    assert stats[1, 1] == 8 + 5  # KKT: n + m
    assert 0 < stats[0, 1] <= 5  # QR: active rank
    assert (stats[:, 3] > 0).all()
    collision.reset_collision_stats()
    assert collision.collision_stats().shape == (0, 4)


def _project_backward_of_size(n):
    # One QR backward of a QP with n variables: its record has n in column 2.
    x, mass, G, h = random_problem(n, n=n, m=3)
    collision.project(x.requires_grad_(), mass, G, h).sum().backward()


def test_stats_are_off_by_default_and_switched_by_the_public_api():
    collision.reset_collision_stats()
    assert collision.collision_stats_info() == collision.StatsInfo(
        recording=False, capacity=collision.DEFAULT_STATS_CAPACITY, records=0, dropped=0)
    _project_backward_of_size(4)
    assert collision.collision_stats().shape == (0, 4)  # nothing kept while off
    assert collision.record_stats(True) is False  # returns the previous setting
    try:
        assert collision.collision_stats_info().recording
        _project_backward_of_size(4)
    finally:
        assert collision.record_stats(False) is True
    _project_backward_of_size(4)
    assert collision.collision_stats()[:, 2].tolist() == [4.0]
    with collision.recording_stats():
        with collision.recording_stats():  # nested blocks restore the outer setting
            pass
        assert collision.collision_stats_info().recording
    assert not collision.collision_stats_info().recording
    collision.reset_collision_stats()
    assert collision.collision_stats_info().records == 0


def test_stats_keep_the_newest_records_within_their_capacity():
    collision.reset_collision_stats()
    try:
        with collision.recording_stats(capacity=3):
            for n in range(4, 9):
                _project_backward_of_size(n)
        assert collision.collision_stats()[:, 2].tolist() == [6.0, 7.0, 8.0]  # oldest first
        assert collision.collision_stats_info() == collision.StatsInfo(False, 3, 3, 2)
        collision.record_stats(False, capacity=2)  # a smaller capacity keeps the newest
        assert collision.collision_stats()[:, 2].tolist() == [7.0, 8.0]
        assert collision.collision_stats_info().dropped == 3
        with pytest.raises(ValueError, match="capacity"):
            collision.record_stats(True, capacity=0)
        with pytest.raises(ValueError, match="capacity"):
            torch.ops.diffcloth.collision_stats_configure(True, 0)
        assert not collision.collision_stats_info().recording
    finally:
        collision.record_stats(False, capacity=collision.DEFAULT_STATS_CAPACITY)
        collision.reset_collision_stats()


def backward_with_split_duplicate(x, mass, G, h, share):
    # The solver never keeps both copies of a duplicated constraint, so duplicate the most
    # active one and split its multiplier by hand (share : 1 - share). Returns the QR backward
    # records and gradients of both problems, and the duplicated row.
    z, lam = torch.ops.diffcloth.project(x, mass, G, h)
    i = int(torch.argmax(lam))
    G2, h2 = torch.cat([G, G[i : i + 1]]), torch.cat([h, h[i : i + 1]])
    lam2 = torch.cat([lam, lam[i : i + 1] * share])
    lam2[i] *= 1 - share
    g = torch.randn_like(z)
    collision.reset_collision_stats()
    with collision.recording_stats():
        single = torch.ops.diffcloth.project_backward_qr(g, mass, G, h, z, lam)
        split = torch.ops.diffcloth.project_backward_qr(g, mass, G2, h2, z, lam2)
    return collision.collision_stats(), single, split, i, lam


def assert_split_sums_to_single(single, split, i, tol):
    (gx, gG, gh), (gx2, gG2, gh2) = single, split
    torch.testing.assert_close(gx2, gx, atol=tol, rtol=tol)
    torch.testing.assert_close(gG2[i] + gG2[-1], gG[i], atol=tol, rtol=tol)
    torch.testing.assert_close(gh2[i] + gh2[-1], gh[i], atol=tol, rtol=tol)


@pytest.mark.parametrize("seed", range(4))
def test_qr_backward_moves_multipliers_of_duplicates(seed):
    # The QR backward must detect the rank deficiency and give gradients whose sums over the
    # copies equal the gradients of the single constraint.
    x, mass, G, h = random_problem(seed, n=8, m=5)
    stats, single, split, i, _ = backward_with_split_duplicate(x, mass, G, h, 0.4)
    assert stats[1, 1] == stats[0, 1]  # same rank with the duplicate
    assert_split_sums_to_single(single, split, i, 1e-10)


def variable_linked_blocks(G):
    # Rows of G linked (transitively) by a shared variable, as sets of row indices.
    parent = list(range(G.shape[0]))

    def root(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for col in G.T:
        rows = torch.nonzero(col).flatten().tolist()
        for r in rows[1:]:
            parent[root(r)] = root(rows[0])
    blocks = {}
    for r in range(G.shape[0]):
        blocks.setdefault(root(r), set()).add(r)
    return list(blocks.values())


def contact_like_problem(seed, vertices=40, m=70, reach=None):
    # Each constraint touches 4 of a few vertices (12 of the n = 3 V variables), as an impact
    # does, so the active constraints form one large sparse block. With `reach`, the 4 are
    # among `reach` consecutive vertices (a cloth's local contacts: a banded B^T B).
    g = torch.Generator().manual_seed(seed)
    n = 3 * vertices
    x = torch.randn(n, dtype=f64, generator=g)
    mass = torch.rand(n, dtype=f64, generator=g) + 0.5
    G = torch.zeros(m, n, dtype=f64)
    for i in range(m):
        if reach is None:
            verts = torch.randperm(vertices, generator=g)[:4]
        else:
            base = int(torch.randint(vertices - reach + 1, (1,), generator=g))
            verts = base + torch.randperm(reach, generator=g)[:4]
        normal = torch.nn.functional.normalize(torch.randn(3, dtype=f64, generator=g), dim=0)
        weights = torch.tensor([1.0, -0.3, -0.3, -0.4], dtype=f64)
        for v, w in zip(verts.tolist(), weights, strict=True):
            G[i, 3 * v : 3 * v + 3] = w * normal
    h = -(G @ x) - torch.rand(m, dtype=f64, generator=g)  # every constraint violated at x
    return x, mass, G, h


@pytest.mark.parametrize(
    ("seed", "vertices", "m", "reach"),
    [(0, 40, 70, None), (1, 40, 70, None), (2, 40, 70, None), (3, 150, 260, 8), (4, 200, 330, 12)],
)
def test_qr_backward_large_sparse_block(seed, vertices, m, reach):
    # Large blocks take the Cholesky-QR route (a blocked envelope factor: the banded cases
    # span many row blocks); it must agree with the dense KKT, and with central differences
    # along x.
    x, mass, G, h = contact_like_problem(seed, vertices, m, reach)
    z, lam = torch.ops.diffcloth.project(x, mass, G, h)
    k = int((lam > 0).sum())
    assert k * k * 3 * 4 > 24000  # beyond the dense Householder route
    assert len(variable_linked_blocks(G[lam > 0])) == 1  # one block: the route's whole size
    g = torch.randn_like(z)
    collision.reset_collision_stats()
    with collision.recording_stats():
        qr = torch.ops.diffcloth.project_backward_qr(g, mass, G, h, z, lam)
    kkt = torch.ops.diffcloth.project_backward_kkt(g, mass, G, h, z, lam)
    assert int(collision.collision_stats()[0, 1]) == k  # full rank
    for a, b in zip(qr, kkt, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-8)
    d = torch.randn_like(x)
    eps = 1e-6
    fp = torch.ops.diffcloth.project(x + eps * d, mass, G, h)[0] @ g
    fm = torch.ops.diffcloth.project(x - eps * d, mass, G, h)[0] @ g
    assert float((fp - fm) / (2 * eps)) == pytest.approx(float(qr[0] @ d), rel=1e-6, abs=1e-9)


def test_qr_backward_large_block_with_duplicate():
    # A duplicated active constraint in a large block: the Cholesky route must hand over to
    # the rank-revealing SPQR, which finds rank k and moves the split multiplier.
    x, mass, G, h = contact_like_problem(0)
    stats, single, split, i, lam = backward_with_split_duplicate(x, mass, G, h, 0.25)
    assert stats[1, 1] == stats[0, 1] == int((lam > 0).sum())
    assert_split_sums_to_single(single, split, i, 1e-9)


def test_qr_backward_independent_blocks():
    # Constraints on disjoint variable sets are factored block by block; the result equals
    # the dense KKT's on the whole problem.
    parts = [contact_like_problem(s, vertices=12, m=14) for s in (5, 6)]
    x = torch.cat([p[0] for p in parts])
    mass = torch.cat([p[1] for p in parts])
    G = torch.block_diag(parts[0][2], parts[1][2])
    h = torch.cat([p[3] for p in parts])
    z, lam = torch.ops.diffcloth.project(x, mass, G, h)
    g = torch.randn_like(z)
    qr = torch.ops.diffcloth.project_backward_qr(g, mass, G, h, z, lam)
    kkt = torch.ops.diffcloth.project_backward_kkt(g, mass, G, h, z, lam)
    for a, b in zip(qr, kkt, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-8)


# --- the impact-zone projection (the QPs of the collision response) -----------------------------


def impact_zone_problem():
    # Two impacts of three cloth vertices (one zone); the fixed vertices' terms are in h.
    x = torch.tensor([[0, 0, -0.1], [1, 0, 0.2], [0, 1, 0.3]], dtype=f64)
    mass = torch.tensor([1.0, 2.0, 3.0], dtype=f64)
    verts = torch.tensor([[0, -1, -1, -1], [1, 2, -1, -1]])
    normal = torch.tensor([[0, 0, 1.0], [0, 0.6, 0.8]], dtype=f64)
    weights = torch.tensor([[1.0, -0.2, -0.3, -0.5], [0.5, 0.5, -0.5, -0.5]], dtype=f64)
    h = torch.tensor([-0.01, -0.5], dtype=f64)
    return x, mass, verts, normal, weights, h


@pytest.mark.parametrize("use_qr", [True, False])
def test_impact_projection_gradcheck(use_qr):
    x, mass, verts, normal, weights, _ = impact_zone_problem()
    h = torch.tensor([-0.01, -0.55], dtype=f64)  # both impacts active (strictly)
    fn = lambda x, m, n, w, h: torch.ops.diffcloth.impact_projection(  # noqa: E731
        x, m, verts, n, w, h, None, use_qr)[0]
    inputs = tuple(t.requires_grad_() for t in (x, mass, normal, weights, h))
    assert torch.autograd.gradcheck(fn, inputs)


def test_opcheck_impact_projection():
    x, mass, verts, normal, weights, h = impact_zone_problem()
    args = (
        x.requires_grad_(),
        mass,
        verts,
        normal.requires_grad_(),
        weights.requires_grad_(),
        h.requires_grad_(),
    )
    torch.library.opcheck(torch.ops.diffcloth.impact_projection.default, args)
    torch.library.opcheck(torch.ops.diffcloth.impact_projection.default, (*args, None, False))
    z, lam = torch.ops.diffcloth.impact_projection(*(a.detach() for a in args))
    assert float(z[0, 2]) == pytest.approx(0.01, abs=1e-12) and lam[0] > 0
    plain = [a.detach() for a in args]
    for hint in ([True, True], [False, True], [True, False]):  # a start, not the answer
        zh, lh = torch.ops.diffcloth.impact_projection(*plain, torch.tensor(hint))
        assert torch.allclose(zh, z, atol=1e-14) and torch.allclose(lh, lam, atol=1e-12)
    with pytest.raises(ValueError, match="active"):
        torch.ops.diffcloth.impact_projection(*plain, torch.tensor([True]))


def pinched_zone(delta):
    # Vertex 0 must stay 1 mm above vertex 1 while vertex 1 stays above (1 - delta) times
    # vertex 0's height: z0 >= 1e-3 / delta, a move of 1 / delta times the 1 mm violation.
    x = torch.zeros(2, 3, dtype=f64)
    mass = torch.ones(2, dtype=f64)
    verts = torch.tensor([[0, 1, -1, -1], [1, 0, -1, -1]])
    normal = torch.tensor([[0, 0, 1.0], [0, 0, 1.0]], dtype=f64)
    weights = torch.tensor([[1.0, -1.0, 0, 0], [1.0, -(1 - delta), 0, 0]], dtype=f64)
    h = torch.tensor([-1e-3, 0.0], dtype=f64)
    return x, mass, verts, normal, weights, h


def test_nearly_contradictory_zone_is_rejected():
    # A zone that could only be satisfied by throwing the cloth 100 m (1e5 times its deepest
    # violation) counts as infeasible (it falls back to a rigid zone inside `collide`)...
    with pytest.raises(ValueError, match="infeasible"):
        torch.ops.diffcloth.impact_projection(*pinched_zone(1e-5))
    z, lam = torch.ops.diffcloth.impact_projection(*pinched_zone(1e-2))  # a 0.1 m move is fine
    assert float(z[0, 2] - z[1, 2]) == pytest.approx(1e-3, rel=1e-9)
    # ... while the general projection layer solves it exactly.
    x, mass, verts, normal, weights, h = pinched_zone(1e-5)
    G = torch.zeros(2, 6, dtype=f64)
    G[0, 2], G[0, 5], G[1, 5], G[1, 2] = 1.0, -1.0, 1.0, -(1 - 1e-5)
    zp = collision.project(x.reshape(-1), mass.repeat_interleave(3), G, h)
    assert float(zp[2]) == pytest.approx(1e-3 / 1e-5, rel=1e-6)
