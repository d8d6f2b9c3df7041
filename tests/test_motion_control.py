"""The basket throw (paper, Table 3): the scene, the corner forces, the point-mass plan, the
gradient of the throw loss against finite differences, and the --quick experiment."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from summary import record

from diffcloth import Material
from diffcloth.control import (
    METHODS,
    ForceParameters,
    TrustRegion,
    optimize_trust_region,
    perturbed,
    point_mass_curvature,
    point_mass_forces,
    point_mass_interval_forces,
    run_ours,
)
from diffcloth.control.optimizer import _Point, _proposal, trust_region_update
from diffcloth.control.ppo import run_ppo
from diffcloth.envs.basket_throw import (
    BASKET_BOTTOM,
    ThrowTask,
    build_scene,
    corner_forces,
    corner_nodes,
    throw_error,
    throw_loss,
)

ROOT = Path(__file__).resolve().parents[1]
f64 = torch.float64


SCRIPT = ROOT / "experiments" / "motion_control.py"


def _script(*args):
    """Runs the experiment's script with ``args`` (one torch thread)."""
    subprocess.run([sys.executable, str(SCRIPT), *args], check=True, cwd=ROOT)


def test_scene_facts():
    scene = build_scene()
    assert scene.dt == pytest.approx(0.01) and scene.frame_steps == 4
    assert scene.self_collision and scene.proximity and "collisions" not in scene.disable
    assert float(scene.wind.density) == 0.0
    mat = scene.cloths[0].material
    assert mat.thicken == 2
    assert torch.equal(mat.density, Material.preset("gray-interlock").density)
    task = ThrowTask()
    x = task.sim.model.x0
    assert x.shape == (81, 3)
    lo, hi = x.min(0).values, x.max(0).values
    assert torch.allclose(lo, torch.tensor([-3.7, -0.35, 2.0], dtype=f64))
    assert torch.allclose(hi, torch.tensor([-3.0, 0.35, 2.0], dtype=f64))
    # the rest shape is the 0.7 m square: 8.75 cm cells
    assert task.total_mass == pytest.approx(0.187 * 2 * 0.49)
    corners = x[corner_nodes()]
    assert {(round(float(a), 6), round(float(b), 6)) for a, b in corners[:, :2]} == {
        (-3.0, -0.35), (-3.7, -0.35), (-3.0, 0.35), (-3.7, 0.35)}
    table, wall, basket = (task.sim.obstacle_positions(0.0)[a:b] for a, b in
                           ((0, 8), (8, 16), (16, 24)))
    assert float(table[:, 2].max()) == pytest.approx(2.0 - 5e-3)
    assert float(table[:, 0].min()) < -3.7 and float(table[:, 0].max()) > -3.0
    assert float(wall[:, 0].mean()) == pytest.approx(-0.56)
    assert torch.allclose(wall[:, 1:].min(0).values, torch.tensor([-0.62, 0.6], dtype=f64))
    assert torch.allclose(wall[:, 1:].max(0).values, torch.tensor([0.62, 1.83], dtype=f64))
    assert torch.allclose(basket.min(0).values, torch.tensor([-0.49, -0.49, -0.7], dtype=f64))
    assert torch.allclose(basket.max(0).values, torch.tensor([0.49, 0.49, 0.7], dtype=f64))
    assert len(task.sim.intersections(task.sim.reset())) == 0


def test_corner_forces_and_loss():
    u = torch.arange(36, dtype=f64).reshape(3, 4, 3)
    corners = corner_nodes()
    F = corner_forces(u, corners, 81, num_steps=350, interval_steps=100)
    assert F.shape == (350, 81, 3)
    assert torch.equal(F[0, corners], u[0]) and torch.equal(F[199, corners], u[1])
    assert torch.equal(F[299, corners], u[2]) and not F[300:].any()
    others = torch.ones(81, dtype=torch.bool)
    others[corners] = False
    assert not F[:, others].any()
    x = torch.zeros(81, 3, dtype=f64) + torch.tensor(BASKET_BOTTOM, dtype=f64)
    m = torch.rand(81, dtype=f64) + 0.5
    assert float(throw_loss(x, m)) < 1e-30
    x[:, 0] += 0.35
    assert float(throw_loss(x, m)) == pytest.approx(0.5 * 0.35**2)
    assert throw_error(x, m) == pytest.approx(0.5)


def test_point_mass_plans_reach_the_goal():
    """Integrated on the point-mass model, both plans end at the goal (at the end of the
    episode, or at rest at the end of the control window)."""
    task = ThrowTask(num_steps=120, interval_steps=20)
    g = task.scene.gravity
    for arrival in ("end", "window"):
        F = point_mass_forces(task, arrival)
        assert F.shape == (60, 3)
        x = task.centre_of_mass(task.sim.model.x0)
        v = torch.zeros(3, dtype=f64)
        peak = 0.0
        for k in range(task.num_steps if arrival == "end" else 60):
            a = g + (F[k] / task.total_mass if k < 60 else 0)
            v = v + task.sim.dt * a
            x = x + task.sim.dt * v
            peak = max(peak, float(v.norm()))
        assert torch.allclose(x, task.goal, atol=1e-9), arrival
        if arrival == "window":  # nearly at rest (the law is continuous, the steps are not)
            assert float(v.norm()) < 0.2 * peak


def test_throw_gradient_matches_finite_differences():
    """d(throw loss)/d(corner forces) over 30 steps (three 10-step intervals) against central
    differences: the corners lift the cloth off the table, the cloth-table repulsion pairs
    fall from 93 to 13 over the steps, the same sequence in every perturbed run."""
    task = ThrowTask(num_steps=30, interval_steps=10)
    u0 = torch.zeros(3, 4, 3, dtype=f64)
    u0[..., 0], u0[..., 2] = 0.02, 0.3

    def run(u):
        s, contacts = task.sim.reset(), []
        F = task.forces(u)
        for k in range(task.num_steps):
            s = task.sim.step(s, F[k])
            contacts.append((s.status.proximity, s.status.impacts))
        return task.loss(s.x), contacts

    u = u0.clone().requires_grad_(True)
    loss, contacts = run(u)
    loss.backward()
    assert contacts[0][0] > 50 and 0 < contacts[-1][0] < contacts[0][0]
    eps = 1e-7
    fd = torch.zeros(36, dtype=f64)
    with torch.no_grad():
        for i in range(36):
            d = torch.zeros(36, dtype=f64)
            d[i] = eps
            lp, cp = run(u0 + d.reshape(3, 4, 3))
            lm, cm = run(u0 - d.reshape(3, 4, 3))
            assert cp == contacts and cm == contacts  # the contact set does not change
            fd[i] = (lp - lm) / (2 * eps)
    g = u.grad.reshape(-1)
    rel = float((g - fd).abs().max() / g.abs().max())
    record("finite differences", f"throw loss, 30 steps, 36 corner forces: max error "
                                 f"{rel:.2e} of the largest gradient")
    assert rel < 1e-3


@pytest.mark.slow
def test_point_mass_interval_plan_reaches_the_goal():
    """The start of ours: one force per control interval, integrated on the point-mass model
    with the simulator's semi-implicit Euler, ends at the goal; a quarter on each corner."""
    task = ThrowTask(num_steps=120, interval_steps=20)
    u = point_mass_interval_forces(task)
    assert u.shape == (3, 4, 3)
    assert torch.equal(u[:, 0], u[:, 3])
    x = task.centre_of_mass(task.sim.model.x0)
    v = torch.zeros(3, dtype=f64)
    for k in range(task.num_steps):
        force = u[k // 20].sum(0) if k < 60 else torch.zeros(3, dtype=f64)
        v = v + task.sim.dt * (task.scene.gravity + force / task.total_mass)
        x = x + task.sim.dt * v
    assert torch.allclose(x, task.goal, atol=1e-9)
    with pytest.raises(ValueError, match="start must be one of"):
        run_ours(task, 1, 0.01, 1.0, start="zero")


@pytest.mark.parametrize("subprocesses", [False, True], ids=["vector-env", "subprocesses"])
def test_ppo_records_every_episode(subprocesses, tmp_path, monkeypatch):
    """PPO's environments as one vector environment (diffcloth.envs.sb3_vec_env), or each in
    its own process: 3 of them, at least 8 episodes of 40 simulator steps, each recorded; the
    run leaves no logger folder in the temporary directory (SB3's default logger makes one
    there)."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    task = ThrowTask(num_steps=40, interval_steps=10)
    res, rec = run_ppo(task, 8, 0, 1.0, envs=3, subprocesses=subprocesses)
    assert not list(tmp_path.glob("SB3-*"))  # (multiprocessing keeps its own pymp-* there)
    assert res["envs"] == 3 and res["episodes"] >= 8 and res["subprocesses"] == subprocesses
    assert res["episodes"] == len(res["curve"]) and res["simulator_steps"] == 40 * res["episodes"]
    assert res["intersection_checks"] == 4 * res["episodes"]  # every 10 steps, in each env
    assert res["best_error"] == min(r["error"] for r in res["curve"])
    best = rec.best
    assert best.corner_forces.shape == (3 * 10, 4, 3)
    assert float(best.corner_forces.abs().max()) <= 1.0  # the actions, clipped, times 1 N
    assert torch.allclose(torch.tensor(best.com, dtype=f64), task.centre_of_mass(best.final_x))
    assert task.error(best.final_x) == pytest.approx(best.error)
    for envs in (0, 1.5):
        with pytest.raises(ValueError, match="envs must be a positive integer"):
            run_ppo(task, 8, 0, 1.0, envs=envs)


def _point_mass_landing(task, u):
    """The centre of mass at the end of the episode on the point-mass model: the corner
    forces ``u`` ``(K, 4, 3)`` summed, one per interval, integrated with the simulator's
    semi-implicit Euler (v += dt a, x += dt v)."""
    x = task.centre_of_mass(task.sim.model.x0)
    v = torch.zeros(3, dtype=f64)
    n = task.interval_steps
    for k in range(task.num_steps):
        force = u[k // n].sum(0) if k < task.intervals * n else torch.zeros(3, dtype=f64)
        v = v + task.sim.dt * (task.scene.gravity + force / task.total_mass)
        x = x + task.sim.dt * v
    return x


def test_point_mass_curvature_is_the_landing_jacobian():
    """a^2 of :func:`point_mass_curvature`: the landing's Jacobian A (3 x 12 K, from finite
    differences of the integrated point mass) has A A^T = a^2 I, so the Gauss-Newton Hessian
    of |c - goal|^2 / 2 along any gradient g = A^T r is a^2."""
    for steps, interval in ((120, 20), (700, 100)):
        task = ThrowTask(num_steps=steps, interval_steps=interval)
        a2 = point_mass_curvature(task)
        u0 = point_mass_interval_forces(task)
        eps = 1e-3
        cols = []
        for i in range(u0.numel()):
            d = torch.zeros(u0.numel(), dtype=f64)
            d[i] = eps
            d = d.reshape(u0.shape)
            cols.append((_point_mass_landing(task, u0 + d) - _point_mass_landing(task, u0 - d))
                        / (2 * eps))
        A = torch.stack(cols, 1)
        assert torch.allclose(A @ A.T, a2 * torch.eye(3, dtype=f64), rtol=1e-8, atol=0), steps
    assert point_mass_curvature(ThrowTask()) == pytest.approx(11066.513258, rel=1e-9)


def test_trust_region_update_rules():
    tr = TrustRegion()
    # a good step that reached the radius: accepted, the radius doubles (up to the largest)
    r, rho, acc = trust_region_update(tr, 0.02, 0.02, predicted=1.0, current=2.0, loss=1.1)
    assert acc and rho == pytest.approx(0.9) and r == pytest.approx(0.04)
    r, _, _ = trust_region_update(tr, 0.05, 0.05, 1.0, 2.0, 1.0)
    assert r == pytest.approx(tr.max_radius)
    # a good step shorter than the radius: the radius stays
    r, _, acc = trust_region_update(tr, 0.02, 0.01, 1.0, 2.0, 1.0)
    assert acc and r == pytest.approx(0.02)
    # a middling step: accepted, the radius stays
    r, rho, acc = trust_region_update(tr, 0.02, 0.02, 1.0, 2.0, 1.5)
    assert acc and rho == pytest.approx(0.5) and r == pytest.approx(0.02)
    # a little better than the current point but much less than predicted: accepted, shrinks
    r, rho, acc = trust_region_update(tr, 0.02, 0.02, 1.0, 2.0, 1.9)
    assert acc and rho == pytest.approx(0.1) and r == pytest.approx(0.005)
    # worse: rejected, the radius falls to a quarter of the step, not below the smallest
    r, rho, acc = trust_region_update(tr, 0.02, 0.012, 1.0, 2.0, 3.0)
    assert not acc and rho == pytest.approx(-1.0) and r == pytest.approx(0.003)
    r, _, acc = trust_region_update(tr, 2e-4, 2e-4, 1.0, 2.0, 3.0)
    assert not acc and r == pytest.approx(tr.min_radius)
    # worse at the smallest radius: stepped from all the same
    r, _, acc = trust_region_update(tr, tr.min_radius, tr.min_radius, 1.0, 2.0, 3.0)
    assert acc and r == pytest.approx(tr.min_radius)
    # nothing predicted: a failure
    r, rho, acc = trust_region_update(tr, 0.02, 0.02, 0.0, 2.0, 1.0)
    assert rho is None and acc and r == pytest.approx(0.005)


def test_trust_region_proposal_on_a_quadratic():
    """On the point-mass model's own quadratic |A u - r|^2 / 2 the proposal is its Newton
    step (the minimizer, one step) inside the radius and the Cauchy-like cut outside it; the
    predicted decrease is the model's exact one."""
    tr = TrustRegion()
    a2 = 4.0
    A = torch.tensor([[1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 1.0, -1.0], [1.0, 1.0, -1.0, -1.0]],
                     dtype=f64)  # A A^T = 4 I
    r = torch.tensor([0.3, -0.1, 0.2], dtype=f64)
    u = torch.zeros(4, dtype=f64)

    def loss(u):
        return 0.5 * float(((A @ u - r) ** 2).sum())

    g = A.T @ (A @ u - r)
    point = _Point([u], loss(u), g, float(r.norm()))
    p, pn, predicted = _proposal(point, a2, 1.0, tr)
    assert loss(u + p) == pytest.approx(0.0, abs=1e-15)
    assert predicted == pytest.approx(loss(u) - loss(u + p))
    p, pn, predicted = _proposal(point, a2, 0.01, tr)
    assert pn == pytest.approx(0.01) and float(p.norm()) == pytest.approx(0.01)
    assert predicted == pytest.approx(loss(u) - loss(u + p))
    assert float((p * g).sum()) < 0
    # the relative clip caps a spiking gradient at the model's norm a |r|
    spike = _Point([u], loss(u), 1e6 * g, float(r.norm()))
    p, pn, _ = _proposal(spike, a2, 1.0, TrustRegion(relative_clip=1.0))
    assert pn == pytest.approx(float(r.norm()) / 2.0)


def test_trust_region_on_a_short_throw():
    """Six samples of a 40-step throw: the current point's loss never rises (no step at the
    smallest radius), a rejected trial puts the forces back, the radius stays in its bounds,
    and the target stops the run."""
    task = ThrowTask(num_steps=40, interval_steps=10)
    u0 = perturbed(point_mass_interval_forces(task), 3)
    assert not torch.equal(u0, point_mass_interval_forces(task))
    assert torch.equal(perturbed(u0, 0), u0)
    par = ForceParameters(task, u0)
    tr = TrustRegion()
    rec = optimize_trust_region(task, "ours", par, 6, tr, log=lambda s: None)
    rows = rec.curve
    assert len(rows) == 6 and rows[0]["accepted"]
    current = rows[0]["error"]
    for row in rows[1:]:
        assert tr.min_radius <= row["radius"] <= tr.max_radius
        assert row["step"] <= row["radius"] * (1 + 1e-9)
        if row["accepted"]:
            assert row["error"] < current or row["step"] <= tr.min_radius * (1 + 1e-9)
            current = row["error"]
    assert min(r["error"] for r in rows[1:]) < rows[0]["error"]
    stop = rows[0]["error"] + 1e-9
    rec = optimize_trust_region(task, "ours", ForceParameters(task, u0), 6, tr,
                                log=lambda s: None, target=stop)
    assert len(rec.curve) == 1 and rec.samples_to(stop) == 1


def test_seed_runs_write_samples_to_target(tmp_path):
    _script("--quick", "--methods", "ours", "ours_fc", "--seeds", "0", "1", "--samples", "3",
            "--target-ours", "1e9", "--target-fc", "0", "--out", str(tmp_path))
    data = json.loads((tmp_path / "motion_control_seeds.json").read_text())
    assert {"settings", "machine", "threads", "methods", "wall_time"} <= set(data)
    assert data["threads"] == 1 and data["settings"]["seeds"] == [0, 1]
    ours, fc = data["methods"]["ours"], data["methods"]["ours_fc"]
    assert set(ours["seeds"]) == {"0", "1"} == set(fc["seeds"])
    # any error is at or below 1e9 %: ours stops at its first sample; no error is 0 %
    assert ours["samples_to_target"] == {"0": 1, "1": 1} and ours["median_samples_to_target"] == 1
    for run in ours["seeds"].values():
        assert run["samples"] == 1 and run["optimizer"] == "trust_region"
    for entry in (ours, fc):
        assert entry["seeds"]["0"]["start_noise"] == 0
        assert entry["seeds"]["1"]["start_noise"] == 0.01
    assert ours["seeds"]["0"]["curve"][0]["error"] != ours["seeds"]["1"]["curve"][0]["error"]
    assert fc["samples_to_target"] == {"0": None, "1": None}
    assert fc["median_samples_to_target"] is None
    assert all(len(r["curve"]) == 3 for r in fc["seeds"].values())
    table = (tmp_path / "motion_control_seeds.md").read_text()
    assert "| ours | trust_region | 1e+09 | 3 | 0: 1, 1: 1 | 1 |" in table
    assert "0: >3, 1: >3 | >3 |" in table


@pytest.mark.slow
def test_quick_experiment_end_to_end(tmp_path):
    _script("--quick", "--out", str(tmp_path))
    data = json.loads((tmp_path / "motion_control.json").read_text())
    assert {"settings", "machine", "wall_time", "memory", "methods", "paper", "best_throw",
            "figures"} <= set(data)
    assert data["settings"]["quick"] is True
    assert {"rss_after_forward_mb", "peak_rss_mb", "keep_factors"} <= set(data["memory"])
    # every method but ppo_rllib, which runs only when named (tests/test_distributed.py)
    assert set(data["methods"]) == set(METHODS) - {"ppo_rllib"}
    keys = {"best_error", "samples_to_best", "first_in_basket", "samples", "wall_time",
            "seconds_per_step_forward", "seconds_per_step_forward_backward", "fallback_steps",
            "fallback_zones", "bounded_zones", "intersections_max", "intersection_checks",
            "checks_intersected", "curve", "best_corner_forces", "best_final_com"}
    for name, res in data["methods"].items():
        assert keys <= set(res), name
        assert res["seconds_per_step_forward"] > 0
        assert res["intersection_checks"] > 0
        assert res["best_error"] == min(r["error"] for r in res["curve"])
        for row in res["curve"]:
            assert {"sample", "error", "best", "wall"} <= set(row)
    for name in ("ours", "ours_fc"):
        res = data["methods"][name]
        assert res["seconds_per_step_forward_backward"] > res["seconds_per_step_forward"]
        errors = [r["error"] for r in res["curve"]]
        assert min(errors[1:]) < errors[0], name  # the loss falls
    assert data["methods"]["ppo"]["episodes"] == len(data["methods"]["ppo"]["curve"])
    assert "variant_window_arrival" in data["methods"]["point_mass"]
    best = data["best_throw"]
    for key in ("filmstrip", "gif", "animation_3d"):
        assert (tmp_path / best[key]).stat().st_size > 0
    assert (tmp_path / "errors_vs_samples.png").stat().st_size > 0
    frames = sorted((tmp_path / "best_throw_frames").glob("frame_*.obj"))
    assert len(frames) == best["frames"] == 51
    assert (tmp_path / "motion_control.md").read_text().count("|") > 20
    # --merge: one table and one plot of the methods of several runs
    _script("--merge", str(tmp_path / "motion_control.json"),
            str(tmp_path / "motion_control.json"), "--out", str(tmp_path / "m"))
    merged = json.loads((tmp_path / "m" / "motion_control.json").read_text())
    assert set(merged["methods"]) == set(data["methods"])
    assert merged["best_throw"]["folder"] == str(tmp_path)
    assert (tmp_path / "m" / "errors_vs_samples.png").stat().st_size > 0
