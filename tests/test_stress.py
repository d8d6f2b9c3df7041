"""The contact stress suite (experiments/stress.py) at full length: every scene free of
intersections at every step, finite, and no vertex faster than twice the speed its forces and
initial state allow (where the collision thickness leaves self-collision a solution; past
half the shortest edge, within four times that); the gradient through 500 steps of resting
contact bounded."""

import importlib.util
import math
from pathlib import Path

import pytest
import summary

ROOT = Path(__file__).resolve().parents[1]
SECTION = "stress scenes: steps, intersections, max speed / limit, fallbacks, bounded"


def _stress():
    spec = importlib.util.spec_from_file_location("stress", ROOT / "experiments" / "stress.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


stress = _stress()


@pytest.mark.slow
@pytest.mark.parametrize("name", list(stress.SCENES))
def test_stress_scene(name):
    r = stress.run(name)
    summary.record(SECTION, f"{name:<16} {r['steps']:>4} steps, {r['intersections']} "
                   f"intersections, v {r['max_speed']:.2f} / {r['speed_limit']:.2f} m/s, "
                   f"{r['fallbacks']} fallbacks, {r['bounded_zones']} bounded zones, "
                   f"{r['velocity_bounded']} bounded velocities, impacts/step "
                   f"{r['impacts_mean']:.0f} (max {r['impacts_max']})")
    assert r["start_intersections"] == 0
    assert r["finite"] and r["steps"] == stress.SCENES[name]().steps
    assert r["checked"] == r["steps"]
    assert r["intersections"] == 0
    if r["too_thick"]:
        # a thickness past half the shortest edge (the Simulator warns): self-collision has no
        # solution there and the response stretches the cloth; the speed is recorded
        assert name == "thickness 0.1"
        assert r["max_speed"] <= 4 * r["speed_limit"]
    else:
        assert r["max_speed"] <= r["speed_limit"]


@pytest.mark.slow
def test_gradient_through_resting_contact_is_bounded():
    """500 steps of a cloth resting on a box, the material damped (0.01 s): the gradient of the
    mean final height with respect to the density is finite and within 10x of the same
    gradient with collisions disabled (a free fall); without damping (the preset), within 100x
    (docs/contact.md)."""
    rows = stress.gradient_growth([500], dampings=(0.01, 0.0))
    damped, undamped = rows
    for r in rows:
        summary.record("gradient through resting contact (500 steps)",
                       f"damping {r['damping']:g} s: dh/drho {r['gradient']:.4g}, collisions "
                       f"off {r['gradient_collisions_off']:.4g}, ratio {r['ratio']:.3g}")
    assert math.isfinite(damped["gradient"])
    assert damped["ratio"] <= 10
    assert abs(damped["height"] - 0.0) < 0.05  # resting on the box top (z = 0)
    # the preset (no damping) and the default contact: bounded as well (within 100x of the
    # free fall's; ArcSim's linearized contact grew to 1e11-1e13 here)
    assert math.isfinite(undamped["height"]) and math.isfinite(undamped["gradient"])
    assert undamped["ratio"] <= 100
    assert abs(undamped["height"] - 0.0) < 0.05
