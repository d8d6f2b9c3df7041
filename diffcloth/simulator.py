"""The simulator: the differentiable step and rollouts of a :class:`~diffcloth.Scene`.

Design after the Model / State / Control split: :class:`ClothModel` holds what does not change
during a simulation (rest shape, topology, material indices), :class:`State` the positions and
velocities, :class:`Control` the per-step inputs and :class:`Parameters` the differentiable
parameters. :meth:`Simulator.step` returns a new :class:`State` and never modifies its inputs,
so every step can sit on the autograd tape.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import torch

from . import gradient_monitor, ops, seams
from .cloth_model import ClothModel, arcsim_edges
from .collision import feature_edges, mesh_edges
from .scene import Scene
from .scene_checks import check_disable, check_nodes
from .state import Control, Parameters, State, StepStatus
from .tensors import DTYPE, as_float64, caller_dtype

# Simulator(step_backward=...): the exact backward, or the approximation without the derivative
# of the force Jacobian (ModelFlag.BACKWARD_NO_JACOBIAN_DERIVATIVE, read by the backward only).
STEP_BACKWARDS = ("exact", "no_jacobian_derivative")
# The divergence warning's safe dt per wind speed: (largest wind speed in m/s, dt in s) where the
# stability map (experiments/stability.py, docs/accuracy.md) finds the hanging cloth bounded.
SAFE_DT_BY_WIND = ((5.0, 0.1), (20.0, 0.03), (100.0, 0.01))
_NO_JACOBIAN_DERIVATIVE = int(ops.ModelFlag.BACKWARD_NO_JACOBIAN_DERIVATIVE)

__all__ = ["ClothModel", "Control", "Parameters", "Simulator", "State", "StepStatus"]


class Simulator:
    """Differentiable cloth simulator for a :class:`~diffcloth.Scene`.

    ``dt = scene.frame_time / scene.frame_steps``. The differentiable parameters of a step
    (materials, gravity, wind, handle stiffness) come in a :class:`Parameters` passed to
    :meth:`step` and :meth:`rollout`; without one they are read from the scene
    (:meth:`parameters`), so gradients reach the scene's tensors that require grad.

    Collision handling (continuous detection, impact zones, exact QP per zone) follows the
    implicit solve when the scene has obstacles or self-collision on, unless
    ``scene.disable`` names ``"collisions"``; with neither, none of it runs.

    Args:
        scene: the scene.
        keep_factors: keep each step's Cholesky factor for the backward (fast backward, memory
            per step, see :func:`diffcloth.ops.factor_memory`); ``False`` refactors instead.
        collision_backward: ``"qr"`` (the QR method, default) or ``"kkt"`` (dense KKT, slow,
            for comparison).
        max_collision_iterations: detection-and-response rounds before the rigid fallback
            (default: 30; 100, ArcSim's limit, under ``ModelOptions(impacts="arcsim")``,
            whose rounds each resolve one impact per vertex).
        check_intersections: after every step, count the edges that cross a triangle
            (:func:`diffcloth.collision.intersections`, cloth-cloth and cloth-obstacle) into
            ``StepStatus.intersections`` (a few ms at 64x64; default off, -1 there).
        newton_iterations: at most this many iterations of each step's implicit solve. 1 (the
            default) is the linearized implicit Euler step (ArcSim's: one sparse solve). More
            iterations go on from it to solve the implicit Euler equations with all forces
            at the end of the step (the wind, the explicit forces and the friction's
            coefficient stay at the start), Newton-like (the linearized step's matrix,
            factored once more at the first end positions, as preconditioner; Anderson
            acceleration), until the residual is below ``newton_tol``; the backward is then
            the exact gradient of the converged solution (implicit function theorem, solved
            the same way). ``StepStatus.newton_iterations`` and ``newton_residual`` report
            each step; a step that does not converge keeps its iterate of the smallest
            residual, never worse than the linearized step (its gradient is then that of the
            nearby exact solution, not exact). The model's stiffness
            tables make the equations only piecewise smooth: expect tens of iterations at
            dt 0.02 s (docs/accuracy.md).
        newton_tol: the relative residual at which the iterations stop, ``|R| / max(|M (v' -
            v)|, dt |M g|)`` with ``R`` the implicit Euler equations' residual (default
            1e-8).
        step_backward: ``"exact"`` (the default: the exact gradient of the step) or
            ``"no_jacobian_derivative"``, an approximation for comparison: the backward of the
            linearized step without the derivative of the force Jacobian ``J`` (the terms
            ``d(J w)/d(input)`` of ``dt (dt + d) J w``: their derivative in the positions, the
            stiffness tables and the damping), what an implementation that differentiates only
            the forces would compute. Its error is measured in docs/accuracy.md. The forward is
            unchanged.

    :meth:`reset` warns (``RuntimeWarning``) when collision handling is on and the scene starts
    with edges crossing triangles: continuous collision detection keeps what it is given and
    cannot undo such a start.
    """

    def __init__(self, scene: Scene, keep_factors: bool = True, collision_backward: str = "qr",
                 max_collision_iterations: int | None = None, check_intersections: bool = False,
                 newton_iterations: int = 1, newton_tol: float = 1e-8,
                 step_backward: str = "exact"):
        self.scene = scene
        if step_backward not in STEP_BACKWARDS:
            raise ValueError(f"step_backward must be one of {STEP_BACKWARDS}, got "
                             f"{step_backward!r}")
        if step_backward != "exact" and newton_iterations != 1:
            raise ValueError("step_backward='no_jacobian_derivative' approximates the "
                             "linearized step's backward; it needs newton_iterations=1")
        self.step_backward = step_backward
        self._backward_flag = _NO_JACOBIAN_DERIVATIVE if step_backward != "exact" else 0
        if (isinstance(newton_iterations, bool) or not isinstance(newton_iterations, int)
                or newton_iterations < 1):
            raise ValueError(f"newton_iterations must be a positive integer, got "
                             f"{newton_iterations!r}")
        if (isinstance(newton_tol, bool) or not isinstance(newton_tol, (int, float))
                or not math.isfinite(newton_tol) or newton_tol < 0):
            raise ValueError(f"newton_tol must be a finite number >= 0, got {newton_tol!r}")
        self.newton_iterations, self.newton_tol = int(newton_iterations), float(newton_tol)
        self.check_intersections = bool(check_intersections)
        # The model's rest shapes carry each cloth's transform scale (Cloth.rest_mesh).
        self.model = ClothModel(scene.replace(cloths=[
            dataclasses.replace(c, mesh=c.rest_mesh()) for c in scene.cloths]))
        self.keep_factors = keep_factors
        if collision_backward not in ("qr", "kkt"):
            raise ValueError(
                f"collision_backward must be 'qr' or 'kkt', got {collision_backward!r}")
        self.collision_backward = collision_backward
        if max_collision_iterations is None:
            max_collision_iterations = 100 if scene.model.impacts == "arcsim" else 30
        iters = max_collision_iterations
        if int(iters) != iters or iters < 1:
            raise ValueError(f"max_collision_iterations must be a positive integer, got "
                             f"{max_collision_iterations!r}")
        self.max_collision_iterations = int(max_collision_iterations)
        self._setup_obstacles()
        if self.handles_self_collision and self.model.seams:
            # unwelded seams open by a hairline, so that their sides have a contact distance
            gap = 2 * max(float(scene.magic.projection_thickness),
                          0.1 * float(scene.magic.repulsion_thickness))
            self.model.x0 = seams.open_seams(self.model.x0, self.model.edges, self.model.seams,
                                             gap)
        self._handle_nodes, self._handle_slices = self._collect_handles()
        self._zero_force = torch.zeros((self.model.num_vertices, 3), dtype=DTYPE)
        self._no_geometry = torch.zeros((0, 3), dtype=DTYPE)
        self._no_proximity = (torch.zeros((0, 4), dtype=torch.long),
                              torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=DTYPE))
        self._handle_rest = self.model.x0[self._handle_nodes]
        self._last_proximity_seconds = 0.0
        self._warn_thick_collisions()
        # The divergence guard (_check_divergence): the cloths' size, their mass, one warning.
        x0 = self.model.x0
        self._size = float((x0.max(0).values - x0.min(0).values).norm())
        self._kept_masses = None  # (densities, vertex masses) of the last step without grad
        self._guard_mass = self.vertex_masses().detach()[:, None]  # the scene's masses
        self._mass = float(self._guard_mass.sum())
        self._warned_divergence = False
        # the gradient's growth backwards through this simulator's steps (a warning past 1e6)
        self.gradient_monitor = gradient_monitor.GradientMonitor()

    # --- basic facts ---------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return self.scene.dt

    @property
    def num_vertices(self) -> int:
        return self.model.num_vertices

    @property
    def num_handle_nodes(self) -> int:
        return int(self._handle_nodes.shape[0])

    def _collect_handles(self):
        nodes, slices, start = [], [], 0
        for i, h in enumerate(self.scene.handles):
            if not 0 <= h.cloth < len(self.scene.cloths):
                raise ValueError(f"handles[{i}].cloth = {h.cloth} is not a cloth of the scene")
            n_cloth = self.model.vertex_offsets[h.cloth + 1] - self.model.vertex_offsets[h.cloth]
            idx = torch.as_tensor(check_nodes(h.nodes, f"handles[{i}].nodes"), dtype=torch.long)
            if idx.numel() and (idx.min() < 0 or idx.max() >= n_cloth):
                bad = int(idx.max() if idx.max() >= n_cloth else idx.min())
                raise ValueError(
                    f"handles[{i}].nodes has index {bad} out of range [0, {n_cloth})")
            nodes.append(idx + self.model.vertex_offsets[h.cloth])
            slices.append(slice(start, start + idx.numel()))
            start += idx.numel()
        all_nodes = torch.cat(nodes) if nodes else torch.zeros(0, dtype=torch.long)
        return all_nodes, slices

    def _setup_obstacles(self):
        faces, offset = [], 0
        self._obstacle_base = []
        for ob in self.scene.obstacles:
            ob.mesh.validate()
            base = ob.transform.apply(ob.mesh.vertices.detach())
            self._obstacle_base.append(base)
            faces.append(ob.mesh.faces + offset)
            offset += base.shape[0]
        self.obstacle_faces = torch.cat(faces) if faces else torch.zeros((0, 3), dtype=torch.long)
        self.num_obstacle_vertices = offset
        self._obstacle_edges = arcsim_edges(self.obstacle_faces)
        # The detection's obstacle edges, kept: without ArcSim's impact rules their feature
        # edges only (a flat edge makes no edge-edge impact: the vertex-face impacts of the
        # faces around it hold the contact, and the impact of a cloth edge parallel to it in
        # that plane would take an ill-defined normal and contact point; the scene's shapes
        # decide, and rigid motions keep a flat edge flat).
        if self.scene.model.impacts == "arcsim":
            self._collision_edges = mesh_edges(self.obstacle_faces)
        else:
            base = (torch.cat(self._obstacle_base) if self._obstacle_base
                    else torch.zeros((0, 3), dtype=DTYPE))
            self._collision_edges = feature_edges(base, self.obstacle_faces)
        disabled = {d.lower() for d in check_disable(self.scene.disable, "scene.disable")}
        on = not ({"collision", "collisions"} & disabled)
        self.handles_obstacles = on and offset > 0
        self.handles_self_collision = on and self.scene.self_collision
        self.collisions_enabled = self.handles_obstacles or self.handles_self_collision
        # ArcSim's proximity constraints: cloth-cloth with self-collision, cloth-obstacle with
        # obstacles.
        self.proximity_enabled = (bool(self.scene.proximity) and self.collisions_enabled
                                  and "proximity" not in disabled)

    def _warn_thick_collisions(self):
        """A collision thickness over half the cloth's shortest edge leaves self-collision no
        solution: a vertex is then within the thickness of faces it does not belong to."""
        if not self.handles_self_collision or self.model.edges.shape[0] == 0:
            return
        e = self.model.edges
        shortest = float((self.model.x0[e[:, 0]] - self.model.x0[e[:, 1]]).norm(dim=1).min())
        thickness = float(self.scene.magic.projection_thickness)
        if thickness > 0.5 * shortest:
            warnings.warn(f"the collision thickness (magic.projection_thickness = {thickness:g} m) "
                          f"exceeds half the cloth's shortest edge ({shortest:g} m): "
                          "self-collision has no solution at this thickness and its impact "
                          "zones will fall back to rigid motion", RuntimeWarning, stacklevel=3)

    def obstacle_positions(self, time: float) -> torch.Tensor | None:
        """``(m, 3)`` obstacle vertex positions at ``time`` from the scene's motions."""
        if not self._obstacle_base:
            return None
        parts = []
        for ob, base in zip(self.scene.obstacles, self._obstacle_base, strict=True):
            parts.append(base if ob.motion is None else ob.motion.displace(base, time))
        return torch.cat(parts)

    def vertex_masses(self, params: Parameters | None = None) -> torch.Tensor:
        """``(n,)`` lumped vertex masses (kg) of ``params``' densities (default: the scene's)."""
        return self._masses(params).detach().clone()

    def _masses(self, params: Parameters | None) -> torch.Tensor:
        """The vertex masses, differentiable in ``params.density`` (where it requires grad;
        otherwise the masses of the last densities seen are reused while they are equal)."""
        density = (params or self.parameters()).density
        tracked = torch.is_grad_enabled() and density.requires_grad
        kept = self._kept_masses
        if not tracked and kept is not None and torch.equal(kept[0], density.detach()):
            return kept[1]
        m = self.model
        face_mass = density[m.face_material] * m.face_area / 3
        masses = torch.zeros(m.num_vertices, dtype=DTYPE).index_add_(
            0, m.faces.reshape(-1), face_mass.repeat_interleave(3))
        if not tracked:
            self._kept_masses = (density.detach().clone(), masses)
        return masses

    def energy(self, state: State, params: Parameters | None = None) -> dict[str, float]:
        """The energies of ``state`` in J (:func:`diffcloth.energy.energies`): ``kinetic``,
        ``stretching``, ``bending``, ``gravity`` (``-sum m g . x``) and ``elastic`` (stretching
        plus bending), for ``params`` (default: the scene's)."""
        from .energy import energies

        s = self._state64(state)
        with torch.no_grad():
            e = {k: float(t) for k, t in energies(self, s.x, s.v, self._params(params)).items()}
        e["elastic"] = e["stretching"] + e["bending"]
        return e

    # --- state ---------------------------------------------------------------------------------
    def reset(self) -> State:
        """The initial state: transformed cloth positions, initial velocities, time 0."""
        x0 = self.model.x0.clone()
        state = State(x=x0, v=self.model.v0.clone(), time=0.0, step=0,
                      obstacle_x=self.obstacle_positions(0.0),
                      geometry_x=x0 if self.scene.model.lagged_geometry else None)
        if self.collisions_enabled:
            hits = self.intersections(state)
            if len(hits):
                kinds = torch.bincount(hits.kind, minlength=3).tolist()
                warnings.warn(f"the scene starts intersected: {len(hits)} edge(s) cross a "
                              f"triangle ({kinds[0]} cloth-cloth, {kinds[1] + kinds[2]} "
                              "cloth-obstacle); collision handling cannot separate them",
                              RuntimeWarning, stacklevel=2)
        return state

    def intersections(self, state: State):
        """The edges crossing a triangle in ``state`` (:func:`diffcloth.collision.intersections`):
        cloth-cloth when self-collision is handled, cloth-obstacle when obstacles are."""
        from . import collision

        m = self.model
        obstacles = None
        if self.handles_obstacles and state.obstacle_x is not None:
            obstacles = (state.obstacle_x.detach(), self.obstacle_faces)
        hits = collision.intersections(state.x.detach(), m.faces, obstacles, edges=m.edges,
                                       aliases=self.collision_aliases(state.x))
        if not self.handles_self_collision:
            keep = hits.kind != collision.CLOTH_CLOTH
            hits = type(hits)(hits.edge[keep], hits.face[keep], hits.kind[keep])
        return hits

    def collision_aliases(self, x: torch.Tensor) -> torch.Tensor | None:
        """The collision aliases at positions ``x`` (n, 3), passed to the proximity pairs, the
        collision response and the crossing check: ``ClothModel.aliases`` (each vertex's
        representative in its seam) for the seam vertices that still touch their representative
        (within ``ClothModel.alias_tolerance``); None when none does (:mod:`diffcloth.seams`;
        docs/contact.md, "Seams")."""
        return seams.collision_aliases(x, self.model.aliases, self.model.alias_tolerance)

    def parameters(self, materials=None) -> Parameters:
        """The scene's :class:`Parameters` (sharing its tensors); ``materials`` (one per cloth)
        replaces the cloths' materials."""
        return Parameters.from_scene(self.scene, materials)

    def handle_targets(self, time: float) -> torch.Tensor:
        """``(K, 3)`` targets of all handle nodes at ``time`` from the scene's motions (a shared
        tensor when no handle moves: do not modify it in place)."""
        rest = self._handle_rest
        if not any(h.motion is not None for h in self.scene.handles):
            return rest  # held in place: the same (constant) targets every step
        parts = []
        for h, sl in zip(self.scene.handles, self._handle_slices, strict=True):
            p = rest[sl]
            if h.motion is not None:
                p = h.motion.displace(p, time)
            parts.append(p)
        return torch.cat(parts) if parts else rest

    def _active_handles(self, time: float) -> torch.Tensor | None:
        """Mask of the handle nodes active at ``time``; ``None`` when all are."""
        if all(h.start_time <= time < h.end_time for h in self.scene.handles):
            return None
        mask = torch.zeros(self.num_handle_nodes, dtype=torch.bool)
        for h, sl in zip(self.scene.handles, self._handle_slices, strict=True):
            if h.start_time <= time < h.end_time:
                mask[sl] = True
        return mask

    def _state64(self, state: State) -> State:
        """``state`` with float64 tensors (a float32 state converted), shapes and values
        checked."""
        if not isinstance(state, State):
            raise TypeError(f"state must be a State, got {type(state).__name__}")
        n = self.num_vertices
        x = as_float64(state.x, "state.x", (n, 3), finite=True)
        v = as_float64(state.v, "state.v", (n, 3), finite=True)
        g = state.geometry_x
        if g is not None:
            g = as_float64(g, "state.geometry_x", (n, 3), finite=True)
        obs = state.obstacle_x
        if obs is not None:
            obs = as_float64(obs, "state.obstacle_x", (self.num_obstacle_vertices, 3),
                             finite=True)
        if x is state.x and v is state.v and g is state.geometry_x and obs is state.obstacle_x:
            return state
        return dataclasses.replace(state, x=x, v=v, geometry_x=g, obstacle_x=obs)

    @staticmethod
    def _cast(state: State, dtype: torch.dtype) -> State:
        """``state`` with its tensors in ``dtype`` (the caller's), differentiably."""
        if dtype == DTYPE:
            return state

        def cast(t):
            return None if t is None else t.to(dtype)

        return dataclasses.replace(state, x=cast(state.x), v=cast(state.v),
                                   geometry_x=cast(state.geometry_x),
                                   obstacle_x=cast(state.obstacle_x))

    @staticmethod
    def _as_control(control) -> Control:
        if control is None:
            return Control()
        if isinstance(control, torch.Tensor):
            return Control(external_force=control)
        if isinstance(control, Control):
            return control
        raise TypeError("control must be None, a (n, 3) force tensor or a Control, got "
                        f"{type(control).__name__}")

    def _control(self, control) -> Control:
        """The step's :class:`Control` with float64 tensors (float32 ones converted), each of
        its shape and finite: checked here, before the solve."""
        c = self._as_control(control)
        force, targets, obstacles = c.external_force, c.handle_targets, c.obstacle_positions
        if force is not None:
            force = as_float64(force, "external_force", (self.num_vertices, 3), finite=True)
        if targets is not None:
            targets = as_float64(targets, "handle_targets", (self.num_handle_nodes, 3),
                                 finite=True)
        if obstacles is not None:
            if self.num_obstacle_vertices == 0:
                raise ValueError("obstacle_positions given, but the scene has no obstacles")
            obstacles = as_float64(obstacles, "obstacle_positions",
                                   (self.num_obstacle_vertices, 3), finite=True)
        return Control(external_force=force, handle_targets=targets,
                       obstacle_positions=obstacles)

    def _caller_dtype(self, state: State | None, controls) -> torch.dtype:
        """The dtype of the caller's state and controls (a tensor, a Control or a list of
        them), promoted; float64 when there are none."""
        tensors = [] if state is None else [state.x, state.v]
        if isinstance(controls, torch.Tensor):
            tensors.append(controls)
        elif controls is not None:
            for c in controls if isinstance(controls, (list, tuple)) else [controls]:
                if isinstance(c, Control):
                    tensors += [c.external_force, c.handle_targets, c.obstacle_positions]
                else:
                    tensors.append(c)
        return caller_dtype(*tensors)

    # --- stepping ------------------------------------------------------------------------------
    @torch.compiler.disable  # run eagerly inside a compiled model (see diffcloth.nn)
    def step(self, state: State, control: Control | torch.Tensor | None = None,
             params: Parameters | None = None) -> State:
        """Advance one time step; returns a new :class:`State` (inputs are not modified).

        ``control``: ``None``, an ``(n, 3)`` external force tensor (N per vertex), or a
        :class:`Control`. ``params``: the step's :class:`Parameters` (default: the scene's).

        The state, the control and the parameters may hold float32 tensors (any
        floating-point dtype): the step is computed in float64 and the new state is returned
        in the dtype of the state and control given (promoted as PyTorch does), so gradients
        reach float32 inputs as float32. Integer tensors raise ``TypeError``, tensors on
        another device ``ValueError`` naming it.
        """
        dtype = self._caller_dtype(state, control)
        new = self._advance(state, self._control(control), self._params(params))
        return self._cast(new, dtype)

    def _advance(self, state: State, control: Control, params: Parameters) -> State:
        """:meth:`step` with the control and parameters already checked and in float64."""
        state = self._state64(state)
        t_next = state.time + self.dt
        obs_end = self._obstacle_end(state, control, t_next)
        args = self._step_arguments(state, control, params, obs_end)
        t1 = time.perf_counter()
        with gradient_monitor.stepping(self.gradient_monitor, state.step):
            x_new, v_new, report = ops.implicit_step(**args, keep_factor=self.keep_factors,
                                                     return_info=True)
        t2 = time.perf_counter()
        status = StepStatus()
        lagged = self.scene.model.lagged_geometry
        # ArcSim refreshes its world-space data at the end of the implicit update, at the
        # (projected) start positions, and again after a collision response that moved the cloth.
        geometry = x_new - self.dt * v_new if lagged else None
        contacts = None
        if self.collisions_enabled:
            z, status, contacts, frozen = self._collide(state, x_new, obs_end, params)
            if status.impacts:  # otherwise z is x_new and the solver's v_new is exact
                v_new = v_new + self._response_velocity(state, v_new, x_new, z, obs_end, status)
                if frozen is not None:  # held at their start positions: at rest
                    v_new = torch.where(frozen[:, None], torch.zeros_like(v_new), v_new)
                x_new = z
                if lagged:
                    geometry = z
        status.proximity = int(args["proximity_kind"].shape[0])
        status.proximity_seconds = self._last_proximity_seconds if self.proximity_enabled else 0.0
        status.solve_seconds = t2 - t1
        status.newton_iterations, status.newton_residual = report.iterations, report.residual
        status.stage_seconds = {**report.assembly_seconds, "factorization": report.factor_seconds,
                                "solve": report.solve_seconds, "contact": report.contact_seconds,
                                "proximity pairs": status.proximity_seconds,
                                "collision detection": status.detection_seconds,
                                "collision response": status.response_seconds}
        status.stage_counts = {**report.assembly_elements, "contact": report.contact_pairs,
                               "contact friction": report.contact_friction_pairs,
                               "proximity pairs": status.proximity, "impacts": status.impacts}
        new = State(x=x_new, v=v_new, time=t_next, step=state.step + 1, obstacle_x=obs_end,
                    status=status, geometry_x=geometry, contacts=contacts)
        self._check_divergence(state, new, params)
        if self.check_intersections:
            status.intersections = len(self.intersections(new))
        return new

    def _check_divergence(self, state: State, new: State, params: Parameters) -> None:
        """The divergence guard: a step in which a vertex moves farther than the cloths' size,
        or the kinetic energy grows a thousandfold past the energy of a fall through that size,
        sets ``status.diverging`` and, the first time, warns with the likely causes."""
        with torch.no_grad():
            moved = float((new.x - state.x).norm(dim=1).max())
            # the scene's masses: a thousandfold jump does not hinge on the density's value
            ke0 = 0.5 * float((self._guard_mass * state.v**2).sum())
            ke1 = 0.5 * float((self._guard_mass * new.v**2).sum())
        floor = self._mass * 9.8 * max(self._size, 1e-3)
        far = moved > max(self._size, 1e-3)
        jump = ke1 > 1e3 * max(ke0, floor)
        if not (far or jump):
            return
        new.status.diverging = True
        if self._warned_divergence:
            return
        self._warned_divergence = True
        what = (f"a vertex moved {moved:.3g} m in one step of {self.dt:g} s, more than the "
                f"cloth's size ({self._size:.3g} m)" if far else
                f"its kinetic energy jumped from {ke0:.3g} J to {ke1:.3g} J")
        causes = [f"dt = {self.dt:g} s too large for the material's stiffness (raise "
                  "frame_steps)"]
        speed = float(torch.as_tensor(params.wind_velocity).detach().norm())
        if float(params.wind_density) > 0 and speed > 0:
            causes.append(f"the wind at {speed:.3g} m/s" + (
                " with the explicit wind force (ModelOptions(wind='integrated') cannot "
                "overshoot)" if self.scene.model.wind == "explicit" else ""))
        if self.scene.handles:
            causes.append("stiff or fast handles")
        causes.append("large external forces or a very stiff material")
        advice = self._safe_setting(speed if float(params.wind_density) > 0 else 0.0)
        warnings.warn(f"step {new.step}: the simulation is diverging: {what}. Likely causes: "
                      + "; ".join(causes) + ". " + advice
                      + " StepStatus.diverging marks such steps (this warning is given once "
                      "per Simulator).", RuntimeWarning, stacklevel=4)

    def _safe_setting(self, wind_speed: float) -> str:
        """The divergence warning's advice: the stability map's safe dt for this wind, and the
        frame_steps that reaches it (half the dt where the step is already below it)."""
        safe = next((dt for limit, dt in SAFE_DT_BY_WIND if wind_speed <= limit),
                    SAFE_DT_BY_WIND[-1][1] * SAFE_DT_BY_WIND[-1][0] / max(wind_speed, 1e-300))
        target = safe if self.dt > safe else self.dt / 2  # already below it: halve dt
        steps = math.ceil(self.scene.frame_time / target - 1e-9)
        return (f"Safe, in the stability map (docs/accuracy.md): dt <= {safe:g} s for a wind of "
                f"{wind_speed:.3g} m/s (dt <= 0.01 s up to 100 m/s, 0.03 s up to 20 m/s, 0.1 s "
                f"up to 5 m/s; stiffness up to 1e4 times a preset's at dt 0.02 s); frame_steps = "
                f"{steps} (dt = {self.scene.frame_time / steps:.3g} s) here.")

    def _response_velocity(self, state: State, v_new, x_new, z, obs_end, status: StepStatus):
        """The velocity change of the collision response, ``(z - x_new) / dt``. Under
        ``ModelOptions(impact_velocity="bounded")`` a vertex's change is at most the speed that
        undoes its own motion over the step (``dt v_new``; the projection's displacement is no
        motion) plus the obstacles' largest speed: pushing cloth out to the thickness moves it
        but adds no further velocity (no catapults from a thick collision layer);
        ``status.velocity_bounded`` counts the vertices this limited."""
        dz = z - x_new
        if self.scene.model.impact_velocity != "bounded":
            return dz / self.dt
        # the limit is differentiable too: the response of a bounded vertex scales with it
        limit = self.dt * v_new.norm(dim=1, keepdim=True)
        if obs_end is not None and state.obstacle_x is not None:
            limit = limit + (obs_end - state.obstacle_x).norm(dim=1).max()
        size = dz.norm(dim=1, keepdim=True)
        over = size > limit
        status.velocity_bounded = int(over.sum())
        if not status.velocity_bounded:
            return dz / self.dt
        scale = torch.where(over, limit / size.clamp_min(1e-300), torch.ones_like(size))
        return dz * scale / self.dt

    def _obstacle_end(self, state: State, control: Control, t_next: float):
        if self.num_obstacle_vertices == 0:
            return None
        pos = control.obstacle_positions  # checked by _control
        return self.obstacle_positions(t_next) if pos is None else pos

    def _collide(self, state: State, x_new: torch.Tensor, obs_end, params: Parameters):
        from . import collision

        obstacle = None
        if self.handles_obstacles:
            obs_start = state.obstacle_x if state.obstacle_x is not None else obs_end
            obstacle = (obs_start, obs_end, self.obstacle_faces, self._collision_edges)
        z, cs = collision.resolve(
            state.x, x_new, self.model.faces, self._masses(params), obstacle,
            edges=self.model.edges, self_collision=self.handles_self_collision,
            thickness=self.scene.magic.projection_thickness,
            max_iterations=self.max_collision_iterations, backward=self.collision_backward,
            rules=self.scene.model.impacts, hint=state.contacts,
            aliases=self.collision_aliases(state.x),
        )
        return z, StepStatus.from_collision(cs), cs.contacts, cs.frozen

    def profile_step(self, state: State | None = None, repeats: int = 10) -> dict:
        """Seconds spent in the parts of one forward step (assembly, factorization, solve)."""
        state = self.reset() if state is None else self._state64(state)
        with torch.no_grad():
            args = self._step_arguments(state, Control(), self._params(None),
                                        self._obstacle_end(state, Control(),
                                                           state.time + self.dt))
            asm, fac, sol = ops.implicit_step_profile(**args, repeats=repeats)
        return {"assembly": asm, "factorization": fac, "solve": sol}

    def _params(self, params: Parameters | None) -> Parameters:
        if params is None:
            return self.parameters()
        if not isinstance(params, Parameters):
            raise TypeError(f"params must be a Parameters, got {type(params).__name__}")
        return params.check(len(self.scene.cloths))

    def _obstacle_motion(self, state: State, obs_end):
        """Obstacle positions at the start of the step and their velocities, ``(O, 3)`` each
        (``(0, 3)`` without obstacles)."""
        if obs_end is None:
            return self._no_geometry, self._no_geometry
        start = state.obstacle_x if state.obstacle_x is not None else obs_end
        return start, (obs_end - start) / self.dt

    def _step_arguments(self, state: State, control: Control, params: Parameters,
                        obs_end=None) -> dict:
        m = self.model
        force = control.external_force  # the control and state checked by their callers
        if force is None:
            force = self._zero_force
        targets = control.handle_targets
        if targets is None:
            targets = self.handle_targets(state.time + self.dt)
        active = self._active_handles(state.time)
        nodes = self._handle_nodes
        if active is not None:
            nodes, targets = nodes[active], targets[active]
        magic = self.scene.magic
        options = self.scene.model
        geometry = self._geometry(state)
        obstacle_x, obstacle_v = self._obstacle_motion(state, obs_end)
        if self.proximity_enabled:
            obstacles = None
            if self.handles_obstacles:
                obstacles = (obstacle_x, self.obstacle_faces, *self._obstacle_edges)
            tp = time.perf_counter()
            pv, pk, pa = ops.proximity_pairs(
                state.x, geometry if geometry.shape[0] else state.x, m.faces, m.proximity_edges,
                m.proximity_edge_faces, m.face_area, m.vertex_area, m.edge_area,
                float(magic.repulsion_thickness), obstacles=obstacles,
                self_pairs=self.handles_self_collision,
                absolute=options.degenerate_pairs == "absolute",
                continuous=options.proximity_pairs == "continuous",
                aliases=self.collision_aliases(state.x))
            ps = pa * float(magic.collision_stiffness)
            self._last_proximity_seconds = time.perf_counter() - tp
        else:
            pv, pk, ps = self._no_proximity
        return dict(
            x=state.x, v=state.v, geometry_x=geometry,
            faces=m.faces, face_material=m.face_material, dm_inv=m.dm_inv,
            face_area=m.face_area, hinges=m.hinges, hinge_material=m.hinge_material,
            hinge_data=m.hinge_data, **params.as_dict(), external_force=force,
            handle_nodes=nodes, handle_targets=targets,
            obstacle_x=obstacle_x, obstacle_v=obstacle_v,
            proximity_verts=pv, proximity_kind=pk, proximity_stiffness=ps,
            dt=self.dt, topology_key=m.topology_key,
            model_flags=options.flags | self._backward_flag,
            repulsion_thickness=float(magic.repulsion_thickness),
            repulsion_linear_depth=float(magic.repulsion_linear_depth),
            projection_thickness=float(magic.projection_thickness),
            friction_cap=options.friction_cap,
            newton_iterations=self.newton_iterations, newton_tol=self.newton_tol,
        )

    def _geometry(self, state: State) -> torch.Tensor:
        """The geometry positions of the step: ``state.geometry_x`` under lagged geometry (the
        state's own positions when it has none), else an empty ``(0, 3)`` tensor."""
        if not self.scene.model.lagged_geometry:
            return self._no_geometry
        g = state.geometry_x  # checked by _state64
        return state.x if g is None else g

    @torch.compiler.disable
    def rollout(self, num_steps: int | None = None, state: State | None = None, controls=None,
                progress: bool = False, params: Parameters | None = None,
                gradient_horizon: int | None = None) -> torch.Tensor:
        """Simulate ``num_steps`` steps (default: up to ``scene.end_time``).

        ``controls``: ``None``, a ``(num_steps, n, 3)`` external force tensor, or a list of
        per-step controls (see :meth:`step`). ``params``: the :class:`Parameters` of every
        step (default: the scene's, read once). Returns positions ``(num_steps + 1, n, 3)``,
        the initial state first; the last state is kept in ``last_state``.

        ``gradient_horizon`` (default ``None``: the exact gradient through the whole rollout):
        truncated backpropagation through time. The state is cut from the graph every
        ``gradient_horizon`` steps (its positions and velocities detached, after the frame
        that the trajectory returns), so the gradient of a loss reaches the parameters and
        controls through at most that many steps of the state's own dynamics, each window's
        sensitivity added up, and the initial state through the first window only. The
        forward is unchanged. An approximation, for rollouts too sensitive to their early
        states for the exact gradient to be useful (the simulator warns when the gradient
        grows a millionfold backwards, :mod:`diffcloth.gradient_monitor`); its error against
        finite differences is measured in docs/contact.md.

        float32 controls, initial state or parameters are welcome: the rollout runs in
        float64 throughout (no rounding between steps), and the trajectory and
        ``last_state`` come back in the dtype of the ``state`` and ``controls`` given
        (promoted; float64 when neither is given), gradients flowing back to each input in
        its own dtype.
        """
        if num_steps is None:
            if self.scene.end_time is None:
                raise ValueError("num_steps is required when the scene has no end_time")
            num_steps = int(round(self.scene.end_time / self.dt))
        if int(num_steps) != num_steps or num_steps < 0:
            raise ValueError(f"num_steps must be a non-negative integer, got {num_steps}")
        if controls is not None and len(controls) != num_steps:
            raise ValueError(f"controls must have {num_steps} entries, got {len(controls)}")
        if gradient_horizon is not None and (isinstance(gradient_horizon, bool)
                                             or int(gradient_horizon) != gradient_horizon
                                             or gradient_horizon < 1):
            raise ValueError(f"gradient_horizon must be a positive integer or None, got "
                             f"{gradient_horizon!r}")
        dtype = self._caller_dtype(state, controls)
        state = self.reset() if state is None else self._state64(state)
        params = self._params(params)
        frames = [state.x]
        steps = range(num_steps)
        if progress:
            from tqdm import tqdm

            steps = tqdm(steps, desc="simulating", leave=False)
        for k in steps:
            state = self._advance(
                state, self._control(None if controls is None else controls[k]), params)
            frames.append(state.x)
            if gradient_horizon is not None and (k + 1) % gradient_horizon == 0:
                state = dataclasses.replace(
                    state, x=state.x.detach(), v=state.v.detach(),
                    geometry_x=None if state.geometry_x is None else state.geometry_x.detach())
        self.last_state = self._cast(state, dtype)
        return torch.stack(frames).to(dtype)
