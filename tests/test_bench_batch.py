"""benchmarks/bench_batch.py --quick runs on a tiny cloth and writes the JSON it promises (no
timing assertions)."""

import json

import pytest

from scripts import load_script


def test_quick_mode_writes_expected_json(tmp_path, capsys):
    bench = load_script("benchmarks", "bench_batch")
    bench.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_batch.json").read_text())
    rows = data["rows"]
    assert {(r["batch"], r["mode"]) for r in rows} == {
        (b, m) for b in (1, 2) for m in ("forward", "forward+backward")}
    assert all(r["batch_throughput"] > 0 and r["separate_throughput"] > 0 for r in rows)
    assert "load_average" in data["machine"] and data["options"]["quick"]
    assert 0 < data["machine"]["available_cores_before"] <= 2.5
    assert [g["goal"] for g in data["goals"]] == ["1 thread: B=2 cost per scene / B=1"] * 2
    assert "scene-steps" not in capsys.readouterr().err


def test_threads_by_turns(tmp_path, capsys):
    """--turns: the 2-thread ratio of the largest batch, 1 and 2 threads timed in each round."""
    bench = load_script("benchmarks", "bench_batch")
    bench.main(["--sizes", "4", "--batches", "1", "2", "--threads", "1", "2", "--steps", "1",
                "--repeats", "1", "--turns", "3", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_batch.json").read_text())
    turns = data["threads_by_turns"]
    assert [(t["resolution"], t["batch"], t["mode"]) for t in turns] == [
        (4, 2, "forward"), (4, 2, "forward+backward")]
    for t in turns:
        assert len(t["ratios"]) == len(t["seconds_1_thread"]) == len(t["seconds_2_threads"]) == 3
        assert t["min"] <= t["median"] <= t["max"] and t["best"] > 0
        assert t["ratios"] == [a / b for a, b in zip(t["seconds_1_thread"],
                                                     t["seconds_2_threads"], strict=True)]
        # each round's stages of the last step, per scene, from the scenes' statuses
        for per_round in (t["stage_ms_1_thread"], t["stage_ms_2_threads"]):
            assert len(per_round) == 3
            assert all(set(r) == set(bench.STAGE_GROUPS) for r in per_round)
            assert all(r["factorization"] > 0 and r["assembly"] > 0 for r in per_round)
        assert set(t["stage_growth"]) >= {"assembly", "factorization"}
        assert all(g > 0 for g in t["stage_growth"].values())
    out = capsys.readouterr().out
    assert "2 threads / 1 thread by turns, 3 rounds" in out
    assert "a scene's last step, ms on 1 / 2 threads" in out and "factorization" in out
    with pytest.raises(SystemExit):
        bench.main(["--turns", "-1"])
