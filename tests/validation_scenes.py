"""The materials, cloths and scene files of the validation tests (tests/test_validation.py,
tests/test_validation_simulator.py)."""

import json

import torch

from diffcloth.material import Material
from diffcloth.mesh import grid
from diffcloth.mesh_io import save_obj
from diffcloth.scene import Cloth

D = torch.float64
META = torch.zeros(3, dtype=D, device="meta")


def material(stretching=None, bending=None) -> Material:
    m = Material.preset("gray-interlock")
    s = m.stretching.clone() if stretching is None else stretching
    b = m.bending.clone() if bending is None else bending
    return Material(density=m.density, stretching=s, bending=b)


def stretching_with(row, col, value):
    s = Material.preset("gray-interlock").stretching.clone()
    s[row, col] = value
    return s


def cloth(**kw) -> Cloth:
    return Cloth(grid(2, 2, size=0.2), kw.pop("material", None) or material(), **kw)


def write_scene(tmp_path, cloth_entry=None, **changes):
    (tmp_path / "meshes").mkdir(exist_ok=True)
    save_obj(tmp_path / "meshes" / "square.obj", grid(2, 2, size=0.2))
    scene = {
        "frame_time": 0.04, "frame_steps": 2,
        "cloths": [{"mesh": "meshes/square.obj", "materials": [{"data": "gray-interlock"}],
                    **(cloth_entry or {})}],
        "handles": [{"nodes": [0, 2]}],
        "disable": ["collisions"],
    }
    scene.update(changes)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))
    return path
