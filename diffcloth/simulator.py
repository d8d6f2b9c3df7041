"""The simulator: static model data, dynamic state, controls, and the differentiable step.

Design after the Model / State / Control split: :class:`ClothModel` holds what does not change
during a simulation (rest shape, topology, material indices), :class:`State` the positions and
velocities, :class:`Control` the per-step inputs. :meth:`Simulator.step` returns a new
:class:`State` and never modifies its inputs, so every step can sit on the autograd tape.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field

import torch

from . import ops
from .scene import DTYPE, Scene

__all__ = ["ClothModel", "Control", "Simulator", "State", "StepStatus"]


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
    converged: bool = True
    detection_seconds: float = 0.0
    response_seconds: float = 0.0
    message: str = ""


@dataclass
class State:
    """Positions ``x`` and velocities ``v``, both ``(n, 3)`` float64 (m, m/s), at ``time`` (s).

    ``obstacle_x`` holds the obstacles' vertex positions ``(m, 3)`` (all obstacles
    concatenated), or ``None`` when the scene has none. ``geometry_x`` ``(n, 3)`` holds the
    positions at which the wind normals and the bending table's angle are read under
    ``ModelOptions.lagged_geometry`` (ArcSim's world-space data), else ``None``. ``status``
    reports what the step that produced this state did (collision handling).
    """

    x: torch.Tensor
    v: torch.Tensor
    time: float = 0.0
    step: int = 0
    obstacle_x: torch.Tensor | None = None
    status: StepStatus = field(default_factory=StepStatus)
    geometry_x: torch.Tensor | None = None


@dataclass
class Control:
    """Per-step inputs, each optional.

    * ``external_force`` ``(n, 3)`` N per vertex;
    * ``handle_targets`` ``(K, 3)`` m for the scene's K handle nodes (all handles concatenated
      in scene order), overriding the targets from the scene's handles and motions;
    * ``obstacle_positions`` ``(m, 3)`` m, where the obstacles' vertices are at the end of the
      step, overriding their motions (may require grad).
    """

    external_force: torch.Tensor | None = None
    handle_targets: torch.Tensor | None = None
    obstacle_positions: torch.Tensor | None = None


def _rest_data(face_uv: torch.Tensor):
    """Inverse rest matrices ``(F, 2, 2)`` and rest areas ``(F,)`` from ``(F, 3, 2)`` uv."""
    dm = torch.stack([face_uv[:, 1] - face_uv[:, 0], face_uv[:, 2] - face_uv[:, 0]], dim=2)
    det = dm[:, 0, 0] * dm[:, 1, 1] - dm[:, 0, 1] * dm[:, 1, 0]
    return torch.linalg.inv(dm), det.abs() / 2


def _fold_direction(du: torch.Tensor) -> torch.Tensor:
    """Edge direction in material space folded into [0, 90] degrees, in units of 45 degrees."""
    a = torch.atan2(du[:, 1], du[:, 0]).abs() * (4 / math.pi)  # [0, 4]
    a = torch.where(a > 2, 4 - a, a)
    return a


class ClothModel:
    """Static data of a scene's cloths, merged into one mesh (one material per cloth).

    Attributes (all tensors float64 / int64):
        x0, v0: ``(n, 3)`` initial positions and velocities.
        faces ``(F, 3)``, face_material ``(F,)``, dm_inv ``(F, 2, 2)``, face_area ``(F,)`` m^2.
        hinges ``(H, 4)``, hinge_material ``(H, 2)``, hinge_data ``(H, 4)``:
            ``l^2 / (4 (aA + aB))``, ``l / (10 (aA + aB))``, direction bias, rest angle.
        vertex_offsets: first vertex of each cloth (list of ints), plus the total.
        edges ``(E, 2)`` of the merged mesh.
    """

    def __init__(self, scene: Scene):
        if not scene.cloths:
            raise ValueError("the scene has no cloth")
        xs, vs, faces, fmat, fuv, hinges, hmat, hdata = [], [], [], [], [], [], [], []
        edges = []
        offset = 0
        self.vertex_offsets = []
        for ci, cloth in enumerate(scene.cloths):
            mesh = cloth.mesh
            mesh.validate()
            face_uv = mesh.require_material_coords()
            x = cloth.transform.apply(mesh.vertices.detach())
            n = x.shape[0]
            if cloth.velocity is None:
                # A mesh read from a saved frame carries its node velocities (nv lines).
                v = (torch.zeros_like(x) if mesh.velocities is None
                     else mesh.velocities.clone() @ cloth.transform.rotation_matrix().T)
            else:
                v = torch.as_tensor(cloth.velocity, dtype=DTYPE).expand(n, 3).clone()
            xs.append(x)
            vs.append(v)
            faces.append(mesh.faces + offset)
            fmat.append(torch.full((mesh.num_faces,), ci, dtype=torch.long))
            fuv.append(face_uv.detach())
            h = mesh.hinges
            hinges.append(h + offset)
            hmat.append(torch.full((h.shape[0], 2), ci, dtype=torch.long))
            _, area = _rest_data(face_uv.detach())
            hd = _hinge_data(mesh, face_uv.detach(), area)
            if mesh.plastic is not None and h.shape[0]:
                # Rest angles: the dihedral angles of the plastic embedding (ArcSim's ny).
                hd[:, 3] = _dihedral_angles(cloth.transform.apply(mesh.plastic)[h])
            hdata.append(hd)
            edges.append(mesh.edges + offset)
            self.vertex_offsets.append(offset)
            offset += n
        self.vertex_offsets.append(offset)
        self.num_vertices = offset
        self.x0 = torch.cat(xs)
        self.v0 = torch.cat(vs)
        self.faces = torch.cat(faces).contiguous()
        self.face_material = torch.cat(fmat)
        self.face_uv = torch.cat(fuv)
        self.dm_inv, self.face_area = _rest_data(self.face_uv)
        self.hinges = torch.cat(hinges).contiguous()
        self.hinge_material = torch.cat(hmat)
        self.edges = torch.cat(edges)
        self.hinge_data = torch.cat(hdata)
        self._proximity_topology()
        self.topology_key = ops.new_topology_key()
        weakref.finalize(self, ops.release_topology, self.topology_key)



    def _proximity_topology(self):
        """Edges as ArcSim holds them (oriented as in the first face holding each, with the
        face that runs along it and the other) and the areas of vertices and edges (a third of
        their adjacent rest faces), for the proximity detection."""
        faces = self.faces.tolist()
        index: dict[tuple[int, int], int] = {}
        edges: list[list[int]] = []
        edge_faces: list[list[int]] = []
        for f, (a, b, c) in enumerate(faces):
            for p, q in ((a, b), (b, c), (c, a)):
                key = (p, q) if p < q else (q, p)
                e = index.get(key)
                if e is None:
                    index[key] = len(edges)
                    edges.append([p, q])
                    edge_faces.append([f, -1])
                elif edges[e][0] == p:
                    edge_faces[e][0] = f
                else:
                    edge_faces[e][1] = f
        self.proximity_edges = torch.tensor(edges, dtype=torch.long).reshape(-1, 2)
        self.proximity_edge_faces = torch.tensor(edge_faces, dtype=torch.long).reshape(-1, 2)
        third = self.face_area / 3
        self.vertex_area = torch.zeros(self.num_vertices, dtype=DTYPE).index_add_(
            0, self.faces.reshape(-1), third.repeat_interleave(3))
        ef = self.proximity_edge_faces
        self.edge_area = torch.where(ef >= 0, third[ef.clamp(min=0)],
                                     torch.zeros((), dtype=DTYPE)).sum(1)


def _dihedral_angles(X: torch.Tensor) -> torch.Tensor:
    """Signed dihedral angles ``(H,)`` of hinges ``(H, 4, 3)`` in the step's convention (edge
    x0 x1, x2 in face A = (x0, x1, x2), x3 in face B = (x1, x0, x3))."""
    x0, x1, x2, x3 = X.unbind(1)
    e = x1 - x0
    nA = torch.linalg.cross(e, x2 - x0)
    nB = torch.linalg.cross(x3 - x0, e)
    sin_part = (torch.linalg.cross(nA, nB) * e).sum(1) / e.norm(dim=1)
    return torch.atan2(sin_part, (nA * nB).sum(1))


def _hinge_data(mesh, face_uv: torch.Tensor, face_area: torch.Tensor) -> torch.Tensor:
    """``(H, 4)`` per-hinge constants of one mesh (local indices)."""
    hinges, hinge_faces = mesh.hinges, mesh.hinge_faces
    if hinges.shape[0] == 0:
        return torch.zeros((0, 4), dtype=DTYPE)
    fa, fb = hinge_faces[:, 0], hinge_faces[:, 1]
    corners = mesh.faces[fa]  # (H, 3)
    c0 = (corners == hinges[:, :1]).to(torch.int8).argmax(dim=1)
    c1 = (corners == hinges[:, 1:2]).to(torch.int8).argmax(dim=1)
    du = face_uv[fa, c1] - face_uv[fa, c0]  # rest edge in material space
    length = du.norm(dim=1)
    area = face_area[fa] + face_area[fb]
    return torch.stack([length**2 / (4 * area), length / (10 * area), _fold_direction(du),
                        torch.zeros_like(length)], dim=1)


class Simulator:
    """Differentiable cloth simulator for a :class:`~diffcloth.Scene`.

    ``dt = scene.frame_time / scene.frame_steps``. Parameters are read from the scene at every
    step (material tensors, ``scene.gravity``, ``scene.wind``), so gradients reach any of them
    that requires grad.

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
    """

    def __init__(self, scene: Scene, keep_factors: bool = True, collision_backward: str = "qr",
                 max_collision_iterations: int | None = None):
        self.scene = scene
        self.model = ClothModel(scene)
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
        self._handle_nodes, self._handle_slices = self._collect_handles()
        self._zero_force = torch.zeros((self.model.num_vertices, 3), dtype=DTYPE)
        self._no_geometry = torch.zeros((0, 3), dtype=DTYPE)
        self._no_proximity = (torch.zeros((0, 4), dtype=torch.long),
                              torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=DTYPE))
        self._handle_rest = self.model.x0[self._handle_nodes]
        self._stiffness_cache = (None, None)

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
            idx = torch.as_tensor(h.nodes, dtype=torch.long).reshape(-1)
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
        disabled = {d.lower() for d in self.scene.disable}
        on = not ({"collision", "collisions"} & disabled)
        self.handles_obstacles = on and offset > 0
        self.handles_self_collision = on and self.scene.self_collision
        self.collisions_enabled = self.handles_obstacles or self.handles_self_collision
        # Proximity repulsion between parts of the cloth (obstacles: not yet).
        self.proximity_enabled = (bool(self.scene.proximity) and self.handles_self_collision
                                  and "proximity" not in disabled)

    def obstacle_positions(self, time: float) -> torch.Tensor | None:
        """``(m, 3)`` obstacle vertex positions at ``time`` from the scene's motions."""
        if not self._obstacle_base:
            return None
        parts = []
        for ob, base in zip(self.scene.obstacles, self._obstacle_base, strict=True):
            parts.append(base if ob.motion is None else ob.motion.displace(base, time))
        return torch.cat(parts)

    def vertex_masses(self) -> torch.Tensor:
        """``(n,)`` lumped vertex masses (kg) of the current materials."""
        density = self.material_tensors()[0].detach()
        m = self.model
        face_mass = density[m.face_material] * m.face_area / 3
        return torch.zeros(m.num_vertices, dtype=DTYPE).index_add_(
            0, m.faces.reshape(-1), face_mass.repeat_interleave(3))

    # --- state ---------------------------------------------------------------------------------
    def reset(self) -> State:
        """The initial state: transformed cloth positions, initial velocities, time 0."""
        x0 = self.model.x0.clone()
        return State(x=x0, v=self.model.v0.clone(), time=0.0, step=0,
                     obstacle_x=self.obstacle_positions(0.0),
                     geometry_x=x0 if self.scene.model.lagged_geometry else None)

    def material_tensors(self):
        """``(density (M,), stretching (M,6,4), bending (M,3,5), damping (M,))`` in effect."""
        mats = [c.material for c in self.scene.cloths]
        density = torch.stack([m.effective_density() for m in mats])
        stretching = torch.stack([m.effective_stretching() for m in mats])
        bending = torch.stack([m.effective_bending() for m in mats])
        damping = torch.stack([torch.as_tensor(m.damping, dtype=DTYPE) for m in mats])
        return density, stretching, bending, damping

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

    def _handle_stiffness(self) -> torch.Tensor:
        k = self.scene.magic.handle_stiffness
        if isinstance(k, torch.Tensor):
            return k
        if self._stiffness_cache[0] != k:
            self._stiffness_cache = (k, torch.tensor(float(k), dtype=DTYPE))
        return self._stiffness_cache[1]

    def _check_state(self, state: State):
        n = self.num_vertices
        for name in ("x", "v"):
            t = getattr(state, name)
            if not isinstance(t, torch.Tensor):
                raise TypeError(f"state.{name} must be a torch.Tensor, got {type(t).__name__}")
            if t.dtype != DTYPE:
                raise TypeError(f"state.{name} must be float64, got {t.dtype}")
            if t.shape != (n, 3):
                raise ValueError(f"state.{name} must have shape ({n}, 3), got {tuple(t.shape)}")
            if not torch.isfinite(t.detach()).all():
                raise ValueError(f"state.{name} contains NaN or Inf")

    def _control(self, control) -> Control:
        if control is None:
            return Control()
        if isinstance(control, torch.Tensor):
            return Control(external_force=control)
        if isinstance(control, Control):
            return control
        raise TypeError("control must be None, a (n, 3) force tensor or a Control, got "
                        f"{type(control).__name__}")

    # --- stepping ------------------------------------------------------------------------------
    def step(self, state: State, control: Control | torch.Tensor | None = None) -> State:
        """Advance one time step; returns a new :class:`State` (inputs are not modified).

        ``control``: ``None``, an ``(n, 3)`` external force tensor (N per vertex), or a
        :class:`Control`.
        """
        control = self._control(control)
        args = self._step_arguments(state, control)
        x_new, v_new = ops.implicit_step(**args, keep_factor=self.keep_factors)
        t_next = state.time + self.dt
        obs_end = self._obstacle_end(state, control, t_next)
        status = StepStatus()
        lagged = self.scene.model.lagged_geometry
        # ArcSim refreshes its world-space data at the end of the implicit update, at the
        # (projected) start positions, and again after a collision response that moved the cloth.
        geometry = x_new - self.dt * v_new if lagged else None
        if self.collisions_enabled:
            z, status = self._collide(state, x_new, obs_end)
            if status.impacts:  # otherwise z is x_new and the solver's v_new is exact
                v_new = v_new + (z - x_new) / self.dt
                x_new = z
                if lagged:
                    geometry = z
        status.proximity = int(args["proximity_kind"].shape[0])
        return State(x=x_new, v=v_new, time=t_next, step=state.step + 1, obstacle_x=obs_end,
                     status=status, geometry_x=geometry)

    def _obstacle_end(self, state: State, control: Control, t_next: float):
        if self.num_obstacle_vertices == 0:
            return None
        pos = control.obstacle_positions
        if pos is None:
            return self.obstacle_positions(t_next)
        m = self.num_obstacle_vertices
        if not isinstance(pos, torch.Tensor) or pos.dtype != DTYPE or pos.shape != (m, 3):
            raise ValueError(
                f"obstacle_positions must be a float64 tensor of shape ({m}, 3), got "
                f"{getattr(pos, 'dtype', type(pos).__name__)} {tuple(getattr(pos, 'shape', ()))}")
        if not torch.isfinite(pos.detach()).all():
            raise ValueError("obstacle_positions contains NaN or Inf")
        return pos

    def _collide(self, state: State, x_new: torch.Tensor, obs_end):
        from . import collision

        obstacle = None
        if self.handles_obstacles:
            obs_start = state.obstacle_x if state.obstacle_x is not None else obs_end
            obstacle = (obs_start, obs_end, self.obstacle_faces)
        z, cs = collision.resolve(
            state.x, x_new, self.model.faces, self.vertex_masses(), obstacle,
            edges=self.model.edges, self_collision=self.handles_self_collision,
            thickness=self.scene.magic.projection_thickness,
            max_iterations=self.max_collision_iterations, backward=self.collision_backward,
            rules=self.scene.model.impacts,
        )
        status = StepStatus(collisions=True, impacts=cs.impacts, iterations=cs.iterations,
                            zones=cs.zones, fallback=cs.fallback,
                            fallback_zones=cs.fallback_zones, converged=cs.converged,
                            detection_seconds=cs.detection_seconds,
                            response_seconds=cs.response_seconds,
                            message=(f"{cs.fallback_zones} zone(s) fell back to rigid motion"
                                     if cs.fallback else ""))
        return z, status

    def profile_step(self, state: State | None = None, repeats: int = 10) -> dict:
        """Seconds spent in the parts of one forward step (assembly, factorization, solve)."""
        state = self.reset() if state is None else state
        with torch.no_grad():
            args = self._step_arguments(state, None)
            asm, fac, sol = ops.implicit_step_profile(**args, repeats=repeats)
        return {"assembly": asm, "factorization": fac, "solve": sol}

    def _step_arguments(self, state: State, control) -> dict:
        self._check_state(state)
        control = self._control(control)
        m = self.model
        n = m.num_vertices
        density, stretching, bending, damping = self.material_tensors()
        force = control.external_force
        if force is None:
            force = self._zero_force
        elif not isinstance(force, torch.Tensor) or force.dtype != DTYPE or force.shape != (n, 3):
            raise ValueError(
                f"external_force must be a float64 tensor of shape ({n}, 3), got "
                f"{getattr(force, 'dtype', type(force).__name__)} "
                f"{tuple(getattr(force, 'shape', ()))}")
        targets = control.handle_targets
        if targets is None:
            targets = self.handle_targets(state.time + self.dt)
        elif (not isinstance(targets, torch.Tensor) or targets.dtype != DTYPE
              or targets.shape != (self.num_handle_nodes, 3)):
            raise ValueError(
                f"handle_targets must be a float64 tensor of shape ({self.num_handle_nodes}, 3), "
                f"got {getattr(targets, 'dtype', type(targets).__name__)} "
                f"{tuple(getattr(targets, 'shape', ()))}")
        active = self._active_handles(state.time)
        nodes = self._handle_nodes
        if active is not None:
            nodes, targets = nodes[active], targets[active]
        wind = self.scene.wind
        magic = self.scene.magic
        options = self.scene.model
        geometry = self._geometry(state)
        if self.proximity_enabled:
            pv, pk, pa = ops.proximity_pairs(
                state.x, geometry if geometry.shape[0] else state.x, m.faces, m.proximity_edges,
                m.proximity_edge_faces, m.face_area, m.vertex_area, m.edge_area,
                float(magic.repulsion_thickness))
            ps = pa * float(magic.collision_stiffness)
        else:
            pv, pk, ps = self._no_proximity
        return dict(
            x=state.x, v=state.v, geometry_x=geometry,
            faces=m.faces, face_material=m.face_material, dm_inv=m.dm_inv,
            face_area=m.face_area, hinges=m.hinges, hinge_material=m.hinge_material,
            hinge_data=m.hinge_data, density=density, stretching=stretching, bending=bending,
            damping=damping, gravity=self.scene.gravity, wind_velocity=wind.velocity,
            wind_density=wind.density, wind_drag=wind.drag, external_force=force,
            handle_nodes=nodes, handle_targets=targets,
            handle_stiffness=self._handle_stiffness(),
            proximity_verts=pv, proximity_kind=pk, proximity_stiffness=ps,
            dt=self.dt, topology_key=m.topology_key, model_flags=options.flags,
            repulsion_thickness=float(magic.repulsion_thickness),
            projection_thickness=float(magic.projection_thickness),
            friction=float(self.scene.friction),
        )

    def _geometry(self, state: State) -> torch.Tensor:
        """The geometry positions of the step: ``state.geometry_x`` under lagged geometry (the
        state's own positions when it has none), else an empty ``(0, 3)`` tensor."""
        if not self.scene.model.lagged_geometry:
            return self._no_geometry
        g = state.geometry_x
        if g is None:
            return state.x
        if not isinstance(g, torch.Tensor) or g.dtype != DTYPE or g.shape != state.x.shape:
            raise ValueError(f"state.geometry_x must be a float64 tensor of shape "
                             f"{tuple(state.x.shape)}, got {getattr(g, 'dtype', type(g).__name__)} "
                             f"{tuple(getattr(g, 'shape', ()))}")
        if not torch.isfinite(g.detach()).all():
            raise ValueError("state.geometry_x contains NaN or Inf")
        return g

    def rollout(self, num_steps: int | None = None, state: State | None = None, controls=None,
                progress: bool = False) -> torch.Tensor:
        """Simulate ``num_steps`` steps (default: up to ``scene.end_time``).

        ``controls``: ``None``, a ``(num_steps, n, 3)`` external force tensor, or a list of
        per-step controls (see :meth:`step`). Returns positions ``(num_steps + 1, n, 3)``,
        the initial state first.
        """
        if num_steps is None:
            if self.scene.end_time is None:
                raise ValueError("num_steps is required when the scene has no end_time")
            num_steps = int(round(self.scene.end_time / self.dt))
        if int(num_steps) != num_steps or num_steps < 0:
            raise ValueError(f"num_steps must be a non-negative integer, got {num_steps}")
        if controls is not None and len(controls) != num_steps:
            raise ValueError(f"controls must have {num_steps} entries, got {len(controls)}")
        state = self.reset() if state is None else state
        frames = [state.x]
        steps = range(num_steps)
        if progress:
            from tqdm import tqdm

            steps = tqdm(steps, desc="simulating", leave=False)
        for k in steps:
            state = self.step(state, None if controls is None else controls[k])
            frames.append(state.x)
        self.last_state = state
        return torch.stack(frames)
