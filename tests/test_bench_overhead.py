"""benchmarks/bench_overhead.py --quick runs the throw and writes the JSON it promises (no
timing assertions)."""

import importlib.util
import json
from pathlib import Path

import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_overhead.py"


def test_quick_mode_writes_expected_json(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("bench_overhead", SCRIPT)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    threads = torch.get_num_threads()
    try:
        bench.main(["--quick", "--out", str(tmp_path)])
    finally:
        torch.set_num_threads(threads)
    data = json.loads((tmp_path / "bench_overhead_quick.json").read_text())
    assert data["vertices"] == 81 and data["steps"] == 50 and len(data["episodes"]) == 2
    for run in data["episodes"]:
        assert run["compiled_ms"] > 0
        assert abs(run["wall_ms"] - run["compiled_ms"] - run["overhead_ms"]) < 1e-9
    assert data["overhead_ms"] == min(r["overhead_ms"] for r in data["episodes"])
    assert "cpu" in json.dumps(data["machine"]).lower()
    assert "overhead per step" in capsys.readouterr().out
