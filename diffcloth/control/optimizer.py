"""Optimization through the simulator of the gradient methods (``ours``, ``ours + FC``):
:func:`optimize_trust_region`, a trust region on the point-mass model of the throw (the
default), and :func:`optimize`, Adam on the norm-clipped gradient with backtracking (the
earlier method)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from .. import ops
from ..envs.basket_throw import CLOTH_SIZE, ThrowTask
from .episode import IN_BASKET, interval_controller, run_episode
from .recorder import Recorder, peak_rss_mb, rss_mb

__all__ = ["ForceParameters", "TrustRegion", "gradient_jump", "optimize",
           "optimize_trust_region", "point_mass_curvature", "trust_region_update"]


def _timed_backward(task: ThrowTask, ep, rec: Recorder, rss0: float, memory: dict | None):
    """The episode's backward, timed into ``ep`` and ``rec``; the first one also fills
    ``memory`` (when given and empty) with the process's memory around it and the factors
    kept for it."""
    rss_graph = rss_mb()
    factors = ops.factor_memory()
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


def optimize(task: ThrowTask, name: str, params: list[torch.Tensor], controller, samples: int,
             lr: float, clip: float, log=print, memory: dict | None = None,
             max_halvings: int = 6, target: float | None = None) -> Recorder:
    """Adam on ``params`` through the simulator, ``samples`` episodes. ``controller()``
    returns the episode's controller (built from ``params``). Once a sample has put the cloth
    in the basket, a sample worse than the best goes back to the best parameters and halves
    the step (taken at once from the best's gradient, no sample spent), down to
    ``lr / 2**max_halvings``; at that step, a worse sample is stepped from as any other (the
    landing is chaotic: below some step, no smaller one does better). With ``target`` (%),
    the run stops at the first sample whose error is at or below it."""
    rec = Recorder(name)
    opt = torch.optim.Adam(params, lr=lr)
    best_loss, best_params, best_grads = math.inf, None, None
    for i in range(samples):
        rss0 = rss_mb()
        ep = run_episode(task, controller())
        loss = float(ep.loss.detach())
        worse = loss > best_loss and best_loss < 0.5 * (IN_BASKET * CLOTH_SIZE) ** 2
        step_lr = opt.param_groups[0]["lr"]
        if target is not None and 100 * ep.error <= target:
            ep.loss, ep.final_x = ep.loss.detach(), ep.final_x.detach()
            row = rec.add(ep, {"lr": step_lr})
            log(f"{name} sample {i + 1}: error {row['error']:.1f}%: at or below the target "
                f"{target:g}%, stop")
            break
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
        opt.zero_grad()
        _timed_backward(task, ep, rec, rss0, memory)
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


# --- the trust region on the point-mass model --------------------------------------------------
@dataclass
class TrustRegion:
    """The settings of :func:`optimize_trust_region` (forces in N, norms over all the corner
    forces of the episode).

    * ``radius``: the first trust radius, 0.06 N: the norm of one Adam step of 0.01 N on each
      of the 36 forces (the earlier method's step), which moves the point-mass landing 6.3 m.
    * ``max_radius``: the radius never grows past it (0.06 N).
    * ``min_radius``: nor shrinks below it, 1e-4 N: a step that moves the point-mass landing
      1 cm. A sample worse than the current point that was stepped to at this radius is
      stepped from as any other (below it the landing is chaotic: a smaller step does no
      better).
    * ``shrink_below``, ``grow_above``: the ratio of the actual to the predicted decrease of
      the loss below which the radius falls to a quarter of the step (0.25), above which it
      doubles if the step reached it (0.75), as in Nocedal and Wright's Algorithm 4.1.
    * ``relative_clip``: if set, the gradient's norm is first clipped to this many times the
      point-mass model's, ``a |r|`` for the miss ``r``, so that a step never moves the
      model's landing farther than the miss (``None``: off, the default; the radius alone
      clips the step, whatever a contact did to the gradient).
    """

    radius: float = 0.06
    max_radius: float = 0.06
    min_radius: float = 1e-4
    shrink_below: float = 0.25
    grow_above: float = 0.75
    relative_clip: float | None = None


def point_mass_curvature(task: ThrowTask) -> float:
    """``a^2`` (m^2/N^2): the curvature of the throw loss on the point-mass model. With the
    simulator's semi-implicit Euler the centre of mass of the cloth in free flight (no air, the
    internal forces cancelling) ends at ``c = c_0 + A u`` for the corner forces ``u``: a force
    on a corner over interval k moves it by ``dt^2 s_k / m`` per N, ``s_k`` the sum of
    ``N - i`` over the interval's steps, the same in x, y and z. So ``A A^T = a^2 I`` with
    ``a^2 = 4 sum_k (dt^2 s_k / m)^2``, the loss ``|c - goal|^2 / 2`` has the Gauss-Newton
    Hessian ``A^T A``, and ``-g / a^2`` is its Newton step along the gradient ``g``."""
    dt, steps, n = task.sim.dt, task.num_steps, task.interval_steps
    i = torch.arange(steps, dtype=torch.float64)
    s = torch.stack([(steps - i[k * n:(k + 1) * n]).sum() for k in range(task.intervals)])
    return float(4 * ((dt**2 * s / task.total_mass) ** 2).sum())


@dataclass
class _Point:
    """The trust region's current point: its parameters, loss, the gradient of the loss with
    respect to the episode's corner forces and the miss of its centre of mass (m)."""

    saved: list
    loss: float
    grad: torch.Tensor
    miss: float
    extra: object = None


def _proposal(point: _Point, a2: float, radius: float, tr: TrustRegion):
    """The step ``p`` on the corner forces from ``point`` and the decrease of the loss the
    model predicts for it: the Newton step of the point-mass model along the gradient (clipped
    to ``relative_clip`` times the model's gradient norm), cut to the trust radius."""
    g = point.grad
    if tr.relative_clip is not None:
        gn = float(g.norm())
        cap = tr.relative_clip * math.sqrt(a2) * point.miss
        if gn > cap > 0:
            g = g * (cap / gn)
    p = -g / a2
    pn = float(p.norm())
    if pn > radius:
        p, pn = p * (radius / pn), radius
    predicted = -(float((g * p).sum()) + 0.5 * a2 * pn**2)
    return p, pn, predicted


def trust_region_update(tr: TrustRegion, radius: float, step: float, predicted: float,
                        current: float, loss: float) -> tuple[float, float | None, bool]:
    """One update of the trust region after a trial of step norm ``step`` (N), taken with
    ``radius``, for which the model predicted the decrease ``predicted`` from the current
    loss ``current``; the trial's loss is ``loss``. Returns the new radius, the ratio ``rho``
    of the actual to the predicted decrease (``None`` if nothing was predicted, counted as a
    failure) and whether the trial becomes the current point: when its loss is lower, or when
    its step was at the smallest radius."""
    rho = (current - loss) / predicted if predicted > 0 else None
    if rho is None or rho < tr.shrink_below:
        radius = max(tr.min_radius, step / 4)
    elif rho > tr.grow_above and step >= radius * (1 - 1e-9):
        radius = min(tr.max_radius, 2 * radius)
    accept = loss < current or step <= tr.min_radius * (1 + 1e-9)
    return radius, rho, accept


def optimize_trust_region(task: ThrowTask, name: str, par, samples: int,
                          tr: TrustRegion | None = None, log=print,
                          memory: dict | None = None, target: float | None = None) -> Recorder:
    """A trust region on the point-mass model through the simulator, ``samples`` episodes.

    ``par`` holds the parameters (:class:`ForceParameters` for ours,
    :class:`~diffcloth.control.network.NetworkParameters` for ours + FC): it makes an
    episode's controller, reads the gradient of the loss with respect to the episode's
    corner forces after the backward pass, saves and restores the parameters and moves them
    so that the corner forces change by a given step.

    Each sample simulates the trial point. A trial whose loss is below the current point's
    becomes the current point (its gradient computed); a worse one is dropped (no backward
    pass) and the parameters go back, except when its step was the smallest radius (below
    it the landing is chaotic: it is stepped from as any other). The ratio ``rho`` of the
    actual to the predicted decrease updates the radius: below ``shrink_below`` it falls to a
    quarter of the step (not below ``min_radius``), above ``grow_above`` after a step that
    reached the radius it doubles (not above ``max_radius``). The next trial is the current
    point plus :func:`_proposal`'s step. The settings: :class:`TrustRegion`. With ``target``
    (%), the run stops at the first sample whose error is at or below it.
    """
    tr = tr or TrustRegion()
    a2 = point_mass_curvature(task)
    rec = Recorder(name)
    radius = tr.radius
    point, step, predicted = None, 0.0, 0.0
    for i in range(samples):
        rss0 = rss_mb()
        ep = run_episode(task, par.controller())
        loss = float(ep.loss.detach())
        miss = math.sqrt(2 * loss)
        extra = {"radius": radius, "step": step}
        if point is None:
            accept = True
        else:
            radius, rho, accept = trust_region_update(tr, radius, step, predicted, point.loss,
                                                      loss)
            extra["rho"] = rho
        extra["accepted"] = accept
        if target is not None and 100 * ep.error <= target:
            ep.loss, ep.final_x = ep.loss.detach(), ep.final_x.detach()
            row = rec.add(ep, extra)
            log(f"{name} sample {i + 1}: error {row['error']:.1f}%: at or below the target "
                f"{target:g}%, stop")
            break
        if not accept:
            ep.loss, ep.final_x = ep.loss.detach(), ep.final_x.detach()  # frees the graph
            row = rec.add(ep, extra)
            par.restore(point.saved)
            log(f"{name} sample {i + 1}: error {row['error']:.1f}% (best {row['best']:.1f}%): "
                f"worse, back; radius {radius:.3g} N")
        else:
            par.zero_grad()
            _timed_backward(task, ep, rec, rss0, memory)
            grad = par.force_grad()
            mon = task.sim.gradient_monitor
            extra.update(grad_norm=float(grad.norm()), model_grad_norm=math.sqrt(a2) * miss,
                         **gradient_jump(mon.history), gradient_growth=mon.growth)
            ep.loss, ep.final_x = ep.loss.detach(), ep.final_x.detach()
            row = rec.add(ep, extra)
            point = _Point(par.save(), loss, grad, miss, par.point_data())
            log(f"{name} sample {i + 1}: error {row['error']:.1f}% (best {row['best']:.1f}%), "
                f"|grad| {row['grad_norm']:.3g} (model {row['model_grad_norm']:.3g}), "
                f"radius {radius:.3g} N, {ep.forward_seconds:.1f} s + "
                f"{ep.backward_seconds:.1f} s")
        p, step, predicted = _proposal(point, a2, radius, tr)
        par.move(p, point)
    return rec


def gradient_jump(history) -> dict:
    """Where the gradient grew most in one step backwards (a contact, mostly): from a
    :class:`~diffcloth.gradient_monitor.GradientMonitor`'s ``history`` (``(step, norm)`` from
    the last step back), the step and the factor of the largest jump."""
    best, at = 1.0, None
    for (_, later), (step, norm) in zip(history, history[1:]):
        if later > 0 and norm / later > best:
            best, at = norm / later, step
    return {"gradient_jump_step": at, "gradient_jump": best}


class ForceParameters:
    """The parameters of ours for :func:`optimize_trust_region`: the per-interval corner
    forces ``u`` ``(K, 4, 3)`` themselves."""

    def __init__(self, task: ThrowTask, u: torch.Tensor):
        self.task, self.u = task, u.detach().clone().requires_grad_(True)

    def controller(self):
        return interval_controller(self.task, self.u)

    def zero_grad(self):
        self.u.grad = None

    def force_grad(self) -> torch.Tensor:
        return self.u.grad.detach().clone()

    def save(self) -> list:
        return [self.u.detach().clone()]

    def restore(self, saved: list):
        with torch.no_grad():
            self.u.copy_(saved[0])

    def point_data(self):
        return None

    def move(self, p: torch.Tensor, point: _Point):
        with torch.no_grad():
            self.u.add_(p)
