"""benchmarks/bench_estimation_batch.py --quick runs a tiny fit batched and unbatched and
writes the JSON it promises (no timing assertions)."""

import json

from scripts import load_script


def test_quick_mode_writes_expected_json(tmp_path):
    bench = load_script("benchmarks", "bench_estimation_batch")
    bench.main(["--quick", "--threads", "1", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_estimation_batch_quick.json").read_text())
    (row,) = data["rows"]
    assert row["threads"] == 1 and row["sgd_runs"] == 4
    assert row["max_relative_difference"] == 0.0  # the batch fits bit for bit
    assert row["unbatched_s"] > 0 and row["batched_s"] > 0
    assert len(row["runs"]["batched"][0]["load_before"]) == 3
    assert "load_average" in data["machine"] and data["options"]["quick"]
