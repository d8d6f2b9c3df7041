"""Tests of the batched step: the op ``implicit_step_batch`` (gradcheck, opcheck, per-scene
failures) and :class:`diffcloth.BatchSimulator` (bit-for-bit equal to separate simulators,
forward and gradients, with collisions and a fallback, bad inputs, finite differences)."""

import dataclasses
import gc
import warnings

import numpy as np
import pytest
import torch
from summary import record
from test_step import make_case

import diffcloth as dc
from diffcloth import batch as batch_module
from diffcloth import obstacles, ops
from diffcloth.builtin_scenes import wind_scene

D = torch.float64


@pytest.fixture(autouse=True)
def one_thread():
    """Bit-for-bit comparisons on one thread (the batch's results do not depend on it, the
    separate simulators' BLAS threads might)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# --- the op -------------------------------------------------------------------------------------
def batch_case(b=2, seed=0):
    """Keyword arguments of ``ops.implicit_step_batch``: ``make_case("one")``'s mesh, ``b``
    scenes of different seeds (states, forces, targets) and densities."""
    cases = [make_case("one", seed=seed + k)[0] for k in range(b)]
    kw = dict(cases[0])
    for name in ops.STEP_TENSORS:
        if name not in ops.BATCH_SHARED:
            kw[name] = torch.stack([c[name] for c in cases])
    kw["density"] = kw["density"] * torch.tensor([[1.0], [1.3]], dtype=D)[:b]
    return kw, cases


def scene_of(kw, b):
    """Scene ``b``'s arguments of ``ops.implicit_step`` from a batch's."""
    return {k: (v[b] if k in ops.STEP_TENSORS and k not in ops.BATCH_SHARED else v)
            for k, v in kw.items()}


def test_op_equals_single_steps():
    kw, _ = batch_case()
    x1, v1, status = ops.implicit_step_batch(**kw)
    assert status.tolist() == [0, 0]
    for b in range(2):
        xs, vs = ops.implicit_step(**scene_of(kw, b))
        assert torch.equal(x1[b], xs) and torch.equal(v1[b], vs)


@pytest.mark.parametrize("name", ["x", "v", "density", "external_force"])
def test_op_gradcheck(name):
    kw, _ = batch_case()
    eps = 1e-7 if name == "density" else 1e-6

    def f(t):
        x1, v1, _ = ops.implicit_step_batch(**{**kw, name: t})
        return torch.cat([x1.reshape(-1), v1.reshape(-1)])

    t0 = kw[name].detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (t0,), eps=eps, atol=1e-7, rtol=1e-5)


def test_op_gradient_equals_single():
    kw, _ = batch_case()
    names = [k for k in ops.STEP_DIFFERENTIABLE if k not in ("obstacle_x", "obstacle_v")]
    leaves = {k: kw[k].detach().clone().requires_grad_(True) for k in names}
    w = torch.randn(2, kw["x"].shape[1], 3, generator=torch.Generator().manual_seed(3),
                    dtype=D)
    x1, v1, _ = ops.implicit_step_batch(**{**kw, **leaves})
    grads = torch.autograd.grad((w * x1).sum() + (w * v1).sum(), list(leaves.values()),
                                allow_unused=True)
    for b in range(2):
        single = {k: kw[k][b].detach().clone().requires_grad_(True) for k in names}
        xs, vs = ops.implicit_step(**{**scene_of(kw, b), **single})
        gs = torch.autograd.grad((w[b] * xs).sum() + (w[b] * vs).sum(), list(single.values()),
                                 allow_unused=True)
        for k, g, h in zip(names, grads, gs, strict=True):
            if h is None:
                continue
            assert torch.equal(g[b], h), k


def test_op_opcheck():
    kw, _ = batch_case()
    args = [kw[k].detach().clone().requires_grad_(True) if k in ops.STEP_DIFFERENTIABLE
            else kw[k] for k in ops.STEP_TENSORS]
    scalars = [kw[k] for k in ops.STEP_SCALARS]
    gc.collect()
    before = ops.factor_memory()["factors"]
    count = torch.zeros(2, dtype=torch.long)
    torch.library.opcheck(torch.ops.diffcloth.implicit_step_batch,
                          (*args, *scalars, count, False))
    gc.collect()
    assert ops.factor_memory()["factors"] == before


def test_op_scene_failure_is_reported():
    """A negative damping is refused naming its scene; a scene whose step overflows fails
    alone."""
    kw, _ = batch_case()
    damping = kw["damping"].clone()
    damping[1] = -1e6
    kw["damping"] = damping
    # the table's check would refuse a negative damping: the op's own check names the scene
    with pytest.raises(RuntimeError, match="scene 1: damping must be non-negative"):
        ops.implicit_step_batch(**kw)
    kw, _ = batch_case()
    v = kw["v"].clone()
    v[0] = 1e200  # scene 0's wind force (quadratic in v) overflows: a non-finite step
    kw["v"] = v
    x1, v1, status, info = ops.implicit_step_batch(**kw, return_info=True)
    assert ops.BATCH_STATUSES[status[0]] != "ok" and status[1] == 0
    assert info.errors[0] and not info.errors[1]
    assert torch.isnan(x1[0]).all() and torch.equal(x1[1], ops.implicit_step(**scene_of(kw, 1))[0])
    record("batch: failed scene's message", info.errors[0][:70])


def test_op_bad_inputs():
    kw, _ = batch_case()
    with pytest.raises(RuntimeError, match="density must have the batch size first"):
        ops.implicit_step_batch(**{**kw, "density": kw["density"][:1]})
    with pytest.raises(RuntimeError, match="x must have shape \\(B, n, 3\\)"):
        ops.implicit_step_batch(**{**kw, "x": kw["x"][0]})
    with pytest.raises(RuntimeError, match="scene 0: v must have shape"):
        ops.implicit_step_batch(**{**kw, "v": kw["v"][:, :-1]})
    with pytest.raises(RuntimeError, match="faces must have shape"):
        ops.implicit_step_batch(**{**kw, "faces": torch.stack([kw["faces"]] * 2)})
    with pytest.raises(RuntimeError, match="proximity_count"):
        ops.implicit_step_batch(**kw, proximity_count=torch.zeros(3, dtype=torch.long))
    with pytest.raises(RuntimeError, match=r"proximity_count\[1\] = 5 is outside \[0, 0\]"):
        ops.implicit_step_batch(**kw, proximity_count=torch.tensor([0, 5]))
    # a later scene's bad value, checked on torch's threads: named, the first such scene
    torch.set_num_threads(2)
    for bad in ([1], [1, 0], [0]):
        v = kw["v"].clone()
        for b in bad:
            v[b, 2, 1] = float("nan")
        with pytest.raises(RuntimeError, match=f"scene {min(bad)}: v contains a non-finite"):
            ops.implicit_step_batch(**{**kw, "v": v})
    density = kw["density"].clone()
    density[1, 0] = -1.0
    with pytest.raises(RuntimeError, match="scene 1: density must be positive"):
        ops.implicit_step_batch(**{**kw, "density": density})


# --- BatchSimulator -----------------------------------------------------------------------------
MATERIALS = ["gray-interlock", "11oz-black-denim", "white-swim-solid"]


def wind_batch(frames=2):
    return [wind_scene(material=m, resolution=8, wind_speed=w, frames=frames)
            for m, w in zip(MATERIALS, [5.0, 2.0, 8.0], strict=True)]


@pytest.mark.parametrize("threads", [1, 2])
def test_wind_batch_equals_separate_runs(threads):
    """On 2 threads the scenes run at once, on the topology and a replica of its analysis."""
    scenes = wind_batch()
    batch = dc.BatchSimulator(scenes)
    torch.set_num_threads(threads)
    traj = batch.rollout(4)
    torch.set_num_threads(1)
    assert traj.shape == (3, 5, batch.num_vertices, 3)
    for b, scene in enumerate(scenes):
        sim = dc.Simulator(scene)
        assert torch.equal(traj[b], sim.rollout(4))
        assert torch.equal(batch.last_states[b].v, sim.last_state.v)


def drop_scene():
    """A 6x6 cloth 5 cm above a box, self-collision on; the scenes of a batch differ in their
    start velocities (drop_states)."""
    mesh = dc.grid(6, 6, size=0.5, origin=(-0.25, -0.25, 0.05))
    box = dc.Obstacle(dc.Mesh(*obstacles.box((0.4, 0.4, 0.4), (0.0, 0.0, -0.2))))
    return dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock"))],
                    obstacles=[box], frame_time=0.01, frame_steps=1, self_collision=True)


def drop_states(sim):
    """At rest; landing on the box at 3 m/s; crumpling (shrinking at 40 /s with 60 m/s of
    noise: its first response needs more rounds than the 2 allowed and falls back)."""
    s0 = sim.reset()
    noise = torch.randn(s0.v.shape, generator=torch.Generator().manual_seed(0), dtype=D)
    crumple = -s0.x * torch.tensor([40.0, 40.0, 0.0], dtype=D) + 60.0 * noise
    return [s0, dataclasses.replace(s0, v=s0.v + torch.tensor([0.0, 0.0, -3.0], dtype=D)),
            dataclasses.replace(s0, v=crumple)]


def _drop_run(sims, states, densities, steps, batch=None):
    """The states after ``steps`` steps with these densities, and which scenes fell back."""
    params = [sim.parameters().replace(density=d) for sim, d in zip(sims, densities,
                                                                    strict=True)]
    fell = [False] * len(sims)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(steps):
            if batch is not None:
                states = batch.step(states, params=params)
            else:
                states = [sim.step(s, params=p) for sim, s, p in zip(sims, states, params,
                                                                     strict=True)]
            fell = [f or s.status.fallback for f, s in zip(fell, states, strict=True)]
    return states, fell


def test_collision_batch_equals_separate_runs_with_fallback():
    scenes = [drop_scene() for _ in range(3)]
    batch = dc.BatchSimulator(scenes, max_collision_iterations=2)
    sims = [dc.Simulator(s, max_collision_iterations=2) for s in scenes]
    start = drop_states(sims[0])
    dens_b = [torch.tensor([0.2 + 0.05 * k], dtype=D, requires_grad=True) for k in range(3)]
    dens_s = [d.detach().clone().requires_grad_(True) for d in dens_b]
    torch.set_num_threads(2)  # the batch's results do not depend on it
    out_b, fell_b = _drop_run(batch.simulators, start, dens_b, 3, batch=batch)
    torch.set_num_threads(1)
    out_s, fell_s = _drop_run(sims, start, dens_s, 3)
    assert fell_b == fell_s == [False, False, True]
    assert out_b[1].status.collisions
    w = torch.randn(batch.num_vertices, 3, generator=torch.Generator().manual_seed(1), dtype=D)
    for b in range(3):
        assert torch.equal(out_b[b].x, out_s[b].x) and torch.equal(out_b[b].v, out_s[b].v)
    loss_b = sum((w * s.x).sum() for s in out_b)
    torch.set_num_threads(2)
    grads_b = torch.autograd.grad(loss_b, dens_b)
    torch.set_num_threads(1)
    for b in range(3):
        (g_s,) = torch.autograd.grad((w * out_s[b].x).sum(), dens_s[b])
        err = float((grads_b[b] - g_s).abs().max() / g_s.abs().max())
        record("batch: density gradient vs separate simulator, relative", f"scene {b}: {err:.1e}")
        assert err <= 1e-12


def test_self_collision_batch_without_obstacles_equals_separate_runs():
    """Cloth-cloth impacts only (no obstacle mesh): the batched response is each scene's."""
    def scene():
        mesh = dc.grid(6, 6, size=0.5, origin=(-0.25, -0.25, 0.05))
        return dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock"))],
                        frame_time=0.01, frame_steps=1, self_collision=True, gravity=(0, 0, 0))

    scenes = [scene() for _ in range(3)]
    batch = dc.BatchSimulator(scenes)
    sims = [dc.Simulator(s) for s in scenes]
    start = drop_states(sims[0])
    out_b, out_s = start, start
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(3):
            torch.set_num_threads(2)
            out_b = batch.step(out_b)
            torch.set_num_threads(1)
            out_s = [sim.step(s) for sim, s in zip(sims, out_s, strict=True)]
    assert out_b[2].status.impacts > 0 and not batch.simulators[0].handles_obstacles
    for b in range(3):
        assert torch.equal(out_b[b].x, out_s[b].x) and torch.equal(out_b[b].v, out_s[b].v)
        assert out_b[b].status.impacts == out_s[b].status.impacts


def test_failed_scene_leaves_the_others():
    scenes = wind_batch()
    batch = dc.BatchSimulator(scenes)
    states = batch.reset()
    states[1] = dataclasses.replace(states[1], v=torch.full_like(states[1].v, 1e200))
    out = batch.step(states)
    assert out[1].status.error and torch.isnan(out[1].x).all()
    assert not out[0].status.error and not out[2].status.error
    for b in (0, 2):
        assert torch.equal(out[b].x, dc.Simulator(scenes[b]).step(states[b]).x)
    again = batch.step(out)  # the failed scene stays failed, the others go on
    assert again[1].status.error and again[1].step == 2 and torch.isfinite(again[0].x).all()


def fail_collision_response(monkeypatch, sim: dc.Simulator, message: str):
    """Make the batched collision response fail for the scene of ``sim`` with a
    ``RuntimeError(message)``, as :func:`diffcloth.step_collision.respond_batch` reports a
    scene whose ``collide_batch`` response failed; undone with ``monkeypatch.undo()``."""
    real = batch_module.respond_batch

    def failing(handlers, *args, **kwargs):
        results = real(handlers, *args, **kwargs)
        return [RuntimeError(message) if h is sim.collision else r
                for h, r in zip(handlers, results, strict=True)]

    monkeypatch.setattr(batch_module, "respond_batch", failing)


def test_failed_collision_response_leaves_the_others(monkeypatch):
    scenes = [drop_scene() for _ in range(3)]
    batch = dc.BatchSimulator(scenes)
    start = drop_states(batch.simulators[0])

    fail_collision_response(monkeypatch, batch.simulators[1], "collide: out of memory")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out = batch.step(start)
        for b in (0, 2):
            assert torch.equal(out[b].x, dc.Simulator(scenes[b]).step(start[b]).x)
    assert "collision response raised: collide: out of memory" in out[1].status.error
    assert torch.isnan(out[1].x).all() and not out[0].status.error


def test_divergence_is_marked_per_scene():
    scenes = wind_batch()
    batch = dc.BatchSimulator(scenes)
    states = batch.reset()
    states[2] = dataclasses.replace(states[2], v=torch.full_like(states[2].v, 100.0))
    with pytest.warns(RuntimeWarning, match="diverging"):
        out = batch.step(states)
    assert [s.status.diverging for s in out] == [False, False, True]
    with pytest.warns(RuntimeWarning, match="diverging"):
        single = dc.Simulator(scenes[2]).step(states[2])
    assert single.status.diverging and torch.equal(single.x, out[2].x)


def test_bad_inputs_name_the_problem():
    scenes = wind_batch()
    other_mesh = wind_scene(resolution=6)
    with pytest.raises(ValueError, match="scene 1 differs from scene 0 in its cloth mesh"):
        dc.BatchSimulator([scenes[0], other_mesh])
    held = dataclasses.replace(scenes[1], handles=[dc.Handle(nodes=[0])])
    with pytest.raises(ValueError, match="handle nodes"):
        dc.BatchSimulator([scenes[0], held])
    with pytest.raises(ValueError, match="obstacle"):
        dc.BatchSimulator([drop_scene(), dataclasses.replace(drop_scene(), obstacles=[
            dc.Obstacle(dc.Mesh(*obstacles.box((0.3, 0.4, 0.4), (0.0, 0.0, -0.2))))])])
    batch = dc.BatchSimulator(scenes)
    states = batch.reset()
    with pytest.raises(ValueError, match="states must hold one entry per scene \\(3\\), got 2"):
        batch.step(states[:2])
    with pytest.raises(ValueError, match="controls must have the batch size 3 first"):
        batch.step(states, torch.zeros(2, batch.num_vertices, 3, dtype=D))
    with pytest.raises(ValueError, match="scene 2: external_force"):
        batch.step(states, [None, None, torch.zeros(batch.num_vertices + 1, 3, dtype=D)])
    with pytest.raises(ValueError, match="scene 1: state.x"):
        batch.step([states[0], dc.State(x=states[1].x[:-1], v=states[1].v[:-1]), states[2]])


def test_end_to_end_gradient_against_finite_differences():
    """d/d(wind speed of scene 1) of a loss over all scenes' positions after 3 steps."""
    scenes = wind_batch()
    batch = dc.BatchSimulator(scenes)
    base = batch.parameters()
    w = torch.randn(3, batch.num_vertices, 3, generator=torch.Generator().manual_seed(2),
                    dtype=D)

    def loss(velocity):
        params = list(base)
        params[1] = params[1].replace(wind_velocity=velocity)
        return (w * batch.rollout(3, params=params)[:, -1]).sum()

    v0 = base[1].wind_velocity.detach().clone()
    t = v0.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(loss(t), t)
    eps = 1e-6
    fd = torch.stack([(loss(v0 + eps * e) - loss(v0 - eps * e)) / (2 * eps)
                      for e in torch.eye(3, dtype=D)])
    err = float((g - fd).abs().max() / fd.abs().max())
    record("batch: end-to-end wind gradient vs central FD, relative", f"{err:.1e}")
    assert err < 1e-6


def test_readme_batches_snippet_runs():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = text.split("### Batches", 1)[1].split("\n### ", 1)[0]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    namespace = {}
    exec(compile(code, "README.md (Batches)", "exec"), namespace)
    assert namespace["traj"].shape[:2] == (2, 4)
    assert torch.isfinite(namespace["density"].grad).all()


# --- the batched proximity pairs ----------------------------------------------------------------
def _throw_states(count=3, steps=12):
    """``count`` states of the throw scene (its cloth on the table, pushed differently)."""
    from diffcloth.envs.basket_throw import build_scene

    sim = dc.Simulator(build_scene(8))
    out = []
    for k in range(count):
        state = sim.reset()
        push = torch.zeros(sim.num_vertices, 3, dtype=D)
        push[:, 0] = -0.02 * k  # the cloth slides on the table, within its repulsion
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            for _ in range(steps + 4 * k):
                state = sim.step(state, push)
        out.append(state)
    return sim, out


def _proximity_inputs(sim, states):
    m = sim.model
    ox = states[0].obstacle_x  # the obstacles do not move
    return m, ox, dict(faces=m.faces, edges=m.proximity_edges, edge_faces=m.proximity_edge_faces,
                       face_area=m.face_area, vertex_area=m.vertex_area, edge_area=m.edge_area,
                       repulsion_thickness=5e-3)


@pytest.mark.parametrize("continuous", [False, True])
def test_proximity_batch_op_equals_single_calls(continuous):
    sim, states = _throw_states()
    m, ox, kw = _proximity_inputs(sim, states)
    obstacles = (ox, sim.obstacles.faces, *sim.obstacles.edges)
    n = m.num_vertices
    aliases = [None, None, torch.arange(n)]
    aliases[1] = torch.arange(n)
    aliases[1][1] = 0  # vertex 1 an alias of vertex 0 in scene 1 alone
    x = torch.stack([s.x for s in states])
    torch.set_num_threads(2)  # the scenes in parallel: the same pairs
    pv, pk, pa, count, seconds = ops.proximity_pairs_batch(
        x, x, **kw, obstacles=(ox.expand(3, -1, -1), *obstacles[1:]), continuous=continuous,
        aliases=torch.stack([torch.arange(n) if a is None else a for a in aliases]))
    torch.set_num_threads(1)
    assert pv.shape[:2] == pk.shape == pa.shape and count.dtype == torch.long
    assert bool((seconds >= 0).all())
    for b, s in enumerate(states):
        one = ops.proximity_pairs(s.x, s.x, **kw, obstacles=obstacles, continuous=continuous,
                                  aliases=aliases[b])
        c = int(count[b])
        assert c == one[0].shape[0] and c > 0
        assert torch.equal(pv[b, :c], one[0]) and torch.equal(pk[b, :c], one[1])
        assert torch.equal(pa[b, :c], one[2])
        assert not bool(pa[b, c:].any())  # the padding
    assert len(set(count.tolist())) > 1  # scenes of different pair counts


def test_proximity_batch_op_bad_inputs():
    sim, states = _throw_states(count=2, steps=2)
    m, ox, kw = _proximity_inputs(sim, states)
    x = torch.stack([s.x for s in states])
    obstacles = (ox.expand(2, -1, -1), sim.obstacles.faces, *sim.obstacles.edges)
    with pytest.raises(ValueError, match=r"x: expected shape \(B, n, 3\)"):
        ops.proximity_pairs_batch(x[0], x[0], **kw)
    with pytest.raises(ValueError, match=r"geometry_x: expected shape \(2, 81, 3\)"):
        ops.proximity_pairs_batch(x, x[:1], **kw)
    with pytest.raises(ValueError, match=r"obstacle_x: expected shape \(2, \*, 3\)"):
        ops.proximity_pairs_batch(x, x, **kw, obstacles=(ox, *obstacles[1:]))
    bad = x.clone()
    bad[1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN or Inf"):
        ops.proximity_pairs_batch(bad, x, **kw)
    with pytest.raises(TypeError, match="x: expected dtype Double"):
        ops.proximity_pairs_batch(x.float(), x, **kw)
    with pytest.raises(ValueError, match=r"aliases: expected shape \(2, 81\)"):
        ops.proximity_pairs_batch(x, x, **kw, aliases=torch.arange(81))
    rows = torch.arange(81).repeat(2, 1)
    rows[1, 5] = 200
    with pytest.raises(ValueError, match="aliases: entry 5 is 200"):
        ops.proximity_pairs_batch(x, x, **kw, aliases=rows)
    with pytest.raises(ValueError, match="repulsion_thickness"):
        ops.proximity_pairs_batch(x, x, **{**kw, "repulsion_thickness": 0.0})


def test_throw_batch_equals_separate_runs():
    """The throw (proximity pairs, obstacles, self-collision): the batch's pairs, found in one
    call for all scenes, give each scene the steps of its own simulator, bit for bit."""
    from diffcloth.envs.basket_throw import build_scene

    scenes = [build_scene(8) for _ in range(3)]
    batch = dc.BatchSimulator(scenes)
    sims = [dc.Simulator(s) for s in scenes]
    pushes = []
    for k in range(3):
        p = torch.zeros(batch.num_vertices, 3, dtype=D)
        p[:, 2], p[:, 1] = 0.25 + 0.1 * k, 0.05 * k
        pushes.append(p)
    states_b, states_s = batch.reset(), [s.reset() for s in sims]
    pairs = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in range(40):
            ctl = pushes if k < 20 else None
            torch.set_num_threads(2)
            states_b = batch.step(states_b, ctl)
            torch.set_num_threads(1)
            states_s = [sim.step(s, None if ctl is None else ctl[b])
                        for b, (sim, s) in enumerate(zip(sims, states_s, strict=True))]
            for sb, ss in zip(states_b, states_s, strict=True):
                assert torch.equal(sb.x, ss.x) and torch.equal(sb.v, ss.v)
                assert sb.status.proximity == ss.status.proximity
                pairs += sb.status.proximity
    assert pairs > 0


def test_a_batchs_scenes_keep_their_extended_patterns():
    """Scenes of a batch with proximity pairs outside the mesh's pattern, each its own, step
    in turn without building again a pattern another scene's step built since (the topology
    keeps the last few): the batch builds at most the patterns its scenes build alone (once
    each here, fewer than it keeps), and their steps are theirs, bit for bit."""
    from diffcloth.envs.basket_throw import ThrowTask, build_scene

    task = ThrowTask(resolution=8)
    pushes = [torch.zeros((task.num_vertices, 3), dtype=D).index_copy(
        0, task.corners, torch.tensor([[0.3, s, 0.3]] * 4, dtype=D)) for s in (0.3, -0.1, 0.1)]

    def builds(run):
        before = ops.solver_totals()["pattern_builds"]
        out = run()
        return out, ops.solver_totals()["pattern_builds"] - before

    def alone(push):
        sim = dc.Simulator(build_scene(8))
        s = sim.reset()
        for _ in range(60):
            s = sim.step(s, push)
        return s.x

    batch = dc.BatchSimulator([build_scene(8) for _ in pushes])

    def together():
        states = batch.reset()
        for _ in range(60):
            states = batch.step(states, pushes)
        return [s.x for s in states]

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        single = [builds(lambda p=p: alone(p)) for p in pushes]
        xs, built = builds(together)
    assert all(n > 0 for _, n in single)
    assert built <= sum(n for _, n in single) < 32  # (one pattern kept: 67 here)
    assert all(torch.equal(x, s) for x, (s, _) in zip(xs, single, strict=True))


def test_divergence_check_batch_decides_as_check():
    """DivergenceGuard.check_batch marks exactly the steps that check marks, near the limits
    too (a vertex moved just under and just over the cloth's size, a kinetic energy just
    under and over a thousandfold)."""
    from diffcloth.diagnostics import DivergenceGuard

    sims = [dc.Simulator(s) for s in wind_batch()]
    start = sims[0].reset()
    g = sims[0]._divergence
    steps = []
    # far from the limit, within the margin that check decides (both sides of it, by a few
    # units in the last place), and just outside that margin
    edge = [g.size * (1 + k * 2.0 ** -52) for k in (-4, -1, 1, 4)]
    for moved in (0.0, 0.99 * g.size, 1.01 * g.size, *edge, g.size * (1 - 2e-6)):
        x = start.x.clone()
        x[0, 0] += moved
        steps.append((start, dataclasses.replace(start, x=x)))
    floor = g.mass * 9.8 * max(g.size, 1e-3)
    for factor in (0.99e3, 1.01e3):
        speed = (2 * factor * floor / g.mass) ** 0.5  # kinetic energy factor * floor
        v = torch.full_like(start.v, speed / 3 ** 0.5)
        steps.append((start, dataclasses.replace(start, v=v)))
    bad = start.x.clone()
    bad[1, 1] = float("nan")
    steps.append((start, dataclasses.replace(start, x=bad)))
    params = [sims[0].parameters()] * len(steps)

    def marks(run):
        out = [(a, dataclasses.replace(b, status=dc.StepStatus())) for a, b in steps]
        guards = [DivergenceGuard(sims[0].scene, sims[0].model.x0, sims[0].vertex_masses())
                  for _ in steps]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            run(guards, out)
        return [b.status.diverging for _, b in out]

    single = marks(lambda gs, out: [gd.check(a, b, p) for gd, (a, b), p in
                                    zip(gs, out, params, strict=True)])
    batched = marks(lambda gs, out: DivergenceGuard.check_batch(gs, out, params))
    # the start states and masses handed in stacked, as a BatchSimulator's step does
    starts = tuple(torch.stack([getattr(a, name) for a, _ in steps]).numpy()
                   for name in ("x", "v"))
    stacked = marks(lambda gs, out: DivergenceGuard.check_batch(
        gs, out, params, starts=starts, masses=np.stack([gd._masses for gd in gs])))
    assert single == batched == stacked
    assert single[:3] == [False, False, True] and single[7:] == [False, False, True, False]
    assert True in single[3:7]  # the edge cases straddle the limit


def test_stack_reuses_only_unchanged_inputs():
    """The batch's stacked inputs kept between steps: reused for the same tensors unchanged,
    stacked anew after an in-place change or once a tensor requires grad (its gradient
    reaches it), and positions that are one tensor's rows passed as that tensor."""
    from diffcloth.batch import _stacked

    cache = {}
    a, b = torch.ones(3, dtype=D), torch.zeros(3, dtype=D)
    first = _stacked([a, b], "density", cache)
    assert _stacked([a, b], "density", cache) is first
    assert _stacked([a, b.clone()], "density", cache) is not first  # another tensor
    again = _stacked([a, b], "density", cache)
    b.add_(1.0)  # changed in place
    changed = _stacked([a, b], "density", cache)
    assert changed is not again and torch.equal(changed[1], b)
    b.requires_grad_(True)
    with_grad = _stacked([a, b], "density", cache)
    assert with_grad.requires_grad
    (g,) = torch.autograd.grad(with_grad.sum(), b)
    assert torch.equal(g, torch.ones(3, dtype=D))
    rows = torch.randn(2, 4, 3, dtype=D)
    assert _stacked([rows[0], rows[1]], "x", cache) is rows
    assert _stacked([rows[1], rows[0]], "x", cache) is not rows  # not in order
    assert torch.equal(_stacked([rows[1], rows[0]], "x", cache), rows.flip(0))


def test_proximity_ops_opcheck():
    sim, states = _throw_states(count=2, steps=2)
    m, ox, kw = _proximity_inputs(sim, states)
    of, oe, oef = sim.obstacles.faces, *sim.obstacles.edges
    x = torch.stack([s.x for s in states])
    mesh = (kw["faces"], kw["edges"], kw["edge_faces"], kw["face_area"], kw["vertex_area"],
            kw["edge_area"])
    torch.library.opcheck(torch.ops.diffcloth.proximity_pairs.default,
                          (x[0], x[0], *mesh, ox, of, oe, oef, 5e-3, True, False))
    torch.library.opcheck(torch.ops.diffcloth.proximity_pairs_batch.default,
                          (x, x, *mesh, ox.expand(2, -1, -1).contiguous(), of, oe, oef, 5e-3,
                           True, False))
