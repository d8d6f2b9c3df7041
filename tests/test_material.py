"""Tests for diffcloth.material: presets, JSON reading, effective values, gradients, mean."""

import json
import warnings
from pathlib import Path

import pytest
import torch

from diffcloth.material import Material, list_presets

D = torch.float64
# Entries of Wang et al.'s measured tables (ArcSim's material files), to which the presets
# must be equal: density, stretching[0][0], stretching[3][2], bending[1][3].
MEASURED = {
    "11oz-black-denim": (0.324, 205.352005, 1059.59741, 6.8242569e-05),
    "camel-ponte-roma": (0.284, 31.146198, 175.126572, 3.4041019e-05),
    "gray-interlock": (0.187, 16.593832, 365.966217, 2.5095791e-05),
    "ivory-rib-knit": (0.276, 42.871021, 109.746452, 3.06483e-05),
    "navy-sparkle-sweat": (0.224, 12.486332, 91.25116, 2.4871773e-05),
    "pink-ribbon-brown": (0.228, 151.503906, 220.19812, 9.1630119e-05),
    "royal-target": (0.22, 2016.55456, 2135.0791, 0.000140606689),
    "tango-red-jet-set": (0.113, 43.067627, 364.583557, 1.9598495e-05),
    "white-dots-on-blk": (0.128, 2002.08618, 2132.72607, 3.0993469e-05),
    "white-swim-solid": (0.204, 47.971176, 79.881721, 4.7971302e-05),
}
NAMES = [
    "11oz-black-denim", "camel-ponte-roma", "gray-interlock", "ivory-rib-knit",
    "navy-sparkle-sweat", "pink-ribbon-brown", "royal-target", "tango-red-jet-set",
    "white-dots-on-blk", "white-swim-solid",
]


def simple(**kw):
    d = dict(density=0.2, stretching=[[float(i + j) for j in range(4)] for i in range(6)],
             bending=[[1e-5 * (i + j + 1) for j in range(5)] for i in range(3)])
    d.update(kw)
    return d


def test_list_presets():
    assert list_presets() == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_preset_matches_measured_tables(name):
    density, s00, s32, b13 = MEASURED[name]
    m = Material.preset(name)
    assert m.name == name
    assert m.density.dtype == D and m.density.shape == ()
    assert m.stretching.shape == (6, 4) and m.bending.shape == (3, 5)
    assert m.density.item() == density
    assert m.stretching[0, 0].item() == s00 and m.stretching[3, 2].item() == s32
    assert m.bending[1, 3].item() == b13
    assert m.thicken == 1.0 and m.damping == 0.0


def test_preset_files_cite_source():
    for name in NAMES:
        d = json.loads((Path(__file__).resolve().parents[1] / "diffcloth" / "presets"
                        / f"{name}.json").read_text())
        assert "Wang" in d["source"] and "2011" in d["source"]
        assert d["description"].startswith(name)


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown material preset 'silk'.*gray-interlock"):
        Material.preset("silk")


def test_preset_overrides():
    m = Material.preset("gray-interlock", thicken=2.0, damping=0.01)
    assert m.thicken == 2.0 and m.damping == 0.01


def test_effective_values():
    m = Material(**simple(thicken=2.0, density_mult=3.0, stretching_mult=0.5, bending_mult=4.0))
    assert torch.allclose(m.effective_density(), torch.tensor(0.2 * 3 * 2, dtype=D))
    assert torch.allclose(m.effective_stretching(), m.stretching * 1.0)
    assert torch.allclose(m.effective_bending(), m.bending * 8.0)


def test_requires_grad_survives():
    d = torch.tensor(0.3, dtype=D, requires_grad=True)
    s = torch.rand(6, 4, dtype=D, requires_grad=True)
    b = torch.rand(3, 5, dtype=D)
    m = Material(density=d, stretching=s, bending=b, thicken=2.0)
    assert m.density is d and m.stretching is s and m.bending is b
    m.bending.requires_grad_(True)
    total = m.effective_density() + m.effective_stretching().sum() + m.effective_bending().sum()
    total.backward()
    assert torch.allclose(d.grad, torch.tensor(2.0, dtype=D))
    assert torch.allclose(s.grad, torch.full((6, 4), 2.0, dtype=D))
    assert b.grad is not None
    p = Material.preset("royal-target")
    p.density.requires_grad_(True)
    assert p.effective_density().requires_grad


@pytest.mark.parametrize(
    "change, pattern",
    [
        (dict(density=-1.0), "density must be > 0"),
        (dict(density=[0.1, 0.2]), r"density must have shape \(\)"),
        (dict(stretching=[[1.0] * 4] * 5), r"stretching must have shape \(6, 4\), got \(5, 4\)"),
        (dict(bending=[[1.0] * 4] * 3), r"bending must have shape \(3, 5\), got \(3, 4\)"),
        (dict(bending=[[float("nan")] * 5] * 3), "bending must be finite"),
        (dict(thicken=0.0), "thicken must be finite and > 0"),
        (dict(damping=-0.1), "damping must be finite and >= 0"),
    ],
)
def test_validation(change, pattern):
    kw = simple()
    kw.update(change)
    with pytest.raises(ValueError, match=pattern):
        Material(**kw)


def test_from_json_file_and_dict(tmp_path):
    p = tmp_path / "my-cloth.json"
    p.write_text(json.dumps(simple()))
    m = Material.from_json(p)
    assert m.name == "my-cloth" and m.density.item() == 0.2
    m2 = Material.from_json(simple(), stretching_mult=2.0)
    assert m2.stretching_mult == 2.0 and m2.name is None


def test_from_json_ignores_arcsim_keys_with_warning():
    with pytest.warns(UserWarning, match="weakening, yield_curv"):
        Material.from_json(simple(yield_curv=10.0, weakening=0.5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Material.from_json(simple(source="x", description="y"))


def test_from_json_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown key 'desnity'"):
        Material.from_json({**simple(), "desnity": 1.0})
    kw = simple()
    del kw["bending"]
    with pytest.raises(ValueError, match="missing key 'bending'"):
        Material.from_json(kw)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        Material.from_json(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(simple(stretching=[[1.0, 2.0]])))
    with pytest.raises(ValueError, match=r"bad.json.*stretching must have shape \(6, 4\)"):
        Material.from_json(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Material.from_json(bad)
    with pytest.raises(ValueError, match="unknown material override 'colour'"):
        Material.from_json(simple(), colour=1)


def test_mean():
    mats = [Material.preset(n) for n in NAMES]
    m = Material.mean(mats)
    assert torch.allclose(m.density, torch.stack([x.density for x in mats]).mean())
    assert torch.allclose(m.stretching, torch.stack([x.stretching for x in mats]).mean(0))
    assert torch.allclose(m.bending, torch.stack([x.bending for x in mats]).mean(0))
    a = Material(**simple(thicken=1.0))
    b = Material(**simple(thicken=3.0))
    assert Material.mean([a, b]).thicken == 2.0
    with pytest.raises(ValueError, match="non-empty"):
        Material.mean([])


def test_to_dict_and_clone():
    m = Material.preset("white-swim-solid", thicken=2.0)
    d = m.to_dict()
    json.dumps(d)
    m2 = Material.from_json(d)
    assert torch.equal(m2.stretching, m.stretching) and m2.thicken == 2.0
    m.density.requires_grad_(True)
    c = m.clone(requires_grad=True)
    assert c.density is not m.density and c.density.is_leaf and c.stretching.requires_grad
    c0 = m.clone()
    assert not c0.density.requires_grad
    assert torch.equal(c0.bending, m.bending)
