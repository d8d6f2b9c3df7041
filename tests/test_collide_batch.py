"""The batched collision response: the ``collide_batch`` op and
:func:`diffcloth.collision.resolve_batch` give each scene what ``collide`` and
:func:`~diffcloth.collision.resolve` give it alone, bit for bit, gradients included."""

import warnings

import numpy as np
import pytest
import torch
from collide_scenes import f64, grid, tiny_scene

from diffcloth import _collision_ops as cops
from diffcloth import collision, obstacles

FIELDS = cops.CollideResult._fields
WALL_TIMES = ("timing", "rounds")  # compared apart: their seconds differ from run to run


@pytest.fixture(params=[1, 2], ids=["1 thread", "2 threads"])
def threads(request):
    saved = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(saved)


def _drops(count):
    """``count`` sheets shrinking and falling onto a plane with noise, each its own (2-3
    detection rounds each: one round leaves impacts, so ``max_iterations=1`` falls back)."""
    ov, of = obstacles.plane(2.0, resolution=3)
    v, faces = grid(6, 0.7)
    starts, ends = [], []
    for seed in range(count):
        rng = np.random.default_rng(seed)
        xs = v.clone()
        xs[:, 2] = 0.01
        xe = xs * torch.tensor([0.6, 0.6, 1.0], dtype=f64) - torch.tensor([0, 0, 0.15],
                                                                           dtype=f64)
        starts.append(xs)
        ends.append(xe + torch.tensor(rng.normal(0, 0.05, xe.shape)))
    masses = [torch.full((v.shape[0],), 0.01 * (1 + b), dtype=f64) for b in range(count)]
    return starts, ends, masses, faces, ov, of


def _same(out, expected, what):
    for name in FIELDS:
        a, b = getattr(out, name), getattr(expected, name)
        if name == "status":  # its last value, the obstacle trees' fit, depends on the thread
            a, b = a[:-1], b[:-1]
        if name == "rounds":  # the round, its impacts and zones; the rest are wall times
            a, b = a[:, :3], b[:, :3]
        if name != "timing":
            assert torch.equal(a, b), f"{what}: {name}"


def test_collide_batch_gives_each_scene_collides_result(threads):
    starts, ends, masses, faces, ov, of = _drops(4)
    edges, oedges = collision.mesh_edges(faces), collision.mesh_edges(of)
    n = starts[0].shape[0]
    aliases = [None, None, None, torch.arange(n)]
    aliases[3][1] = 0  # vertices 0 and 1 one collision vertex
    iterations = [30, 30, 1, 30]  # scene 2 falls back
    first = cops.collide(starts[1], ends[1], faces, edges, masses[1], ov, ov, of, oedges, True,
                         1e-3, 30)
    hints = [None, torch.cat([first.kind[:, None], first.verts], 1), None, None]
    assert hints[1].shape[0] > 0
    outputs, errors = cops._ops.collide_batch(
        torch.stack(starts), torch.stack(ends), faces, edges, torch.stack(masses),
        torch.stack([ov] * 4), torch.stack([ov] * 4), of, oedges, True, 1e-3, iterations, 0,
        hints, True, True, aliases)
    assert list(errors) == [""] * 4 and len(outputs) == 4 * len(FIELDS)
    k = len(FIELDS)
    for b in range(4):
        expected = cops.collide(starts[b], ends[b], faces, edges, masses[b], ov, ov, of,
                                oedges, True, 1e-3, iterations[b], 0, hints[b], True, True,
                                aliases[b])
        out = cops.CollideResult(*outputs[k * b:k * (b + 1)])
        assert expected.counts().impacts > 0
        _same(out, expected, f"scene {b}")
    fell_back = cops.CollideResult(*outputs[2 * k:3 * k]).counts()
    assert fell_back.fallback and not fell_back.converged


def test_resolve_batch_gives_each_scene_resolves_result_and_gradient():
    xs, xe, faces, mass, os_, oe, of = tiny_scene()
    count = 3
    shifts = [torch.tensor([0.0, 0.01 * b, -0.02 * b], dtype=f64) for b in range(count)]

    def inputs():
        x_end = [(xe + s).requires_grad_() for s in shifts]
        masses = [(mass * (1 + 0.5 * b)).requires_grad_() for b in range(count)]
        obs_end = [(oe + 0.001 * b).requires_grad_() for b in range(count)]
        return x_end, masses, obs_end

    weights = torch.linspace(-1.0, 2.0, xs.numel(), dtype=f64).reshape(xs.shape)
    x_end, masses, obs_end = inputs()
    batched = collision.resolve_batch(
        [xs] * count, x_end, faces, masses, (of, collision.mesh_edges(of),
                                             [(os_, e) for e in obs_end]), thickness=1e-3)
    sum((z * weights).sum() for z, _ in batched).backward()
    got = [(t.grad for t in ts) for ts in zip(x_end, masses, obs_end)]
    x_end, masses, obs_end = inputs()
    for b in range(count):
        z, status = collision.resolve(xs, x_end[b], faces, masses[b], (os_, obs_end[b], of),
                                      thickness=1e-3)
        (z * weights).sum().backward()
        zb, sb = batched[b]
        assert status.impacts > 0 and sb.impacts == status.impacts
        assert torch.equal(zb, z) and torch.equal(sb.contacts, status.contacts)
        assert sb.round_work == status.round_work and sb.zones == status.zones
        for name, g, t in zip(("x_end", "mass", "obs_end"), got[b],
                              (x_end[b], masses[b], obs_end[b]), strict=True):
            assert g is not None and torch.equal(g, t.grad), f"scene {b}: {name}"


def test_resolve_batch_warns_of_a_fallback_and_takes_per_scene_iterations():
    starts, ends, masses, faces, ov, of = _drops(2)
    motions = [(ov, ov)] * 2
    with pytest.warns(RuntimeWarning, match="fell back"):
        out = collision.resolve_batch(starts, ends, faces, masses,
                                      (of, collision.mesh_edges(of), motions), thickness=1e-3,
                                      max_iterations=[30, 1])
    assert not out[0][1].fallback and out[1][1].fallback and out[1][1].frozen is not None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        alone = collision.resolve(starts[1], ends[1], faces, masses[1], (ov, ov, of),
                                  thickness=1e-3, max_iterations=1)
    assert torch.equal(out[1][0], alone[0]) and out[1][1].frozen.equal(alone[1].frozen)


def test_bad_inputs_name_the_scene_and_the_problem():
    starts, ends, masses, faces, ov, of = _drops(3)
    edges, oedges = collision.mesh_edges(faces), collision.mesh_edges(of)
    n = starts[0].shape[0]
    motions = (of, oedges, [(ov, ov)] * 3)

    def batch(**changes):
        kw = dict(x_start=starts, x_end=ends, faces=faces, mass=masses, obstacles=motions,
                  thickness=1e-3)
        kw.update(changes)
        return collision.resolve_batch(**kw)

    with pytest.raises(ValueError, match="scene 1: aliases"):
        batch(aliases=[None, torch.arange(n - 1), None])
    with pytest.raises(ValueError, match="scene 2: hint"):
        batch(hints=[None, None, torch.zeros(2, 4, dtype=torch.int64)])
    with pytest.raises(TypeError, match="scene 1: mass: expected dtype torch.float64"):
        batch(mass=[masses[0], masses[1].float(), masses[2]])
    with pytest.raises(ValueError, match="scene 0: .*faces|faces.*scene 0"):
        batch(faces=faces + 1000)
    with pytest.raises(ValueError, match="max_iterations must hold 3"):
        batch(max_iterations=[30, 30])
    with pytest.raises(ValueError, match="scene 1: max_iterations"):
        batch(max_iterations=[30, 0, 30])
    with pytest.raises(ValueError, match="same number"):
        batch(x_end=ends[:2])
    with pytest.raises(ValueError, match="obstacles must hold 3"):
        batch(obstacles=(of, oedges, [(ov, ov)] * 2))
    with pytest.raises(ValueError, match="positions must have shape"):
        batch(x_end=[ends[0], ends[1][:-1], ends[2]])
    with pytest.raises(ValueError, match="backward"):
        batch(backward="lu")
    op = cops._ops.collide_batch
    args = [torch.stack(starts), torch.stack(ends), faces, edges, torch.stack(masses),
            torch.stack([ov] * 3), torch.stack([ov] * 3), of, oedges, True, 1e-3, [30] * 3, 0,
            [None] * 3, True, True, [None] * 3]
    bad = torch.stack(ends)
    bad[1, 2, 0] = float("nan")
    for i, value, message in [(1, bad, "x_end: expected finite"),
                              (4, -torch.stack(masses), "mass: expected positive"),
                              (4, torch.stack(masses)[:, :-1], "mass: expected shape"),
                              (11, [30] * 2, "max_iterations: expected 3 values"),
                              (13, [None] * 2, "hints and aliases: expected 3"),
                              (0, starts[0], "x_start: expected shape \\(B, n, 3\\)"),
                              (5, torch.stack([ov] * 2), "obs_start: expected shape")]:
        wrong = list(args)
        wrong[i] = value
        with pytest.raises(ValueError, match=message):
            op(*wrong)
