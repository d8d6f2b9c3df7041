"""benchmarks/bench_peers.py: its tiniest run without Newton installed writes diffcloth's rows
and marks the peers skipped; the material conversion gives each peer diffcloth's small-strain
energies (no timing assertions)."""

import json
import math

import numpy as np
import pytest
import torch

import diffcloth as dc
from scripts import load_script

bench = load_script("benchmarks", "bench_peers")


def test_quick_run_without_peers_writes_diffcloth_rows(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "available_peers", lambda: "newton is not installed")
    bench.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_peers.json").read_text())
    assert data["skipped"] == {p: "newton is not installed" for p in bench.PEERS}
    assert {(r["scene"], r["solver"]) for r in data["rows"]} == {
        ("hanging", "diffcloth"), ("sphere", "diffcloth")}
    for r in data["rows"]:
        assert r["median_ms"] > 0 and r["stable"] and 1.0 <= r["max_stretch"] < 1.15
    (grad,) = data["gradient"]
    assert grad["solver"] == "diffcloth" and grad["gradient_norm"] > 0
    assert data["machine"]["torch_threads"] == 1 and data["scans"] == {}
    assert "E h" in data["material_derivation"] and "finite" in data["stability_criterion"]
    assert "skipping semi_implicit, xpbd, style3d, vbd" in capsys.readouterr().out


def test_merge_joins_runs_and_refuses_mismatched_ones(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "available_peers", lambda: "newton is not installed")
    for name in ("a", "b"):
        bench.main(["--quick", "--no-sphere", "--out", str(tmp_path / name)])
    runs = [tmp_path / n / "bench_peers.json" for n in ("a", "b")]
    bench.main(["--merge", *map(str, runs), "--out", str(tmp_path / "m")])
    merged = json.loads((tmp_path / "m" / "bench_peers.json").read_text())
    assert [r["command"] for r in merged["runs"]] == [
        f"python benchmarks/bench_peers.py --quick --no-sphere --out {tmp_path / n}"
        for n in ("a", "b")]
    assert [r["run"] for r in merged["rows"]] == [0, 1]
    assert [r["run"] for r in merged["gradient"]] == [0, 1]
    assert merged["material"] == json.loads(runs[0].read_text())["material"]
    bad = json.loads(runs[1].read_text())
    bad["preset"] = "other"
    runs[1].write_text(json.dumps(bad))
    with pytest.raises(SystemExit):
        bench.main(["--merge", *map(str, runs), "--out", str(tmp_path / "m")])
    assert "its preset differ" in capsys.readouterr().err


def test_membrane_fit_recovers_an_isotropic_table():
    mu, lam = 10.0, 5.0
    table = np.zeros((6, 4))
    table[0] = [mu + lam / 2, lam / 2, mu + lam / 2, 2 * mu]  # c11, c12, c22, c33
    fit = bench.membrane_fit(table)
    assert fit["mu"] == pytest.approx(mu) and fit["lambda"] == pytest.approx(lam)
    assert fit["poisson"] == pytest.approx(0.2)  # lambda / (2 mu + lambda)
    assert fit["E_h"] == pytest.approx(2 * mu * (1 + 0.2))  # E h = 2 mu (1 + nu)


def test_membrane_fit_with_negative_coupling_keeps_lambda_zero():
    table = np.zeros((6, 4))
    table[0] = [16.6, -14.7, 34.5, 36.9]  # gray-interlock's zero-strain row
    fit = bench.membrane_fit(table)
    assert fit["lambda"] == 0.0 and fit["poisson"] == 0.0
    assert fit["mu"] == pytest.approx((16.6 + 34.5 + 2 * 36.9) / 6)
    with pytest.raises(ValueError, match="shear modulus"):
        bench.membrane_fit(-np.ones((6, 4)))


def test_style3d_bending_matches_the_table_in_each_direction():
    params = bench.peer_parameters(dc.Material.preset(bench.PRESET))
    a0, a1, a2 = params["style3d"]["edge_aniso_ke"]
    for angle, ke in zip((0.0, 45.0, 90.0), params["bending_ke_0_45_90"]):
        s, c = math.sin(math.radians(angle)), math.cos(math.radians(angle))
        edge_ke = a0 * s**12 + a1 * c**12 + a2 * 4 * s**2 * c**2  # Style3D's per-edge stiffness
        assert 12 * edge_ke == pytest.approx(ke)


def test_hinge_stiffness_gives_diffcloth_hinge_energy():
    ke, l, s = 3e-5, 0.1, 0.01  # an axis edge of a 0.1 m grid: two triangles of 0.005 m^2
    target = ke * l**2 / (8 * s)  # diffcloth's energy over theta^2
    assert bench.hinge_stiffness("vbd", ke, l, s) * l / 2 == pytest.approx(target)
    assert bench.hinge_stiffness("semi_implicit", ke, l, s) * l * s / 2 == pytest.approx(target)
    assert bench.hinge_stiffness("xpbd", ke, l, s) * s / 2 == pytest.approx(target)
    with pytest.raises(ValueError, match="style3d"):
        bench.hinge_stiffness("style3d", ke, l, s)


def _spring_energy(mesh, params, x):
    uv = mesh.uv.numpy()
    total = 0.0
    for i, j in mesh.edges.numpy():
        du, dv = np.abs(uv[i] - uv[j])
        kind = "diagonal" if du > 1e-12 and dv > 1e-12 else "warp" if du > 0 else "weft"
        k = params["xpbd"][f"spring_ke_{kind}"]
        total += 0.5 * k * (np.linalg.norm(x[i] - x[j]) - np.linalg.norm(uv[i] - uv[j])) ** 2
    return total


@pytest.mark.parametrize("strain", ["warp", "weft", "shear"])
def test_xpbd_springs_store_diffcloth_membrane_energy(strain):
    material = dc.Material.preset(bench.PRESET)
    params = bench.peer_parameters(material)
    c = params["table_row0"]
    mesh = dc.grid(32, 32, size=1.0)
    uv, e = mesh.uv.numpy(), 1e-3
    deform = {"warp": ([[1 + e, 0], [0, 1]], c["c11"] * e**2),
              "weft": ([[1, 0], [0, 1 + e]], c["c22"] * e**2),
              "shear": ([[1, e], [0, 1]], c["c33"] * (e / 2) ** 2)}  # G01 = e / 2
    f, energy = deform[strain]
    x = uv @ np.array(f, dtype=float).T
    # the boundary edges belong to one cell only: 1/32 of the lattice is missing there
    assert _spring_energy(mesh, params, x) == pytest.approx(energy, rel=0.05)
    assert torch.is_tensor(material.density)


def test_checker_leaves_out_the_pins_and_catches_stretch_energy_and_nan():
    x0 = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    edges, masses, rest = [[0, 1], [1, 2]], np.ones(3), np.zeros((3, 3))
    pulled = x0 + [[-0.5, 0, 0], [0, 0, 0], [0, 0, 0]]  # the edge at pinned vertex 0 at 1.5x
    check = bench.Checker(x0, edges, masses, 1.15, pinned=[0])
    assert check(pulled, rest) and check.max_stretch == 1.0
    assert not bench.Checker(x0, edges, masses, 1.15)(pulled, rest)
    up = x0 + [0, 0, 0.1]  # 0.1 m higher at rest: m g 0.1 gained, over 0.01 m g L
    check = bench.Checker(x0, edges, masses)
    assert not check(up, rest) and check.max_energy == pytest.approx(0.1)
    check = bench.Checker(x0, edges, masses)
    assert not check(np.full((3, 3), np.nan), rest) and not check(x0, rest)  # stays unstable
