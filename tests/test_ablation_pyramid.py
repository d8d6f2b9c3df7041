"""The Table 1 ablation script runs (--quick) and writes its table, JSON and plot."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ablation_quick(tmp_path):
    pytest.importorskip("matplotlib")
    spec = importlib.util.spec_from_file_location("ablation_pyramid",
                                                  ROOT / "experiments" / "ablation_pyramid.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rows = mod.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "ablation.json").read_text())
    assert (tmp_path / "ablation.png").stat().st_size > 0
    (row,) = data["rows"]
    assert row["mesh"] == "16x16" and row["qp_count"] > 0 and rows[0]["qp_count"] == row["qp_count"]
    for key in ("baseline_size_mean", "baseline_size_std", "ours_size_mean", "ours_size_std",
                "baseline_time_mean", "baseline_time_std", "ours_time_mean", "ours_time_std",
                "speedup", "physics_backward_time_mean", "qp_count"):
        assert key in row
    # the same QPs both ways: KKT has n + m unknowns, QR the active rank <= m
    assert row["baseline_size_mean"] > row["ours_size_mean"] > 0
