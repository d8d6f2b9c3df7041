"""benchmarks/bench_builds.py: two builds' step benchmarks by turns, here this checkout against
itself on a tiny cloth; the JSON it promises and its refusals (no timing assertions)."""

import json

import pytest

from scripts import ROOT, load_script


def test_this_checkout_against_itself_writes_both_builds_per_round(tmp_path, capsys):
    bench = load_script("benchmarks", "bench_builds")
    payload = bench.main(["--baseline", str(ROOT), "--sizes", "4", "--steps", "2", "--repeats",
                          "1", "--rounds", "2", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_builds.json").read_text())
    assert data["rows"] == payload["rows"] and len(data["rounds"]) == 2
    assert data["baseline_commit"] == data["current_commit"] != "unknown"
    assert data["machine"]["cores"] >= 1 and data["threads"] == 1
    (row,) = data["rows"]
    assert row["mesh"] == "4x4"
    for part in ("forward", "backward"):
        per_round = [r["current"]["4x4"][f"{part}_s"] / r["baseline"]["4x4"][f"{part}_s"]
                     for r in data["rounds"]]
        assert row[f"{part}_ratios"] == per_round and all(q > 0 for q in per_round)
        assert row[f"{part}_ratio"] == (row[f"current_{part}_s"] / row[f"baseline_{part}_s"])
    assert "4x4" in capsys.readouterr().out


def test_the_drape_runs_this_checkouts_script_on_both_builds_and_keeps_the_motion(tmp_path,
                                                                                   capsys):
    bench = load_script("benchmarks", "bench_builds")
    payload = bench.main(["--baseline", str(ROOT), "--drape", "--sizes", "4", "--steps", "1",
                          "--repeats", "1", "--rounds", "1", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_builds_drape.json").read_text())
    assert data["scene"] == "drape" and data["rows"] == payload["rows"]
    (row,) = data["rows"]
    # the same code on both sides: the same motion and gradient
    assert row["baseline_x_sum"] == row["current_x_sum"]
    assert row["baseline_grad_sum"] == row["current_grad_sum"]
    assert row["forward_ratio"] > 0 and row["backward_ratio"] > 0
    assert "end positions' sum" in capsys.readouterr().out


def test_the_drape_times_a_build_without_solver_counts(monkeypatch):
    step = load_script("benchmarks", "bench_step")
    monkeypatch.delattr(step.dc.ops, "solver_totals")
    assert step.solver_totals() == (None, None)
    row = step.measure_drape(4, "direct", steps=1, skip=1)
    assert row["forward_s"] > 0 and "forward_factorizations_per_step" not in row


def test_a_baseline_that_is_no_built_checkout_is_refused(tmp_path):
    bench = load_script("benchmarks", "bench_builds")
    with pytest.raises(SystemExit, match="not a diffcloth checkout"):
        bench.main(["--baseline", str(tmp_path), "--out", str(tmp_path)])
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "bench_step.py").write_text("")
    (tmp_path / "diffcloth").mkdir()
    with pytest.raises(SystemExit, match="no built extension"):
        bench.main(["--baseline", str(tmp_path), "--out", str(tmp_path)])
