"""The documentation against the code: every key the scene reader accepts is in
docs/scene_format.md, and the tutorials' example scripts run (at a reduced size)."""

import importlib.util
import re
from pathlib import Path

import pytest

from diffcloth import material, scene_config
from diffcloth.scene_checks import DISABLE_NAMES

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "scene_format.md"
# the reader's places (scene_config._KNOWN) and the doc's section for each
SECTIONS = {"scene": "Scene (top level)", "cloth": "cloths[i]",
            "material": "cloths[i].materials[j]", "handle": "handles[i]",
            "obstacle": "obstacles[i]", "keyframe": "motions[i]: keyframes",
            "transform": "transform", "wind": "wind", "magic": "magic"}


def doc_sections() -> dict:
    text = DOC.read_text(encoding="utf-8")
    parts = re.split(r"^## ", text, flags=re.M)[1:]
    return {p.split("\n", 1)[0].strip(): p for p in parts}


def documented(section: str) -> tuple[set, set]:
    """(keys in the section's table rows, keys named in its 'Ignored with a warning' text)."""
    rows = {k for line in section.splitlines() if line.startswith("| `")
            for k in re.findall(r"`([a-z_]+)`", line.split("|")[1])}
    ignored = set()
    for para in re.findall(r"Ignored with a warning[^:]*:(.*?)(?:\n\n|$)", section, flags=re.S):
        ignored |= set(re.findall(r"`([a-z_]+)`", para))
    return rows, ignored


def test_every_scene_key_is_documented_in_its_place():
    sections = doc_sections()
    assert set(SECTIONS) == set(scene_config._KNOWN)
    for kind, title in SECTIONS.items():
        assert title in sections, f"docs/scene_format.md has no section '## {title}'"
        rows, ignored = documented(sections[title])
        missing = scene_config._KNOWN[kind] - rows
        assert not missing, f"{title}: keys the reader accepts but the doc lacks: {missing}"
        extra = rows - scene_config._KNOWN[kind]
        assert not extra, f"{title}: documented keys the reader rejects: {extra}"
        assert ignored == scene_config._ARCSIM_IGNORED.get(kind, set()), title


def test_every_material_file_key_is_documented():
    rows, ignored = documented(doc_sections()["Material files"])
    accepted = set(material._FIELDS) | material.DESCRIPTIVE_KEYS
    assert rows == accepted
    assert ignored == set(material.ARCSIM_IGNORED_KEYS)


def test_every_disable_name_is_documented():
    section = doc_sections()["Scene (top level)"]
    for name in DISABLE_NAMES:
        assert f"`{name}`" in section, name


def example(name: str):
    spec = importlib.util.spec_from_file_location(f"_example_{name}",
                                                  ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_example_fit_obj_sequence(tmp_path):
    import torch

    import diffcloth as dc

    result = example("fit_obj_sequence").main(
        ["--out", str(tmp_path), "--frames", "4", "--iterations", "5", "--search-frames", "2"])
    assert len(list((tmp_path / "observed").glob("frame_*.obj"))) == 5
    fitted = dc.Material.from_json(tmp_path / "fit" / "material.json")
    assert torch.equal(fitted.density, result["material"].density)
    assert result["trajectory_err"] < 0.5 * result["start_trajectory_err"]
    assert result["errors"]["density_err"] < result["start_errors"]["density_err"]


def test_example_optimize_controls():
    import torch

    result = example("optimize_controls").main(["--resolution", "4", "--steps", "10",
                                                "--iterations", "6"])
    assert result["dtype"] == torch.float32 and result["shift"].dtype == torch.float32
    assert result["distance"] < 0.8 * result["start_distance"]
    assert result["losses"][-1] < result["losses"][0]


@pytest.mark.parametrize("compiled", [False, True])
def test_example_learn_material(compiled):
    import torch

    argv = ["--iterations", "3", "--frames", "3", "--resolution", "4"]
    result = example("learn_material").main(argv + (["--compile"] if compiled else []))
    assert result["dtype"] == result["grad_dtype"] == torch.float32
    assert result["losses"][-1] < result["losses"][0]
