"""Motion control of the basket throw (the paper's Table 3): the pieces the experiment
``experiments/motion_control.py``, the Gymnasium environment and the tests share.

* :mod:`~diffcloth.control.episode`: the episode loop (:func:`simulate`, :func:`run_episode`),
  the steps' counts and the controllers of per-interval and recorded corner forces.
* :mod:`~diffcloth.control.planners`: the point-mass plans (the baseline and the gradient
  methods' start).
* :mod:`~diffcloth.control.network`: the corner-force network of ``ours + FC``.
* :mod:`~diffcloth.control.optimizer`: optimization through the simulator; its
  :class:`Recorder` (:mod:`~diffcloth.control.recorder`).
* :mod:`~diffcloth.control.methods`: the point mass, ``ours`` and ``ours + FC``;
  :mod:`~diffcloth.control.ppo`: PPO (the ``rl`` extra, imported when it runs).
* :mod:`~diffcloth.control.pictures`: the best throw's filmstrip, GIFs and OBJ frames
  (drawn by :mod:`diffcloth.viz`).
"""

from __future__ import annotations

from .episode import (
    CHECK_EVERY,
    IN_BASKET,
    Episode,
    StepCounts,
    interval_controller,
    replay_controller,
    run_episode,
    simulate,
)
from .methods import OPTIMIZERS, run_ours, run_ours_fc, run_point_mass
from .network import CornerForceNet, NetworkParameters, network_controller
from .optimizer import (
    ForceParameters,
    TrustRegion,
    optimize,
    optimize_trust_region,
    point_mass_curvature,
)
from .planners import (
    START_NOISE,
    STARTS,
    perturbed,
    point_mass_forces,
    point_mass_interval_forces,
    start_forces,
    weight_forces,
)
from .recorder import LABELS, METHODS, Recorder

__all__ = ["CHECK_EVERY", "IN_BASKET", "LABELS", "METHODS", "OPTIMIZERS", "STARTS",
           "START_NOISE", "CornerForceNet", "Episode", "ForceParameters", "NetworkParameters",
           "Recorder", "StepCounts", "TrustRegion", "interval_controller",
           "network_controller", "optimize", "optimize_trust_region", "perturbed",
           "point_mass_curvature", "point_mass_forces", "point_mass_interval_forces",
           "replay_controller", "run_episode", "run_ours", "run_ours_fc", "run_point_mass",
           "simulate", "start_forces", "weight_forces"]
