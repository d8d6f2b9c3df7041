"""The scene of the paper's Table 1 (diffcloth/configs/table1, builtin_scenes.table1_scene): its
three cloth frames load with the paper's mesh sizes, the material in the paper's convention,
the pyramid where the conf puts it, the conf's time step and magic numbers; the cloth starts
inside the pyramid's rim; the embedded conf itself loads; a resolution the paper has no mesh
for fails in one line."""

import warnings

import pytest
import torch

from diffcloth.builtin_scenes import TABLE1_RESOLUTIONS, table1_config_path, table1_scene
from diffcloth.material import Material
from diffcloth.scene import ModelOptions
from diffcloth.scene_config import load_scene


def scene(r):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # its 5 mm repulsion thickness against short edges
        return table1_scene(r)


@pytest.mark.parametrize("r", TABLE1_RESOLUTIONS)
def test_table1_scene_meshes(r):
    sc = scene(r)
    (cloth,) = sc.cloths
    assert cloth.mesh.num_vertices == (r + 1) ** 2 and cloth.mesh.num_faces == 2 * r * r
    # a saved frame: every node has a velocity (the nv lines), none of them all zero
    assert cloth.mesh.velocities.shape == (cloth.mesh.num_vertices, 3)
    assert float(cloth.mesh.velocities.norm(dim=1).mean()) > 1e-3
    # inside the pyramid's rim square (x in [-0.5, 0.5], y in [-1, 0]) up to the cloth's
    # thickness, and above its apex
    x = cloth.mesh.vertices
    assert float(x[:, 0].abs().max()) < 0.51 and float(x[:, 1].max()) < 0 < 1 + float(
        x[:, 1].min())
    assert float(x[:, 2].min()) > -0.55 - 0.6665 and float(x[:, 2].max()) < 0


def test_table1_scene_settings():
    sc = scene(16)
    mat = sc.cloths[0].material
    gray = Material.preset("gray-interlock")
    assert mat.name == "gray-interlock" and mat.thicken == 2.0
    torch.testing.assert_close(mat.effective_stretching(), gray.stretching * 1e3 * 2)
    torch.testing.assert_close(mat.effective_bending(), gray.bending * 1e-4 * 2)
    assert sc.model == ModelOptions.paper()
    assert sc.dt == pytest.approx(0.02) and sc.frame_steps == 2 and sc.end_time == 1.0
    assert sc.magic.repulsion_thickness == 5e-3 and sc.magic.collision_stiffness == 1e6
    assert sc.proximity and sc.self_collision
    (obstacle,) = sc.obstacles
    assert obstacle.mesh.num_vertices == 5 and obstacle.mesh.num_faces == 4
    assert obstacle.transform.translate == (-0.5, -1.0, -0.55) and obstacle.transform.scale == 1
    apex = obstacle.mesh.vertices[2]
    torch.testing.assert_close(apex, torch.tensor([0.5, 0.5, -0.666539], dtype=torch.float64))


def test_table1_conf_loads_as_it_is():
    """The conf names the 32x32 cloth and ArcSim's material path (the preset stands in)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sc = load_scene(table1_config_path(), convention="paper", check_units=False)
    assert sc.cloths[0].mesh.num_vertices == 33 * 33
    assert sc.cloths[0].material.name == "gray-interlock"


@pytest.mark.parametrize("r", [8, 128, True, "16"])
def test_table1_scene_other_resolutions_fail(r):
    with pytest.raises(ValueError, match="resolution must be one of \\(16, 32, 64\\)"):
        table1_scene(r)
