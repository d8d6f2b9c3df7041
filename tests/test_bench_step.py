"""benchmarks/bench_step.py --newton runs on a tiny cloth and writes the JSON it promises (no
timing assertions)."""

import json

from scripts import load_script


def test_newton_mode_writes_expected_json(tmp_path, capsys):
    bench = load_script("benchmarks", "bench_step")
    bench.main(["--newton", "--sizes", "3", "--threads", "1", "--newton-tols", "1e-4", "1e-8",
                "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_step_newton.json").read_text())
    linearized, loose, converged = data["rows"]
    assert linearized["setting"] == "linearized" and converged["setting"] == "converged"
    assert linearized["iterations_max"] == 1 and converged["iterations_mean"] > 1
    assert (loose["newton_tol"], converged["newton_tol"]) == (1e-4, 1e-8)
    assert converged["newton_iterations"] == data["newton_iterations"] == 100
    assert converged["x_linearized"] > 0 and data["newton_tols"] == [1e-4, 1e-8]
    assert loose["iterations_mean"] <= converged["iterations_mean"]
    assert "3x3: linearized" in capsys.readouterr().out
