"""Scene description: cloths, handles, wind, gravity, obstacles, and the ArcSim JSON reader.

A :class:`Scene` holds everything a :class:`diffcloth.Simulator` needs. Every physical quantity
that a user may want to differentiate is a float64 tensor (``scene.gravity``,
``scene.wind.velocity``, ``scene.cloths[i].material.density`` ...); set ``requires_grad`` on it
and gradients reach it through :meth:`Simulator.rollout`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch

from .material import Material
from .mesh import Mesh

DTYPE = torch.float64


def _vec3(value, name: str) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=DTYPE)
    if t.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    return t


@dataclass
class Transform:
    """Rigid placement with uniform scale: ``x_world = translate + R(rotate) (scale * x)``.

    ``rotate`` is ArcSim's ``[angle_degrees, axis_x, axis_y, axis_z]``. Scaling also scales the
    material coordinates, so a scaled mesh is a bigger cloth, not a stretched one.
    """

    translate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotate: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    scale: float = 1.0

    def rotation_matrix(self) -> torch.Tensor:
        angle, ax, ay, az = (float(c) for c in self.rotate)
        axis = torch.tensor([ax, ay, az], dtype=DTYPE)
        norm = axis.norm()
        if angle == 0.0 or norm == 0.0:
            return torch.eye(3, dtype=DTYPE)
        k = axis / norm
        theta = torch.tensor(angle * torch.pi / 180.0, dtype=DTYPE)
        kx = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=DTYPE)
        return torch.eye(3, dtype=DTYPE) + torch.sin(theta) * kx + (1 - torch.cos(theta)) * kx @ kx

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        """Transform ``(n, 3)`` points."""
        r = self.rotation_matrix().to(points)
        return (self.scale * points) @ r.T + torch.as_tensor(self.translate, dtype=points.dtype)


@dataclass
class Motion:
    """Piecewise-linear keyframed rigid motion (ArcSim ``motions`` entry).

    ``keyframes`` is a list of ``(time_s, Transform)`` sorted by time; before the first and
    after the last keyframe the motion holds still.
    """

    keyframes: list[tuple[float, Transform]] = field(default_factory=list)

    def displace(self, points: torch.Tensor, time: float) -> torch.Tensor:
        """Where ``(n, 3)`` points rigidly attached to this motion are at ``time``."""
        if not self.keyframes:
            return points
        times = [t for t, _ in self.keyframes]
        if time <= times[0]:
            return self.keyframes[0][1].apply(points)
        if time >= times[-1]:
            return self.keyframes[-1][1].apply(points)
        for i in range(len(times) - 1):
            if times[i] <= time <= times[i + 1]:
                s = (time - times[i]) / (times[i + 1] - times[i])
                a = self.keyframes[i][1].apply(points)
                b = self.keyframes[i + 1][1].apply(points)
                return (1 - s) * a + s * b
        return points


@dataclass
class Cloth:
    """One cloth: its mesh (world positions after ``transform``) and material."""

    mesh: Mesh
    material: Material
    transform: Transform = field(default_factory=Transform)
    velocity: torch.Tensor | None = None  # optional (n, 3) initial velocity, m/s


@dataclass
class Handle:
    """Pinned vertices: stiff springs pulling ``nodes`` of ``cloth`` to target positions.

    Targets default to the nodes' initial positions; ``motion`` moves them rigidly over time;
    per-step targets can also be given as a control (``Control.handle_targets``). The handle is
    active for ``start_time <= t < end_time``.
    """

    nodes: list[int]
    cloth: int = 0
    start_time: float = 0.0
    end_time: float = float("inf")
    motion: Motion | None = None


@dataclass
class Wind:
    """Uniform wind: ``velocity`` (3,) m/s, air ``density`` kg/m^3, tangential ``drag``."""

    velocity: torch.Tensor = field(default_factory=lambda: torch.zeros(3, dtype=DTYPE))
    density: torch.Tensor = field(default_factory=lambda: torch.tensor(1.0, dtype=DTYPE))
    drag: torch.Tensor = field(default_factory=lambda: torch.tensor(0.0, dtype=DTYPE))

    def __post_init__(self):
        self.velocity = _vec3(self.velocity, "wind.velocity")
        self.density = torch.as_tensor(self.density, dtype=DTYPE)
        self.drag = torch.as_tensor(self.drag, dtype=DTYPE)


@dataclass
class Obstacle:
    """A triangle-mesh obstacle, static or moved by ``motion``."""

    mesh: Mesh
    transform: Transform = field(default_factory=Transform)
    motion: Motion | None = None


@dataclass
class Magic:
    """ArcSim's ``magic`` numbers."""

    handle_stiffness: float = 1e3
    collision_stiffness: float = 1e6
    repulsion_thickness: float = 5e-3
    projection_thickness: float = 1e-4


@dataclass
class Scene:
    """A simulation: time stepping, cloths, handles, forces, obstacles.

    ``dt = frame_time / frame_steps``. ``disable`` lists features switched off, as in ArcSim
    (e.g. ``["collisions"]``).
    """

    cloths: list[Cloth] = field(default_factory=list)
    handles: list[Handle] = field(default_factory=list)
    obstacles: list[Obstacle] = field(default_factory=list)
    gravity: torch.Tensor = field(default_factory=lambda: torch.tensor([0.0, 0.0, -9.8], dtype=DTYPE))
    wind: Wind = field(default_factory=Wind)
    magic: Magic = field(default_factory=Magic)
    frame_time: float = 0.04
    frame_steps: int = 2
    end_time: float | None = None
    disable: list[str] = field(default_factory=list)
    self_collision: bool = True

    def __post_init__(self):
        self.gravity = _vec3(self.gravity, "gravity")
        if self.frame_time <= 0:
            raise ValueError(f"frame_time must be positive, got {self.frame_time}")
        if int(self.frame_steps) != self.frame_steps or self.frame_steps < 1:
            raise ValueError(f"frame_steps must be a positive integer, got {self.frame_steps}")

    @property
    def dt(self) -> float:
        return self.frame_time / self.frame_steps

    def replace(self, **changes: Any) -> Scene:
        return dataclasses.replace(self, **changes)


# --- ArcSim JSON reader -----------------------------------------------------------------------
# (load_scene is implemented below)
