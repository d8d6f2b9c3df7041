"""BatchClothRollout: each row equals its own ClothRollout call (forward bit for bit,
gradients), gradcheck in float64, and clear errors for inputs that do not fit the batch."""

import dataclasses

import pytest
import torch

from diffcloth.builtin_scenes import wind_scene
from diffcloth.estimation import mean_material
from diffcloth.nn import BatchClothRollout, ClothRollout

F64 = torch.float64


def _scene(resolution=4):
    return wind_scene(mean_material(), resolution=resolution)


def _inputs(scene, B=3, steps=3, seed=0):
    """Distinct materials, forces and initial velocities per row (leaves)."""
    g = torch.Generator().manual_seed(seed)
    mat = scene.cloths[0].material
    n = scene.cloths[0].mesh.num_vertices
    scale = torch.linspace(0.7, 1.4, B, dtype=F64)
    return {
        "density": mat.density * scale,
        "stretching": mat.stretching[None] * scale.flip(0)[:, None, None],
        "bending": mat.bending[None] * scale[:, None, None] ** 2,
        "forces": 0.01 * torch.randn(B, steps, n, 3, dtype=F64, generator=g),
        "v0": 0.05 * torch.randn(B, n, 3, dtype=F64, generator=g),
    }


def _leaves(inputs):
    return {k: v.detach().clone().requires_grad_(True) for k, v in inputs.items()}


@pytest.mark.parametrize("threads", [1, 2])
def test_rows_equal_separate_cloth_rollouts(threads):
    scene = _scene()
    B, steps = 3, 3
    base = _inputs(scene, B, steps)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        batch = _leaves(base)
        X = BatchClothRollout(scene)(**batch, num_steps=steps)
        assert X.shape == (B, steps + 1, 25, 3) and X.dtype == F64
        w = torch.randn(X.shape, dtype=F64, generator=torch.Generator().manual_seed(1))
        (X * w).sum().backward()
        single = ClothRollout(scene)
        for b in range(B):
            row = {k: v[b].detach().clone().requires_grad_(True) for k, v in base.items()}
            Y = single(**row, num_steps=steps)
            assert torch.equal(Y, X[b].detach()), b  # bit for bit
            (Y * w[b]).sum().backward()
            for k, t in row.items():
                ref = t.grad
                err = (batch[k].grad[b] - ref).abs().max() / ref.abs().max()
                assert ref.abs().max() > 0 and err <= 1e-12, (b, k, float(err))
    finally:
        torch.set_num_threads(before)


def test_gradcheck_float64_tiny_scene():
    scene = _scene(resolution=2)  # 9 vertices
    mat = scene.cloths[0].material
    model = BatchClothRollout(scene)
    d = (mat.density * torch.tensor([0.9, 1.2], dtype=F64)).requires_grad_(True)
    S = (mat.stretching[None] * torch.tensor([1.0, 0.6], dtype=F64)[:, None, None]
         ).requires_grad_(True)
    v0 = (0.01 * torch.arange(2 * 9 * 3, dtype=F64).reshape(2, 9, 3)).requires_grad_(True)

    def f(d, S, v0):
        return model(density=d, stretching=S, v0=v0, num_steps=2)

    assert torch.autograd.gradcheck(f, (d, S, v0), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_scenes_list_batch_size_and_dtype():
    scene = _scene()
    other = dataclasses.replace(scene.cloths[0].material, density=scene.cloths[0].material
                                .density * 1.5)
    from diffcloth.estimation import with_material

    scenes = [scene, with_material(scene, other)]
    X = BatchClothRollout(scenes)(num_steps=2)  # each row its own scene's material
    for b, s in enumerate(scenes):
        assert torch.equal(X[b], ClothRollout(s)(num_steps=2))
    # one scene, B from batch_size; float32 inputs give a float32 trajectory
    X3 = BatchClothRollout(scene, batch_size=3)(num_steps=2)
    assert X3.shape == (3, 3, 25, 3) and torch.equal(X3[2], X[0])
    d32 = torch.full((2,), float(scene.cloths[0].material.density), dtype=torch.float32,
                     requires_grad=True)
    X32 = BatchClothRollout(scene)(density=d32, num_steps=2)
    assert X32.dtype == torch.float32
    X32.sum().backward()
    assert d32.grad.dtype == torch.float32 and d32.grad.abs().sum() > 0
    model = BatchClothRollout(scene)
    model(density=d32.detach(), num_steps=1)
    assert len(model.last_states) == 2 and not model.last_states[0].status.error


def test_bad_inputs_raise_naming_them():
    scene = _scene()
    model = BatchClothRollout(scene)
    mat = scene.cloths[0].material
    d2 = mat.density.expand(2).clone()
    S3 = mat.stretching.expand(3, 6, 4).clone()
    with pytest.raises(ValueError, match="batch sizes disagree: density is 2, stretching is 3"):
        model(density=d2, stretching=S3, num_steps=1)
    with pytest.raises(ValueError, match=r"stretching must have shape \(3, 6, 4\)"):
        model(stretching=torch.ones(3, 4, 6, dtype=F64), num_steps=1)
    with pytest.raises(ValueError, match=r"x0 must have shape \(2, 25, 3\)"):
        model(density=d2, x0=torch.zeros(2, 24, 3, dtype=F64), num_steps=1)
    with pytest.raises(ValueError, match=r"forces must have shape \(2, 4, 25, 3\)"):
        model(density=d2, forces=torch.zeros(2, 3, 25, 3, dtype=F64), num_steps=4)
    with pytest.raises(ValueError, match="density must have the batch dimension first"):
        model(density=mat.density, num_steps=1)
    with pytest.raises(ValueError, match=r"density\[1\] must be finite and > 0"):
        model(density=torch.tensor([0.1, -0.1], dtype=F64), num_steps=1)
    with pytest.raises(ValueError, match="no input gives the batch size"):
        model(num_steps=1)
    with pytest.raises(TypeError, match="bending must be a torch.Tensor"):
        model(bending=[[0.0] * 5] * 3, num_steps=1)
    with pytest.raises(ValueError, match="the module's batch_size is 2, density is 3"):
        BatchClothRollout(scene, batch_size=2)(density=mat.density.expand(3), num_steps=1)
    with pytest.raises(ValueError, match="batch_size 3 disagrees with the 2 scenes"):
        BatchClothRollout([scene, scene], batch_size=3)
    with pytest.raises(ValueError, match="checkpoint_every is not supported for a batch"):
        BatchClothRollout(scene, checkpoint_every=2)
    with pytest.raises(ValueError, match="checkpoint_every must be a positive integer"):
        BatchClothRollout(scene, checkpoint_every=0)
    other = wind_scene(mean_material(), resolution=3)
    with pytest.raises(ValueError, match="scene 1 differs from scene 0"):
        BatchClothRollout([scene, other])


def test_readme_example_runs():
    """README's Batches section: its second example (the layer) runs after the first."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = text.split("### Batches", 1)[1].split("\n### ", 1)[0]
    blocks = [b.split("```", 1)[0] for b in section.split("```python\n")[1:]]
    namespace = {}
    for i, code in enumerate(blocks[:2]):
        exec(compile(code, f"README.md (Batches, example {i + 1})", "exec"), namespace)
    assert namespace["X"].shape == (3, 5, 81, 3) and namespace["X"].dtype == F64
    assert namespace["density"].grad.shape == (3,)
    assert torch.isfinite(namespace["density"].grad).all()
