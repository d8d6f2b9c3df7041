"""Material estimation: error metrics, the parameterization, and the --quick experiment."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from diffcloth import Material
from diffcloth import estimation as est

ROOT = Path(__file__).resolve().parents[1]


def test_trajectory_error_matches_definition():
    Y = torch.zeros(3, 4, 3, dtype=torch.float64)
    X = Y.clone()
    X[1:, :, 0] = 0.3  # every vertex off by 0.3 m at frames 1, 2
    X[2, 0] = torch.tensor([0.0, 0.3, 0.4])  # off by 0.5 m
    expected = (0.3 * 7 + 0.5) / (2 * 4 * 2.0)
    assert est.trajectory_error(X, Y, size=2.0) == pytest.approx(expected)
    assert est.trajectory_error(Y, Y, size=1.0) == 0.0
    with pytest.raises(ValueError, match="shape"):
        est.trajectory_error(X[:, :2], Y, 1.0)


def test_parameter_errors():
    truth = Material.preset("gray-interlock")
    assert all(v == 0 for v in est.parameter_errors(truth, truth).values())
    s = truth.stretching.clone()
    s[0] *= 1.5
    m = Material(density=truth.density * 0.9, stretching=s, bending=truth.bending * 2)
    e = est.parameter_errors(m, truth)
    assert set(e) == set(est.ERROR_KEYS)
    assert e["density_err"] == pytest.approx(0.1)
    assert e["linear_stretch_err"] == pytest.approx(0.5)
    assert e["nonlinear_stretch_err"] == pytest.approx(0.0)
    assert e["bending_err"] == pytest.approx(1.0)


def test_log_material_keeps_signs_and_round_trips():
    ref = est.mean_material()
    p = est.LogMaterial(ref)
    assert p.num_params == 45
    assert torch.allclose(p.material().effective_stretching(), ref.effective_stretching())
    assert torch.allclose(p.material().effective_bending(), ref.effective_bending())
    vec = torch.linspace(-2, 2, p.num_params, dtype=torch.float64)
    p.set_vector(vec)
    assert torch.equal(p.vector(), vec)
    m = p.material()
    assert float(m.density.detach()) > 0
    s, s0 = m.stretching.detach(), ref.effective_stretching()
    cols = [0, 2, 3]
    assert torch.equal(torch.sign(s[:, cols]), torch.sign(s0[:, cols]))
    assert bool((s[:, 0] * s[:, 2] > s[:, 1] ** 2).all())  # every sample stays definite
    assert torch.equal(torch.sign(m.bending), torch.sign(ref.effective_bending()))


def test_wind_config_matches_python_scene():
    from diffcloth import load_scene
    from diffcloth.builtin_scenes import wind_config_path, wind_scene

    a, b = load_scene(wind_config_path()), wind_scene()
    assert a.dt == b.dt == 0.02 and a.end_time == b.end_time == 2.0
    assert a.handles[0].nodes == b.handles[0].nodes
    assert torch.equal(a.wind.velocity, b.wind.velocity)
    assert torch.allclose(a.cloths[0].mesh.vertices, b.cloths[0].mesh.vertices)
    assert a.cloths[0].material.name == "gray-interlock"


@pytest.mark.slow
def test_quick_experiment_end_to_end(tmp_path):
    cmd = [sys.executable, str(ROOT / "experiments" / "material_estimation.py"), "--quick",
           "--out", str(tmp_path)]
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True)
    data = json.loads((tmp_path / "material_estimation.json").read_text())
    assert {"settings", "machine", "methods", "fabrics", "wall_time"} <= set(data)
    assert {"platform", "cpu", "torch_threads"} <= set(data["machine"])
    for m in ("physical", "lbfgs_fd", "sgd"):
        entry = data["methods"][m]
        for key in ("runtime_per_step_iter", "density_err", "nonlinear_stretch_err",
                    "linear_stretch_err", "bending_err", "trajectory_err"):
            assert key in entry and key in next(iter(entry["per_fabric"].values()))
        assert {"mean", "std"} <= set(entry["density_err"])
    fabric = data["fabrics"][0]
    sgd = fabric["methods"]["sgd"]
    losses = [r["loss"] for r in sgd["history"] if r["frames"] == sgd["history"][-1]["frames"]]
    assert min(losses) < sgd["history"][0]["loss"]
    assert sgd["density_err"] < fabric["start_errors"]["density_err"]
    for name in ("material_estimation.md", "loss.png", "errors_vs_time.png"):
        assert (tmp_path / name).is_file()


@pytest.mark.slow
def test_quick_reference_experiment(tmp_path):
    """Table 2 on the paper's own sequences (the compact copy), quick: the fit starts from the
    mean material thickened as the conf, and improves the density on camel."""
    cmd = [sys.executable, str(ROOT / "experiments" / "material_estimation.py"), "--reference",
           "--quick", "--methods", "sgd", "--out", str(tmp_path)]
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True)
    data = json.loads((tmp_path / "material_estimation_reference.json").read_text())
    assert data["settings"]["fabrics"] == ["camel"]
    fabric = data["fabrics"][0]
    start = fabric["start_errors"]
    assert start["density_err"] == pytest.approx(abs(0.2188 - 0.284) / 0.284, rel=0.01)
    sgd = fabric["methods"]["sgd"]
    assert sgd["density_err"] < 0.25 * start["density_err"]
    assert 0 < sgd["trajectory_err"] < 0.05
    text = (tmp_path / "material_estimation_reference.md").read_text()
    assert "the paper's own sequences" in text


@pytest.mark.slow
def test_restarts_keep_lowest_fit_loss_and_count_all_runs():
    from diffcloth import load_scene
    from diffcloth.builtin_scenes import wind_config_path

    scene = load_scene(wind_config_path())
    truth = Material.preset("gray-interlock")
    with torch.no_grad():
        observed = est.simulate_frames(est.with_material(scene, truth), 3)
    one = est.fit_material(scene, observed, frames=3, iterations=4, start_frames=2,
                           progress=False)
    res = est.fit_material(scene, observed, frames=3, iterations=4, start_frames=2,
                           restarts=(0.5,), progress=False)
    assert len(one.restarts) == 1 and len(res.restarts) == 2
    assert [r["momentum"] for r in res.restarts] == [0.9, 0.5]
    chosen = [r for r in res.restarts if r["chosen"]]
    assert len(chosen) == 1
    assert chosen[0]["best_loss"] == min(r["best_loss"] for r in res.restarts)
    assert res.steps_simulated == sum(r["steps"] for r in res.restarts) + res.search["steps"]
    assert res.iterations == 8
    assert res.wall_time >= sum(r["wall_time"] for r in res.restarts)
    assert res.restarts[0]["best_loss"] == pytest.approx(one.restarts[0]["best_loss"])


def test_scale_search_finds_the_grid_point_of_the_truth():
    from diffcloth import load_scene
    from diffcloth.builtin_scenes import wind_config_path

    scene = load_scene(wind_config_path())
    param = est.LogMaterial(est.mean_material())
    vec = torch.zeros(param.num_params, dtype=torch.float64)
    vec[0], vec[1], vec[3] = -0.4, -1.0, -1.0  # density a, sigma_11, sigma_22
    truth = param.material(param.unflatten(vec))
    with torch.no_grad():
        observed = est.simulate_frames(est.with_material(scene, truth), 3)
    res = est.scale_search(scene, observed, frames=3, density=(-0.4, 0.0), keep=2,
                           stretch=(-1.5, -1.0, 0.0))
    assert len(res["grid"]) == 6
    # the grid, then at most 2 rounds x 5 coordinates x 2 signs per candidate, 3 frames each
    assert 6 * 6 < res["steps"] <= (6 + 2 * 2 * 5 * 2) * 3 * scene.frame_steps
    best, other = res["candidates"]
    assert (best["a"], best["t"]) == (-0.4, -1.0) and best["loss"] < 1e-12
    assert torch.allclose(torch.tensor(best["params"], dtype=torch.float64), vec)
    assert other["loss"] >= best["loss"]
    assert abs(other["a"] - best["a"]) > 0.6 or abs(other["t"] - best["t"]) > 0.75


# --- the script's command line: user mistakes are one-line errors before any work, results are
# saved as the run goes ------------------------------------------------------------------------


def load_script(name, monkeypatch):
    """An experiments/ script as a module (its folder on sys.path, as when run)."""
    import importlib.util

    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location(f"_{name}_cli", ROOT / "experiments" /
                                                  f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def assert_user_error(capsys, call, *texts):
    """``call()`` exits with status 2 and one line on stderr holding ``texts``."""
    with pytest.raises(SystemExit) as e:
        call()
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and all(t in err for t in texts), err
    return err


def test_estimation_user_errors_before_any_work(monkeypatch, capsys, tmp_path):
    import numpy as np

    mod = load_script("material_estimation", monkeypatch)

    def no_work(*a, **k):
        raise AssertionError("the run started")

    monkeypatch.setattr(mod.ex, "run_experiment", no_work)
    monkeypatch.setattr(mod.ex, "run_reference", no_work)
    a_file = tmp_path / "file"
    a_file.write_text("")
    out = tmp_path / "out"
    bad_npy = tmp_path / "frames.npy"
    np.save(bad_npy, np.zeros((3, 5, 3)))
    cases = [
        (["--out", str(a_file / "out")], [f"cannot write to output folder '{a_file / 'out'}'"]),
        (["--quick", "--reference", "--out", str(a_file / "out")], ["cannot write"]),
        (["--fabrics", "gray-interlok"], ["invalid choice: 'gray-interlok'"]),
        (["--config", str(tmp_path / "missing.json")], ["--config", "missing.json"]),
        (["--observed", str(tmp_path / "missing.npy")], ["--observed", "missing.npy"]),
        (["--observed", str(bad_npy)], ["--observed", "got shape (3, 5, 3)"]),
        (["--reference", str(tmp_path / "nowhere")], ["--reference", "nowhere"]),
        (["--reference", "--sequences", "camle"], ["unknown sequence 'camle'", "camel"]),
        (["--sequences", "camel"], ["--sequences needs --reference"]),
        (["--lr", "0"], ["--lr: expected a finite positive number"]),
        (["--lr", "nan"], ["--lr: expected a finite positive number"]),
        (["--fd-eps", "-1e-4"], ["--fd-eps"]),
        (["--momentum", "1.5"], ["--momentum: expected a momentum in [0, 1)"]),
        (["--restarts", "-0.5"], ["--restarts"]),
        (["--threshold", "inf"], ["--threshold"]),
        (["--search-frames", "-1"], ["--search-frames: expected a non-negative integer"]),
        (["--starts", "0"], ["--starts: expected a positive integer"]),
        (["--frames", "30", "--score-frames", "20"], ["--frames 30: more than the frames scored"]),
        (["--batch", "--jobs", "2"], ["--batch fits every sequence in one process",
                                      "--jobs 2"]),
    ]
    for argv, texts in cases:
        argv = argv if "--out" in argv else [*argv, "--out", str(out)]
        assert_user_error(capsys, lambda argv=argv: mod.main(argv), *texts)
        assert not out.exists(), argv
    assert mod.parse_args(["--search-frames", "0"]).search_frames == 0  # 0: no search


def fake_fabric(fabric, methods=(), on_method=None, stop_at=None, **kwargs):
    """A stand-in for run_fabric: one row per method at once; interrupted at ``stop_at``."""
    from diffcloth.estimation.experiment import COLUMNS, METHOD_LABELS

    out = {"fabric": fabric or "observed", "methods": {}}
    for k, m in enumerate(methods):
        if (fabric, m) == stop_at:
            raise KeyboardInterrupt
        out["methods"][m] = {"label": METHOD_LABELS[m], "history": [],
                             **{c: 0.01 * (k + 1) for c in COLUMNS}}
        if on_method is not None:
            on_method(out)
    return out


def test_estimation_saves_each_finished_method(monkeypatch, tmp_path):
    """Interrupted in its second fabric, the run has left the first fabric and the methods of
    the second that finished in material_estimation.json, marked partial."""
    import functools

    mod = load_script("material_estimation", monkeypatch)
    monkeypatch.setattr(mod.ex, "run_fabric", functools.partial(
        fake_fabric, stop_at=("camel-ponte-roma", "sgd")))
    with pytest.raises(KeyboardInterrupt):
        mod.main(["--fabrics", "gray-interlock", "camel-ponte-roma", "--methods", "physical",
                  "sgd", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "material_estimation.json").read_text())
    assert data["partial"] is True and data["settings"]["quick"] is False
    assert [f["fabric"] for f in data["fabrics"]] == ["gray-interlock", "camel-ponte-roma"]
    assert list(data["fabrics"][1]["methods"]) == ["physical"]
    assert set(data["methods"]["physical"]["per_fabric"]) == {"gray-interlock",
                                                              "camel-ponte-roma"}
    assert list(data["methods"]["sgd"]["per_fabric"]) == ["gray-interlock"]
    assert not (tmp_path / "material_estimation.md").exists()  # the report comes at the end
    # finished, the file is whole and no longer partial
    monkeypatch.setattr(mod.ex, "run_fabric", fake_fabric)
    monkeypatch.setattr(mod.ex, "plot_histories", lambda *a, **k: {})
    mod.main(["--fabrics", "gray-interlock", "--methods", "sgd", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "material_estimation.json").read_text())
    assert data["partial"] is False and len(data["fabrics"]) == 1
    assert (tmp_path / "material_estimation.md").is_file()
