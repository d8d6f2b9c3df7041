"""Batched simulation: ``B`` scenes that share their cloth mesh, handle nodes and obstacle
meshes, stepped together (:class:`BatchSimulator`).

The scenes may differ in everything else the step reads: materials and the other
:class:`~diffcloth.Parameters`, states, controls, obstacle and handle motions, wind. Each step
gathers the scenes' inputs as a :class:`~diffcloth.Simulator` does, finds all the scenes'
proximity pairs in one call of :func:`diffcloth.ops.proximity_pairs_batch` and solves all the
implicit steps in one call of :func:`diffcloth.ops.implicit_step_batch` and all their collision
responses in one call of the ``collide_batch`` op (in all three the scenes run in parallel on
torch's threads; the steps share the mesh's symbolic analysis). Every
scene's result, forward and gradient, is that of its own :class:`~diffcloth.Simulator` run on
one thread, bit for bit.

Representation: a batch of states is a list of ``B`` :class:`~diffcloth.State` (each with its
own :class:`~diffcloth.StepStatus`, contacts and time); ``torch.stack([s.x for s in states])``
is the ``(B, n, 3)`` tensor. Controls are ``None``, a ``(B, n, 3)`` external force tensor or a
list of ``B`` controls (each what :meth:`Simulator.step` accepts); parameters ``None`` (each
scene's own) or a list of ``B`` :class:`~diffcloth.Parameters`. :meth:`BatchSimulator.rollout`
returns ``(B, num_steps + 1, n, 3)``, batch first.

A scene whose implicit step fails (its matrix not positive definite, a non-finite result) does
not stop the others: its new state has NaN positions and velocities and
``status.error`` names the failure; the later steps leave it as it is (its time advances). A
scene whose collision response falls back to rigid zones reports it in its status
(``status.fallback``), as a single simulator does.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import torch

from . import ops
from . import state as _states
from .diagnostics import DivergenceGuard
from .scene import Scene
from .simulator import Simulator
from .state import Control, Parameters, State, StepStatus
from .step_collision import respond_batch

__all__ = ["BatchSimulator"]

# the model's tensors that make the cloth mesh (all must be equal across a batch)
_MESH = ("faces", "face_material", "dm_inv", "face_area", "hinges", "hinge_material",
         "hinge_data", "x0")


# the scalars of the step that the scenes of a batch must share (each model has its own key)
_CHECKED_SCALARS = tuple(n for n in ops.STEP_SCALARS if n != "topology_key")


def _rows_of(parts: list[torch.Tensor]) -> torch.Tensor | None:
    """The ``(B, ...)`` tensor whose rows ``parts`` are, in order, or ``None``."""
    base = parts[0]._base
    if (base is None or base.shape[0] != len(parts) or not base.is_contiguous()
            or base.shape[1:] != parts[0].shape):
        return None
    step = base.stride(0)
    for i, p in enumerate(parts):
        if p._base is not base or p.storage_offset() != base.storage_offset() + i * step:
            return None
    return base


def _stacked(parts: list[torch.Tensor], name: str, cache: dict | None) -> torch.Tensor:
    """``torch.stack(parts)``, or the same values without the copy (see ``_stack``)."""
    if cache is None:
        return torch.stack(parts)
    if name in ("x", "v") and not parts[0].requires_grad:
        rows = _rows_of(parts)  # no graph: the gradients' sums keep the order of a stack
        if rows is not None:
            return rows
    kept = cache.get(name)
    if (kept is not None and len(kept[0]) == len(parts)
            and all(p is q and p._version == w and not p.requires_grad
                    for p, q, w in zip(parts, kept[0], kept[1]))):
        return kept[2]
    out = torch.stack(parts)
    if out.requires_grad:  # a graph of this step: not reused
        cache.pop(name, None)
    else:
        cache[name] = (parts, [p._version for p in parts], out)
    return out


def _differs(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) != len(b) or any(_differs(p, q) for p, q in zip(a, b, strict=True))
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)
                    and a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b))
    return a != b


def _check_shared(sims: list[Simulator]) -> None:
    """``ValueError`` naming the first part that a scene does not share with scene 0."""
    first = sims[0]
    for i, sim in enumerate(sims[1:], start=1):
        checks = [(f"cloth mesh ({name})", getattr(first.model, name), getattr(sim.model, name))
                  for name in _MESH]
        checks += [
            ("handle nodes", first.handles.nodes, sim.handles.nodes),
            ("handle active times", [(h.start_time, h.end_time) for h in first.scene.handles],
             [(h.start_time, h.end_time) for h in sim.scene.handles]),
            ("obstacle meshes", [(o.mesh.vertices, o.mesh.faces) for o in first.scene.obstacles],
             [(o.mesh.vertices, o.mesh.faces) for o in sim.scene.obstacles]),
            ("obstacle vertex count", first.num_obstacle_vertices, sim.num_obstacle_vertices),
            ("time step (frame_time / frame_steps)", first.dt, sim.dt),
            ("model options (Scene.model)", first.scene.model, sim.scene.model),
            ("contact settings (Scene.magic)", first.scene.magic, sim.scene.magic),
            ("collision handling (obstacles, self-collision, disable)",
             (first.collisions_enabled, first.handles_obstacles, first.handles_self_collision,
              first.proximity_enabled),
             (sim.collisions_enabled, sim.handles_obstacles, sim.handles_self_collision,
              sim.proximity_enabled)),
        ]
        for what, a, b in checks:
            if _differs(a, b):
                raise ValueError(f"BatchSimulator: scene {i} differs from scene 0 in its {what}; "
                                 "the scenes of a batch must share it")


def _failed(state: State) -> bool:
    return bool(state.status.error)


class BatchSimulator:
    """``B`` scenes that share one cloth mesh stepped together (see :mod:`diffcloth.batch`).

    Args:
        scenes: the ``B >= 1`` scenes. They must share the cloth mesh(es) (topology, rest
            shape, material indices), the handle nodes and their active times, the obstacle
            meshes, the time step, the model options and contact settings and what collision
            handling runs; ``ValueError`` names what differs.
        The other arguments are :class:`~diffcloth.Simulator`'s, for every scene.

    ``simulators`` holds one :class:`~diffcloth.Simulator` per scene (its parts gather the
    scene's inputs and run its collision response; :meth:`reset`, :meth:`parameters` and the
    like are theirs).
    """

    def __init__(self, scenes: list[Scene], keep_factors: bool = True,
                 collision_backward: str = "qr", max_collision_iterations: int | None = None,
                 check_intersections: bool = False, newton_iterations: int = 1,
                 newton_tol: float = 1e-8, step_backward: str = "exact"):
        scenes = list(scenes)
        if not scenes:
            raise ValueError("BatchSimulator needs at least one scene")
        for i, s in enumerate(scenes):
            if not isinstance(s, Scene):
                raise TypeError(f"scenes[{i}] must be a Scene, got {type(s).__name__}")
        self.keep_factors = keep_factors
        self.simulators = [
            Simulator(s, keep_factors=keep_factors, collision_backward=collision_backward,
                      max_collision_iterations=max_collision_iterations,
                      check_intersections=check_intersections,
                      newton_iterations=newton_iterations, newton_tol=newton_tol,
                      step_backward=step_backward) for s in scenes]
        _check_shared(self.simulators)
        self._stack_cache: dict = {}  # the last step's stacked inputs (_stack)
        self._guard_arrays = None  # the divergence guards' masses (B, n) and limits

    @property
    def batch_size(self) -> int:
        """``B``, the number of scenes."""
        return len(self.simulators)

    @property
    def dt(self) -> float:
        """The scenes' time step (s)."""
        return self.simulators[0].dt

    @property
    def num_vertices(self) -> int:
        """``n``, the cloth vertices of each scene."""
        return self.simulators[0].num_vertices

    def reset(self) -> list[State]:
        """Each scene's initial state (:meth:`Simulator.reset`)."""
        return [sim.reset() for sim in self.simulators]

    def parameters(self) -> list[Parameters]:
        """Each scene's :class:`~diffcloth.Parameters` (sharing the scenes' tensors)."""
        return [sim.parameters() for sim in self.simulators]

    # --- the caller's batch, checked ------------------------------------------------------------
    def _per_scene(self, items, what: str) -> list:
        if items is None:
            return [None] * self.batch_size
        if isinstance(items, torch.Tensor):
            if items.dim() == 0 or items.shape[0] != self.batch_size:
                raise ValueError(f"{what} must have the batch size {self.batch_size} first, got "
                                 f"shape {tuple(items.shape)}")
            return list(items.unbind(0))
        if not isinstance(items, (list, tuple)):
            raise TypeError(f"{what} must be None, a tensor or a list of {self.batch_size}, got "
                            f"{type(items).__name__}")
        if len(items) != self.batch_size:
            raise ValueError(f"{what} must hold one entry per scene ({self.batch_size}), got "
                             f"{len(items)}")
        return list(items)

    @torch.compiler.disable
    def step(self, states: list[State], controls=None,
             params: list[Parameters] | None = None, active=None) -> list[State]:
        """Advance every scene one step; returns the ``B`` new states (inputs unchanged).

        ``states``: ``B`` states. ``controls``: ``None``, a ``(B, n, 3)`` external force
        tensor, or ``B`` controls (each ``None``, an ``(n, 3)`` force or a
        :class:`~diffcloth.Control`). ``params``: ``None`` (each scene's) or ``B``
        :class:`~diffcloth.Parameters`. Dtypes as :meth:`Simulator.step`: float32 in, float32
        out. Wrong batch sizes, shapes or types raise naming the input and the scene.
        ``active``: ``B`` booleans (default all true); a scene that is not active is not
        stepped, its state returned as given (its control and parameters not read).
        """
        states = self._per_scene(states, "states")
        ctl, prm, dtypes, active = self._checked(controls, params, active, states)
        new = self._advance(states, ctl, prm, active=active)
        return [s if d is None else _states.cast_state(s, d)
                for s, d in zip(new, dtypes, strict=True)]

    def _checked(self, controls, params, active=None, states=None) -> tuple:
        """The controls, parameters and ``active`` of :meth:`step` checked, in float64:
        ``(controls, params, dtypes, active)``, lists of ``B`` :class:`~diffcloth.Control`,
        :class:`~diffcloth.Parameters`, the dtype each scene's new state is returned in (of
        its state and control; ``None`` without ``states``) and booleans; ``None`` for the
        scenes that are not active. Wrong inputs raise naming the scene."""
        controls = self._per_scene(controls, "controls")
        params = self._per_scene(params, "params")
        active = self._active(active)
        ctl, prm, dtypes = ([None] * self.batch_size for _ in range(3))
        for b, sim in enumerate(self.simulators):
            if not active[b]:
                continue
            try:
                if states is not None:
                    dtypes[b] = _states.inputs_dtype(states[b], controls[b])
                ctl[b] = sim._control(controls[b])
                prm[b] = _states.parameters64(params[b], sim.scene)
            except (TypeError, ValueError) as e:
                raise type(e)(f"scene {b}: {e}") from e
        return ctl, prm, dtypes, active

    def _checked_inputs(self, controls=None, params: list[Parameters] | None = None):
        """The controls and parameters of :meth:`step` checked once, for many steps of
        :meth:`_advance` that use them (the vector environment's inner loop; :meth:`step`
        checks its inputs at every call):
        ``(controls, no_controls, params)``, each a list of ``B`` float64
        :class:`~diffcloth.Control` or :class:`~diffcloth.Parameters` (``no_controls``:
        each scene's empty control). Wrong inputs raise as in :meth:`step`."""
        ctl, prm, _, _ = self._checked(controls, params)
        return ctl, [Control() for _ in self.simulators], prm

    def _active(self, active) -> list[bool]:
        if active is None:
            return [True] * self.batch_size
        if isinstance(active, torch.Tensor):
            active = active.tolist()
        try:
            flags = [bool(a) for a in active]
        except TypeError as e:
            raise TypeError(f"active must be {self.batch_size} booleans, got "
                            f"{type(active).__name__}") from e
        if len(flags) != self.batch_size:
            raise ValueError(f"active must hold one boolean per scene ({self.batch_size}), got "
                             f"{len(flags)}")
        return flags

    def _advance(self, states: list[State], controls: list[Control],
                 params: list[Parameters], trusted: bool = False,
                 active: list[bool] | None = None) -> list[State]:
        """:meth:`step` with the controls and parameters checked and in float64;
        ``trusted``: the states are this batch's own (a rollout's), not checked again;
        ``active``: the scenes stepped (default all), the others' states returned as given."""
        sims, out = self.simulators, [None] * self.batch_size
        live, inputs = [], []
        for b, (sim, state) in enumerate(zip(sims, states, strict=True)):
            if active is not None and not active[b]:
                out[b] = state
                continue
            if not isinstance(state, State):
                raise TypeError(f"scene {b}: state must be a State, got {type(state).__name__}")
            if _failed(state):  # a failed scene stays as it is
                out[b] = dataclasses.replace(state, time=state.time + sim.dt,
                                             step=state.step + 1)
                continue
            if not trusted:
                try:
                    state = sim._state64(state)
                except (TypeError, ValueError) as e:
                    raise type(e)(f"scene {b}: {e}") from e
            obs_end = sim.obstacles.end(controls[b], state.time + sim.dt)
            args, _ = sim.step_inputs.build(state, controls[b], params[b], obs_end,
                                            find_proximity=False)
            live.append(b)
            inputs.append((state, obs_end, args))
        if not live:
            return out
        scene_args = [a for _, _, a in inputs]
        stacked = self._stack(scene_args, self._stack_cache)
        pairs, pair_seconds = [0] * len(live), [0.0] * len(live)
        if sims[live[0]].step_inputs.proximity:  # all scenes' pairs in one call
            pv, pk, ps, count, seconds = sims[live[0]].step_inputs.batch_proximity(
                stacked["x"], scene_args)
            stacked.update(proximity_verts=pv, proximity_kind=pk, proximity_stiffness=ps,
                           proximity_count=count)
            pairs, pair_seconds = count.tolist(), seconds.tolist()
        t1 = time.perf_counter()
        x_new, v_new, codes, info = ops.implicit_step_batch(
            **stacked, keep_factor=self.keep_factors, return_info=True)
        solve_seconds = time.perf_counter() - t1
        codes = codes.tolist()
        tasks = [i for i, b in enumerate(live) if codes[i] == 0 and sims[b].collisions_enabled]
        responses = self._respond(tasks, live, inputs, x_new, v_new, params,
                                  stacked["x"]) if tasks else {}
        for i, b in enumerate(live):
            state, obs_end, args = inputs[i]
            out[b] = self._finish(b, i, state, obs_end, args, pairs[i], pair_seconds[i],
                                  solve_seconds, codes[i], info, x_new[i], v_new[i],
                                  responses.get(i))
        rows = [i for i, b in enumerate(live) if not out[b].status.error]
        self._check_divergence([(live[i], inputs[i][0]) for i in rows], out, params,
                               starts=(stacked["x"], stacked["v"]), rows=rows)
        return out

    def _respond(self, tasks: list[int], live: list[int], inputs: list, x_new, v_new, params,
                 x_start) -> dict:
        """The collision responses of the rows ``tasks`` of the batched solve (scenes
        ``live[i]``), all in one call (:func:`diffcloth.step_collision.respond_batch`):
        ``{row: respond's tuple, or the RuntimeError of a scene whose response failed}``.
        ``x_start``: the solve's stacked start positions, rows as ``live``."""
        sims = [self.simulators[live[i]] for i in tasks]
        if len(tasks) < len(live):
            rows = torch.tensor(tasks)
            x_new, v_new, x_start = (t.index_select(0, rows) for t in (x_new, v_new, x_start))
        states = [inputs[i][0] for i in tasks]
        ends = [inputs[i][1] for i in tasks]
        masses = [sim.masses(params[live[i]]) for sim, i in zip(sims, tasks, strict=True)]
        cache = self._stack_cache  # the masses and a resting obstacle's stacks are kept
        mass_stack = _stacked(masses, "collision_mass", cache)
        obstacle_stacks = None
        if sims[0].handles_obstacles:
            starts = [sim.collision._obstacle_start(s, e)
                      for sim, s, e in zip(sims, states, ends, strict=True)]
            obstacle_stacks = (_stacked(starts, "collision_obs_start", cache),
                               _stacked(ends, "collision_obs_end", cache))
        try:
            results = respond_batch(
                [sim.collision for sim in sims], states, x_new, v_new, ends, masses,
                max_iterations=[sim.max_collision_iterations for sim in sims],
                backward=[sim.collision_backward for sim in sims], x_start_stack=x_start,
                mass_stack=mass_stack, obstacle_stacks=obstacle_stacks)
        except (TypeError, ValueError) as e:  # its "scene k" is the k-th of these
            raise type(e)(f"{e} (the collision responses of scenes "
                          f"{[live[i] for i in tasks]})") from e
        return dict(zip(tasks, results, strict=True))

    def _check_divergence(self, steps: list, out: list[State], params: list[Parameters],
                          starts: tuple, rows: list[int]):
        """Each scene's divergence guard (:class:`~diffcloth.diagnostics.DivergenceGuard`) on
        its step ``(b, start state)`` to ``out[b]``; ``starts``: the solve's stacked start
        positions and velocities, of which ``rows`` are these steps'."""
        if not steps:
            return
        guards = [self.simulators[b]._divergence for b, _ in steps]
        if self._guard_arrays is None:  # the guards' masses and limits, stacked
            every = [sim._divergence for sim in self.simulators]
            self._guard_arrays = (np.stack([g._masses for g in every]),
                                  DivergenceGuard.limits(every))
        masses, (size, floor) = self._guard_arrays
        x0, v0 = (t.detach().numpy() for t in starts)
        scenes = [b for b, _ in steps]
        if len(rows) < x0.shape[0]:
            x0, v0 = x0[rows], v0[rows]
        if len(scenes) < len(self.simulators):
            masses, size, floor = masses[scenes], size[scenes], floor[scenes]
        ends = []
        for name in ("x", "v"):  # the solve's (B, n, 3) outputs where no response moved them
            parts = [getattr(out[b], name) for b in scenes]
            rows_of = _rows_of(parts)
            ends.append((torch.stack([p.detach() for p in parts]) if rows_of is None
                         else rows_of.detach()).numpy())
        DivergenceGuard.check_batch(guards, [(state, out[b]) for b, state in steps],
                                    [params[b] for b in scenes], stacklevel=5,
                                    starts=(x0, v0), masses=masses, ends=tuple(ends),
                                    limits=(size, floor))

    def _finish(self, b, i, state, obs_end, args, proximity, proximity_seconds, solve_seconds,
                code, info, x_new, v_new, response) -> State:
        """Scene ``b``'s new state (row ``i`` of the batched solve, with ``proximity``
        constraints found in ``proximity_seconds``)."""
        sim = self.simulators[b]
        t_next = state.time + sim.dt
        if code != 0 or isinstance(response, RuntimeError):
            error = (f"{ops.BATCH_STATUSES[code]}: {info.errors[i]}" if code != 0 else
                     f"failed: the collision response raised: {response}")
            nan = torch.full_like(x_new.detach(), math.nan)
            return State(x=nan, v=nan.clone(), time=t_next, step=state.step + 1,
                         obstacle_x=obs_end, status=StepStatus(error=error))
        status, contacts = StepStatus(), None
        lagged = sim.scene.model.lagged_geometry
        geometry = x_new - sim.dt * v_new if lagged else None
        if response is not None:
            x_new, v_new, status, contacts, moved = response
            if moved and lagged:
                geometry = x_new
        status.record_solve(lambda: info.report(i), proximity, proximity_seconds, solve_seconds)
        new = State(x=x_new, v=v_new, time=t_next, step=state.step + 1, obstacle_x=obs_end,
                    status=status, geometry_x=geometry, contacts=contacts)
        if sim.check_intersections:
            status.intersections = len(sim.intersections(new))
        # the next step's checks pass it through (state64), as a Simulator's own state
        return _states.trusted(new, sim.num_vertices, sim.num_obstacle_vertices)

    @staticmethod
    def _stack(scene_args: list[dict], cache: dict | None = None) -> dict:
        """The arguments of :func:`diffcloth.ops.implicit_step_batch` from each scene's of
        :func:`diffcloth.ops.implicit_step`: the mesh data once, the rest stacked, the
        proximity rows padded (``proximity_count``). With a ``cache`` (a dict kept between
        calls), an input whose scenes pass the very tensors of the last call, unchanged and
        without a graph (the parameters, a resting obstacle, no force), reuses its stack, and
        positions without a graph that are the rows of one ``(B, n, 3)`` tensor (the last
        batched step's) are that tensor."""
        first = scene_args[0]
        scalars = tuple(first[name] for name in _CHECKED_SCALARS)
        for b, a in enumerate(scene_args[1:], start=1):
            if tuple(a[name] for name in _CHECKED_SCALARS) != scalars:
                name = next(n for n in _CHECKED_SCALARS if a[n] != first[n])
                raise ValueError(f"scene {b}: its step's {name} ({a[name]}) differs from "
                                 f"scene 0's ({first[name]})")
        nodes = first["handle_nodes"]
        for b, a in enumerate(scene_args[1:], start=1):
            if a["handle_nodes"] is not nodes and _differs(a["handle_nodes"], nodes):
                raise ValueError(f"scene {b}: its active handle nodes differ from scene 0's")
        out = {name: first[name] for name in ops.STEP_SCALARS}
        counts = [int(a["proximity_kind"].shape[0]) for a in scene_args]
        top = max(counts)
        for name in ops.STEP_TENSORS:
            if name in ops.BATCH_SHARED:
                out[name] = first[name]
                continue
            parts = [a[name] for a in scene_args]
            if name.startswith("proximity_") and top:
                parts = [torch.cat([p, p.new_zeros((top - p.shape[0], *p.shape[1:]))])
                         if p.shape[0] < top else p for p in parts]
            out[name] = _stacked(parts, name, cache)
        out["proximity_count"] = torch.tensor(counts, dtype=torch.long)
        return out

    @torch.compiler.disable
    def rollout(self, num_steps: int | None = None, states: list[State] | None = None,
                controls=None, params: list[Parameters] | None = None,
                progress: bool = False) -> torch.Tensor:
        """Simulate every scene ``num_steps`` steps (default: up to scene 0's ``end_time``).

        ``states``: the ``B`` start states (default: :meth:`reset`). ``controls``: ``None``,
        a ``(B, num_steps, n, 3)`` external force tensor, or ``B`` per-scene control sequences
        (each as :meth:`Simulator.rollout` takes them, or ``None``). ``params``: ``None`` or
        ``B`` :class:`~diffcloth.Parameters`, for every step. Returns positions ``(B, num_steps
        + 1, n, 3)`` in float64, the start first (NaN from a failed scene's failure on); the
        last states are kept in ``last_states``.
        """
        scene0 = self.simulators[0].scene
        controls = self._per_scene(controls, "controls")
        for b, c in enumerate(controls):
            try:
                num_steps = _states.rollout_steps(scene0, num_steps, c, None)
            except ValueError as e:
                raise ValueError(f"scene {b}: {e}") from e
        num_steps = _states.rollout_steps(scene0, num_steps, None, None)
        current = self.reset() if states is None else self._per_scene(states, "states")
        params = [_states.parameters64(p, sim.scene) for p, sim in
                  zip(self._per_scene(params, "params"), self.simulators, strict=True)]
        frames = [torch.stack([s.x.to(torch.float64) for s in current])]
        steps = range(num_steps)
        if progress:
            from tqdm import tqdm

            steps = tqdm(steps, desc="simulating", leave=False)
        for k in steps:
            ctl = [sim._control(None if c is None else c[k])
                   for sim, c in zip(self.simulators, controls, strict=True)]
            current = self._advance(current, ctl, params, trusted=k > 0)
            frames.append(torch.stack([s.x for s in current]))
        self.last_states = current
        return torch.stack(frames, dim=1)

    @classmethod
    def from_simulators(cls, simulators: list[Simulator]) -> BatchSimulator:
        """A batch of existing :class:`~diffcloth.Simulator` objects, one per scene (no new
        simulator is made: a simulator's construction costs more than a few steps of a small
        mesh, and a caller may compose many batches from one pool of them). Each stays usable
        on its own; a simulator appears at most once in a batch. The simulators must share
        what the scenes of :class:`BatchSimulator` share (``ValueError`` naming it) and
        their ``keep_factors``; the batch's collision settings are each simulator's own.
        """
        sims = list(simulators)
        if not sims:
            raise ValueError("BatchSimulator.from_simulators needs at least one simulator")
        for i, sim in enumerate(sims):
            if not isinstance(sim, Simulator):
                raise TypeError(f"simulators[{i}] must be a Simulator, got "
                                f"{type(sim).__name__}")
        if len({id(s) for s in sims}) != len(sims):
            raise ValueError("BatchSimulator.from_simulators: a simulator appears more than "
                             "once (each scene of a batch needs its own)")
        if len({s.keep_factors for s in sims}) != 1:
            raise ValueError("BatchSimulator.from_simulators: the simulators' keep_factors "
                             "differ")
        _check_shared(sims)
        batch = cls.__new__(cls)
        batch.keep_factors = sims[0].keep_factors
        batch.simulators = sims
        batch._stack_cache = {}
        batch._guard_arrays = None
        return batch
