"""The command line (``diffcloth``): every command, its outputs and its one-line user errors;
the demo script of ``make demo`` (a wrapper of ``diffcloth demo``)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from diffcloth import __version__, cli, list_presets

ROOT = Path(__file__).resolve().parents[1]


def test_version_and_info(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"diffcloth {__version__}"
    assert cli.main(["info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["diffcloth"] == __version__ and info["presets"] == list_presets()
    assert info["machine"]["cores"] >= 1 and info["machine"]["torch"]


def test_version_imports_no_torch():
    """``diffcloth --version`` answers without importing torch or the operators."""
    code = ("import sys\nfrom diffcloth import cli\ntry:\n    cli.main(['--version'])\n"
            "except SystemExit as e:\n    assert e.code == 0\n"
            "print('torch' in sys.modules, 'diffcloth.ops' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines() == [f"diffcloth {__version__}", "False False"], run.stdout


def test_interrupt_is_one_line(monkeypatch, capsys, tmp_path):
    """Ctrl-C during a command: one line naming where the results so far are, exit 130."""
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setitem(cli.COMMANDS, "simulate", interrupted)
    code = cli.main(["simulate", str(BOX), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 130
    assert err.strip().splitlines() == [f"diffcloth simulate: interrupted; the results so far "
                                        f"are in {tmp_path / 'o'}"]


def test_demo_rejects_an_unknown_fabric_before_any_work(tmp_path):
    out = tmp_path / "demo"
    run = subprocess.run([sys.executable, str(ROOT / "experiments" / "demo.py"), "--fabric",
                          "velvet", "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 2
    assert "invalid choice: 'velvet'" in run.stderr and "Traceback" not in run.stderr
    assert not out.exists()


BOX = ROOT / "configs" / "cloth_on_box.json"


def run_cli(args, capsys):
    """``diffcloth ARGS`` in this process: (exit status, stdout, stderr)."""
    try:
        code = cli.main([str(a) for a in args])
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def assert_user_error(code, err, text):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("diffcloth: error: ") and text in lines[0], err
    assert "Traceback" not in err


def test_info_reports_the_build_and_threads(capsys):
    import torch

    assert cli.main(["info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["torch_threads"] == torch.get_num_threads()
    assert info["build"]["native"] in (True, False, None)
    assert info["cholmod_openmp_regions"] in ("inline", "inactive")


def test_simulate_writes_frames_status_and_animation(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from diffcloth import load_obj, load_scene

    scene = load_scene(BOX)
    out = tmp_path / "box"
    code, stdout, err = run_cli(["simulate", BOX, "--out", out, "--frames", 2, "--gif"], capsys)
    assert code == 0, err
    assert "wrote 3 frames" in stdout
    n = scene.cloths[0].mesh.num_vertices
    for k in range(3):
        mesh = load_obj(out / f"frame_{k:04d}.obj")
        assert mesh.num_vertices == n and mesh.num_faces == scene.cloths[0].mesh.num_faces
        assert mesh.velocities is not None and mesh.velocities.shape == (n, 3)
    assert not (out / "frame_0003.obj").exists()
    last = load_obj(out / "frame_0002.obj")
    assert float(last.velocities[:, 2].min()) < 0  # falling
    status = json.loads((out / "status.json").read_text())
    assert len(status["steps"]) == 2 * scene.frame_steps
    assert [s["step"] for s in status["steps"]] == list(range(1, 2 * scene.frame_steps + 1))
    assert all(s["wall_seconds"] > 0 and s["collisions"] for s in status["steps"])
    assert status["wall_seconds"] > 0 and status["frames"] == 2
    gif = out / "animation.gif"
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a") and gif.stat().st_size > 5000
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == 3


def test_simulate_several_cloths_one_file_each(tmp_path, capsys):
    data = json.loads(BOX.read_text())
    second = json.loads(json.dumps(data["cloths"][0]))
    second["transform"]["translate"] = [-0.5, -0.5, 0.8]
    data["cloths"].append(second)
    for key in ("cloths", "obstacles"):
        for entry in data[key]:
            entry["mesh"] = str(ROOT / "configs" / entry["mesh"])
    scene_path = tmp_path / "two.json"
    scene_path.write_text(json.dumps(data))
    out = tmp_path / "two"
    code, _, err = run_cli(["simulate", scene_path, "--out", out, "--frames", 1], capsys)
    assert code == 0, err
    from diffcloth import load_obj

    names = sorted(p.name for p in out.glob("*.obj"))
    assert names == ["frame_0000_00.obj", "frame_0000_01.obj", "frame_0001_00.obj",
                     "frame_0001_01.obj"]
    a, b = load_obj(out / "frame_0000_00.obj"), load_obj(out / "frame_0000_01.obj")
    assert abs(float(b.vertices[:, 2].mean() - a.vertices[:, 2].mean()) - 0.3) < 1e-9


def _scene_copy(tmp_path, **changes):
    data = json.loads(BOX.read_text())
    data.update(changes)
    for key in ("cloths", "obstacles"):
        for entry in data[key]:
            entry["mesh"] = str(ROOT / "configs" / entry["mesh"])
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(data))
    return path


def test_simulate_user_errors(tmp_path, capsys):
    out = tmp_path / "out"
    cases = [
        (["simulate", tmp_path / "missing.json", "--out", out], "not found"),
        (["simulate", BOX, "--out", out, "--frames", 0], "positive integer"),
        (["simulate", BOX, "--out", out, "--frames", -3], "positive integer"),
        (["simulate", BOX, "--out", out, "--frames", "two"], "positive integer"),
        (["simulate", BOX, "--out", out, "--convention", "other"], "invalid choice"),
    ]
    bad_json = tmp_path / "bad.json"
    bad_json.write_text('{"frame_time": 0.02,')
    cases.append((["simulate", bad_json, "--out", out], "not valid JSON"))
    unknown = _scene_copy(tmp_path, frame_tme=0.02)
    cases.append((["simulate", unknown, "--out", out, "--frames", 1], "unknown key 'frame_tme'"))
    data = json.loads(unknown.read_text())
    del data["frame_tme"], data["end_time"]
    no_end = tmp_path / "no_end.json"
    no_end.write_text(json.dumps(data))
    cases.append((["simulate", no_end, "--out", out], "--frames"))
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    cases.append((["simulate", BOX, "--out", a_file, "--frames", 1], "is not a folder"))
    cases.append((["simulate", BOX, "--out", a_file / "sub", "--frames", 1], "is not a folder"))
    for args, text in cases:
        code, stdout, err = run_cli(args, capsys)
        assert_user_error(code, err, text)
        assert not out.exists() and not (a_file / "sub").exists(), args
        assert a_file.is_file()


def test_simulate_error_from_the_installed_command(tmp_path):
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "diffcloth.cli", "simulate",
                          str(tmp_path / "missing.json"), "--out", str(out)],
                         capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.startswith("diffcloth: error: scene file not found")
    assert len(run.stderr.strip().splitlines()) == 1 and "Traceback" not in run.stderr
    assert not out.exists()


@pytest.mark.parametrize("command, texts", [
    ("simulate", ["diffcloth simulate configs/cloth_on_box.json --out", "--gif", "--mp4"]),
    ("estimate", ["diffcloth estimate --observed frames/ --config scene.json --out fit",
                  "material.json"]),
    ("demo", ["diffcloth demo --quick --out demo", "results/demo"]),
])
def test_help_has_examples(capsys, command, texts):
    with pytest.raises(SystemExit) as exit_info:
        cli.main([command, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert all(t in text for t in texts), text


def test_gif_without_matplotlib_names_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib fails
    out = tmp_path / "out"
    code, _, err = run_cli(["simulate", BOX, "--out", out, "--frames", 1, "--gif"], capsys)
    assert_user_error(code, err, 'pip install "diffcloth[experiments]"')
    assert not out.exists()


def test_simulate_writes_an_mp4(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    pytest.importorskip("imageio_ffmpeg")
    import imageio.v2 as imageio

    out = tmp_path / "box"
    code, stdout, err = run_cli(["simulate", BOX, "--out", out, "--frames", 3, "--mp4"], capsys)
    assert code == 0, err
    assert "animation.mp4" in stdout and not (out / "animation.gif").exists()
    with imageio.get_reader(str(out / "animation.mp4")) as video:
        meta = video.get_meta_data()
        frames = [f for f in video]
    assert meta["codec"] == "h264" and len(frames) == 4
    assert frames[0].shape == (400, 480, 3)
    assert not (frames[0] == frames[-1]).all()  # the cloth has moved


def test_mp4_without_ffmpeg_names_the_package(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    out = tmp_path / "out"
    code, _, err = run_cli(["simulate", BOX, "--out", out, "--frames", 1, "--mp4"], capsys)
    assert_user_error(code, err, "imageio-ffmpeg")
    assert 'pip install "diffcloth[experiments]"' in err and not out.exists()


# --- diffcloth demo and experiments/demo.py ---------------------------------------------------

def test_demo_script_rejects_an_unknown_fabric_before_any_work(tmp_path):
    out = tmp_path / "demo"
    run = subprocess.run([sys.executable, str(ROOT / "experiments" / "demo.py"), "--fabric",
                          "velvet", "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.startswith("demo.py: error: ") and "invalid choice: 'velvet'" in run.stderr
    assert "Traceback" not in run.stderr and not out.exists()


@pytest.mark.parametrize("argv, text", [
    (["--iterations", "0"], "--iterations: expected a positive integer, got 0"),
    (["--iterations", "-5"], "--iterations: expected a positive integer, got -5"),
    (["--fd-iterations", "1.5"], "--fd-iterations: expected a positive integer, got '1.5'"),
    (["--fabric", "velvet"], "invalid choice: 'velvet'"),
    (["--out", "{file}/out"], "cannot write to output folder '{file}/out'"),
])
@pytest.mark.parametrize("entry", ["cli", "script"])
def test_demo_user_errors_before_any_work(monkeypatch, capsys, tmp_path, argv, text, entry):
    import diffcloth.demo

    monkeypatch.setattr(diffcloth.demo, "run_fabric", lambda *a, **k: pytest.fail("started"))
    (tmp_path / "file").write_text("")
    argv = [a.format(file=tmp_path / "file") for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    if entry == "cli":
        code, _, err = run_cli(["demo", *argv], capsys)
        assert_user_error(code, err, text.format(file=tmp_path / "file"))
    else:
        with pytest.raises(SystemExit) as e:
            diffcloth.demo.main(argv, prog="demo.py")
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("demo.py: error: ") and len(err.strip().splitlines()) == 1, err
        assert text.format(file=tmp_path / "file") in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_demo_saves_each_method(monkeypatch, tmp_path, capsys):
    """Interrupted in its third method, the demo ends with one line (exit 130) and has left
    the first two in material_estimation.json, marked partial, with the quick run's sizes."""
    import diffcloth.demo
    from diffcloth.estimation.experiment import COLUMNS, METHOD_LABELS, METHODS

    def interrupted(fabric, methods=(), on_method=None, **kwargs):
        assert (kwargs["frames"], kwargs["score_frames"]) == (10, 25)
        out = {"fabric": fabric, "methods": {}}
        for m in methods[:2]:
            out["methods"][m] = {"label": METHOD_LABELS[m], **{c: 0.5 for c in COLUMNS}}
            on_method(out)
        raise KeyboardInterrupt

    monkeypatch.setattr(diffcloth.demo, "run_fabric", interrupted)
    assert cli.main(["demo", "--quick", "--out", str(tmp_path)]) == 130
    assert capsys.readouterr().err.strip() == (f"diffcloth demo: interrupted; the results so "
                                               f"far are in {tmp_path}")
    data = json.loads((tmp_path / "material_estimation.json").read_text())
    assert data["partial"] is True and data["settings"]["fabrics"] == ["gray-interlock"]
    assert data["settings"]["quick"] is True and data["settings"]["iterations"] == 30
    assert list(data["methods"]) == list(METHODS[:2])
    assert data["methods"][METHODS[0]]["density_err"] == {"mean": 0.5, "std": 0.0, "n": 1}


@pytest.mark.slow
def test_demo_quick_end_to_end(tmp_path, capsys, monkeypatch):
    """``diffcloth demo --quick`` from another folder: results under ./results/demo, a
    table without a std column for one fabric, the fitted frames and the figures."""
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    code, stdout, err = run_cli(["demo", "--quick"], capsys)
    assert code == 0, err
    out = tmp_path / "results" / "demo"
    data = json.loads((out / "material_estimation.json").read_text())
    assert data["partial"] is False and data["settings"]["quick"] is True
    sgd = data["fabrics"][0]["methods"]["sgd"]
    assert sgd["density_err"] < data["fabrics"][0]["start_errors"]["density_err"]
    assert len(list((out / "fitted_frames").glob("frame_*.obj"))) == 26
    for name in ("loss.png", "errors_vs_time.png", "observed_vs_fitted.png",
                 "observed_vs_fitted.gif", "material_estimation.md"):
        assert (out / name).stat().st_size > 1000, name
    row = next(line for line in stdout.splitlines() if line.startswith("| ours (SGD"))
    assert "(" not in row.split("|", 2)[2]  # one fabric: means only, no "(0)" std


# --- diffcloth estimate -----------------------------------------------------------------------

WIND = ROOT / "diffcloth" / "configs" / "wind.json"


@pytest.fixture(scope="module")
def observed(tmp_path_factory):
    """7 frames (0-6) of the embedded wind scene with camel-ponte-roma: a .npy file and a
    folder of OBJ frames, and the trajectory."""
    import numpy as np
    import torch

    import diffcloth as dc
    from diffcloth import estimation as est

    folder = tmp_path_factory.mktemp("observed")
    scene = est.with_material(dc.load_scene(WIND), dc.Material.preset("camel-ponte-roma"))
    with torch.no_grad():
        X = est.simulate_frames(scene, 6)
    np.save(folder / "frames.npy", X.numpy())
    (folder / "objs").mkdir()
    for k in range(X.shape[0]):
        dc.save_obj(folder / "objs" / f"frame_{k:04d}.obj", scene.cloths[0].mesh, X[k])
    return folder, X


FAST_FIT = ["--frames", "4", "--iterations", "6", "--search-frames", "2"]


def test_estimate_writes_a_material_that_reads_back(observed, tmp_path, capsys):
    import torch

    import diffcloth as dc
    from diffcloth import estimation as est

    folder, X = observed
    out = tmp_path / "fit"
    code, stdout, err = run_cli(["estimate", "--observed", folder / "frames.npy", "--config",
                                 WIND, "--out", out, *FAST_FIT], capsys)
    assert code == 0, err
    assert "material.json" in stdout and "E(X)" in stdout
    report = json.loads((out / "material_estimation.json").read_text())
    assert report["partial"] is False and report["settings"]["material_method"] == "sgd"
    assert report["settings"]["frames"] == 4 and report["settings"]["score_frames"] == 6
    fitted = report["fabrics"][0]["methods"]["sgd"]["material"]
    for name in ("loss.png", "errors_vs_time.png", "observed_vs_fitted.png",
                 "observed_vs_fitted.gif", "material_estimation.md"):
        assert (out / name).stat().st_size > 1000, name
    assert len(list((out / "fitted_frames").glob("*.obj"))) == 7

    # the material file: Material.from_json and a scene's material "data" read it back
    material = dc.Material.from_json(out / "material.json")
    assert float(material.density) == fitted["density"]
    assert material.stretching.tolist() == fitted["stretching"]
    assert material.bending.tolist() == fitted["bending"]
    scene_data = json.loads(WIND.read_text())
    scene_data["cloths"][0]["mesh"] = str(WIND.parent / "square16.obj")
    scene_data["cloths"][0]["materials"] = [{"data": str(out / "material.json")}]
    scene = dc.load_scene(scene_data)
    loaded = scene.cloths[0].material
    assert torch.equal(loaded.effective_stretching(), material.stretching)
    assert torch.equal(loaded.effective_bending(), material.bending)
    assert float(loaded.effective_density()) == float(material.density)
    # ... and simulates the fitted frames: better than the fit's start, the mean material
    with torch.no_grad():
        fit_frames = dc.Simulator(scene).rollout(6 * scene.frame_steps)[:: scene.frame_steps]
        start = est.simulate_frames(dc.load_scene(WIND), 6,
                                    est.start_material(dc.load_scene(WIND)))
    size = est.scene_size(scene)
    err_fit = est.trajectory_error(fit_frames, X, size)
    assert err_fit == pytest.approx(report["fabrics"][0]["methods"]["sgd"]["trajectory_err"],
                                    rel=1e-9)
    assert err_fit < 0.5 * est.trajectory_error(start, X, size)
    saved = dc.load_obj(out / "fitted_frames" / "frame_0006.obj").vertices
    assert torch.allclose(saved, fit_frames[6], atol=1e-6)


@pytest.mark.parametrize("missing", [False, True])
def test_estimate_without_figures(observed, tmp_path, capsys, monkeypatch, missing):
    """``--no-figures``, or matplotlib not installed: the material, the report and the fitted
    frames, no figures (without matplotlib, one line says so)."""
    import diffcloth as dc

    if missing:
        monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib fails
    folder, _ = observed
    out = tmp_path / "fit"
    code, stdout, err = run_cli(["estimate", "--observed", folder / "frames.npy", "--config",
                                 WIND, "--out", out, *FAST_FIT,
                                 *([] if missing else ["--no-figures"])], capsys)
    assert code == 0, err
    assert ("needs matplotlib" in stdout) == missing
    assert dc.Material.from_json(out / "material.json")
    assert (out / "material_estimation.md").stat().st_size > 100
    assert len(list((out / "fitted_frames").glob("*.obj"))) == 7
    assert not list(out.glob("*.png")) and not list(out.glob("*.gif"))


def test_estimate_from_obj_frames_with_two_methods(observed, tmp_path, capsys):
    import diffcloth as dc

    folder, _ = observed
    out = tmp_path / "fit"
    code, stdout, err = run_cli(["estimate", "--observed", folder / "objs", "--config", WIND,
                                 "--out", out, "--methods", "physical", "sgd", *FAST_FIT],
                                capsys)
    assert code == 0, err
    report = json.loads((out / "material_estimation.json").read_text())
    rows = report["fabrics"][0]["methods"]
    best = min(rows, key=lambda m: rows[m]["trajectory_err"])
    assert report["settings"]["material_method"] == best
    for m in ("physical", "sgd"):
        assert dc.Material.from_json(out / f"material_{m}.json").to_dict()["density"] == \
            rows[m]["material"]["density"]
    assert json.loads((out / "material.json").read_text())["density"] == \
        rows[best]["material"]["density"]


def test_estimate_batch_fits_the_same_material(observed, tmp_path, capsys):
    """--batch (the two starts' SGD runs as one batch) writes the material of the run
    without it, and the same fit history."""
    folder, _ = observed
    reports = []
    for flags in ([], ["--batch"]):
        out = tmp_path / ("batch" if flags else "alone")
        code, _, err = run_cli(["estimate", "--observed", folder / "frames.npy", "--config",
                                WIND, "--out", out, "--no-figures", "--starts", "2", *flags,
                                *FAST_FIT], capsys)
        assert code == 0, err
        reports.append(json.loads((out / "material_estimation.json").read_text()))
        reports[-1]["material"] = json.loads((out / "material.json").read_text())
    alone, batch = reports
    assert batch["settings"]["batch"] is True and alone["settings"]["batch"] is False
    assert batch["material"] == alone["material"]
    ra, rb = (r["fabrics"][0]["methods"]["sgd"] for r in reports)
    assert len(rb["restarts"]) == 2
    assert [h["loss"] for h in ra["history"]] == [h["loss"] for h in rb["history"]]


def test_estimate_user_errors(observed, tmp_path, capsys):
    import numpy as np

    folder, X = observed
    out = tmp_path / "out"
    npy = folder / "frames.npy"
    wrong_n = tmp_path / "wrong_n.npy"
    np.save(wrong_n, X.numpy()[:, :100])
    flat = tmp_path / "flat.npy"
    np.save(flat, X.numpy().reshape(7, -1))
    one = tmp_path / "one.npy"
    np.save(one, X.numpy()[:1])
    nan = tmp_path / "nan.npy"
    bad = X.numpy().copy()
    bad[3, 5, 1] = np.nan
    np.save(nan, bad)
    text = tmp_path / "frames.txt"
    text.write_text("1 2 3")
    garbage = tmp_path / "garbage.npy"
    garbage.write_text("not an array")
    empty = tmp_path / "empty"
    empty.mkdir()
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    import shutil

    shutil.copy(folder / "objs" / "frame_0000.obj", mixed / "a.obj")
    shutil.copy(ROOT / "configs" / "box.obj", mixed / "b.obj")
    base = ["estimate", "--config", WIND, "--out", out]
    cases = [
        ([*base, "--observed", tmp_path / "missing.npy"], "--observed: observed trajectory "
                                                          "not found"),
        ([*base, "--observed", tmp_path / "missing_dir"], "--observed: observed trajectory "
                                                          "not found"),
        ([*base, "--observed", empty], "no .obj frames"),
        ([*base, "--observed", text], "a .npy file or a folder of OBJ frames"),
        ([*base, "--observed", garbage], "is not a NumPy array file"),
        ([*base, "--observed", wrong_n], "expected at least 2 frames of (289, 3) positions"),
        ([*base, "--observed", flat], "must have shape (T, n, 3), got (7, 867)"),
        ([*base, "--observed", one], "got shape (1, 289, 3)"),
        ([*base, "--observed", nan], "holds NaN or Inf"),
        ([*base, "--observed", mixed], "has 8 vertices"),
        ([*base, "--observed", npy, "--frames", "7"],
         "--frames 7: the observed trajectory has 7 frames (0 to 6), so at most 6"),
        ([*base, "--observed", npy, "--score-frames", "9"], "--score-frames 9"),
        ([*base, "--observed", npy, "--frames", "5", "--score-frames", "3"],
         "--frames 5: more than the 3 frames scored"),
        ([*base, "--observed", npy, "--frames", "0"], "--frames: expected a positive integer"),
        ([*base, "--observed", npy, "--methods", "newton"], "invalid choice: 'newton'"),
        (["estimate", "--observed", npy, "--out", out], "the following arguments are "
                                                        "required: --config"),
        (["estimate", "--observed", npy, "--config", tmp_path / "nowhere.json", "--out", out],
         "--config: scene file not found"),
        (["estimate", "--observed", npy, "--config", WIND, "--out", text / "sub"],
         "is not a folder"),
    ]
    for args, message in cases:
        code, stdout, err = run_cli(args, capsys)
        assert_user_error(code, err, message)
        assert not out.exists(), args


def test_simulate_step_failing_mid_run_writes_the_status(tmp_path, capsys, monkeypatch):
    """A step that fails mid-run: one line, exit status 1, the frames so far and a status.json
    naming the failure and the frames done."""
    from diffcloth.simulator import Simulator

    step = Simulator.step
    calls = []

    def failing(self, state, *args, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            raise RuntimeError("implicit_step: the step matrix is not positive definite\n"
                               "likely cause: the material")
        return step(self, state, *args, **kwargs)

    monkeypatch.setattr(Simulator, "step", failing)
    out = tmp_path / "o"
    code, _, err = run_cli(["simulate", BOX, "--out", out, "--frames", "4"], capsys)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("diffcloth: error: step 5 ") and "failed after 2 of 4 frames" \
        in lines[0] and "not positive definite likely cause" in lines[0], err
    status = json.loads((out / "status.json").read_text())
    assert status["frames_done"] == 2 and len(status["steps"]) == 4
    assert status["failed"]["step"] == 5
    assert "not positive definite" in status["failed"]["error"]
    assert sorted(p.name for p in out.glob("*.obj"))[-1].startswith("frame_0002")


@pytest.mark.parametrize("script", ["experiments/motion_control.py", "experiments/stress.py",
                                    "experiments/fold.py", "experiments/stability.py",
                                    "experiments/accuracy_vs_cost.py",
                                    "benchmarks/bench_contact.py"])
def test_scripts_refuse_an_unwritable_output_folder_in_one_line(script, tmp_path):
    """--out naming a file: the script ends before any work with one line and exit 2."""
    target = tmp_path / "a_file"
    target.write_text("")
    run = subprocess.run([sys.executable, str(ROOT / script), "--out", str(target)],
                         capture_output=True, text=True)
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().splitlines() == [
        f"{Path(script).name}: error: cannot write to output folder '{target}': File exists"]
