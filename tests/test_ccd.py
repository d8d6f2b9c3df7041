"""Continuous collision detection: near-degenerate tables and random pairs against a brute-force
numpy root finder, and gradients of the time of impact."""

import numpy as np
import pytest
import torch

from diffcloth import collision

f64 = torch.float64

# ----------------------------------------------------------------------------------------------
# Brute-force reference (numpy): dense sampling of the coplanarity determinant plus bisection,
# then an exact distance test at each root.
# ----------------------------------------------------------------------------------------------


def det_at(xs, xe, t):
    """The coplanarity determinant at time(s) t (scalar or (S,))."""
    t = np.asarray(t, float)[..., None, None]
    P = xs + t * (xe - xs)
    return np.linalg.det(
        np.stack(
            [P[..., 1, :] - P[..., 0, :], P[..., 2, :] - P[..., 0, :], P[..., 3, :] - P[..., 0, :]],
            -2,
        )
    )


def point_segment(p, a, b):
    ab = b - a
    l2 = ab @ ab
    s = 0.0 if l2 == 0 else np.clip((p - a) @ ab / l2, 0, 1)
    return np.linalg.norm(p - (a + s * ab))


def point_triangle(p, a, b, c):
    n = np.cross(b - a, c - a)
    if n @ n > 1e-20 * ((b - a) @ (b - a)) * ((c - a) @ (c - a)):
        M = np.stack([b - a, c - a, n], 1)
        v, w, _ = np.linalg.solve(M, p - a)
        if v >= 0 and w >= 0 and v + w <= 1:
            return abs((p - a) @ n) / np.sqrt(n @ n)
    return min(point_segment(p, a, b), point_segment(p, b, c), point_segment(p, c, a))


def segment_segment(p0, p1, q0, q1):
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    M = np.array([[d1 @ d1, -(d1 @ d2)], [-(d1 @ d2), d2 @ d2]])
    best = min(
        point_segment(p0, q0, q1),
        point_segment(p1, q0, q1),
        point_segment(q0, p0, p1),
        point_segment(q1, p0, p1),
    )
    if abs(np.linalg.det(M)) > 1e-12 * M[0, 0] * M[1, 1]:
        s, u = np.linalg.solve(M, [-(d1 @ r), d2 @ r])
        if 0 <= s <= 1 and 0 <= u <= 1:
            best = min(best, np.linalg.norm((p0 + s * d1) - (q0 + u * d2)))
    return best


def distance(kind, P):
    return point_triangle(*P) if kind == collision.VERTEX_FACE else segment_segment(*P)


def reference_ccd(kind, xs, xe, thickness, samples=20001):
    """Earliest t in [0, 1] of coplanarity with the primitives within thickness, or None.
    For a pair that stays coplanar, the earliest sampled time in contact."""
    ts = np.linspace(0.0, 1.0, samples)
    f = det_at(xs, xe, ts)
    scale = np.prod(
        [np.linalg.norm(xs[i] - xs[0]) + np.linalg.norm(xe[i] - xe[0]) + 1e-300 for i in (1, 2, 3)]
    )
    tol = 1e-12 * scale
    reach = max(thickness, 1e-9)
    d = xe - xs
    if np.abs(d - d[0]).max() <= 1e-15:  # no relative motion: a pair at rest has no impact
        return None, False
    in_contact = lambda t: distance(kind, xs + t * (xe - xs)) <= reach  # noqa: E731
    if np.all(np.abs(f) <= tol):
        return next((t for t in ts if in_contact(t)), None), True
    roots = []
    for i in range(samples):
        if abs(f[i]) <= tol:
            roots.append(ts[i])
        elif i + 1 < samples and abs(f[i + 1]) > tol and np.sign(f[i]) != np.sign(f[i + 1]):
            lo, hi, flo = ts[i], ts[i + 1], f[i]
            for _ in range(80):
                mid = 0.5 * (lo + hi)
                fm = det_at(xs, xe, mid)
                if np.sign(fm) == np.sign(flo):
                    lo, flo = mid, fm
                else:
                    hi = mid
            roots.append(0.5 * (lo + hi))
    return next((t for t in sorted(roots) if in_contact(t)), None), False


# ----------------------------------------------------------------------------------------------
# Near-degenerate tables
# ----------------------------------------------------------------------------------------------

TRI = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
SLIVER = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 1e-11, 0.0]]


def vf(p0, p1, tri0=TRI, tri1=None):
    tri1 = tri0 if tri1 is None else tri1
    return np.array([p0] + tri0, float), np.array([p1] + tri1, float)


VF_CASES = {
    # name: (x_start, x_end, thickness, expected hit, expected t or None)
    "crossing_interior": (*vf([0.2, 0.2, 1.0], [0.2, 0.2, -1.0]), 0.0, True, 0.5),
    "passes_outside": (*vf([0.8, 0.8, 1.0], [0.8, 0.8, -1.0]), 1e-3, False, None),
    "coplanar_from_start_moving_away": (*vf([0.2, 0.2, 0.0], [0.2, 0.2, 1.0]), 0.0, True, 0.0),
    "contact_exactly_at_t0": (*vf([0.3, 0.3, 0.0], [0.3, 0.3, -1.0]), 0.0, True, 0.0),
    "contact_exactly_at_t1": (*vf([0.3, 0.1, 1.0], [0.3, 0.1, 0.0]), 0.0, True, 1.0),
    "stops_short_of_plane": (*vf([0.3, 0.1, 1.0], [0.3, 0.1, 1e-6]), 0.0, False, None),
    "zero_motion_above": (*vf([0.2, 0.2, 0.5], [0.2, 0.2, 0.5]), 1e-3, False, None),
    # in contact, but nothing moves towards anything: no impact
    "zero_motion_in_face": (*vf([0.2, 0.2, 0.0], [0.2, 0.2, 0.0]), 0.0, False, None),
    "translating_in_contact": (*vf([0.2, 0.2, 0.0], [0.2, 0.7, 0.3], TRI,
                                  [[0, 0.5, 0.3], [1, 0.5, 0.3], [0, 1.5, 0.3]]),
                               1e-3, False, None),
    "within_thickness_of_edge": (*vf([0.5, -5e-4, 1.0], [0.5, -5e-4, -1.0]), 1e-3, True, 0.5),
    "beyond_thickness_of_edge": (*vf([0.5, -2e-3, 1.0], [0.5, -2e-3, -1.0]), 1e-3, False, None),
    "near_zero_area_hit": (*vf([0.5, 0.0, 1.0], [0.5, 0.0, -1.0], SLIVER), 1e-6, True, 0.5),
    "near_zero_area_miss": (*vf([0.5, 0.3, 1.0], [0.5, 0.3, -1.0], SLIVER), 1e-3, False, None),
    "moving_face_meets_vertex": (
        *vf(
            [0.25, 0.25, 0.0],
            [0.25, 0.25, 0.0],
            [[0, 0, 1.0], [1, 0, 1.0], [0, 1, 1.0]],
            [[0, 0, -1.0], [1, 0, -1.0], [0, 1, -1.0]],
        ),
        0.0,
        True,
        0.5,
    ),
    "tilting_face_first_root": (
        *vf(
            [0.2, 0.2, 0.3],
            [0.2, 0.2, 0.3],
            [[0, 0, 0.0], [1, 0, 0.0], [0, 1, 0.0]],
            [[0, 0, 0.0], [1, 0, 1.0], [0, 1, 1.0]],
        ),
        0.0,
        True,
        None,
    ),
}

EE_CASES = {
    "perpendicular_crossing": (
        np.array([[-1, 0.2, 1.0], [1, 0.2, 1.0], [0.3, -1, 0.0], [0.3, 1, 0.0]]),
        np.array([[-1, 0.2, -1.0], [1, 0.2, -1.0], [0.3, -1, 0.0], [0.3, 1, 0.0]]),
        0.0,
        True,
        0.5,
    ),
    "lines_cross_outside_segments": (
        np.array([[2, 0.0, 1.0], [3, 0.0, 1.0], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        np.array([[2, 0.0, -1.0], [3, 0.0, -1.0], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        1e-3,
        False,
        None,
    ),
    "parallel_edges_pass_through": (
        np.array([[0, 0.0, 1.0], [1, 0.0, 1.0], [0.2, 0.0, 0.0], [0.8, 0.0, 0.0]]),
        np.array([[0, 0.0, -1.0], [1, 0.0, -1.0], [0.2, 0.0, 0.0], [0.8, 0.0, 0.0]]),
        1e-3,
        True,
        "flat",
    ),
    "parallel_edges_apart": (
        np.array([[0, 0.5, 1.0], [1, 0.5, 1.0], [0.2, 0.0, 0.0], [0.8, 0.0, 0.0]]),
        np.array([[0, 0.5, -1.0], [1, 0.5, -1.0], [0.2, 0.0, 0.0], [0.8, 0.0, 0.0]]),
        1e-3,
        False,
        None,
    ),
    "contact_exactly_at_t1": (
        np.array([[-1, 0.1, 1.0], [1, 0.1, 1.0], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        np.array([[-1, 0.1, 0.0], [1, 0.1, 0.0], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        0.0,
        True,
        1.0,
    ),
    "touching_at_t0_separating": (
        np.array([[-1, 0.1, 0.0], [1, 0.1, 0.0], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        np.array([[-1, 0.1, 1.0], [1, 0.1, 1.0], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        0.0,
        True,
        0.0,
    ),
    "zero_motion_skew": (
        np.array([[-1, 0.1, 0.5], [1, 0.1, 0.5], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        np.array([[-1, 0.1, 0.5], [1, 0.1, 0.5], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        1e-3,
        False,
        None,
    ),
    "zero_length_edge": (
        np.array([[0.0, 0.1, 1.0], [0.0, 0.1, 1.0], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        np.array([[0.0, 0.1, -1.0], [0.0, 0.1, -1.0], [0.0, -1, 0.0], [0.0, 1, 0.0]]),
        1e-3,
        True,
        "flat",
    ),
    "skew_near_miss": (
        np.array([[-1, 0.0, 1.0], [1, 0.0, 1.0], [1.002, -1, 0.0], [1.002, 1, 0.0]]),
        np.array([[-1, 0.0, -1.0], [1, 0.0, -1.0], [1.002, -1, 0.0], [1.002, 1, 0.0]]),
        1e-3,
        False,
        None,
    ),
}


def run_ccd(kind, xs, xe, thickness):
    xs_t = torch.tensor(np.asarray(xs, float))[None]
    xe_t = torch.tensor(np.asarray(xe, float))[None]
    fn = collision.vertex_face_ccd if kind == collision.VERTEX_FACE else collision.edge_edge_ccd
    return fn(xs_t, xe_t, thickness), xs_t, xe_t


def check_case(kind, xs, xe, thickness, hit, t_expected):
    res, xs_t, _ = run_ccd(kind, xs, xe, thickness)
    t_ref, flat = reference_ccd(kind, np.asarray(xs, float), np.asarray(xe, float), thickness)
    assert bool(res.hit[0]) == hit
    assert (t_ref is not None) == hit
    if not hit:
        assert torch.isinf(res.t[0])
        return
    t = float(res.t[0])
    if flat or t_expected == "flat":
        assert abs(t - t_ref) <= 1 / 32 + 1e-12  # a coplanar motion is sampled
    else:
        assert t == pytest.approx(t_ref, abs=1e-9)
        if t_expected is not None:
            assert t == pytest.approx(t_expected, abs=1e-12)
    n, w = res.normal[0], res.weights[0]
    assert float(n.norm()) == pytest.approx(1.0, abs=1e-12)
    assert float(w.sum()) == pytest.approx(0.0, abs=1e-12)
    # the start side is the positive side
    assert float(n @ (w[:, None] * xs_t[0]).sum(0)) >= -1e-12


@pytest.mark.parametrize("name", list(VF_CASES))
def test_vertex_face_table(name):
    check_case(collision.VERTEX_FACE, *VF_CASES[name])


@pytest.mark.parametrize("name", list(EE_CASES))
def test_edge_edge_table(name):
    check_case(collision.EDGE_EDGE, *EE_CASES[name])


@pytest.mark.parametrize("kind", [collision.VERTEX_FACE, collision.EDGE_EDGE])
@pytest.mark.parametrize("drift", [0.0, 1e-7, -1e-7])
def test_coplanar_pair_apart_in_its_plane_is_no_impact(kind, drift):
    # A sliver's apex E = (0.5, 0, 1e-4) lies within the thickness of the base edge / a
    # neighbouring triangle in the same plane (y = 0), and the whole cloth moves out of that
    # plane (wind), E by `drift` more than the rest. The pair is coplanar at t = 0 and apart
    # within its plane: nothing to resolve along the plane normal.
    move = np.array([0.0, 7.7e-3, -1e-3])
    if kind == collision.VERTEX_FACE:
        xs = np.array([[0.5, 0, 1e-4], [0, 0, 0], [1, 0, 0], [0.5, 0, -1.0]])
    else:
        xs = np.array([[0.5, 0, 1e-4], [0, 0, 1.0], [0, 0, 0], [1, 0, 0]])
    xe = xs + move
    xe[0, 1] += drift
    res, _, _ = run_ccd(kind, xs, xe, 1e-4 + 1e-12)
    assert not bool(res.hit[0])


def test_sliver_normal_falls_back_to_the_motion_side():
    res, _, _ = run_ccd(collision.VERTEX_FACE, *VF_CASES["near_zero_area_hit"][:2], 1e-6)
    torch.testing.assert_close(res.normal[0], torch.tensor([0.0, 0.0, 1.0], dtype=f64))


@pytest.mark.parametrize("kind", [collision.VERTEX_FACE, collision.EDGE_EDGE])
def test_random_pairs_against_reference(kind):
    rng = np.random.default_rng(kind)
    checked = hits = 0
    for _ in range(150):
        xs = rng.uniform(-1, 1, (4, 3))
        xe = xs + rng.uniform(-1, 1, (4, 3))
        thickness = 1e-3
        t_ref, flat = reference_ccd(kind, xs, xe, thickness, samples=4001)
        res, _, _ = run_ccd(kind, xs, xe, thickness)
        # skip pairs whose decision is within a hair of the thickness at a root
        roots_d = [distance(kind, xs + t * (xe - xs)) for t in ([t_ref] if t_ref else [])]
        if any(abs(d - thickness) < 1e-6 for d in roots_d):
            continue
        checked += 1
        assert bool(res.hit[0]) == (t_ref is not None)
        if t_ref is not None:
            hits += 1
            assert float(res.t[0]) == pytest.approx(t_ref, abs=1e-8)
    assert checked > 100 and hits > 5


def random_hits(kind, count, seed):
    rng = np.random.default_rng(seed)
    out_s, out_e = [], []
    while len(out_s) < count:
        xs = rng.uniform(-1, 1, (4, 3))
        xe = xs + rng.uniform(-1, 1, (4, 3))
        res, _, _ = run_ccd(kind, xs, xe, 0.0)
        if bool(res.hit[0]) and 0.05 < float(res.t[0]) < 0.95:
            out_s.append(xs)
            out_e.append(xe)
    return (
        torch.tensor(np.array(out_s)).requires_grad_(),
        torch.tensor(np.array(out_e)).requires_grad_(),
    )


@pytest.mark.parametrize("kind", [collision.VERTEX_FACE, collision.EDGE_EDGE])
def test_time_of_impact_gradcheck(kind):
    xs, xe = random_hits(kind, 4, seed=10 + kind)
    fn = collision.vertex_face_ccd if kind == collision.VERTEX_FACE else collision.edge_edge_ccd
    assert torch.autograd.gradcheck(lambda a, b: fn(a, b).t, (xs, xe))
    assert torch.autograd.gradcheck(lambda a, b: fn(a, b).normal, (xs, xe))
    assert torch.autograd.gradcheck(lambda a, b: fn(a, b).weights, (xs, xe))


def test_time_of_impact_matches_implicit_formula():
    # (3 a t^2 + 2 b t + c) dt = -(da t^3 + db t^2 + dc t + dd), by finite differences of the
    # cubic coefficients
    xs, xe = random_hits(collision.VERTEX_FACE, 1, seed=3)
    res = collision.vertex_face_ccd(xs, xe)
    (g_s, g_e) = torch.autograd.grad(res.t.sum(), (xs, xe))
    xs0, xe0 = xs.detach().numpy()[0], xe.detach().numpy()[0]
    t = float(res.t.detach()[0])

    def coeffs(a, b):
        f = [det_at(a, b, s) for s in (0.0, 1 / 3, 2 / 3, 1.0)]
        V = np.vander([0.0, 1 / 3, 2 / 3, 1.0], 4)
        return np.linalg.solve(V, f)

    k = coeffs(xs0, xe0)
    fdot = 3 * k[0] * t**2 + 2 * k[1] * t + k[2]
    d = np.random.default_rng(0).normal(size=(4, 3))
    eps = 1e-6
    dk = (coeffs(xs0, xe0 + eps * d) - coeffs(xs0, xe0 - eps * d)) / (2 * eps)
    dt = -(dk @ np.array([t**3, t**2, t, 1.0])) / fdot
    assert float((g_e[0].numpy() * d).sum()) == pytest.approx(dt, rel=1e-6)


def test_opcheck_and_errors():
    xs, xe = random_hits(collision.EDGE_EDGE, 3, seed=5)
    xs, xe = xs.detach(), xe.detach()
    torch.library.opcheck(torch.ops.diffcloth.ccd.default, (xs, xe, 1, 1e-3))
    t = torch.ops.diffcloth.ccd(xs, xe, 1, 0.0)[1]
    torch.library.opcheck(
        torch.ops.diffcloth.time_of_impact.default,
        (xs.requires_grad_(), xe.requires_grad_(), t),
    )
    with pytest.raises(ValueError, match="x_start"):
        collision.vertex_face_ccd(xs[:, :3].detach(), xe[:, :3].detach())
    with pytest.raises(ValueError, match="thickness"):
        collision.vertex_face_ccd(xs.detach(), xe.detach(), -1.0)
    with pytest.raises(TypeError, match="x_start"):
        collision.vertex_face_ccd(xs.detach().float(), xe.detach())
