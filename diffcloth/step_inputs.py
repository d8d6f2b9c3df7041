"""The inputs of one implicit step: :class:`StepInputs` gathers the arguments of
:func:`diffcloth.ops.implicit_step` by name from the model, the state, the control, the
parameters and the scene's handles and obstacles, finding the proximity pairs on the way."""

from __future__ import annotations

import math
import time

import torch

from . import ops, seams
from .cloth_model import ClothModel
from .kinematics import Handles, Obstacles
from .scene import Scene
from .state import Control, Parameters, State
from .step_collision import StepCollision
from .tensors import DTYPE

__all__ = ["STEP_BACKWARDS", "StepInputs", "check_solver_options"]

# Simulator(step_backward=...): the exact backward, or the approximation without the derivative
# of the force Jacobian (ModelFlag.BACKWARD_NO_JACOBIAN_DERIVATIVE, read by the backward only).
STEP_BACKWARDS = ("exact", "no_jacobian_derivative")
_NO_JACOBIAN_DERIVATIVE = int(ops.ModelFlag.BACKWARD_NO_JACOBIAN_DERIVATIVE)


def check_solver_options(newton_iterations, newton_tol, step_backward) -> tuple[int, float, str]:
    """The implicit solve's options of :class:`~diffcloth.Simulator` checked (``ValueError``),
    as ``(newton_iterations, newton_tol, step_backward)``."""
    if step_backward not in STEP_BACKWARDS:
        raise ValueError(f"step_backward must be one of {STEP_BACKWARDS}, got "
                         f"{step_backward!r}")
    if step_backward != "exact" and newton_iterations != 1:
        raise ValueError("step_backward='no_jacobian_derivative' approximates the "
                         "linearized step's backward; it needs newton_iterations=1")
    if (isinstance(newton_iterations, bool) or not isinstance(newton_iterations, int)
            or newton_iterations < 1):
        raise ValueError(f"newton_iterations must be a positive integer, got "
                         f"{newton_iterations!r}")
    if (isinstance(newton_tol, bool) or not isinstance(newton_tol, (int, float))
            or not math.isfinite(newton_tol) or newton_tol < 0):
        raise ValueError(f"newton_tol must be a finite number >= 0, got {newton_tol!r}")
    return int(newton_iterations), float(newton_tol), step_backward


class StepInputs:
    """The builder of a step's arguments (:meth:`build`) for a scene's model.

    Args:
        scene, model, handles, obstacles: the scene, its :class:`ClothModel` and its
            :class:`~diffcloth.kinematics.Handles` and :class:`~diffcloth.kinematics.Obstacles`.
        collision: the scene's :class:`~diffcloth.step_collision.StepCollision`: with
            ``proximity_enabled``, ArcSim's proximity pairs (repulsion constraints) are found
            for the solve, cloth-obstacle ones when it handles obstacles, cloth-cloth ones
            when it handles self-collision.
        newton_iterations, newton_tol, step_backward: the implicit solve's options (see
            :class:`~diffcloth.Simulator`, checked by :func:`check_solver_options`); the
            backward's model flag is added to the scene's ``ModelOptions.flags``.
    """

    def __init__(self, scene: Scene, model: ClothModel, handles: Handles, obstacles: Obstacles,
                 collision: StepCollision, *, newton_iterations: int, newton_tol: float,
                 step_backward: str):
        self.scene, self.model, self.handles, self.obstacles = scene, model, handles, obstacles
        self.proximity = collision.proximity_enabled
        self.obstacle_pairs = collision.handles_obstacles
        self.self_pairs = collision.handles_self_collision
        self.backward_flag = _NO_JACOBIAN_DERIVATIVE if step_backward != "exact" else 0
        self.newton_iterations, self.newton_tol = newton_iterations, newton_tol
        self._zero_force = torch.zeros((model.num_vertices, 3), dtype=DTYPE)
        self._no_geometry = torch.zeros((0, 3), dtype=DTYPE)
        self._no_proximity = (torch.zeros((0, 4), dtype=torch.long),
                              torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=DTYPE))

    def geometry(self, state: State) -> torch.Tensor:
        """The geometry positions of the step: ``state.geometry_x`` under lagged geometry (the
        state's own positions when it has none), else an empty ``(0, 3)`` tensor."""
        if not self.scene.model.lagged_geometry:
            return self._no_geometry
        g = state.geometry_x  # checked with the state
        return state.x if g is None else g

    def profile(self, state: State, params: Parameters, repeats: int = 10) -> dict:
        """Seconds spent in the parts of one forward step from ``state`` without controls
        (:func:`diffcloth.ops.implicit_step_profile`: assembly, factorization, solve)."""
        with torch.no_grad():
            obs_end = self.obstacles.end(Control(), state.time + self.scene.dt)
            args, _ = self.build(state, Control(), params, obs_end)
            asm, fac, sol = ops.implicit_step_profile(**args, repeats=repeats)
        return {"assembly": asm, "factorization": fac, "solve": sol}

    def build(self, state: State, control: Control, params: Parameters,
              obs_end: torch.Tensor | None = None,
              find_proximity: bool = True) -> tuple[dict, float]:
        """The keyword arguments of :func:`diffcloth.ops.implicit_step` for a step from
        ``state`` (float64, checked, like ``control`` and ``params``) with the obstacles at
        ``obs_end`` at its end, and the seconds spent finding the proximity pairs (0 without
        them). ``find_proximity=False`` leaves the proximity rows empty (a batch finds them
        for all its scenes in one call, :meth:`batch_proximity`)."""
        m, dt = self.model, self.scene.dt
        force = control.external_force
        if force is None:
            force = self._zero_force
        targets = control.handle_targets
        if targets is None:
            targets = self.handles.targets(state.time + dt)
        active = self.handles.active(state.time)
        nodes = self.handles.nodes
        if active is not None:
            nodes, targets = nodes[active], targets[active]
        magic = self.scene.magic
        options = self.scene.model
        geometry = self.geometry(state)
        obstacle_x, obstacle_v = self.obstacles.motion(state, obs_end, dt)
        seconds = 0.0
        if self.proximity and find_proximity:
            obstacles = None
            if self.obstacle_pairs:
                obstacles = (obstacle_x, *self._obstacle_mesh())
            tp = time.perf_counter()
            pv, pk, pa = ops.proximity_pairs(
                state.x, geometry if geometry.shape[0] else state.x, *self._pair_mesh(),
                obstacles=obstacles, aliases=self._aliases(state.x), **self._pair_options())
            ps = pa * float(magic.collision_stiffness)
            seconds = time.perf_counter() - tp
        else:
            pv, pk, ps = self._no_proximity
        args = dict(
            x=state.x, v=state.v, geometry_x=geometry,
            faces=m.faces, face_material=m.face_material, dm_inv=m.dm_inv,
            face_area=m.face_area, hinges=m.hinges, hinge_material=m.hinge_material,
            hinge_data=m.hinge_data, **params.as_dict(), external_force=force,
            handle_nodes=nodes, handle_targets=targets,
            obstacle_x=obstacle_x, obstacle_v=obstacle_v,
            proximity_verts=pv, proximity_kind=pk, proximity_stiffness=ps,
            dt=dt, topology_key=m.topology_key,
            model_flags=options.flags | self.backward_flag,
            repulsion_thickness=float(magic.repulsion_thickness),
            repulsion_linear_depth=float(magic.repulsion_linear_depth),
            projection_thickness=float(magic.projection_thickness),
            friction_cap=options.friction_cap,
            newton_iterations=self.newton_iterations, newton_tol=self.newton_tol,
        )
        return args, seconds

    def batch_proximity(self, x: torch.Tensor, scene_args: list[dict]):
        """The proximity rows of the steps of a batch of scenes that share this one's mesh,
        options and contact settings (:class:`~diffcloth.BatchSimulator`): ``x`` ``(B, n, 3)``
        their positions and ``scene_args`` their :meth:`build` arguments (without the rows).
        Returns ``(verts (B, P, 4), kind (B, P), stiffness (B, P), count (B,), seconds (B,))``,
        each scene's rows those :meth:`build` finds for it, padded
        (:func:`diffcloth.ops.proximity_pairs_batch`)."""
        geometry = torch.stack([a["geometry_x"] if a["geometry_x"].shape[0] else a["x"]
                                for a in scene_args]) if self.scene.model.lagged_geometry else x
        obstacles = None
        if self.obstacle_pairs:
            obstacles = (torch.stack([a["obstacle_x"] for a in scene_args]),
                         *self._obstacle_mesh())
        aliases = None
        if self.model.aliases is not None:
            rows = [self._aliases(a["x"]) for a in scene_args]
            if any(r is not None for r in rows):
                identity = torch.arange(self.model.num_vertices)
                aliases = torch.stack([identity if r is None else r for r in rows])
        pv, pk, pa, count, seconds = ops.proximity_pairs_batch(
            x, geometry, *self._pair_mesh(), obstacles=obstacles, aliases=aliases,
            **self._pair_options())
        return pv, pk, pa * float(self.scene.magic.collision_stiffness), count, seconds

    # the proximity operators' inputs, the same for one scene and a batch
    def _pair_mesh(self) -> tuple:
        m = self.model
        return (m.faces, m.proximity_edges, m.proximity_edge_faces, m.face_area, m.vertex_area,
                m.edge_area, float(self.scene.magic.repulsion_thickness))

    def _pair_options(self) -> dict:
        options = self.scene.model
        return dict(self_pairs=self.self_pairs, absolute=options.degenerate_pairs == "absolute",
                    continuous=options.proximity_pairs == "continuous")

    def _obstacle_mesh(self) -> tuple:
        return (self.obstacles.faces, *self.obstacles.edges)

    def _aliases(self, x: torch.Tensor):
        m = self.model
        return seams.collision_aliases(x, m.aliases, m.alias_tolerance)
