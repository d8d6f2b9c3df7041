"""Bad scene input gets a clear error before any simulation, the same from the Python API and
from a JSON scene; so do the experiments' bad command lines and bad mesh files (the checks
where the simulator reads the scene: tests/test_validation_simulator.py)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from validation_scenes import META, D, cloth, material, stretching_with, write_scene

import diffcloth as dc
from diffcloth.material import Material
from diffcloth.mesh import Mesh, grid
from diffcloth.mesh_io import save_obj
from diffcloth.scene import Cloth, Handle, Magic, Obstacle, Scene, Transform, Wind
from diffcloth.scene_config import load_scene
from diffcloth.simulator import Simulator
from diffcloth.state import Control

ROOT = Path(__file__).resolve().parents[1]


# --- the Python API ---------------------------------------------------------------------------

API_CASES = [
    # Scene.disable
    (lambda: Scene(disable=["colisions"]),
     r"disable\[0\]: unknown name 'colisions' \(known: collision, collisions, proximity, "),
    (lambda: Scene(disable=[1]), r"disable must be a list of strings"),
    # Transform
    (lambda: Transform(scale=0.0), r"transform\.scale must be finite and > 0, got 0\.0"),
    (lambda: Transform(scale=-2), r"transform\.scale must be finite and > 0, got -2\.0"),
    (lambda: Transform(scale=float("nan")), r"transform\.scale must be finite and > 0, got nan"),
    (lambda: Transform(scale=float("inf")), r"transform\.scale must be finite and > 0, got inf"),
    (lambda: Transform(scale=(1, 1, 1)), r"transform\.scale must be one number"),
    (lambda: Transform(rotate=(90, 0, 0, 0)),
     r"transform\.rotate rotates by 90\.0 degrees about a zero axis"),
    (lambda: Transform(rotate=(90, 0, 0)), r"transform\.rotate must have shape \(4,\)"),
    (lambda: Transform(translate=(0, float("inf"), 0)), r"transform\.translate must be finite"),
    # Handle
    (lambda: Handle(nodes=[0, 1.5]),
     r"handle\.nodes\[1\] must be an integer vertex index, got 1\.5"),
    (lambda: Handle(nodes=[0, 1.0]),
     r"handle\.nodes\[1\] must be an integer vertex index, got 1\.0"),
    (lambda: Handle(nodes=torch.tensor([0.0, 1.0])),
     r"handle\.nodes must hold integer vertex indices, got a float32 tensor"),
    (lambda: Handle(nodes=np.array([0.0, 1.0])),
     r"handle\.nodes must hold integer vertex indices, got a float64 array"),
    (lambda: Handle(nodes=[3, 0, 3]), r"handle\.nodes\[2\]: vertex 3 appears twice"),
    (lambda: Handle(nodes=[]), r"handle\.nodes must name at least one vertex"),
    (lambda: Handle(nodes=[True]), r"handle\.nodes\[0\] must be an integer vertex index"),
    (lambda: Handle(nodes=[0], cloth=-1), r"handle\.cloth must be a cloth index >= 0"),
    (lambda: Handle(nodes=[0], start_time=1.0, end_time=0.5), r"handle\.end_time 0\.5 is before"),
    # Wind, gravity
    (lambda: Wind(density=-1), r"wind\.density must be finite and >= 0, got -1\.0"),
    (lambda: Wind(density=float("inf")), r"wind\.density must be finite and >= 0, got inf"),
    (lambda: Wind(drag=-0.5), r"wind\.drag must be finite and >= 0, got -0\.5"),
    (lambda: Wind(drag=float("nan")), r"wind\.drag must be finite and >= 0, got nan"),
    (lambda: Wind(density=[1.0, 2.0]), r"wind\.density must have shape \(\), got \(2,\)"),
    (lambda: Wind(velocity=[1.0, float("nan"), 0.0]), r"wind\.velocity must be finite"),
    (lambda: Wind(velocity=[1.0, 0.0]), r"wind\.velocity must have shape \(3,\), got \(2,\)"),
    (lambda: Scene(gravity=[0.0, float("inf"), -9.8]), r"gravity must be finite"),
    (lambda: Scene(gravity=[0.0, -9.8]), r"gravity must have shape \(3,\)"),
    # Magic, times
    (lambda: Magic(handle_stiffness=-1.0), r"magic\.handle_stiffness must be finite and >= 0"),
    (lambda: Magic(handle_stiffness=torch.tensor(float("nan"), dtype=D)),
     r"magic\.handle_stiffness must be finite and >= 0, got tensor\(nan"),
    (lambda: Magic(collision_stiffness=float("inf")), r"magic\.collision_stiffness must be finite"),
    (lambda: Magic(repulsion_thickness=0.0), r"magic\.repulsion_thickness must be positive"),
    (lambda: Scene(frame_time=float("nan")), r"frame_time must be finite and positive, got nan"),
    (lambda: Scene(end_time=-1.0), r"end_time must be None or finite and >= 0, got -1\.0"),
    # integer tensors where floats are needed (float32 is converted)
    (lambda: Scene(gravity=torch.tensor([0, 0, -10])),
     r"gravity must hold floating-point numbers, got a int64 tensor"),
    (lambda: Wind(velocity=np.array([0, 5, 0])),
     r"wind\.velocity must hold floating-point numbers, got a int64 array"),
    (lambda: Wind(density=torch.tensor(True)),
     r"wind\.density must hold floating-point numbers, got a bool tensor"),
    # tensors off the CPU
    (lambda: Scene(gravity=META), r"gravity must be a CPU tensor, got a tensor on meta"),
    (lambda: Wind(velocity=META), r"wind\.velocity must be a CPU tensor, got a tensor on meta"),
    (lambda: Wind(density=torch.tensor(1.0, dtype=D, device="meta")),
     r"wind\.density must be a CPU tensor, got a tensor on meta"),
    (lambda: Magic(handle_stiffness=torch.tensor(1.0, dtype=D, device="meta")),
     r"magic\.handle_stiffness must be a CPU tensor, got a tensor on meta"),
    (lambda: Handle(nodes=torch.tensor([0, 1], device="meta")),
     r"handle\.nodes must be a CPU tensor, got a tensor on meta"),
    (lambda: cloth(velocity=META), r"cloth\.velocity must be a CPU tensor, got a tensor on meta"),
    (lambda: Control(external_force=torch.zeros(9, 3, dtype=D, device="meta")),
     r"external_force must be a CPU tensor, got a tensor on meta"),
    (lambda: Control(handle_targets=torch.zeros(1, 3, dtype=D, device="meta")),
     r"handle_targets must be a CPU tensor, got a tensor on meta"),
    (lambda: Control(obstacle_positions=torch.zeros(4, 3, dtype=D, device="meta")),
     r"obstacle_positions must be a CPU tensor, got a tensor on meta"),
    # cloth velocity, materials
    (lambda: cloth(velocity=torch.zeros(2, 3)),
     r"cloth\.velocity must have shape \(3,\) or \(9, 3\)"),
    (lambda: cloth(velocity=[0.0, float("nan"), 0.0]), r"cloth\.velocity contains NaN or Inf"),
    (lambda: cloth(material=material(stretching_with(0, 0, -1.0))),
     r"material\.stretching row 0: c11 must be > 0, got -1\.0"),
    (lambda: cloth(material=material(stretching_with(3, 2, 0.0))),
     r"material\.stretching row 3: c22 must be > 0, got 0\.0"),
    (lambda: cloth(material=material(stretching_with(0, 3, -2.0))),
     r"material\.stretching row 0: c33 must be > 0, got -2\.0"),
    (lambda: cloth(material=material(-Material.preset("gray-interlock").stretching)),
     r"material\.stretching row 0: c11 must be > 0, got -16\.59"),
    (lambda: cloth(material=material(bending=-Material.preset("gray-interlock").bending)),
     r"material\.bending row 0, column 0 must be >= 0, got -"),
    (lambda: cloth(material=material(stretching_with(2, 1, 50 * (
        Material.preset("gray-interlock").stretching[2, 0]
        * Material.preset("gray-interlock").stretching[2, 2]).sqrt()))),
     r"material\.stretching row 2: c12 = .* exceeds sqrt\(c11 c22\) = .* the stretching "
     r"stiffness is indefinite"),
    # meshes and transforms that float64 cannot resolve
    (lambda: Cloth(Mesh(torch.zeros(0, 3, dtype=D), torch.zeros(0, 3, dtype=torch.long),
                        uv=torch.zeros(0, 2, dtype=D)), material()),
     r"cloth\.mesh is empty: a cloth needs at least one face"),
    (lambda: Mesh(grid(2, 2).vertices * 1e200, grid(2, 2).faces, uv=grid(2, 2).uv),
     r"the mesh has vertex coordinates up to 1e\+200 m, expected within 1e\+09 m"),
    (lambda: Mesh(grid(2, 2).vertices * 1e-9, grid(2, 2).faces, uv=grid(2, 2).uv * 1e-9),
     r"is 1\.41e-09 m across, expected at least 1e-06 m"),
    (lambda: Mesh(grid(2, 2).vertices + 1e8, grid(2, 2).faces, uv=grid(2, 2).uv),
     r"the mesh lies 1e\+08 m from the origin, where float64 cannot resolve its shortest edge"),
    (lambda: Mesh(torch.tensor([[0, 0, 0], [1, 0, 0], [0.5, 1e-12, 0]], dtype=D),
                  torch.tensor([[0, 1, 2]]), uv=torch.tensor([[0, 0], [1, 0], [0.5, 1e-12]])),
     r"sliver face 0 in material space: its area is 5e-13 of its longest edge squared"),
    (lambda: cloth(transform=Transform(scale=1e200)),
     r"the cloth placed by its transform \(scale 1e\+200, .* has vertex coordinates up to "
     r"2e\+199 m"),
    (lambda: cloth(transform=Transform(scale=1e-200)),
     r"the cloth placed by its transform \(scale 1e-200, .*\) is 0 m across"),
    (lambda: cloth(transform=Transform(translate=(1e300, 0, 0))),
     r"translate \[1e\+300, 0\.0, 0\.0\]\) has vertex coordinates up to 1e\+300 m"),
    (lambda: Obstacle(Mesh(*dc.obstacles.box()), transform=Transform(scale=1e12)),
     r"the obstacle placed by its transform \(scale 1e\+12, .* up to 5e\+11 m"),
    # the obstacle generators
    (lambda: dc.obstacles.plane(size=float("inf")), r"size must be finite and > 0, got inf"),
    (lambda: dc.obstacles.plane(size="2"), r"size must be a number \(metres\), got '2'"),
    (lambda: dc.obstacles.plane(resolution=2.5), r"resolution must be an integer, got 2\.5"),
    (lambda: dc.obstacles.plane(resolution=0), r"resolution must be at least 1, got 0"),
    (lambda: dc.obstacles.uv_sphere(rings=3.5), r"rings must be an integer, got 3\.5"),
    (lambda: dc.obstacles.uv_sphere(segments=2), r"segments must be at least 3, got 2"),
    (lambda: dc.obstacles.uv_sphere(radius=-1), r"radius must be finite and > 0, got -1"),
    (lambda: dc.obstacles.box(size=(1, 2)),
     r"size must be one length or three \(x, y, z\), got shape \(2,\)"),
    (lambda: dc.obstacles.open_box(size=(1, 2, float("nan"))),
     r"size\[z\] must be finite and > 0, got nan"),
    (lambda: dc.obstacles.box(center=(0, 0, float("inf"))), r"center must be finite"),
    (lambda: dc.obstacles.inverted_pyramid(depth=0), r"depth must be finite and > 0, got 0"),
]


@pytest.mark.parametrize("make, message", API_CASES)
def test_api_rejects(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_float32_scene_values_are_converted():
    scene = Scene(gravity=torch.tensor([0.0, 0.0, -9.8], dtype=torch.float32),
                  wind=Wind(velocity=torch.tensor([0.0, 5.0, 0.0], dtype=torch.float32)))
    assert scene.gravity.dtype == D and scene.wind.velocity.dtype == D
    assert float(scene.gravity[2]) == pytest.approx(-9.8, rel=1e-7)


def test_obstacle_generators_take_their_documented_forms():
    assert dc.obstacles.box(size=0.5)[0].abs().max() == 0.25  # one length: a cube
    assert dc.obstacles.box(size=torch.tensor([1.0, 2.0, 3.0]))[0][:, 2].max() == 1.5
    assert dc.obstacles.plane(resolution=np.int64(3))[1].shape == (18, 3)
    assert dc.obstacles.uv_sphere(rings=torch.tensor(4), segments=5)[0].shape == (17, 3)


def test_indefinite_stiffness_is_refused_before_the_step_on_any_mesh():
    """A stretching table whose c12 outweighs c11 c22 (c12 = 3.1 sqrt(c11 c22) at every row)
    makes the stiffness indefinite: refused before the first step, on the 16x16 scene (where
    the step matrix breaks) as on an 8x8 cloth (where its mass hides the indefinite stiffness
    and the cloth blows up); the op's diagnosis stays as the last guard, reached through the
    op directly."""
    from diffcloth.builtin_scenes import wind_config_path

    scene = load_scene(wind_config_path())
    s = Material.preset("gray-interlock").stretching.clone()
    s[:, 1] = 3.1 * (s[:, 0] * s[:, 2]).sqrt()
    for mesh in (scene.cloths[0].mesh, grid(8, 8, size=0.7)):
        with pytest.raises(ValueError, match=r"material\.stretching row 0: c12 = .* exceeds "
                           r"sqrt\(c11 c22\) .* indefinite \(k1\^2 > k0 k2\)"):
            Cloth(mesh, material(s))
    # through the parameters of a valid scene
    sim = Simulator(scene)
    with pytest.raises(ValueError, match=r"params\.stretching\[0\] row 0: c12 = .* indefinite"):
        sim.step(sim.reset(), params=sim.parameters().replace(stretching=s[None]))
    # the op's own check, the last guard
    args, _ = sim.step_inputs.build(sim.reset(), Control(), sim.parameters().replace(
        stretching=s[None]), None)
    with pytest.raises(RuntimeError) as err:
        dc.ops.implicit_step(**args)
    msg = str(err.value)
    assert "the step matrix is not positive definite (the factorization stopped at vertex" in msg
    assert "the stretching stiffness is indefinite (k1^2 > k0 k2) at 512 of 512 faces" in msg


@pytest.mark.filterwarnings("ignore:step [0-9]+. the simulation is diverging:RuntimeWarning")
def test_a_diverged_state_is_named_when_the_step_fails():
    """ArcSim's explicit wind at 100 m/s overshoots until the step matrix breaks; the error says
    that the cloth diverged, how far, and names the explicit wind force and its alternative."""
    from diffcloth.builtin_scenes import wind_config_path

    scene = load_scene(wind_config_path())
    scene = scene.replace(wind=Wind(velocity=[0.0, 100.0, 0.0]),
                          model=dc.ModelOptions(wind="explicit"))
    sim = Simulator(scene)
    state = sim.reset()
    with pytest.raises(RuntimeError) as err:
        for _ in range(20):
            state = sim.step(state)
    msg = str(err.value)
    assert "the step matrix is not positive definite" in msg
    assert "x its rest size" in msg and "so earlier steps diverged" in msg
    assert "the wind (100 m/s, with the explicit wind force" in msg
    assert 'ModelOptions(wind="integrated") does not' in msg


def test_control_must_hold_tensors():
    with pytest.raises(TypeError, match="external_force must be a torch.Tensor or None"):
        Control(external_force=[[0.0, 0.0, 0.0]])


# --- the JSON reader: the same checks and messages, prefixed by the entry ----------------------


def bad_material():
    m = Material.preset("gray-interlock").to_dict()
    del m["name"]
    m["stretching"][4][0] = -3.0
    return m


JSON_CASES = [
    ({"disable": ["colisions"]},
     r"disable\[0\]: unknown name 'colisions' \(known: collision, collisions, proximity, "),
    ({"cloth_entry": {"transform": {"scale": -1}}},
     r"cloths\[0\]\.transform\.scale must be finite and > 0, got -1\.0"),
    ({"cloth_entry": {"transform": {"scale": [1, 1, 1]}}},
     r"cloths\[0\]\.transform\.scale must be one number"),
    ({"cloth_entry": {"transform": {"rotate": [30, 0, 0, 0]}}},
     r"cloths\[0\]\.transform\.rotate rotates by 30\.0 degrees about a zero axis"),
    ({"handles": [{"nodes": [0, 1.5]}]},
     r"handles\[0\]\.nodes\[1\] must be an integer vertex index, got 1\.5"),
    ({"handles": [{"nodes": [2, 2]}]}, r"handles\[0\]\.nodes\[1\]: vertex 2 appears twice"),
    ({"handles": [{"nodes": []}]}, r"handles\[0\]\.nodes must name at least one vertex"),
    ({"handles": [{"nodes": [99]}]}, r"handles\[0\]\.nodes\[0\]: vertex index 99 out of range"),
    ({"wind": {"density": -1}}, r"wind\.density must be finite and >= 0, got -1\.0"),
    ({"wind": {"drag": -1}}, r"wind\.drag must be finite and >= 0, got -1\.0"),
    ({"wind": {"velocity": [1e400, 0, 0]}}, r"wind\.velocity must be finite"),
    ({"gravity": [0, 0, 1e400]}, r"gravity must be finite"),
    ({"magic": {"handle_stiffness": -1}}, r"magic\.handle_stiffness must be finite and >= 0"),
    ({"friction": -1}, r"friction must be finite and >= 0"),
    ({"cloth_entry": {"materials": [{"data": bad_material()}]}},
     r"cloths\[0\]: material\.stretching row 4: c11 must be > 0, got -3\.0"),
    # a cloth's initial velocity: numbers, one vector or one per vertex
    ({"cloth_entry": {"velocity": "fast"}},
     r"cloths\[0\]\.velocity: expected a list of 3 numbers or 9 such lists .*got 'fast'"),
    ({"cloth_entry": {"velocity": [[1.0, 2.0], [3.0]]}},
     r"cloths\[0\]\.velocity: expected a list of 3 numbers"),
    ({"cloth_entry": {"velocity": [None, 0.0, 0.0]}},
     r"cloths\[0\]\.velocity: expected a list of 3 numbers"),
    ({"cloth_entry": {"velocity": [True, 0.0, 0.0]}},
     r"cloths\[0\]\.velocity: expected a list of 3 numbers"),
    ({"cloth_entry": {"velocity": [[0.0, 0.0, 1.0]] * 2}},
     r"cloths\[0\]\.velocity: expected one \[vx, vy, vz\] or 9 of them .*got 2"),
    ({"cloth_entry": {"velocity": [0.0, float("nan"), 0.0]}},
     r"cloths\[0\]\.velocity: expected finite numbers"),
    # the friction keys named as in the file
    ({"obs_friction": -1}, r"scene\.obs_friction must be finite and >= 0, got -1\.0"),
    ({"obs_friction": float("inf")}, r"scene\.obs_friction must be finite and >= 0"),
    # the same transform checks as the API's
    ({"cloth_entry": {"transform": {"scale": 1e200}}},
     r"the cloth placed by its transform \(scale 1e\+200, .* has vertex coordinates up to"),
    ({"cloth_entry": {"transform": {"translate": [0, 0, 1e300]}}},
     r"has vertex coordinates up to 1e\+300 m, expected within 1e\+09 m"),
]


@pytest.mark.parametrize("changes, message", JSON_CASES)
def test_json_rejects(tmp_path, changes, message):
    path = write_scene(tmp_path, **changes)
    with pytest.raises(ValueError, match=message):
        load_scene(path)


def test_json_cloth_mesh_without_material_coordinates(tmp_path):
    path = write_scene(tmp_path)
    grid_mesh = grid(2, 2, size=0.2)
    save_obj(tmp_path / "meshes" / "square.obj", Mesh(grid_mesh.vertices, grid_mesh.faces))
    with pytest.raises(ValueError, match=r"cloths\[0\]\.mesh 'meshes/square\.obj': missing "
                                         r"material coordinates"):
        load_scene(path)


def test_json_errors_name_the_scene_entry(tmp_path):
    """A bad multiplier is the scene's fault, not the preset file's; a directory is not "not
    found"; JSON nested too deeply is a ValueError, not a RecursionError."""
    path = write_scene(tmp_path, cloth_entry={"materials": [{"data": "gray-interlock",
                                                             "density_mult": -1}]})
    with pytest.raises(ValueError, match=r"^cloths\[0\]\.materials\[0\]\.density_mult must be "
                                         r"finite and > 0\.0, got -1\.0$"):
        load_scene(path)
    path = write_scene(tmp_path, cloth_entry={"mesh": "meshes"})
    with pytest.raises(IsADirectoryError, match=r"cloths\[0\]\.mesh: mesh file 'meshes' is a "
                                                r"directory"):
        load_scene(path)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(ValueError, match="is nested too deeply to read"):
        load_scene(deep)


def test_json_values_as_in_the_api(tmp_path):
    """One velocity for every vertex or one per vertex; projection_thickness null is the
    default, as None from the API."""
    n = grid(2, 2).num_vertices
    for velocity in ([0.0, 0.0, 1.0], [[0.0, 0.0, 1.0]] * n):
        scene = load_scene(write_scene(tmp_path, cloth_entry={"velocity": velocity}))
        assert torch.equal(scene.cloths[0].velocity,
                           torch.tensor([[0.0, 0.0, 1.0]] * n, dtype=D))
    scene = load_scene(write_scene(tmp_path, magic={"repulsion_thickness": 0.01,
                                                   "projection_thickness": None}))
    assert scene.magic.projection_thickness == Magic(repulsion_thickness=0.01).projection_thickness


# --- the experiments' command lines ------------------------------------------------------------


def experiment(name, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location(f"_{name}_under_test",
                                                  ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("argv", [["--iterations", "-5"], ["--frames", "0"],
                                  ["--score-frames", "x"], ["--threads", "0"], ["--jobs", "-1"],
                                  ["--fd-iterations", "0"]])
def test_estimation_counts_are_positive(monkeypatch, capsys, argv):
    mod = experiment("material_estimation", monkeypatch)
    with pytest.raises(SystemExit) as e:
        mod.parse_args(argv)
    assert e.value.code == 2
    assert f"{argv[0]}: expected a positive integer" in capsys.readouterr().err


def test_estimation_fabric_and_merge(monkeypatch, capsys, tmp_path):
    mod = experiment("material_estimation", monkeypatch)
    with pytest.raises(SystemExit) as e:
        mod.parse_args(["--fabrics", "gray-interlok"])
    assert e.value.code == 2 and "invalid choice: 'gray-interlok'" in capsys.readouterr().err
    assert mod.parse_args(["--fabrics", "camel-ponte-roma"]).fabrics == ["camel-ponte-roma"]
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    for path, message in ((bad, "is not valid JSON"), (tmp_path / "missing.json", "cannot read"),
                          (None, "is not a material_estimation.json file")):
        if path is None:
            bad.write_text("[1, 2]")
            path = bad
        with pytest.raises(SystemExit) as e:
            mod.main(["--merge", str(path), "--out", str(tmp_path / "out")])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert str(path) in err and message in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
        assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name, argv", [("fidelity", ["--frames", "-1"]),
                                        ("fidelity", ["--threads", "0"]),
                                        ("ablation_pyramid", ["--steps", "0"]),
                                        ("ablation_pyramid", ["--sizes", "-16"]),
                                        ("ablation_pyramid", ["--threads", "1.5"])])
def test_experiment_counts_are_positive(monkeypatch, capsys, name, argv):
    mod = experiment(name, monkeypatch)
    parse = mod.parse_args if hasattr(mod, "parse_args") else mod.main
    with pytest.raises(SystemExit) as e:
        parse(argv)
    assert e.value.code == 2
    assert "expected a positive integer" in capsys.readouterr().err


@pytest.mark.parametrize("build, match", [
    (lambda: dc.Obstacle(dc.obstacles.box()), r"obstacle\.mesh must be a Mesh.*Mesh\(\*\.\.\.\)"),
    (lambda: dc.Obstacle(dc.Mesh(*dc.obstacles.box()), transform="x"),
     r"obstacle\.transform must be a Transform"),
    (lambda: dc.Scene(cloths=[dc.grid(2, 2)]), r"scene\.cloths\[0\] must be a Cloth"),
    (lambda: dc.Scene(handles=[[0]]), r"scene\.handles\[0\] must be a Handle"),
    (lambda: dc.Scene(obstacles=dc.Mesh(*dc.obstacles.box())), r"scene\.obstacles must be a list"),
    (lambda: dc.Scene(frame_time="0.04"), r"frame_time must be a number"),
    (lambda: dc.Scene(frame_time=None), r"frame_time must be a number"),
    (lambda: dc.Scene(end_time="2"), r"end_time must be a number"),
    (lambda: dc.Scene(frame_steps="2"), r"frame_steps must be an integer"),
    (lambda: dc.Scene(frame_steps=True), r"frame_steps must be an integer"),
    (lambda: dc.Magic(handle_stiffness="1000"), r"magic\.handle_stiffness must be a number"),
    (lambda: dc.Cloth(dc.grid(2, 2), dc.Material.preset("gray-interlock"), velocity="fast"),
     r"cloth\.velocity must be numbers"),
])
def test_scene_parts_are_type_checked(build, match):
    with pytest.raises((TypeError, ValueError), match=match):
        build()


def test_non_finite_controls_are_rejected_before_the_solve():
    sim = dc.Simulator(dc.Scene(cloths=[dc.Cloth(dc.grid(2, 2), dc.Material.preset(
        "gray-interlock"))], handles=[dc.Handle([0])]))
    s = sim.reset()
    with pytest.raises(ValueError, match="external_force"):
        sim.step(s, torch.full((9, 3), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="handle_targets"):
        sim.step(s, dc.Control(handle_targets=torch.full((1, 3), float("inf"),
                                                         dtype=torch.float64)))


# --- files ---------------------------------------------------------------------------------------

def test_load_obj_refuses_what_is_not_a_mesh(tmp_path, monkeypatch):
    from diffcloth.mesh_checks import MeshError
    from diffcloth.mesh_io import load_obj

    rng = np.random.default_rng(0)
    (tmp_path / "random.obj").write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(MeshError, match=r"random\.obj: not a text file \(binary data\)"):
        load_obj(tmp_path / "random.obj")
    (tmp_path / "notes.obj").write_text("# a comment\nhello world\n")
    with pytest.raises(MeshError, match=r"notes\.obj: no vertex \('v'\) line: not an OBJ mesh"):
        load_obj(tmp_path / "notes.obj")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshError, match=r"points\.obj: no face \('f'\) line"):
        load_obj(tmp_path / "points.obj")
    (tmp_path / "dir.obj").mkdir()
    with pytest.raises(IsADirectoryError, match=r"dir\.obj' is a directory, expected a file"):
        load_obj(tmp_path / "dir.obj")
    # an unreadable file: the error names it, and the scene entry through the scene reader
    save_obj(tmp_path / "cloth.obj", grid(2, 2))

    def unreadable(self):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(Path, "read_bytes", unreadable)
    with pytest.raises(OSError, match=r"cannot read OBJ file '.*cloth\.obj': Input/output error"):
        load_obj(tmp_path / "cloth.obj")
    (tmp_path / "scene.json").write_text(json.dumps({
        "cloths": [{"mesh": "cloth.obj", "materials": [{"data": "gray-interlock"}]}]}))
    with pytest.raises(OSError, match=r"cloths\[0\]\.mesh: .*cannot read OBJ file '.*cloth\.obj'"):
        load_scene(tmp_path / "scene.json")


def test_save_obj_refuses_non_finite_values(tmp_path):
    from diffcloth.mesh_checks import MeshError
    from diffcloth.mesh_io import load_obj

    m = grid(2, 2)
    x = m.vertices.clone()
    x[3, 1] = float("nan")
    with pytest.raises(MeshError, match=r"vertices must be finite to be saved, got \[.*nan.*\] "
                       r"at vertex 3"):
        save_obj(tmp_path / "a.obj", m, x)
    v = torch.zeros_like(x)
    v[0, 0] = float("inf")
    with pytest.raises(MeshError, match=r"velocities must be finite to be saved"):
        save_obj(tmp_path / "a.obj", m, velocities=v)
    assert not (tmp_path / "a.obj").exists()
    save_obj(tmp_path / "a.obj", m)
    assert load_obj(tmp_path / "a.obj").num_vertices == m.num_vertices
