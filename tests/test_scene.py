"""Tests for diffcloth.scene.load_scene on ArcSim-style scenes written into tmp_path."""

import json
import math
from pathlib import Path

import pytest
import torch

from diffcloth.material import Material
from diffcloth.mesh import MeshError, grid
from diffcloth.mesh_io import save_obj
from diffcloth.scene import Magic, Scene
from diffcloth.scene_config import load_scene

D = torch.float64


def write_scene(tmp_path, **changes):
    (tmp_path / "meshes").mkdir(exist_ok=True)
    (tmp_path / "materials").mkdir(exist_ok=True)
    save_obj(tmp_path / "meshes" / "square.obj", grid(4, 4, size=1.0))
    obstacle = grid(1, 1, size=2.0, origin=(-0.5, -0.5, -1.0))
    save_obj(tmp_path / "meshes" / "floor.obj", obstacle)
    mat = Material.preset("gray-interlock").to_dict()
    del mat["name"]
    (tmp_path / "materials" / "mine.json").write_text(json.dumps(mat))
    scene = {
        "frame_time": 0.04,
        "frame_steps": 4,
        "end_time": 2.0,
        "cloths": [{
            "mesh": "meshes/square.obj",
            "transform": {"translate": [0, 0, 1], "rotate": [90, 1, 0, 0], "scale": 0.5},
            "materials": [{"data": "materials/mine.json", "thicken": 2,
                           "stretching_mult": 1.5, "damping": 0.001}],
        }],
        "motions": [[
            {"time": 0, "transform": {"translate": [0, 0, 0]}},
            {"time": 1, "transform": {"translate": [0, 0, 0.5]}},
        ]],
        "handles": [{"nodes": [20, 24], "end_time": 1.5, "motion": 0}],
        "obstacles": [{"mesh": "meshes/floor.obj", "motion": 0}],
        "gravity": [0, 0, -9.8],
        "wind": {"velocity": [5, 0, 0], "density": 1.2, "drag": 0.1},
        "magic": {"repulsion_thickness": 1e-3, "collision_stiffness": 1e5},
        "disable": ["proximity"],
    }
    scene.update(changes)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))
    return path, scene


def test_load_scene(tmp_path):
    path, _ = write_scene(tmp_path)
    s = load_scene(path)
    assert isinstance(s, Scene)
    assert s.frame_steps == 4 and math.isclose(s.dt, 0.01) and s.end_time == 2.0
    assert torch.equal(s.gravity, torch.tensor([0, 0, -9.8], dtype=D))
    assert torch.equal(s.wind.velocity, torch.tensor([5.0, 0, 0], dtype=D))
    assert s.wind.density.item() == 1.2 and s.wind.drag.item() == 0.1
    assert s.magic.repulsion_thickness == 1e-3 and s.magic.handle_stiffness == 1e3
    assert s.disable == ["proximity"]
    c = s.cloths[0]
    g = grid(4, 4, size=1.0)
    # transform is stored, not applied to the mesh; its scale reaches the rest shape
    # (material coordinates) through Cloth.rest_mesh, as for a cloth built in Python
    assert torch.equal(c.mesh.vertices, g.vertices) and torch.equal(c.mesh.face_uv, g.face_uv)
    assert torch.allclose(c.rest_mesh().face_uv, 0.5 * g.face_uv)
    assert torch.allclose(c.rest_mesh().rest_areas.sum(), torch.tensor(0.25, dtype=D))
    assert c.transform.translate == (0, 0, 1) and c.transform.scale == 0.5
    assert c.transform.rotate == (90, 1, 0, 0)
    m = c.material
    assert m.thicken == 2.0 and m.stretching_mult == 1.5 and m.damping == 0.001
    assert torch.equal(m.stretching, Material.preset("gray-interlock").stretching)
    h = s.handles[0]
    assert h.nodes == [20, 24] and h.cloth == 0 and h.start_time == 0 and h.end_time == 1.5
    assert h.motion is s.obstacles[0].motion
    moved = h.motion.displace(torch.zeros(1, 3, dtype=D), 0.5)
    assert torch.allclose(moved, torch.tensor([[0, 0, 0.25]], dtype=D))
    assert s.obstacles[0].mesh.num_faces == 2


def test_load_scene_from_dict(tmp_path):
    _, data = write_scene(tmp_path)
    s = load_scene(data, base_dir=tmp_path)
    assert s.cloths[0].mesh.num_vertices == 25


def test_material_data_resolution(tmp_path):
    _, data = write_scene(tmp_path)
    other = tmp_path / "elsewhere"
    other.mkdir()
    (tmp_path / "materials" / "mine.json").rename(other / "mine.json")
    with pytest.raises(FileNotFoundError, match=r"cloths\[0\]\.materials\[0\]\.data.*mine.json"):
        load_scene(data, base_dir=tmp_path)
    s = load_scene(data, base_dir=tmp_path, materials_dir=other)
    assert s.cloths[0].material.name == "mine"
    for ref in ("navy-sparkle-sweat", "materials/navy-sparkle-sweat.json"):
        data["cloths"][0]["materials"] = [{"data": ref}]
        s = load_scene(data, base_dir=tmp_path)
        assert s.cloths[0].material.name == "navy-sparkle-sweat"
    inline = Material.preset("royal-target").to_dict()
    data["cloths"][0]["materials"] = [{"data": inline, "bending_mult": 2}]
    s = load_scene(data, base_dir=tmp_path)
    assert s.cloths[0].material.bending_mult == 2.0


def test_arcsim_keys_warn(tmp_path):
    _, data = write_scene(tmp_path)
    data["cloths"][0]["remeshing"] = {"refine_angle": 0.3}
    data["cloths"][0]["materials"][0]["strain_limits"] = [0.95, 1.05]
    data["morphs"] = []
    with pytest.warns(UserWarning) as record:
        load_scene(data, base_dir=tmp_path)
    text = " ".join(str(w.message) for w in record)
    assert "remeshing" in text and "strain_limits" in text and "morphs" in text


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (lambda d: d["cloths"][0]["materials"][0].update(desnity=1),
         r"cloths\[0\]\.materials\[0\]: unknown key 'desnity'"),
        (lambda d: d.update(gravty=[0, 0, 1]), r"scene: unknown key 'gravty'"),
        (lambda d: d["cloths"][0]["transform"].update(rotation=[0, 0, 0, 1]),
         r"cloths\[0\]\.transform: unknown key 'rotation'"),
        (lambda d: d["handles"][0].update(node=[1]), r"handles\[0\]: unknown key 'node'"),
        (lambda d: d["wind"].update(speed=1), r"wind: unknown key 'speed'"),
        (lambda d: d["magic"].update(foo=1), r"magic: unknown key 'foo'"),
        (lambda d: d["obstacles"][0].update(mass=1), r"obstacles\[0\]: unknown key 'mass'"),
        (lambda d: d["motions"][0][1].update(tme=1), r"motions\[0\]\[1\]: unknown key 'tme'"),
    ],
)
def test_unknown_keys(tmp_path, edit, pattern):
    path, data = write_scene(tmp_path)
    edit(data)
    with pytest.raises(ValueError, match=pattern):
        load_scene(data, base_dir=tmp_path)


def test_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.json"):
        load_scene(tmp_path / "nothing.json")
    path, data = write_scene(tmp_path)
    data["cloths"][0]["mesh"] = "meshes/gone.obj"
    with pytest.raises(FileNotFoundError, match=r"cloths\[0\]\.mesh: mesh file 'meshes/gone.obj'"):
        load_scene(data, base_dir=tmp_path)
    _, data = write_scene(tmp_path)
    data["obstacles"][0]["mesh"] = "floor2.obj"
    with pytest.raises(FileNotFoundError, match=r"obstacles\[0\]\.mesh.*floor2.obj"):
        load_scene(data, base_dir=tmp_path)
    _, data = write_scene(tmp_path)
    data["cloths"][0]["materials"] = [{"data": "silk.json"}]
    with pytest.raises(FileNotFoundError, match=r"silk.json.*not a preset"):
        load_scene(data, base_dir=tmp_path)


@pytest.mark.parametrize(
    "handle, pattern",
    [
        ({"nodes": [0, 25]}, r"handles\[0\]\.nodes\[1\]: vertex index 25 out of range"),
        ({"nodes": [-1]}, r"handles\[0\]\.nodes\[0\]: vertex index -1 out of range"),
        ({"nodes": [0], "cloth": 1}, r"handles\[0\]\.cloth: expected a cloth index"),
        ({"nodes": [0], "motion": 3}, r"handles\[0\]\.motion: expected an index into motions"),
        ({"nodes": []}, r"handles\[0\]\.nodes must name at least one vertex"),
    ],
)
def test_bad_handles(tmp_path, handle, pattern):
    _, data = write_scene(tmp_path, handles=[handle])
    with pytest.raises(ValueError, match=pattern):
        load_scene(data, base_dir=tmp_path)


def test_cloth_mesh_needs_material_coords(tmp_path):
    _, data = write_scene(tmp_path)
    (tmp_path / "meshes" / "nouv.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    data["cloths"][0]["mesh"] = "meshes/nouv.obj"
    with pytest.raises(MeshError, match="missing material coordinates"):
        load_scene(data, base_dir=tmp_path)


def test_velocity_and_end_frame(tmp_path):
    _, data = write_scene(tmp_path)
    del data["end_time"]
    data["end_frame"] = 10
    data["cloths"][0]["velocity"] = [1, 0, 0]
    s = load_scene(data, base_dir=tmp_path)
    assert math.isclose(s.end_time, 0.4)
    assert s.cloths[0].velocity.shape == (25, 3) and s.cloths[0].velocity[3, 0] == 1.0
    data["cloths"][0]["velocity"] = [1, 0]
    with pytest.raises(ValueError, match=r"cloths\[0\]\.velocity"):
        load_scene(data, base_dir=tmp_path)


def test_magic_defaults_are_arcsims():
    m = Magic()
    assert (m.handle_stiffness, m.collision_stiffness, m.repulsion_thickness) == (1e3, 1e9, 1e-3)
    assert m.projection_thickness == pytest.approx(1e-4)  # 0.1 x repulsion_thickness
    assert Magic(repulsion_thickness=5e-3).projection_thickness == pytest.approx(5e-4)
    assert Magic(repulsion_thickness=5e-3, projection_thickness=2e-4).projection_thickness == 2e-4
    with pytest.raises(ValueError, match="repulsion_thickness must be positive"):
        Magic(repulsion_thickness=0.0)
    with pytest.raises(ValueError, match="collision_stiffness must be finite"):
        Magic(collision_stiffness=float("nan"))


def test_model_options():
    from diffcloth import ModelOptions
    from diffcloth.ops import ModelFlag

    implicit = int(ModelFlag.CONTACT_IMPLICIT)
    assert ModelOptions().flags == implicit == 64
    assert ModelOptions(contact="linearized").flags == 0
    p = ModelOptions.paper()
    assert (p.stretching_lookup, p.bending_angle, p.lagged_geometry, p.impacts,
            p.degenerate_pairs, p.wind, p.proximity_pairs, p.contact) == (
        "grid", "signed", True, "arcsim", "absolute", "explicit", "arcsim", "linearized")
    assert p.flags == 27 and ModelOptions(handle_velocity=False).flags == 4 | implicit
    assert ModelOptions(wind="explicit").flags == 16 | implicit
    assert ModelOptions().wind == "integrated"
    assert p.flags == (ModelFlag.STRETCHING_GRID | ModelFlag.BENDING_SIGNED
                       | ModelFlag.PROXIMITY_ABSOLUTE | ModelFlag.WIND_EXPLICIT)
    with pytest.raises(ValueError, match="contact must be one of"):
        ModelOptions(contact="exact")
    with pytest.raises(ValueError, match="proximity_pairs must be one of"):
        ModelOptions(proximity_pairs="closest")
    with pytest.raises(ValueError, match="wind must be one of"):
        ModelOptions(wind="implicit")
    with pytest.raises(ValueError, match="degenerate_pairs must be one of"):
        ModelOptions(degenerate_pairs="none")
    with pytest.raises(ValueError, match="stretching_lookup must be one of"):
        ModelOptions(stretching_lookup="cache")
    with pytest.raises(ValueError, match="impacts must be one of"):
        ModelOptions(impacts="ArcSim")
    with pytest.raises(TypeError, match="lagged_geometry must be a bool"):
        ModelOptions(lagged_geometry=1)
    with pytest.raises(TypeError, match="model must be a ModelOptions"):
        Scene(model="paper")
    with pytest.raises(ValueError, match="friction must be finite and >= 0"):
        Scene(friction=-0.1)


def test_arcsim_scene_switches(tmp_path):
    """ArcSim's module names: proximity on unless disabled, 'collision' as well as
    'collisions'; friction read; the mesh's nv lines are the cloth's initial velocity."""
    path, _ = write_scene(tmp_path, disable=["remeshing"], friction=0.4)
    s = load_scene(path)
    assert s.proximity and s.friction == 0.4
    path, _ = write_scene(tmp_path, disable=["proximity", "collision"])
    s = load_scene(path)
    assert not s.proximity
    from diffcloth import Simulator

    sim = Simulator(s.replace(obstacles=[]))
    assert not sim.collisions_enabled and not sim.proximity_enabled
    mesh = tmp_path / "meshes" / "square.obj"
    lines = mesh.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("v "))
    lines.insert(k + 1, "nv 0 0 -2")
    mesh.write_text("\n".join(lines) + "\n")
    s = load_scene(path)
    assert s.cloths[0].velocity[0].tolist() == [0, 0, -2]
    assert float(s.cloths[0].velocity[1:].abs().max()) == 0


def test_repository_configs_load_and_step():
    """Every scene in configs/ loads with its meshes and takes two steps."""
    from diffcloth import Simulator

    root = Path(__file__).resolve().parents[1] / "configs"
    confs = sorted(root.glob("*.json"))
    assert confs
    for conf in confs:
        sim = Simulator(load_scene(conf))
        X = sim.rollout(2)
        assert torch.isfinite(X).all(), conf.name
