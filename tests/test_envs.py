"""The basket throw as a Gymnasium environment: registration, the checker, rewards, resets;
gymnasium stays optional for the rest of the package."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from diffcloth.collision import record_status
from diffcloth.envs import ENV_ID, BasketThrowEnv

# A small version of the task: a 4x4 cloth, three actions of 5 steps, 30 steps in all.
SMALL = dict(resolution=4, interval_steps=5, intervals=3, episode_steps=30)


def test_registered_and_made():
    assert ENV_ID in gym.registry
    env = gym.make(ENV_ID, **SMALL)
    assert isinstance(env.unwrapped, BasketThrowEnv)
    n = env.unwrapped.task.num_vertices
    assert n == 25
    assert env.observation_space.shape == (6 * n + 1,)
    assert env.action_space.shape == (12,)
    assert env.action_space.dtype == np.float32 and env.observation_space.dtype == np.float32
    env.close()


def test_default_env_is_the_paper_task():
    env = BasketThrowEnv()
    task = env.task
    assert task.num_vertices == 81 and task.num_steps == 700
    assert task.interval_steps == 100 and task.intervals == 3
    assert task.sim.dt == pytest.approx(0.01)


@pytest.mark.filterwarnings("ignore:.*Box observation space (min|max)imum value")
def test_check_env():
    # the observation space is unbounded (a missed throw falls without limit): the checker
    # warns about that, nothing else
    env = BasketThrowEnv(**SMALL)
    check_env(env, skip_render_check=True)


def test_random_steps_rewards_and_termination():
    env = BasketThrowEnv(**SMALL)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    env.action_space.seed(3)
    with record_status() as log:  # every collision response of the episode, counted apart
        for k in range(3):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
            assert reward <= 0 and reward == pytest.approx(-info["distance"])
            assert info["error"] == pytest.approx(info["distance"] / 0.7)
            assert terminated == (k == 2) and not truncated
    # the episode's counts are those of its steps' collision responses
    assert len(log) == info["steps"]
    assert info["fallbacks"] == sum(s.fallback for s in log)
    assert info["fallback_zones"] == sum(s.fallback_zones for s in log)
    assert info["bounded_zones"] == sum(s.bounded_zones for s in log)
    assert info["steps"] == 30
    assert obs[-1] == pytest.approx(1.0)
    with pytest.raises(RuntimeError, match="terminated"):
        env.step(env.action_space.sample())


def test_reward_is_the_distance_of_the_centre_of_mass():
    env = BasketThrowEnv(**SMALL)
    obs, _ = env.reset()
    n = env.task.num_vertices
    rel = obs[: 3 * n].reshape(n, 3).astype(np.float64)  # positions relative to the goal
    m = env.task.masses.numpy()
    start = np.linalg.norm((m[:, None] * rel).sum(0) / m.sum())
    assert start == pytest.approx(np.hypot(3.35, 2.7), rel=1e-5)  # on the table, 3.35 m off
    _, reward, *_ = env.step(np.zeros(12, dtype=np.float32))
    assert reward == pytest.approx(-start, abs=0.05)  # at rest on the table


def test_reset_is_deterministic():
    env = BasketThrowEnv(**SMALL)
    actions = np.random.default_rng(0).uniform(-1, 1, (3, 12)).astype(np.float32)
    runs = []
    for seed in (1, 1, 2):
        obs0, _ = env.reset(seed=seed)
        rewards = [env.step(a)[1] for a in actions]
        runs.append((obs0, rewards, env._observation()))
    for obs0, rewards, last in runs[1:]:
        np.testing.assert_array_equal(obs0, runs[0][0])
        assert rewards == runs[0][1]
        np.testing.assert_array_equal(last, runs[0][2])


def test_intersection_counts_in_info():
    env = BasketThrowEnv(**SMALL, check_intersections_every=5)
    env.reset()
    *_, info = env.step(np.zeros(12, dtype=np.float32))
    assert info["intersection_checks"] == 1 and info["intersections_max"] == 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="max_force"):
        BasketThrowEnv(max_force=0.0, **SMALL)
    with pytest.raises(ValueError, match="control window"):
        BasketThrowEnv(resolution=4, interval_steps=20, intervals=3, episode_steps=30)
    env = BasketThrowEnv(**SMALL)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(12, dtype=np.float32))


def test_diffcloth_imports_without_gymnasium():
    code = ("import sys; sys.modules['gymnasium'] = None\n"
            "import diffcloth, diffcloth.envs\n"
            "from diffcloth.envs import ThrowTask, build_scene\n"
            "assert 'gymnasium' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
            "build_scene()\n"
            "try:\n"
            "    diffcloth.envs.BasketThrowEnv\n"
            "except ImportError as e:\n"
            "    assert 'diffcloth[rl]' in str(e)\n"
            "else:\n"
            "    raise AssertionError('no ImportError')\n")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_env_runs_the_experiments_episode_loop():
    """The environment and the experiment's episodes step through the same loop
    (diffcloth.control.episode.simulate): the same actions give the same final state to the
    bit, and the episode's counts are the sum of the steps' infos."""
    import torch

    from diffcloth.control import StepCounts, replay_controller, run_episode

    env = BasketThrowEnv(**SMALL, max_force=0.5, check_intersections_every=5)
    env.reset()
    actions = np.random.default_rng(4).uniform(-1, 1, (3, 12)).astype(np.float32)
    total = StepCounts()
    for a in actions:
        *_, info = env.step(a)
        total.add(StepCounts(fallback_steps=info["fallbacks"],
                             fallback_zones=info["fallback_zones"],
                             bounded_zones=info["bounded_zones"],
                             intersections_max=info["intersections_max"],
                             intersection_checks=info["intersection_checks"],
                             checks_intersected=info["checks_intersected"]))
    assert env.episode_counts.stats() == total.stats()
    assert total.intersection_checks == 6
    task = env.task
    forces = torch.zeros((task.num_steps, 4, 3), dtype=torch.float64)
    per_interval = torch.from_numpy(np.clip(actions.astype(np.float64), -1, 1) * 0.5)
    forces[:15] = per_interval.reshape(3, 4, 3).repeat_interleave(5, dim=0)
    with torch.no_grad():
        ep = run_episode(task, replay_controller(forces), check_every=5)
    assert torch.equal(ep.final_x, env._state.x)
    assert ep.stats() == total.stats()


def test_action_shape_is_named():
    env = BasketThrowEnv(**SMALL)
    env.reset()
    with pytest.raises(ValueError, match=r"action must have shape \(12,\) or \(4, 3\) \(the "
                       r"forces on the four corners, x, y, z each\), got shape \(3,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"action must be finite"):
        env.step(np.full(12, np.nan))
    with pytest.raises(ValueError, match=r"action must be numbers of shape \(12,\)"):
        env.step("left")
    env.step(np.zeros((4, 3)))  # both forms are accepted
