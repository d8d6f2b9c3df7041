"""Leave out what a scene does not need, made visible: every step reports the time and the
elements of each stage (StepStatus.stage_seconds, stage_counts); a stage the scene does not
need does not run."""

import torch

import diffcloth as dc
from diffcloth.mesh import grid
from diffcloth.ops import STEP_ENERGIES

D = torch.float64


def status_of(scene, steps=2):
    sim = dc.Simulator(scene)
    state = sim.reset()
    for _ in range(steps):
        state = sim.step(state)
    return state.status


def assert_not_run(status, *stages):
    for stage in stages:
        assert status.stage_seconds[stage] == 0.0, stage
        assert status.stage_counts.get(stage, 0) == 0, stage


def assert_run(status, *stages):
    for stage in stages:
        assert status.stage_seconds[stage] > 0.0, stage


def test_every_stage_is_reported():
    cloth = dc.Cloth(grid(4, 4), dc.Material.preset("camel-ponte-roma"))
    status = status_of(dc.Scene(cloths=[cloth]))
    expected = set(STEP_ENERGIES) | {"factorization", "solve", "contact", "proximity pairs",
                                     "collision detection", "collision response"}
    assert set(status.stage_seconds) == expected
    assert status.stage_counts["stretching"] == 32 and status.stage_counts["inertia"] == 25


def test_a_bare_cloth_runs_no_optional_stage():
    """No wind, a bending-free material, no handles, no obstacles, no self-collision."""
    m = dc.Material.preset("gray-interlock")
    flat = dc.Material(density=m.density, stretching=m.stretching,
                       bending=torch.zeros_like(m.bending))
    scene = dc.Scene(cloths=[dc.Cloth(grid(6, 6), flat)], wind=dc.Wind(density=0.0),
                     disable=["collisions"])
    status = status_of(scene)
    assert_not_run(status, "wind", "bending", "handles", "proximity_repulsion",
                   "proximity_friction", "contact", "proximity pairs", "collision detection",
                   "collision response")
    assert status.stage_counts["impacts"] == 0
    assert_run(status, "stretching", "factorization", "solve")


def test_each_optional_stage_runs_when_needed():
    cloth = dc.Cloth(grid(6, 6, size=0.5), dc.Material.preset("gray-interlock"))
    scene = dc.Scene(cloths=[cloth], handles=[dc.Handle([0])],
                     wind=dc.Wind(velocity=[0.0, 0.0, 2.0]),
                     obstacles=[dc.Obstacle(dc.Mesh(*dc.obstacles.plane(size=2.0,
                                                                         center=(0.25, 0.25,
                                                                                 -0.004))))])
    status = status_of(scene, steps=3)
    assert_run(status, "wind", "bending", "handles", "collision detection")
    assert status.stage_counts["wind"] == status.stage_counts["stretching"] == 72
    assert status.stage_counts["handles"] == 1


def test_no_friction_runs_no_friction_stage():
    """Cloth resting on a plane with both friction coefficients 0: the contact's repulsion
    runs, its friction does not (no pair with friction); under the linearized contact, the
    repulsion energy runs and the friction energy does not."""
    cloth = dc.Cloth(grid(4, 4, size=0.5), dc.Material.preset("gray-interlock"))
    plane = dc.Obstacle(dc.Mesh(*dc.obstacles.plane(size=2.0, center=(0.25, 0.25, -0.003))))
    scene = dc.Scene(cloths=[cloth], obstacles=[plane], friction=0.0, obstacle_friction=0.0)
    status = status_of(scene, steps=3)
    assert status.stage_counts["contact"] > 0 and status.stage_seconds["contact"] > 0
    assert status.stage_counts["contact friction"] == 0
    assert_not_run(status, "proximity_repulsion", "proximity_friction")
    with_friction = status_of(scene.replace(obstacle_friction=0.3), steps=8)
    assert with_friction.stage_counts["contact friction"] > 0
    linearized = status_of(scene.replace(model=dc.ModelOptions(contact="linearized")), steps=3)
    assert linearized.stage_counts["proximity_repulsion"] > 0
    assert_not_run(linearized, "proximity_friction", "contact")
