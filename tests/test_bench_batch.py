"""benchmarks/bench_batch.py --quick runs on a tiny cloth and writes the JSON it promises (no
timing assertions)."""

import json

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
