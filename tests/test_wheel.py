"""The installed package, not the checkout: build the wheel, install it into a fresh virtual
environment and run the bundled scene, ``diffcloth simulate --gif`` on a copy of
configs/cloth_on_box.json and ``diffcloth demo --quick``, from a folder that has nothing of the
repository."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import pathlib, sys
    import torch
    import diffcloth as dc
    from diffcloth.builtin_scenes import table1_scene, wind_config_path

    assert "site-packages" in dc.__file__, dc.__file__
    scene = dc.load_scene(wind_config_path())
    sim = dc.Simulator(scene)
    X = sim.rollout(4)
    assert X.shape == (5, scene.cloths[0].mesh.num_vertices, 3)
    assert torch.isfinite(X).all() and float((X[-1] - X[0]).abs().max()) > 1e-4
    assert len(dc.list_presets()) == 10
    assert table1_scene(16).cloths[0].mesh.num_vertices == 289  # the Table 1 scene's files
    print("ok", dc.__version__, dc.__file__)
""")


@pytest.mark.slow
def test_wheel_installs_and_runs(tmp_path):
    env = dict(os.environ, MAX_JOBS=os.environ.get("MAX_JOBS", "2"))
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-build-isolation",
                    "--no-deps", "-w", str(wheels), str(ROOT)], check=True, env=env)
    (wheel,) = wheels.glob("diffcloth-*.whl")
    # nothing of the checkout on the fresh environment's path, whatever this run was given
    # (pip would take the checkout for an installed diffcloth and skip the wheel)
    clean = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, env=clean)
    py = venv / "bin" / "python"
    # The dependencies (torch, numpy, tqdm) come from this environment's site-packages, added
    # after the fresh one's, without its .pth files (so not the checkout's editable install).
    fresh_site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                                 "['purelib'])"], check=True, capture_output=True,
                                text=True, env=clean).stdout.strip()
    Path(fresh_site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, env=clean)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def run(*args):
        return subprocess.run(list(args), cwd=elsewhere, capture_output=True, text=True,
                              env=clean)

    out = run(str(py), "-c", SCRIPT)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.startswith("ok"), out.stdout
    cli = run(str(venv / "bin" / "diffcloth"), "--version")
    assert cli.returncode == 0 and "diffcloth" in cli.stdout, cli.stderr
    info = run(str(venv / "bin" / "diffcloth"), "info")
    assert info.returncode == 0, info.stderr[-3000:]
    # A wheel is portable unless DIFFCLOTH_NATIVE=1 asked for this machine's instructions.
    native = os.environ.get("DIFFCLOTH_NATIVE", "0") == "1"
    assert json.loads(info.stdout)["build"]["native"] is native, info.stdout

    for name in ("cloth_on_box.json", "box.obj", "flat_square16.obj"):
        shutil.copy(ROOT / "configs" / name, elsewhere / name)
    sim = run(str(venv / "bin" / "diffcloth"), "simulate", "cloth_on_box.json", "--out", "box",
              "--frames", "2", "--gif")
    assert sim.returncode == 0, sim.stderr[-3000:]
    out = elsewhere / "box"
    assert all((out / f"frame_{k:04d}.obj").is_file() for k in range(3))
    status = json.loads((out / "status.json").read_text())
    assert len(status["steps"]) == 2 * status["frame_steps"]
    assert (out / "animation.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")

    # the demo from the installed package (its scene is package data), the reduced run
    demo = run(str(venv / "bin" / "diffcloth"), "demo", "--quick", "--out", "demo",
               "--iterations", "5")
    assert demo.returncode == 0, demo.stderr[-3000:]
    assert "ours (SGD, analytic grad.)" in demo.stdout
    results = json.loads((elsewhere / "demo" / "material_estimation.json").read_text())
    assert results["partial"] is False and results["settings"]["quick"] is True
    assert set(results["methods"]) == {"physical", "lbfgs_fd", "sgd"}
    assert (elsewhere / "demo" / "observed_vs_fitted.png").is_file()
    assert len(list((elsewhere / "demo" / "fitted_frames").glob("*.obj"))) == 26
