"""Material estimation from an observed cloth trajectory (the paper's Table 2).

Given a scene (mesh, handles, wind, gravity, time step) and an observed trajectory of the cloth,
estimate the material: the areal density, the 6x4 stretching table and the 3x5 bending table
of the Wang 2011 model (40 numbers).

Methods:

- :func:`fit_material`: the paper's method. Gradient descent (SGD with momentum) through the
  differentiable simulator on the squared position error of the first ``frames`` frames, with
  a curriculum: the fit starts on a few frames and adds one frame each time the loss falls
  below a threshold. Starts from the mean of the ten Wang 2011 fabrics. ``batch=True`` fits
  its SGD starts as one batch (:class:`~diffcloth.BatchSimulator`); :func:`fit_materials`
  fits several sequences of one cloth mesh as one batch, with the same numbers as each fit
  alone.
- :func:`physical_estimate`: the simple physical baseline. Density from the total external
  force over the observed acceleration at the start, an isotropic stretching stiffness from the
  largest vertical deformation at the end, the mean bending table.
- :func:`fit_material_lbfgs_fd`: L-BFGS (``torch.optim.LBFGS``) on central finite-difference
  gradients of the same loss, with the same parameterization.

Parameterization (:class:`LogMaterial`, 45 numbers): log-multipliers of the start
material, in two levels. A few scale factors (the density; one log-scale per stretching
column c11, c12, c22, c33; one for the bending table) keep the start's relative structure
over the samples; per-entry log-deviations (24 stretching, 15 bending) refine it. Density
stays positive and no c11/c22/c33/bending entry changes sign whatever the optimizer does (the
Wang tables hold negative entries, e.g. some c33 values); c12 is written as a correlation,
``c12 = sqrt(c11 c22) tanh(.)``, so ``c11 c22 > c12^2`` holds for every stretching sample and
the implicit step matrix cannot become indefinite through c12. A unit step in a parameter is
the same relative change for every entry, which puts quantities of very different scales
(N/m versus 1e-5 N m) on one footing.

Fitting (:func:`fit_material`): ``torch.optim.SGD`` with momentum and three parameter groups
(density; the scale factors; the entries), each group's gradient normalized to unit norm
before the step (so the learning rate is a step length in log units; the density's gradient
is 10-100 times the others' and its curvature near the fit far larger, which made one
learning rate for all either useless for the tables or unstable for the density). The
entries are frozen during the first quarter of the iterations (the scales first), and a small
penalty ``0.1 sum(entries^2)`` pulls the weakly identified entries towards the start's
structure. The frame curriculum of the paper: the loss starts on 5 frames and a frame is added
each time the loss falls below a threshold (or after a patience). The learning rates follow a
cosine decay. Before SGD, a forward-only grid search over the density and c11/c22 log-scales
on the first 8 frames (:func:`scale_search`) picks the starting points of the SGD runs; the
run with the lowest loss on the fitted frames is kept.

Errors (:func:`trajectory_error`, :func:`parameter_errors`): trajectory
``E(X) = 1/(T n L) sum_t sum_i |X_ti - Y_ti|`` (L the cloth size, |.| Euclidean, frames 1..T);
parameters ``|P - P0|_F / |P0|_F`` for the density, the linear stretching part (row 0 of the
table), the non-linear part (rows 1-5) and the bending table.

Runtime: ``runtime_per_step_iter`` is the method's wall time (everything it ran, searches and
all runs included) divided by its optimizer iterations and by the time steps of the fitted
window (frames x steps per frame): the cost of one iteration per simulated step of the
trajectory it fits. An SGD iteration is one rollout with its backward pass; an L-BFGS
iteration on finite differences is 2 x 45 + 1 rollouts and its line search.
``seconds_per_simulated_step`` is the wall time over all time steps simulated.
"""

from .baselines import fit_material_lbfgs_fd, physical_estimate
from .fit import fit_material, fit_materials, scale_search
from .metrics import ERROR_KEYS, parameter_errors, scene_size, trajectory_error, trajectory_loss
from .observed import check_observed, load_observed, load_observed_files
from .parametrization import LogMaterial, mean_material, start_material
from .rollout import FitResult, simulate_frames, with_material

__all__ = [
    "ERROR_KEYS", "FitResult", "LogMaterial", "check_observed", "fit_material",
    "fit_material_lbfgs_fd", "fit_materials",
    "load_observed", "load_observed_files", "mean_material", "parameter_errors",
    "physical_estimate", "scale_search", "scene_size", "simulate_frames", "start_material",
    "trajectory_error", "trajectory_loss", "with_material",
]  # fmt: skip
