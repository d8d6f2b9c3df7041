"""Scene description: cloths, handles, wind, gravity, obstacles and model options.

A :class:`Scene` holds everything a :class:`diffcloth.Simulator` needs. Every physical quantity
that a user may want to differentiate is a float64 tensor (``scene.gravity``,
``scene.wind.velocity``, ``scene.cloths[i].material.density`` ...); set ``requires_grad`` on it
and gradients reach it through :meth:`Simulator.rollout`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import torch

from . import scene_checks as checks
from .material import Material
from .mesh import Mesh
from .mesh_checks import check_coordinates
from .tensors import DTYPE
from .validation import check_keyframes, warn_thick_contact


@dataclass
class Transform:
    """Rigid placement with uniform scale: ``x_world = translate + R(rotate) (scale * x)``.

    ``rotate`` is ArcSim's ``[angle_degrees, axis_x, axis_y, axis_z]`` (a non-zero angle needs a
    non-zero axis). ``scale`` (finite, > 0) scales the cloth as a whole: on a :class:`Cloth` it
    scales the material coordinates (the rest shape) as well as the positions, so a scaled
    mesh is a bigger cloth, not a stretched one, the same from the Python API and from a JSON
    scene. On an obstacle or a motion keyframe it scales the positions.
    """

    translate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotate: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    scale: float = 1.0

    def __post_init__(self):
        self.translate = checks.check_translate(self.translate, "transform.translate")
        self.rotate = checks.check_rotate(self.rotate, "transform.rotate")
        self.scale = checks.check_scale(self.scale, "transform.scale")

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


def _check_placed(mesh: Mesh, transform: Transform, what: str) -> None:
    """The mesh where its transform puts it must be of a size and at a place float64 resolves
    (:func:`~diffcloth.mesh_checks.check_coordinates`); ``ValueError`` naming the transform."""
    if transform == Transform():
        return
    world = transform.apply(mesh.vertices.detach())
    check_coordinates(world.numpy(), mesh.faces.numpy(),
                      f"the {what} placed by its transform (scale {transform.scale:g}, translate "
                      f"{list(transform.translate)})")


@dataclass
class Motion:
    """Piecewise-linear keyframed rigid motion (ArcSim ``motions`` entry).

    ``keyframes`` is a list of ``(time_s, Transform)``, the times finite and strictly
    increasing (:func:`diffcloth.validation.check_keyframes`: ``ValueError`` for unsorted or
    repeated times, as the JSON reader gives for a file's); before the first and after the
    last keyframe the motion holds still.
    """

    keyframes: list[tuple[float, Transform]] = field(default_factory=list)

    def __post_init__(self):
        self.keyframes = check_keyframes(self.keyframes, "motion.keyframes", Transform)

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
    """One cloth: its mesh (world positions after ``transform``) and material.

    ``transform.scale`` scales the whole cloth, its rest shape included (:meth:`rest_mesh`).
    The material's stretching table must have ``c11 > 0`` and ``c22 > 0`` at every sample row
    and ``c33 > 0`` at row 0, its bending table be >= 0
    (:func:`diffcloth.scene_checks.check_stretching_table`).
    """

    mesh: Mesh
    material: Material
    transform: Transform = field(default_factory=Transform)
    # optional (3,) or (n, 3) initial velocity, m/s; default: the mesh's (nv lines), else zero
    velocity: torch.Tensor | None = None

    def __post_init__(self):
        if not isinstance(self.mesh, Mesh):
            raise TypeError(f"cloth.mesh must be a Mesh, got {type(self.mesh).__name__}")
        if not isinstance(self.material, Material):
            raise TypeError(f"cloth.material must be a Material, got "
                            f"{type(self.material).__name__}")
        if not isinstance(self.transform, Transform):
            raise TypeError(f"cloth.transform must be a Transform, got "
                            f"{type(self.transform).__name__}")
        for name in ("density", "stretching", "bending"):
            checks.check_device(getattr(self.material, name), f"material.{name}")
        checks.check_stretching_table(self.material.stretching, "material.stretching")
        checks.check_bending_table(self.material.bending, "material.bending")
        if self.mesh.num_faces == 0:
            raise ValueError("cloth.mesh is empty: a cloth needs at least one face")
        _check_placed(self.mesh, self.transform, "cloth")
        if self.velocity is not None:
            checks.check_device(self.velocity, "cloth.velocity")
            try:
                v = torch.as_tensor(self.velocity, dtype=DTYPE)
            except (TypeError, ValueError, RuntimeError) as e:
                raise ValueError(f"cloth.velocity must be numbers of shape (3,) or (n, 3), got "
                                 f"{self.velocity!r}") from e
            n = self.mesh.num_vertices
            if tuple(v.shape) not in ((3,), (n, 3)):
                raise ValueError(f"cloth.velocity must have shape (3,) or ({n}, 3), got "
                                 f"{tuple(v.shape)}")
            if not torch.isfinite(v.detach()).all():
                raise ValueError("cloth.velocity contains NaN or Inf")
            self.velocity = v

    def rest_mesh(self) -> Mesh:
        """The mesh whose material coordinates are the cloth's rest shape: ``mesh`` with its
        material coordinates times ``transform.scale`` (``mesh`` itself at scale 1)."""
        s = self.transform.scale
        return self.mesh if s == 1.0 else self.mesh.scaled_material(s)


@dataclass
class Handle:
    """Pinned vertices: stiff springs pulling ``nodes`` of ``cloth`` to target positions.

    Targets default to the nodes' initial positions; ``motion`` moves them rigidly over time;
    per-step targets can also be given as a control (``Control.handle_targets``). The handle is
    active for ``start_time <= t < end_time``.

    ``nodes`` are distinct integer vertex indices of the cloth (Python, NumPy or integer-tensor
    ints; floats such as ``1.0`` are rejected); they are stored as a list of ints.
    """

    nodes: list[int]
    cloth: int = 0
    start_time: float = 0.0
    end_time: float = float("inf")
    motion: Motion | None = None

    def __post_init__(self):
        self.nodes = checks.check_nodes(self.nodes, "handle.nodes")
        if isinstance(self.cloth, bool) or not isinstance(self.cloth, int) or self.cloth < 0:
            raise ValueError(f"handle.cloth must be a cloth index >= 0, got {self.cloth!r}")
        for name in ("start_time", "end_time"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise ValueError(f"handle.{name} must be a number, got {v!r}")
        if self.end_time < self.start_time:
            raise ValueError(f"handle.end_time {self.end_time} is before start_time "
                             f"{self.start_time}")


@dataclass
class Wind:
    """Uniform wind: ``velocity`` (3,) m/s, air ``density`` kg/m^3, tangential ``drag``.

    Each field ``f`` is the step's parameter ``wind_f`` (a field of
    :class:`~diffcloth.state.Parameters`, read by ``from_scene``) and the scene file's key
    ``wind.f``, with that parameter's shape and rule (the step's table)."""

    velocity: torch.Tensor = field(default_factory=lambda: torch.zeros(3, dtype=DTYPE))
    density: torch.Tensor = field(default_factory=lambda: torch.tensor(1.0, dtype=DTYPE))
    drag: torch.Tensor = field(default_factory=lambda: torch.tensor(0.0, dtype=DTYPE))

    def __post_init__(self):
        for f in dataclasses.fields(self):
            setattr(self, f.name, checks.check_parameter(getattr(self, f.name), f"wind_{f.name}",
                                                         f"wind.{f.name}"))


@dataclass
class Obstacle:
    """A triangle-mesh obstacle, static or moved by ``motion``."""

    mesh: Mesh
    transform: Transform = field(default_factory=Transform)
    motion: Motion | None = None

    def __post_init__(self):
        if not isinstance(self.mesh, Mesh):
            hint = (" (the shape functions of diffcloth.obstacles return (vertices, faces): "
                    "wrap them as Mesh(*...))" if isinstance(self.mesh, tuple) else "")
            raise TypeError(f"obstacle.mesh must be a Mesh, got {type(self.mesh).__name__}"
                            f"{hint}")
        if not isinstance(self.transform, Transform):
            raise TypeError(f"obstacle.transform must be a Transform, got "
                            f"{type(self.transform).__name__}")
        if self.mesh.num_faces == 0:
            raise ValueError("obstacle.mesh is empty: an obstacle needs at least one face")
        _check_placed(self.mesh, self.transform, "obstacle")
        if self.motion is not None and not isinstance(self.motion, Motion):
            raise TypeError(f"obstacle.motion must be a Motion or None, got "
                            f"{type(self.motion).__name__}")


@dataclass
class Magic:
    """ArcSim's ``magic`` numbers, with ArcSim's defaults (magic.hpp, conf.cpp).

    * ``handle_stiffness`` (N/m): the springs that pin handle nodes.
    * ``collision_stiffness`` (N/m per m^2 of area) and ``repulsion_thickness`` r (m): the
      proximity repulsion, a penalty on pairs closer than r (see :attr:`Scene.proximity`).
    * ``projection_thickness`` (m): the collision thickness of the impact-zone response, and
      the distance below which proximity pairs are projected apart; ``None`` gives ArcSim's
      default ``0.1 * repulsion_thickness``.
    * ``repulsion_linear_depth`` (m): with ``ModelOptions(contact="implicit")``, the depth
      beyond which the penalty's force grows linearly (its stiffness stays that of this
      depth) instead of with the square of the depth; ``None`` gives ``0.01 *
      repulsion_thickness``, deeper than resting cloth sits (a few micrometres with the
      default stiffness), so that resting contact is ArcSim's penalty and only deep starts
      (after an impact) see the linear force, which Newton's method solves without halving the
      depth iteration after iteration. ``0``: ArcSim's cubic throughout.
    """

    handle_stiffness: float = 1e3
    collision_stiffness: float = 1e9
    repulsion_thickness: float = 1e-3
    projection_thickness: float | None = None
    repulsion_linear_depth: float | None = None

    def __post_init__(self):
        if self.projection_thickness is None:
            self.projection_thickness = 0.1 * self.repulsion_thickness
        if self.repulsion_linear_depth is None:
            self.repulsion_linear_depth = 0.01 * self.repulsion_thickness
        for name in ("handle_stiffness", "collision_stiffness", "repulsion_thickness",
                     "projection_thickness", "repulsion_linear_depth"):
            value = getattr(self, name)
            checks.check_device(value, f"magic.{name}")
            if isinstance(value, str):
                raise ValueError(f"magic.{name} must be a number, got {value!r}")
            if isinstance(value, bool) or (isinstance(value, torch.Tensor) and value.numel() != 1):
                raise ValueError(f"magic.{name} must be a number, got {value!r}")
            try:
                v = float(value.detach() if isinstance(value, torch.Tensor) else value)
            except (TypeError, ValueError) as e:
                raise ValueError(f"magic.{name} must be a number, got {value!r}") from e
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"magic.{name} must be finite and >= 0, got {value!r}")
        if not float(self.repulsion_thickness) > 0:
            raise ValueError(
                f"magic.repulsion_thickness must be positive, got {self.repulsion_thickness!r}")


@dataclass(frozen=True)
class ModelOptions:
    """Model choices where the paper's modified ArcSim differs from the plain model.

    The defaults are the plain model; :meth:`paper` gives the choices with which diffcloth
    retraces the paper's own simulated sequences (docs/arcsim_differences.md):

    * ``stretching_lookup``: ``"direct"`` evaluates the stretching stiffness from the table;
      ``"grid"`` reads ArcSim's 30x30x30 cache of it trilinearly (dde.cpp).
    * ``bending_angle``: ``"absolute"`` reads the bending table at ``|theta|``; ``"signed"`` at
      ArcSim's signed angle, clamped at zero curvature (the paper's ``bending_stiffness``).
    * ``lagged_geometry``: the wind's face normals and the bending table's angle come from the
      positions at which ArcSim last refreshed its world-space data (the start of the
      previous step, or the end of its collision response): ``State.geometry_x``.
    * ``impacts``: ``"thickness"`` counts pairs closer than the collision thickness at a
      coplanarity time as impacts, all at once; ``"arcsim"`` counts only pairs that meet (the
      vertex inside the face, the edges crossing) and resolves per round only the impacts
      that share no vertex with an earlier one (collision.cpp).
    * ``handle_velocity``: the handle springs enter the linearized step fully, ``b`` with their
      ``dt^2 J v`` (as ArcSim); ``False`` leaves that term out, as the step's formula in the
      reference notes writes it (for comparison).
    * ``impact_velocity``: the velocity change of the impact response. ``"bounded"``: at most
      the speed that undoes the vertex's own motion over the step plus the obstacles' largest
      speed (a vertex pushed out to the collision thickness moves there without gaining
      further speed); ``"arcsim"``: ``(z - x) / dt`` in full, as ArcSim.
    * ``static_friction``: the cap of the proximity friction, ``|f| / |v_t| <= K / (dt sum
      w^2 / m)``, the slope of its static regime. ``"arcsim"`` (K = 1, ArcSim's): the friction
      stops the start velocity within the step, and a load below the friction limit then
      moves the cloth again every step, a creep at ``dt`` times its acceleration; ``"stick"``
      (K = 1000): the cloth stays put (the creep 1000 times smaller, tens of micrometres per
      second) as long as the load is below ``mu`` times the normal force, and slides with
      kinetic friction above it.
    * ``proximity_pairs``: which pairs become proximity constraints. ``"continuous"``: every
      vertex-face and edge-edge pair within ``2 r`` at its true distance (to the closest point
      of the triangle, between the segments), near-parallel edges faded out (IPC's mollifier),
      so that a pair's distance, normal and weights change continuously with the positions
      and a pair enters or leaves only where its penalty is zero; ``"arcsim"``: ArcSim's, a
      vertex over a face's interior or two edges whose lines' closest points lie within both,
      the closest pair per primitive and side (a pair can appear with its full penalty, and
      the step's result jumps there).
    * ``contact``: how the proximity constraints enter the step. ``"implicit"``: the
      repulsion and the friction act at the end of the step, on the end positions and
      velocities (implicit Euler for the contact forces; the other forces stay linearized at
      the start), solved to convergence by Newton iterations inside the step (a line search
      on the step's convex potential); the friction is then Coulomb's on the end velocity
      (``|f| = mu f_n`` while sliding, the static regime a stiff viscous one of slope ``K /
      (dt sum w^2 / m)``, ``K`` from ``static_friction``, smoothed over the velocity at which
      the two meet), with the normal force of the start of the step. ``"linearized"``:
      ArcSim's, the penalty and the friction linearized at the start of the step (one solve;
      a stiff penalty that switches on at the start makes the result, and its derivative,
      jump by the step's whole motion: docs/contact.md).
    * ``degenerate_pairs``: which proximity pairs are too degenerate to repel. ``"relative"``:
      those whose triangle or edge-pair cross product is below 1e-3 of the product of its two
      lengths (nearly collinear or parallel); ``"absolute"``: ArcSim's squared norm below
      1e-6 m^4, which also drops every pair of a mesh finer than about 3 cm.
    * ``wind``: the wind force. ``"integrated"``: per face, the mean over the step of the
      quadratic pressure and the linear drag acting on the face's own mass, so that the
      relative air speed decays as the exact solution says (the explicit force divided by
      ``1 + rho |v_n| dt / sigma``, the drag times ``(1 - exp(-c dt)) / (c dt)``,
      ``c = drag / sigma``, ``sigma`` the areal density): the wind never reverses the cloth's
      motion relative to the air, at any speed or step; ``"explicit"``: the force at the start
      of the step (ArcSim's), which overshoots once ``rho |v_n| dt / sigma`` nears 1 (a cloth
      thrown at 50 m/s through still air comes back up).
    * ``linear_solver``: ``"direct"`` factors the step's matrix for every solve; ``"reuse"``
      solves it by conjugate gradients preconditioned with a recent step's factor, to 1e-13 of
      the solution (csrc/core/factor_reuse.h; docs/factor_reuse.md says where it pays).
    """

    stretching_lookup: str = "direct"
    bending_angle: str = "absolute"
    lagged_geometry: bool = False
    impacts: str = "thickness"
    handle_velocity: bool = True
    degenerate_pairs: str = "relative"
    impact_velocity: str = "bounded"
    static_friction: str = "stick"
    wind: str = "integrated"
    proximity_pairs: str = "continuous"
    contact: str = "implicit"
    linear_solver: str = "direct"

    def __post_init__(self):
        choices = {"stretching_lookup": ("direct", "grid"),
                   "bending_angle": ("absolute", "signed"),
                   "impacts": ("thickness", "arcsim"),
                   "degenerate_pairs": ("relative", "absolute"),
                   "impact_velocity": ("bounded", "arcsim"),
                   "static_friction": ("stick", "arcsim"),
                   "wind": ("integrated", "explicit"),
                   "proximity_pairs": ("continuous", "arcsim"),
                   "contact": ("implicit", "linearized"),
                   "linear_solver": ("direct", "reuse")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"ModelOptions.{name} must be one of {allowed}, got "
                                 f"{getattr(self, name)!r}")
        for name in ("lagged_geometry", "handle_velocity"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"ModelOptions.{name} must be a bool, got "
                                f"{type(getattr(self, name)).__name__}")

    @classmethod
    def paper(cls) -> ModelOptions:
        """The model as the paper's code (its modified ArcSim) computes it."""
        return cls(stretching_lookup="grid", bending_angle="signed", lagged_geometry=True,
                   impacts="arcsim", degenerate_pairs="absolute", impact_velocity="arcsim",
                   static_friction="arcsim", wind="explicit", proximity_pairs="arcsim",
                   contact="linearized")

    @property
    def friction_cap(self) -> float:
        """K of the proximity friction's cap (``static_friction``)."""
        return 1.0 if self.static_friction == "arcsim" else 1000.0

    @functools.cached_property
    def flags(self) -> int:
        """The bits of the step op's ``model_flags`` (:class:`diffcloth.ops.ModelFlag`)."""
        from .ops import ModelFlag as F

        on = {F.STRETCHING_GRID: self.stretching_lookup == "grid",
              F.BENDING_SIGNED: self.bending_angle == "signed",
              F.NO_HANDLE_VELOCITY: not self.handle_velocity,
              F.PROXIMITY_ABSOLUTE: self.degenerate_pairs == "absolute",
              F.WIND_EXPLICIT: self.wind == "explicit",
              F.CONTACT_IMPLICIT: self.contact == "implicit",
              F.LINEAR_SOLVER_REUSE: self.linear_solver == "reuse"}
        return int(sum((bit for bit, set_ in on.items() if set_), F(0)))


@dataclass
class Scene:
    """A simulation: time stepping, cloths, handles, forces, obstacles.

    ``dt = frame_time / frame_steps``. ``disable`` lists features switched off, as in ArcSim
    (``"collision"`` or ``"collisions"``, ``"proximity"``; the ArcSim modules this simulator
    does not have, ``"plasticity"``, ``"popfilter"``, ``"remeshing"``, ``"separation"``,
    ``"strainlimiting"``, are accepted and change nothing); other names raise ``ValueError``.

    ``proximity`` (on by default, as in ArcSim) turns on ArcSim's proximity constraints: a
    repulsion between parts of the cloth, and between the cloth and the obstacles, closer than
    ``2 * magic.repulsion_thickness`` (a one-sided penalty in the implicit solve, with Coulomb
    friction of coefficient ``friction`` between cloth and cloth and ``obstacle_friction``
    between cloth and obstacle, ArcSim's ``friction`` and ``obs_friction``). It holds resting
    cloth off a surface before the step, so that the impact response has little to do. The
    cloth-cloth pairs need self-collision on, the cloth-obstacle pairs obstacles; collision
    handling must be on. The two coefficients may be tensors that require grad (they also
    travel in :class:`~diffcloth.Parameters`). ``model`` holds the :class:`ModelOptions`.
    """

    cloths: list[Cloth] = field(default_factory=list)
    handles: list[Handle] = field(default_factory=list)
    obstacles: list[Obstacle] = field(default_factory=list)
    gravity: torch.Tensor = field(
        default_factory=lambda: torch.tensor([0.0, 0.0, -9.8], dtype=DTYPE))
    wind: Wind = field(default_factory=Wind)
    magic: Magic = field(default_factory=Magic)
    frame_time: float = 0.04
    frame_steps: int = 2
    end_time: float | None = None
    disable: list[str] = field(default_factory=list)
    self_collision: bool = True
    proximity: bool = True
    friction: float | torch.Tensor = 0.6
    obstacle_friction: float | torch.Tensor = 0.3
    model: ModelOptions = field(default_factory=ModelOptions)

    def __post_init__(self):
        for name, kind in (("cloths", Cloth), ("handles", Handle), ("obstacles", Obstacle)):
            items = getattr(self, name)
            if not isinstance(items, (list, tuple)):
                raise TypeError(f"scene.{name} must be a list of {kind.__name__}, got "
                                f"{type(items).__name__}")
            for i, item in enumerate(items):
                if not isinstance(item, kind):
                    raise TypeError(f"scene.{name}[{i}] must be a {kind.__name__}, got "
                                    f"{type(item).__name__}")
            setattr(self, name, list(items))
        for name in ("frame_time", "end_time"):
            value = getattr(self, name)
            if name == "end_time" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (numbers.Real, torch.Tensor)):
                raise TypeError(f"{name} must be a number, got {value!r}")
        if isinstance(self.frame_steps, bool) or not isinstance(self.frame_steps, numbers.Real):
            raise TypeError(f"frame_steps must be an integer, got {self.frame_steps!r}")
        self.gravity = checks.check_vec3(self.gravity, "gravity")
        if not isinstance(self.wind, Wind):
            raise TypeError(f"wind must be a Wind, got {type(self.wind).__name__}")
        if not isinstance(self.magic, Magic):
            raise TypeError(f"magic must be a Magic, got {type(self.magic).__name__}")
        self.disable = checks.check_disable(self.disable, "disable")
        if not isinstance(self.model, ModelOptions):
            raise TypeError(f"model must be a ModelOptions, got {type(self.model).__name__}")
        self.friction = checks.check_nonnegative(self.friction, "friction")
        self.obstacle_friction = checks.check_nonnegative(self.obstacle_friction,
                                                          "obstacle_friction")
        if not (math.isfinite(float(self.frame_time)) and self.frame_time > 0):
            raise ValueError(f"frame_time must be finite and positive, got {self.frame_time}")
        if int(self.frame_steps) != self.frame_steps or self.frame_steps < 1:
            raise ValueError(f"frame_steps must be a positive integer, got {self.frame_steps}")
        if self.end_time is not None and not (math.isfinite(float(self.end_time))
                                              and self.end_time >= 0):
            raise ValueError(f"end_time must be None or finite and >= 0, got {self.end_time}")
        warn_thick_contact(self, stacklevel=4)

    @property
    def dt(self) -> float:
        return self.frame_time / self.frame_steps

    def replace(self, **changes: Any) -> Scene:
        return dataclasses.replace(self, **changes)
