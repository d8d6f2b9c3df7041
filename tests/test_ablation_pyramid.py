"""The Table 1 ablation script runs (--quick, on the paper's scene) and writes its table, JSON
and plot, with the QPs in the paper's regime of sizes; the project's pyramid runs at a size the
paper lacks; its command line fails at once, in one line, on a mistake (a size the paper's scene
has no mesh for among them); the default steps follow the scene; it saves each mesh size as it
finishes."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_module():
    spec = importlib.util.spec_from_file_location("ablation_pyramid",
                                                  ROOT / "experiments" / "ablation_pyramid.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ablation_quick(tmp_path):
    pytest.importorskip("matplotlib")
    mod = load_module()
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
    assert data["partial"] is False and data["scene"] == row["scene"] == "paper"
    # the zones that reach the paper's sizes are there, and counted within the range
    lo, hi = row["regime_kkt_size_range"]
    assert (lo, hi) == (599 / 2, 599 * 2) and row["regime_qp_count"] > 0
    assert row["regime_qp_count"] == sum(lo <= k <= hi for k in row["qp_kkt_sizes"])
    assert lo <= row["regime_baseline_size_mean"] <= hi
    assert row["regime_baseline_size_mean"] > row["regime_ours_size_mean"] > 0


def user_error(capsys, argv, *texts):
    mod = load_module()
    with pytest.raises(SystemExit) as e:
        mod.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert all(t in err for t in texts), err


@pytest.mark.parametrize("argv, texts", [
    (["--steps", "0"], ["--steps: expected a positive integer, got 0"]),
    (["--steps", "-3"], ["--steps: expected a positive integer, got -3"]),
    (["--steps", "5", "0"], ["--steps: expected a positive integer, got 0"]),
    (["--sizes", "0"], ["--sizes: expected a positive integer"]),
    (["--sizes", "16", "32", "--steps", "1", "2", "3"], ["one value or one per size (2), got 3"]),
    (["--threads", "x"], ["--threads: expected a positive integer, got 'x'"]),
    (["--sizes", "16", "8"], ["--sizes: the paper's scene has the meshes 16, 32, 64, got 8"]),
    (["--scene", "box"], ["--scene: invalid choice: 'box'"]),
])
def test_ablation_argument_errors(capsys, tmp_path, argv, texts):
    user_error(capsys, [*argv, "--out", str(tmp_path / "out")], *texts)
    assert not (tmp_path / "out").exists()


def test_ablation_unwritable_output_fails_before_running(capsys, tmp_path, monkeypatch):
    (tmp_path / "file").write_text("")
    out = tmp_path / "file" / "out"
    user_error(capsys, ["--scene", "pyramid", "--sizes", "2", "--steps", "1", "--out", str(out)],
               f"cannot write to output folder '{out}'")


def test_ablation_sizes_the_paper_lacks(tmp_path, capsys):
    """A 2x2 cloth of the project's pyramid (no entry in the paper's table) runs, with "-" in
    the paper's columns and no regime of the paper's sizes."""
    pytest.importorskip("matplotlib")
    mod = load_module()
    (row,) = mod.main(["--scene", "pyramid", "--sizes", "2", "--steps", "2", "--out",
                       str(tmp_path)])
    out = capsys.readouterr().out
    line = next(s for s in out.splitlines() if s.strip().startswith("2x2 |"))
    assert line.count("[   -]") >= 2 and "[  -]" in line
    data = json.loads((tmp_path / "ablation.json").read_text())
    assert data["rows"][0]["mesh"] == "2x2" == row["mesh"] and data["sizes"] == [2]
    assert row["scene"] == "pyramid" and "regime_qp_count" not in row


@pytest.mark.parametrize("argv, steps", [
    ([], [50, 50, 3]), (["--sizes", "32"], [50]), (["--sizes", "64", "16"], [3, 50]),
    (["--scene", "pyramid"], [60, 26, 11]), (["--scene", "pyramid", "--sizes", "8"], [60]),
    (["--steps", "7"], [7, 7, 7]), (["--quick"], [2]), (["--quick", "--scene", "pyramid"], [12]),
])
def test_ablation_default_steps_follow_the_scene(argv, steps):
    assert load_module().parse_args(argv).steps == steps


def test_ablation_saves_each_size(tmp_path, monkeypatch):
    """Interrupted during its second size, the run has left the first in ablation.json."""
    mod = load_module()
    done = []

    def fake_run(n, steps, scene):
        if done:
            raise KeyboardInterrupt
        done.append(n)
        return {"mesh": f"{n}x{n}", "steps": steps, "qp_count": 0}

    monkeypatch.setattr(mod, "run", fake_run)
    with pytest.raises(KeyboardInterrupt):
        mod.main(["--scene", "pyramid", "--sizes", "3", "5", "--steps", "4", "--out",
                  str(tmp_path)])
    data = json.loads((tmp_path / "ablation.json").read_text())
    assert data["partial"] is True and data["steps"] == [4, 4]
    assert data["rows"] == [{"mesh": "3x3", "steps": 4, "qp_count": 0}]
