"""The energies of a state (``diffcloth.energy``, ``Simulator.energy``) and the approximate
backward of the step that leaves out the derivative of the force Jacobian
(``Simulator(step_backward="no_jacobian_derivative")``)."""

import dataclasses

import pytest
import torch
from reference_step import internal_forces
from summary import record

import diffcloth as dc
from diffcloth.builtin_scenes import wind_scene
from diffcloth.energy import energies

D = torch.float64
SUMMARY = "Energies of a state; the step's backward without the Jacobian's derivative"


def _sim(model=None):
    cloth = dc.Cloth(dc.grid(4, 4, size=0.4, plane="xz"), dc.Material.preset("11oz-black-denim"))
    kw = {} if model is None else dict(model=model)
    return dc.Simulator(dc.Scene(cloths=[cloth], disable=["collisions"], **kw))


def _perturbed(sim, seed=0, scale=0.01):
    gen = torch.Generator().manual_seed(seed)
    x0 = sim.model.x0
    return (x0 * torch.tensor([1.05, 1.0, 0.97], dtype=D)
            + scale * torch.randn(x0.shape, generator=gen, dtype=D))


@pytest.mark.parametrize("model", [None, dc.ModelOptions.paper()], ids=["plain", "paper"])
def test_the_elastic_forces_are_the_energies_gradient_at_fixed_stiffness(model):
    """With tables that do not vary with the strain, -dE/dx is the model's internal force."""
    sim = _sim(model)
    params = sim.parameters()
    params = params.replace(stretching=torch.full_like(params.stretching, 40.0),
                            bending=torch.full_like(params.bending, 2e-5))
    x = _perturbed(sim).requires_grad_()
    e = energies(sim, x, params=params)
    (grad,) = torch.autograd.grad(e["stretching"] + e["bending"], x)
    m = sim.model
    flags = 0 if model is None else model.flags
    geometry = x.detach() if model is not None and model.lagged_geometry else None
    force, _ = internal_forces(x.detach(), m.faces, m.face_material, m.dm_inv, m.face_area,
                               m.hinges, m.hinge_material, m.hinge_data, params.stretching,
                               params.bending, params.damping, sim.dt, flags & 3, geometry)
    err = float((grad + force).norm() / force.norm())
    record(SUMMARY, f"-dE/dx against the internal force ({'paper' if model else 'plain'}): "
           f"{err:.1e}")
    assert e["stretching"] > 0 and e["bending"] > 0
    assert err < 1e-12


def test_energies_of_a_state():
    sim = _sim()
    state = sim.reset()
    e0 = sim.energy(state)
    assert e0["kinetic"] == 0 and abs(e0["stretching"]) < 1e-20 and e0["bending"] < 1e-20
    mass = sim.vertex_masses()
    v = torch.zeros_like(state.x)
    v[:, 0] = 2.0
    x = state.x + torch.tensor([0.0, 0.0, 1.0], dtype=D)
    e1 = sim.energy(dataclasses.replace(state, x=x, v=v))
    assert e1["kinetic"] == pytest.approx(0.5 * float(mass.sum()) * 4.0, rel=1e-12)
    assert e1["gravity"] - e0["gravity"] == pytest.approx(9.8 * float(mass.sum()), rel=1e-12)
    stretched = sim.energy(dataclasses.replace(state, x=_perturbed(sim)))
    assert stretched["elastic"] == stretched["stretching"] + stretched["bending"] > 0


def test_energies_bad_input():
    sim = _sim()
    with pytest.raises(ValueError, match="x must have shape"):
        energies(sim, torch.zeros(3, 3, dtype=D))
    with pytest.raises(ValueError, match="v must have shape"):
        energies(sim, sim.model.x0, torch.zeros(2, 3, dtype=D))


def test_energy_is_differentiable_in_the_density():
    sim = _sim()
    params = sim.parameters()
    rho = params.density.clone().requires_grad_()
    v = torch.ones_like(sim.model.x0)
    e = energies(sim, sim.model.x0, v, params=params.replace(density=rho))
    (g,) = torch.autograd.grad(e["kinetic"], rho)
    assert float(g) == pytest.approx(float(e["kinetic"]) / float(rho), rel=1e-12)


def _wind_loss(step_backward, steps=6):
    scene = wind_scene(resolution=4, frames=3)
    sim = dc.Simulator(scene, step_backward=step_backward)
    params = sim.parameters()
    leaves = dict(density=params.density.clone().requires_grad_(),
                  stretching=params.stretching.clone().requires_grad_(),
                  wind_velocity=params.wind_velocity.clone().requires_grad_())
    x = sim.rollout(steps, params=params.replace(**leaves))
    loss = (x[-1] * torch.linspace(0.5, 1.5, x[-1].numel(), dtype=D).reshape(x[-1].shape)).sum()
    grads = torch.autograd.grad(loss, list(leaves.values()))
    return x[-1].detach(), dict(zip(leaves, grads, strict=True))


APPROXIMATION_ERROR = {"density": 1.99e-2, "stretching": 3.61e-1, "wind_velocity": 2.97e-2}


def test_the_backward_without_the_jacobians_derivative():
    """The forward is the same; the gradients differ from the exact ones by a measurable
    amount (the terms left out), and stay finite."""
    x_exact, exact = _wind_loss("exact")
    x_drop, dropped = _wind_loss("no_jacobian_derivative")
    assert torch.equal(x_exact, x_drop)
    for name in exact:
        err = float((dropped[name] - exact[name]).norm() / exact[name].norm())
        record(SUMMARY, f"relative error of the approximate gradient, {name} (6 steps, 4x4): "
               f"{err:.2e}")
        assert torch.isfinite(dropped[name]).all()
        # the terms left out matter, by an amount of their own per input (measured 1.99e-2,
        # 3.61e-1 and 2.97e-2): within a factor of 3 of it
        low, high = APPROXIMATION_ERROR[name] / 3, APPROXIMATION_ERROR[name] * 3
        assert low < err < high, (name, err)


def test_step_backward_bad_settings():
    scene = wind_scene(resolution=2, frames=1)
    with pytest.raises(ValueError, match="step_backward must be one of"):
        dc.Simulator(scene, step_backward="approximate")
    with pytest.raises(ValueError, match="needs newton_iterations=1"):
        dc.Simulator(scene, step_backward="no_jacobian_derivative", newton_iterations=3)
