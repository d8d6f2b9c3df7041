"""The PPO baseline of the throw on Ray RLlib, as the paper ran it: RLlib's PPO on
``diffcloth/BasketThrow-v0``, its environments stepped by env runners that are Ray workers
(processes of a local Ray instance, or of a cluster with ``address``), the learner in the
driver. The settings are those of the stable-baselines3 baseline (:mod:`.ppo`): 16 episodes
per update, 10 epochs over one minibatch of the update's 48 environment steps, learning rate
3e-4, gamma 1, GAE lambda 0.95, clip 0.2, value-loss weight 0.5, gradient norm clipped at 0.5,
no KL penalty, two 64-unit tanh layers for the policy and for the value function.

Each env runner's environment sends every finished episode's record (the wrapper of
:func:`~diffcloth.control.ppo.episode_log_wrapper`) to a small Ray actor of the driver's,
which the driver drains after each training iteration into the same
:class:`~diffcloth.control.recorder.Recorder` as the other methods', so the table's row and
the curves are those of every episode the runners played. Needs the ``rllib`` extra
(``pip install "diffcloth[rllib]"``), imported when :func:`run_ppo_rllib` is called.

With ``checkpoint`` (a folder) the run saves the algorithm (RLlib's checkpoint: the policy,
the optimizer, the counters) and the record so far every ``checkpoint_every`` training
iterations and at the end; ``resume=True`` continues from that folder's checkpoint (same
task, seed, force and runners) up to the new budget, the wall time counted on from the
saved one. A resumed run is not the same run to the bit as an uninterrupted one (the env
runners' random streams restart), but no episode is lost or counted twice.
"""

from __future__ import annotations

import json
import shutil
import time
import uuid
from pathlib import Path

import torch

from ..envs.basket_throw import ThrowTask
from .ppo import env_kwargs, episode_log_wrapper, episodes_per_update, record_episode
from .recorder import Recorder

__all__ = ["INSTALL_HINT", "run_ppo_rllib"]

INSTALL_HINT = 'pip install "diffcloth[rllib]"'
ENV_NAME = "diffcloth-basket-throw"  # the environment's name in RLlib's registry


def _require_rllib():
    try:
        import ray
        from ray.rllib.algorithms.ppo import PPOConfig
    except ImportError as e:
        raise ImportError(f"the RLlib PPO baseline needs Ray RLlib: {INSTALL_HINT}") from e
    return ray, PPOConfig


def _make_env(config: dict):
    """In an env runner: one throw environment on one torch thread, each finished episode's
    record sent to the driver's collector (the actor named ``config["collector"]``)."""
    import gymnasium as gym
    import ray
    import torch

    from ..envs import ENV_ID  # registers the environment (and loads the extension)

    torch.set_num_threads(1)
    kwargs = {k: v for k, v in config.items() if k != "collector"}
    collector = ray.get_actor(config["collector"]) if config.get("collector") else None

    def send(record: dict) -> None:
        if collector is not None:
            collector.add.remote(record)

    return episode_log_wrapper(gym.make(ENV_ID, **kwargs), send)


def _collector_class(ray):
    @ray.remote(num_cpus=0)
    class EpisodeCollector:
        """The finished episodes' records, in the order they arrive."""

        def __init__(self):
            self.records = []

        def add(self, record: dict) -> None:
            self.records.append(record)

        def drain(self) -> list:
            out, self.records = self.records, []
            return out

    return EpisodeCollector


_RECORDER_FIELDS = ("curve", "best", "best_sample", "first_in_basket", "forward_seconds",
                    "steps", "totals")


def _save_checkpoint(folder: Path, algo, rec: Recorder, settings: dict, per_update: int,
                     iterations: int, wall: float) -> None:
    """The algorithm and the record so far into ``folder`` (written beside and then swapped
    in, so an interruption while saving keeps the previous checkpoint)."""
    folder.mkdir(parents=True, exist_ok=True)
    algo.save_to_path(str((folder / "algorithm.new").resolve()))
    torch.save({k: getattr(rec, k) for k in _RECORDER_FIELDS}, folder / "record.pt.new")
    (folder / "state.json.new").write_text(json.dumps(
        {"settings": settings, "episodes_per_update": per_update, "iterations": iterations,
         "wall": wall, "episodes": len(rec.curve)}, indent=1))
    old = folder / "algorithm.old"
    if (folder / "algorithm").exists():
        (folder / "algorithm").rename(old)
    (folder / "algorithm.new").rename(folder / "algorithm")
    (folder / "record.pt.new").replace(folder / "record.pt")
    (folder / "state.json.new").replace(folder / "state.json")
    if old.exists():
        shutil.rmtree(old)


def _load_checkpoint(folder: Path, settings: dict) -> tuple[dict, dict]:
    """The saved state and record of ``folder``; ``ValueError`` if there is none or it was
    made with other settings."""
    try:
        state = json.loads((folder / "state.json").read_text())
        record = torch.load(folder / "record.pt", weights_only=False)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"no PPO checkpoint to resume in {folder}: {e}") from None
    if state["settings"] != settings:
        raise ValueError(f"the PPO checkpoint in {folder} was made with other settings "
                         f"({state['settings']}, this run: {settings})")
    return state, record


def run_ppo_rllib(task: ThrowTask, episodes: int, seed: int, max_force: float, log=print,
                  env_runners: int = 2, log_every: int = 10, address: str | None = None,
                  checkpoint: str | Path | None = None, checkpoint_every: int = 25,
                  resume: bool = False) -> tuple[dict, Recorder]:
    """RLlib's PPO on ``diffcloth/BasketThrow-v0`` for at least ``episodes`` episodes, on
    ``env_runners`` (>= 1) env runners of one CPU each (Ray workers, one environment each),
    connected to Ray at ``address`` (:func:`diffcloth.distributed.connect`: else
    ``RAY_ADDRESS``, else a local instance). Every finished episode goes into the recorder.
    ``checkpoint``, ``checkpoint_every`` and ``resume``: see the module's text."""
    for name, value in (("episodes", episodes), ("env_runners", env_runners),
                        ("checkpoint_every", checkpoint_every)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if resume and checkpoint is None:
        raise ValueError("resume needs the checkpoint folder")
    folder = None if checkpoint is None else Path(checkpoint)
    env_config = env_kwargs(task, max_force)
    settings = {"task": env_config, "seed": seed, "env_runners": env_runners}
    saved = _load_checkpoint(folder, settings) if resume else None
    # a resumed run keeps its updates' size (that of its first budget)
    per_update = episodes_per_update(episodes) if saved is None else saved[0]["episodes_per_update"]
    ray, PPOConfig = _require_rllib()
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.tune.registry import register_env

    from ..distributed import connect

    started_ray = not ray.is_initialized()
    connect(address)
    rec = Recorder("ppo_rllib")
    name = f"diffcloth-ppo-episodes-{uuid.uuid4().hex}"
    collector = _collector_class(ray).options(name=name).remote()
    register_env(ENV_NAME, _make_env)
    batch = per_update * task.intervals  # environment steps per update, over all runners
    config = (
        PPOConfig()
        .environment(ENV_NAME, env_config={**env_config, "collector": name})
        .framework("torch")
        .env_runners(num_env_runners=env_runners, num_envs_per_env_runner=1,
                     num_cpus_per_env_runner=1, rollout_fragment_length="auto")
        .learners(num_learners=0)
        .training(train_batch_size_per_learner=batch, minibatch_size=batch, num_epochs=10,
                  lr=3e-4, gamma=1.0, lambda_=0.95, clip_param=0.2, vf_loss_coeff=0.5,
                  vf_clip_param=float("inf"), entropy_coeff=0.0, use_kl_loss=False,
                  grad_clip=0.5, grad_clip_by="global_norm")
        .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=[64, 64],
                                                   fcnet_activation="tanh",
                                                   vf_share_layers=False))
        .debugging(seed=seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=1)
    )
    algo = None
    iterations, wall0 = 0, 0.0
    if saved is not None:
        state, record = saved
        for k in _RECORDER_FIELDS:
            setattr(rec, k, record[k])
        iterations, wall0 = state["iterations"], state["wall"]
        rec.t0 -= wall0
        log(f"ppo_rllib: resuming at episode {len(rec.curve)}, iteration {iterations}, "
            f"{wall0:.0f} s")
    t0 = time.time()
    try:
        algo = config.build_algo()
        if saved is not None:
            algo.restore_from_path(str((folder / "algorithm").resolve()))
        while len(rec.curve) < episodes:
            algo.train()
            iterations += 1
            for e in sorted(ray.get(collector.drain.remote()), key=lambda r: r["time"]):
                record_episode(task, rec, e, max_force, log, log_every,
                               wall=wall0 + e["time"] - t0)
            if folder is not None and (iterations % checkpoint_every == 0
                                       or len(rec.curve) >= episodes):
                _save_checkpoint(folder, algo, rec, settings, per_update, iterations,
                                 wall0 + time.time() - t0)
    finally:
        if algo is not None:
            algo.stop()
        ray.kill(collector)
        if started_ray:
            ray.shutdown()
    return rec.result(episodes=len(rec.curve), env_steps=len(rec.curve) * task.intervals,
                      simulator_steps=rec.steps, episodes_per_update=per_update,
                      train_batch_size=batch, iterations=iterations, env_runners=env_runners,
                      seed=seed, max_force=max_force, framework="rllib",
                      ray_version=ray.__version__, resumed_at=(
                          None if saved is None else saved[0]["episodes"])), rec
