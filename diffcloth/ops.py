"""The step operators of ``torch.ops.diffcloth`` with their autograd and fake-tensor
registration (the collision operators have theirs in :mod:`diffcloth.collision`).

Users call :class:`diffcloth.Simulator`; :func:`implicit_step` is the differentiable primitive
underneath, documented for those who build their own loop.
"""

from __future__ import annotations

import contextlib
import enum
import itertools
import threading
from typing import NamedTuple

import torch

from . import _C  # noqa: F401  (loads the operator library)
from .gradient_monitor import current as _current_monitor

_ops = torch.ops.diffcloth

# The step's inputs, as declared once in csrc/core/step_inputs.h: tensor names in schema
# order, which of them are differentiable, the scalar inputs after them.
_names, _differentiable, _scalars, _shapes, _scalar_types = _ops.implicit_step_inputs()
STEP_TENSORS = tuple(_names)
STEP_DIFFERENTIABLE = tuple(n for n, d in zip(_names, _differentiable, strict=True) if d)
STEP_SCALARS = tuple(_scalars)
# Each tensor input's shape as the table writes it: sizes or size names, e.g. "M,6,4", "" 0-dim.
STEP_SHAPES = dict(zip(_names, _shapes, strict=True))
_DIFF_POSITION = tuple(STEP_TENSORS.index(name) for name in STEP_DIFFERENTIABLE)
_NUM_TENSORS = len(STEP_TENSORS)
_NUM_SCALARS = len(STEP_SCALARS)
# Each scalar input's schema type ("float" or "int"), as the table declares it.
STEP_SCALAR_TYPES = dict(zip(_scalars, _scalar_types, strict=True))
# Each tensor input's check (an InputCheck name: "Finite", "Positive", "NonNegative" ...) and
# doc (shape and units), as the table declares them.
_checks, _docs = _ops.implicit_step_input_docs()
STEP_CHECKS = dict(zip(_names, _checks, strict=True))
STEP_DOCS = dict(zip(_names, _docs, strict=True))
del _names, _differentiable, _scalars, _shapes, _scalar_types, _checks, _docs

# The bits of the step's model_flags, as declared once in csrc/core/step_inputs.h
# (DC_MODEL_FLAGS): ModelOptions.flags combines them.
_flag_names, _flag_bits, _flag_docs = _ops.implicit_step_model_flags()
ModelFlag = enum.IntFlag("ModelFlag", {n.upper(): b for n, b in zip(_flag_names, _flag_bits,
                                                                     strict=True)})
ModelFlag.__doc__ = "The bits of the step operator's ``model_flags``:\n\n" + "\n".join(
    f"* ``{n.upper()}`` ({b}): {d}" for n, b, d in zip(_flag_names, _flag_bits, _flag_docs,
                                                       strict=True))
del _flag_names, _flag_bits, _flag_docs

_topology_keys = itertools.count()


def new_topology_key() -> int:
    """A fresh key under which the C++ side caches a mesh's pattern and CHOLMOD analysis."""
    return next(_topology_keys)


def release_topology(key: int) -> None:
    _ops.release_topology(key)


def factor_memory() -> dict:
    """Memory held by factorizations kept for backward passes: bytes, count, limit (bytes)."""
    held, count, limit = _ops.factor_memory()
    return {"bytes": held, "factors": count, "limit_bytes": limit}


def set_factor_memory_limit(num_bytes: int) -> None:
    """Cap the memory of kept factorizations; past it, backward passes refactor instead."""
    _ops.set_factor_memory_limit(int(num_bytes))


def cholmod_openmp_regions() -> str:
    """How CHOLMOD's OpenMP regions run in the step's factorizations, each on one thread:
    ``"inline"`` (each region's body called on the factorizing thread; Linux x86-64) or
    ``"inactive"`` (through libgomp, with a team of one: elsewhere, or switched off). Both
    give the same bits; inline saves libgomp's cost per region, a fifth to a quarter of a
    16x16 to 64x64 step (docs/factor_reuse.md, "CHOLMOD's OpenMP regions")."""
    return _ops.cholmod_openmp_regions()


def set_cholmod_inline_regions(on: bool) -> bool:
    """Switch the inline running of CHOLMOD's OpenMP regions on (the default where available)
    or off (libgomp for every region); returns whether it is on (``False`` where it is
    unavailable)."""
    return bool(_ops.set_cholmod_inline_regions(bool(on)))


class _FactorRef:
    """Frees a kept factorization when the autograd graph that needs it is freed."""

    __slots__ = ("factor_id",)

    def __init__(self, factor_id: torch.Tensor):
        self.factor_id = factor_id

    def release(self) -> None:
        if self.factor_id is not None:
            _ops.release_factor(self.factor_id)
            self.factor_id = None

    def __del__(self):
        try:
            self.release()
        except Exception:  # interpreter shutdown
            pass


@torch.library.register_fake("diffcloth::implicit_step")
def _implicit_step_fake(x, v, *args):
    return (torch.empty_like(x), torch.empty_like(v), x.new_empty((), dtype=torch.long),
            x.new_empty((4 + len(STEP_ENERGIES),)))


@torch.library.register_fake("diffcloth::implicit_step_backward")
def _implicit_step_backward_fake(grad_x_new, grad_v_new, v_new, *args):
    tensors = tuple(args[:_NUM_TENSORS])
    x = tensors[0]
    mask = args[-1]
    return [
        torch.empty_like(tensors[pos]) if want else x.new_empty((0,))
        for pos, want in zip(_DIFF_POSITION, mask, strict=True)
    ]


# The factor recording of this thread (recording_factors): (owners list, keep factors) or None.
_recording = threading.local()


@contextlib.contextmanager
def recording_factors(owners: list, keep: bool = True):
    """Inside (on this thread), each :func:`implicit_step` that autograd records appends the
    owner of its kept factor (the object whose release frees it, held by the step's backward)
    to ``owners``, in order; ``keep=False`` keeps no factor (each backward refactors unless
    :func:`hand_over_factors` gives it one). For recomputing steps in the backward
    (:mod:`diffcloth.checkpointing`)."""
    previous = getattr(_recording, "scope", None)
    _recording.scope = (owners, bool(keep))
    try:
        yield
    finally:
        _recording.scope = previous


def hand_over_factors(owners: list, recomputed: list) -> None:
    """Give the factors of ``recomputed`` (owners recorded in a recomputation of the steps of
    ``owners``, same order) to ``owners``, pair by pair: each original step's backward then
    uses the recomputed step's factor and frees it, and a factor nobody takes is freed now."""
    for owner, other in zip(owners, recomputed, strict=False):
        owner.release()  # a factor handed over before and not yet used (a partial backward)
        owner.factor_id, other.factor_id = other.factor_id, None
    for other in recomputed[len(owners):]:
        other.release()


def _setup_context(ctx, inputs, output):
    x_new, v_new, factor_id, _info = output
    ctx.save_for_backward(*inputs[:_NUM_TENSORS], v_new, factor_id)
    ctx.scalars = tuple(inputs[_NUM_TENSORS:_NUM_TENSORS + _NUM_SCALARS])
    ctx.monitor = _current_monitor()  # (GradientMonitor, step) of a Simulator's step
    ctx.factor = _FactorRef(factor_id) if type(factor_id) is torch.Tensor else None
    scope = getattr(_recording, "scope", None)
    if scope is not None and ctx.factor is not None:
        scope[0].append(ctx.factor)


def _input_gradients(mask, grads, num_inputs: int) -> list:
    """The backward's result for an op of ``num_inputs`` inputs: the gradient op's outputs
    ``grads`` (one per differentiable input) at their inputs' places where ``mask`` wanted
    them, None elsewhere."""
    result = [None] * num_inputs
    for pos, want, g in zip(_DIFF_POSITION, mask, grads, strict=True):
        if want:
            result[pos] = g
    return result


def _backward(ctx, grad_x_new, grad_v_new, _grad_factor, _grad_info):
    saved = ctx.saved_tensors
    tensors, v_new, factor_id = saved[:_NUM_TENSORS], saved[_NUM_TENSORS], saved[-1]
    x = tensors[0]
    if grad_x_new is None:
        grad_x_new = torch.zeros_like(x)
    if grad_v_new is None:
        grad_v_new = torch.zeros_like(x)
    mask = [bool(ctx.needs_input_grad[pos]) for pos in _DIFF_POSITION]
    grads = _ops.implicit_step_backward(grad_x_new, grad_v_new, v_new, *tensors, *ctx.scalars,
                                        factor_id, mask)
    if ctx.factor is not None:
        ctx.factor.release()  # a second backward (retain_graph) refactors
    result = _input_gradients(mask, grads, _NUM_TENSORS + _NUM_SCALARS + 1)
    if ctx.monitor is not None:  # the gradient passed to the step's start state
        monitor, step = ctx.monitor
        start = [g for g in result[:2] if g is not None]
        if start:
            monitor.record(step, float(torch.stack([g.norm() for g in start]).norm()))
    return tuple(result)


torch.library.register_autograd(
    "diffcloth::implicit_step", _backward, setup_context=_setup_context
)


# The step's energies, in the order of its report (StepReport).
STEP_ENERGIES = tuple(_ops.implicit_step_energies())


class StepReport(NamedTuple):
    """What :func:`implicit_step` reports with ``return_info=True``."""

    iterations: int  # Newton iterations taken (1: the linearized step)
    # relative residual reached: of the implicit Euler equations (Newton iterations of the
    # step), of the implicit contact's potential (its Newton iterations), -1: not computed
    residual: float
    factor_seconds: float  # the factorizations
    solve_seconds: float  # the solves with the factors
    assembly_seconds: dict  # per energy (STEP_ENERGIES): its assembly, summed over the step
    assembly_elements: dict  # per energy: the elements assembled (0: not needed, not run)
    contact_seconds: float = 0.0  # the implicit contact's own work (csrc/core/contact.h)
    contact_pairs: int = 0  # its proximity pairs, and those with friction
    contact_friction_pairs: int = 0


# Scalar inputs that may be left out: the linearized step alone, the implicit contact's penalty
# cubic throughout.
STEP_SCALAR_DEFAULTS = {"newton_iterations": 1, "newton_tol": 0.0, "repulsion_linear_depth": 0.0}


_STEP_NAMES = frozenset(STEP_TENSORS + STEP_SCALARS)
# each scalar's conversion to its schema type, in STEP_SCALARS' order
_SCALAR_TYPES = tuple(int if STEP_SCALAR_TYPES[k] == "int" else float for k in STEP_SCALARS)


def _step_scalars(inputs: dict) -> list:
    """The scalars of a step op from its keyword ``inputs``, in their schema types."""
    return [t(inputs[k]) for t, k in zip(_SCALAR_TYPES, STEP_SCALARS, strict=True)]


def _step_arguments(op: str, inputs: dict) -> tuple[list, list]:
    """The tensors and scalars of a step op from its keyword ``inputs`` (defaults filled in);
    ``TypeError`` naming the inputs missing and unknown."""
    inputs = {**STEP_SCALAR_DEFAULTS, **inputs}
    if inputs.keys() != _STEP_NAMES:
        missing = [k for k in STEP_TENSORS + STEP_SCALARS if k not in inputs]
        unknown = [k for k in inputs if k not in _STEP_NAMES]
        raise TypeError(f"{op}: missing inputs {missing}, unknown inputs {unknown}")
    return [inputs[k] for k in STEP_TENSORS], _step_scalars(inputs)


def _taped(args: list):
    """``(needs_grad, context)`` of a step op's call: whether an input needs a gradient, and
    the context to call it in (without a tape, below autograd: the kernel itself, not through
    the autograd formula's Python wrapper and its conversions of the arguments)."""
    needs = torch.is_grad_enabled() and any(
        a.requires_grad for a in args if isinstance(a, torch.Tensor))
    return needs, (contextlib.nullcontext() if needs else torch._C._AutoDispatchBelowAutograd())


def _implicit_step(keep_factor: bool | None, inputs: dict):
    """:func:`implicit_step`'s ``(x_new, v_new, info)``, ``info`` the op's report tensor."""
    args, scalars = _step_arguments("implicit_step", inputs)
    if keep_factor is None:
        keep_factor = True
    scope = getattr(_recording, "scope", None)
    if scope is not None and not scope[1]:
        keep_factor = False
    needs_grad, context = _taped(args)
    with context:
        x_new, v_new, _, info = _ops.implicit_step(*args, *scalars,
                                                   bool(keep_factor and needs_grad))
    return x_new, v_new, info


def implicit_step(*, keep_factor: bool | None = None, return_info: bool = False, **inputs):
    """One implicit Euler step; returns ``(x_new, v_new)``, both ``(n, 3)`` float64.

    Keyword arguments: every name of :data:`STEP_TENSORS` and :data:`STEP_SCALARS` (shapes and
    units in ``csrc/core/step_inputs.h``); ``newton_iterations`` (default 1: the linearized
    step) and ``newton_tol`` may be left out. ``keep_factor`` keeps the step's Cholesky factor
    for the backward (default: when autograd will need it); ``False`` trades that memory for a
    refactorization in the backward (inside :func:`recording_factors` with ``keep=False``:
    never kept). ``return_info`` adds a third result, a
    :class:`StepReport`: the Newton iterations taken, the relative residual reached (-1 for the
    linearized step) and where the time went. Without a tape (no grad mode, or no input
    requiring grad) the kernel is called below autograd, not through its autograd formula's
    Python wrapper.
    """
    x_new, v_new, info = _implicit_step(keep_factor, inputs)
    if return_info:
        return x_new, v_new, _step_report(info, _ops.implicit_step_last_seconds())
    return x_new, v_new


def _implicit_step_deferred(*, keep_factor: bool | None = None, **inputs):
    """:func:`implicit_step` with its report made when asked: ``(x_new, v_new, report)``,
    ``report()`` the :class:`StepReport` (a simulator's status reads it only when one of its
    fields is read). The report keeps no graph."""
    x_new, v_new, info = _implicit_step(keep_factor, inputs)
    seconds = _ops.implicit_step_last_seconds()  # this thread's, until its next step
    info = info.detach()  # kept with a state: it must not keep the step's graph alive
    return x_new, v_new, lambda: _step_report(info, seconds)


def _step_report(info: torch.Tensor, t: list) -> StepReport:
    """The :class:`StepReport` of a step's ``info`` output and its seconds ``t``."""
    r = info.tolist()
    seconds = dict(zip(STEP_ENERGIES, t[3:], strict=True))
    elements = {k: int(c) for k, c in zip(STEP_ENERGIES, r[4:], strict=True)}
    return StepReport(int(r[0]), r[1], t[0], t[1], seconds, elements, t[2], int(r[2]),
                      int(r[3]))


SOLVER_COUNTS = ("factorizations", "pcg_solves", "cg_iterations", "fallbacks", "pattern_builds")


def solver_totals(backward: bool = False) -> dict[str, int]:
    """This thread's totals of the implicit steps' linear solves so far (``backward``: of their
    backwards): factorizations, solves by the conjugate gradients with a recent factor
    (``ModelOptions(linear_solver="reuse")``), their iterations, those of them that did not
    converge and refactored, and the extended patterns built (proximity pairs outside the
    mesh's own pattern: a pattern and its analysis built anew, not one of the last few kept).
    The difference of two readings counts the steps between."""
    return dict(zip(SOLVER_COUNTS, _ops.implicit_step_solver_totals(bool(backward)), strict=True))


def implicit_step_profile(*, repeats: int = 10, **step_arguments) -> list[float]:
    """Seconds for the parts of one forward step: assembly, factorization, one solve."""
    step_arguments = {**STEP_SCALAR_DEFAULTS, **step_arguments}
    args = [step_arguments[k] for k in STEP_TENSORS]
    return _ops.implicit_step_profile(*args, *_step_scalars(step_arguments), int(repeats))


def proximity_pairs(x, geometry_x, faces, edges, edge_faces, face_area, vertex_area, edge_area,
                    repulsion_thickness: float, obstacles=None, self_pairs: bool = True,
                    absolute: bool = False, reuse_trees: bool = True, continuous: bool = False,
                    aliases=None):
    """ArcSim's proximity constraints at positions ``x`` (see ``csrc/core/proximity.h``).

    ``obstacles``: ``None`` or ``(obstacle_x (O, 3), faces (G, 3), edges (E_o, 2),
    edge_faces (E_o, 2))`` (edges as :func:`diffcloth.cloth_model.arcsim_edges` gives them),
    for the cloth-obstacle pairs, in which obstacle vertex ``j`` is ``n + j``. ``self_pairs``:
    the cloth-cloth pairs. ``absolute``: ArcSim's absolute threshold of degenerate pairs
    (``ModelOptions.degenerate_pairs``). ``reuse_trees``: the broad phase's trees kept from the
    previous call (refitted to the cloth's new positions, kept as they are for an obstacle that
    did not move); ``False`` builds them anew, for the same pairs. ``continuous``: the
    continuous rules (``ModelOptions(proximity_pairs="continuous")``, the default of the
    simulator): every vertex-face and edge-edge pair within ``2 r`` at its true distance
    (kinds 2, point-triangle, and 3, segment-segment), instead of ArcSim's closest pair per
    primitive and side (kinds 0 and 1). ``aliases``: ``None`` or ``(n,)`` int64, each cloth
    vertex's representative (``ClothModel.aliases``, a seam's collision aliases): pairs whose
    primitives share a representative are skipped, as pairs sharing a vertex are.

    Returns ``(verts (P, 4) int64, kind (P,) int64 (0 vertex-face, 1 edge-edge, 2
    point-triangle, 3 segment-segment), area (P,))``.
    Not differentiable: which pairs are close is a discrete choice.
    """
    if obstacles is None:
        ox = torch.zeros((0, 3), dtype=x.dtype)
        of = torch.zeros((0, 3), dtype=torch.long)
        oe = torch.zeros((0, 2), dtype=torch.long)
        oef = torch.zeros((0, 2), dtype=torch.long)
    else:
        ox, of, oe, oef = obstacles
    return _ops.proximity_pairs(x.detach(), geometry_x.detach(), faces, edges, edge_faces,
                                face_area, vertex_area, edge_area, ox.detach(), of, oe, oef,
                                float(repulsion_thickness), bool(self_pairs), bool(absolute),
                                bool(reuse_trees), bool(continuous), aliases)



@torch.library.register_fake("diffcloth::proximity_pairs")
def _proximity_pairs_fake(x, *args):
    # The number of pairs depends on the positions.
    count = torch.library.get_ctx().new_dynamic_size()
    return (x.new_empty((count, 4), dtype=torch.long), x.new_empty((count,), dtype=torch.long),
            x.new_empty((count,)))


@torch.library.register_fake("diffcloth::proximity_pairs_batch")
def _proximity_pairs_batch_fake(x, *args):
    b, count = x.shape[0], torch.library.get_ctx().new_dynamic_size()
    return (x.new_empty((b, count, 4), dtype=torch.long),
            x.new_empty((b, count), dtype=torch.long), x.new_empty((b, count)),
            x.new_empty((b,), dtype=torch.long))

def proximity_pairs_batch(x, geometry_x, faces, edges, edge_faces, face_area, vertex_area,
                          edge_area, repulsion_thickness: float, obstacles=None,
                          self_pairs: bool = True, absolute: bool = False,
                          reuse_trees: bool = True, continuous: bool = False, aliases=None):
    """:func:`proximity_pairs` of ``B`` scenes of one mesh in one call: ``x`` and
    ``geometry_x`` ``(B, n, 3)``, ``obstacles`` ``None`` or ``(obstacle_x (B, O, 3), faces,
    edges, edge_faces)``, ``aliases`` ``None`` or ``(B, n)`` (a row ``0, 1, ..., n - 1``: that
    scene has none); the mesh data and the options shared. The scenes run in parallel on
    torch's threads.

    Returns ``(verts (B, P, 4), kind (B, P), area (B, P), count (B,) int64, seconds (B,))``:
    scene ``b``'s rows ``[:count[b]]`` are what :func:`proximity_pairs` gives it, the rest
    zero padding (``P`` the most pairs of a scene); ``seconds`` each scene's search time.
    """
    if obstacles is None:
        ox = torch.zeros((x.shape[0] if x.dim() == 3 else 1, 0, 3), dtype=x.dtype)
        of = torch.zeros((0, 3), dtype=torch.long)
        oe = torch.zeros((0, 2), dtype=torch.long)
        oef = torch.zeros((0, 2), dtype=torch.long)
    else:
        ox, of, oe, oef = obstacles
    out = _ops.proximity_pairs_batch(x.detach(), geometry_x.detach(), faces, edges, edge_faces,
                                     face_area, vertex_area, edge_area, ox.detach(), of, oe, oef,
                                     float(repulsion_thickness), bool(self_pairs),
                                     bool(absolute), bool(reuse_trees), bool(continuous), aliases)
    seconds = torch.tensor(_ops.proximity_pairs_batch_last_seconds(), dtype=torch.float64)
    return (*out, seconds)

# --- the batched step ---------------------------------------------------------------------------
# The statuses of a scene in implicit_step_batch, by code (0: "ok").
BATCH_STATUSES = tuple(_ops.implicit_step_batch_statuses())
# The step's tensor inputs shared by the scenes of a batch (no batch dimension): the mesh data.
BATCH_SHARED = ("faces", "face_material", "dm_inv", "face_area", "hinges", "hinge_material",
                "hinge_data")


class BatchStepReport:
    """What :func:`implicit_step_batch` reports with ``return_info=True``: ``errors``, per
    scene what went wrong ("" where the step succeeded), and per scene its
    :class:`StepReport`, ``reports[b]`` or :meth:`report` (each made when first read)."""

    __slots__ = ("_info", "_reports", "_seconds", "errors")

    def __init__(self, info: torch.Tensor, seconds: list, errors: list):
        # detached: a report kept with a state must not keep the step's graph alive
        self._info, self._seconds, self.errors = info.detach(), seconds, errors
        self._reports = None

    def report(self, b: int) -> StepReport:
        """Scene ``b``'s :class:`StepReport`."""
        e = len(STEP_ENERGIES)
        r = self._info[b].tolist()
        t = self._seconds[b * (3 + e):(b + 1) * (3 + e)]
        return StepReport(
            int(r[0]), r[1], t[0], t[1], dict(zip(STEP_ENERGIES, t[3:], strict=True)),
            {k: int(c) for k, c in zip(STEP_ENERGIES, r[4:], strict=True)}, t[2], int(r[2]),
            int(r[3]))

    @property
    def reports(self) -> list:
        """Every scene's :class:`StepReport`."""
        if self._reports is None:
            self._reports = [self.report(b) for b in range(len(self.errors))]
        return self._reports


class _BatchFactorRef(_FactorRef):
    """Frees the kept factorizations of a batched step (a ``(B,)`` tensor of ids)."""

    __slots__ = ()

    def release(self) -> None:
        if self.factor_id is not None:
            for i in self.factor_id.tolist():
                if i >= 0:
                    _ops.release_factor(torch.tensor(i))
            self.factor_id = None


@torch.library.register_fake("diffcloth::implicit_step_batch")
def _implicit_step_batch_fake(x, v, *args):
    b = x.shape[0]
    return (torch.empty_like(x), torch.empty_like(v), x.new_empty((b,), dtype=torch.long),
            x.new_empty((b, 4 + len(STEP_ENERGIES))), x.new_empty((b,), dtype=torch.long))


# the gradients have the shapes of the (batched) inputs, as the single step's do
torch.library.register_fake("diffcloth::implicit_step_batch_backward")(
    _implicit_step_backward_fake)


def _setup_batch_context(ctx, inputs, output):
    _x_new, v_new, factor_ids, _info, _status = output
    count = inputs[_NUM_TENSORS + _NUM_SCALARS]
    ctx.save_for_backward(*inputs[:_NUM_TENSORS], v_new, count, factor_ids)
    ctx.scalars = tuple(inputs[_NUM_TENSORS:_NUM_TENSORS + _NUM_SCALARS])
    ctx.factor = _BatchFactorRef(factor_ids) if type(factor_ids) is torch.Tensor else None


def _batch_backward(ctx, grad_x_new, grad_v_new, *_grad_rest):
    saved = ctx.saved_tensors
    tensors, (v_new, count, factor_ids) = saved[:_NUM_TENSORS], saved[_NUM_TENSORS:]
    x = tensors[0]
    grad_x_new = torch.zeros_like(x) if grad_x_new is None else grad_x_new
    grad_v_new = torch.zeros_like(x) if grad_v_new is None else grad_v_new
    mask = [bool(ctx.needs_input_grad[pos]) for pos in _DIFF_POSITION]
    grads = _ops.implicit_step_batch_backward(grad_x_new, grad_v_new, v_new, *tensors,
                                              *ctx.scalars, count, factor_ids, mask)
    if ctx.factor is not None:
        ctx.factor.release()  # a second backward (retain_graph) refactors
    result = _input_gradients(mask, grads, _NUM_TENSORS + _NUM_SCALARS + 2)
    return tuple(result)


torch.library.register_autograd(
    "diffcloth::implicit_step_batch", _batch_backward, setup_context=_setup_batch_context
)


def implicit_step_batch(*, keep_factor: bool | None = None, return_info: bool = False,
                        proximity_count: torch.Tensor | None = None, **inputs):
    """The implicit step of ``B`` scenes of one mesh in one call; returns ``(x_new, v_new,
    status)``: ``(B, n, 3)`` float64 and a ``(B,)`` int64 tensor, each scene's code in
    :data:`BATCH_STATUSES` (0, ``"ok"``).

    Keyword arguments: those of :func:`implicit_step`, every tensor but the mesh data
    (:data:`BATCH_SHARED`, one for all scenes) with the batch size ``B`` first (``(B, n, 3)``
    states and forces, ``(B, M)`` densities, ``(B,)`` for a 0-dim value, ...); the scalars are
    shared. The proximity rows (``proximity_verts`` ``(B, P, 4)``, ``proximity_kind`` and
    ``proximity_stiffness`` ``(B, P)``) may be padded: ``proximity_count`` ``(B,)`` int64 says
    how many rows are each scene's own (default: all ``P``). The scenes run in parallel on
    torch's threads (``torch.set_num_threads``), each one's result bit for bit that of
    :func:`implicit_step` on one thread. A scene whose step fails (its matrix not positive
    definite, a non-finite result) does not fail the others: its status says so, its outputs
    are NaN and its gradients zero. Invalid inputs raise, naming the scene.

    ``return_info`` adds a fourth result, a :class:`BatchStepReport`: each scene's
    :class:`StepReport` and what went wrong in each.
    """
    args, scalars = _step_arguments("implicit_step_batch", inputs)
    if proximity_count is None:
        pv, b = inputs["proximity_verts"], inputs["x"].shape[0]
        proximity_count = torch.full((b,), pv.shape[1] if pv.dim() > 1 else 0,
                                     dtype=torch.long)
    needs_grad, context = _taped(args)
    keep = bool((True if keep_factor is None else keep_factor) and needs_grad)
    with context:
        x_new, v_new, _, info, status = _ops.implicit_step_batch(*args, *scalars,
                                                                 proximity_count, keep)
    if not return_info:
        return x_new, v_new, status
    return x_new, v_new, status, BatchStepReport(
        info, _ops.implicit_step_batch_last_seconds(), list(_ops.implicit_step_batch_errors()))
