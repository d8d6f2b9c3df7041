"""The simulator: the differentiable step and rollouts of a :class:`~diffcloth.Scene`.

Design after the Model / State / Control split: :class:`ClothModel` holds what does not change
during a simulation (rest shape, topology, material indices), :class:`State` the positions and
velocities, :class:`Control` the per-step inputs and :class:`Parameters` the differentiable
parameters. :meth:`Simulator.step` returns a new :class:`State` and never modifies its inputs,
so every step can sit on the autograd tape.

The :class:`Simulator` orchestrates the step; its parts have one job each: the obstacles' and
handles' motion (:mod:`diffcloth.kinematics`), the implicit step's arguments
(:mod:`diffcloth.step_inputs`), the collision handling (:mod:`diffcloth.step_collision`), the
warnings and the divergence guard (:mod:`diffcloth.diagnostics`), and the coercion of the
caller's states and controls to float64 and back (:mod:`diffcloth.state`).
"""

from __future__ import annotations

import dataclasses
import time

import torch

from . import gradient_monitor, ops
from . import state as states
from .checkpointing import check_checkpoint_every, run_rollout
from .cloth_model import ClothModel
from .diagnostics import DivergenceGuard, warn_intersected, warn_thick_collisions
from .kinematics import Handles, Obstacles
from .scene import Scene
from .state import Control, Parameters, State, StepStatus
from .step_collision import StepCollision, check_collision_options
from .step_inputs import StepInputs, check_solver_options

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
        keep_factors: keep each step's Cholesky factor for the backward (fast backward, memory per
            step, see :func:`diffcloth.ops.factor_memory`); ``False`` refactors instead.
        collision_backward: ``"qr"`` (the QR method, default) or ``"kkt"`` (dense KKT, slow, for
            comparison).
        max_collision_iterations: detection-and-response rounds before the rigid fallback (default:
            30; 100, ArcSim's limit, under ``ModelOptions(impacts="arcsim")``, whose rounds each
            resolve one impact per vertex).
        check_intersections: after every step, count the edges that cross a triangle
            (:func:`diffcloth.collision.intersections`, cloth-cloth and cloth-obstacle) into
            ``StepStatus.intersections`` (a few ms at 64x64; default off, -1 there).
        newton_iterations: at most this many iterations of each step's implicit solve. 1 (the
            default) is the linearized implicit Euler step (ArcSim's: one sparse solve). More
            iterations go on from it to solve the implicit Euler equations with all forces at the
            end of the step (the wind, the explicit forces and the friction's coefficient stay at
            the start), Newton-like (the linearized step's matrix, factored once more at the first
            end positions, as preconditioner; Anderson acceleration), until the residual is below
            ``newton_tol``; the backward is then the exact gradient of the converged solution
            (implicit function theorem, solved the same way). ``StepStatus.newton_iterations`` and
            ``newton_residual`` report each step; a step that does not converge keeps its iterate
            of the smallest residual, never worse than the linearized step (its gradient is then
            that of the nearby exact solution, not exact). The model's stiffness tables make the
            equations only piecewise smooth: expect tens of iterations at dt 0.02 s
            (docs/accuracy.md).
        newton_tol: the relative residual at which the iterations stop, ``|R| / max(|M (v' - v)|,
            dt |M g|)`` with ``R`` the implicit Euler equations' residual (default 1e-8).
        step_backward: ``"exact"`` (the default: the exact gradient of the step) or
            ``"no_jacobian_derivative"``, an approximation for comparison: the backward of the
            linearized step without the derivative of the force Jacobian ``J`` (the terms ``d(J
            w)/d(input)`` of ``dt (dt + d) J w``: their derivative in the positions, the stiffness
            tables and the damping), what an implementation that differentiates only the forces
            would compute. Its error is measured in docs/accuracy.md. The forward is unchanged.

    :meth:`reset` warns (``RuntimeWarning``) when collision handling is on and the scene starts
    with edges crossing triangles: continuous collision detection keeps what it is given and
    cannot undo such a start.
    """

    def __init__(self, scene: Scene, keep_factors: bool = True, collision_backward: str = "qr",
                 max_collision_iterations: int | None = None, check_intersections: bool = False,
                 newton_iterations: int = 1, newton_tol: float = 1e-8,
                 step_backward: str = "exact"):
        self.scene = scene
        self.newton_iterations, self.newton_tol, self.step_backward = check_solver_options(
            newton_iterations, newton_tol, step_backward)
        self.check_intersections, self.keep_factors = bool(check_intersections), keep_factors
        # The model's rest shapes carry each cloth's transform scale (Cloth.rest_mesh).
        self.model = ClothModel(scene.replace(cloths=[
            dataclasses.replace(c, mesh=c.rest_mesh()) for c in scene.cloths]))
        self.collision_backward, self.max_collision_iterations = check_collision_options(
            scene, collision_backward, max_collision_iterations)
        # the parts: the obstacles, the collision handling (which opens the model's unwelded
        # seams), the handles, the builder of the implicit step's arguments
        self.obstacles = obs = Obstacles(scene)
        self.obstacle_faces, self.num_obstacle_vertices = obs.faces, obs.num_vertices
        self.collision = StepCollision(scene, self.model, obs)
        (self.handles_obstacles, self.handles_self_collision, self.collisions_enabled,
         self.proximity_enabled) = self.collision.switches()
        self.handles = Handles(scene, self.model)
        self.step_inputs = StepInputs(scene, self.model, self.handles, obs, self.collision,
                                      newton_iterations=self.newton_iterations,
                                      newton_tol=self.newton_tol, step_backward=self.step_backward)
        if self.handles_self_collision:
            warn_thick_collisions(scene, self.model, stacklevel=2)
        self._divergence = DivergenceGuard(scene, self.model.x0, self.vertex_masses())
        # the gradient's growth backwards through this simulator's steps (a warning past 1e6)
        self.gradient_monitor = gradient_monitor.GradientMonitor()

    @property
    def dt(self) -> float:
        return self.scene.dt

    @property
    def num_vertices(self) -> int:
        return self.model.num_vertices

    @property
    def handle_nodes(self) -> torch.Tensor:
        """``(K,)`` global vertex indices of the handle nodes: ``Control.handle_targets``' rows."""
        return self.handles.nodes

    @property
    def num_handle_nodes(self) -> int:
        return int(self.handles.nodes.shape[0])

    def obstacle_positions(self, time: float) -> torch.Tensor | None:
        """``(m, 3)`` obstacle vertex positions at ``time`` from the scene's motions."""
        return self.obstacles.positions(time)

    def handle_targets(self, time: float) -> torch.Tensor:
        """``(K, 3)`` targets of all handle nodes at ``time`` from the scene's motions (a shared
        tensor when no handle moves: do not modify it in place)."""
        return self.handles.targets(time)

    def vertex_masses(self, params: Parameters | None = None) -> torch.Tensor:
        """``(n,)`` lumped vertex masses (kg) of ``params``' densities (default: the scene's)."""
        return self.masses(params).detach().clone()

    def masses(self, params: Parameters | None = None) -> torch.Tensor:
        """``(n,)`` lumped vertex masses (kg) of ``params``' densities (default: the scene's),
        differentiable in ``params.density`` where it requires grad; otherwise the masses of
        the last densities seen, shared (:meth:`ClothModel.vertex_masses`)."""
        return self.model.vertex_masses((params or self.parameters()).density)

    def parameters(self, materials=None) -> Parameters:
        """The scene's :class:`Parameters` (sharing its tensors); ``materials`` (one per cloth)
        replaces the cloths' materials."""
        return Parameters.from_scene(self.scene, materials)

    # --- analysis ------------------------------------------------------------------------------
    def energy(self, state: State, params: Parameters | None = None) -> dict[str, float]:
        """The energies of ``state`` in J (:func:`diffcloth.energy.energies`): ``kinetic``,
        ``stretching``, ``bending``, ``gravity`` (``-sum m g . x``) and ``elastic`` (stretching
        plus bending), for ``params`` (default: the scene's)."""
        from .energy import energy_values

        return energy_values(self, self._state64(state), states.parameters64(params, self.scene))

    def reset(self) -> State:
        """The initial state: transformed cloth positions, initial velocities, time 0."""
        x0 = self.model.x0.clone()
        state = State(x=x0, v=self.model.v0.clone(), time=0.0, step=0,
                      obstacle_x=self.obstacle_positions(0.0),
                      geometry_x=x0 if self.scene.model.lagged_geometry else None)
        if self.collisions_enabled:
            warn_intersected(self.intersections(state), stacklevel=2)
        return state

    def intersections(self, state: State):
        """The edges crossing a triangle in ``state`` (:func:`diffcloth.collision.intersections`):
        cloth-cloth when self-collision is handled, cloth-obstacle when obstacles are."""
        return self.collision.intersections(state)

    def collision_aliases(self, x: torch.Tensor) -> torch.Tensor | None:
        """The collision aliases at positions ``x`` (n, 3), passed to the proximity pairs, the
        collision response and the crossing check: ``ClothModel.aliases`` (each vertex's
        representative in its seam) for the seam vertices that still touch their representative
        (within ``ClothModel.alias_tolerance``); None when none does (:mod:`diffcloth.seams`;
        docs/contact.md, "Seams")."""
        return self.collision.aliases(x)

    def profile_step(self, state: State | None = None, repeats: int = 10) -> dict:
        """Seconds spent in the parts of one forward step (assembly, factorization, solve)."""
        state = self.reset() if state is None else self._state64(state)
        return self.step_inputs.profile(state, self.parameters(), repeats)

    # --- stepping (the caller's inputs checked and in float64: diffcloth.state) ---------------
    def _state64(self, state: State) -> State:
        return states.state64(state, self.num_vertices, self.num_obstacle_vertices)

    def _control(self, control) -> Control:
        return states.control64(control, self.num_vertices, self.num_handle_nodes,
                                self.num_obstacle_vertices)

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
        dtype = states.inputs_dtype(state, control)
        new = self._advance(state, self._control(control), states.parameters64(params, self.scene))
        return states.cast_state(new, dtype)

    def _advance(self, state: State, control: Control, params: Parameters) -> State:
        """:meth:`step` with the control and parameters already checked and in float64 (the
        trusted inner loop of :meth:`step` and :meth:`rollout`)."""
        state = self._state64(state)
        t_next = state.time + self.dt
        obs_end = self.obstacles.end(control, t_next)
        args, proximity_seconds = self.step_inputs.build(state, control, params, obs_end)
        t1 = time.perf_counter()
        with gradient_monitor.stepping(self.gradient_monitor, state.step):
            x_new, v_new, report = ops._implicit_step_deferred(**args,
                                                              keep_factor=self.keep_factors)
        t2 = time.perf_counter()
        status, contacts = StepStatus(), None
        lagged = self.scene.model.lagged_geometry
        # ArcSim refreshes its world-space data at the end of the implicit update, at the
        # (projected) start positions, and again after a collision response that moved the cloth.
        geometry = x_new - self.dt * v_new if lagged else None
        if self.collisions_enabled:
            x_new, v_new, status, contacts, moved = self.collision.respond(
                state, x_new, v_new, obs_end, self.masses(params),
                max_iterations=self.max_collision_iterations, backward=self.collision_backward)
            if moved and lagged:
                geometry = x_new
        status.record_solve(report, int(args["proximity_kind"].shape[0]), proximity_seconds,
                            t2 - t1)
        new = State(x=x_new, v=v_new, time=t_next, step=state.step + 1, obstacle_x=obs_end,
                    status=status, geometry_x=geometry, contacts=contacts)
        self._divergence.check(state, new, params, stacklevel=3)
        if self.check_intersections:
            status.intersections = len(self.intersections(new))
        return states.trusted(new, self.num_vertices, self.num_obstacle_vertices)

    @torch.compiler.disable
    def rollout(self, num_steps: int | None = None, state: State | None = None, controls=None,
                progress: bool = False, params: Parameters | None = None,
                gradient_horizon: int | None = None, checkpoint_every: int | None = None,
                return_state: bool = False):
        """Simulate ``num_steps`` steps (default: up to ``scene.end_time``).

        ``controls``: ``None``, a ``(num_steps, n, 3)`` external force tensor, or a list of
        per-step controls (see :meth:`step`). ``params``: the :class:`Parameters` of every
        step (default: the scene's, read once). Returns positions ``(num_steps + 1, n, 3)``,
        the initial state first (``return_state``: ``(positions, final State)``, the state on
        the graph); ``last_state`` keeps the final state detached (it holds no graph).

        ``gradient_horizon`` (default ``None``: the exact gradient through the whole rollout):
        truncated backpropagation through time. The state is cut from the graph every
        ``gradient_horizon`` steps (its positions and velocities detached, after the frame
        that the trajectory returns), so the gradient of a loss reaches the parameters and
        controls through at most that many steps of the state's own dynamics, each window's
        sensitivity added up, and the initial state through the first window only. The
        forward is unchanged. An approximation, for rollouts too sensitive to their early
        states for the exact gradient to be useful (the simulator warns when the gradient
        grows a millionfold backwards, :mod:`diffcloth.gradient_monitor`); its error against
        finite differences is measured in docs/contact.md. ``checkpoint_every=k``: only every
        k-th state kept, the steps between recomputed in the backward (same values and
        gradients, memory of k steps, about one more forward; :mod:`diffcloth.checkpointing`).

        float32 controls, initial state or parameters are welcome: the rollout runs in
        float64 throughout (no rounding between steps), and the trajectory and
        ``last_state`` come back in the dtype of the ``state`` and ``controls`` given
        (promoted; float64 when neither is given), gradients flowing back to each input in
        its own dtype.
        """
        num_steps = states.rollout_steps(self.scene, num_steps, controls, gradient_horizon)
        check_checkpoint_every(checkpoint_every)
        dtype = states.inputs_dtype(state, controls)
        state = self.reset() if state is None else self._state64(state)
        params = states.parameters64(params, self.scene)
        frames, state = run_rollout(self, state, controls, params, num_steps, progress=progress,
                                    gradient_horizon=gradient_horizon,
                                    checkpoint_every=checkpoint_every)
        state, frames = states.cast_state(state, dtype), frames.to(dtype)
        self.last_state = states.detached(state, obstacles=True)
        return (frames, state) if return_state else frames

