"""Simulator.rollout(checkpoint_every=k): the trajectory to the bit and the gradients of the
whole graph's backward (kept factors) to 1e-12, on a hanging cloth and a cloth dropped on a
box; the recomputation's side effects once; last_state detached; bad k rejected; a central
finite difference of a checkpointed gradient."""

import gc
import sys
import warnings

import pytest
import torch

import diffcloth as dc
from diffcloth import collision, obstacles, ops
from diffcloth.builtin_scenes import wind_scene
from diffcloth.nn import ClothRollout

D = torch.float64
STEPS = 12


def hanging():
    return wind_scene("gray-interlock", resolution=5, frame_time=0.02, frame_steps=1)


def hanging_lagged():  # the state carries the lagged geometry positions too
    return hanging().replace(model=dc.ModelOptions(lagged_geometry=True))


def on_box():
    """An 8x8 cloth 3 cm above a box, falling at 1 m/s: impacts in step 3, then resting on
    the box through the proximity contact, self-collision on."""
    cloth = dc.Cloth(dc.grid(8, 8, size=0.8, origin=(-0.4, -0.4, 0.03)),
                     dc.Material.preset("gray-interlock"),
                     velocity=torch.tensor([0.0, 0.0, -1.0], dtype=D))
    box = dc.Obstacle(dc.Mesh(*obstacles.box((0.4, 0.4, 0.4), center=(0.0, 0.0, -0.2))))
    return dc.Scene(cloths=[cloth], obstacles=[box], frame_time=0.01, frame_steps=1,
                    self_collision=True)


SCENES = {"hanging": hanging, "hanging_lagged": hanging_lagged, "on_box": on_box}


def rollout(sim, k, horizon=None):
    """A rollout from a differentiable initial state, with differentiable forces and density:
    ``(trajectory, final state, loss, gradients w.r.t. density, x0, v0, forces)``."""
    params = sim.parameters()
    density = params.density.detach().clone().requires_grad_()
    s0 = sim.reset()
    x0 = s0.x.detach().clone().requires_grad_()
    v0 = s0.v.detach().clone().requires_grad_()
    gen = torch.Generator().manual_seed(0)
    forces = (0.01 * torch.randn(STEPS, sim.num_vertices, 3, generator=gen, dtype=D)
              ).requires_grad_()
    X, state = sim.rollout(STEPS, state=dc.State(x=x0, v=v0, obstacle_x=s0.obstacle_x),
                           controls=forces, params=params.replace(density=density),
                           gradient_horizon=horizon, checkpoint_every=k, return_state=True)
    weights = torch.linspace(-1.0, 1.0, X.numel(), dtype=D).reshape(X.shape)
    loss = (weights * X).sum() + state.v.square().sum()
    grads = torch.autograd.grad(loss, [density, x0, v0, forces])
    return X.detach(), state, loss.detach(), grads


def relative(a, b):
    return float((a - b).abs().max() / b.abs().max())


@pytest.fixture(scope="module")
def whole_graph():
    """Per scene: its simulator and the rollout without checkpointing (kept factors)."""
    cache = {}

    def get(name):
        if name not in cache:
            sim = dc.Simulator(SCENES[name]())
            cache[name] = (sim, rollout(sim, None))
        return cache[name]

    return get


@pytest.mark.parametrize("k", [1, 4, 5, STEPS, 20])  # 4 divides 12, 5 does not
@pytest.mark.parametrize("name", list(SCENES))
def test_gradients_and_trajectory_equal_the_whole_graph(whole_graph, name, k):
    sim, (X0, s0, loss0, g0) = whole_graph(name)
    X, state, loss, grads = rollout(sim, k)
    assert torch.equal(X, X0) and torch.equal(loss, loss0)
    assert torch.equal(state.x.detach(), s0.x.detach())
    assert torch.equal(state.v.detach(), s0.v.detach())
    assert state.time == s0.time and state.step == s0.step == STEPS
    for g, ref in zip(grads, g0, strict=True):
        assert ref.abs().max() > 0
        assert relative(g, ref) <= 1e-12


def test_the_box_scene_collides():
    """The box scene's steps have impacts and proximity contacts (else its gradients would
    not test checkpointing through collisions)."""
    sim = dc.Simulator(on_box())
    with collision.record_status() as log:
        X, state = sim.rollout(STEPS, checkpoint_every=5, return_state=True)
    assert sum(s.impacts for s in log) > 0
    assert state.status.collisions and state.status.proximity > 0


@pytest.mark.parametrize("k", [4, 5])
def test_with_gradient_horizon(k):
    sim = dc.Simulator(on_box())
    X0, _, _, g0 = rollout(sim, None, horizon=3)
    X, _, _, grads = rollout(sim, k, horizon=3)
    assert torch.equal(X, X0)
    for g, ref in zip(grads, g0, strict=True):
        assert relative(g, ref) <= 1e-12


def test_the_backward_uses_the_recomputed_factors(monkeypatch):
    """The first run keeps no factor but the last segment's; in the backward, each step's
    backward uses and frees the factor its recomputation kept (none is freed unused when the
    recomputation's graph goes), and at most k factors are held."""
    sim = dc.Simulator(hanging())
    d = sim.parameters().density.detach().clone().requires_grad_()
    held, freed = [], []
    release = ops._FactorRef.release

    def record(ref):
        if ref.factor_id is not None and int(ref.factor_id) >= 0:
            held.append(ops.factor_memory()["factors"])
            freed.append((int(ref.factor_id), sys._getframe(1).f_code.co_name))
        release(ref)

    monkeypatch.setattr(ops._FactorRef, "release", record)
    gc.collect()
    before = ops.factor_memory()["factors"]
    X = sim.rollout(STEPS, params=sim.parameters().replace(density=d), checkpoint_every=5)
    assert ops.factor_memory()["factors"] - before == STEPS % 5  # the last segment's
    X.square().sum().backward()
    assert ops.factor_memory()["factors"] == before
    # every step's backward had its own factor
    assert len(freed) == len({i for i, _ in freed}) == STEPS
    assert {caller for _, caller in freed} == {"_backward"}
    assert max(held) - before <= 5


def test_side_effects_happen_once():
    """The collision status is logged once per step and the gradient monitor records each
    step once, as without checkpointing."""
    histories = []
    for k in (None, 5):
        sim = dc.Simulator(on_box())
        v0 = sim.reset().v.clone().requires_grad_()
        with collision.record_status() as log:
            X = sim.rollout(STEPS, state=dc.State(x=sim.reset().x, v=v0),
                            checkpoint_every=k)
            X.square().sum().backward()
        assert len(log) == STEPS
        histories.append(sim.gradient_monitor.history)
    assert len(histories[0]) == STEPS
    assert histories[0] == histories[1]


def test_float32_inputs():
    sim = dc.Simulator(hanging())
    grads = []
    for k in (None, 5):
        forces = torch.zeros(STEPS, sim.num_vertices, 3, dtype=torch.float32,
                             requires_grad=True)
        X = sim.rollout(STEPS, controls=forces, checkpoint_every=k)
        assert X.dtype == torch.float32
        (g,) = torch.autograd.grad(X[-1, :, 1].sum(), forces)
        assert g.dtype == torch.float32
        grads.append(g)
    assert torch.equal(grads[0], grads[1])


@pytest.mark.parametrize("k", [None, 5])
def test_last_state_holds_no_graph(k):
    sim = dc.Simulator(on_box())
    s0 = sim.reset()
    v0 = s0.v.clone().requires_grad_()
    moved = [dc.Control(obstacle_positions=(s0.obstacle_x + 0.0).requires_grad_())
             for _ in range(STEPS)]
    gc.collect()
    before = ops.factor_memory()["factors"]
    X, state = sim.rollout(STEPS, state=dc.State(x=s0.x, v=v0), controls=moved,
                           checkpoint_every=k, return_state=True)
    last = sim.last_state
    for t in (last.x, last.v, last.obstacle_x):
        assert t.grad_fn is None and not t.requires_grad
    assert torch.equal(last.x, state.x.detach()) and torch.equal(last.v, state.v.detach())
    assert last.time == state.time and last.step == STEPS and last.status is state.status
    assert state.x.grad_fn is not None and state.obstacle_x.requires_grad
    assert ops.factor_memory()["factors"] > before
    del X, state
    gc.collect()
    assert ops.factor_memory()["factors"] == before  # last_state kept none alive
    lagged = dc.Simulator(hanging_lagged())
    lagged.rollout(3, state=dc.State(x=lagged.reset().x, v=v0[:36].detach().requires_grad_()))
    assert lagged.last_state.geometry_x is not None
    assert lagged.last_state.geometry_x.grad_fn is None


@pytest.mark.parametrize("bad", [0, -2, 2.5, 3.0, "3", True])
def test_bad_checkpoint_every(bad):
    sim = dc.Simulator(hanging())
    with pytest.raises(ValueError, match="checkpoint_every must be a positive integer"):
        sim.rollout(3, checkpoint_every=bad)
    with pytest.raises(ValueError, match="checkpoint_every must be a positive integer"):
        ClothRollout(hanging(), checkpoint_every=bad)


def test_cloth_rollout_forwards_checkpoint_every():
    scene = hanging()
    plain, checkpointed = ClothRollout(scene), ClothRollout(scene, checkpoint_every=3)
    assert checkpointed.checkpoint_every == 3
    results = []
    for model in (plain, checkpointed):
        d = torch.tensor(0.2, dtype=D, requires_grad=True)
        X = model(density=d, num_steps=7)
        (g,) = torch.autograd.grad(X[-1, :, 2].sum(), d)
        results.append((X.detach(), g))
    assert torch.equal(results[0][0], results[1][0])
    assert relative(results[1][1], results[0][1]) <= 1e-12


def test_without_grad_and_zero_steps():
    sim = dc.Simulator(hanging())
    with torch.no_grad():
        X = sim.rollout(5, checkpoint_every=2)
    assert torch.equal(X, sim.rollout(5))
    X0 = sim.rollout(0, checkpoint_every=2)
    assert X0.shape == (1, sim.num_vertices, 3) and sim.last_state.step == 0


def test_checkpointed_gradient_against_central_differences():
    """d(loss)/d(density) of a 10-step checkpointed rollout (k = 3) against a central
    difference of the forward."""
    sim = dc.Simulator(wind_scene("gray-interlock", resolution=3, frame_time=0.02,
                                  frame_steps=1))
    params = sim.parameters()
    rho = params.density.detach().clone()

    def loss(density, k=None):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no divergence, no fallback
            X = sim.rollout(10, params=params.replace(density=density), checkpoint_every=k)
        return X[-1, :, 1].sum() + X[5, :, 2].sum()

    d = rho.clone().requires_grad_()
    (g,) = torch.autograd.grad(loss(d, 3), d)
    h = 1e-6 * rho
    with torch.no_grad():
        fd = (loss(rho + h) - loss(rho - h)) / (2 * h)
    assert abs(float(fd)) > 1e-3
    assert relative(g, fd) < 1e-6
