"""Motion control, the paper's Table 3: throw a cloth over a wall into a basket.

A 0.7 m cloth (8x8 cells) lies on a table; forces on its four corners, one 3-vector per corner
for each of the first three seconds, must put its centre of mass at the bottom of a basket
3 m away, behind a wall, at the end of a 7 s episode (700 steps of 10 ms, collisions and
self-collision on). The scene is :func:`build_scene` (:mod:`diffcloth.envs.basket_throw`). Four
methods:

* ``point_mass``: the cloth as one point mass, obstacles ignored; at every step of the control
  window the force that steers it to the goal at the end of the episode (the minimum-effort
  control of the point mass under gravity, forces only in the window, recomputed each step
  on the point-mass model); that force, a quarter on each corner, drives the cloth in the
  simulator. The variant that brings the point mass to rest at the goal at the end of the
  window is reported beside it.
* ``ours``: the 36 corner forces optimized through the simulator (Adam on the loss's analytic
  gradient, norm-clipped), starting from the point-mass plan with one force per interval
  (``--start point_mass``, the least-norm piecewise-constant force that takes the point mass
  to the goal, found in closed form without a simulation) or from the forces that carry the
  cloth's weight (``--start weight``).
* ``ours_fc``: a two-layer fully connected network maps the mesh state (positions relative to
  the goal, velocities, the interval) at the start of each control interval to the corner
  forces, trained through the simulator end to end; its output is added to the same start.
* ``ppo``: PPO (stable-baselines3) on the Gymnasium environment ``diffcloth/BasketThrow-v0``
  (:mod:`diffcloth.envs`), one action per control interval.

For both gradient methods, once a sample has put the cloth in the basket (error under 50%),
a sample that does worse than the best so far goes back to the best controls and halves the
step. Writes ``motion_control.json``, ``motion_control.md``, ``errors_vs_samples.png``,
``best_throw_filmstrip.png``, ``best_throw.gif`` (side and 3-D views), ``best_throw_3d.gif``
(diffcloth.viz's animation with the obstacles) and ``best_throw_frames/*.obj`` into
``--out``.

Examples::

    python experiments/motion_control.py --quick
    python experiments/motion_control.py --methods point_mass ours ours_fc --samples 100
    python experiments/motion_control.py --methods ppo --ppo-episodes 300 --out results/ppo
    python experiments/motion_control.py --merge results/full/motion_control.json \
        results/ppo/motion_control.json --out results/table3
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import diffcloth as dc
from diffcloth.envs.basket_throw import (
    BASKET_BOTTOM,
    CLOTH_SIZE,
    ThrowTask,
    build_scene,
)
from diffcloth.runinfo import machine_info, output_dir, positive_int, save_json
from diffcloth.tensors import DTYPE

__all__ = ["METHODS", "PAPER_TABLE", "build_scene", "main", "run_episode"]

METHODS = ("point_mass", "ours", "ours_fc", "ppo")
LABELS = {"point_mass": "point mass", "ours": "ours", "ours_fc": "ours + FC", "ppo": "PPO"}
# The paper's Table 3: error (%) and samples (full simulations) to reach it; None = "-".
PAPER_TABLE = {"point_mass": (111, None), "ppo": (432, 10000), "ours": (17, 53),
               "ours_fc": (39, 108)}
IN_BASKET = 0.5  # error below which the cloth lies in the basket
CHECK_EVERY = 10  # steps between intersection checks


def rss_mb() -> float:
    """The resident set size of this process now, MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# --- episodes ----------------------------------------------------------------------------------
@dataclass
class Episode:
    """One full simulation: the final state, its loss and error, what the steps reported."""

    final_x: torch.Tensor
    loss: torch.Tensor
    error: float
    forward_seconds: float
    steps: int
    fallback_steps: int = 0
    fallback_zones: int = 0
    bounded_zones: int = 0
    intersections_max: int = 0
    intersection_checks: int = 0
    checks_intersected: int = 0
    corner_forces: torch.Tensor | None = None  # (steps, 4, 3) as applied, detached
    frames: list = field(default_factory=list)  # (x, v) every frame_steps steps
    backward_seconds: float = 0.0
    com: list | None = None  # the final centre of mass (m)

    def stats(self) -> dict:
        return {"fallback_steps": self.fallback_steps, "fallback_zones": self.fallback_zones,
                "bounded_zones": self.bounded_zones,
                "intersections_max": self.intersections_max,
                "intersection_checks": self.intersection_checks,
                "checks_intersected": self.checks_intersected}


def run_episode(task: ThrowTask, controller, record: bool = False,
                check_every: int = CHECK_EVERY) -> Episode:
    """Simulate one episode. ``controller(step, state)`` returns the ``(4, 3)`` corner forces
    (N) of that step (a tensor that may require grad) or ``None`` (no force). Counts the
    steps' fallbacks and, every ``check_every`` steps, the edge-triangle intersections; with
    ``record``, keeps positions and velocities every ``frame_steps`` steps."""
    sim = task.sim
    n = task.num_vertices
    state = sim.reset()
    ep = Episode(final_x=state.x, loss=torch.zeros(()), error=float("nan"), forward_seconds=0.0,
                 steps=task.num_steps)
    applied = torch.zeros((task.num_steps, 4, 3), dtype=DTYPE)
    frame_steps = task.scene.frame_steps
    if record:
        ep.frames.append((state.x.detach().clone(), state.v.detach().clone()))
    t0 = time.perf_counter()
    check_seconds = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fallbacks are counted instead
        for k in range(task.num_steps):
            f = controller(k, state)
            force = None
            if f is not None:
                applied[k] = f.detach()
                force = torch.zeros((n, 3), dtype=DTYPE).index_copy(0, task.corners, f)
            state = sim.step(state, force)
            st = state.status
            ep.fallback_steps += int(st.fallback)
            ep.fallback_zones += st.fallback_zones
            ep.bounded_zones += st.bounded_zones
            if check_every and (k + 1) % check_every == 0:
                c0 = time.perf_counter()
                hits = len(sim.intersections(state))
                check_seconds += time.perf_counter() - c0
                ep.intersection_checks += 1
                ep.checks_intersected += int(hits > 0)
                ep.intersections_max = max(ep.intersections_max, hits)
            if record and (k + 1) % frame_steps == 0:
                ep.frames.append((state.x.detach().clone(), state.v.detach().clone()))
    ep.final_x = state.x
    ep.com = task.centre_of_mass(state.x.detach()).tolist()
    ep.loss = task.loss(state.x)
    ep.error = task.error(state.x)
    ep.forward_seconds = time.perf_counter() - t0 - check_seconds
    ep.corner_forces = applied
    return ep


def interval_controller(task: ThrowTask, u: torch.Tensor):
    """The controller of per-interval corner forces ``u`` ``(K, 4, 3)``."""
    window = u.shape[0] * task.interval_steps

    def control(step, state):
        return u[step // task.interval_steps] if step < window else None

    return control


def replay_controller(forces: torch.Tensor):
    """The controller that applies recorded per-step corner forces ``(steps, 4, 3)``."""
    active = forces.detach().abs().sum(dim=(1, 2)) > 0

    def control(step, state):
        return forces[step] if step < forces.shape[0] and bool(active[step]) else None

    return control


def weight_forces(task: ThrowTask) -> torch.Tensor:
    """``(K, 4, 3)``: each corner carrying a quarter of the cloth's weight (the start of both
    gradient methods)."""
    u = torch.zeros((task.intervals, 4, 3), dtype=DTYPE)
    u[..., 2] = -float(task.scene.gravity[2]) * task.total_mass / 4
    return u


# --- optimization through the simulator ---------------------------------------------------
class Recorder:
    """Learning curve and totals of one method."""

    def __init__(self, name: str):
        self.name = name
        self.t0 = time.perf_counter()
        self.curve: list[dict] = []
        self.best: Episode | None = None
        self.best_sample = 0
        self.first_in_basket = None
        self.forward_seconds = 0.0
        self.backward_seconds = 0.0
        self.steps = 0
        self.backward_steps = 0
        self.totals = {k: 0 for k in ("fallback_steps", "fallback_zones", "bounded_zones",
                                      "checks_intersected", "intersection_checks")}
        self.intersections_max = 0

    def add(self, ep: Episode, extra: dict | None = None, wall: float | None = None):
        sample = len(self.curve) + 1
        self.forward_seconds += ep.forward_seconds
        self.steps += ep.steps
        for k in self.totals:
            self.totals[k] += getattr(ep, k)
        self.intersections_max = max(self.intersections_max, ep.intersections_max)
        if self.best is None or ep.error < self.best.error:
            self.best, self.best_sample = ep, sample
        if self.first_in_basket is None and ep.error < IN_BASKET:
            self.first_in_basket = sample
        row = {"sample": sample, "error": 100 * ep.error, "best": 100 * self.best.error,
               "wall": (time.perf_counter() - self.t0) if wall is None else wall,
               "fallback_steps": ep.fallback_steps, "bounded_zones": ep.bounded_zones,
               "intersections_max": ep.intersections_max}
        row.update(extra or {})
        self.curve.append(row)
        return row

    def add_backward(self, seconds: float, steps: int):
        self.backward_seconds += seconds
        self.backward_steps += steps

    def result(self, **extra) -> dict:
        best = self.best
        fwd = self.forward_seconds / max(self.steps, 1)
        out = {
            "label": LABELS[self.name],
            "best_error": 100 * best.error if best else None,
            "samples_to_best": self.best_sample,
            "first_in_basket": self.first_in_basket,
            "samples": len(self.curve),
            "wall_time": time.perf_counter() - self.t0,
            "seconds_per_step_forward": fwd,
            "seconds_per_step_forward_backward": (
                fwd + self.backward_seconds / self.backward_steps if self.backward_steps
                else None),
            "steps_simulated": self.steps,
            "fallback_steps": self.totals["fallback_steps"],
            "fallback_zones": self.totals["fallback_zones"],
            "bounded_zones": self.totals["bounded_zones"],
            "intersections_max": self.intersections_max,
            "intersection_checks": self.totals["intersection_checks"],
            "checks_intersected": self.totals["checks_intersected"],
            "best_episode": best.stats() if best else None,
            "best_final_com": None if best is None else best.com,
            "curve": self.curve,
        }
        out.update(extra)
        return out


def optimize(task: ThrowTask, name: str, params: list[torch.Tensor], controller, samples: int,
             lr: float, clip: float, log=print, memory: dict | None = None,
             max_halvings: int = 6) -> Recorder:
    """Adam on ``params`` through the simulator, ``samples`` episodes. ``controller()``
    returns the episode's controller (built from ``params``). Once a sample has put the cloth
    in the basket, a sample worse than the best goes back to the best parameters and halves
    the step (taken at once from the best's gradient, no sample spent), down to
    ``lr / 2**max_halvings``; at that step, a worse sample is stepped from as any other (the
    landing is chaotic: below some step, no smaller one does better)."""
    rec = Recorder(name)
    opt = torch.optim.Adam(params, lr=lr)
    best_loss, best_params, best_grads = math.inf, None, None
    for i in range(samples):
        rss0 = rss_mb()
        ep = run_episode(task, controller())
        loss = float(ep.loss.detach())
        worse = loss > best_loss and best_loss < 0.5 * (IN_BASKET * CLOTH_SIZE) ** 2
        step_lr = opt.param_groups[0]["lr"]
        if worse and step_lr > lr / 2**max_halvings * 1.5:
            ep.loss, ep.final_x = ep.loss.detach(), ep.final_x.detach()  # frees the graph
            rec.add(ep, {"lr": step_lr, "backtrack": True})
            with torch.no_grad():
                for p, b in zip(params, best_params):
                    p.copy_(b)
            opt = torch.optim.Adam(params, lr=step_lr / 2)
            for p, g in zip(params, best_grads):
                p.grad = g.clone()
            opt.step()
            log(f"{name} sample {i + 1}: error {100 * ep.error:.1f}% (worse than the best, "
                f"{100 * rec.best.error:.1f}%): back to the best, step {step_lr / 2:.3g}")
            continue
        rss_graph = rss_mb()
        factors = dc.ops.factor_memory()
        opt.zero_grad()
        t0 = time.perf_counter()
        ep.loss.backward()
        ep.backward_seconds = time.perf_counter() - t0
        rec.add_backward(ep.backward_seconds, ep.steps)
        if memory is not None and not memory:
            memory.update({"rss_before_mb": rss0, "rss_after_forward_mb": rss_graph,
                           "rss_after_backward_mb": rss_mb(), "peak_rss_mb": peak_rss_mb(),
                           "graph_mb": rss_graph - rss0, "keep_factors": task.keep_factors,
                           "factors_kept": factors["factors"],
                           "factor_memory_mb": factors["bytes"] / 2**20})
        gnorm = float(torch.nn.utils.clip_grad_norm_(params, clip))
        ep.loss, ep.final_x = ep.loss.detach(), ep.final_x.detach()
        row = rec.add(ep, {"lr": step_lr, "grad_norm": gnorm})
        if loss < best_loss:
            best_loss = loss
            best_params = [p.detach().clone() for p in params]
            best_grads = [p.grad.detach().clone() for p in params]
        log(f"{name} sample {i + 1}: error {row['error']:.1f}% (best {row['best']:.1f}%), "
            f"|grad| {gnorm:.3g}, {ep.forward_seconds:.1f} s + {ep.backward_seconds:.1f} s")
        opt.step()
    return rec


def point_mass_interval_forces(task: ThrowTask) -> torch.Tensor:
    """``(K, 4, 3)``: the per-interval corner forces of the point-mass plan: the cloth as one
    point mass of its mass under gravity (obstacles ignored), at rest at its centre of mass,
    and the least-norm piecewise-constant force (one per control interval, a quarter on each
    corner) whose motion ends at the goal at the end of the episode. Analytic: no simulation.

    With the simulator's semi-implicit Euler, ``x_N = x_0 + dt^2 sum_{i<N} (N - i) a_i``, and
    a force constant over interval k adds ``dt^2 s_k c_k`` with ``s_k`` the sum of ``N - i``
    over its steps; the least-norm ``c`` meeting ``x_N = goal`` is ``c_k = s_k r / |s|^2``.
    """
    dt, steps, n = task.sim.dt, task.num_steps, task.interval_steps
    g = task.scene.gravity.detach().to(DTYPE)
    x0 = task.centre_of_mass(task.sim.model.x0).to(DTYPE)
    i = torch.arange(steps, dtype=DTYPE)
    free = x0 + dt**2 * g * (steps - i).sum()
    s = torch.stack([(steps - i[k * n:(k + 1) * n]).sum() for k in range(task.intervals)])
    c = s[:, None] * (task.goal.to(DTYPE) - free) / (dt**2 * (s**2).sum())
    return (task.total_mass * c / 4)[:, None, :].expand(-1, 4, 3).clone()


STARTS = {"weight": weight_forces, "point_mass": point_mass_interval_forces}


def run_ours(task: ThrowTask, samples: int, lr: float, clip: float, log=print,
             memory: dict | None = None, start: str = "point_mass") -> dict:
    if start not in STARTS:
        raise ValueError(f"start must be one of {sorted(STARTS)}, got {start!r}")
    u = STARTS[start](task).requires_grad_(True)
    rec = optimize(task, "ours", [u], lambda: interval_controller(task, u), samples, lr, clip,
                   log, memory)
    return rec.result(lr=lr, clip=clip, start=start), rec


class CornerForceNet(torch.nn.Module):
    """Two fully connected layers from the mesh state to the corner forces: the input is the
    positions relative to the goal (over ``pos_scale``), the velocities (over ``vel_scale``) and
    the interval's index over the number of intervals; the output, times ``force_scale``,
    is added to ``base`` ``(K, 4, 3)`` (the start of ours). The output layer
    starts at zero, so the network starts at ``base``."""

    def __init__(self, num_vertices: int, base: torch.Tensor, hidden: int = 64,
                 force_scale: float = 0.1, pos_scale: float = 3.5, vel_scale: float = 5.0):
        super().__init__()
        self.fc1 = torch.nn.Linear(6 * num_vertices + 1, hidden, dtype=DTYPE)
        self.fc2 = torch.nn.Linear(hidden, 12, dtype=DTYPE)
        torch.nn.init.zeros_(self.fc2.weight)
        torch.nn.init.zeros_(self.fc2.bias)
        self.register_buffer("base", base.clone())
        self.force_scale, self.pos_scale, self.vel_scale = force_scale, pos_scale, vel_scale

    def forward(self, x: torch.Tensor, v: torch.Tensor, goal: torch.Tensor,
                interval: int) -> torch.Tensor:
        k = torch.tensor([interval / self.base.shape[0]], dtype=DTYPE)
        s = torch.cat([((x - goal) / self.pos_scale).reshape(-1),
                       (v / self.vel_scale).reshape(-1), k])
        out = self.fc2(torch.tanh(self.fc1(s))).reshape(4, 3)
        return self.base[interval] + self.force_scale * out


def run_ours_fc(task: ThrowTask, samples: int, lr: float, clip: float, hidden: int,
                seed: int, log=print, start: str = "point_mass") -> dict:
    if start not in STARTS:
        raise ValueError(f"start must be one of {sorted(STARTS)}, got {start!r}")
    torch.manual_seed(seed)
    net = CornerForceNet(task.num_vertices, STARTS[start](task), hidden=hidden)

    def controller():
        cache = {}

        def control(step, state):
            k = step // task.interval_steps
            if k >= task.intervals:
                return None
            if k not in cache:
                cache[k] = net(state.x, state.v, task.goal, k)
            return cache[k]

        return control

    rec = optimize(task, "ours_fc", list(net.parameters()), controller, samples, lr, clip, log)
    return rec.result(lr=lr, clip=clip, hidden=hidden, seed=seed,
                      parameters=sum(p.numel() for p in net.parameters()),
                      start=start), rec


def point_mass_forces(task: ThrowTask, arrival: str = "end") -> torch.Tensor:
    """``(window steps, 3)``: the total force that steers the cloth, seen as one point mass
    of the cloth's mass under gravity (obstacles ignored), to the goal, recomputed at every
    step of the control window on the point-mass model (advanced with the simulator's
    semi-implicit Euler).

    ``arrival="end"``: to the goal at the end of the episode, forces only in the window: at
    each step the least-squares (minimum-effort) control sequence over the rest of the window
    whose free flight afterwards ends at the goal, of which the current step's force is
    applied. ``arrival="window"``: to rest at the goal at the end of the window (the
    minimum-effort law of a double integrator, ``a = 6 (goal - x - v tau) / tau^2 + 2 v /
    tau`` for the remaining time ``tau``), then free.
    """
    if arrival not in ("end", "window"):
        raise ValueError(f"arrival must be 'end' or 'window', got {arrival!r}")
    dt, mass, g = task.sim.dt, task.total_mass, task.scene.gravity.detach()
    window = task.intervals * task.interval_steps
    steps = task.num_steps
    x = task.centre_of_mass(task.sim.model.x0)
    v = torch.zeros(3, dtype=DTYPE)
    out = []
    for k in range(window):
        if arrival == "window":
            tau = (window - k) * dt
            c = 6 * (task.goal - x - v * tau) / tau**2 + 2 * v / tau - g
        else:
            # x_N = x + (N - k) dt v + dt^2 sum_{i=k}^{N-1} (N - i) a_i, a_i = g + c_i, c_i = 0
            # after the window; the least-norm c_k..c_{W-1} meeting x_N = goal is
            # c_i = lambda (N - i).
            w_all = steps - torch.arange(k, steps, dtype=DTYPE)
            w_ctl = steps - torch.arange(k, window, dtype=DTYPE)
            free = x + (steps - k) * dt * v + dt**2 * g * w_all.sum()
            c = (task.goal - free) / (dt**2 * (w_ctl**2).sum()) * w_ctl[0]
        out.append(mass * c)
        v = v + dt * (c + g)
        x = x + dt * v
    return torch.stack(out)


def _point_mass_episode(task: ThrowTask, arrival: str):
    total = point_mass_forces(task, arrival)
    per_corner = (total / 4)[:, None, :].expand(-1, 4, 3)
    forces = torch.zeros((task.num_steps, 4, 3), dtype=DTYPE)
    forces[: per_corner.shape[0]] = per_corner
    with torch.no_grad():
        ep = run_episode(task, replay_controller(forces))
    return ep, float(per_corner.norm(dim=-1).max())


def run_point_mass(task: ThrowTask, log=print) -> dict:
    """The point-mass baseline (arrival at the end of the episode); the variant that arrives
    at the end of the control window is simulated too and reported beside it."""
    rec = Recorder("point_mass")
    ep, fmax = _point_mass_episode(task, "end")
    rec.add(ep)
    log(f"point_mass: error {100 * ep.error:.1f}%")
    alt, alt_fmax = _point_mass_episode(task, "window")
    log(f"point_mass (to rest at the goal at the end of the window): error "
        f"{100 * alt.error:.1f}%")
    return rec.result(arrival="end", max_corner_force=fmax,
                      variant_window_arrival={"error": 100 * alt.error, "final_com": alt.com,
                                              "max_corner_force": alt_fmax, **alt.stats()}), rec


# --- PPO ---------------------------------------------------------------------------------------
def _ppo_env(kwargs: dict):
    """An environment of PPO's run, with one torch thread (the factory a subprocess runs),
    wrapped so that it sums the steps' counts and times and, when an episode ends, puts its
    record into ``info["episode_log"]`` (plain numbers and lists, to cross the process
    boundary under ``--ppo-envs`` > 1)."""
    import gymnasium as gym

    from diffcloth.envs import ENV_ID  # registers the environment

    class EpisodeLog(gym.Wrapper):
        def reset(self, **kw):
            self._actions = []
            self._stats = dict.fromkeys(("fallback_steps", "bounded_zones", "intersections_max",
                                         "intersection_checks", "checks_intersected"), 0)
            self._t = 0.0
            return self.env.reset(**kw)

        def step(self, action):
            t0 = time.perf_counter()
            obs, reward, term, trunc, info = self.env.step(action)
            self._t += time.perf_counter() - t0
            self._actions.append(np.clip(np.asarray(action, dtype=np.float64), -1, 1)
                                 .reshape(4, 3).tolist())
            s = self._stats
            s["fallback_steps"] += info["fallbacks"]
            s["bounded_zones"] += info["bounded_zones"]
            s["intersections_max"] = max(s["intersections_max"], info["intersections_max"])
            s["intersection_checks"] += info["intersection_checks"]
            s["checks_intersected"] += info["checks_intersected"]
            if term or trunc:
                x = self.env.unwrapped._state.x.detach()
                info = {**info, "episode_log": {
                    "final_x": x.tolist(), "error": info["error"], "steps": info["steps"],
                    "forward_seconds": self._t, "actions": self._actions, **s}}
            return obs, reward, term, trunc, info

    torch.set_num_threads(1)
    return EpisodeLog(gym.make(ENV_ID, **kwargs))


def run_ppo(task: ThrowTask, episodes: int, seed: int, max_force: float, log=print,
            envs: int = 1, log_every: int = 10):
    """PPO (stable-baselines3) on ``diffcloth/BasketThrow-v0`` for at least ``episodes``
    episodes; ``envs`` > 1 runs that many environments in subprocesses (SubprocVecEnv), each
    on one thread. Every finished episode goes into the recorder."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    rec = Recorder("ppo")
    kwargs = dict(max_force=max_force, check_intersections_every=CHECK_EVERY,
                  interval_steps=task.interval_steps, intervals=task.intervals,
                  episode_steps=task.num_steps)
    fns = [lambda: _ppo_env(kwargs) for _ in range(envs)]
    if envs > 1 and __name__ != "__main__":
        # The subprocesses cannot import this script by name: its functions go by value.
        import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    venv = SubprocVecEnv(fns) if envs > 1 else DummyVecEnv(fns)

    class Collect(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                e = info.get("episode_log")
                if e is None:
                    continue
                x = torch.tensor(e["final_x"], dtype=DTYPE)
                ep = Episode(final_x=x, loss=torch.tensor(0.0), error=e["error"],
                             forward_seconds=e["forward_seconds"], steps=e["steps"],
                             fallback_steps=e["fallback_steps"],
                             bounded_zones=e["bounded_zones"],
                             intersections_max=e["intersections_max"],
                             intersection_checks=e["intersection_checks"],
                             checks_intersected=e["checks_intersected"])
                ep.com = task.centre_of_mass(x).tolist()
                acts = torch.tensor(e["actions"], dtype=DTYPE) * max_force
                ep.corner_forces = acts.repeat_interleave(task.interval_steps, dim=0)
                row = rec.add(ep)
                if row["sample"] % log_every == 0 or row["sample"] == 1:
                    log(f"ppo episode {row['sample']}: error {row['error']:.1f}% "
                        f"(best {row['best']:.1f}%), {row['wall']:.0f} s")
            return True

    per_update = max(2, min(16, episodes // 4))  # episodes per PPO update, over all envs
    n_steps = max(1, per_update // envs) * task.intervals  # per environment
    try:
        model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=n_steps * envs,
                    n_epochs=10, learning_rate=3e-4, gamma=1.0, gae_lambda=0.95, seed=seed,
                    verbose=0, device="cpu")
        model.learn(total_timesteps=episodes * task.intervals, callback=Collect())
    finally:
        venv.close()
    return rec.result(episodes=len(rec.curve), env_steps=len(rec.curve) * task.intervals,
                      simulator_steps=rec.steps, episodes_per_update=n_steps * envs
                      // task.intervals, n_steps=n_steps, envs=envs, seed=seed,
                      max_force=max_force), rec


# --- pictures ----------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(results: dict, path: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = {"point_mass": "tab:gray", "ours": "tab:blue", "ours_fc": "tab:green",
               "ppo": "tab:red"}
    for name, res in results.items():
        curve = res["curve"]
        s = [r["sample"] for r in curve]
        w = [max(r["wall"], 1e-3) for r in curve]
        e = [r["error"] for r in curve]
        b = [r["best"] for r in curve]
        c = colours.get(name)
        for ax, xs in ((axes[0], s), (axes[1], w)):
            ax.plot(xs, e, ".", color=c, alpha=0.3, ms=3)
            ax.plot(xs, b, "-", color=c, label=f"{res['label']} ({res['best_error']:.0f}%)",
                    marker="o" if len(xs) == 1 else None)
        paper = PAPER_TABLE[name]
        if paper[1] is not None:
            axes[0].plot([paper[1]], [paper[0]], "*", color=c, ms=10)
    for ax, label in ((axes[0], "samples (full simulations)"), (axes[1], "wall time (s)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.axhline(100 * IN_BASKET, color="k", lw=0.6, ls="--")
        ax.set_xlabel(label)
        ax.set_ylabel("error (% of the cloth size)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title("best error so far (line), each sample (dots); * the paper")
    axes[1].set_title("against wall time")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _obstacle_edges(task: ThrowTask):
    x = task.sim.obstacle_positions(0.0).numpy()
    f = task.sim.obstacle_faces.numpy()
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    # drop the diagonals of the boxes' quads: keep edges along one axis
    d = np.abs(x[e[:, 0]] - x[e[:, 1]])
    e = e[(d > 1e-9).sum(axis=1) == 1]
    return x[e]


def _scene_bounds(task: ThrowTask):
    """Obstacle edges ``(E, 2, 3)`` and the bounds of the obstacles and the initial cloth."""
    segs = _obstacle_edges(task)
    pts = np.concatenate([segs.reshape(-1, 3), task.sim.model.x0.numpy()])
    lo, hi = pts.min(0) - 0.05, pts.max(0) + 0.05
    hi[2] += 1.0  # room above the table for the start of the throw
    return segs, lo, hi


def _draw_3d(ax, segs, faces, x, lo, hi, title):
    """The scene in 3D within its bounds; a cloth outside them is not drawn (mplot3d does
    not clip) and the title says where it is."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    ax.add_collection3d(Line3DCollection(segs, colors="0.4", linewidths=0.6))
    inside = bool(((x >= lo) & (x <= hi)).all())
    if inside:
        ax.plot_trisurf(x[:, 0], x[:, 1], x[:, 2], triangles=faces, color="tab:blue",
                        linewidth=0.2, edgecolor=(0, 0, 0, 0.3))
    else:
        c = x.mean(0)
        title += f" (cloth out of view, at x {c[0]:.1f}, z {c[2]:.1f} m)"
    for a, l, h in zip("xyz", lo, hi):
        getattr(ax, f"set_{a}lim")(l, h)
    ax.set_box_aspect(tuple(hi - lo), zoom=1.3)
    ax.view_init(elev=14, azim=-70)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def _draw_side(ax, segs, faces, xs, labels, path_xz=None, limits=None):
    """Side view (x, z) of the obstacles and of the cloth at each of ``xs``, labelled;
    ``limits`` ``((x0, x1), (z0, z1))`` fixes the view (else it holds everything). The axes
    are not to the same scale: a lob is much higher than the scene is long."""
    from matplotlib.collections import LineCollection, PolyCollection

    ax.add_collection(LineCollection(segs[:, :, [0, 2]], colors="0.4", linewidths=0.8))
    if path_xz is not None:
        ax.plot(path_xz[:, 0], path_xz[:, 1], "-", color="tab:orange", lw=0.8,
                label="centre of mass")
    for x, label in zip(xs, labels):
        ax.add_collection(PolyCollection(x[faces][:, :, [0, 2]], facecolors="tab:blue",
                                         edgecolors=(0, 0, 0, 0.3), linewidths=0.2))
        if label:
            c = x.mean(0)
            ax.annotate(label, (c[0], c[2]), xytext=(4, 4), textcoords="offset points",
                        fontsize=7)
    if limits is None:
        ax.autoscale_view()
    else:
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(True, alpha=0.3)


def _landing_frame(task: ThrowTask, frames) -> int:
    """The first frame whose centre of mass is inside the basket (under its rim), else the
    frame closest to the goal."""
    com = torch.stack([task.centre_of_mass(x) for x, _ in frames])
    inside = (com[:, :2].abs() < 0.49).all(1) & (com[:, 2] < 0.7)
    if bool(inside.any()):
        return int(inside.nonzero()[0])
    return int((com - task.goal).norm(dim=1).argmin())


def plot_filmstrip(task: ThrowTask, frames, title: str, path: Path) -> Path:
    """The throw: a side view of the whole flight (the cloth at the panels' times, the path
    of its centre of mass) and 3D panels of the scene (table, wall, basket) at the start, the
    push and around the landing."""
    plt = _plt()
    dt_frame = task.scene.frame_time
    last = len(frames) - 1
    land = _landing_frame(task, frames)
    times = [0.0, 0.5, 1.0, 2.0]
    idx = sorted({min(last, int(round(t / dt_frame))) for t in times}
                 | {max(0, land - 5), land, min(last, land + 8), last})
    faces = task.sim.model.faces.numpy()
    xs = [frames[i][0].numpy() for i in idx]
    segs, lo, hi = _scene_bounds(task)
    com = np.stack([task.centre_of_mass(x).numpy() for x, _ in frames])
    cols = 4
    rows = 1 + math.ceil(len(idx) / cols)
    fig = plt.figure(figsize=(4.4 * cols, 3.4 * rows))
    side = fig.add_subplot(rows, 1, 1)
    _draw_side(side, segs, faces, xs, [f"{i * dt_frame:.1f} s" for i in idx], com[:, [0, 2]])
    side.set_title("side view")
    side.legend(fontsize=7, loc="upper right")
    for j, (i, x) in enumerate(zip(idx, xs)):
        ax = fig.add_subplot(rows, cols, cols + j + 1, projection="3d")
        _draw_3d(ax, segs, faces, x, lo, hi, f"t = {i * dt_frame:.2f} s")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def save_gif(task: ThrowTask, frames, title: str, path: Path, every: int) -> Path:
    """An animated GIF (imageio) of every ``every``-th frame: the side view of the whole
    flight beside the 3D view of the scene."""
    import imageio.v3 as iio

    plt = _plt()
    sel = list(range(0, len(frames), every))
    if sel[-1] != len(frames) - 1:
        sel.append(len(frames) - 1)
    faces = task.sim.model.faces.numpy()
    segs, lo, hi = _scene_bounds(task)
    allx = np.concatenate([frames[i][0].numpy() for i in sel])
    slo = np.minimum(allx.min(0), lo) - 0.1
    shi = np.maximum(allx.max(0), hi) + 0.1
    fig = plt.figure(figsize=(9, 4.2))
    images = []
    for i in sel:
        x = frames[i][0].numpy()
        fig.clf()
        side = fig.add_subplot(1, 2, 1)
        _draw_side(side, segs, faces, [x], [""], limits=((slo[0], shi[0]), (slo[2], shi[2])))
        ax = fig.add_subplot(1, 2, 2, projection="3d")
        _draw_3d(ax, segs, faces, x, lo, hi, "")
        fig.suptitle(f"{title}  t = {i * task.scene.frame_time:.2f} s")
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    iio.imwrite(path, np.stack(images), duration=1000 * every * task.scene.frame_time,
                loop=0)
    return path


def save_scene_animation(task: ThrowTask, frames, title: str, path: Path, every: int) -> Path:
    """The throw in the 3-D view of diffcloth.viz.save_animation: the cloth with the table,
    the wall and the basket, every ``every``-th frame."""
    from diffcloth.viz import save_animation

    sel = list(range(0, len(frames), every))
    if sel[-1] != len(frames) - 1:
        sel.append(len(frames) - 1)
    sim = task.sim
    obstacles = sim.obstacle_positions(0.0)
    save_animation(path, [frames[i][0] for i in sel], [sim.model.faces],
                   [i * task.scene.frame_time for i in sel],
                   obstacle_frames=[obstacles] * len(sel), obstacle_faces=sim.obstacle_faces,
                   fps=1.0 / (every * task.scene.frame_time), title=title)
    return path


def write_best_throw(task: ThrowTask, method: str, forces: torch.Tensor, out: Path,
                     gif_every: int, log=print) -> dict:
    """Replays the best throw (recorded corner forces) and writes the filmstrip, the GIF and
    the OBJ frames. The gradient methods' throws are replayed with autograd recording, as
    they were simulated: the collision response rounds differently without it (1e-16 m),
    and the throw is chaotic enough to turn that into centimetres."""
    grad = method in ("ours", "ours_fc")
    forces = forces.clone().requires_grad_(grad)
    with torch.set_grad_enabled(grad):
        ep = run_episode(task, replay_controller(forces), record=True)
    frames = ep.frames
    title = f"best throw: {LABELS[method]}, error {100 * ep.error:.1f}%"
    strip = plot_filmstrip(task, frames, title, out / "best_throw_filmstrip.png")
    gif = save_gif(task, frames, LABELS[method], out / "best_throw.gif", gif_every)
    scene_gif = save_scene_animation(task, frames, LABELS[method], out / "best_throw_3d.gif",
                                     gif_every)
    obj_dir = output_dir(out / "best_throw_frames")
    mesh = task.scene.cloths[0].rest_mesh()  # material coordinates: each frame can restart
    for i, (x, v) in enumerate(frames):
        dc.save_obj(obj_dir / f"frame_{i:04d}.obj", mesh, x, velocities=v)
    log(f"best throw ({method}) replayed: error {100 * ep.error:.1f}%; wrote {strip.name}, "
        f"{gif.name}, {scene_gif.name}, {len(frames)} OBJ frames")
    return {"method": method, "error": 100 * ep.error, "filmstrip": strip.name,
            "gif": gif.name, "animation_3d": scene_gif.name,
            "obj_frames": f"{obj_dir.name}/frame_*.obj",
            "frames": len(frames), "frame_time": task.scene.frame_time, **ep.stats()}


# --- report ------------------------------------------------------------------------------------
def _fmt(v, spec=".3g"):
    return "-" if v is None else format(v, spec)


def format_table(results: dict) -> str:
    head = ("| method | error % | samples | first in basket | wall s | s/step fwd | "
            "s/step fwd+bwd | fallback steps / bounded zones | intersections (max; checks "
            "hit) | paper error % | paper samples |")
    lines = [head, "|" + "---|" * 11]
    for name in METHODS:
        if name not in results:
            continue
        r = results[name]
        p = PAPER_TABLE[name]
        lines.append(
            f"| {r['label']} | {_fmt(r['best_error'], '.1f')} | {r['samples_to_best']} "
            f"(of {r['samples']}) | {_fmt(r['first_in_basket'], 'd')} | "
            f"{r['wall_time']:.0f} | {_fmt(r['seconds_per_step_forward'], '.2e')} | "
            f"{_fmt(r['seconds_per_step_forward_backward'], '.2e')} | "
            f"{r['fallback_steps']} / {r['bounded_zones']} | {r['intersections_max']}; "
            f"{r['checks_intersected']}/{r['intersection_checks']} | {p[0]} | "
            f"{_fmt(p[1], ',')} |")
    return "\n".join(lines)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--samples", type=positive_int, default=100,
                   help="full simulations for each gradient method")
    p.add_argument("--ppo-episodes", type=positive_int, default=300, help="PPO's budget")
    p.add_argument("--seed", type=int, default=0, help="seed of the network and of PPO")
    p.add_argument("--lr", type=float, default=0.01, help="Adam step of ours (N)")
    p.add_argument("--start", default="point_mass", choices=sorted(STARTS),
                   help="start of both gradient methods (ours' forces, ours + FC's base): the "
                        "point-mass plan's per-interval forces, or the forces that carry the "
                        "cloth's weight")
    p.add_argument("--fc-lr", type=float, default=1e-3, help="Adam step of ours + FC")
    p.add_argument("--clip", type=float, default=1.0, help="gradient norm clip")
    p.add_argument("--hidden", type=positive_int, default=64, help="hidden units of the FC")
    p.add_argument("--ppo-envs", type=positive_int, default=1,
                   help="PPO's environments, each in a subprocess on one thread when more "
                        "than one (stable-baselines3's SubprocVecEnv)")
    p.add_argument("--ppo-max-force", type=float, default=1.0,
                   help="N per corner and axis at PPO's action 1")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    p.add_argument("--gif-every", type=positive_int, default=2,
                   help="frames (40 ms each) between GIF frames")
    p.add_argument("--out", default="results", help="results folder")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="only merge these motion_control.json files (e.g. a run without PPO "
                        "and a PPO run) into --out: one table, one plot of all methods")
    p.add_argument("--quick", action="store_true",
                   help="a 2 s episode (three 0.5 s intervals), few samples, a few PPO "
                        "episodes: the pipeline in about a minute")
    return p.parse_args(argv)


def merge_runs(paths, out: Path) -> dict:
    """Merge ``motion_control.json`` files: their methods (a later file's method replaces an
    earlier one's), one table and one plot of all; the best throw is the best file's (its
    pictures stay in that file's folder)."""
    runs = []
    for path in paths:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise SystemExit(f"--merge: cannot read '{path}': {e}") from None
        if not isinstance(data, dict) or "methods" not in data or "best_throw" not in data:
            raise SystemExit(f"--merge: '{path}' is not a motion_control.json file")
        runs.append((Path(path), data))
    methods = {}
    for _, data in runs:
        methods.update(data["methods"])
    best_path, best_run = min(runs, key=lambda r: r[1]["best_throw"]["error"])
    memory = next((d["memory"] for _, d in runs if "rss_after_forward_mb" in d["memory"]),
                  runs[0][1]["memory"])
    curves = plot_curves(methods, out / "errors_vs_samples.png")
    payload = {
        "settings": {"merged": [str(p) for p, _ in runs],
                     "runs": {str(p): d["settings"] for p, d in runs}},
        "machine": {str(p): d["machine"] for p, d in runs},
        "wall_time": sum(d["wall_time"] for _, d in runs),
        "memory": memory,
        "methods": methods,
        "paper": runs[0][1]["paper"],
        "best_throw": {**best_run["best_throw"], "folder": str(best_path.parent)},
        "figures": {"errors_vs_samples": curves.name},
    }
    _write_results(out, payload, methods)
    return payload


def _write_results(out, payload: dict, methods) -> None:
    """motion_control.json and motion_control.md (the table, also printed)."""
    save_json(out / "motion_control.json", payload)
    table = format_table(methods)
    (out / "motion_control.md").write_text(
        "# Motion control (paper, Table 3)\n\n" + table + "\n", encoding="utf-8")
    print(table)


def main(argv=None) -> dict:
    args = parse_args(argv)
    out = output_dir(args.out)  # fail now rather than after the run
    if args.merge:
        return merge_runs(args.merge, out)
    torch.set_num_threads(args.threads)
    task_kw = {}
    samples, ppo_episodes, gif_every = args.samples, args.ppo_episodes, args.gif_every
    if args.quick:
        task_kw = {"num_steps": 200, "interval_steps": 50}
        samples, ppo_episodes, gif_every = min(samples, 5), min(ppo_episodes, 4), 5
    task = ThrowTask(**task_kw)
    t0 = time.perf_counter()
    results, recs, memory = {}, {}, {}
    log = lambda s: print(s, flush=True)  # noqa: E731
    for name in [m for m in METHODS if m in args.methods]:
        if name == "point_mass":
            results[name], recs[name] = run_point_mass(task, log)
        elif name == "ours":
            results[name], recs[name] = run_ours(task, samples, args.lr, args.clip, log,
                                                 memory, start=args.start)
        elif name == "ours_fc":
            results[name], recs[name] = run_ours_fc(task, samples, args.fc_lr, args.clip,
                                                    args.hidden, args.seed, log, args.start)
        elif name == "ppo":
            results[name], recs[name] = run_ppo(task, ppo_episodes, args.seed,
                                                args.ppo_max_force, log, envs=args.ppo_envs,
                                                log_every=10 if ppo_episodes < 2000 else 100)
    best_name = min(results, key=lambda k: results[k]["best_error"])
    best = write_best_throw(task, best_name, recs[best_name].best.corner_forces, out,
                            gif_every, log)
    for name, rec in recs.items():
        results[name]["best_corner_forces"] = _interval_forces(task, rec.best.corner_forces)
    curves = plot_curves(results, out / "errors_vs_samples.png")
    payload = {
        "settings": {"quick": args.quick, "methods": list(results), "samples": samples,
                     "ppo_episodes": ppo_episodes, "ppo_envs": args.ppo_envs,
                     "seed": args.seed, "lr": args.lr,
                     "fc_lr": args.fc_lr, "clip": args.clip, "hidden": args.hidden,
                     "threads": args.threads, "dt": task.sim.dt, "num_steps": task.num_steps,
                     "interval_steps": task.interval_steps, "intervals": task.intervals,
                     "resolution": task.resolution, "cloth_mass": task.total_mass,
                     "goal": list(BASKET_BOTTOM), "cloth_size": CLOTH_SIZE,
                     "check_every": CHECK_EVERY},
        "machine": machine_info(),
        "wall_time": time.perf_counter() - t0,
        "memory": {**memory, "peak_rss_mb": peak_rss_mb()} if memory else {
            "peak_rss_mb": peak_rss_mb()},
        "methods": results,
        "paper": {k: {"error": v[0], "samples": v[1]} for k, v in PAPER_TABLE.items()},
        "best_throw": best,
        "figures": {"errors_vs_samples": curves.name},
    }
    _write_results(out, payload, results)
    print(f"wall time {payload['wall_time']:.0f} s; wrote {out / 'motion_control.json'}")
    return payload


def _interval_forces(task: ThrowTask, forces: torch.Tensor):
    """The recorded per-step corner forces as per-interval lists where they are constant over
    each interval (ours, ours + FC, PPO), else ``None`` (the point mass's change every step)."""
    k = task.intervals
    f = forces[: k * task.interval_steps].reshape(k, task.interval_steps, 4, 3)
    if bool((f == f[:, :1]).all()):
        return f[:, 0].tolist()
    return None


if __name__ == "__main__":
    main(sys.argv[1:])
