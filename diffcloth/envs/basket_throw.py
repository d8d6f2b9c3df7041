"""The basket-throw task of Liang, Lin and Koltun (NeurIPS 2019, sec. 4.3, Table 3).

A square cloth lies flat on a table; forces on its four corners, changeable once per control
interval over the first seconds, must throw it over a wall into an open basket. The loss is
half the squared distance between the cloth's centre of mass at the end of the episode and the
centre of the basket's bottom; the reported error is that distance over the cloth's size.

The scene follows the paper's ``demo_throw`` conf: a 0.7 m square (the unit square scaled by
0.7, turned 180 degrees about y, moved to (-3, 0, 2), so its near edge is 3 m from the basket's
centre along -x), gray-interlock thickened twice, dt = 0.01 s, no air (wind density 0), its
repulsion thickness (5 mm) and collision stiffness (1e6); the basket is an open box of
0.98 x 0.98 x 1.4 m centred at the origin, the wall a thin box in the plane x = -0.56
(y from -0.62 to 0.62, z from 0.6 to 1.83). The paper's text puts the cloth on a table, its
conf leaves the table out: here the table is a 1 m cube whose top, centred under the cloth,
lies one repulsion thickness below it.

Nothing here needs gymnasium; :mod:`diffcloth.envs.basket_throw_env` wraps the task as a
Gymnasium environment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import obstacles as obs
from ..material import Material
from ..mesh import Mesh, grid, grid_corners
from ..scene import Cloth, Magic, ModelOptions, Obstacle, Scene, Transform, Wind
from ..simulator import Simulator
from ..tensors import DTYPE

__all__ = ["BASKET_BOTTOM", "ThrowTask", "build_scene", "corner_forces", "throw_error",
           "throw_loss"]

CLOTH_SIZE = 0.7  # m, side of the square cloth (the paper's scale)
CLOTH_HEIGHT = 2.0  # m
CLOTH_NEAR_X = -3.0  # m, the cloth's edge nearest the basket
BASKET_SIZE = (0.98, 0.98, 1.4)  # m, open box centred at the origin
BASKET_BOTTOM = (0.0, 0.0, -0.7)  # the goal: the centre of the basket's bottom
WALL_X = -0.56
WALL_Y = (-0.62, 0.62)
WALL_Z = (0.6, 1.83)
WALL_THICKNESS = 0.02  # m, the wall is a thin box centred on x = WALL_X
TABLE_SIZE = (1.0, 1.0, 1.0)  # m, a cube under the cloth
REPULSION_THICKNESS = 5e-3  # m, the paper's conf
COLLISION_STIFFNESS = 1e6  # the paper's conf
DT = 0.01  # s (frame_time 0.04, frame_steps 4)
EPISODE_STEPS = 700  # 7 s
CONTROL_STEPS = 100  # steps per control interval (1 s)
CONTROL_INTERVALS = 3  # forces change over the first 3 s


def build_scene(resolution: int = 8, table: bool = True, self_collision: bool = True,
                material: Material | None = None) -> Scene:
    """The throw scene: the cloth (``resolution`` x ``resolution`` cells) on the table, the
    wall and the basket (obstacles in that order: table, wall, basket).

    Args:
        resolution: cells per side of the cloth (the paper: 8, 81 vertices).
        table: put the table under the cloth (else the cloth starts in the air).
        self_collision: cloth-cloth collisions (on in the paper's scene).
        material: the cloth's material (default: gray-interlock, ``thicken=2``).
    """
    if material is None:
        material = Material.preset("gray-interlock", thicken=2)
    # The unit square, centred on y = 0, in the xy plane; the transform scales it to 0.7 m,
    # turns it 180 degrees about y (x -> -x) and puts its edge u = 0 at x = -3, z = 2.
    mesh = grid(resolution, resolution, size=1.0, plane="xy", origin=(0.0, -0.5, 0.0))
    cloth = Cloth(mesh, material, Transform(translate=(CLOTH_NEAR_X, 0.0, CLOTH_HEIGHT),
                                            rotate=(180.0, 0.0, 1.0, 0.0), scale=CLOTH_SIZE))
    parts = []
    if table:
        top = CLOTH_HEIGHT - REPULSION_THICKNESS
        centre = (CLOTH_NEAR_X - CLOTH_SIZE / 2, 0.0, top - TABLE_SIZE[2] / 2)
        parts.append(obs.box(size=TABLE_SIZE, center=centre))
    wall_h = WALL_Z[1] - WALL_Z[0]
    parts.append(obs.box(size=(WALL_THICKNESS, WALL_Y[1] - WALL_Y[0], wall_h),
                         center=(WALL_X, sum(WALL_Y) / 2, WALL_Z[0] + wall_h / 2)))
    parts.append(obs.open_box(size=BASKET_SIZE, center=(0.0, 0.0, 0.0)))
    return Scene(
        cloths=[cloth],
        obstacles=[Obstacle(Mesh(v, f)) for v, f in parts],
        wind=Wind(density=torch.tensor(0.0, dtype=DTYPE)),
        magic=Magic(repulsion_thickness=REPULSION_THICKNESS,
                    collision_stiffness=COLLISION_STIFFNESS),
        frame_time=0.04, frame_steps=4, end_time=EPISODE_STEPS * DT,
        self_collision=self_collision,
        # ArcSim's friction cap, as the paper's simulator threw with (ModelOptions.paper()'s):
        # the cloth slides on the table under the corner forces as it did there.
        model=ModelOptions(static_friction="arcsim"),
    )


def corner_nodes(resolution: int = 8) -> torch.Tensor:
    """``(4,)`` vertex indices of the cloth's corners (near-left, far-left, near-right,
    far-right: the grid's bottom_left, bottom_right, top_left, top_right)."""
    c = grid_corners(resolution, resolution)
    return torch.tensor([c["bottom_left"], c["bottom_right"], c["top_left"], c["top_right"]],
                        dtype=torch.long)


def corner_forces(u: torch.Tensor, corners: torch.Tensor, num_vertices: int,
                  num_steps: int = EPISODE_STEPS,
                  interval_steps: int = CONTROL_STEPS) -> torch.Tensor:
    """Per-step external forces ``(num_steps, n, 3)`` (N) from the corner forces ``u``
    ``(K, 4, 3)``: interval k's forces act on the corners during steps ``[k * interval_steps,
    (k + 1) * interval_steps)``, nothing afterwards. Differentiable in ``u``."""
    per_step = u.repeat_interleave(interval_steps, dim=0)[:num_steps]
    if per_step.shape[0] < num_steps:
        pad = torch.zeros((num_steps - per_step.shape[0], *u.shape[1:]), dtype=u.dtype)
        per_step = torch.cat([per_step, pad])
    full = torch.zeros((num_steps, num_vertices, 3), dtype=u.dtype)
    return full.index_copy(1, corners, per_step)


def centre_of_mass(x: torch.Tensor, masses: torch.Tensor) -> torch.Tensor:
    """The mass-weighted centre ``(3,)`` of positions ``(n, 3)``."""
    return (masses[:, None] * x).sum(0) / masses.sum()


def throw_loss(x: torch.Tensor, masses: torch.Tensor) -> torch.Tensor:
    """Half the squared distance between the centre of mass of ``x`` and the basket bottom."""
    d = centre_of_mass(x, masses) - torch.tensor(BASKET_BOTTOM, dtype=x.dtype)
    return 0.5 * (d * d).sum()


def throw_error(x: torch.Tensor, masses: torch.Tensor) -> float:
    """The distance between the centre of mass and the basket bottom over the cloth size
    (a fraction: 0.5 = 50%)."""
    return math.sqrt(2 * float(throw_loss(x.detach(), masses))) / CLOTH_SIZE


@dataclass
class ThrowTask:
    """The scene, its simulator and the facts the methods share.

    ``ThrowTask()`` builds the paper's task; ``num_steps`` shortens the episode (the control
    intervals stay ``interval_steps`` long, at most ``intervals`` of them).
    """

    resolution: int = 8
    num_steps: int = EPISODE_STEPS
    interval_steps: int = CONTROL_STEPS
    intervals: int = CONTROL_INTERVALS
    keep_factors: bool = True
    check_intersections: bool = False
    table: bool = True

    def __post_init__(self):
        self.scene = build_scene(self.resolution, table=self.table)
        self.sim = Simulator(self.scene, keep_factors=self.keep_factors,
                             check_intersections=self.check_intersections)
        self.corners = corner_nodes(self.resolution)
        self.masses = self.sim.vertex_masses()
        self.total_mass = float(self.masses.sum())
        self.goal = torch.tensor(BASKET_BOTTOM, dtype=DTYPE)

    @property
    def num_vertices(self) -> int:
        return self.sim.num_vertices

    def forces(self, u: torch.Tensor) -> torch.Tensor:
        """Per-step forces ``(num_steps, n, 3)`` of corner forces ``u`` ``(K, 4, 3)``."""
        return corner_forces(u, self.corners, self.num_vertices, self.num_steps,
                             self.interval_steps)

    def loss(self, x: torch.Tensor) -> torch.Tensor:
        return throw_loss(x, self.masses)

    def error(self, x: torch.Tensor) -> float:
        return throw_error(x, self.masses)

    def centre_of_mass(self, x: torch.Tensor) -> torch.Tensor:
        return centre_of_mass(x, self.masses)
