"""Material estimation in batches: fit_material(batch=True), fit_materials and the experiment's
batch option give the numbers of the unbatched fits; what cannot be batched raises."""

import math
from pathlib import Path

import pytest
import torch

from diffcloth import BatchSimulator, Material
from diffcloth import estimation as est
from diffcloth.builtin_scenes import wind_scene
from diffcloth.estimation import experiment as ex
from diffcloth.estimation import sgd

REFERENCE = Path(__file__).resolve().parent / "data" / "arcsim_wind"
FIT = dict(frames=4, iterations=6, start_frames=2, search_frames=3, progress=False)


def _problem(fabric="gray-interlock", resolution=4, frames=4):
    scene = est.with_material(wind_scene(est.mean_material(), resolution=resolution),
                              Material.preset(fabric))
    with torch.no_grad():
        return scene, est.simulate_frames(scene, frames)


def _rel(a, b) -> float:
    """The largest relative difference between two nested lists / dicts of numbers."""
    if isinstance(a, dict):
        assert set(a) == set(b)
        return max((_rel(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        return max((_rel(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, float) and isinstance(b, float):
        if a == b:
            return 0.0
        return math.inf if math.isinf(a) or math.isinf(b) else abs(a - b) / max(abs(a), abs(b))
    assert a == b
    return 0.0


def _numbers(res: est.FitResult) -> dict:
    """What a fit computed (no times)."""
    drop = ("wall", "wall_time")
    return {"material": res.material.to_dict(), "steps": res.steps_simulated,
            "iterations": res.iterations,
            "history": [{k: v for k, v in h.items() if k not in drop} for h in res.history],
            "runs": [{k: v for k, v in r.items() if k not in drop} for r in res.restarts],
            "search": {k: v for k, v in (res.search or {}).items() if k not in drop}}


@pytest.mark.parametrize("threads", [1, 2])
def test_batched_fit_equals_the_unbatched_fit(threads):
    scene, observed = _problem()
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        alone = est.fit_material(scene, observed, starts=2, restarts=(0.5,), **FIT)
        batch = est.fit_material(scene, observed, starts=2, restarts=(0.5,), batch=True, **FIT)
    finally:
        torch.set_num_threads(before)
    assert len(batch.restarts) == 4 and batch.iterations == 24
    a, b = _numbers(alone), _numbers(batch)
    assert _rel(a, b) <= 1e-10  # measured: 0 (bit for bit)
    assert a["history"] == b["history"] and a["material"] == b["material"]
    assert batch.wall_time >= sum(r["wall_time"] for r in batch.restarts)


def test_fit_materials_equal_each_fit_alone():
    problems = [_problem("gray-interlock"), _problem("camel-ponte-roma")]
    begin = [est.start_material(s) for s, _ in problems]
    seen = []
    fits = est.fit_materials(problems, start=begin, starts=2, **FIT,
                             callback=lambda p, r, it, rec: seen.append((p, r, it)))
    assert len(seen) == 2 * 2 * FIT["iterations"] and (1, 1, 5) in seen
    for (scene, observed), start, fit in zip(problems, begin, fits, strict=True):
        alone = est.fit_material(scene, observed, start=start, starts=2, **FIT)
        assert _numbers(alone) == _numbers(fit)


def test_batched_retry_after_a_failed_rollout_matches_alone(monkeypatch):
    """A run whose rollout fails goes back to its previous iterate and simulates again, in a
    batch as alone (the failure forced at iteration 1 of run 0 in both)."""
    scene, observed = _problem()
    kw = dict(FIT, search_frames=0, restarts=(0.5,))
    calls = {"n": 0}
    simulate = sgd.simulate_frames

    def failing_once(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("not positive definite")
        return simulate(*a, **k)

    monkeypatch.setattr(sgd, "simulate_frames", failing_once)
    alone = est.fit_material(scene, observed, **kw)
    monkeypatch.setattr(sgd, "simulate_frames", simulate)
    rollout = BatchSimulator.rollout
    rolled = {"n": 0}

    def nan_once(self, *a, **k):
        X = rollout(self, *a, **k)
        rolled["n"] += 1
        if rolled["n"] == 2:
            X = torch.cat([torch.full_like(X[:1], math.nan), X[1:]])
        return X

    monkeypatch.setattr(BatchSimulator, "rollout", nan_once)
    batch = est.fit_material(scene, observed, batch=True, **kw)
    assert calls["n"] == 2 * 6 + 1 and rolled["n"] == 6  # run 0 simulated once more
    assert _numbers(alone) == _numbers(batch)
    plain = est.fit_material(scene, observed, **kw)
    assert plain.restarts[0]["best_loss"] != alone.restarts[0]["best_loss"]  # it mattered


def test_what_cannot_be_batched_raises():
    small, observed = _problem(resolution=4)
    other, observed5 = _problem(resolution=5)
    with pytest.raises(ValueError, match="scene 1 differs from scene 0 in its cloth mesh"):
        est.fit_materials([(small, observed), (other, observed5)], **FIT)
    slower = small.replace(frame_steps=3)
    with pytest.raises(ValueError, match=r"one frame_steps for all its scenes, got \[2, 3\]"):
        est.fit_materials([(small, observed), (slower, observed)], **FIT)
    with pytest.raises(ValueError, match=r"start: one material per problem \(2\), got 1"):
        est.fit_materials([(small, observed)] * 2, start=[est.mean_material()], **FIT)
    with pytest.raises(ValueError, match="at least one"):
        est.fit_materials([], **FIT)
    with pytest.raises(ValueError, match=r"observed must have shape \(T\+1, 25, 3\)"):
        est.fit_materials([(small, observed[:, :5])], **FIT)
    with pytest.raises(ValueError, match="observed has 5 frames, fitting 6 frames needs 7"):
        est.fit_material(small, observed, **dict(FIT, frames=6), batch=True)
    with pytest.raises(ValueError, match="batch fits every sequence in one process: jobs"):
        ex.run_experiment(fabrics=["gray-interlock"], methods=["sgd"], jobs=2, batch=True)
    with pytest.raises(ValueError, match="batch fits every sequence in one process: jobs"):
        ex.run_reference(REFERENCE, jobs=2, batch=True)


@pytest.mark.slow
def test_experiment_batch_equals_unbatched():
    """The synthetic table (two fabrics, the embedded 16x16 scene) and the paper's sequences
    (two of them): every fabric's sgd fit with batch as without."""
    kw = dict(methods=["sgd"], frames=2, score_frames=3, iterations=3, search_frames=1,
              starts=2)
    for run in (lambda b: ex.run_experiment(fabrics=["gray-interlock", "navy-sparkle-sweat"],
                                            batch=b, progress=False, **kw),
                lambda b: ex.run_reference(REFERENCE, names=["camel", "navy"], batch=b, **kw)):
        alone, batch = run(False), run(True)
        assert batch["settings"]["batch"] is True
        for fa, fb in zip(alone["fabrics"], batch["fabrics"], strict=True):
            assert fa["fabric"] == fb["fabric"] and fa["start_errors"] == fb["start_errors"]
            ra, rb = fa["methods"]["sgd"], fb["methods"]["sgd"]
            assert ra["material"] == rb["material"] and ra["trajectory_err"] == rb[
                "trajectory_err"]
            assert [h["loss"] for h in ra["history"]] == [h["loss"] for h in rb["history"]]
            assert ra["density_err"] == rb["density_err"]
            assert ra["steps_simulated"] == rb["steps_simulated"]


def test_batch_from_simulators():
    """BatchSimulator.from_simulators: a batch of existing simulators steps as a batch of
    their scenes; a simulator twice, none, or one of another mesh raises."""
    from diffcloth import Simulator

    scene, _ = _problem()
    sims = [Simulator(scene), Simulator(est.with_material(scene, est.mean_material()))]
    X = BatchSimulator.from_simulators(sims).rollout(3)
    assert torch.equal(X, BatchSimulator([s.scene for s in sims]).rollout(3))
    assert torch.equal(X[1], sims[1].rollout(3))  # still usable alone
    with pytest.raises(ValueError, match="a simulator appears more than once"):
        BatchSimulator.from_simulators([sims[0], sims[0]])
    with pytest.raises(ValueError, match="at least one simulator"):
        BatchSimulator.from_simulators([])
    with pytest.raises(TypeError, match=r"simulators\[1\] must be a Simulator, got Scene"):
        BatchSimulator.from_simulators([sims[0], scene])
    with pytest.raises(ValueError, match="keep_factors differ"):
        BatchSimulator.from_simulators([sims[0], Simulator(scene, keep_factors=False)])
    other = Simulator(_problem(resolution=5)[0])
    with pytest.raises(ValueError, match="scene 1 differs from scene 0 in its cloth mesh"):
        BatchSimulator.from_simulators([sims[0], other])
