"""What the simulator warns about: a start with crossings (:func:`warn_intersected`), a
collision thickness too large for the mesh (:func:`warn_thick_collisions`), a diverging
simulation (:class:`DivergenceGuard`) and the safe settings its warning advises
(:func:`safe_setting`)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from .cloth_model import ClothModel
from .scene import Scene
from .state import Parameters, State

__all__ = ["SAFE_DT_BY_WIND", "DivergenceGuard", "safe_setting", "warn_intersected",
           "warn_thick_collisions"]

# The divergence warning's safe dt per wind speed: (largest wind speed in m/s, dt in s) where the
# stability map (experiments/stability.py, docs/accuracy.md) finds the hanging cloth bounded.
SAFE_DT_BY_WIND = ((5.0, 0.1), (20.0, 0.03), (100.0, 0.01))

# DivergenceGuard.check_batch leaves a step to check unless its motion and its kinetic energy
# are both below this fraction of check's limits. Its batched sums differ from check's only in
# rounding (their terms are nonnegative: a relative error of at most a few vertices' count
# times 1e-16), far inside the margin, so the decision stays check's to the last bit.
_BATCH_MARGIN = 1.0 - 1e-6


def warn_thick_collisions(scene: Scene, model: ClothModel, stacklevel: int = 2) -> None:
    """A collision thickness over half the cloth's shortest edge leaves self-collision no
    solution: a vertex is then within the thickness of faces it does not belong to
    (``RuntimeWarning``; call it only when self-collision is handled)."""
    if model.edges.shape[0] == 0:
        return
    e = model.edges
    shortest = float((model.x0[e[:, 0]] - model.x0[e[:, 1]]).norm(dim=1).min())
    thickness = float(scene.magic.projection_thickness)
    if thickness > 0.5 * shortest:
        warnings.warn(f"the collision thickness (magic.projection_thickness = {thickness:g} m) "
                      f"exceeds half the cloth's shortest edge ({shortest:g} m): "
                      "self-collision has no solution at this thickness and its impact "
                      "zones will fall back to rigid motion", RuntimeWarning,
                      stacklevel=stacklevel + 1)


def safe_setting(wind_speed: float, dt: float, frame_time: float) -> str:
    """The divergence warning's advice: the stability map's safe dt for this wind, and the
    frame_steps that reaches it (half the dt where the step is already below it)."""
    safe = next((s for limit, s in SAFE_DT_BY_WIND if wind_speed <= limit),
                SAFE_DT_BY_WIND[-1][1] * SAFE_DT_BY_WIND[-1][0] / max(wind_speed, 1e-300))
    target = safe if dt > safe else dt / 2  # already below it: halve dt
    steps = math.ceil(frame_time / target - 1e-9)
    return (f"Safe, in the stability map (docs/accuracy.md): dt <= {safe:g} s for a wind of "
            f"{wind_speed:.3g} m/s (dt <= 0.01 s up to 100 m/s, 0.03 s up to 20 m/s, 0.1 s "
            f"up to 5 m/s; stiffness up to 1e4 times a preset's at dt 0.02 s); frame_steps = "
            f"{steps} (dt = {frame_time / steps:.3g} s) here.")


class DivergenceGuard:
    """The divergence guard of one simulator: a step in which a vertex moves farther than the
    cloths' size, or the kinetic energy grows a thousandfold past the energy of a fall through
    that size, sets ``status.diverging`` and, the first time, warns with the likely causes.

    Args:
        scene: the scene (its dt, wind model and handles name the causes).
        x0: ``(n, 3)`` the cloths' initial positions (their size).
        masses: ``(n,)`` the scene's vertex masses: a thousandfold jump does not hinge on the
            density's value.
    """

    def __init__(self, scene: Scene, x0: torch.Tensor, masses: torch.Tensor):
        self.scene = scene
        self.size = float((x0.max(0).values - x0.min(0).values).norm())
        self.masses = masses.detach()[:, None]
        self._masses = masses.detach().to(torch.float64).numpy()
        self.mass = float(self.masses.sum())
        self.warned = False

    @staticmethod
    def limits(guards: list[DivergenceGuard]) -> tuple[np.ndarray, np.ndarray]:
        """The guards' ``(size, energy floor)`` limits, ``(S,)`` arrays each (for
        :meth:`check_batch`)."""
        size = np.maximum([g.size for g in guards], 1e-3)
        return size, np.array([g.mass for g in guards]) * 9.8 * size

    @staticmethod
    def check_batch(guards: list[DivergenceGuard], steps: list, params: list[Parameters],
                    stacklevel: int = 2, starts: tuple | None = None,
                    masses: np.ndarray | None = None, ends: tuple | None = None,
                    limits: tuple | None = None) -> None:
        """:meth:`check` of several simulators' steps (``steps``: ``(start, new)`` state pairs,
        one per guard, all of one mesh; ``params`` theirs): the motions and kinetic energies of
        all of them in one pass, and :meth:`check` itself for the steps that come within a
        millionth of a limit or pass it (so the decision is :meth:`check`'s, to the last bit,
        and so are the mark and the warning). ``starts``: the start states' ``(x, v)``
        stacked, ``(S, n, 3)`` float64 arrays, ``ends`` the new states' the same way,
        ``masses`` the guards' ``(S, n)`` and ``limits`` their :meth:`limits`, if at hand."""
        if not steps:
            return
        if starts is None:
            starts = tuple(torch.stack([getattr(pair[0], name).detach() for pair in steps])
                           .numpy() for name in ("x", "v"))
        x0, v0 = starts
        if ends is None:
            ends = tuple(torch.stack([getattr(pair[1], name).detach() for pair in steps])
                         .numpy() for name in ("x", "v"))
        x1, v1 = ends
        if masses is None:
            masses = np.stack([g._masses for g in guards])
        d = x1 - x0
        moved = np.sqrt(np.max(np.einsum("bij,bij->bi", d, d), axis=1))
        ke0 = 0.5 * np.einsum("bi,bij,bij->b", masses, v0, v0)
        ke1 = 0.5 * np.einsum("bi,bij,bij->b", masses, v1, v1)
        size, floor = DivergenceGuard.limits(guards) if limits is None else limits
        near = ((moved > _BATCH_MARGIN * size)
                | (ke1 > _BATCH_MARGIN * 1e3 * np.maximum(ke0, floor)))
        for i in np.flatnonzero(near | ~np.isfinite(moved) | ~np.isfinite(ke1)):
            guards[i].check(*steps[i], params[i], stacklevel=stacklevel + 1)

    def check(self, state: State, new: State, params: Parameters, stacklevel: int = 2) -> None:
        """Check the step from ``state`` to ``new`` (with ``params``), marking ``new.status``."""
        # in NumPy: a few operations on small arrays, each far cheaper than a tensor operation
        x0, x1 = state.x.detach().numpy(), new.x.detach().numpy()
        v0, v1 = state.v.detach().numpy(), new.v.detach().numpy()
        moved = math.sqrt(float(np.max(np.einsum("ij,ij->i", x1 - x0, x1 - x0))))
        ke0 = 0.5 * float(np.einsum("i,ij,ij->", self._masses, v0, v0))
        ke1 = 0.5 * float(np.einsum("i,ij,ij->", self._masses, v1, v1))
        floor = self.mass * 9.8 * max(self.size, 1e-3)
        far = moved > max(self.size, 1e-3)
        jump = ke1 > 1e3 * max(ke0, floor)
        if not (far or jump):
            return
        new.status.diverging = True
        if self.warned:
            return
        self.warned = True
        dt = self.scene.dt
        what = (f"a vertex moved {moved:.3g} m in one step of {dt:g} s, more than the "
                f"cloth's size ({self.size:.3g} m)" if far else
                f"its kinetic energy jumped from {ke0:.3g} J to {ke1:.3g} J")
        causes = [f"dt = {dt:g} s too large for the material's stiffness (raise "
                  "frame_steps)"]
        speed = float(torch.as_tensor(params.wind_velocity).detach().norm())
        if float(params.wind_density) > 0 and speed > 0:
            causes.append(f"the wind at {speed:.3g} m/s" + (
                " with the explicit wind force (ModelOptions(wind='integrated') cannot "
                "overshoot)" if self.scene.model.wind == "explicit" else ""))
        if self.scene.handles:
            causes.append("stiff or fast handles")
        causes.append("large external forces or a very stiff material")
        advice = safe_setting(speed if float(params.wind_density) > 0 else 0.0, dt,
                              self.scene.frame_time)
        warnings.warn(f"step {new.step}: the simulation is diverging: {what}. Likely causes: "
                      + "; ".join(causes) + ". " + advice
                      + " StepStatus.diverging marks such steps (this warning is given once "
                      "per Simulator).", RuntimeWarning, stacklevel=stacklevel + 1)


def warn_intersected(hits, stacklevel: int = 2) -> None:
    """Warn (``RuntimeWarning``) when a start state has crossings ``hits``
    (:class:`diffcloth.collision.Intersections`): collision handling cannot separate them."""
    if len(hits):
        kinds = torch.bincount(hits.kind, minlength=3).tolist()
        warnings.warn(f"the scene starts intersected: {len(hits)} edge(s) cross a "
                      f"triangle ({kinds[0]} cloth-cloth, {kinds[1] + kinds[2]} "
                      "cloth-obstacle); collision handling cannot separate them",
                      RuntimeWarning, stacklevel=stacklevel + 1)
