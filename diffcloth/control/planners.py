"""Point-mass plans of the throw: the cloth seen as one point mass of its mass under gravity,
obstacles ignored, advanced with the simulator's semi-implicit Euler. They give the point-mass
baseline and the start of the gradient methods (:data:`STARTS`)."""

from __future__ import annotations

import torch

from ..envs.basket_throw import ThrowTask
from ..tensors import DTYPE

__all__ = ["START_NOISE", "STARTS", "perturbed", "point_mass_forces",
           "point_mass_interval_forces", "start_forces", "weight_forces"]

# N: the spread of a perturbed start, on each of the 36 forces (the earlier method's Adam step):
# it moves the point-mass landing by about 1 m in each direction.
START_NOISE = 0.01


def weight_forces(task: ThrowTask) -> torch.Tensor:
    """``(K, 4, 3)``: each corner carrying a quarter of the cloth's weight (``--start
    weight``)."""
    u = torch.zeros((task.intervals, 4, 3), dtype=DTYPE)
    u[..., 2] = -float(task.scene.gravity[2]) * task.total_mass / 4
    return u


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


def start_forces(task: ThrowTask, start: str) -> torch.Tensor:
    """The gradient methods' start ``(K, 4, 3)``, by its name in :data:`STARTS`."""
    if start not in STARTS:
        raise ValueError(f"start must be one of {sorted(STARTS)}, got {start!r}")
    return STARTS[start](task)


def perturbed(u: torch.Tensor, seed: int, noise: float = START_NOISE) -> torch.Tensor:
    """``u`` plus seeded Gaussian noise of spread ``noise`` (N) on each force; seed 0 leaves
    ``u`` as it is (the unperturbed start)."""
    if seed == 0 or noise == 0:
        return u.clone()
    g = torch.Generator().manual_seed(int(seed))
    return u + noise * torch.randn(u.shape, generator=g, dtype=u.dtype)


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
