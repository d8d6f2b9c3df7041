"""Fidelity to the paper's own simulator: the four reference sequences of its Table 2.

The data (tests/data/arcsim_wind, built by its build.py from the paper's repository) are the
cloth hanging in wind simulated by the paper's modified ArcSim with the true Wang 2011
material of each fabric: 50 frames of 2 steps of 0.02 s. Loaded with
``convention="paper"``, diffcloth must retrace them.
"""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from summary import record

import diffcloth as dc
from diffcloth.simulator import Control

DATA = Path(__file__).parent / "data" / "arcsim_wind"
FABRICS = {"camel": "camel-ponte-roma", "navy": "navy-sparkle-sweat", "royal": "royal-target",
           "white-dots": "white-dots-on-blk"}
FRAMES = np.load(DATA / "frames.npz")
REPORT: dict = {}  # per sequence: E(X) at frame 1, over 1-25, over 1-50
SECTION = "fidelity to the paper's sequences (mean node error / cloth size)"


def load(name: str, **kw) -> dc.Scene:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the confs' remeshing keys (not modelled) warn
        return dc.load_scene(DATA / f"{name}.json", **kw)


def frame_errors(scene: dc.Scene, name: str, frames: int) -> np.ndarray:
    """Mean node distance (m) to the reference at frames 0..frames (the cloth is 1 m)."""
    sim = dc.Simulator(scene)
    state = sim.reset()
    xs = [state.x]
    with torch.no_grad():
        for k in range(frames * scene.frame_steps):
            state = sim.step(state)
            if (k + 1) % scene.frame_steps == 0:
                xs.append(state.x)
    X = torch.stack(xs).numpy()
    return np.linalg.norm(X - FRAMES[name][: frames + 1], axis=2).mean(1)


def test_paper_conf_is_the_scene_that_made_it():
    scene = load("camel", convention="paper")
    mat = scene.cloths[0].material
    truth = dc.Material.preset("camel-ponte-roma")
    torch.testing.assert_close(mat.effective_stretching(), 2 * truth.stretching)
    torch.testing.assert_close(mat.effective_bending(), 2 * truth.bending)
    torch.testing.assert_close(mat.effective_density(), 2 * truth.density)
    assert scene.model == dc.ModelOptions.paper()
    assert scene.proximity and scene.friction == 0.6
    assert scene.magic.repulsion_thickness == 5e-3 and scene.magic.collision_stiffness == 1e6
    assert scene.magic.projection_thickness == pytest.approx(5e-4)  # ArcSim: 0.1 r
    assert scene.dt == pytest.approx(0.02) and scene.handles[0].nodes == [2, 3]
    torch.testing.assert_close(scene.wind.velocity, torch.tensor([5.0, 0, 0], dtype=torch.float64))
    # Frame 0 of the sequence carries no nv lines: the cloth starts at rest.
    assert scene.cloths[0].mesh.velocities is None


def test_wrong_convention_fails_loudly():
    with pytest.raises(ValueError, match="convention='paper'"):
        load("camel")  # the paper's conf read as plain ArcSim: 1e3 softer, 1e4 stiffer bending
    plain = {"frame_time": 0.04, "frame_steps": 2,
             "cloths": [{"mesh": "demo_wind.obj", "materials": [{"data": "camel-ponte-roma"}]}]}
    with pytest.raises(ValueError, match="convention='arcsim'"):
        dc.load_scene(plain, base_dir=DATA, convention="paper")
    assert dc.load_scene(plain, base_dir=DATA).cloths[0].material.name == "camel-ponte-roma"
    with pytest.raises(ValueError, match="convention must be one of"):
        dc.load_scene(plain, base_dir=DATA, convention="Paper")


@pytest.mark.parametrize("name", list(FABRICS))
def test_retraces_the_reference_sequence(name):
    """Frame 1 within 1e-5 of the cloth size (0.001%), E(X) over frames 1-50 under 0.1%.
    (Before the paper's model was followed: 1.1-4.9% over frames 1-50.)"""
    err = frame_errors(load(name, convention="paper"), name, 50)
    REPORT[name] = (err[1], err[1:26].mean(), err[1:].mean())
    record(SECTION, f"{name:10s} frame 1 {100 * err[1]:.5f}%  E(X) 1-25 "
           f"{100 * err[1:26].mean():.4f}%  1-50 {100 * err[1:].mean():.4f}%")
    assert err[1] < 1e-5
    assert err[1:].mean() < 1e-3


def test_mean_fidelity_and_sensitivity():
    """The four sequences' mean E(X) is under 0.05%; the plain model (default options, no
    repulsion) is off by more than ten times that on the same data, so the check is not
    blind to the model."""
    missing = [n for n in FABRICS if n not in REPORT]
    for n in missing:
        err = frame_errors(load(n, convention="paper"), n, 50)
        REPORT[n] = (err[1], err[1:26].mean(), err[1:].mean())
    assert np.mean([REPORT[n][2] for n in FABRICS]) < 5e-4
    scene = load("navy", convention="paper")
    scene.model, scene.proximity = dc.ModelOptions(), False
    assert frame_errors(scene, "navy", 25)[1:].mean() > 5e-3


def test_restart_from_a_saved_frame():
    """A frame saved by ArcSim (nv lines: node velocities) starts a new simulation: two steps
    from frame 3 land within 1 mm of frame 4; the same positions at rest miss by 1 cm."""
    scene = load("camel", convention="paper")
    mesh = dc.load_obj(DATA / "camel_0003.obj")
    assert mesh.velocities is not None and float(mesh.velocities.abs().max()) > 0.5
    targets = torch.tensor(FRAMES["camel"][0][[2, 3]], dtype=torch.float64)  # handle anchors
    errors = {}
    for label, velocity in (("nv", None), ("rest", torch.zeros(mesh.num_vertices, 3))):
        cloth = dc.Cloth(mesh, scene.cloths[0].material, velocity=velocity)
        sim = dc.Simulator(scene.replace(cloths=[cloth]))
        state = sim.reset()
        with torch.no_grad():
            for _ in range(2):
                state = sim.step(state, Control(handle_targets=targets))
        errors[label] = float(np.linalg.norm(state.x.numpy() - FRAMES["camel"][4], axis=1).mean())
    assert errors["nv"] < 1e-3 < 5e-3 < errors["rest"]


def test_gradient_through_the_paper_model_matches_finite_differences():
    """From white-dots' state at step 16 (repulsion pairs present, an impact due at step 17),
    4 steps of the paper's model (cache, signed bending, lagged geometry, repulsion with
    friction, ArcSim's impact rules): autograd against central differences of a loss on the
    final positions, for the initial velocity, the density and the wind, with the same pairs
    and impacts under both perturbations. (The positions' own derivatives through contact are
    checked step by step in test_step; over several steps in contact the loss is so curved in
    them that central differences need steps near rounding.)"""
    scene = load("white-dots", convention="paper")
    mat, wind = scene.cloths[0].material, scene.wind.velocity
    sim = dc.Simulator(scene)
    state = sim.reset()
    with torch.no_grad():
        for _ in range(16):
            state = sim.step(state)
    x0, v0, g0 = state.x.clone(), state.v.clone(), state.geometry_x.clone()
    gen = torch.Generator().manual_seed(7)
    w = torch.randn(x0.shape, generator=gen, dtype=torch.float64)
    u = torch.randn(x0.shape, generator=gen, dtype=torch.float64)
    rho, wind0 = mat.density.detach().clone(), wind.detach().clone()

    def rollout(dv, drho, dwind, events):
        with torch.no_grad():
            mat.density.copy_(rho + drho)
            wind.copy_(wind0 + dwind)
        st = dc.State(x=x0, v=v0 + dv * u, geometry_x=g0, time=state.time, step=state.step)
        for _ in range(4):
            st = sim.step(st)
            events.append((st.status.proximity, st.status.impacts))
        return (st.x * w).sum()

    ev = torch.zeros((), dtype=torch.float64, requires_grad=True)
    mat.density.requires_grad_(True)
    wind.requires_grad_(True)
    events = []
    try:
        loss = rollout(ev, 0.0, 0.0, events)
        assert any(p > 0 for p, _ in events) and any(i > 0 for _, i in events)
        g_v, g_rho, g_wind = torch.autograd.grad(loss, [ev, mat.density, wind])
    finally:
        mat.density.requires_grad_(False)
        wind.requires_grad_(False)
    e0 = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    checks = {"v . u": (float(g_v), lambda e, evs: rollout(e, 0.0, 0.0, evs), 1e-5),
              "density": (float(g_rho), lambda e, evs: rollout(0.0, e, 0.0, evs), 1e-5),
              "wind_x": (float(g_wind[0]), lambda e, evs: rollout(0.0, 0.0, e * e0, evs), 1e-5)}
    with torch.no_grad():
        try:
            for name, (analytic, f, eps) in checks.items():
                plus, minus = [], []
                fd = (float(f(eps, plus)) - float(f(-eps, minus))) / (2 * eps)
                assert plus == events and minus == events, name  # same pairs and impacts
                record(SECTION, f"gradient {name}: |autograd - central FD| / |FD| = "
                       f"{abs(analytic - fd) / abs(fd):.1e}")
                assert analytic == pytest.approx(fd, rel=1e-6), name
        finally:
            mat.density.copy_(rho)
            wind.copy_(wind0)


@pytest.mark.slow
def test_fidelity_script_quick(tmp_path):
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, str(root / "experiments" / "fidelity.py"), "--quick",
                    "--out", str(tmp_path)], check=True, cwd=root, capture_output=True)
    data = json.loads((tmp_path / "fidelity.json").read_text())
    assert set(data["sequences"]) == set(FABRICS) and data["frames"] == 10
    for rows in data["sequences"].values():
        row = rows["paper model"]
        assert len(row["per_frame"]) == 11 and row["frame1"] < 1e-5
    assert {"platform", "cores", "torch_threads"} <= set(data["machine"])
    assert (tmp_path / "fidelity.png").stat().st_size > 1000


# --- the script's command line -------------------------------------------------------------------


def fidelity_script(monkeypatch):
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    monkeypatch.syspath_prepend(str(root / "experiments"))
    spec = importlib.util.spec_from_file_location("_fidelity_cli", root / "experiments" /
                                                  "fidelity.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fidelity_user_errors_before_any_work(monkeypatch, capsys, tmp_path):
    mod = fidelity_script(monkeypatch)

    def no_work(*a, **k):
        raise AssertionError("the run started")

    monkeypatch.setattr(mod, "run_sequence", no_work)
    (tmp_path / "file").write_text("")
    out = tmp_path / "out"
    no_nv = tmp_path / "no_nv.obj"
    dc.save_obj(no_nv, dc.grid(1, 1))
    cases = [
        (["--out", str(tmp_path / "file" / "out")], ["cannot write to output folder"]),
        (["--reference", str(tmp_path / "nowhere")], ["--reference", "nowhere"]),
        (["--reference", str(tmp_path / "file")], ["--reference"]),
        (["--frames", "51"], ["--frames 51: the reference camel has 50 frames"]),
        (["--frames", "0"], ["--frames: expected a positive integer"]),
        (["--threads", "-2"], ["--threads: expected a positive integer"]),
        (["--initial-velocity", str(no_nv)], ["--initial-velocity needs --ablation"]),
        (["--ablation", "--initial-velocity", str(tmp_path / "gone.obj")],
         ["--initial-velocity", "gone.obj"]),
        (["--ablation", "--initial-velocity", str(no_nv)], ["has no nv lines"]),
    ]
    for argv, texts in cases:
        argv = argv if "--out" in argv else [*argv, "--out", str(out)]
        with pytest.raises(SystemExit) as e:
            mod.main(argv)
        assert e.value.code == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert all(t in err for t in texts), err
        assert not out.exists(), argv


def test_fidelity_saves_each_run(monkeypatch, tmp_path):
    """Interrupted in the second sequence, the run has left the first in fidelity.json."""
    mod = fidelity_script(monkeypatch)
    calls = []

    def fake_run(scene, frames, num_frames):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(num_frames)
        return {"per_frame": [0.0] * (num_frames + 1), "frame1": 0.0}

    monkeypatch.setattr(mod, "run_sequence", fake_run)
    with pytest.raises(KeyboardInterrupt):
        mod.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "fidelity.json").read_text())
    assert data["partial"] is True and data["frames"] == 10
    assert list(data["sequences"]) == ["camel", "navy"]
    assert list(data["sequences"]["camel"]) == ["paper model"]
    assert data["sequences"]["navy"] == {"paper model": {"per_frame": [0.0] * 11, "frame1": 0.0}}
