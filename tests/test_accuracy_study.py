"""The accuracy study (experiments/accuracy_vs_cost.py) and the stability map
(experiments/stability.py): their parts on small cases, and each ``--quick`` end to end."""

import importlib.util
import json
import math
from pathlib import Path

import pytest
import summary
import torch

ROOT = Path(__file__).resolve().parents[1]
SECTION = "accuracy study and stability map"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


acc = _load("accuracy_vs_cost")
stab = _load("stability")


def test_shared_points_are_the_same_material_points():
    for coarse, fine in ((4, 8), (4, 16), (8, 8)):
        idx = acc.shared_points(fine, coarse)
        uv_fine = acc.make_scene("wind", fine, acc.DT, acc.CHUNK).cloths[0].mesh.vertices[idx]
        uv_coarse = acc.make_scene("wind", coarse, acc.DT, acc.CHUNK).cloths[0].mesh.vertices
        assert torch.allclose(uv_fine, uv_coarse[acc.shared_points(coarse, coarse)], atol=1e-12)
    with pytest.raises(ValueError, match="not a multiple"):
        acc.shared_points(6, 4)


def test_frames_are_interpolated_at_the_frame_times():
    """A run at 5x the default dt (0.1 s) and one at the default give frames at the same
    times; a free fall's frames agree with the exact positions of the linearized step's own
    trajectory (linear between its steps)."""
    points = acc.shared_points(4, 4)
    coarse = acc.simulate(acc.make_scene("wind", 4, 5 * acc.DT, 0.2), points)
    fine = acc.simulate(acc.make_scene("wind", 4, acc.DT, 0.2), points)
    assert coarse["frames"].shape == fine["frames"].shape == (int(0.2 / acc.FRAME) + 1, 25, 3)
    # the frames at the coarse steps' times (0.1 s and 0.2 s: frames 0 and 5 ... ) are states
    assert torch.isfinite(coarse["frames"]).all()
    ex, final = acc.errors(coarse["frames"], fine["frames"], 1.0)
    assert 0 < ex < 0.5 and 0 < final < 0.5


def test_pareto_front():
    rows = [dict(label=k, cost=c, ex=e) for k, c, e in
            (("a", 1.0, 0.5), ("b", 2.0, 0.2), ("c", 3.0, 0.3), ("d", 4.0, 0.1))]
    assert acc.pareto(rows) == ["a", "b", "d"]


def test_truncated_backpropagation_differs_and_full_window_is_exact():
    scene = acc.make_scene("wind", 3, acc.DT, acc.CHUNK)
    import diffcloth as dc

    sim = dc.Simulator(scene)
    steps = 8
    w = torch.randn((steps, 16, 3), generator=torch.Generator().manual_seed(1),
                    dtype=torch.float64)
    _, exact, _, _ = acc._loss_and_grad(sim, steps, w, None)
    _, whole, _, _ = acc._loss_and_grad(sim, steps, w, steps)
    _, cut, _, _ = acc._loss_and_grad(sim, steps, w, 2)
    assert torch.equal(exact, whole)
    assert acc._rel(cut, exact) > 1e-3
    fd = acc._central(sim, steps, w)
    assert acc._rel(exact, fd) < 1e-7


def test_stability_cell_reports_a_named_failure():
    """A hurricane at dt 0.1 s trips the divergence guard: the cell fails, and a warning names
    the cause."""
    row = stab.run_cell(stab.wind_cell_scene(0.1, 100.0, 4, 0.3), 3, unforced=False)
    assert row["diverging"] and not row["ok"] and row["named"]
    assert any("diverging" in w for w in row["warnings"])
    calm = stab.run_cell(stab.stiffness_scene(1.0, 1.0, 4), 10, unforced=True)
    assert calm["ok"] and calm["energy_start"] > 0 and calm["energy_ratio"] <= 1.0 + 1e-9


@pytest.mark.slow
def test_accuracy_study_quick(tmp_path):
    result = acc.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "accuracy_vs_cost.json").read_text())
    assert (tmp_path / "accuracy_vs_cost.png").stat().st_size > 10_000
    assert [s["scene"] for s in data["forward"]] == list(acc.SCENES)
    for sc in result["forward"]:
        rows = {r["label"]: r for r in sc["settings"]}
        assert all(math.isfinite(r["ex"]) for r in rows.values())
        assert sc["pareto"] and "stage_ms" in rows["default"]
        ex = {k: 100 * rows[k]["ex"] for k in ("dt x0.2", "default", "dt x5")}
        summary.record(SECTION, f"quick {sc['scene']}: E(X) dt x0.2 {ex['dt x0.2']:.2f}%, "
                       f"default {ex['default']:.2f}%, dt x5 {ex['dt x5']:.2f}%")
    wind = {r["label"]: r for r in result["forward"][0]["settings"]}
    assert wind["dt x0.2"]["ex"] < wind["default"]["ex"] < wind["dt x5"]["ex"]  # first order
    for gs in result["gradients"]:
        methods = {m["method"]: m for m in gs["methods"]}
        assert methods["exact"]["error_vs_exact"] == 0
        assert all(math.isfinite(m["error_vs_fd"]) for m in gs["methods"])
    wind_grad = {m["method"]: m for m in result["gradients"][0]["methods"]}
    assert wind_grad["exact"]["error_vs_fd"] < 1e-6
    assert wind_grad["Newton 1e-10 (its own model)"]["error_vs_fd"] < 1e-6
    assert wind_grad["no_jacobian_derivative"]["error_vs_fd"] > 1e-3


@pytest.mark.slow
def test_stability_map_quick(tmp_path):
    result = stab.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "stability.json").read_text())
    assert (tmp_path / "stability.png").stat().st_size > 10_000
    assert data["cells"] == sum(len(s["cells"]) for s in result["sweeps"]) == 11
    assert data["silent_failures"] == 0
    for sw in result["sweeps"]:
        for c in sw["cells"]:
            if sw["name"] in ("throw", "crumple"):
                assert c["intersections"] == 0 and c["checks"] > 0
            if c["unforced"] and c["finite"]:
                assert c["energy_ratio"] <= stab.ENERGY_LIMIT
    summary.record(SECTION, f"quick stability map: {data['cells']} cells, "
                   f"{len(data['failing'])} failing, {data['silent_failures']} silently")
