"""benchmarks/bench_memory.py --quick runs its configurations in subprocesses and writes the
JSON it promises (no timing or memory assertions: those depend on the machine)."""

import json

from scripts import load_script


def test_quick_mode_writes_expected_json(tmp_path, capsys):
    bench = load_script("benchmarks", "bench_memory")
    bench.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "bench_memory_quick.json").read_text())
    assert data["steps"] == 10 and data["machine"]["cores"] >= 1
    plain, checkpointed, large = data["rows"]
    assert (plain["mesh"], plain["checkpoint_every"]) == ("8x8", None)
    assert (checkpointed["mesh"], checkpointed["checkpoint_every"]) == ("8x8", 3)
    assert (large["mesh"], large["checkpoint_every"]) == ("12x12", 3)
    # the whole graph keeps every step's factor; checkpointing only the last segment's
    assert plain["factors_after_forward"] == 10 and checkpointed["factors_after_forward"] == 1
    assert checkpointed["grad_density_relative_difference"] <= 1e-12
    assert "memory_over_plain" in checkpointed and "memory_over_plain" not in large
    for r in data["rows"]:
        assert r["peak_rss_mib"] >= 0 and r["total_s"] > 0 and r["vertices"] > 0
    out = capsys.readouterr().out
    assert "12x12" in out and "wrote" in out
