"""Simulating a scene with a given material, the fit's result record and shared checks."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..material import Material
from ..scene import Cloth, Scene
from ..simulator import Simulator
from ..tensors import DTYPE


def with_material(scene: Scene, material: Material) -> Scene:
    """A shallow copy of ``scene`` whose first cloth has ``material`` (the scene is untouched)."""
    c = scene.cloths[0]
    cloth = Cloth(mesh=c.mesh, material=material, transform=c.transform, velocity=c.velocity)
    return scene.replace(cloths=[cloth, *scene.cloths[1:]])


def simulate_frames(scene: Scene, num_frames: int, material: Material | None = None,
                    simulator: Simulator | None = None) -> torch.Tensor:
    """Positions ``(num_frames + 1, n, 3)`` at frames 0..num_frames (every ``frame_steps``-th
    step), differentiable in the material's tensors. ``material`` replaces the first cloth's
    material (``scene`` itself is not modified); ``simulator``, one made for ``scene``, is
    reused."""
    sim = Simulator(scene) if simulator is None else simulator
    params = None
    if material is not None:
        params = sim.parameters([material, *(c.material for c in scene.cloths[1:])])
    X = sim.rollout(num_frames * scene.frame_steps, params=params)
    return X[:: scene.frame_steps]


@dataclass
class FitResult:
    """What an estimation method returns.

    Attributes:
        method: its name.
        material: the estimated :class:`Material` (detached tensors).
        wall_time: seconds the method took.
        steps_simulated: time steps simulated over all iterations.
        iterations: optimizer iterations (0 for the physical estimate).
        history: one dict per iteration: ``iteration``, ``loss``, ``frames`` (frames in the
            loss), ``wall`` (s since the start), and the ``params`` vector (the 45
            :class:`LogMaterial` parameters).
        restarts: for :func:`fit_material`, one dict per run (``run``, ``start`` (index of
            the search candidate), ``init``, ``momentum``, ``best_loss`` on the fitted frames,
            ``steps``, ``wall_time``, ``chosen``).
        search: for :func:`fit_material`, the :func:`scale_search` result (or None).
        window_steps: time steps of the fitted window (frames x steps per frame).
    """

    method: str
    material: Material
    wall_time: float
    steps_simulated: int
    iterations: int
    history: list[dict] = field(default_factory=list)
    restarts: list[dict] = field(default_factory=list)
    search: dict | None = None
    window_steps: int = 0

    @property
    def runtime_per_step_iter(self) -> float | None:
        """Wall time / (iterations * window steps); None without iterations."""
        if not (self.iterations and self.window_steps):
            return None
        return self.wall_time / (self.iterations * self.window_steps)

    @property
    def seconds_per_simulated_step(self) -> float | None:
        """Wall time / time steps simulated; None without steps."""
        return self.wall_time / self.steps_simulated if self.steps_simulated else None


def _check_observed(scene: Scene, observed: torch.Tensor, frames: int) -> torch.Tensor:
    observed = torch.as_tensor(observed, dtype=DTYPE)
    n = scene.cloths[0].mesh.num_vertices
    if observed.dim() != 3 or observed.shape[1:] != (n, 3):
        raise ValueError(f"observed must have shape (T+1, {n}, 3), got {tuple(observed.shape)}")
    if observed.shape[0] < frames + 1:
        raise ValueError(f"observed has {observed.shape[0]} frames, fitting {frames} frames "
                         f"needs {frames + 1} (frame 0 included)")
    return observed.detach()


def _progress(total: int, desc: str, enabled: bool):
    import sys

    from tqdm import tqdm

    # quiet unless stdout and stderr are terminals (logs, pools): a bar floods a log
    on_terminal = sys.stdout.isatty() and sys.stderr.isatty()
    return tqdm(total=total, desc=desc, leave=False, disable=not (enabled and on_terminal))
