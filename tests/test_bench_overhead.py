"""benchmarks/bench_overhead.py --quick runs the throw and writes the JSON it promises (no
timing assertions)."""

import json

import torch

from scripts import load_script


def test_quick_mode_writes_expected_json(tmp_path, capsys):
    bench = load_script("benchmarks", "bench_overhead")
    threads = torch.get_num_threads()
    try:
        bench.main(["--quick", "--out", str(tmp_path)])
    finally:
        torch.set_num_threads(threads)
    data = json.loads((tmp_path / "bench_overhead_quick.json").read_text())
    assert data["vertices"] == 81 and data["steps"] == 50 and len(data["episodes"]) == 2
    for run in [*data["episodes"], *data["batch_episodes"]]:
        assert run["compiled_ms"] > 0
        assert abs(run["wall_ms"] - run["compiled_ms"] - run["overhead_ms"]) < 1e-9
        # the compiled time per stage: the step's own and the collision stages, summing to it
        stages = run["stage_ms"]
        assert {"factorization", "solve", "collision detection"} <= set(stages)
        assert all(ms > 0 for ms in stages.values())
        assert abs(sum(stages.values()) - run["compiled_ms"]) < 1e-9
    assert data["overhead_ms"] == min(r["overhead_ms"] for r in data["episodes"])
    assert data["batch"] == 2 and len(data["batch_episodes"]) == 2
    for run in data["batch_episodes"]:
        assert run["compiled_ms"] > 0
        assert abs(run["wall_ms"] - run["compiled_ms"] - run["overhead_ms"]) < 1e-9
    assert data["batch_overhead_ms"] == min(r["overhead_ms"] for r in data["batch_episodes"])
    scaling = data["batch_threads"]
    assert scaling["threads"] == 2 and len(scaling["rounds"]) == 2
    for row in scaling["rounds"]:
        assert row["ratio"] == row["wall_ms_1"] / row["wall_ms_2"]
    assert scaling["median_ratio"] == sum(r["ratio"] for r in scaling["rounds"]) / 2
    assert "cpu" in json.dumps(data["machine"]).lower()
    printed = capsys.readouterr().out
    assert "overhead per step" in printed and "batch overhead per scene and step" in printed
    assert printed.count("compiled stages of that episode, ms: ") == 2
    assert "2 threads over 1: median" in printed
