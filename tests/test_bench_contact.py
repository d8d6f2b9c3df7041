"""benchmarks/bench_contact.py runs on a tiny case and writes the JSON it promises (no timing
assertions)."""

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_contact.py"

ROW_KEYS = {
    "case", "kind", "mesh", "vertices", "threads", "self_collision", "proximity",
    "obstacle_friction", "steps", "capped", "forward_ms", "forward_window_ms", "backward_ms",
    "backward_steps", "impacts_mean", "impacts_max", "proximity_mean", "detection_ms",
    "response_ms", "fallback_steps", "intersections_end", "intersections_every_10", "max_speed",
    "per_step", "free_case", "proximity_ms", "solve_ms", "hint", "qp_work",
}


def load_script():
    spec = importlib.util.spec_from_file_location("bench_contact", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_quick_mode_writes_expected_json(tmp_path, capsys):
    bench = load_script()
    result = bench.main(["--quick", "--grids", "4", "--frames", "3", "--basket-frames", "3",
                         "--cases", "sphere",
                         "basket", "friction", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    path = tmp_path / "bench_contact_quick.json"
    assert Path(result["path"]) == path and path.exists()
    data = json.loads(path.read_text())
    assert {"machine", "torch_threads", "frames", "rows", "thread_sweep", "backward"} <= set(data)
    assert data["machine"]["torch_threads"] >= 1 and data["thread_sweep"] == []
    rows = {r["case"]: r for r in data["rows"]}
    expected = {"free_4", "free_8_0.7m", "sphere_4_self_prox", "sphere_4_self_imp",
                "sphere_4_noself_prox", "sphere_4_noself_imp", "basket_8_self_prox",
                "basket_8_noself_imp", "sphere_4_self_prox_mu0.3", "sphere_4_self_prox_mu0"}
    assert expected <= set(rows)
    for r in rows.values():
        assert ROW_KEYS <= set(r), ROW_KEYS - set(r)
        assert r["steps"] == 3 and len(r["per_step"]["forward_ms"]) == 3
        assert r["backward_ms"] is not None and r["grad_finite"]
        assert "_x" not in r
    assert rows["sphere_4_self_prox"]["proximity"] and not rows["sphere_4_self_imp"]["proximity"]
    assert rows["sphere_4_self_prox"]["free_case"] == "free_4"
    assert "forward_x_free" in rows["sphere_4_self_prox"]
    for case in rows:
        assert case in printed
