"""Bad input where the simulator reads the scene and the step's inputs gets a clear error before
any work, through every door into the step (the rules of diffcloth.validation); valid edge cases
still work."""

import dataclasses

import numpy as np
import pytest
import torch
from validation_scenes import META, D, cloth, material, stretching_with, write_scene

import diffcloth as dc
from diffcloth.material import Material
from diffcloth.mesh import Mesh, grid
from diffcloth.scene import Cloth, Handle, Magic, Obstacle, Scene, Transform, Wind
from diffcloth.scene_config import load_scene
from diffcloth.simulator import Simulator
from diffcloth.state import Control, State

# --- checks where the simulator reads the scene and the step's inputs -------------------------


def small_scene(**kw) -> Scene:
    kw.setdefault("handles", [Handle(nodes=[0, 2])])
    return Scene(cloths=[cloth()], disable=["collisions"], **kw)


def test_simulator_checks_a_changed_scene():
    scene = small_scene()
    scene.disable = ["colisions"]
    with pytest.raises(ValueError, match=r"disable\[0\]: unknown name 'colisions'"):
        Simulator(scene)
    scene = small_scene(handles=[Handle(nodes=[0, -1])])  # the range: where the mesh is known
    with pytest.raises(ValueError, match=r"handles\[0\]\.nodes has index -1 out of range"):
        Simulator(scene)
    scene = small_scene()
    scene.handles[0].nodes = [0, 1.5]
    with pytest.raises(ValueError, match=r"handles\[0\]\.nodes\[1\] must be an integer"):
        Simulator(scene)


def test_step_controls_checked_before_the_solve():
    sim = Simulator(small_scene())
    state = sim.reset()
    meta = torch.zeros(sim.num_vertices, 3, dtype=D, device="meta")
    on_meta = "external_force must be a CPU tensor, got a tensor on meta"
    with pytest.raises(ValueError, match=on_meta):
        sim.step(state, meta)
    with pytest.raises(ValueError, match=on_meta):
        sim.rollout(1, controls=meta.unsqueeze(0))
    with pytest.raises(ValueError, match="obstacle_positions given, but the scene has no obstac"):
        sim.step(state, Control(obstacle_positions=torch.zeros(4, 3, dtype=D)))
    with pytest.raises(ValueError, match=r"handle_targets must have shape \(2, 3\), got "
                                         r"\(3, 3\)"):
        sim.step(state, Control(handle_targets=torch.zeros(3, 3, dtype=D)))
    floor = grid(1, 1, size=1.0, origin=(-0.5, -0.5, -1.0))
    sim = Simulator(small_scene(obstacles=[Obstacle(floor)]))
    with pytest.raises(ValueError, match=r"obstacle_positions must have shape \(4, 3\), got "
                                         r"\(3, 3\)"):
        sim.step(sim.reset(), Control(obstacle_positions=torch.zeros(3, 3, dtype=D)))
    scene = small_scene()
    scene.gravity = META
    with pytest.raises(ValueError, match="gravity must be a CPU tensor, got a tensor on meta"):
        Simulator(scene)
    sim = Simulator(small_scene())
    with pytest.raises(ValueError, match="params.gravity must be .* on meta"):
        sim.step(sim.reset(), params=sim.parameters().replace(gravity=META))


# --- valid edge cases --------------------------------------------------------------------------


def test_scale_from_api_equals_json(tmp_path):
    """The same transform, scale included, gives the same steps from the API and from JSON:
    the cloth scaled as a whole (rest shape included), so it starts at rest."""
    t = {"translate": [0.1, 0.0, 1.0], "rotate": [30, 0, 0, 1], "scale": 2}
    path = write_scene(tmp_path, cloth_entry={"transform": t}, handles=[],
                       gravity=[0, 0, 0], wind={"velocity": [0, 0, 0], "density": 0})
    from_json = load_scene(path)
    api = Scene(cloths=[Cloth(grid(2, 2, size=0.2), Material.preset("gray-interlock"),
                              Transform(translate=(0.1, 0.0, 1.0), rotate=(30, 0, 0, 1),
                                        scale=2))],
                gravity=[0.0, 0.0, 0.0], wind=Wind(density=0.0), disable=["collisions"],
                frame_steps=2)
    X_json = Simulator(from_json).rollout(3)
    X_api = Simulator(api).rollout(3)
    assert torch.allclose(X_api, X_json, rtol=0, atol=1e-12)
    # not pre-stretched: without forces a scaled cloth stays where it is
    assert torch.allclose(X_api[-1], X_api[0], rtol=0, atol=1e-10)
    assert float((X_api[0].max(0).values - X_api[0].min(0).values).max()) > 0.39
    # the cloth's mesh is kept as given; the scale reaches the rest shape in the simulator
    assert torch.equal(from_json.cloths[0].mesh.require_material_coords(),
                       grid(2, 2, size=0.2).require_material_coords())
    # with gravity the two agree as well
    X_json = Simulator(from_json.replace(gravity=torch.tensor([0, 0, -9.8], dtype=D))).rollout(3)
    X_api = Simulator(api.replace(gravity=torch.tensor([0, 0, -9.8], dtype=D))).rollout(3)
    assert torch.allclose(X_api, X_json, rtol=0, atol=1e-12)


def test_measured_fabrics_pass_the_material_checks():
    """Every preset builds a cloth (their strained rows may have c33 < 0, and c12 may be
    negative of any size, navy-sparkle-sweat's -3.1 sqrt(c11 c22) at row 0: the checks allow
    both, the model clamps them to 0)."""
    from diffcloth.material import list_presets

    for name in list_presets():
        cloth(material=Material.preset(name))
    s = stretching_with(3, 3, -50.0)
    s[2, 1] = -9.9 * (s[2, 0] * s[2, 2]).sqrt()  # strong negative coupling (clamped to 0)
    s[3, 1] = 0.999 * (s[3, 0] * s[3, 2]).sqrt()  # positive coupling up to sqrt(c11 c22)
    cloth(material=material(s))


def test_valid_edge_cases(tmp_path):
    scene = Scene(cloths=[cloth(velocity=[0.0, 0.0, 1.0])],
                  handles=[Handle(nodes=torch.tensor([0, 2])), Handle(nodes=np.array([4]))],
                  wind=Wind(velocity=[0.0, 0.0, 0.0], density=0.0, drag=0.0),
                  disable=["remeshing", "Collisions", "strainlimiting"],
                  magic=Magic(handle_stiffness=torch.tensor(10.0, dtype=D)))
    assert scene.handles[0].nodes == [0, 2] and scene.handles[1].nodes == [4]
    assert Transform(rotate=(0, 0, 0, 0)).rotation_matrix().equal(torch.eye(3, dtype=D))
    assert Transform(scale=torch.tensor(2.0)).scale == 2.0
    assert Scene(disable="proximity").disable == ["proximity"]
    g = torch.tensor([0.0, 0.0, -9.8], dtype=D, requires_grad=True)
    assert Scene(gravity=g).gravity is g  # float64 tensors kept, requires_grad included
    sim = Simulator(scene)
    assert not sim.collisions_enabled
    X = sim.rollout(2)
    assert torch.isfinite(X).all()
    path = write_scene(tmp_path, wind={"density": 0, "drag": 0},
                       disable=["remeshing", "collision"])
    assert float(load_scene(path).wind.density) == 0.0


# --- every door into the step: the rules of diffcloth.validation --------------------------------

def _small_scene(**kw) -> Scene:
    return Scene(cloths=[Cloth(grid(3, 3, size=0.3), material())],
                 handles=[Handle(nodes=[0, 3])], **kw)


def _t(v):
    return torch.tensor(v, dtype=D)


GI = Material.preset("gray-interlock")
COUPLED = GI.stretching.clone()
COUPLED[:, 1] = 5 * (COUPLED[:, 0] * COUPLED[:, 2]).sqrt()

# field of Parameters: (a bad value from the valid parameters, the scene door building that
# value (None: the scene has no such door), what the parameters' error says, the scene's)
RULE_CASES = {
    "density < 0": ("density", lambda p: -p.density,
                    lambda: Material(-0.1, GI.stretching, GI.bending),
                    r"params\.density\[0\] must be finite and > 0 kg/m\^2, got -",
                    r"density must be > 0 kg/m\^2, got -0\.1"),
    "density = 0": ("density", lambda p: 0 * p.density,
                    lambda: Material(0.0, GI.stretching, GI.bending),
                    r"params\.density\[0\] must be finite and > 0", r"density must be > 0"),
    "stretching = 0": ("stretching", lambda p: 0 * p.stretching,
                       lambda: cloth(material=material(0 * GI.stretching)),
                       r"params\.stretching\[0\] row 0: c11 must be > 0, got 0\.0",
                       r"material\.stretching row 0: c11 must be > 0, got 0\.0"),
    "stretching < 0": ("stretching", lambda p: -p.stretching,
                       lambda: cloth(material=material(-GI.stretching)),
                       r"params\.stretching\[0\] row 0: c11 must be > 0, got -",
                       r"material\.stretching row 0: c11 must be > 0, got -"),
    "stretching_mult = 0": ("stretching", lambda p: 0 * p.stretching,
                            lambda: Material(GI.density, GI.stretching, GI.bending,
                                             stretching_mult=0.0),
                            r"c11 must be > 0", r"stretching_mult must be finite and > 0"),
    "stretching indefinite": ("stretching", lambda p: COUPLED[None].clone(),
                              lambda: cloth(material=material(COUPLED)),
                              r"params\.stretching\[0\] row 0: c12 = .* exceeds sqrt\(c11 c22\)"
                              r" .* indefinite", r"material\.stretching row 0: c12 = .* exceeds"),
    "bending < 0": ("bending", lambda p: -100 * p.bending,
                    lambda: cloth(material=material(bending=-100 * GI.bending)),
                    r"params\.bending\[0\] row 0, column 0 must be >= 0, got -",
                    r"material\.bending row 0, column 0 must be >= 0, got -"),
    "damping < 0": ("damping", lambda p: p.damping - 1,
                    lambda: Material(GI.density, GI.stretching, GI.bending, damping=-1.0),
                    r"params\.damping\[0\] must be finite and >= 0, got -1",
                    r"damping must be finite and >= 0(\.0)?, got -1\.0"),
    "wind density < 0": ("wind_density", lambda p: _t(-1.2), lambda: Wind(density=-1.2),
                         r"params\.wind_density must be finite and >= 0, got -1\.2",
                         r"wind\.density must be finite and >= 0, got -1\.2"),
    "wind drag < 0": ("wind_drag", lambda p: _t(-0.5), lambda: Wind(drag=-0.5),
                      r"params\.wind_drag must be finite and >= 0, got -0\.5",
                      r"wind\.drag must be finite and >= 0, got -0\.5"),
    "handle stiffness < 0": ("handle_stiffness", lambda p: _t(-10.0),
                             lambda: Magic(handle_stiffness=-10.0),
                             r"params\.handle_stiffness must be finite and >= 0, got -10",
                             r"magic\.handle_stiffness must be finite and >= 0"),
    "friction < 0": ("friction", lambda p: _t(-0.1), lambda: Scene(friction=-0.1),
                     r"params\.friction must be finite and >= 0, got -0\.1",
                     r"friction must be finite and >= 0, got -0\.1"),
    "obstacle friction < 0": ("obstacle_friction", lambda p: _t(-0.1),
                              lambda: Scene(obstacle_friction=-0.1),
                              r"params\.obstacle_friction must be finite and >= 0, got -0\.1",
                              r"obstacle_friction must be finite and >= 0, got -0\.1"),
    "gravity NaN": ("gravity", lambda p: _t([0.0, float("nan"), -9.8]),
                    lambda: Scene(gravity=[0.0, float("nan"), -9.8]),
                    r"params\.gravity contains NaN or Inf", r"gravity must be finite"),
    "wind velocity Inf": ("wind_velocity", lambda p: _t([float("inf"), 0.0, 0.0]),
                          lambda: Wind(velocity=[float("inf"), 0.0, 0.0]),
                          r"params\.wind_velocity contains NaN or Inf",
                          r"wind\.velocity must be finite"),
}


@pytest.fixture(scope="module")
def small_sim():
    return Simulator(_small_scene())


@pytest.mark.parametrize("case", RULE_CASES)
def test_every_rule_through_every_door(case, small_sim):
    """One rule, every door: the scene's dataclasses, the parameters of step and rollout
    (float64 and float32), and the rollout module for the material's fields; each a ValueError
    naming the field, before any work."""
    field_name, bad, scene_door, params_msg, scene_msg = RULE_CASES[case]
    with pytest.raises(ValueError, match=scene_msg):
        scene_door()
    sim = small_sim
    params = sim.parameters().replace(**{field_name: bad(sim.parameters())})
    with pytest.raises(ValueError, match=params_msg):
        sim.step(sim.reset(), params=params)
    with pytest.raises(ValueError, match=params_msg):
        sim.rollout(2, params=params)
    p32 = params.replace(**{field_name: getattr(params, field_name).float()})
    with pytest.raises(ValueError, match=params_msg.replace(r"\.2", "").replace(r"\.1", "")):
        sim.rollout(1, params=p32)
    if field_name in ("density", "stretching", "bending") and case != "stretching_mult = 0":
        from diffcloth.nn import ClothRollout

        value = bad(sim.parameters())[0]
        if field_name == "density":  # the module takes the material's own density
            value = value / (GI.density_mult * GI.thicken)
        with pytest.raises(ValueError, match=rf"^{field_name}"):
            ClothRollout(_small_scene())(**{field_name: value}, num_steps=2)


@pytest.mark.parametrize("case", ["wind density < 0", "obstacle friction < 0"])
def test_rules_hold_for_the_scene_parameters_changed_in_place(case):
    """A scene tensor changed in place after the build (an optimizer's step) is checked at the
    step like explicit parameters (the fields that Simulator.parameters() shares with the
    scene; the materials' below)."""
    field_name, bad, _, params_msg, _ = RULE_CASES[case]
    sim = Simulator(_small_scene())
    p = sim.parameters()
    with torch.no_grad():
        getattr(p, field_name).copy_(bad(p).reshape(getattr(p, field_name).shape))
    with pytest.raises(ValueError, match=params_msg):
        sim.step(sim.reset())


def test_rules_hold_for_a_material_changed_in_place():
    """A cloth's material tensor changed in place after the build is checked at the step."""
    scene = _small_scene()
    sim = Simulator(scene)
    state = sim.reset()
    with torch.no_grad():
        scene.cloths[0].material.bending.mul_(-1.0)
    with pytest.raises(ValueError, match="bending"):
        sim.step(state)


@pytest.mark.parametrize("time", [float("nan"), float("inf"), -float("inf")])
def test_state_time_must_be_finite(time, small_sim):
    """A state at time NaN or -inf would switch every handle off (start <= t < end false)."""
    s = small_sim.reset()
    with pytest.raises(ValueError, match=r"state\.time must be finite, got"):
        small_sim.rollout(2, state=State(s.x, s.v, time=time))
    with pytest.raises(ValueError, match=r"state\.time must be finite"):
        dataclasses.replace(s, time=time)
    with pytest.raises(TypeError, match=r"state\.time must be a number \(seconds\), got '0'"):
        State(s.x, s.v, time="0")
    with pytest.raises(TypeError, match=r"state\.step must be an integer, got 1\.5"):
        State(s.x, s.v, step=1.5)
    with pytest.raises(ValueError, match=r"state\.step must be >= 0, got -1"):
        State(s.x, s.v, step=-1)
    # a valid state at another time still runs, its handles held
    X = small_sim.rollout(2, state=State(s.x, s.v, time=0.5))
    assert torch.allclose(X[-1, [0, 3]], X[0, [0, 3]], atol=1e-3)


def test_state_time_set_after_construction_is_checked(small_sim):
    s = small_sim.reset()
    s.time = float("nan")
    with pytest.raises(ValueError, match=r"state\.time must be finite"):
        small_sim.rollout(2, state=s)


MOTION_CASES = [
    ([(1.0, Transform(translate=(1.0, 0, 0))), (0.0, Transform())],
     r"motion\.keyframes\[1\]: the keyframes are not sorted by time: time 0\.0 after 1\.0"),
    ([(0.0, Transform()), (0.0, Transform(translate=(1.0, 0, 0)))],
     r"motion\.keyframes\[1\]: two keyframes at the same time \(the motion would jump\)"),
    ([(float("nan"), Transform())], r"motion\.keyframes\[0\] time must be finite, got nan"),
    ([(0.0, Transform()), (float("inf"), Transform())],
     r"motion\.keyframes\[1\] time must be finite, got inf"),
]


@pytest.mark.parametrize("keyframes, message", MOTION_CASES)
def test_motion_keyframes_sorted_finite_distinct(keyframes, message):
    from diffcloth.scene import Motion

    with pytest.raises(ValueError, match=message):
        Motion(keyframes)
    with pytest.raises(ValueError, match=message):
        Handle(nodes=[0], motion=Motion(keyframes))


def test_motion_keyframe_kinds():
    from diffcloth.scene import Motion

    with pytest.raises(TypeError, match=r"motion\.keyframes\[0\] transform must be a Transform"):
        Motion([(0.0, (1, 0, 0))])
    with pytest.raises(TypeError, match=r"motion\.keyframes\[0\] must be a \(time, Transform\)"):
        Motion([0.0])
    with pytest.raises(TypeError, match=r"motion\.keyframes\[0\] time must be a number"):
        Motion([("0", Transform())])
    m = Motion([(0, Transform()), (1.0, Transform(translate=(1.0, 0, 0)))])
    x = torch.zeros(1, 3, dtype=D)
    assert float(m.displace(x, 0.5)[0, 0]) == pytest.approx(0.5)


def test_control_and_rollout_inputs_must_be_finite(small_sim):
    from diffcloth.nn import ClothRollout

    n = small_sim.num_vertices
    bad = torch.zeros(n, 3, dtype=D)
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"external_force contains NaN or Inf"):
        small_sim.step(small_sim.reset(), Control(external_force=bad))
    with pytest.raises(ValueError, match=r"handle_targets contains NaN or Inf"):
        small_sim.step(small_sim.reset(), Control(handle_targets=bad[:2]))
    layer = ClothRollout(_small_scene())
    with pytest.raises(ValueError, match=r"^forces contains NaN or Inf"):
        layer(forces=bad, num_steps=2)
    with pytest.raises(ValueError, match=r"^x0 contains NaN or Inf"):
        layer(x0=bad, num_steps=2)


def test_thick_contact_warns_at_build_time():
    """A repulsion thickness beyond the cloth's cells throws resting cloth: warned when the
    scene is built, whatever the mesh."""
    plane = Obstacle(Mesh(*dc.obstacles.plane()))
    with pytest.warns(UserWarning, match=r"magic\.repulsion_thickness = 0\.5 m exceeds the size "
                      r"of cloth 0 \(0\.3 m\)"):
        _small_scene(obstacles=[plane], magic=Magic(repulsion_thickness=0.5))
    with pytest.warns(UserWarning, match=r"magic\.repulsion_thickness = 0\.12 m exceeds the "
                      r"shortest edge of cloth 0 \(0\.1 m\), its cells"):
        _small_scene(obstacles=[plane], magic=Magic(repulsion_thickness=0.12))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _small_scene(obstacles=[plane])  # ArcSim's 1 mm
        _small_scene(magic=Magic(repulsion_thickness=0.5), disable=["collisions"])
