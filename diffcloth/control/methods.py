"""The throw's methods that need no reinforcement-learning library: the point-mass baseline,
``ours`` (the corner forces optimized through the simulator) and ``ours + FC`` (a network
trained through it). Each returns its entry of ``motion_control.json`` and its
:class:`~diffcloth.control.recorder.Recorder`."""

from __future__ import annotations

import torch

from ..envs.basket_throw import ThrowTask
from ..tensors import DTYPE
from .episode import interval_controller, replay_controller, run_episode
from .network import CornerForceNet, NetworkParameters, network_controller
from .optimizer import ForceParameters, TrustRegion, optimize, optimize_trust_region
from .planners import START_NOISE, perturbed, point_mass_forces, start_forces
from .recorder import Recorder

__all__ = ["OPTIMIZERS", "run_ours", "run_ours_fc", "run_point_mass"]

# trust_region: optimize_trust_region (the default); adam: optimize, the earlier method
OPTIMIZERS = ("trust_region", "adam")


def _check_optimizer(optimizer: str):
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")


def run_ours(task: ThrowTask, samples: int, lr: float, clip: float, log=print,
             memory: dict | None = None, start: str = "point_mass", seed: int = 0,
             noise: float = START_NOISE, optimizer: str = "trust_region",
             trust: TrustRegion | None = None,
             target: float | None = None) -> tuple[dict, Recorder]:
    """The 36 corner forces (one per corner per control interval) optimized from ``start``
    (perturbed by :func:`~diffcloth.control.planners.perturbed` with ``seed`` and
    ``noise``; seed 0: not perturbed): by the trust region on the point-mass model
    (:func:`~diffcloth.control.optimizer.optimize_trust_region`, settings ``trust``), or with
    ``optimizer="adam"`` by :func:`~diffcloth.control.optimizer.optimize` with Adam's step
    ``lr`` (N) and the gradient clipped to norm ``clip``. With ``target`` (%), the run stops
    at the first sample at or below it (``samples_to_target`` in the result)."""
    _check_optimizer(optimizer)
    u = perturbed(start_forces(task, start), seed, noise)
    settings = {"start": start, "seed": seed, "start_noise": noise if seed else 0.0,
                "optimizer": optimizer, "budget": samples, "target": target}
    if optimizer == "adam":
        u.requires_grad_(True)
        rec = optimize(task, "ours", [u], lambda: interval_controller(task, u), samples, lr,
                       clip, log, memory, target=target)
        return rec.result(lr=lr, clip=clip, samples_to_target=rec.samples_to(target),
                          **settings), rec
    trust = trust or TrustRegion()
    rec = optimize_trust_region(task, "ours", ForceParameters(task, u), samples, trust, log,
                                memory, target=target)
    return rec.result(trust_region=vars(trust), samples_to_target=rec.samples_to(target),
                      **settings), rec


def run_ours_fc(task: ThrowTask, samples: int, lr: float, clip: float, hidden: int,
                seed: int, log=print, start: str = "point_mass",
                optimizer: str = "trust_region", trust: TrustRegion | None = None,
                memory: dict | None = None, target: float | None = None,
                noise: float = START_NOISE) -> tuple[dict, Recorder]:
    """A :class:`~diffcloth.control.network.CornerForceNet` (``hidden`` units, initialized
    from ``seed``, its output added to ``start`` perturbed as ours' with ``seed`` and
    ``noise``, seed 0 not perturbed) trained through the simulator: by the trust
    region on the point-mass model in the corner forces it outputs (Gauss-Newton steps in its
    weights, :class:`~diffcloth.control.network.NetworkParameters`), or with
    ``optimizer="adam"`` by Adam (step ``lr``, the gradient clipped to norm ``clip``). With
    ``target`` (%), the run stops at the first sample at or below it."""
    _check_optimizer(optimizer)
    base = perturbed(start_forces(task, start), seed, noise)
    torch.manual_seed(seed)
    net = CornerForceNet(task.num_vertices, base, hidden=hidden)
    settings = {"hidden": hidden, "seed": seed, "start_noise": noise if seed else 0.0,
                "parameters": sum(p.numel() for p in net.parameters()), "start": start,
                "optimizer": optimizer, "budget": samples, "target": target}
    if optimizer == "adam":
        rec = optimize(task, "ours_fc", list(net.parameters()),
                       lambda: network_controller(task, net), samples, lr, clip, log, memory,
                       target=target)
        return rec.result(lr=lr, clip=clip, samples_to_target=rec.samples_to(target),
                          **settings), rec
    trust = trust or TrustRegion()
    rec = optimize_trust_region(task, "ours_fc", NetworkParameters(task, net), samples, trust,
                                log, memory, target=target)
    return rec.result(trust_region=vars(trust), samples_to_target=rec.samples_to(target),
                      **settings), rec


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
