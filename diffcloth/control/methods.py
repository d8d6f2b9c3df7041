"""The throw's methods that need no reinforcement-learning library: the point-mass baseline,
``ours`` (the corner forces optimized through the simulator) and ``ours + FC`` (a network
trained through it). Each returns its entry of ``motion_control.json`` and its
:class:`~diffcloth.control.recorder.Recorder`."""

from __future__ import annotations

import torch

from ..envs.basket_throw import ThrowTask
from ..tensors import DTYPE
from .episode import interval_controller, replay_controller, run_episode
from .network import CornerForceNet, network_controller
from .optimizer import optimize
from .planners import point_mass_forces, start_forces
from .recorder import Recorder

__all__ = ["run_ours", "run_ours_fc", "run_point_mass"]


def run_ours(task: ThrowTask, samples: int, lr: float, clip: float, log=print,
             memory: dict | None = None, start: str = "point_mass") -> tuple[dict, Recorder]:
    """The 36 corner forces (one per corner per control interval), from ``start``, optimized
    by :func:`~diffcloth.control.optimize.optimize` with Adam's step ``lr`` (N)."""
    u = start_forces(task, start).requires_grad_(True)
    rec = optimize(task, "ours", [u], lambda: interval_controller(task, u), samples, lr, clip,
                   log, memory)
    return rec.result(lr=lr, clip=clip, start=start), rec


def run_ours_fc(task: ThrowTask, samples: int, lr: float, clip: float, hidden: int,
                seed: int, log=print, start: str = "point_mass") -> tuple[dict, Recorder]:
    """A :class:`~diffcloth.control.network.CornerForceNet` (``hidden`` units, initialized
    from ``seed``, its output added to ``start``) trained through the simulator."""
    base = start_forces(task, start)
    torch.manual_seed(seed)
    net = CornerForceNet(task.num_vertices, base, hidden=hidden)
    rec = optimize(task, "ours_fc", list(net.parameters()),
                   lambda: network_controller(task, net), samples, lr, clip, log)
    return rec.result(lr=lr, clip=clip, hidden=hidden, seed=seed,
                      parameters=sum(p.numel() for p in net.parameters()),
                      start=start), rec


def _point_mass_episode(task: ThrowTask, arrival: str):
    total = point_mass_forces(task, arrival)
    per_corner = (total / 4)[:, None, :].expand(-1, 4, 3)
    forces = torch.zeros((task.num_steps, 4, 3), dtype=DTYPE)
    forces[: per_corner.shape[0]] = per_corner
    with torch.no_grad():
        ep = run_episode(task, replay_controller(forces))
    return ep, float(per_corner.norm(dim=-1).max())


def run_point_mass(task: ThrowTask, log=print) -> tuple[dict, Recorder]:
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
