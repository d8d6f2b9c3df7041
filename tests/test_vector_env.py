"""The basket throw's vector environment (diffcloth.envs.basket_throw_vector): made by
gymnasium.make_vec, Gymnasium's checks, equal to single environments bit for bit (autoreset,
sub-environments out of step, a failing one), bad arguments named; stable-baselines3's VecEnv
adapter and PPO through it."""

import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.utils.passive_env_checker import (
    check_obs,
    check_space,
    env_reset_passive_checker,
)
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from test_batch import fail_collision_response

from diffcloth.envs import ENV_ID, BasketThrowEnv, BasketThrowVectorEnv

# the small task of test_envs: a 4x4 cloth, three actions of 5 steps, 30 steps in all
SMALL = dict(resolution=4, interval_steps=5, intervals=3, episode_steps=30)


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _arrays(data):
    """The numpy arrays in an observation and info (nested dicts, lists and tuples)."""
    if isinstance(data, np.ndarray):
        yield data
    elif isinstance(data, dict):
        for v in data.values():
            yield from _arrays(v)
    elif isinstance(data, (list, tuple)):
        for v in data:
            yield from _arrays(v)


def _no_shared_data(previous, data):
    """Two calls' (observation, info) share no array memory: a caller that keeps every step's
    data (a rollout buffer) does not see it change under it."""
    for a in _arrays(data):
        for b in _arrays(previous):
            assert not np.shares_memory(a, b)


def _actions(steps, b, seed=0):
    return np.random.default_rng(seed).uniform(-1.2, 1.2, (steps, b, 12)).astype(np.float32)


def _same(vec_out, b, single_out):
    """Sub-environment ``b`` of a vector step's results equals a single step's, to the bit."""
    obs, rewards, terms, truncs, infos = vec_out
    s_obs, s_reward, s_term, s_trunc, s_info = single_out
    assert np.array_equal(obs[b], s_obs)
    assert rewards[b] == s_reward and terms[b] == s_term and truncs[b] == s_trunc
    for key, value in s_info.items():
        assert infos[f"_{key}"][b] and infos[key][b] == value, key


def test_make_vec_returns_the_vector_env():
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", **SMALL)
    assert isinstance(venv, BasketThrowVectorEnv) and venv.num_envs == 3
    single = BasketThrowEnv(**SMALL)
    assert venv.single_observation_space == single.observation_space
    assert venv.single_action_space == single.action_space
    assert venv.observation_space == batch_space(single.observation_space, 3)
    assert venv.action_space.shape == (3, 12)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.spec.id == ENV_ID and venv.batch.batch_size == 3
    venv.close()


@pytest.mark.filterwarnings("ignore:.*Box observation space (min|max)imum value")
def test_gymnasium_checks():
    venv = BasketThrowVectorEnv(num_envs=2, **SMALL)
    check_space(venv.action_space, "action", lambda s: None)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checkers warn; here a warning fails the test
        obs, info = env_reset_passive_checker(venv, seed=1)
        again = venv.reset(seed=1)
        assert data_equivalence((obs, info), again, exact=True)  # deterministic resets
        _no_shared_data((obs, info), again)
        venv.action_space.seed(1)
        previous = again
        for _ in range(4):
            out = venv.step(venv.action_space.sample())
            check_obs(out[0], venv.observation_space, "step")
            assert out[1].dtype == np.float64 and out[1].shape == (2,)
            assert out[2].dtype == np.bool_ and out[3].dtype == np.bool_
            _no_shared_data(previous, (out[0], out[4]))
            previous = (out[0], out[4])
        assert venv.observation_space.contains(out[0])


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_equals_single_envs_with_autoreset(one_thread, mode):
    """Two episodes and more of 3 sub-environments: each step's observations, rewards,
    terminations and infos are those of 3 single environments given the same actions."""
    b = 3
    venv = BasketThrowVectorEnv(num_envs=b, autoreset_mode=mode, max_force=0.8,
                                check_intersections_every=5, **SMALL)
    singles = [BasketThrowEnv(max_force=0.8, check_intersections_every=5, **SMALL)
               for _ in range(b)]
    obs, _ = venv.reset(seed=0)
    assert np.array_equal(obs, np.stack([s.reset(seed=0)[0] for s in singles]))
    done = np.zeros(b, dtype=bool)
    ended = 0
    for a in _actions(8, b):
        out = venv.step(a)
        for i, env in enumerate(singles):
            if done[i] and mode == "NextStep":  # the step after the end resets
                s_obs, s_info = env.reset()
                _same(out, i, (s_obs, 0.0, False, False, s_info))
                continue
            step = env.step(a[i])
            final_x, counts = env._state.x, env.episode_counts.stats()
            if step[2] and mode == "SameStep":
                final = out[4]["final_info"]
                assert np.array_equal(out[4]["final_obs"][i], step[0])
                assert all(final[k][i] == v for k, v in step[4].items())
                s_obs, s_info = env.reset()
                _same(out, i, (s_obs, step[1], True, False, s_info))
            else:
                _same(out, i, step)
            if step[2]:
                rec = venv.final_records[i]
                assert torch.equal(rec["final_x"], final_x)
                assert rec["counts"].stats() == counts
                assert rec["steps"] == 30 and len(rec["actions"]) == 3
                ended += 1
        done = out[2] | out[3]
    assert ended == 2 * b


def test_out_of_step_resets_and_disabled_autoreset(one_thread):
    """``reset_mask`` resets one sub-environment in mid-episode: the others' longer last
    action and its shorter ones run in the same batched steps, each as its single env."""
    venv = BasketThrowVectorEnv(num_envs=2, autoreset_mode="Disabled", **SMALL)
    singles = [BasketThrowEnv(**SMALL) for _ in range(2)]
    venv.reset()
    for s in singles:
        s.reset()
    acts = _actions(6, 2, seed=5)
    out = venv.step(acts[0])
    for i in range(2):
        _same(out, i, singles[i].step(acts[0][i]))
    obs, info = venv.reset(options={"reset_mask": np.array([True, False])})
    assert list(info["_steps"]) == [True, False]
    assert np.array_equal(obs[0], singles[0].reset()[0])
    for k in (1, 2):  # sub-env 1 ends at k = 2 (its last action: 20 steps; 0's: 5)
        out = venv.step(acts[k])
        for i in range(2):
            _same(out, i, singles[i].step(acts[k][i]))
    assert list(out[2]) == [False, True]
    with pytest.raises(RuntimeError, match=r"sub-environments \[1\] have ended"):
        venv.step(acts[3])
    venv.reset(options={"reset_mask": np.array([False, True])})
    singles[1].reset()
    out = venv.step(acts[3])  # 0's last action (20 steps), 1's first (5)
    for i in range(2):
        _same(out, i, singles[i].step(acts[3][i]))
    assert list(out[2]) == [True, False]


def test_a_failing_env_leaves_the_others(one_thread, monkeypatch):
    """A sub-environment whose collision response raises ends truncated at its last good
    state, naming the failure; the others' results are unchanged; it starts again after."""
    venv = BasketThrowVectorEnv(num_envs=3, **SMALL)
    singles = [BasketThrowEnv(**SMALL) for _ in range(3)]
    venv.reset()
    for s in singles:
        s.reset()
    acts = _actions(3, 3, seed=2)
    out = venv.step(acts[0])
    kept = venv._states[1]
    fail_collision_response(monkeypatch, venv.batch.simulators[1], "collide: out of memory")
    out = venv.step(acts[1])
    assert out[3][1] and not out[2][1] and not out[3][0] and not out[3][2]
    assert "collide: out of memory" in out[4]["failure"][1]
    assert list(out[4]["_failure"]) == [False, True, False]
    assert venv._states[1] is kept and venv.final_records[1]["failure"]
    assert out[1][1] == -out[4]["distance"][1]
    for i in (0, 2):
        singles[i].step(acts[0][i])
        _same(out, i, singles[i].step(acts[1][i]))
    monkeypatch.undo()
    out = venv.step(acts[2])  # NEXT_STEP: the failed one resets, the others end
    assert out[4]["steps"][1] == 0 and out[1][1] == 0.0
    assert list(out[2]) == [True, False, True]


def test_bad_arguments_are_named():
    for n in (0, -2):
        with pytest.raises(ValueError, match="num_envs must be at least 1"):
            BasketThrowVectorEnv(num_envs=n, **SMALL)
    with pytest.raises(ValueError, match="num_envs must be at least 1"):
        gym.make_vec(ENV_ID, num_envs=0, vectorization_mode="vector_entry_point", **SMALL)
    for n in (1.5, True):
        with pytest.raises(TypeError, match="num_envs must be an integer"):
            BasketThrowVectorEnv(num_envs=n, **SMALL)
    with pytest.raises(ValueError, match="autoreset_mode must be"):
        BasketThrowVectorEnv(num_envs=1, autoreset_mode="later", **SMALL)
    with pytest.raises(ValueError, match="max_force"):
        BasketThrowVectorEnv(num_envs=1, max_force=-1.0, **SMALL)
    venv = BasketThrowVectorEnv(num_envs=2, **SMALL)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((2, 12)))
    venv.reset()
    expected = r"actions must have shape \(2, 12\) or \(2, 4, 3\) \(the forces on the four"
    for shape in ((12,), (3, 12), (2, 3), (2, 4, 4)):
        with pytest.raises(ValueError, match=expected + r".*got shape " + re.escape(str(shape))):
            venv.step(np.zeros(shape))
    bad = np.zeros((2, 12))
    bad[1, 3] = np.inf
    with pytest.raises(ValueError, match="sub-environment 1: action must be finite"):
        venv.step(bad)
    with pytest.raises(ValueError, match="actions must be numbers"):
        venv.step("left")
    with pytest.raises(ValueError, match=r"reset_mask'\] must be a bool array of shape \(2,\)"):
        venv.reset(options={"reset_mask": np.array([True])})
    with pytest.raises(ValueError, match="seed must be an int or a list of 2"):
        venv.reset(seed=[1, 2, 3])
    venv.step(np.zeros((2, 4, 3)))  # both action forms are accepted


def test_sb3_vec_env_and_ppo_through_it(one_thread):
    """stable-baselines3's PPO learns on the adapter for 240 environment steps (80 episodes of
    30 simulator steps, 4 sub-environments); every episode ends with its record."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from diffcloth.envs.sb3_vec_env import ThrowVecEnv

    venv = ThrowVecEnv(num_envs=4, **SMALL)
    assert venv.num_envs == 4 and venv.observation_space.shape == (6 * 25 + 1,)
    with pytest.raises(ValueError, match="SAME_STEP"):
        ThrowVecEnv(BasketThrowVectorEnv(num_envs=2, **SMALL))
    logs = []

    class Collect(BaseCallback):
        def _on_step(self):
            for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
                assert ("episode_log" in info) == bool(done)
                if done:
                    assert info["terminal_observation"].shape == (151,)
                    assert not info["TimeLimit.truncated"]
                    logs.append(info["episode_log"])
            return True

    model = PPO("MlpPolicy", venv, n_steps=6, batch_size=24, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=240, callback=Collect())
    assert len(logs) == 80 and all(e["steps"] == 30 for e in logs)
    assert all(len(e["actions"]) == 3 and torch.isfinite(e["final_x"]).all() for e in logs)
    assert venv.get_attr("render_mode") == [None] * 4
    assert venv.env_is_wrapped(gym.Wrapper) == [False] * 4
    venv.close()


def test_readme_vector_env_snippet_runs():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = text.split("### The vector environment", 1)[1].split("\n### ", 1)[0]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    namespace = {}
    exec(compile(code, "README.md (The vector environment)", "exec"), namespace)
    assert namespace["obs"].shape == (4, 151) and namespace["reward"].shape == (4,)
    assert np.array_equal(namespace["reward"], -namespace["info"]["distance"])
