"""The corner-force network of ``ours + FC``: two fully connected layers from the mesh state
at the start of each control interval to that interval's corner forces."""

from __future__ import annotations

import torch

from ..envs.basket_throw import ThrowTask
from ..tensors import DTYPE

__all__ = ["CornerForceNet", "NetworkParameters", "network_controller"]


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

    def features(self, x: torch.Tensor, v: torch.Tensor, goal: torch.Tensor,
                 interval: int) -> torch.Tensor:
        """The network's input ``(6 n + 1,)`` for the mesh state ``x``, ``v``."""
        k = torch.tensor([interval / self.base.shape[0]], dtype=DTYPE)
        return torch.cat([((x - goal) / self.pos_scale).reshape(-1),
                          (v / self.vel_scale).reshape(-1), k])

    def head(self, s: torch.Tensor, interval: int) -> torch.Tensor:
        """The corner forces ``(4, 3)`` of interval ``interval`` for the input ``s``."""
        out = self.fc2(torch.tanh(self.fc1(s))).reshape(4, 3)
        return self.base[interval] + self.force_scale * out

    def forward(self, x: torch.Tensor, v: torch.Tensor, goal: torch.Tensor,
                interval: int) -> torch.Tensor:
        return self.head(self.features(x, v, goal, interval), interval)

    def jacobian(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """``(12 K, P)``: the derivatives of the corner forces of each interval (in the order
        of ``(K, 4, 3)``, flattened) with respect to the ``P`` parameters, the inputs held
        fixed (``inputs[k]`` the input of interval k)."""
        params = list(self.parameters())
        rows = []
        for k, s in enumerate(inputs):
            out = self.head(s, k).reshape(-1)
            for j in range(out.shape[0]):
                g = torch.autograd.grad(out[j], params, retain_graph=True, allow_unused=True)
                rows.append(torch.cat([(torch.zeros_like(p) if d is None else d).reshape(-1)
                                       for p, d in zip(params, g)]))
        return torch.stack(rows)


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


class NetworkParameters:
    """The parameters of ours + FC for the trust region
    (:func:`~diffcloth.control.optimizer.optimize_trust_region`): the network's weights. An
    episode records the network's input and its output (the corner forces) of each interval;
    the gradient of the loss with respect to those outputs is the gradient with respect to the
    episode's corner forces (through everything that follows them, the later inputs
    included). A step ``p`` on the corner forces moves the weights by the least-norm change
    whose linearized change of the outputs, at the current point's inputs, is ``p``:
    ``J^T (J J^T)^{-1} p`` with ``J`` the ``(12 K, P)`` Jacobian of the outputs with respect to
    the weights (:meth:`CornerForceNet.jacobian`, backward passes through the network alone).
    With the point-mass model's curvature ``a^2`` on the corner forces this is the
    Gauss-Newton step in the weights, ``(a^2 J^T J)^+ g``."""

    def __init__(self, task: ThrowTask, net: CornerForceNet):
        self.task, self.net = task, net
        self.outputs: dict = {}
        self.inputs: dict = {}

    def controller(self):
        task, net = self.task, self.net
        self.outputs, self.inputs = {}, {}

        def control(step, state):
            k = step // task.interval_steps
            if k >= task.intervals:
                return None
            if k not in self.outputs:
                s = net.features(state.x, state.v, task.goal, k)
                out = net.head(s, k)
                out.retain_grad()
                self.inputs[k], self.outputs[k] = s.detach(), out
            return self.outputs[k]

        return control

    def zero_grad(self):
        self.net.zero_grad(set_to_none=True)

    def force_grad(self) -> torch.Tensor:
        """``(K, 4, 3)``: the gradient of the loss with respect to each interval's output."""
        return torch.stack([torch.zeros(4, 3, dtype=DTYPE) if self.outputs[k].grad is None
                            else self.outputs[k].grad.detach().clone()
                            for k in range(self.task.intervals)])

    def save(self) -> list:
        return [p.detach().clone() for p in self.net.parameters()]

    def restore(self, saved: list):
        with torch.no_grad():
            for p, b in zip(self.net.parameters(), saved):
                p.copy_(b)

    def point_data(self):
        return [self.inputs[k] for k in range(self.task.intervals)]

    def move(self, p: torch.Tensor, point):
        J = self.net.jacobian(point.extra)
        M = J @ J.T
        M = M + 1e-12 * float(M.diagonal().mean()) * torch.eye(M.shape[0], dtype=M.dtype)
        delta = J.T @ torch.linalg.solve(M, p.reshape(-1))
        with torch.no_grad():
            offset = 0
            for q in self.net.parameters():
                q.add_(delta[offset:offset + q.numel()].reshape(q.shape))
                offset += q.numel()
