"""What changes from step to step: :class:`State` (positions, velocities, time), the per-step
inputs (:class:`Control`), what a step did (:class:`StepStatus`) and the differentiable
:class:`Parameters` of the step."""

from __future__ import annotations

import dataclasses
import functools
import numbers
import weakref
from dataclasses import dataclass, field

import numpy as np
import torch

from . import _deferred, ops
from .collision import NO_QP_WORK, QPWork
from .material import Material
from .scene import Scene
from .scene_checks import check_device
from .tensors import DTYPE, as_float64, caller_dtype
from .validation import (
    PARAMETER_RULES,
    check_parameter_values,
    check_tensor_rule,
    check_time,
    parameter_values_hold,
)

__all__ = ["Control", "Parameters", "State", "StepStatus"]


@dataclass
class StepStatus:
    """What happened during a step (collision handling reports here)."""

    collisions: bool = False  # collision handling ran
    proximity: int = 0  # proximity (repulsion) constraints in the implicit solve
    impacts: int = 0  # impacts found over all detection rounds
    iterations: int = 0  # detection-and-response rounds
    zones: int = 0  # impact zones at the end
    fallback: bool = False  # some zones fell back to rigid motion (a warning was issued)
    fallback_zones: int = 0
    bounded_zones: int = 0  # of those, zones whose response broke the move bound (catapults)
    # vertices whose velocity change from the response was limited
    # (ModelOptions(impact_velocity="bounded"))
    velocity_bounded: int = 0
    converged: bool = True
    detection_seconds: float = 0.0  # collision detection, all rounds
    response_seconds: float = 0.0  # impact zones, QPs, the rigid fallback
    # per detection round: (round, impacts found, zones solved, detection s, response s),
    # round -1 the rigid fallback
    rounds: tuple = ()
    proximity_seconds: float = 0.0  # finding the proximity constraints
    solve_seconds: float = 0.0  # the implicit step (assembly, factorization, solve)
    # iterations of the implicit solve (1: the linearized step) and the relative residual of
    # the implicit Euler equations reached (-1: not computed, Simulator(newton_iterations=1))
    newton_iterations: int = 1
    newton_residual: float = -1.0
    # where the step's time went, per stage (seconds): the assembly of each energy
    # (diffcloth.ops.STEP_ENERGIES; summed over a Newton step's assemblies), "factorization",
    # "solve", "contact" (the implicit contact's own work), "proximity pairs", "collision
    # detection", "collision response"; and the elements
    # each stage worked on (energies: faces, hinges, vertices, handles or pairs; "proximity
    # pairs"; "impacts"). A stage the scene does not need does not run: 0 seconds, 0 elements.
    stage_seconds: dict = dataclasses.field(default_factory=dict)
    stage_counts: dict = dataclasses.field(default_factory=dict)
    # the divergence guard: a vertex moved farther than the cloths' size in this step, or the
    # kinetic energy jumped a thousandfold (a warning names the likely causes, once)
    diverging: bool = False
    # the work of the impact zones' QPs (:class:`diffcloth.collision.QPWork`): summed over the
    # step's detection rounds, and per round
    qp_work: QPWork = NO_QP_WORK
    round_work: tuple = ()
    message: str = ""
    # edge-triangle crossings at the end of the step (Simulator(check_intersections=True));
    # -1: not checked
    intersections: int = -1
    # the step failed (a scene of a batch, diffcloth.BatchSimulator): which status of
    # diffcloth.ops.BATCH_STATUSES and why; the state's x and v are then NaN. "" when it did not.
    error: str = ""

    @classmethod
    def from_collision(cls, cs) -> StepStatus:
        """The status of a step whose collision handling returned ``cs``
        (:class:`diffcloth.collision.CollisionStatus`): its fields of the same names (those
        ``cs`` has not filled in yet read from it when first asked for)."""
        names = _shared_fields(cls, type(cs))
        given = cs.__dict__
        later = [name for name in names if name not in given]
        message = ""
        if cs.fallback:
            message = f"{cs.fallback_zones} zone(s) fell back to rigid motion"
            if cs.bounded_zones:
                message += (f", {cs.bounded_zones} of them because their response would have "
                            "moved the cloth past the move bound")
        # the constructor's values without its call: the defaults, then cs's filled fields;
        # those cs has not filled yet wait for it
        values = {**_plain_defaults(cls), "collisions": True, "message": message}
        values.update((name, given[name]) for name in names if name in given)
        status = cls.__new__(cls)
        status.__dict__.update(values)
        for name, factory in _factory_fields(cls):
            status.__dict__[name] = factory()
        if later:
            _deferred.defer(status, later, lambda s: _deferred.set_missing(
                s, **{name: getattr(cs, name) for name in later}))
        return status

    def record_solve(self, report, proximity: int, proximity_seconds: float,
                     solve_seconds: float) -> None:
        """Fill in the implicit solve's part of the status from ``report`` (the information
        :func:`diffcloth.ops.implicit_step` returns, or a function returning it, called when
        one of the fields it gives is first read): its ``proximity`` constraints, the seconds
        spent finding them and in the solve, the Newton iterations and the per-stage seconds
        and counts (the collision stages from this status' own fields)."""
        self.proximity = proximity
        self.proximity_seconds = proximity_seconds
        self.solve_seconds = solve_seconds
        if callable(report):
            _deferred.defer(self, _SOLVE_DETAILS,
                            lambda s: _deferred.set_missing(s, **s._solve_details(report())))
        else:
            self.__dict__.update(self._solve_details(report))

    def _solve_details(self, report) -> dict:
        """The fields of :data:`_SOLVE_DETAILS` from the solve's ``report``."""
        return dict(
            newton_iterations=report.iterations, newton_residual=report.residual,
            stage_seconds={**report.assembly_seconds, "factorization": report.factor_seconds,
                           "solve": report.solve_seconds, "contact": report.contact_seconds,
                           "proximity pairs": self.proximity_seconds,
                           "collision detection": self.detection_seconds,
                           "collision response": self.response_seconds},
            stage_counts={**report.assembly_elements, "contact": report.contact_pairs,
                          "contact friction": report.contact_friction_pairs,
                          "proximity pairs": self.proximity, "impacts": self.impacts})


# The details of a status that a loop of many steps rarely reads: a batch's are filled in
# when first read (diffcloth._deferred), as are a collision status's
_SOLVE_DETAILS = ("newton_iterations", "newton_residual", "stage_seconds", "stage_counts")
_deferred.deferred_fields(StepStatus, _SOLVE_DETAILS + (
    "detection_seconds", "response_seconds", "rounds", "qp_work", "round_work"))


@functools.cache
def _field_names(cls) -> tuple:
    return tuple(f.name for f in dataclasses.fields(cls))


@functools.cache
def _plain_defaults(cls) -> dict:
    """The fields of dataclass ``cls`` with a default value (not a factory), and those."""
    return {f.name: f.default for f in dataclasses.fields(cls)
            if f.default is not dataclasses.MISSING}


@functools.cache
def _factory_fields(cls) -> tuple:
    """``(name, factory)`` of the fields of dataclass ``cls`` with a default factory."""
    return tuple((f.name, f.default_factory) for f in dataclasses.fields(cls)
                 if f.default_factory is not dataclasses.MISSING)


@functools.cache
def _shared_fields(a, b) -> tuple:
    names = {f.name for f in dataclasses.fields(a)}
    return tuple(f.name for f in dataclasses.fields(b) if f.name in names)


@dataclass
class State:
    """Positions ``x`` and velocities ``v``, both ``(n, 3)`` (m, m/s), at ``time`` (s): float64
    from the simulator, or float32 when the caller's state and controls are (see
    :meth:`Simulator.step`).

    ``obstacle_x`` holds the obstacles' vertex positions ``(m, 3)`` (all obstacles
    concatenated), or ``None`` when the scene has none. ``geometry_x`` ``(n, 3)`` holds the
    positions at which the wind normals and the bending table's angle are read under
    ``ModelOptions.lagged_geometry`` (ArcSim's world-space data), else ``None``. ``status``
    reports what the step that produced this state did (collision handling). ``contacts``
    ``(K, 5)`` int64 holds the impacts that step's collision response held active (kind and
    the four vertex indices), where the next step's impact-zone QPs start; ``None``: none.
    It changes only the work of the next step's response, never its result.
    """

    x: torch.Tensor
    v: torch.Tensor
    time: float = 0.0
    step: int = 0
    obstacle_x: torch.Tensor | None = None
    status: StepStatus = field(default_factory=StepStatus)
    geometry_x: torch.Tensor | None = None
    contacts: torch.Tensor | None = None
    # what the simulator checked (state64): its tensors and their versions, time and step
    _checked: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        self.check()

    def check(self) -> State:
        """``self``, its ``time`` (finite, as a float) and ``step`` (an integer >= 0) checked:
        ``ValueError`` or ``TypeError`` naming the field. Run on construction, and by the
        simulator on the state it is given (a field may have been set since)."""
        # The handles' active windows and the motions are read at ``time``: a NaN or infinite
        # time would switch every handle off. Shapes are checked by the simulator.
        self.time = check_time(self.time, "state.time")
        if isinstance(self.step, bool) or not isinstance(self.step, numbers.Integral):
            raise TypeError(f"state.step must be an integer, got {self.step!r}")
        if self.step < 0:
            raise ValueError(f"state.step must be >= 0, got {self.step}")
        self.step = int(self.step)
        return self


@dataclass
class Control:
    """Per-step inputs, each optional.

    * ``external_force`` ``(n, 3)`` N per vertex;
    * ``handle_targets`` ``(K, 3)`` m for the scene's K handle nodes (all handles concatenated
      in scene order), overriding the targets from the scene's handles and motions;
    * ``obstacle_positions`` ``(m, 3)`` m, where the obstacles' vertices are at the end of the
      step, overriding their motions (may require grad).

    Each is a floating-point tensor: float64, or float32 (converted for the step, its gradient
    returned as float32).
    """

    external_force: torch.Tensor | None = None
    handle_targets: torch.Tensor | None = None
    obstacle_positions: torch.Tensor | None = None

    def __post_init__(self):
        # Shapes are checked by the simulator, which knows the sizes; type and device here.
        for name in _field_names(Control):
            t = getattr(self, name)
            if t is None:
                continue
            if not isinstance(t, torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor or None, got "
                                f"{type(t).__name__}")
            check_device(t, name)


@dataclass(frozen=True)
class Parameters:
    """The differentiable parameters of a step, passed to :meth:`Simulator.step` and
    :meth:`Simulator.rollout` explicitly (``params=``): any of them may require grad, and
    nothing in the scene has to change to differentiate or to try other values.

    Field names are those of the step's inputs (:data:`diffcloth.ops.STEP_TENSORS`). The
    materials' fields hold the effective values, one row per cloth (``thicken`` and the
    multipliers applied); the ``wind_`` fields are those of :class:`~diffcloth.scene.Wind`.
    The fields, with the shapes and units of the step's table:

    Build them with :meth:`from_scene` (or :meth:`Simulator.parameters`) and change fields with
    :meth:`replace`.
    """

    density: torch.Tensor
    stretching: torch.Tensor
    bending: torch.Tensor
    damping: torch.Tensor
    gravity: torch.Tensor
    wind_velocity: torch.Tensor
    wind_density: torch.Tensor
    wind_drag: torch.Tensor
    handle_stiffness: torch.Tensor
    friction: torch.Tensor
    obstacle_friction: torch.Tensor

    @classmethod
    def from_scene(cls, scene: Scene, materials: list[Material] | None = None) -> Parameters:
        """The parameters in ``scene`` (tensors shared, so gradients reach the scene's own
        tensors); ``materials`` (one per cloth) replaces the cloths' materials."""
        mats = [c.material for c in scene.cloths] if materials is None else list(materials)
        if len(mats) != len(scene.cloths):
            raise ValueError(f"materials must have one entry per cloth ({len(scene.cloths)}), "
                             f"got {len(mats)}")
        return cls(
            density=torch.stack([m.effective_density() for m in mats]),
            stretching=torch.stack([m.effective_stretching() for m in mats]),
            bending=torch.stack([m.effective_bending() for m in mats]),
            damping=torch.stack([torch.as_tensor(m.damping, dtype=DTYPE) for m in mats]),
            gravity=scene.gravity,
            **{f"wind_{f.name}": getattr(scene.wind, f.name)
               for f in dataclasses.fields(scene.wind)},
            handle_stiffness=torch.as_tensor(scene.magic.handle_stiffness, dtype=DTYPE),
            friction=torch.as_tensor(scene.friction, dtype=DTYPE).reshape(()),
            obstacle_friction=torch.as_tensor(scene.obstacle_friction, dtype=DTYPE).reshape(()))

    def replace(self, **changes) -> Parameters:
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)

    def check(self, num_materials: int) -> Parameters:
        """The parameters in float64: ``self`` when every field is a float64 tensor, else a
        copy with the float32 (or other floating-point) fields converted, their gradients
        flowing back in their own dtype. Raises ``TypeError`` for a field that is not a
        floating-point tensor, ``ValueError`` naming the first field of the wrong shape or
        device, with NaN or Inf, or breaking its rule in
        :data:`diffcloth.validation.PARAMETER_RULES` (a density <= 0, a stretching table with
        a sign or definiteness error, a negative bending, damping, wind density or drag,
        handle stiffness or friction)."""
        sizes = {"M": num_materials}
        changes = {}
        for f in dataclasses.fields(self):
            spec = ops.STEP_SHAPES[f.name]  # the step's table: "M,6,4", "3", "" ...
            shape = tuple(int(s) if s.isdigit() else sizes[s] for s in spec.split(",") if s)
            t = getattr(self, f.name)
            t64 = as_float64(t, f"params.{f.name}", shape)  # kinds, shapes; values below
            if t64 is not t:
                changes[f.name] = t64
        out = self.replace(**changes) if changes else self
        values = out.as_dict()
        if parameter_values_hold(values):  # all fields at once; the tables' rules remain
            check_tensor_rule(values["stretching"], PARAMETER_RULES["stretching"],
                              "params.stretching")
            return out
        for name, t in values.items():  # the first field with NaN or Inf, named
            as_float64(t, f"params.{name}", finite=True)
        check_parameter_values(values)  # the first broken rule, named
        return out

    def as_dict(self) -> dict:
        """``{field name: tensor}``, the step's inputs of these names."""
        return {name: getattr(self, name) for name in _field_names(Parameters)}


Parameters.__doc__ = Parameters.__doc__.replace("    Build them", "\n".join(
    f"    * ``{f.name}`` {ops.STEP_DOCS[f.name]}" for f in dataclasses.fields(Parameters))
    + "\n\n    Build them", 1)


# --- coercion: the caller's state and controls, in float64 and checked, and back ---------------
def state64(state: State, num_vertices: int, num_obstacle_vertices: int) -> State:
    """``state`` with float64 tensors (a float32 state converted), shapes and values checked
    (``num_vertices`` cloth and ``num_obstacle_vertices`` obstacle vertices); ``state`` itself
    when nothing changes."""
    if not isinstance(state, State):
        raise TypeError(f"state must be a State, got {type(state).__name__}")
    if state._checked is not None and _unchanged(state, (num_vertices, num_obstacle_vertices)):
        return state
    state.check()  # its time and step (a field may have been set since it was built)
    n = num_vertices
    x = as_float64(state.x, "state.x", (n, 3), finite=True)
    v = as_float64(state.v, "state.v", (n, 3), finite=True)
    g = state.geometry_x
    if g is not None:
        g = as_float64(g, "state.geometry_x", (n, 3), finite=True)
    obs = state.obstacle_x
    if obs is not None:
        obs = as_float64(obs, "state.obstacle_x", (num_obstacle_vertices, 3), finite=True)
    if x is state.x and v is state.v and g is state.geometry_x and obs is state.obstacle_x:
        return state
    return dataclasses.replace(state, x=x, v=v, geometry_x=g, obstacle_x=obs)


def _fingerprint(state: State, sizes: tuple) -> tuple:
    tensors = (state.x, state.v, state.geometry_x, state.obstacle_x)
    return (sizes, state.time, state.step, tensors,
            tuple(None if t is None else t._version for t in tensors))


def _unchanged(state: State, sizes: tuple) -> bool:
    kept, time, step, tensors, versions = state._checked
    return (kept == sizes and time == state.time and step == state.step
            and all(a is b for a, b in zip(tensors, (state.x, state.v, state.geometry_x,
                                                     state.obstacle_x)))
            and versions == tuple(None if t is None else t._version for t in tensors))


def trusted(state: State, num_vertices: int, num_obstacle_vertices: int) -> State:
    """``state`` (float64, made by the simulator's step for these sizes) marked as checked:
    :func:`state64` passes it through until one of its tensors, its time or its step changes
    (a tensor changed in place too, by its version counter)."""
    tensors = [t for t in (state.x, state.v, state.geometry_x, state.obstacle_x) if t is not None]
    if all(t.dtype == DTYPE and not t.is_inference() for t in tensors):
        state._checked = _fingerprint(state, (num_vertices, num_obstacle_vertices))
    return state


def cast_state(state: State, dtype: torch.dtype) -> State:
    """``state`` with its tensors in ``dtype`` (the caller's), differentiably."""
    if dtype == DTYPE:
        return state

    def cast(t):
        return None if t is None else t.to(dtype)

    return dataclasses.replace(state, x=cast(state.x), v=cast(state.v),
                               geometry_x=cast(state.geometry_x),
                               obstacle_x=cast(state.obstacle_x))


def as_control(control) -> Control:
    """``control`` as a :class:`Control`: ``None`` (no inputs), an ``(n, 3)`` force tensor or a
    :class:`Control`; ``TypeError`` otherwise."""
    if control is None:
        return Control()
    if isinstance(control, torch.Tensor):
        return Control(external_force=control)
    if isinstance(control, Control):
        return control
    raise TypeError("control must be None, a (n, 3) force tensor or a Control, got "
                    f"{type(control).__name__}")


def control64(control, num_vertices: int, num_handle_nodes: int,
              num_obstacle_vertices: int) -> Control:
    """The step's :class:`Control` (:func:`as_control`) with float64 tensors (float32 ones
    converted), each of its shape and finite: checked before the solve."""
    c = as_control(control)
    force, targets, obstacles = c.external_force, c.handle_targets, c.obstacle_positions
    if force is None and targets is None and obstacles is None:
        return c
    if force is not None:
        force = _finite64(force, "external_force", (num_vertices, 3))
    if targets is not None:
        targets = _finite64(targets, "handle_targets", (num_handle_nodes, 3))
    if obstacles is not None:
        if num_obstacle_vertices == 0:
            raise ValueError("obstacle_positions given, but the scene has no obstacles")
        obstacles = _finite64(obstacles, "obstacle_positions", (num_obstacle_vertices, 3))
    if (force is c.external_force and targets is c.handle_targets
            and obstacles is c.obstacle_positions):
        return c
    return Control(external_force=force, handle_targets=targets, obstacle_positions=obstacles)


def _finite64(t, name: str, shape: tuple) -> torch.Tensor:
    """:func:`as_float64` with ``finite``; a float64 CPU tensor of ``shape`` is checked in
    NumPy (one call, far cheaper than a tensor operation on a small tensor), same message."""
    if (type(t) is torch.Tensor and t.dtype == DTYPE and t.device.type == "cpu"
            and t.shape == shape and not t.is_conj() and not t.is_neg()):
        if not np.isfinite(t.detach().numpy()).all():
            raise ValueError(f"{name} contains NaN or Inf")
        return t
    return as_float64(t, name, shape, finite=True)


def inputs_dtype(state: State | None, controls) -> torch.dtype:
    """The dtype of the caller's state and controls (a tensor, a Control or a list of them),
    promoted; float64 when there are none."""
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


def _scene_sources(scene: Scene) -> list | None:
    """The values :meth:`Parameters.from_scene` reads, each with its tensor version counter:
    ``[(value, version)]``; ``None`` when one of them requires grad (its parameters carry a
    graph, built anew for each step) or has no version counter (an inference tensor)."""
    values = [scene.gravity, scene.magic.handle_stiffness, scene.friction,
              scene.obstacle_friction]
    for obj in [c.material for c in scene.cloths] + [scene.wind]:
        values += [getattr(obj, name) for name in _field_names(type(obj))]
    out = []
    for value in values:
        if isinstance(value, torch.Tensor):
            if value.requires_grad or value.is_inference():
                return None
            out.append((value, value._version))
        else:
            out.append((value, None))
    return out


def _same_sources(a: list, b: list) -> bool:
    return len(a) == len(b) and all(
        (x is y or (not isinstance(x, torch.Tensor) and type(x) is type(y) and x == y))
        and vx == vy for (x, vx), (y, vy) in zip(a, b))


# The checked parameters of the live scenes: id(scene) -> (weak reference to the scene,
# sources, parameters). Holding the sources keeps them alive while they are compared by
# identity. An entry goes when its scene does (the reference's callback), so any number of
# scenes stepped in turn (a batch, a vector of environments) keep theirs.
_SCENE_PARAMETERS: dict = {}


def _forget_scene(key: int, ref: weakref.ref) -> None:
    """Drop the entry of a scene that no longer exists (unless the key holds another's)."""
    kept = _SCENE_PARAMETERS.get(key)
    if kept is not None and kept[0] is ref:
        del _SCENE_PARAMETERS[key]


def parameters64(params: Parameters | None, scene: Scene) -> Parameters:
    """The step's :class:`Parameters`: the scene's for None, else ``params`` checked and in
    float64 (:meth:`Parameters.check`).

    The scene's are built and checked again only when a value they are read from changed
    since the last call (another tensor, or the same one changed in place: its version
    counter), and at every call while one of them requires grad."""
    if params is None:
        sources = _scene_sources(scene)
        kept = _SCENE_PARAMETERS.get(id(scene))
        if sources is not None and kept is not None and kept[0]() is scene and _same_sources(
                kept[1], sources):
            return kept[2]
        checked = Parameters.from_scene(scene).check(len(scene.cloths))
        if sources is not None:
            key = id(scene)
            ref = weakref.ref(scene, lambda r, key=key: _forget_scene(key, r))
            _SCENE_PARAMETERS[key] = (ref, sources, checked)
        return checked
    if not isinstance(params, Parameters):
        raise TypeError(f"params must be a Parameters, got {type(params).__name__}")
    return params.check(len(scene.cloths))


def rollout_steps(scene: Scene, num_steps, controls, gradient_horizon) -> int:
    """The number of steps of :meth:`Simulator.rollout` (default: up to ``scene.end_time``),
    with its ``controls`` and ``gradient_horizon`` checked."""
    if num_steps is None:
        if scene.end_time is None:
            raise ValueError("num_steps is required when the scene has no end_time")
        num_steps = int(round(scene.end_time / scene.dt))
    if int(num_steps) != num_steps or num_steps < 0:
        raise ValueError(f"num_steps must be a non-negative integer, got {num_steps}")
    if controls is not None and len(controls) != num_steps:
        raise ValueError(f"controls must have {num_steps} entries, got {len(controls)}")
    if gradient_horizon is not None and (isinstance(gradient_horizon, bool)
                                         or int(gradient_horizon) != gradient_horizon
                                         or gradient_horizon < 1):
        raise ValueError(f"gradient_horizon must be a positive integer or None, got "
                         f"{gradient_horizon!r}")
    return num_steps


def detached(state: State, obstacles: bool = False) -> State:
    """``state`` cut from the autograd graph: its positions, velocities and geometry
    detached (``obstacles``: the obstacles' positions too, so that it holds no graph)."""
    def cut(t):
        return None if t is None else t.detach()

    return dataclasses.replace(
        state, x=state.x.detach(), v=state.v.detach(), geometry_x=cut(state.geometry_x),
        obstacle_x=cut(state.obstacle_x) if obstacles else state.obstacle_x)
