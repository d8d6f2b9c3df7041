"""The step's checks run once per value, not once per step: a state the simulator made, and
the scene's parameters, pass through unchecked until they change (a new tensor, or the same
one changed in place), and are checked again then."""

import math

import pytest
import torch

import diffcloth as dc
from diffcloth import state as states
from diffcloth.builtin_scenes import wind_scene


@pytest.fixture
def sim():
    return dc.Simulator(wind_scene(resolution=4))


def test_a_state_the_simulator_made_is_checked_again_after_a_change_in_place(sim):
    s1 = sim.step(sim.reset())
    assert states.state64(s1, sim.num_vertices, sim.num_obstacle_vertices) is s1
    s1.x[0, 0] = math.nan  # in place: the version counter moves
    with pytest.raises(ValueError, match="state.x contains NaN or Inf"):
        sim.step(s1)


def test_a_state_with_a_field_set_since_is_checked_again(sim):
    s1 = sim.step(sim.reset())
    s1.v = torch.full_like(s1.v, math.inf)
    with pytest.raises(ValueError, match="state.v contains NaN or Inf"):
        sim.step(s1)
    s2 = sim.step(sim.reset())
    s2.time = math.nan
    with pytest.raises(ValueError, match="state.time must be finite"):
        sim.step(s2)


def test_a_state_of_another_simulators_sizes_is_checked(sim):
    other = dc.Simulator(wind_scene(resolution=3))
    s1 = other.step(other.reset())
    with pytest.raises(ValueError, match=r"state.x must have shape \(25, 3\)"):
        sim.step(s1)


def test_scene_parameters_follow_changes_in_place(sim):
    s0 = sim.reset()
    first = sim.step(s0)
    again = sim.step(s0)
    assert torch.equal(first.x, again.x)
    sim.scene.wind.velocity[1] += 5.0  # in place (along the cloth's normal)
    windier = sim.step(s0)
    assert not torch.equal(first.x, windier.x)
    params = sim.parameters()
    assert torch.equal(params.wind_velocity, sim.scene.wind.velocity)
    explicit = sim.step(s0, params=params)
    assert torch.equal(explicit.x, windier.x)
    sim.scene.cloths[0].material.density.fill_(-1.0)
    with pytest.raises(ValueError, match="density"):
        sim.step(s0)


def test_scene_parameters_that_require_grad_are_read_at_every_step(sim):
    density = sim.scene.cloths[0].material.density
    density.requires_grad_(True)
    s = sim.reset()
    for _ in range(2):  # each step's parameters carry their own graph
        s1 = sim.step(s)
        s1.x.sum().backward()
        assert density.grad is not None and torch.isfinite(density.grad).all()
        density.grad = None


def test_a_batchs_states_pass_through_until_changed():
    batch = dc.BatchSimulator([wind_scene(resolution=4) for _ in range(2)])
    out = batch.step(batch.reset())
    sim = batch.simulators[0]
    for s in out:
        assert states.state64(s, sim.num_vertices, sim.num_obstacle_vertices) is s
    out[1].v[0, 0] = math.inf  # in place: checked again, naming the scene
    with pytest.raises(ValueError, match="scene 1: state.v contains NaN or Inf"):
        batch.step(out)
    controls = [torch.zeros((sim.num_vertices, 3), dtype=torch.float64), None]
    controls[0][0, 0] = math.nan
    with pytest.raises(ValueError, match="scene 0: external_force contains NaN or Inf"):
        batch.step(batch.reset(), controls)
    with pytest.raises(ValueError, match="external_force must have shape"):
        sim.step(sim.reset(), torch.zeros((3, 3), dtype=torch.float64))


def test_the_parameters_of_many_scenes_stepped_in_turn_are_kept(monkeypatch):
    """A batch of more scenes than any fixed cache would hold (a vector of environments):
    each scene's parameters are built once, not again at every step; an entry goes with its
    scene."""
    import gc

    batch = dc.BatchSimulator([wind_scene(resolution=2) for _ in range(24)])
    built = []
    real = dc.Parameters.from_scene
    monkeypatch.setattr(dc.Parameters, "from_scene",
                        staticmethod(lambda scene: built.append(id(scene)) or real(scene)))
    out = batch.step(batch.reset())
    first = len(built)
    assert first <= 24
    for _ in range(3):
        out = batch.step(out)
    assert len(built) == first
    keys = {id(sim.scene) for sim in batch.simulators}
    assert keys <= set(states._SCENE_PARAMETERS)
    del batch, out
    gc.collect()
    assert not keys & set(states._SCENE_PARAMETERS)


def test_a_batchs_inputs_checked_once_step_as_step_does():
    """``BatchSimulator._checked_inputs`` checks the controls and parameters as ``step`` does
    (naming the scene), once; the steps run from them (a caller's inner loop) give
    ``step``'s bits."""
    batch = dc.BatchSimulator([wind_scene(resolution=3) for _ in range(2)])
    n = batch.num_vertices
    force = torch.linspace(-1e-3, 1e-3, 3 * n, dtype=torch.float64).reshape(n, 3)
    pushes, free, params = batch._checked_inputs([force, None])
    assert pushes[0].external_force is force and pushes[1].external_force is None
    assert all(c.external_force is None and c.handle_targets is None for c in free)
    assert all(p.density.dtype == torch.float64 for p in params)
    ref = inner = batch.reset()
    for k in range(3):
        ref = batch.step(ref, [force, None] if k < 2 else None)
        inner = batch._advance(inner, pushes if k < 2 else free, params, trusted=k > 0)
    for a, b in zip(ref, inner, strict=True):
        assert torch.equal(a.x, b.x) and torch.equal(a.v, b.v) and a.step == b.step
    bad = force.clone()
    bad[1, 2] = math.inf
    with pytest.raises(ValueError, match="scene 1: external_force contains NaN or Inf"):
        batch._checked_inputs([force, bad])
    with pytest.raises(ValueError, match="controls must hold one entry per scene"):
        batch._checked_inputs([force])
    wrong = dc.Parameters.from_scene(batch.simulators[0].scene)
    wrong = wrong.replace(density=-wrong.density)
    with pytest.raises(ValueError, match="scene 0: .*density"):
        batch._checked_inputs(None, [wrong, None])
