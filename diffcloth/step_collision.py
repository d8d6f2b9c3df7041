"""The collision handling of a step: which collisions a scene handles, the response after the
implicit solve (:meth:`StepCollision.respond`, :func:`response_velocity`) and the crossing
check of a state (:meth:`StepCollision.intersections`)."""

from __future__ import annotations

import torch

from . import collision, seams
from .cloth_model import ClothModel
from .kinematics import Obstacles
from .scene import Scene
from .scene_checks import check_disable
from .state import State, StepStatus

__all__ = ["StepCollision", "check_collision_options", "respond_batch", "response_velocity"]


def check_collision_options(scene: Scene, collision_backward, max_collision_iterations):
    """The collision response's options of :class:`~diffcloth.Simulator` checked
    (``ValueError``), as ``(collision_backward, max_collision_iterations)``; the default
    iterations: 100 under ``ModelOptions(impacts="arcsim")``, else 30."""
    if collision_backward not in ("qr", "kkt"):
        raise ValueError(
            f"collision_backward must be 'qr' or 'kkt', got {collision_backward!r}")
    if max_collision_iterations is None:
        max_collision_iterations = 100 if scene.model.impacts == "arcsim" else 30
    iters = max_collision_iterations
    if int(iters) != iters or iters < 1:
        raise ValueError(f"max_collision_iterations must be a positive integer, got "
                         f"{max_collision_iterations!r}")
    return collision_backward, int(max_collision_iterations)


class StepCollision:
    """The collision handling of a scene's steps.

    ``handles_obstacles`` (cloth-obstacle collisions: the scene has obstacles) and
    ``handles_self_collision`` (cloth-cloth: ``scene.self_collision``) are on unless
    ``scene.disable`` names ``"collisions"``; ``collisions_enabled`` when either is;
    ``proximity_enabled`` (ArcSim's proximity constraints: cloth-cloth with self-collision,
    cloth-obstacle with obstacles) when ``scene.proximity`` is on, collisions are handled and
    ``scene.disable`` does not name ``"proximity"``. With self-collision handled, the model's
    unwelded seams open by a hairline (``model.x0`` replaced), so that their sides have a
    contact distance.
    """

    def __init__(self, scene: Scene, model: ClothModel, obstacles: Obstacles):
        self.scene, self.model, self.obstacles = scene, model, obstacles
        disabled = {d.lower() for d in check_disable(scene.disable, "scene.disable")}
        on = not ({"collision", "collisions"} & disabled)
        self.handles_obstacles = on and obstacles.num_vertices > 0
        self.handles_self_collision = on and scene.self_collision
        self.collisions_enabled = self.handles_obstacles or self.handles_self_collision
        self.proximity_enabled = (bool(scene.proximity) and self.collisions_enabled
                                  and "proximity" not in disabled)
        if self.handles_self_collision and model.seams:
            gap = 2 * max(float(scene.magic.projection_thickness),
                          0.1 * float(scene.magic.repulsion_thickness))
            model.x0 = seams.open_seams(model.x0, model.edges, model.seams, gap)

    def switches(self) -> tuple[bool, bool, bool, bool]:
        """``(handles_obstacles, handles_self_collision, collisions_enabled,
        proximity_enabled)``."""
        return (self.handles_obstacles, self.handles_self_collision, self.collisions_enabled,
                self.proximity_enabled)

    def aliases(self, x: torch.Tensor) -> torch.Tensor | None:
        """The collision aliases at positions ``x`` (:func:`diffcloth.seams.collision_aliases`
        of the model's seams)."""
        return seams.collision_aliases(x, self.model.aliases, self.model.alias_tolerance)

    def intersections(self, state: State) -> collision.Intersections:
        """The edges crossing a triangle in ``state`` (:func:`diffcloth.collision.intersections`):
        cloth-cloth when self-collision is handled, cloth-obstacle when obstacles are."""
        m = self.model
        obstacles = None
        if self.handles_obstacles and state.obstacle_x is not None:
            obstacles = (state.obstacle_x.detach(), self.obstacles.faces)
        hits = collision.intersections(state.x.detach(), m.faces, obstacles, edges=m.edges,
                                       aliases=self.aliases(state.x))
        if not self.handles_self_collision:
            keep = hits.kind != collision.CLOTH_CLOTH
            hits = type(hits)(hits.edge[keep], hits.face[keep], hits.kind[keep])
        return hits

    def respond(self, state: State, x_new: torch.Tensor, v_new: torch.Tensor, obs_end,
                masses: torch.Tensor, *, max_iterations: int, backward: str):
        """The collision response of the step from ``state`` to the implicit solve's ``x_new``,
        ``v_new`` (the obstacles at ``obs_end`` at its end; ``masses`` the QPs' metric,
        differentiable): ``(x, v, status, contacts, moved)``, the end positions and velocities
        (those of the solve where no impact was found), the step's :class:`StepStatus`, the
        contacts held active (the next step's hint) and whether the response moved the cloth.
        """
        obstacle = None
        if self.handles_obstacles:
            obstacle = (self._obstacle_start(state, obs_end), obs_end, self.obstacles.faces,
                        self.obstacles.collision_edges)
        z, cs = collision.resolve(
            state.x, x_new, self.model.faces, masses, obstacle,
            edges=self.model.edges, self_collision=self.handles_self_collision,
            thickness=self.scene.magic.projection_thickness,
            max_iterations=max_iterations, backward=backward,
            rules=self.scene.model.impacts, hint=state.contacts,
            aliases=self.aliases(state.x),
        )
        return self._responded(state, x_new, v_new, obs_end, z, cs)

    @staticmethod
    def _obstacle_start(state: State, obs_end):
        return state.obstacle_x if state.obstacle_x is not None else obs_end

    def _responded(self, state: State, x_new, v_new, obs_end, z, cs):
        """:meth:`respond`'s result from the collision response's ``(z, cs)``."""
        status, frozen = StepStatus.from_collision(cs), cs.frozen
        if not status.impacts:  # z is x_new and the solver's v_new is exact
            return x_new, v_new, status, cs.contacts, False
        v_new = v_new + response_velocity(
            state, v_new, x_new, z, obs_end, status, self.scene.dt,
            bounded=self.scene.model.impact_velocity == "bounded")
        if frozen is not None:  # held at their start positions: at rest
            v_new = torch.where(frozen[:, None], torch.zeros_like(v_new), v_new)
        return z, v_new, status, cs.contacts, True


def respond_batch(handlers: list[StepCollision], states: list[State], x_new, v_new,
                  obs_end: list, masses: list, *, max_iterations: list, backward: list,
                  x_start_stack=None, mass_stack=None, obstacle_stacks=None):
    """:meth:`StepCollision.respond` of ``B`` scenes that share their meshes and collision
    settings (those of ``handlers[0]``; a :class:`~diffcloth.BatchSimulator`'s), their
    detection and responses in one call (:func:`diffcloth.collision.resolve_batch`, its
    checks left out: the states, solves, masses and motions are the batch's own): the
    implicit solves' ``x_new``, ``v_new`` ``(B, n, 3)``, each scene's obstacle end, masses,
    iterations and backward (checked by its simulator); ``x_start_stack``, ``mass_stack`` and
    ``obstacle_stacks`` (the obstacles' start and end positions) the states' positions, the
    masses and the obstacles' motions stacked, if at hand. Returns per scene
    :meth:`StepCollision.respond`'s tuple, or the ``RuntimeError`` of a scene whose response
    failed."""
    first = handlers[0]
    obstacles = None
    if first.handles_obstacles:
        obstacles = (first.obstacles.faces, first.obstacles.collision_edges,
                     [(StepCollision._obstacle_start(s, e), e)
                      for s, e in zip(states, obs_end, strict=True)])
    ends = list(x_new.unbind(0))
    results = collision._resolve_batch(
        [s.x for s in states], ends, first.model.faces, first.model.edges, masses, obstacles,
        first.handles_self_collision, first.scene.magic.projection_thickness,
        [int(i) for i in max_iterations], list(backward), first.scene.model.impacts,
        [s.contacts for s in states], [h.aliases(s.x) for h, s in zip(handlers, states,
                                                                     strict=True)],
        x_start_stack=x_start_stack, x_end_stack=x_new, mass_stack=mass_stack,
        obstacle_stacks=obstacle_stacks)
    return [r if isinstance(r, RuntimeError) else
            h._responded(s, ends[i], v_new[i], obs_end[i], *r)
            for i, (h, s, r) in enumerate(zip(handlers, states, results, strict=True))]


def response_velocity(state: State, v_new, x_new, z, obs_end, status: StepStatus, dt: float,
                      bounded: bool = False):
    """The velocity change of the collision response, ``(z - x_new) / dt``. With ``bounded``
    (``ModelOptions(impact_velocity="bounded")``) a vertex's change is at most the speed that
    undoes its own motion over the step (``dt v_new``; the projection's displacement is no
    motion) plus the obstacles' largest speed: pushing cloth out to the thickness moves it
    but adds no further velocity (no catapults from a thick collision layer);
    ``status.velocity_bounded`` counts the vertices this limited."""
    dz = z - x_new
    if not bounded:
        return dz / dt
    # the limit is differentiable too: the response of a bounded vertex scales with it
    limit = dt * v_new.norm(dim=1, keepdim=True)
    if obs_end is not None and state.obstacle_x is not None:
        limit = limit + (obs_end - state.obstacle_x).norm(dim=1).max()
    size = dz.norm(dim=1, keepdim=True)
    over = size > limit
    status.velocity_bounded = int(over.sum())
    if not status.velocity_bounded:
        return dz / dt
    scale = torch.where(over, limit / size.clamp_min(1e-300), torch.ones_like(size))
    return dz * scale / dt
