"""The corner-force network of ``ours + FC``: two fully connected layers from the mesh state
at the start of each control interval to that interval's corner forces."""

from __future__ import annotations

import torch

from ..envs.basket_throw import ThrowTask
from ..tensors import DTYPE

__all__ = ["CornerForceNet", "network_controller"]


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


def network_controller(task: ThrowTask, net: CornerForceNet):
    """The controller of one episode (see :func:`diffcloth.control.episode.simulate`): the
    network's forces for each control interval, computed from the state at its first step and
    held over the interval; nothing after the control window."""
    cache = {}

    def control(step, state):
        k = step // task.interval_steps
        if k >= task.intervals:
            return None
        if k not in cache:
            cache[k] = net(state.x, state.v, task.goal, k)
        return cache[k]

    return control
