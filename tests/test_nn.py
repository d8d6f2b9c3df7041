"""ClothRollout: gradients reach a network through the simulator; the scene is left as it was."""

import pytest
import torch

from diffcloth.builtin_scenes import wind_scene
from diffcloth.estimation import mean_material
from diffcloth.nn import ClothRollout


def _scene():
    return wind_scene(mean_material(), resolution=4)


def test_gradient_reaches_network_weights():
    torch.manual_seed(0)
    scene = _scene()
    model = ClothRollout(scene)
    mat = scene.cloths[0].material
    net = torch.nn.Linear(3, 1 + 24 + 15).double()
    out = 0.1 * net(torch.ones(3, dtype=torch.float64))
    X = model(density=mat.density * out[0].exp(),
              stretching=mat.stretching * out[1:25].reshape(6, 4).exp(),
              bending=mat.bending * out[25:].reshape(3, 5).exp(), num_steps=4)
    assert X.shape == (5, 25, 3)
    X[-1, :, 2].sum().backward()
    assert net.weight.grad is not None and net.weight.grad.abs().sum() > 0


def test_forces_and_initial_state_get_gradients():
    scene = _scene()
    model = ClothRollout(scene)
    f = torch.zeros(25, 3, dtype=torch.float64, requires_grad=True)
    v0 = torch.zeros(25, 3, dtype=torch.float64, requires_grad=True)
    X = model(forces=f, v0=v0, num_steps=3)
    X[-1].sum().backward()
    assert f.grad.abs().sum() > 0 and v0.grad.abs().sum() > 0


def test_scene_is_restored():
    scene = _scene()
    mat = scene.cloths[0].material
    before = (mat.density, mat.stretching, mat.bending)
    model = ClothRollout(scene)
    d = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)
    X1 = model(density=d, num_steps=3)
    assert mat.density is before[0] and mat.stretching is before[1] and mat.bending is before[2]
    X0 = model(num_steps=3)
    X_ref = ClothRollout(_scene())(num_steps=3)
    assert torch.allclose(X0, X_ref)
    assert not torch.allclose(X1, X0)
    with pytest.raises(ValueError, match=r"stretching must have shape \(6, 4\)"):
        model(stretching=torch.zeros(2, 2, dtype=torch.float64), num_steps=1)
    assert mat.stretching is before[1]
