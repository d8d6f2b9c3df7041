"""benchmarks/bench_regions.py --quick runs both modes of CHOLMOD's regions by turns and writes
the JSON it promises (no timing assertions)."""

import json

import torch

from diffcloth import ops
from scripts import load_script


def test_quick_mode_writes_expected_json(tmp_path, capsys):
    bench = load_script("benchmarks", "bench_regions")
    threads, regions = torch.get_num_threads(), ops.cholmod_openmp_regions()
    bench.main(["--quick", "--out", str(tmp_path)])
    assert torch.get_num_threads() == threads and ops.cholmod_openmp_regions() == regions
    data = json.loads((tmp_path / "bench_regions_quick.json").read_text())
    assert data["regions"] in ("inline", "inactive")
    assert [(r["kind"], r["resolution"]) for r in data["rows"]] == [
        ("single", 8), ("single", 16), ("batch", 8), ("batch", 16)]
    for row in data["rows"]:
        assert row["same_bits"] is True and row["threads"] == 1 and row["rounds"] == 2
        assert row["ratio"] == row["inline_s"] / row["libgomp_s"]
        per = 1e3 / (row["steps"] * row["scenes"])
        assert row["inline_ms_per_scene_step"] == per * row["inline_s"]
    assert [r["scenes"] for r in data["rows"]] == [1, 1, 2, 2]
    assert "cpu" in json.dumps(data["machine"]).lower()
    assert "wrote" in capsys.readouterr().out
