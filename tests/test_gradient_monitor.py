"""The gradient's growth backwards through a rollout (diffcloth.gradient_monitor) and truncated
backpropagation (Simulator.rollout(gradient_horizon=K)): the monitor measures the growth of
the gradient at each step's start state and warns past its limit; truncation cuts the state
from the graph every K steps and leaves the forward unchanged."""

import warnings

import pytest
import torch

import diffcloth as dc
from diffcloth import obstacles

D = torch.float64


def _hanging(n=4):
    mesh = dc.grid(n, n, size=0.3, plane="xz")
    top = [i for i in range(mesh.num_vertices) if float(mesh.vertices[i, 2]) > 0.3 - 1e-9]
    scene = dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock"))],
                     handles=[dc.Handle([top[0], top[-1]])],
                     wind=dc.Wind(velocity=torch.tensor([2.0, 0.0, 0.0], dtype=D)),
                     frame_time=0.02, frame_steps=1)
    return dc.Simulator(scene)


def _density_gradient(sim, steps, **rollout):
    params = sim.parameters()
    rho = params.density.detach().clone().requires_grad_()
    x = sim.rollout(steps, params=params.replace(density=rho), **rollout)
    (g,) = torch.autograd.grad(x[-1][:, 2].mean(), rho)
    return float(g), x.detach()


def test_monitor_measures_the_growth_and_warns_past_its_limit():
    sim = _hanging()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning at the default limit
        _density_gradient(sim, 30)
    mon = sim.gradient_monitor
    # every step whose start state is on the graph: all but the first (the initial state does
    # not require grad), from the last step back
    assert mon.steps == 29 and [s for s, _ in mon.history] == list(range(29, 0, -1))
    norms = [nm for _, nm in mon.history]
    assert mon.growth == pytest.approx(max(norms) / norms[0])
    assert 1.0 <= mon.growth < 1e3 and not mon.warned
    mon.limit = 0.5 * mon.growth  # the same pass again, now past the limit
    with pytest.warns(RuntimeWarning, match="the gradient grew .*-fold backwards over"):
        _density_gradient(sim, 30)
    assert mon.warned
    with warnings.catch_warnings():  # once per simulator
        warnings.simplefilter("error")
        _density_gradient(sim, 30)


def test_gradient_horizon_truncates_the_state_and_keeps_the_forward():
    """With gradient_horizon = K the gradient is the sum over windows of each window's
    sensitivity, the state entering a window held constant: equal to a hand-made rollout
    that detaches the state every K steps; the trajectory is the same to the bit."""
    sim = _hanging()
    g_full, x_full = _density_gradient(sim, 30)
    g_trunc, x_trunc = _density_gradient(sim, 30, gradient_horizon=10)
    assert torch.equal(x_full, x_trunc)
    params = sim.parameters()
    rho = params.density.detach().clone().requires_grad_()
    p = params.replace(density=rho)
    s = sim.reset()
    for k in range(30):
        s = sim.step(s, params=p)
        if (k + 1) % 10 == 0 and k + 1 < 30:
            s = dc.State(x=s.x.detach(), v=s.v.detach(), time=s.time, step=s.step)
    (g_hand,) = torch.autograd.grad(s.x[:, 2].mean(), rho)
    assert g_trunc == pytest.approx(float(g_hand), rel=1e-12)
    assert g_trunc != pytest.approx(g_full, rel=1e-3)  # the truncation changes the gradient
    with pytest.raises(ValueError, match="gradient_horizon must be a positive integer"):
        sim.rollout(3, gradient_horizon=0)


def test_resting_contact_gradient_does_not_grow():
    """A cloth dropped on a box and left resting for 200 steps (no damping, the default
    contact): the gradient at the start state is within 1000 times the one at the end (the
    landing's sensitivity; measured 174), far from the millionfold of a chaotic rollout."""
    cloth = dc.Cloth(dc.grid(6, 6, size=0.5, origin=(-0.25, -0.25, 0.02)),
                     dc.Material.preset("gray-interlock"))
    scene = dc.Scene(cloths=[cloth],
                     obstacles=[dc.Obstacle(dc.Mesh(*obstacles.box((0.4, 0.4, 0.4),
                                                                   (0.0, 0.0, -0.2))))],
                     frame_time=0.01, frame_steps=1, self_collision=False)
    sim = dc.Simulator(scene)
    _density_gradient(sim, 200)
    assert sim.gradient_monitor.steps == 199
    assert sim.gradient_monitor.growth < 1e3
