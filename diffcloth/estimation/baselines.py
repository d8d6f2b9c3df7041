"""The baselines of Table 2: a physical estimate and L-BFGS on finite differences."""

from __future__ import annotations

import time

import torch

from ..material import Material
from ..scene import Scene
from ..simulator import Simulator
from ..tensors import DTYPE
from .metrics import scene_size, trajectory_loss
from .parametrization import LogMaterial, mean_material
from .rollout import FitResult, _check_observed, _progress, simulate_frames


def physical_estimate(scene: Scene, observed: torch.Tensor, frames: int = 25,
                      start: Material | None = None) -> FitResult:
    """The simple physical baseline (no simulation of the candidate material).

    - Density: at the start the cloth is flat and at rest, so no internal force acts and
      ``rho * A_i * (a_i - g) = f_wind,i`` for each free vertex (A_i its lumped rest area,
      a_i the observed acceleration ``2 (x_1 - x_0) / h^2`` over the first frame from rest,
      f_wind on the initial geometry); least squares over the free vertices gives rho.
    - Stretching: isotropic. The held top edge carries the weight and the vertical wind load,
      ``W = |rho L^2 g| + |f_wind,z|``, over the width L; with the largest vertical Green strain
      ``e`` of the observed cloth in frames 1..frames, ``k = W / (L e)`` and the table holds
      ``k/2`` for c11, c22 and c33 (the simulator uses twice the table value), 0 for c12, in
      every row.
    - Bending: that of ``start`` (default: the mean of the ten fabrics).
    """
    observed = _check_observed(scene, observed, frames)
    t0 = time.perf_counter()
    sim = Simulator(scene)
    m = sim.model
    h = scene.frame_time
    free = torch.ones(m.num_vertices, dtype=torch.bool)
    free[sim.handle_nodes] = False
    area = torch.zeros(m.num_vertices, dtype=DTYPE)
    area.index_add_(0, m.faces.reshape(-1), (m.face_area / 3).repeat_interleave(3))
    g = scene.gravity.detach()

    def wind_force(x, v):
        f = torch.zeros_like(x)
        tri = x[m.faces]
        nrm = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nrm = nrm / nrm.norm(dim=1, keepdim=True).clamp_min(1e-300)
        vrel = scene.wind.velocity.detach() - v[m.faces].mean(1)
        vn = (nrm * vrel).sum(1, keepdim=True)
        ff = scene.wind.density.detach() * m.face_area[:, None] * (
            vn.abs() * vn * nrm) + scene.wind.drag.detach() * m.face_area[:, None] * (
            vrel - vn * nrm)
        f.index_add_(0, m.faces.reshape(-1), (ff / 3).repeat_interleave(3, dim=0))
        return f

    # From rest (the initial velocity of the observed scene is zero), x1 - x0 = a h^2 / 2.
    x0, x1 = observed[0], observed[1]
    acc = 2 * (x1 - x0) / h**2
    fw = wind_force(x0, torch.zeros_like(x0))
    r = acc - g
    # least squares over the free vertices of rho * A_i * r_i = f_wind,i
    ar = area[free, None] * r[free]
    den = float((ar**2).sum())
    rho = float((ar * fw[free]).sum()) / den if den > 0 else float(mean_material().density)
    rho = max(rho, 1e-2)
    # largest vertical strain: edges whose rest direction is vertical (along v)
    uv = m.face_uv.reshape(-1, 2)
    fcorner = m.faces.reshape(-1)
    vert_uv = torch.zeros(m.num_vertices, 2, dtype=DTYPE)
    vert_uv[fcorner] = uv
    e = m.edges
    du = vert_uv[e[:, 1]] - vert_uv[e[:, 0]]
    vertical = (du[:, 0].abs() < 1e-9) & (du[:, 1].abs() > 0)
    rest = du[vertical].norm(dim=1)
    cur = (observed[1:frames + 1][:, e[vertical, 1]] - observed[1:frames + 1][:, e[vertical, 0]]
           ).norm(dim=-1)
    strain = float(((cur / rest) ** 2 - 1).max() / 2)
    size = scene_size(scene)
    fw_end = wind_force(observed[frames], (observed[frames] - observed[frames - 1]) / h)
    weight = rho * float(area.sum()) * float(g.norm()) + float(fw_end[:, 2].abs().sum())
    k = weight / (size * max(strain, 1e-6))
    row = torch.tensor([k / 2, 0.0, k / 2, k / 2], dtype=DTYPE)
    mean = mean_material() if start is None else start
    material = Material(density=torch.tensor(rho, dtype=DTYPE), stretching=row.repeat(6, 1),
                        bending=mean.effective_bending().detach().clone(), name="physical")
    return FitResult("baseline (force/accel.)", material, time.perf_counter() - t0, 0, 0, [])


def fit_material_lbfgs_fd(scene: Scene, observed: torch.Tensor, frames: int = 25,
                          iterations: int = 3, eps: float = 1e-4, start: Material | None = None,
                          lr: float = 1.0, history_size: int = 10, progress: bool = True
                          ) -> FitResult:
    """L-BFGS (``torch.optim.LBFGS``, strong-Wolfe line search) on central finite-difference
    gradients of :func:`trajectory_loss` on all ``frames`` frames, in the parameterization of
    :class:`LogMaterial`, from the same start as :func:`fit_material`.

    Each gradient costs ``2 * 45`` rollouts (plus one for the loss) of ``frames`` frames, which
    is why few iterations are affordable: the experiment gives it 2 iterations, a wall time of
    the order of the SGD fit's 150 iterations. ``iterations`` counts L-BFGS iterations; every
    function evaluation (line-search ones included) is recorded in ``history``.
    """
    observed = _check_observed(scene, observed, frames)
    size = scene_size(scene)
    param = LogMaterial(start if start is not None else mean_material())
    sim = Simulator(scene)
    target = observed[: frames + 1]
    history, steps = [], 0
    t0 = time.perf_counter()
    n = param.num_params
    bar = _progress(iterations * (2 * n + 1), "fit (L-BFGS, FD)", progress)

    def loss_at(vec):
        nonlocal steps
        steps += frames * scene.frame_steps
        bar.update(1)
        try:
            with torch.no_grad():
                X = simulate_frames(scene, frames, param.material(param.unflatten(vec)),
                                    simulator=sim)
        except RuntimeError:  # outside the positive-definite range: a wall for the search
            return 1e6
        return float(trajectory_loss(X, target, size))

    x = torch.zeros(n, dtype=DTYPE, requires_grad=True)
    with torch.no_grad():
        x.copy_(param.vector())
    opt = torch.optim.LBFGS([x], lr=lr, max_iter=1, history_size=history_size,
                            line_search_fn="strong_wolfe")

    def closure():
        vec = x.detach().clone()
        f = loss_at(vec)
        grad = torch.zeros(n, dtype=DTYPE)
        for i in range(n):
            e = torch.zeros(n, dtype=DTYPE)
            e[i] = eps
            grad[i] = (loss_at(vec + e) - loss_at(vec - e)) / (2 * eps)
        x.grad = grad
        history.append({"iteration": len(history), "loss": f, "frames": frames,
                        "wall": time.perf_counter() - t0, "params": vec.tolist()})
        bar.set_postfix(loss=f"{f:.3g}")
        return torch.tensor(f, dtype=DTYPE)

    for _ in range(iterations):
        opt.step(closure)
    bar.close()
    # the best evaluated point (L-BFGS may end on a line-search trial)
    best = min(history, key=lambda r: r["loss"])
    param.set_vector(torch.tensor(best["params"], dtype=DTYPE))
    material = param.material().clone()
    return FitResult("L-BFGS, finite diff.", material, time.perf_counter() - t0, steps,
                     iterations, history, window_steps=frames * scene.frame_steps)
