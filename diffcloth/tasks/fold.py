"""Folding a cloth in half on a table: the scene, the corners' trajectories and the fold metric.

The scene (:func:`build_scene`): a square cloth of side ``size`` (0.5 m, 32x32 cells) lies
flat on a table (a box obstacle whose top is the plane z = 0, larger than the cloth), x and y
from ``-size / 2`` to ``size / 2``, at the repulsion's equilibrium: ``z = r - delta`` with
``r = magic.repulsion_thickness`` and ``delta = sqrt(2 r rho g / k)`` (``rho`` the areal
density, ``k = magic.collision_stiffness``), where the penalty ``k a v^2 / (2 r)`` of a
vertex's pair with the table carries the vertex's weight ``rho a g``, so the cloth neither
sinks nor bounces and friction holds it from the first step. Self-collision, the proximity
repulsion and friction are on (cloth-cloth 0.6, cloth-table 0.3, the scene's defaults).
Two adjacent corners, those of the edge ``y = size / 2`` (grid rows ``j = ny``), are held by
one handle whose targets come per step (``Control(handle_targets=...)``) for the first
``fold_steps`` steps; the handle then lets go and the cloth settles for the rest of the
``num_steps`` (dt 0.01 s).

**The fold.** The fold line is ``y = 0`` (grid row ``j = ny / 2``). The moving half is the
vertices of rows ``j > ny / 2``, the fixed half those of rows ``j < ny / 2`` (the fold line's
own row belongs to neither). The mirror target of the moving vertex ``(i, j)`` is the
position, at the end of the episode, of the fixed vertex ``(i, ny - j)``, its mirror image
across the fold line, raised by ``r`` along z (one repulsion thickness: where the upper layer
rests on the lower one): ``target(i, j) = x_end(i, ny - j) + (0, 0, r)``. The target moves
with the fixed half, so the metric says whether the cloth is folded onto itself, corners on
corners, wherever the fixed half ended up (its drift on the table is reported apart,
:meth:`FoldTask.fixed_drift`). The **fold error** is the mean over the moving half of
``|x_end(i, j) - target(i, j)|``, over ``size`` (:meth:`FoldTask.error`, a fraction).

**The corners' trajectories** (:meth:`FoldTask.targets`). Each corner's target follows a
base path plus a smooth offset: the base path is the semicircle lift, the corner turned about
the fold line on a half circle of radius ``size / 2`` (from its start to its mirror corner,
raised by ``r``), timed by the smoothstep ``3 u^2 - 2 u^3`` of ``u = (k + 1) / fold_steps``
at step ``k`` (the handle's target at the end of the step), so that it starts and ends at
rest. The offset is a cubic Hermite spline through ``keyframes`` offsets ``p_1 .. p_K``
(metres, per corner and axis) at ``u = 1/K, 2/K, .., 1``, zero at ``u = 0``, with zero
velocity at both ends and Catmull-Rom tangents inside. The parameters are ``(K, 2, 3)``:
zero is the scripted semicircle fold; the targets are linear in them (a fixed basis), so
gradients reach them from every step the handle pulls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import obstacles as obs
from ..material import Material
from ..mesh import Mesh, grid, grid_corners
from ..scene import Cloth, Handle, Magic, Obstacle, Scene
from ..simulator import Simulator
from ..tensors import DTYPE

__all__ = ["STARTS", "FoldTask", "build_scene", "hermite_basis"]

CLOTH_SIZE = 0.5  # m
RESOLUTION = 32  # cells per side
DT = 0.01  # s (frame_time 0.04, frame_steps 4)
NUM_STEPS = 300  # 3 s
FOLD_STEPS = 200  # the handle holds the corners for the first 2 s
KEYFRAMES = 4
TABLE_SIZE = (0.8, 0.8, 0.1)  # m, a box centred under the cloth, its top at z = 0
MATERIAL = "gray-interlock"
STARTS = ("scripted", "half")  # FoldTask.start_parameters


def rest_height(material: Material, magic: Magic, gravity: float = 9.8) -> float:
    """The height above the table at which a flat cloth rests on the repulsion: ``r - delta``,
    the penalty force ``k a delta^2 / (2 r)`` of a vertex's pair with the table equal to its
    weight ``rho a g``."""
    r = float(magic.repulsion_thickness)
    rho = float(material.effective_density().detach())
    return r - math.sqrt(2 * r * rho * gravity / float(magic.collision_stiffness))


def build_scene(resolution: int = RESOLUTION, size: float = CLOTH_SIZE,
                fold_steps: int = FOLD_STEPS, material: Material | None = None,
                magic: Magic | None = None, **scene_kw) -> Scene:
    """The fold scene: the cloth (``resolution`` x ``resolution`` cells, ``size`` m) resting on
    the table, the handle on the corners of its edge ``y = size / 2``, active for the first
    ``fold_steps`` steps (dt 0.01 s). ``scene_kw`` go to :class:`~diffcloth.Scene` (e.g.
    ``obstacle_friction``)."""
    material = Material.preset(MATERIAL) if material is None else material
    magic = Magic() if magic is None else magic
    z = rest_height(material, magic)
    mesh = grid(resolution, resolution, size=size, plane="xy", origin=(-size / 2, -size / 2, z))
    c = grid_corners(resolution, resolution)
    table = Mesh(*obs.box(size=TABLE_SIZE, center=(0.0, 0.0, -TABLE_SIZE[2] / 2)))
    handle = Handle(nodes=[c["top_left"], c["top_right"]], end_time=(fold_steps - 0.5) * DT)
    return Scene(cloths=[Cloth(mesh, material)], handles=[handle],
                 obstacles=[Obstacle(table)], magic=magic, frame_time=4 * DT, frame_steps=4,
                 **scene_kw)


def hermite_basis(num_steps: int, keyframes: int) -> torch.Tensor:
    """``(num_steps, keyframes)``: row ``k`` holds the weights of the keyframe offsets
    ``p_1 .. p_K`` in the offset at ``u = (k + 1) / num_steps``: the cubic Hermite spline
    through ``(0, 0), (1/K, p_1), .., (1, p_K)`` with zero tangents at both ends and
    Catmull-Rom tangents ``(p_{k+1} - p_{k-1}) / (2 h)`` inside."""
    K = keyframes
    h = 1.0 / K
    u = torch.arange(1, num_steps + 1, dtype=DTYPE) / num_steps
    seg = torch.clamp((u / h).floor().long(), max=K - 1)
    s = u / h - seg
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    # values and tangents (times h) of the knots 0..K in terms of p_1..p_K (p_0 = 0)
    P = torch.zeros((K + 1, K), dtype=DTYPE)
    P[1:] = torch.eye(K, dtype=DTYPE)
    T = torch.zeros((K + 1, K), dtype=DTYPE)
    T[1:K] = (P[2:] - P[:-2]) / 2
    W = (h00[:, None] * P[seg] + h10[:, None] * T[seg] + h01[:, None] * P[seg + 1]
         + h11[:, None] * T[seg + 1])
    return W


@dataclass
class FoldTask:
    """The scene, its simulator, the trajectories and the metric (see the module's text)."""

    resolution: int = RESOLUTION
    num_steps: int = NUM_STEPS
    fold_steps: int = FOLD_STEPS
    keyframes: int = KEYFRAMES
    size: float = CLOTH_SIZE
    material: Material | None = None
    keep_factors: bool = True

    def __post_init__(self):
        if not 0 < self.fold_steps <= self.num_steps:
            raise ValueError(f"fold_steps must be in [1, num_steps], got {self.fold_steps}")
        if self.resolution % 2:
            raise ValueError(f"resolution must be even (a fold line of vertices), got "
                             f"{self.resolution}")
        self.scene = build_scene(self.resolution, self.size, self.fold_steps, self.material)
        self.sim = Simulator(self.scene, keep_factors=self.keep_factors)
        self.masses = self.sim.vertex_masses()
        self.total_mass = float(self.masses.sum())
        self.thickness = float(self.scene.magic.repulsion_thickness)
        n = self.resolution
        w = n + 1
        idx = torch.arange(w * w)
        i, j = idx % w, idx // w
        self.moving = idx[j > n // 2]
        self.mirror = (n - j[self.moving]) * w + i[self.moving]
        self.fixed = idx[j < n // 2]
        self.x0 = self.sim.model.x0.clone()
        self.corners = self.scene.handles[0].nodes
        self._basis = hermite_basis(self.fold_steps, self.keyframes)
        self._base = self._semicircle()

    @property
    def num_parameters(self) -> int:
        return self.keyframes * 2 * 3

    def zero_parameters(self) -> torch.Tensor:
        """``(K, 2, 3)`` zeros: the scripted semicircle fold."""
        return torch.zeros((self.keyframes, 2, 3), dtype=DTYPE)

    def start_parameters(self, start: str = "scripted") -> torch.Tensor:
        """``(K, 2, 3)``: where an optimization starts. ``"scripted"``: zero, the semicircle
        fold. ``"half"``: the fold that goes half-way, each keyframe offset taking the
        corner back half the way from the semicircle to its start, ``p_k = -(b(u_k) - c) / 2``
        (``b`` the semicircle, ``c`` the corner's start, ``u_k = k / K``): the corners end on
        the fold line, the moving half doubled over on itself, a large error to correct."""
        if start == "scripted":
            return self.zero_parameters()
        if start == "half":
            knots = [round(k * self.fold_steps / self.keyframes) - 1
                     for k in range(1, self.keyframes + 1)]
            return -0.5 * (self._base[knots] - self.x0[self.corners])
        raise ValueError(f"start must be 'scripted' or 'half', got {start!r}")

    def _semicircle(self) -> torch.Tensor:
        """``(fold_steps, 2, 3)``: the base path, each corner on the half circle about the fold
        line, smoothstep-timed, ending one repulsion thickness above its mirror corner."""
        start = self.x0[self.corners]
        u = torch.arange(1, self.fold_steps + 1, dtype=DTYPE) / self.fold_steps
        s = 3 * u**2 - 2 * u**3
        theta = math.pi * s
        radius = float(start[0, 1])  # the corners' distance to the fold line y = 0
        path = start.expand(self.fold_steps, 2, 3).clone()
        path[..., 1] = radius * torch.cos(theta)[:, None]
        path[..., 2] = (start[:, 2] + radius * torch.sin(theta)[:, None]
                        + self.thickness * s[:, None])
        return path

    def targets(self, params: torch.Tensor) -> torch.Tensor:
        """``(fold_steps, 2, 3)`` handle targets of parameters ``(K, 2, 3)`` (differentiable)."""
        return self._base + torch.einsum("tk,kcd->tcd", self._basis, params)

    def mirror_targets(self, x: torch.Tensor) -> torch.Tensor:
        """``(m, 3)``: each moving vertex's target, its mirror vertex raised by ``r``."""
        lift = torch.tensor([0.0, 0.0, self.thickness], dtype=x.dtype)
        return x[self.mirror] + lift

    def distances(self, x: torch.Tensor) -> torch.Tensor:
        """``(m,)`` distances (m) of the moving half's vertices to their targets."""
        return (x[self.moving] - self.mirror_targets(x)).norm(dim=1)

    def error(self, x: torch.Tensor) -> float:
        """The fold error: the mean distance over the cloth's size (a fraction)."""
        return float(self.distances(x.detach()).mean()) / self.size

    def kinetic_energy(self, v: torch.Tensor) -> torch.Tensor:
        """Kinetic energy (J) of velocities ``(n, 3)``."""
        return 0.5 * (self.masses[:, None] * v * v).sum()

    def loss(self, x: torch.Tensor, v: torch.Tensor, ke_weight: float = 1.0) -> torch.Tensor:
        """The mean squared distance of the moving half to its targets over ``size^2``, plus
        ``ke_weight`` times the final kinetic energy over ``M g size`` (``M`` the cloth's
        mass): both dimensionless."""
        d = x[self.moving] - self.mirror_targets(x)
        fold = (d * d).sum(1).mean() / self.size**2
        return fold + ke_weight * self.kinetic_energy(v) / (self.total_mass * 9.8 * self.size)

    def fixed_drift(self, x: torch.Tensor) -> float:
        """The largest displacement (m) of a fixed-half vertex from its start."""
        return float((x.detach()[self.fixed] - self.x0[self.fixed]).norm(dim=1).max())
