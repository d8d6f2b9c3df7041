"""Collision handling: projection QP layer, continuous collision detection, impact zones.

All tensors are float64 on the CPU; positions are ``(n, 3)`` in metres, indices int64.
The QP backward runs in C++ (``backward="qr"``: SPQR on the active constraints, the paper's
method; ``backward="kkt"``: the dense full-KKT baseline).
"""

from __future__ import annotations

import torch

from . import _C  # noqa: F401  (registers torch.ops.diffcloth)

_ops = torch.ops.diffcloth
_BACKWARDS = ("qr", "kkt")

# ---------------------------------------------------------------------------------------------
# Projection layer
# ---------------------------------------------------------------------------------------------


@torch.library.register_fake("diffcloth::project")
def _project_fake(x, mass, G, h):
    return torch.empty_like(x), h.new_empty(h.shape)


def _project_backward_fake(grad_z, mass, G, h, z, lam):
    return torch.empty_like(z), torch.empty_like(G), torch.empty_like(h)


torch.library.register_fake("diffcloth::project_backward_qr")(_project_backward_fake)
torch.library.register_fake("diffcloth::project_backward_kkt")(_project_backward_fake)



def _make_project_setup(kind: str):
    def setup_context(ctx, inputs, output):
        x, mass, G, h = inputs
        z, lam = output
        ctx.save_for_backward(mass, G, h, z, lam)

    def backward(ctx, grad_z, grad_lam):
        mass, G, h, z, lam = ctx.saved_tensors
        if grad_z is None:
            grad_z = torch.zeros_like(z)
        op = _ops.project_backward_qr if kind == "qr" else _ops.project_backward_kkt
        gx, gG, gh = op(grad_z.contiguous(), mass, G, h, z, lam)
        # mass is treated as a constant: no gradient flows to it.
        return gx, None, gG, gh

    return setup_context, backward


_project_setup, _project_backward = _make_project_setup("qr")
torch.library.register_autograd(
    "diffcloth::project", _project_backward, setup_context=_project_setup
)


class _KKTProject(torch.autograd.Function):
    """The same projection with the dense KKT backward (the baseline of the ablation)."""

    @staticmethod
    def forward(ctx, x, mass, G, h):
        z, lam = _ops.project(x, mass, G, h)
        ctx.save_for_backward(mass, G, h, z, lam)
        return z

    @staticmethod
    def backward(ctx, grad_z):
        mass, G, h, z, lam = ctx.saved_tensors
        gx, gG, gh = _ops.project_backward_kkt(grad_z.contiguous(), mass, G, h, z, lam)
        return gx, None, gG, gh


def _check_tensor(t, name, dim=None):
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.dtype != torch.float64:
        raise TypeError(f"{name}: expected dtype torch.float64, got {t.dtype}")
    if dim is not None and t.dim() != dim:
        raise ValueError(f"{name}: expected {dim} dimensions, got shape {tuple(t.shape)}")


def project(x, mass, G, h, backward: str = "qr"):
    """Project ``x`` onto ``{z : G z + h >= 0}`` in the mass metric.

    Solves ``min_z 1/2 (z - x)^T W (z - x)  s.t.  G z + h >= 0`` with ``W = diag(mass)``
    exactly (active set), and differentiates the solution.

    Args:
        x: positions of any shape, N = x.numel() (e.g. (n, 3) in m), float64.
        mass: (N,) positive diagonal of W (kg; repeat vertex masses over xyz). Treated as a
            constant: no gradient flows to it.
        G: (m, N) constraint matrix, float64.
        h: (m,) constraint offsets, float64.
        backward: ``"qr"`` (QR of W^-1/2 G_A^T with SPQR) or ``"kkt"`` (dense KKT baseline).

    Returns:
        z shaped like x. Gradients flow to x, G and h.

    Raises:
        TypeError / ValueError for wrong dtypes, shapes, NaN, non-positive mass or an
        infeasible constraint set.
    """
    if backward not in _BACKWARDS:
        raise ValueError(f"backward: expected one of {_BACKWARDS}, got {backward!r}")
    _check_tensor(x, "x")
    _check_tensor(mass, "mass", 1)
    _check_tensor(G, "G", 2)
    _check_tensor(h, "h", 1)
    if backward == "kkt":
        return _KKTProject.apply(x, mass, G, h)
    return _ops.project(x, mass, G, h)[0]


def collision_stats():
    """Per-QP backward records since the last reset, as a (R, 4) float64 tensor.

    Columns: kind (0 = QR, 1 = KKT), size (QR: active rank; KKT: n + m unknowns), n (QP
    variables), seconds (wall time of the factorization and solves).
    """
    return _ops.collision_stats()


def reset_collision_stats():
    """Clear the per-QP backward records."""
    _ops.collision_stats_reset()
