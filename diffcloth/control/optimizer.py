"""Optimization through the simulator: Adam on the throw loss's analytic gradient, with the
backtracking of the gradient methods (``ours``, ``ours + FC``)."""

from __future__ import annotations

import math
import time

import torch

from .. import ops
from ..envs.basket_throw import CLOTH_SIZE, ThrowTask
from .episode import IN_BASKET, run_episode
from .recorder import Recorder, peak_rss_mb, rss_mb

__all__ = ["optimize"]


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
        factors = ops.factor_memory()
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
