"""benchmarks/bench_step.py --newton runs on a tiny cloth and writes the JSON it promises (no
timing assertions)."""

import json

from scripts import load_script


def test_newton_mode_writes_expected_json(tmp_path, capsys):
    bench = load_script("benchmarks", "bench_step")
    bench.main(["--newton", "--sizes", "3", "--threads", "1", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_step_newton.json").read_text())
    linearized, converged = data["rows"]
    assert linearized["setting"] == "linearized" and converged["setting"] == "converged"
    assert linearized["iterations_max"] == 1 and converged["iterations_mean"] > 1
    assert converged["x_linearized"] > 0 and data["options"]["newton_tol"] == 1e-8
    assert "3x3: linearized" in capsys.readouterr().out
