"""The cloth fold (experiments/fold.py, diffcloth.tasks.fold): the scene, the trajectories, the
mirror targets, the truncated gradient against Simulator.rollout's, and the --quick run."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import diffcloth as dc
from diffcloth.tasks.fold import FoldTask, hermite_basis

ROOT = Path(__file__).resolve().parents[1]
f64 = torch.float64


def _experiment():
    spec = importlib.util.spec_from_file_location("fold_experiment",
                                                  ROOT / "experiments" / "fold.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fold_experiment"] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_hermite_basis():
    W = hermite_basis(40, 4)
    assert W.shape == (40, 4)
    # the knots at u = k / 4 (rows 9, 19, 29, 39) are the keyframes themselves
    assert torch.allclose(W[[9, 19, 29, 39]], torch.eye(4, dtype=f64))
    # zero offset and zero velocity at u = 0, zero velocity at u = 1
    assert float(W[0].abs().max()) < 0.03
    assert torch.allclose(W[-1], W[-2], atol=0.03)
    # equal offsets at every keyframe give that offset from the second keyframe on
    assert torch.allclose(W[19:].sum(1), torch.ones(21, dtype=f64))


def test_scene_targets_and_mirror():
    task = FoldTask(resolution=8, num_steps=20, fold_steps=10)
    x0 = task.x0
    r = task.thickness
    assert task.sim.handles_self_collision and task.sim.proximity_enabled
    # the cloth rests just under one repulsion thickness above the table top (z = 0)
    assert 0.99 * r < float(x0[:, 2].min()) == float(x0[:, 2].max()) < r
    corners = x0[task.corners]
    assert torch.allclose(corners[:, :2], torch.tensor([[-0.25, 0.25], [0.25, 0.25]], dtype=f64))
    # every moving vertex's mirror is its reflection across y = 0
    m, mi = x0[task.moving], x0[task.mirror]
    assert torch.allclose(m[:, 0], mi[:, 0]) and torch.allclose(m[:, 1], -mi[:, 1])
    assert bool((m[:, 1] > 0).all()) and task.moving.numel() == task.fixed.numel() == 36
    # the scripted path (zero parameters) ends on the mirror corners, raised by r
    t = task.targets(task.zero_parameters())
    assert t.shape == (10, 2, 3)
    end = corners.clone()
    end[:, 1] *= -1
    end[:, 2] += r
    assert torch.allclose(t[-1], end)
    assert float(t[4, :, 2].min()) > 0.2  # over the top of the semicircle mid-way
    # a folded copy of the cloth (each moving vertex on its target) has zero error
    folded = x0.clone()
    folded[task.moving] = task.mirror_targets(x0)
    assert task.error(folded) == 0.0 and task.error(x0) > 0.5


def test_fold_error_of_known_configurations():
    """The flat cloth: each moving vertex at height z, its target at (x, -y, z + r), so its
    distance is sqrt((2 y)^2 + r^2); a folded copy moved 1 cm along x: 1 cm everywhere."""
    task = FoldTask(resolution=8, num_steps=20, fold_steps=10)
    r, n, size = task.thickness, task.resolution, task.size
    ys = [-size / 2 + j * size / n for j in range(n // 2 + 1, n + 1)]
    flat = sum((n + 1) * ((2 * y) ** 2 + r**2) ** 0.5 for y in ys) / ((n + 1) * len(ys))
    assert task.error(task.x0) == pytest.approx(flat / size, rel=1e-12)
    folded = task.x0.clone()
    folded[task.moving] = task.mirror_targets(task.x0) + torch.tensor([0.01, 0, 0], dtype=f64)
    assert task.error(folded) == pytest.approx(0.01 / size, rel=1e-12)
    # and the loss of that copy: the squared distance over size^2, nothing moving
    loss = task.loss(folded, torch.zeros_like(folded))
    assert float(loss) == pytest.approx((0.01 / size) ** 2, rel=1e-12)


def test_resting_cloth_stays_put():
    task = FoldTask(resolution=8, num_steps=20, fold_steps=10)
    sim = task.sim
    state = sim.reset()
    hold = dc.Control(handle_targets=task.x0[task.corners])
    for _ in range(10):
        state = sim.step(state, hold)
    assert float((state.x - task.x0).norm(dim=1).max()) < 1e-6
    assert float(task.kinetic_energy(state.v)) < 1e-12


def test_scripted_fold_beats_doing_nothing():
    """The semicircle lift (zero parameters) on the --quick task: less than half the error of
    the cloth left flat (which stays put, above), without intersections."""
    fold = _experiment()
    task = FoldTask(resolution=8, num_steps=60, fold_steps=40)
    with torch.no_grad():
        ep = fold.run_episode(task, task.zero_parameters())
    assert ep.error < 0.5 * task.error(task.x0)
    assert ep.intersections_max == 0 and ep.intersection_checks == 6


def test_gradient_against_finite_differences():
    """The loss's gradient through a short fold (taped contact with the table and the cloth)
    against central differences of 1e-6 m (float64), for three parameters. Larger steps
    cross contact events: at 1e-4 m the difference quotient is off by a factor of ten."""
    fold = _experiment()
    task = FoldTask(resolution=4, num_steps=30, fold_steps=20, keyframes=2)
    torch.manual_seed(0)
    p0 = 0.01 * torch.randn(2, 2, 3, dtype=f64)
    p = p0.clone().requires_grad_(True)
    fold.run_episode(task, p, check_every=0).loss.backward()
    h = 1e-6
    for idx in [(0, 0, 1), (1, 1, 2), (0, 1, 0)]:
        e = torch.zeros_like(p0)
        e[idx] = h
        with torch.no_grad():
            lp = float(fold.run_episode(task, p0 + e, check_every=0).loss)
            lm = float(fold.run_episode(task, p0 - e, check_every=0).loss)
        fd = (lp - lm) / (2 * h)
        assert abs(float(p.grad[idx])) > 0.01, idx
        assert float(p.grad[idx]) == pytest.approx(fd, rel=2e-3), idx


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fold")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "fold.py"), "--quick", "--samples", "2",
         "--cma-samples", "2", "--horizon-samples", "2", "--out", str(out)],
        capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_quick_run_writes_everything(quick_run):
    out = quick_run
    for name in ("fold.json", "fold.md", "errors_vs_samples.png", "best_fold_filmstrip.png",
                 "best_fold.gif"):
        assert (out / name).stat().st_size > 0, name
    data = json.loads((out / "fold.json").read_text())
    assert data["complete"] is True
    assert set(data["methods"]) == {"scripted", "ours", "ours_h30", "cmaes"}
    assert data["threads"] == 1 and data["machine"]["cores"] >= 1
    assert data["settings"]["resolution"] == 8 and data["settings"]["num_steps"] == 60
    for name, res in data["methods"].items():
        assert res["samples"] == len(res["curve"]) == (1 if name == "scripted" else 2)
        assert res["intersection_checks"] > 0 and res["intersections_max"] == 0
        assert res["best_error"] == min(r["error"] for r in res["curve"])
    # ours starts from the scripted fold: its first sample is the scripted episode
    assert data["methods"]["ours"]["curve"][0]["error"] == pytest.approx(
        data["methods"]["scripted"]["best_error"], rel=1e-9)
    assert set(data["figures"].values()) == {"errors_vs_samples.png",
                                              "best_fold_filmstrip.png", "best_fold.gif"}
    assert data["goals"]["zero_intersections"] is True
    assert "| ours |" in (out / "fold.md").read_text()


def test_half_start():
    """The fold that goes half-way: at each keyframe the corners are half the way from their
    start to the semicircle's point, so they end on the fold line; an unknown start is named."""
    task = FoldTask(resolution=8, num_steps=20, fold_steps=8, keyframes=4)
    assert torch.equal(task.start_parameters("scripted"), task.zero_parameters())
    p = task.start_parameters("half")
    t, base, c = task.targets(p), task.targets(task.zero_parameters()), task.x0[task.corners]
    for k in (1, 3, 5, 7):  # the knots u = 1/4 .. 1
        assert torch.allclose(t[k], c + 0.5 * (base[k] - c), atol=1e-15)
    assert torch.allclose(t[-1, :, 1], torch.zeros(2, dtype=f64), atol=1e-15)
    with pytest.raises(ValueError, match="start must be 'scripted' or 'half', got 'flat'"):
        task.start_parameters("flat")


@pytest.fixture(scope="module")
def jobs_run(tmp_path_factory):
    """--jobs 2: ours (Adam, backtracking) and CMA-ES from the half start, each in its own
    process."""
    out = tmp_path_factory.mktemp("fold_jobs")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "fold.py"), "--quick", "--jobs", "2",
         "--methods", "ours", "cmaes", "--start", "half", "--optimizer", "adam",
         "--backtrack",
         "--samples", "2", "--cma-samples", "2", "--out", str(out)],
        capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_jobs_run_merges_its_parts(jobs_run, quick_run, tmp_path, capsys):
    out = jobs_run
    data = json.loads((out / "fold.json").read_text())
    # --quick adds the truncated gradient (ours_h30), run in ours' process after it
    assert data["complete"] is True and set(data["methods"]) == {"ours", "ours_h30", "cmaes"}
    for name, methods in (("ours", {"ours", "ours_h30"}), ("cmaes", {"cmaes"})):
        part = json.loads((out / "parts" / name / "fold.json").read_text())
        assert set(part["methods"]) == methods and part["settings"]["start"] == "half"
        for m in methods:
            assert part["methods"][m] == data["methods"][m]
            assert data["methods"][m]["samples"] == 2
    for name in ("fold.md", "errors_vs_samples.png", "best_fold_filmstrip.png", "best_fold.gif"):
        assert (out / name).stat().st_size > 0, name
    # ours' first sample is the half start's episode; the merge re-simulates the best one
    exp = _experiment()
    task = FoldTask(resolution=8, num_steps=60, fold_steps=40)
    with torch.no_grad():
        first = exp.run_episode(task, task.start_parameters("half"))
    assert data["methods"]["ours"]["curve"][0]["error"] == pytest.approx(100 * first.error,
                                                                         rel=1e-12)
    best = min(data["methods"].values(), key=lambda r: r["best_error"])
    assert data["best_fold"]["error"] == pytest.approx(best["best_error"], rel=1e-12)
    # --merge of the parts again gives the same methods; runs of another task do not merge
    again = exp.main(["--merge", str(out / "parts" / "ours"), str(out / "parts" / "cmaes"),
                      "--out", str(tmp_path / "merged")])
    assert again["methods"] == data["methods"]
    with pytest.raises(SystemExit, match="ran another task \\(start differ"):
        exp.main(["--merge", str(quick_run), str(out / "parts" / "cmaes"),
                  "--out", str(tmp_path / "bad")])
    with pytest.raises(SystemExit, match="cannot read"):
        exp.main(["--merge", str(tmp_path / "none"), "--out", str(tmp_path / "bad")])
    capsys.readouterr()


def test_goals_compare_samples_to_the_same_error():
    """goals(): ours' samples to 2% against CMA-ES's (a CMA-ES run that never got there needs
    more than its budget), and ours' samples to the best error CMA-ES reached."""
    def method(errors):
        first = next((i + 1 for i, e in enumerate(errors) if e <= 2.0), None)
        best = min(range(len(errors)), key=errors.__getitem__)
        return {"samples_to_2pct": first, "samples": len(errors), "best_error": errors[best],
                "samples_to_best": best + 1, "intersections_max": 0,
                "curve": [{"sample": i + 1, "error": e} for i, e in enumerate(errors)]}

    g = _experiment().goals({"ours": method([40.0, 20.0, 9.0, 1.5]),
                             "cmaes": method([40.0, 35.0, 12.0, 30.0, 9.5, 8.0])})
    assert g["ours_samples_to_2pct"] == 4 and g["ours_within_100"]
    assert g["cmaes_samples_to_2pct"] is None and g["ratio_at_least"] == 7 / 4
    assert not g["ratio_3x"]
    assert g["cmaes_best_error"] == 8.0 and g["cmaes_samples_to_best"] == 6
    assert g["ours_samples_to_cmaes_best"] == 4 and g["ratio_at_cmaes_best"] == 1.5
    g = _experiment().goals({"ours": method([40.0, 30.0]), "cmaes": method([40.0, 9.0])})
    assert g["ours_samples_to_cmaes_best"] is None and g["ratio_at_cmaes_best"] is None
    assert g["ours_samples_to_2pct"] is None and not g["ratio_3x"]


def test_start_point_offsets_by_the_seed():
    """--perturb: the start plus a normal offset drawn with the seed (the same for a seed,
    another for another seed; none without --perturb)."""
    exp, task = _experiment(), FoldTask(resolution=8, num_steps=20, fold_steps=8)
    assert torch.equal(exp.start_point(task, "half"), task.start_parameters("half"))
    a, b = exp.start_point(task, perturb=1e-3, seed=3), exp.start_point(task, perturb=1e-3,
                                                                          seed=4)
    assert torch.equal(a, exp.start_point(task, perturb=1e-3, seed=3)) and not torch.equal(a, b)
    assert 2e-4 < float(a.std()) < 5e-3 and a.shape == task.zero_parameters().shape


@pytest.fixture(scope="module")
def seeds_run(tmp_path_factory):
    """--seeds 0 1, two processes, the target set high enough that a run stops early."""
    out = tmp_path_factory.mktemp("fold_seeds")
    cmd = [sys.executable, str(ROOT / "experiments" / "fold.py"), "--quick", "--seeds", "0",
           "1", "--jobs", "2", "--stop-at", "30", "--samples", "2", "--cma-samples", "2",
           "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    return out, cmd


def test_seeds_run_gives_the_samples_to_the_target_per_seed(seeds_run):
    out, cmd = seeds_run
    data = json.loads((out / "fold_seeds.json").read_text())
    assert data["complete"] is True and data["settings"]["seeds"] == [0, 1]
    assert data["settings"]["perturb"] == 1e-3 and data["settings"]["stop_at"] == 30
    exp, task = _experiment(), FoldTask(resolution=8, num_steps=60, fold_steps=40)
    for name in ("ours", "cmaes"):
        m = data["methods"][name]
        assert set(m["seeds"]) == {"0", "1"} and m["budget"] == 2
        for seed, e in m["seeds"].items():
            run = json.loads((out / "seeds" / f"{name}_{seed}" / "fold.json").read_text())
            curve = run["methods"][name]["curve"]
            errors = [c["error"] for c in curve]
            to = next((i + 1 for i, v in enumerate(errors) if v <= 30), None)
            assert e["samples_to_target"] == to and e["samples"] == len(curve)
            # a run stops at the target: nothing after the first sample under it
            assert to is None or len(curve) == to
            assert e["best_error"] == min(errors) and e["intersections_max"] == 0
        reached = [e["samples_to_target"] for e in m["seeds"].values()]
        if None not in reached:
            assert m["median_samples_to_target"] == sum(reached) / 2
    # ours' first sample of a seed is the start plus that seed's offset
    with torch.no_grad():
        first = exp.run_episode(task, exp.start_point(task, perturb=1e-3, seed=1))
    assert data["methods"]["ours"]["seeds"]["1"]["first_error"] == pytest.approx(
        100 * first.error, rel=1e-12)
    g = data["goals"]
    assert g["target"] == 30 and g["zero_intersections"] is True
    assert "| CMA-ES | 2 |" in (out / "fold_seeds.md").read_text()


def test_seeds_resume_keeps_finished_runs(seeds_run, tmp_path):
    """--resume keeps the runs of the same settings and reruns a missing one; a run of other
    settings is not kept."""
    import shutil

    out, cmd = seeds_run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shutil.rmtree(copy / "seeds" / "cmaes_1")
    before = json.loads((out / "fold_seeds.json").read_text())
    args = [*cmd[2:-1], str(copy), "--resume"]
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "fold.py"), *args],
                          capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("kept from") == 3 and "cmaes, seed 1 ->" in proc.stdout
    after = json.loads((copy / "fold_seeds.json").read_text())
    for name in ("ours", "cmaes"):  # the rerun seed gives the same figures (its time aside)
        for seed, e in before["methods"][name]["seeds"].items():
            again = after["methods"][name]["seeds"][seed]
            assert {k: v for k, v in again.items() if k != "wall_time"} == {
                k: v for k, v in e.items() if k != "wall_time"}
    # another target: not kept (one method and seed, so that one run is redone)
    other = ["--quick", "--seeds", "0", "--methods", "cmaes", "--stop-at", "25", "--samples",
             "2", "--cma-samples", "2", "--out", str(copy), "--resume"]
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "fold.py"), *other],
                          capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "kept from" not in proc.stdout and "cmaes, seed 0 ->" in proc.stdout


def test_seeds_summary_medians():
    """The median over the seeds counts a seed that never got there as more than any number;
    the ratio of medians counts a CMA-ES median not reached as its budget plus one."""
    exp = _experiment()

    def entry(*to):
        return {"budget": 20, "seeds": {str(i): {"samples_to_target": t, "best_error": 1.0,
                                                 "intersections_max": 0}
                                        for i, t in enumerate(to)}}

    methods = {"ours": entry(3, 2, 4, None, 3), "cmaes": entry(9, None, None, 12, 1)}
    g = exp.seeds_summary(methods, 2.0)
    assert methods["ours"]["median_samples_to_target"] == 3
    assert methods["ours"]["min_samples_to_target"] == 2
    assert methods["ours"]["max_samples_to_target"] is None  # one seed did not get there
    assert methods["cmaes"]["median_samples_to_target"] == 12
    assert g["ratio_of_medians_at_least"] == 4 and g["ratio_3x"] and g["ours_within_100"]
    methods = {"ours": entry(3, 2, 4, 5), "cmaes": entry(None, None, 5, None)}
    g = exp.seeds_summary(methods, 2.0)
    assert methods["ours"]["median_samples_to_target"] == 3.5
    assert methods["cmaes"]["median_samples_to_target"] is None
    assert g["ratio_of_medians_at_least"] == 21 / 3.5 and g["ratio_3x"]
    methods = {"ours": entry(None, None, 1), "cmaes": entry(2, 2, 2)}
    g = exp.seeds_summary(methods, 2.0)
    assert g["ours_median_samples"] is None and not g["ratio_3x"] and not g["ours_within_100"]


@pytest.mark.parametrize("args, message", [
    (["--resolution", "7"], "--resolution must be even"),
    (["--steps", "50", "--fold-steps", "60"], "must not exceed --steps"),
    (["--steps", "50", "--fold-steps", "40", "--horizons", "50"], "--horizons must be below"),
    (["--samples", "0"], "samples"),
    (["--seeds", "1", "1"], "--seeds repeats a seed"),
    (["--seeds", "1", "--methods", "scripted"], "--seeds runs ours and CMA-ES"),
    (["--seeds", "1", "--horizons", "30"], "--seeds runs ours and CMA-ES"),
    (["--resume"], "--resume continues a --seeds run"),
    (["--perturb", "-1"], "perturb"),
])
def test_bad_arguments(args, message, tmp_path, capsys):
    """Clear errors before anything runs: argparse's for a bad number, the experiment's for
    settings that do not fit together."""
    with pytest.raises(SystemExit) as exit_:
        _experiment().main([*args, "--out", str(tmp_path)])
    assert message in str(exit_.value.code) + capsys.readouterr().err


def test_filmstrip_side_views(tmp_path):
    """diffcloth.viz draws the side view along x (the throw's) or y (the fold's), nothing else."""
    from diffcloth import viz

    pytest.importorskip("matplotlib")
    task = FoldTask(resolution=4, num_steps=4, fold_steps=2)
    frames = [task.x0, task.x0 + 0.01]
    for side in ("x", "y"):
        path = viz.save_filmstrip(tmp_path / f"{side}.png", task.sim, frames, [0, 1],
                                  torch.stack([f.mean(0) for f in frames]), 0.04, side=side,
                                  headroom=0.3)
        assert path.stat().st_size > 0
    with pytest.raises(ValueError, match="side must be one of"):
        viz.save_side_gif(tmp_path / "z.gif", task.sim, frames, 0.04, side="z")
