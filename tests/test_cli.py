"""The command line (``diffcloth``) and the demo script's argument handling."""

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


def test_simulate_help_has_an_example(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["simulate", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert "diffcloth simulate configs/cloth_on_box.json --out" in text and "--gif" in text


def test_gif_without_matplotlib_names_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib fails
    out = tmp_path / "out"
    code, _, err = run_cli(["simulate", BOX, "--out", out, "--frames", 1, "--gif"], capsys)
    assert_user_error(code, err, 'pip install "diffcloth[experiments]"')
    assert not out.exists()


def demo_script(monkeypatch):
    import importlib.util

    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location("_demo_cli", ROOT / "experiments" / "demo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("argv, text", [
    (["--iterations", "0"], "--iterations: expected a positive integer, got 0"),
    (["--iterations", "-5"], "--iterations: expected a positive integer, got -5"),
    (["--fd-iterations", "1.5"], "--fd-iterations: expected a positive integer, got '1.5'"),
    (["--fabric", "velvet"], "invalid choice: 'velvet'"),
    (["--out", "{file}/out"], "cannot write to output folder '{file}/out'"),
])
def test_demo_user_errors_before_any_work(monkeypatch, capsys, tmp_path, argv, text):
    mod = demo_script(monkeypatch)
    monkeypatch.setattr(mod, "run_fabric", lambda *a, **k: pytest.fail("the run started"))
    (tmp_path / "file").write_text("")
    argv = [a.format(file=tmp_path / "file") for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit) as e:
        mod.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert text.format(file=tmp_path / "file") in err
    assert not (tmp_path / "out").exists()


def test_demo_saves_each_method(monkeypatch, tmp_path):
    """Interrupted in its third method, the demo has left the first two in
    material_estimation.json, marked partial."""
    mod = demo_script(monkeypatch)
    from estimation_runner import COLUMNS, METHOD_LABELS

    def fake_fabric(fabric, methods=(), on_method=None, **kwargs):
        out = {"fabric": fabric, "methods": {}}
        for m in methods[:2]:
            out["methods"][m] = {"label": METHOD_LABELS[m], **{c: 0.5 for c in COLUMNS}}
            on_method(out)
        raise KeyboardInterrupt

    monkeypatch.setattr(mod, "run_fabric", fake_fabric)
    with pytest.raises(KeyboardInterrupt):
        mod.main(["--out", str(tmp_path)])
    data = json.loads((tmp_path / "material_estimation.json").read_text())
    assert data["partial"] is True and data["settings"]["fabrics"] == ["gray-interlock"]
    assert list(data["methods"]) == list(mod.METHODS[:2])
    assert data["methods"][mod.METHODS[0]]["density_err"] == {"mean": 0.5, "std": 0.0}
