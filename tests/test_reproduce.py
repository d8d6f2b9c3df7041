"""The documents' figure tables come from JSON, and experiments/reproduce.py reruns them.

Every figure table of README.md and docs/*.md sits between markers naming an existing source
JSON, and rendering it from that JSON gives the committed text: a figure typed into a table by
hand, without its JSON, fails here.
"""

import json
import shutil
import subprocess
import sys

import pytest

from scripts import ROOT, load_script

reproduce = load_script("experiments", "reproduce")
doc_tables = sys.modules["doc_tables"]

DOCS = doc_tables.documents(ROOT)


def _ids(paths):
    return [str(p.relative_to(ROOT)) for p in paths]


def test_the_documents_are_found():
    names = _ids(DOCS)
    assert "README.md" in names and "docs/motion_control.md" in names
    assert sum(len(doc_tables.blocks(p.read_text())) for p in DOCS) >= 38


@pytest.mark.parametrize("doc", DOCS, ids=_ids(DOCS))
def test_every_figure_table_is_marked_with_an_existing_source(doc):
    text = doc.read_text(encoding="utf-8")
    assert doc_tables.unmarked_figure_tables(text) == []
    for b in doc_tables.blocks(text):
        assert (ROOT / b.source).is_file(), f"{b.name}: {b.source} does not exist"
        assert b.source.startswith("docs/") and b.source.endswith(".json")
        assert b.body and all(line.startswith("|") for line in b.body), b.name


@pytest.mark.parametrize("doc", DOCS, ids=_ids(DOCS))
def test_each_table_renders_from_its_committed_json_to_the_committed_text(doc):
    text = doc.read_text(encoding="utf-8")
    for b in doc_tables.blocks(text):
        got = doc_tables.render(b.name, doc_tables.load_source(b.source, ROOT))
        assert got == b.body, f"{doc.name}: table {b.name} differs from its JSON"
    assert doc_tables.update_text(text, ROOT) == text


def test_a_hand_typed_figure_is_found():
    text = (ROOT / "docs" / "motion_control.md").read_text(encoding="utf-8")
    edited = text.replace("| ours | trust region | 17 / 53 | 2, 3, 2, 3, 4 |",
                          "| ours | trust region | 17 / 53 | 2, 3, 2, 3, 3 |")
    assert edited != text
    assert doc_tables.update_text(edited, ROOT) == text
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    b = next(b for b in doc_tables.blocks(readme) if b.name == "table1-all-qps")
    typed = readme.replace(b.body[2], b.body[2].replace("5034", "5035"))
    assert doc_tables.update_text(typed, ROOT) == readme


def test_an_unmarked_figure_table_and_broken_markers_are_found():
    table = "| mesh | ms |\n|---|---|\n| 16x16 | 2.5 |\n"
    text = f"Intro.\n\n{table}\n| value | rule |\n|---|---|\n| a | b |\n"
    assert doc_tables.unmarked_figure_tables(text) == ["| mesh | ms |"]
    assert doc_tables.unmarked_figure_tables(f"```\n{table}```\n") == []
    marked = f"<!-- table:t source=docs/x.json -->\n{table}<!-- /table:t -->\n"
    assert doc_tables.unmarked_figure_tables(marked) == []
    with pytest.raises(ValueError, match="no end marker"):
        doc_tables.blocks(f"<!-- table:t source=docs/x.json -->\n{table}")
    with pytest.raises(ValueError, match="without its start"):
        doc_tables.blocks(f"{table}<!-- /table:t -->\n")
    with pytest.raises(ValueError, match="used twice"):
        doc_tables.blocks(marked + marked)
    with pytest.raises(ValueError, match="does not exist"):
        doc_tables.update_text(marked, ROOT)
    with pytest.raises(ValueError, match="no table of that name"):
        doc_tables.render("t", {"tables": {}})


def test_cells_round_trip_with_code_and_empty_cells():
    lines = ["| a | `x|y` | b \\| c |", "|---|---|---|", "| | 1 | |"]
    table = doc_tables.table_from_lines(lines)
    assert table["header"] == ["a", "`x|y`", "b \\| c"]
    assert table["rows"] == [["", "1", ""]]
    assert doc_tables.render_cells(table) == lines


def test_the_throw_table_states_the_spread_over_five_seeds():
    data = json.loads((ROOT / "docs" / "motion_control_seeds.json").read_text())
    assert data["runs"]["ours"]["settings"]["seeds"] == [0, 1, 2, 3, 4]
    assert data["runs"]["ours_fc"]["settings"]["seeds"] == [0, 1, 2, 3, 4]
    lines = doc_tables.render("throw-seeds", data)
    ours = next(line for line in lines if line.startswith("| ours | trust region"))
    cells = doc_tables.split_row(ours)
    per_seed = [int(c) for c in cells[3].split(", ")]
    assert len(per_seed) == 5
    assert cells[4] == f"**{sorted(per_seed)[2]}** ({min(per_seed)}-{max(per_seed)})"


def test_the_resting_contact_table_states_the_spread_over_the_starts():
    base = [dict(steps=h, damping=d, gradient=-1.0 - h / 1000, gradient_collisions_off=-h / 10,
                 seed=0) for d in (0.0, 0.01) for h in (200, 400)]
    perturbed = [dict(steps=h, damping=d, gradient=-1.0 - h / 1000 + s / 100, seed=s)
                 for s in (1, 2, 3, 4) for d in (0.0, 0.01) for h in (200, 400)]
    lines = doc_tables.render("damping-sweep", {"gradient_growth": base,
                                                "gradient_growth_perturbed": perturbed})
    assert lines[0] == "| damping (s) | 200 steps | 400 |"
    assert lines[2] == ("| 0 (the preset), 5 starts | -1.18 [-1.20, -1.16], spread 3e-02 | "
                        "-1.38 [-1.40, -1.36], spread 3e-02 |")
    assert lines[3].startswith("| 0.01, 5 starts | -1.18 [-1.20, -1.16], spread 3e-02 |")
    assert lines[4] == "| collisions off (free fall) | -20.00 | -40.00 |"


def test_stress_perturbed_starts_are_seeded_and_move_the_contact():
    stress = load_script("experiments", "stress")
    base = stress.resting_gradient(3, 0.0)
    again = stress.resting_gradient(3, 0.0, perturbation=1e-6, seed=1)
    rows = stress.perturbed_gradients([3], [1, 2], 1e-6, dampings=(0.0,))
    assert [r["seed"] for r in rows] == [1, 2]
    assert rows[0]["gradient"] == again["gradient"] and rows[0]["height"] == again["height"]
    assert rows[0]["height"] != base["height"] and rows[1]["height"] != rows[0]["height"]
    assert base["perturbation"] == 0.0


def test_quick_driver_runs_its_parts_and_goes_on_past_a_failing_one(tmp_path, monkeypatch,
                                                                     capsys):
    parts = dict(reproduce.PARTS)
    parts["broken"] = ("experiments/no_such_script.py", [], [], "a part that fails")
    monkeypatch.setattr(reproduce, "PARTS", parts)
    rc = reproduce.main(["--quick", "--only", "broken", "fidelity", "--out", str(tmp_path)])
    assert rc == 1
    report = json.loads((tmp_path / "reproduce.json").read_text())
    assert report["quick"] is True and report["failed"] == ["broken"]
    assert report["machine"]["commit"] is not None and report["machine"]["cores"] >= 1
    assert not report["parts"]["broken"]["ok"] and report["parts"]["broken"]["returncode"] != 0
    fid = report["parts"]["fidelity"]
    assert fid["ok"] and fid["returncode"] == 0
    assert fid["command"] == ["experiments/fidelity.py", "--quick"]
    assert fid["json"] == ["fidelity/fidelity.json"]
    result = json.loads((tmp_path / "fidelity" / "fidelity.json").read_text())
    assert result["frames"] == 10
    assert "failed: broken" in capsys.readouterr().err


_PART_SCRIPT = """
import json, pathlib, sys, time
out = pathlib.Path(sys.argv[sys.argv.index("--out") + 1])
out.mkdir(parents=True, exist_ok=True)
with open(out / "calls.txt", "a") as f:
    f.write(" ".join(sys.argv[1:]) + "\\n")
time.sleep(float(sys.argv[1]))
marker = out / "tried"
if sys.argv[2] == "flaky" and not marker.exists():
    marker.write_text("once")
    raise SystemExit(3)
(out / "result.json").write_text(json.dumps({"ok": True}))
"""


def _fake_parts(tmp_path, monkeypatch, resumable=("flaky",)):
    script = tmp_path / "part.py"
    script.write_text(_PART_SCRIPT)
    parts = {"good": (str(script), ["0", "good"], ["0", "good"], "a part that works"),
             "flaky": (str(script), ["0.2", "flaky"], ["0.2", "flaky"],
                       "a part that fails once")}
    monkeypatch.setattr(reproduce, "PARTS", parts)
    monkeypatch.setattr(reproduce, "RESUMABLE", frozenset(resumable))
    return tmp_path / "run"


def _calls(out, name):
    return (out / name / "calls.txt").read_text().splitlines()


def test_resume_keeps_the_finished_parts_and_adds_up_the_attempts(tmp_path, monkeypatch,
                                                                 capsys):
    out = _fake_parts(tmp_path, monkeypatch)
    assert reproduce.main(["--out", str(out)]) == 1
    first = json.loads((out / "reproduce.json").read_text())
    assert first["failed"] == ["flaky"] and first["parts"]["good"]["ok"]
    assert reproduce.main(["--resume", "--out", str(out)]) == 0
    report = json.loads((out / "reproduce.json").read_text())
    good, flaky = report["parts"]["good"], report["parts"]["flaky"]
    assert good["kept"] and len(_calls(out, "good")) == 1  # not run again
    assert good["wall_s"] == first["parts"]["good"]["wall_s"]
    assert flaky["ok"] and report["failed"] == []
    # the second attempt continued with the script's own --resume, and its time adds up
    assert [c.split()[2:] for c in _calls(out, "flaky")] == [
        ["--out", str(out / "flaky")], ["--resume", "--out", str(out / "flaky")]]
    attempts = flaky["attempts"]
    assert [a["returncode"] for a in attempts] == [3, 0]
    assert [a["resumed"] for a in attempts] == [False, True]
    assert all(a["commit"] == report["machine"]["commit"] for a in attempts)
    assert flaky["wall_s"] == pytest.approx(sum(a["wall_s"] for a in attempts), abs=0.02)
    assert min(a["wall_s"] for a in attempts) >= 0.2
    assert report["parts_wall_s"] == pytest.approx(good["wall_s"] + flaky["wall_s"], abs=0.02)
    assert "kept (finished in" in capsys.readouterr().out
    # nothing left to run: both kept
    assert reproduce.main(["--resume", "--out", str(out)]) == 0
    assert len(_calls(out, "flaky")) == 2


def test_resume_reruns_a_killed_part_and_keeps_its_time(tmp_path, monkeypatch):
    out = _fake_parts(tmp_path, monkeypatch, resumable=())
    monkeypatch.setattr(reproduce, "HEARTBEAT_S", 0.05)
    saved = []
    record = reproduce.run_part("good", False, out, lambda *_: None, None,
                                lambda r: saved.append(json.loads(json.dumps(r))))
    assert record["ok"] and "running" not in record
    out.mkdir(exist_ok=True)
    killed = {"command": ["part.py"], "returncode": None, "wall_s": 12.5, "cpu_s": 0.0,
              "json": [], "ok": False, "running": True,
              "attempts": [{"commit": "abc", "resumed": False, "wall_s": 12.5}]}
    (out / "reproduce.json").write_text(json.dumps({"quick": False, "parts": {
        "flaky": killed, "elsewhere": {"ok": True, "wall_s": 3.0}}}))
    (out / "flaky").mkdir()
    (out / "flaky" / "tried").write_text("once")
    assert reproduce.main(["--resume", "--only", "flaky", "--out", str(out)]) == 0
    report = json.loads((out / "reproduce.json").read_text())
    flaky = report["parts"]["flaky"]
    assert [a["commit"] for a in flaky["attempts"]][0] == "abc"
    assert flaky["wall_s"] == pytest.approx(12.5 + flaky["attempts"][1]["wall_s"], abs=0.02)
    assert "--resume" not in _calls(out, "flaky")[0]  # not a resumable script
    assert report["parts"]["elsewhere"] == {"ok": True, "wall_s": 3.0}  # not named: kept
    assert report["parts_wall_s"] == pytest.approx(flaky["wall_s"] + 3.0, abs=0.02)


def test_the_running_record_is_saved_while_a_part_runs(tmp_path, monkeypatch):
    out = _fake_parts(tmp_path, monkeypatch)
    monkeypatch.setattr(reproduce, "HEARTBEAT_S", 0.05)
    saved = []
    (out / "flaky").mkdir(parents=True)
    (out / "flaky" / "tried").write_text("once")
    record = reproduce.run_part("flaky", False, out, lambda *_: None, None,
                                lambda r: saved.append(json.loads(json.dumps(r))))
    assert record["ok"] and saved
    assert all(r["running"] and r["returncode"] is None for r in saved)
    assert saved[-1]["wall_s"] > 0 and saved[-1]["wall_s"] <= record["wall_s"]


def test_resume_refuses_a_run_of_the_other_kind(tmp_path, monkeypatch, capsys):
    out = _fake_parts(tmp_path, monkeypatch)
    out.mkdir()
    (out / "reproduce.json").write_text(json.dumps({"quick": True, "parts": {}}))
    with pytest.raises(SystemExit) as e:
        reproduce.main(["--resume", "--out", str(out)])
    assert e.value.code == 2
    assert "is a --quick run; resume it with --quick" in capsys.readouterr().err
    (out / "reproduce.json").write_text("{not json")
    with pytest.raises(SystemExit):
        reproduce.main(["--resume", "--out", str(out)])
    assert "cannot read" in capsys.readouterr().err


def test_the_resumable_parts_take_their_scripts_resume():
    scripts = {reproduce.PARTS[name][0] for name in reproduce.RESUMABLE}
    assert len(scripts) == 4
    for script in scripts:
        usage = subprocess.run([sys.executable, str(ROOT / script), "--help"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout
        assert "--resume" in usage, script


def _copy_docs(root):
    shutil.copy(ROOT / "README.md", root / "README.md")
    shutil.copytree(ROOT / "docs", root / "docs")


def test_update_docs_from_a_run_rewrites_its_tables_and_their_sources(tmp_path):
    root, results = tmp_path / "repo", tmp_path / "run"
    root.mkdir()
    _copy_docs(root)
    (results / "fold").mkdir(parents=True)
    fold = json.loads((ROOT / "docs" / "fold.json").read_text())
    fold["table"] = fold["table"].replace("| scripted fold (semicircle) | 11.82 |",
                                          "| scripted fold (semicircle) | 11.11 |")
    assert "11.11" in fold["table"]
    (results / "fold" / "fold.json").write_text(json.dumps(fold))
    (results / "reproduce.json").write_text(json.dumps({"quick": False}))
    changed = reproduce.update_docs(results, root=root, log=lambda *_: None)
    assert changed == ["docs/fold.md"]
    assert "| scripted fold (semicircle) | 11.11 |" in (root / "docs" / "fold.md").read_text()
    assert json.loads((root / "docs" / "fold.json").read_text())["table"] == fold["table"]
    assert reproduce.update_docs(None, root=root, log=lambda *_: None) == []
    (results / "reproduce.json").write_text(json.dumps({"quick": True}))
    with pytest.raises(ValueError, match="--quick run"):
        reproduce.update_docs(results, root=root)


def test_the_full_run_table_takes_a_run_whose_parts_all_finished(tmp_path):
    root, results = tmp_path / "repo", tmp_path / "run"
    root.mkdir()
    results.mkdir()
    _copy_docs(root)
    run = json.loads((ROOT / "docs" / "reproduce_full.json").read_text())
    run["parts"]["table1"]["wall_s"] = 123.4
    failed = json.loads(json.dumps(run))
    failed["parts"]["table1"]["ok"], failed["failed"] = False, ["table1"]
    (results / "reproduce.json").write_text(json.dumps(failed))
    assert reproduce.update_docs(results, root=root, log=lambda *_: None) == []
    (results / "reproduce.json").write_text(json.dumps(run))
    assert reproduce.update_docs(results, root=root, log=lambda *_: None) == ["README.md"]
    text = (root / "README.md").read_text()
    assert "| table1 | (none) | 123.4 |" in text
    assert json.loads((root / "docs" / "reproduce_full.json").read_text()) == run


@pytest.mark.parametrize("argv, message", [
    (["--only", "nosuch"], "unknown part"),
    (["--only", "fidelity", "fidelity"], "twice"),
    (["--from", "results"], "--from needs --update-docs"),
    (["--update-docs", "--quick"], "runs nothing"),
    (["--update-docs", "--resume"], "runs nothing"),
    (["--update-docs", "--from", "/nonexistent/run"], "holds no reproduce.json"),
    (["--quick", "--out", "/proc/no/such/folder"], "cannot write"),
    (["--bogus"], "unrecognized arguments"),
])
def test_bad_arguments_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        reproduce.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("reproduce.py: error:") and message in err


def test_list_names_every_part_and_the_quick_commands(capsys, tmp_path):
    assert reproduce.main(["--list", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name, (script, *_rest) in reproduce.PARTS.items():
        assert f"{name}: {ROOT / script}" in out
    assert all(len(part[2]) > 0 for part in reproduce.PARTS.values())


def test_the_tests_figures_script_keeps_what_the_tests_measured(tmp_path):
    """experiments/test_figures.py --quick runs two tests and writes their kept figures, with
    pytest's exit status: the source of docs/contact.md's friction and continuity tables."""
    script = load_script("experiments", "test_figures")
    assert script.main(["--quick", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "test_figures.json").read_text())
    assert data["exitstatus"] == 0 and data["machine"]["cores"] >= 1
    winding = data["figures"]["contact-continuity"]["winding"]
    assert winding["steps"] == 60 and 0.0 <= winding["largest"] <= 1e-12
    drop = data["figures"]["friction-tests"]["friction drop"]
    assert drop["error"] < 0.01 and len(drop["speeds"]) == 2


def test_run_sources_refuse_a_partial_or_quick_run():
    table1 = json.loads((ROOT / "docs" / "table1.json").read_text())
    assert not any(isinstance(v, list) and not k.startswith("regime_")
                   and k != "step_speedup_vs_paper" for r in table1["rows"] for k, v in r.items())
    for change in ({"partial": True}, {"quick": True}, {"scene": "pyramid"}):
        with pytest.raises(ValueError, match="full run on the paper's scene"):
            doc_tables.table1_source({**table1, **change})
    runs = json.loads((ROOT / "docs" / "stability_runs.json").read_text())
    new = {**runs["runs"][1]["data"], "silent_failures": 3}
    got = doc_tables.stability_source(new, runs)
    assert got["runs"][0] == runs["runs"][0] and got["runs"][1]["data"] is new
    assert doc_tables.render("stability-sweeps", got)[3].split(" | ")[4] == "3"
    with pytest.raises(ValueError, match="not a full run"):
        doc_tables.stability_source({**new, "quick": True}, runs)


def test_the_rllib_ppo_source_counts_the_curve_and_refuses_other_runs():
    """ppo_rllib_source: a full run's JSON without its learning curve, the episodes in the
    basket counted and the best so far kept every 500 episodes; a quick run, or one without
    ppo_rllib, is refused."""
    curve = [{"sample": i, "error": 400.0 - i / 100, "best": 400.0 - i / 100,
              "wall": 0.5 * i} for i in range(1, 1001)]
    curve[10]["error"], curve[20]["error"] = 30.0, 49.9
    run = {"label": "PPO (RLlib)", "best_error": 30.0, "samples_to_best": 11,
           "first_in_basket": 11, "samples": 1000, "wall_time": 600.0,
           "seconds_per_step_forward": 1.5e-3, "env_runners": 2, "fallback_steps": 0,
           "bounded_zones": 0, "intersections_max": 0, "checks_intersected": 0,
           "intersection_checks": 70000, "ray_version": "2.61.0", "resumed_at": 400,
           "curve": curve}
    data = {"settings": {"quick": False}, "machine": {}, "memory": {},
            "paper": {"ppo": {"error": 432, "samples": 10000}}, "methods": {"ppo_rllib": run}}
    earlier = ["PPO, stable-baselines3", "21.6", "7399 (of 10,000)"] + ["-"] * 9
    src = doc_tables.ppo_rllib_source(data, beside=[earlier])
    got = src["methods"]["ppo_rllib"]
    assert "curve" not in got and got["in_basket"] == 2
    assert [r["sample"] for r in got["best_every_500"]] == [500, 1000]
    lines = doc_tables.render("ppo-rllib", src)
    assert lines[3] == doc_tables.join_row(earlier) and len(lines) == 4
    row = lines[2]
    assert row.startswith("| PPO on RLlib 2.61.0 (resumed at episode 400) | **30.0** | 11 (of "
                          "1,000) | 11 | 2 | 600 | 0.60 |")
    assert "curve" in run  # the run's own JSON is left as it was
    for bad in ({**data, "settings": {"quick": True}}, {**data, "methods": {}}):
        with pytest.raises(ValueError, match="full run of --methods ppo_rllib"):
            doc_tables.ppo_rllib_source(bad)


def test_the_fold_table_over_seeds_states_the_spread_and_refuses_other_runs():
    """The fold over seeds: per method the samples to the target per seed (more than the
    budget where a seed did not get there), median (min-max); a quick, unfinished or
    single-seed run is refused as its source."""
    def run(*to):
        return {str(k): {"samples_to_target": t, "best_error": 1.0 + k, "samples": t or 20,
                         "checks_intersected": 0, "intersection_checks": 31}
                for k, t in enumerate(to)}

    data = {"settings": {"seeds": [0, 1, 2, 3, 4], "stop_at": 2.0, "quick": False},
            "complete": True,
            "methods": {"ours": {"label": "ours", "budget": 20, "seeds": run(3, 2, 4, 3, 5)},
                        "cmaes": {"label": "CMA-ES", "budget": 20,
                                  "seeds": run(1, None, 12, None, 9)}}}
    assert doc_tables.fold_seeds_source(data) is data
    lines = doc_tables.render("fold-seeds", data)
    ours, cma = (doc_tables.split_row(line) for line in lines[2:])
    assert ours[:5] == ["ours", "2 / 20", "3, 2, 4, 3, 5", "**3** (2-5)", "5 of 5"]
    assert cma[:5] == ["CMA-ES", "2 / 20", "1, >20, 12, >20, 9", "**12** (1->20)", "3 of 5"]
    assert ours[5:8] == ["1.00, 2.00, 3.00, 4.00, 5.00", "3.00 (1.00-5.00)", "17"]
    assert ours[8] == "0 of 155 checks"
    data["methods"]["cmaes"]["seeds"] = run(None, None, None, None, None)
    cma = doc_tables.split_row(doc_tables.render("fold-seeds", data)[3])
    assert cma[2:5] == [">20, >20, >20, >20, >20", "**>20** (>20)", "0 of 5"]
    for bad in ({**data, "complete": False}, {**data, "settings": {"seeds": None}},
                {**data, "settings": {**data["settings"], "quick": True}}):
        with pytest.raises(ValueError, match="finished full run of fold.py --seeds"):
            doc_tables.fold_seeds_source(bad)
