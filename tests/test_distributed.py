"""diffcloth.distributed on a real Ray cluster: two local nodes of one CPU each
(ray.cluster_utils.Cluster), started once for the module. The material estimation through Ray
equals its one-process run, a task whose worker is killed runs again without a result lost or
duplicated, a failing job is named, and an interrupted run resumes without redoing what
finished."""

import json
import os
import signal
import sys
from pathlib import Path

import pytest
import ray
from ray.cluster_utils import Cluster

from diffcloth import distributed
from scripts import load_script

# a small run of the paper's Table 2 on two of its sequences (a few seconds each)
SMALL = ["--reference", "--sequences", "camel", "navy", "--methods", "sgd", "--frames", "2",
         "--score-frames", "3", "--iterations", "2", "--search-frames", "0"]
STEM = "material_estimation_reference"


@pytest.fixture(scope="module")
def cluster():
    nodes = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 1, "object_store_memory": 80 * 2**20})
    nodes.add_node(num_cpus=1, object_store_memory=80 * 2**20)
    distributed.connect(nodes.address)
    yield nodes
    ray.shutdown()
    nodes.shutdown()


@pytest.fixture(scope="module")
def estimation():
    return load_script("experiments", "material_estimation")


@pytest.fixture(scope="module")
def one_process(estimation, tmp_path_factory):
    """The small run with ``--jobs 1`` (today's path), its JSON."""
    out = tmp_path_factory.mktemp("jobs1")
    estimation.main([*SMALL, "--jobs", "1", "--out", str(out)])
    return json.loads((out / f"{STEM}.json").read_text())


def _largest_difference(a, b):
    return load_script("benchmarks", "bench_distributed").largest_difference(a, b)


def _methods(data):
    return [p["methods"] for p in data["fabrics"]]


def test_estimation_through_ray_equals_one_process(cluster, estimation, one_process, tmp_path):
    estimation.main([*SMALL, "--backend", "ray", "--out", str(tmp_path)])
    data = json.loads((tmp_path / f"{STEM}.json").read_text())
    assert data["partial"] is False
    assert [p["fabric"] for p in data["fabrics"]] == ["camel", "navy"]
    assert data["settings"] == one_process["settings"]
    assert _largest_difference(_methods(data), _methods(one_process)) <= 1e-12
    assert _largest_difference(data["methods"], one_process["methods"]) <= 1e-12
    assert {p.name for p in tmp_path.iterdir()} == {
        f"{STEM}.json", f"{STEM}.md", f"{STEM}_loss.png", f"{STEM}_errors_vs_time.png"}


# the same with a scale search, 2 starts and a second momentum: 4 SGD runs per sequence
SPLIT = [*SMALL[:-2], "--search-frames", "2", "--starts", "2", "--restarts", "0.95"]


def test_split_starts_through_ray_equal_one_process(cluster, estimation, tmp_path,
                                                     monkeypatch):
    """--split-starts: each sequence's scale search a task, then each of its 4 SGD runs a
    task, the scoring after; the records equal those of the one process."""
    estimation.main([*SPLIT, "--jobs", "1", "--out", str(tmp_path / "one")])
    one = json.loads((tmp_path / "one" / f"{STEM}.json").read_text())
    timings = []
    original = distributed.run_tasks

    def recording(*args, **kwargs):
        return original(*args, **{**kwargs, "timings": timings})

    monkeypatch.setattr(distributed, "run_tasks", recording)
    estimation.main([*SPLIT, "--backend", "ray", "--split-starts",
                     "--out", str(tmp_path / "ray")])
    data = json.loads((tmp_path / "ray" / f"{STEM}.json").read_text())
    assert data["settings"].pop("split_starts") is True
    assert data["settings"] == one["settings"]
    assert _largest_difference(_methods(data), _methods(one)) == 0
    assert _largest_difference(data["methods"], one["methods"]) == 0
    for rec in data["fabrics"]:
        runs = rec["methods"]["sgd"]["restarts"]
        assert [(r["start"], r["momentum"]) for r in runs] == [(0, 0.9), (0, 0.95), (1, 0.9),
                                                                (1, 0.95)]
        assert sum(r["chosen"] for r in runs) == 1
    labels = sorted(t.label for t in timings)  # (in the order they finished)
    assert labels == sorted(["sequence camel search", "sequence navy search",
                             *[f"sequence {s} run {k}" for s in ("camel", "navy")
                               for k in (1, 2, 3, 4)], "sequence camel", "sequence navy"])
    assert len({t.node for t in timings}) == 2  # both nodes took tasks


def test_split_starts_refuses_batch_and_a_missing_dispatcher(estimation, tmp_path, capsys):
    with pytest.raises(SystemExit):
        estimation.main([*SPLIT, "--split-starts", "--batch", "--out", str(tmp_path)])
    assert "--split-starts and --batch exclude each other" in capsys.readouterr().err
    from diffcloth.estimation import experiment

    with pytest.raises(ValueError, match="split_starts needs a job dispatcher"):
        experiment.run_experiment(fabrics=["gray-interlock"], split_starts=True)


def _dies_once(task):
    """A job whose first attempt kills its own worker process (SIGKILL), marked by a file."""
    marker = Path(task["marker"])
    if task["die"] and not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    import diffcloth

    ops = isinstance(diffcloth.ops.factor_memory(), dict)  # a call into the extension
    return {"i": task["i"], "square": task["i"] ** 2, "ops": ops}


def test_a_killed_worker_is_retried_with_no_result_lost_or_duplicated(cluster, tmp_path):
    tasks = [{"i": i, "die": i == 2, "marker": str(tmp_path / "died")} for i in range(4)]
    seen, timings = [], []
    out = distributed.run_tasks(_dies_once, tasks, [f"seed {i}" for i in range(4)],
                                max_retries=1, on_result=lambda i, r: seen.append((i, r)),
                                timings=timings)
    assert [r["square"] for r in out] == [0, 1, 4, 9]
    assert all(r["ops"] for r in out)  # the extension answers in every worker
    assert sorted(i for i, _ in seen) == [0, 1, 2, 3]  # each once
    assert all(out[i] == r for i, r in seen)
    died = int((tmp_path / "died").read_text())
    (again,) = [t for t in timings if t.label == "seed 2"]
    assert again.pid != died  # the second attempt, in a new worker


def test_a_worker_that_dies_every_time_is_an_error_naming_its_job(cluster, tmp_path):
    tasks = [{"i": 0, "die": False, "marker": str(tmp_path / "m0")},
             {"i": 1, "die": True, "marker": str(tmp_path / "m1")}]
    seen = []
    with pytest.raises(distributed.TaskError, match="seed 1: WorkerCrashedError"):
        distributed.run_tasks(_dies_once, tasks, ["seed 0", "seed 1"], max_retries=0,
                              on_result=lambda i, r: seen.append(i))
    assert seen == [0]


def _fails_on(task):
    if task["i"] == task["bad"]:
        raise ValueError(f"no material for sample {task['i']}")
    return task["i"]


def test_a_failing_job_is_named_and_the_others_finish(cluster):
    tasks = [{"i": i, "bad": 1} for i in range(3)]
    seen = []
    with pytest.raises(distributed.TaskError) as e:
        distributed.run_tasks(_fails_on, tasks, ["fabric a", "fabric b", "fabric c"],
                              on_result=lambda i, r: seen.append(r))
    assert "fabric b: ValueError: no material for sample 1" in str(e.value)
    assert [label for label, _ in e.value.failures] == ["fabric b"]
    assert sorted(seen) == [0, 2]


def test_resume_after_an_interruption_skips_what_finished(cluster, estimation, one_process,
                                                          tmp_path, monkeypatch):
    write = estimation.ex.write_partial

    def interrupted(results, out, stem):  # Ctrl-C once the first sequence is saved
        path = write(results, out, stem)
        if results["fabrics"]:
            raise KeyboardInterrupt
        return path

    monkeypatch.setattr(estimation.ex, "write_partial", interrupted)
    with pytest.raises(KeyboardInterrupt):
        estimation.main([*SMALL, "--backend", "ray", "--out", str(tmp_path)])
    monkeypatch.undo()
    partial = json.loads((tmp_path / f"{STEM}.json").read_text())
    assert partial["partial"] is True and len(partial["fabrics"]) == 1
    (first,) = partial["fabrics"]
    estimation.main([*SMALL, "--backend", "ray", "--resume", "--out", str(tmp_path)])
    data = json.loads((tmp_path / f"{STEM}.json").read_text())
    assert data["partial"] is False
    assert [p["fabric"] for p in data["fabrics"]] == ["camel", "navy"]
    # the finished sequence was not run again: its record, timings included, is the saved one
    assert next(p for p in data["fabrics"] if p["fabric"] == first["fabric"]) == first
    assert _largest_difference(_methods(data), _methods(one_process)) <= 1e-12
    # the local backend resumes the same way; a complete file leaves nothing to run
    estimation.main([*SMALL, "--resume", "--out", str(tmp_path)])
    again = json.loads((tmp_path / f"{STEM}.json").read_text())
    assert again["fabrics"] == data["fabrics"]


def test_resume_with_other_settings_is_a_usage_error(estimation, tmp_path, capsys):
    (tmp_path / f"{STEM}.json").write_text(json.dumps({"settings": {"iterations": 7}}))
    with pytest.raises(SystemExit) as e:
        estimation.main([*SMALL, "--resume", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "made with iterations = 7, this run has 2" in capsys.readouterr().err


def test_without_ray_the_error_says_how_to_install_it(estimation, monkeypatch, tmp_path,
                                                      capsys):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r'pip install "diffcloth\[ray\]"'):
        distributed.require_ray()
    with pytest.raises(SystemExit) as e:
        estimation.main([*SMALL, "--backend", "ray", "--out", str(tmp_path)])
    assert e.value.code == 2 and 'pip install "diffcloth[ray]"' in capsys.readouterr().err


def test_bench_distributed_quick_writes_its_json(cluster, tmp_path, capsys):
    bench = load_script("benchmarks", "bench_distributed")
    bench.main(["--quick", "--address", cluster.address, "--noop", "2", "--out",
                str(tmp_path), "--", *SMALL[1:], "--sequences", "camel"])
    data = json.loads((tmp_path / "bench_distributed_quick.json").read_text())
    assert data["largest_difference"] <= 1e-12
    assert data["ray"]["job_seconds"].keys() == {"sequence camel"}
    assert data["throughput_ratio"] > 0 and len(data["one_process"]["load_before"]) == 3
    assert "throughput ratio" in capsys.readouterr().out
    assert ray.is_initialized()  # a cluster it joined stays connected


def test_motion_control_seeds_as_tasks_and_resumed(cluster, tmp_path):
    motion = load_script("experiments", "motion_control")
    argv = ["--quick", "--methods", "ours", "--seeds", "0", "1", "--samples", "1", "--out",
            str(tmp_path)]
    motion.main([*argv, "--backend", "ray"])
    data = json.loads((tmp_path / "motion_control_seeds.json").read_text())
    runs = data["methods"]["ours"]["seeds"]
    assert list(runs) == ["0", "1"]  # in the order of the plan
    assert runs["0"]["start_noise"] == 0 and runs["1"]["start_noise"] == 0.01
    assert runs["0"]["curve"][0]["error"] != runs["1"]["curve"][0]["error"]
    motion.main([*argv, "--resume"])  # both finished: nothing runs again
    again = json.loads((tmp_path / "motion_control_seeds.json").read_text())
    assert again["methods"]["ours"]["seeds"] == runs


def test_local_resume_runs_only_the_fabrics_missing(estimation, monkeypatch, tmp_path):
    """--resume without Ray: the fabrics of the partial JSON are not run again (a stand-in
    for run_fabric records the calls; the second fabric is interrupted the first time)."""
    from diffcloth.estimation.experiment import COLUMNS, METHOD_LABELS

    calls = []

    def fake_fabric(fabric, methods=(), on_method=None, **kwargs):
        calls.append(fabric)
        if fabric == "camel-ponte-roma" and calls.count(fabric) == 1:
            raise KeyboardInterrupt
        out = {"fabric": fabric, "methods": {m: {"label": METHOD_LABELS[m], "history": [],
                                                 **{c: 0.5 for c in COLUMNS}}
                                             for m in methods}}
        if on_method is not None:  # as run_fabric: the partial JSON saved after each method
            on_method(out)
        return out

    monkeypatch.setattr(estimation.ex, "run_fabric", fake_fabric)
    monkeypatch.setattr(estimation.ex, "plot_histories", lambda *a, **k: {})
    argv = ["--fabrics", "gray-interlock", "camel-ponte-roma", "--methods", "physical",
            "--out", str(tmp_path)]
    with pytest.raises(KeyboardInterrupt):
        estimation.main(argv)
    estimation.main([*argv, "--resume"])
    assert calls == ["gray-interlock", "camel-ponte-roma", "camel-ponte-roma"]
    data = json.loads((tmp_path / "material_estimation.json").read_text())
    assert data["partial"] is False
    assert [p["fabric"] for p in data["fabrics"]] == ["gray-interlock", "camel-ponte-roma"]


def test_ppo_on_rllib_records_every_episode_of_its_env_runners(cluster, tmp_path):
    """RLlib's PPO on the throw (experiments/motion_control.py --methods ppo_rllib), its two
    env runners Ray workers of the two-node cluster: every episode they play is recorded once,
    with its actions, steps and checks; the best episode's record is its final state's."""
    import torch

    from diffcloth.control.ppo_rllib import run_ppo_rllib
    from diffcloth.envs.basket_throw import ThrowTask

    task = ThrowTask(num_steps=40, interval_steps=10)
    res, rec = run_ppo_rllib(task, 8, 0, 1.0, env_runners=2)
    assert ray.is_initialized()  # a connection made before is kept
    assert res["framework"] == "rllib" and res["env_runners"] == 2
    # 2 episodes per update for a budget of 8, so updates of 6 environment steps
    assert res["episodes_per_update"] == 2 and res["train_batch_size"] == 6
    assert res["episodes"] >= 8 and res["episodes"] == len(res["curve"])
    assert [r["sample"] for r in res["curve"]] == list(range(1, res["episodes"] + 1))
    assert res["simulator_steps"] == 40 * res["episodes"]
    assert res["intersection_checks"] == 4 * res["episodes"]  # every 10 steps, in each env
    assert res["best_error"] == min(r["error"] for r in res["curve"])
    walls = [r["wall"] for r in res["curve"]]
    assert walls == sorted(walls) and walls[0] > 0
    best = rec.best
    assert best.corner_forces.shape == (3 * 10, 4, 3)
    assert float(best.corner_forces.abs().max()) <= 1.0  # the actions, clipped, times 1 N
    assert task.error(best.final_x) == pytest.approx(best.error)
    assert torch.allclose(torch.tensor(best.com, dtype=torch.float64),
                          task.centre_of_mass(best.final_x))
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="env_runners must be a positive integer"):
            run_ppo_rllib(task, 8, 0, 1.0, env_runners=bad)
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        run_ppo_rllib(task, 0, 0, 1.0)


def test_without_rllib_the_error_says_how_to_install_it(monkeypatch):
    from diffcloth.control.ppo_rllib import run_ppo_rllib
    from diffcloth.envs.basket_throw import ThrowTask

    monkeypatch.setitem(sys.modules, "ray.rllib.algorithms.ppo", None)  # import fails
    with pytest.raises(ImportError, match=r'pip install "diffcloth\[rllib\]"'):
        run_ppo_rllib(ThrowTask(num_steps=40, interval_steps=10), 8, 0, 1.0)


def test_ppo_on_rllib_resumes_from_its_checkpoint(cluster, tmp_path):
    """A run stopped at its budget (as an interrupted one stops at its last checkpoint)
    continues from the checkpoint to a larger budget: its episodes kept, none counted twice,
    its updates' size kept, the iterations and the wall time counted on; a checkpoint of
    other settings is refused, as is resume without one."""
    from diffcloth.control.ppo_rllib import run_ppo_rllib
    from diffcloth.envs.basket_throw import ThrowTask

    task = ThrowTask(num_steps=40, interval_steps=10)
    first, _ = run_ppo_rllib(task, 8, 0, 1.0, checkpoint=tmp_path, checkpoint_every=2)
    state = json.loads((tmp_path / "state.json").read_text())
    assert state["episodes"] == first["episodes"] and state["iterations"] == first["iterations"]
    assert (tmp_path / "algorithm").is_dir() and (tmp_path / "record.pt").is_file()
    res, _ = run_ppo_rllib(task, 16, 0, 1.0, checkpoint=tmp_path, checkpoint_every=2,
                           resume=True)
    assert res["resumed_at"] == first["episodes"] and res["episodes"] >= 16
    assert res["curve"][:first["episodes"]] == first["curve"]
    assert [r["sample"] for r in res["curve"]] == list(range(1, res["episodes"] + 1))
    assert res["episodes_per_update"] == first["episodes_per_update"] == 2
    assert res["iterations"] > first["iterations"]
    assert res["simulator_steps"] == 40 * res["episodes"]
    assert res["curve"][first["episodes"]]["wall"] > first["curve"][-1]["wall"]
    with pytest.raises(ValueError, match="other settings"):
        run_ppo_rllib(task, 16, 1, 1.0, checkpoint=tmp_path, resume=True)
    with pytest.raises(ValueError, match="no PPO checkpoint"):
        run_ppo_rllib(task, 16, 0, 1.0, checkpoint=tmp_path / "none", resume=True)
    with pytest.raises(ValueError, match="resume needs"):
        run_ppo_rllib(task, 16, 0, 1.0, resume=True)


def test_motion_control_ppo_rllib_keeps_its_checkpoint_and_resumes_from_it(cluster, tmp_path,
                                                                            capsys):
    """--methods ppo_rllib writes its checkpoint into --out; --resume (ppo_rllib alone, no
    --seeds) continues from it, here with the budget already played, so no episode runs
    again; --resume of other methods without --seeds is a usage error."""
    motion = load_script("experiments", "motion_control")
    argv = ["--quick", "--methods", "ppo_rllib", "--out", str(tmp_path)]
    motion.main(argv)
    first = json.loads((tmp_path / "motion_control.json").read_text())["methods"]["ppo_rllib"]
    state = json.loads((tmp_path / "ppo_rllib_checkpoint" / "state.json").read_text())
    assert state["episodes"] == first["episodes"] >= 4 and first["resumed_at"] is None
    motion.main([*argv, "--resume"])
    again = json.loads((tmp_path / "motion_control.json").read_text())["methods"]["ppo_rllib"]
    assert again["resumed_at"] == first["episodes"] and again["curve"] == first["curve"]
    assert again["iterations"] == first["iterations"]
    with pytest.raises(SystemExit) as e:
        motion.main(["--quick", "--methods", "ppo", "--resume", "--out", str(tmp_path)])
    assert e.value.code == 2 and "ppo_rllib alone" in capsys.readouterr().err
