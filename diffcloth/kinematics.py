"""The prescribed motion of a scene: its obstacles' meshes and motions (:class:`Obstacles`) and
its handles' nodes and targets (:class:`Handles`), read by :class:`~diffcloth.Simulator`."""

from __future__ import annotations

import torch

from .cloth_model import ClothModel, arcsim_edges
from .collision import feature_edges, mesh_edges
from .scene import Scene
from .scene_checks import check_nodes
from .state import Control, State
from .tensors import DTYPE

__all__ = ["Handles", "Obstacles"]


class Obstacles:
    """The scene's obstacles as one mesh: ``faces`` ``(F, 3)`` over ``num_vertices`` vertices
    (all obstacles concatenated, in scene order), their placed rest positions and motions.

    ``edges`` are ArcSim's edges of the faces (:func:`~diffcloth.cloth_model.arcsim_edges`,
    for the proximity pairs), ``collision_edges`` the edges the collision detection uses:
    every edge under ``ModelOptions(impacts="arcsim")``, else the feature edges only (a flat
    edge makes no edge-edge impact: the vertex-face impacts of the faces around it hold the
    contact, and the impact of a cloth edge parallel to it in that plane would take an
    ill-defined normal and contact point; the scene's shapes decide, and rigid motions keep a
    flat edge flat).
    """

    def __init__(self, scene: Scene):
        self.scene = scene
        faces, offset = [], 0
        self.base = []  # per obstacle: its transformed rest positions
        for ob in scene.obstacles:
            ob.mesh.validate()
            base = ob.transform.apply(ob.mesh.vertices.detach())
            self.base.append(base)
            faces.append(ob.mesh.faces + offset)
            offset += base.shape[0]
        self.faces = torch.cat(faces) if faces else torch.zeros((0, 3), dtype=torch.long)
        self.num_vertices = offset
        self.edges = arcsim_edges(self.faces)
        if scene.model.impacts == "arcsim":
            self.collision_edges = mesh_edges(self.faces)
        else:
            base = torch.cat(self.base) if self.base else torch.zeros((0, 3), dtype=DTYPE)
            self.collision_edges = feature_edges(base, self.faces)
        self._none = torch.zeros((0, 3), dtype=DTYPE)
        # while no obstacle moves: their positions once, and their zero velocities
        self._rest = self._rest_version = self._rest_velocity = None

    def positions(self, time: float) -> torch.Tensor | None:
        """``(m, 3)`` vertex positions at ``time`` from the scene's motions; None without
        obstacles. When no obstacle moves, the same tensor at every time (a step's start and
        end are then one tensor, which saves the batch and the collision detection their
        copies); it is built anew if it was changed in place."""
        if not self.base:
            return None
        if all(ob.motion is None for ob in self.scene.obstacles):
            rest = self._rest
            if rest is None or rest._version != self._rest_version:
                rest = self._rest = torch.cat(self.base)
                self._rest_version = rest._version
                self._rest_velocity = torch.zeros_like(rest)
            return rest
        parts = []
        for ob, base in zip(self.scene.obstacles, self.base, strict=True):
            parts.append(base if ob.motion is None else ob.motion.displace(base, time))
        return torch.cat(parts)

    def end(self, control: Control, t_next: float) -> torch.Tensor | None:
        """The positions at the end of a step ending at ``t_next``: ``control``'s (checked
        before) or the motions'; None without obstacles."""
        if self.num_vertices == 0:
            return None
        pos = control.obstacle_positions
        return self.positions(t_next) if pos is None else pos

    def motion(self, state: State, end: torch.Tensor | None, dt: float):
        """Positions at the start of the step and velocities over it, ``(m, 3)`` each (``(0,
        3)`` without obstacles)."""
        if end is None:
            return self._none, self._none
        start = state.obstacle_x if state.obstacle_x is not None else end
        if start is end and end is self._rest and end._version == self._rest_version:
            return start, self._rest_velocity  # (end - start) / dt, the same zeros
        return start, (end - start) / dt


class Handles:
    """The scene's handles: their ``nodes`` ``(K,)`` (global vertex indices, all handles
    concatenated in scene order, each handle's a ``slices`` entry), the nodes' rest positions
    in ``model.x0`` and the handles' motions and active times. Raises ``ValueError`` for a
    handle of no cloth or a node out of its cloth's range."""

    def __init__(self, scene: Scene, model: ClothModel):
        self.scene = scene
        nodes, self.slices, start = [], [], 0
        for i, h in enumerate(scene.handles):
            if not 0 <= h.cloth < len(scene.cloths):
                raise ValueError(f"handles[{i}].cloth = {h.cloth} is not a cloth of the scene")
            n_cloth = model.vertex_offsets[h.cloth + 1] - model.vertex_offsets[h.cloth]
            idx = torch.as_tensor(check_nodes(h.nodes, f"handles[{i}].nodes"), dtype=torch.long)
            if idx.numel() and (idx.min() < 0 or idx.max() >= n_cloth):
                bad = int(idx.max() if idx.max() >= n_cloth else idx.min())
                raise ValueError(
                    f"handles[{i}].nodes has index {bad} out of range [0, {n_cloth})")
            nodes.append(idx + model.vertex_offsets[h.cloth])
            self.slices.append(slice(start, start + idx.numel()))
            start += idx.numel()
        self.nodes = torch.cat(nodes) if nodes else torch.zeros(0, dtype=torch.long)
        self.rest = model.x0[self.nodes]

    def targets(self, time: float) -> torch.Tensor:
        """``(K, 3)`` targets of all handle nodes at ``time`` from the scene's motions (the
        shared rest positions when no handle moves: do not modify them in place)."""
        rest = self.rest
        if not any(h.motion is not None for h in self.scene.handles):
            return rest  # held in place: the same (constant) targets every step
        parts = []
        for h, sl in zip(self.scene.handles, self.slices, strict=True):
            p = rest[sl]
            if h.motion is not None:
                p = h.motion.displace(p, time)
            parts.append(p)
        return torch.cat(parts) if parts else rest

    def active(self, time: float) -> torch.Tensor | None:
        """Mask of the handle nodes active at ``time``; ``None`` when all are."""
        if all(h.start_time <= time < h.end_time for h in self.scene.handles):
            return None
        mask = torch.zeros(self.nodes.shape[0], dtype=torch.bool)
        for h, sl in zip(self.scene.handles, self.slices, strict=True):
            if h.start_time <= time < h.end_time:
                mask[sl] = True
        return mask
