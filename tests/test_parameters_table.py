"""The step's parameters follow the step's table (csrc/core/step_inputs.h): the fields of
Parameters and Wind, their rules, their docs and the scene file's wind keys."""

import dataclasses
import json

import pytest

import diffcloth as dc
from diffcloth import ops
from diffcloth.builtin_scenes import wind_scene
from diffcloth.scene import Wind
from diffcloth.validation import PARAMETER_RULES


def sizes(name):
    return [s for s in ops.STEP_SHAPES[name].split(",") if s]


def test_parameters_are_the_tables_differentiable_rows_of_materials_and_scene():
    # per material (M) or of a fixed size: not per vertex, handle node or obstacle vertex
    expected = [n for n in ops.STEP_DIFFERENTIABLE
                if all(s.isdigit() or s == "M" for s in sizes(n))]
    assert [f.name for f in dataclasses.fields(dc.Parameters)] == expected
    assert {"density", "stretching", "wind_drag", "obstacle_friction"} <= set(expected)


def test_wind_fields_are_the_tables_wind_rows():
    rows = [n.removeprefix("wind_") for n in ops.STEP_DIFFERENTIABLE if n.startswith("wind_")]
    assert sorted(f.name for f in dataclasses.fields(Wind)) == sorted(rows)


def test_rules_are_the_tables_checks():
    names = {"Finite": "finite", "Positive": "positive", "NonNegative": "nonnegative"}
    for name in ops.STEP_DIFFERENTIABLE:
        table = names[ops.STEP_CHECKS[name]]
        rule = PARAMETER_RULES[name]
        assert rule == table or rule.endswith("table"), name
    assert PARAMETER_RULES["density"] == "positive"
    assert PARAMETER_RULES["wind_drag"] == "nonnegative"


def test_parameters_doc_lists_every_field_with_its_units():
    doc = dc.Parameters.__doc__
    for f in dataclasses.fields(dc.Parameters):
        assert f"``{f.name}`` {ops.STEP_DOCS[f.name]}" in doc
    assert "(M,) kg/m^2" in doc and doc.count("Build them") == 1


def test_from_scene_reads_every_wind_field():
    wind = Wind(velocity=[1.0, 2.0, 3.0], density=0.5, drag=0.25)
    scene = wind_scene(resolution=4).replace(wind=wind)
    params = dc.Parameters.from_scene(scene)
    for f in dataclasses.fields(Wind):
        assert getattr(params, f"wind_{f.name}") is getattr(wind, f.name)


@pytest.mark.parametrize("field,value,message", [
    ("density", -1.0, "wind.density must be finite and >= 0"),
    ("drag", float("nan"), "wind.drag must be finite"),
    ("velocity", [1.0, 2.0], "wind.velocity must have shape (3,)"),
])
def test_wind_fields_keep_their_rules(field, value, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Wind(**{field: value})


def test_scene_file_wind_keys_follow_the_fields(tmp_path):
    base = {"frame_time": 0.04, "frame_steps": 2, "cloths": [], "gravity": [0, 0, -9.8]}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({**base, "wind": {"velocity": [3, 0, 0], "drag": 0.5}}))
    scene = dc.load_scene(path)
    assert scene.wind.velocity.tolist() == [3.0, 0.0, 0.0] and float(scene.wind.drag) == 0.5
    assert float(scene.wind.density) == 1.0  # the default
    path.write_text(json.dumps({**base, "wind": {"density": -2}}))
    with pytest.raises(ValueError, match="wind.density must be finite and >= 0"):
        dc.load_scene(path)
    path.write_text(json.dumps({**base, "wind": {"lift": 1.0}}))
    with pytest.raises(ValueError, match="lift"):
        dc.load_scene(path)
    path.write_text(json.dumps({**base, "wind": {"velocity": 3}}))
    with pytest.raises(ValueError, match="wind.velocity"):
        dc.load_scene(path)
