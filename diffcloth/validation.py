"""The rules of the step's values, in one place.

Every door into the step checks its values with these rules before any work: the scene's
dataclasses and the JSON reader (:mod:`diffcloth.scene`, :mod:`diffcloth.scene_config`),
:class:`~diffcloth.state.Parameters` (``check``), :class:`~diffcloth.state.State`,
:class:`~diffcloth.scene.Motion`, :class:`~diffcloth.nn.ClothRollout` and the environments.
A broken rule is a ``ValueError`` (``TypeError`` for a value of the wrong kind) naming the
field and the problem; the step's own checks in the C++ op stay as the last guard.

:data:`PARAMETER_RULES` is the table of the step's differentiable inputs (the fields of
:class:`~diffcloth.state.Parameters`, the controls and the state): each input's check in the
step's table (:data:`diffcloth.ops.STEP_CHECKS`), the material tables' rules added:

* ``"finite"``: every entry finite;
* ``"nonnegative"``: finite and >= 0;
* ``"positive"``: finite and > 0;
* ``"stretching table"``: finite, ``c11 > 0`` and ``c22 > 0`` at every row, ``c33 > 0`` at row
  0, and definite: ``c12 <= 1.01 sqrt(c11 c22)`` at every row (:func:`check_stretching_table`);
* ``"bending table"``: finite and >= 0.

Times (a state's ``time``, keyframe times) are finite; a motion's keyframes are strictly
increasing in time (:func:`check_keyframes`).
"""

from __future__ import annotations

import math
import numbers
import warnings

import numpy as np
import torch

from . import ops

__all__ = ["PARAMETER_RULES", "check_action", "check_keyframes", "check_parameter_values",
           "check_stretching_table", "check_bending_table", "check_tensor_rule", "check_time",
           "parameter_values_hold", "warn_thick_contact"]

# The rule of each differentiable input of the step: its check in the step's table
# (csrc/core/step_inputs.h, diffcloth.ops.STEP_CHECKS), and the material tables' own rules.
_TABLE_RULES = {"Finite": "finite", "Positive": "positive", "NonNegative": "nonnegative"}
PARAMETER_RULES = {name: _TABLE_RULES[ops.STEP_CHECKS[name]] for name in ops.STEP_DIFFERENTIABLE}
PARAMETER_RULES.update({"stretching": "stretching table", "bending": "bending table"})

_UNITS = {"density": " kg/m^2"}


def _fmt(v: float) -> str:
    return f"{v:.6g}"


# The largest c12 / sqrt(c11 c22) a stretching table may have at a row: definiteness, with the
# 1% of a measurement (navy-sparkle-sweat has 1.0064 at row 2). On the 16x16 hanging cloth a
# table with 1.05 at every row already breaks the first step's factorization.
MAX_COUPLING = 1.01


def check_stretching_table(table: torch.Tensor, name: str) -> None:
    """A measured stretching table (rows of ``(c11, c12, c22, c33)``, row 0 the zero-strain
    sample, rows 1-5 the samples at strain 1/6 for five directions): finite, ``c11 > 0`` and
    ``c22 > 0`` at every row, ``c33 > 0`` at row 0, and ``c12 <= sqrt(c11 c22)`` at every row
    (within :data:`MAX_COUPLING`, the 1% of a measurement).

    The last rule is the definiteness of the stretching stiffness, by the model and whatever
    the mesh: the stiffness ``k = 2 max(0, T)`` is read from the table at the face's strain by
    interpolating the rows (weights >= 0) and clamping each column at 0, so a negative ``c12``
    gives ``k1 = 0`` and the 2x2 stiffness ``[[k0, k1], [k1, k2]]`` is positive semidefinite
    at every strain exactly when it is at every row (the rows are the strains it is read at
    the sampled strain; between them the clamped interpolation stays within the rows' convex
    hull). A table with ``c12 > sqrt(c11 c22)`` at some row makes the stretching energy
    indefinite at that strain: the step matrix breaks on a fine mesh, and on a coarse one (its
    mass hiding the indefinite stiffness) the cloth blows up. Measured fabrics have a negative
    ``c12`` of any size (navy-sparkle-sweat: ``-3.1 sqrt(c11 c22)`` at row 0) and a positive
    one up to ``1.0064 sqrt(c11 c22)`` (navy-sparkle-sweat, row 2); ``c33 < 0`` at strained
    rows is clamped the same way and allowed."""
    t = table.detach()
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    for r, (c11, c12, c22, c33) in enumerate(t.tolist()):
        for col, v in (("c11", c11), ("c22", c22)) + ((("c33", c33),) if r == 0 else ()):
            if not v > 0:
                raise ValueError(f"{name} row {r}: {col} must be > 0, got {v}")
        bound = math.sqrt(c11 * c22)
        if c12 > MAX_COUPLING * bound:
            raise ValueError(f"{name} row {r}: c12 = {c12:.4g} exceeds sqrt(c11 c22) = "
                             f"{bound:.4g} ({c12 / bound:.3g} times, more than "
                             f"{MAX_COUPLING:g}): the stretching stiffness is indefinite "
                             "(k1^2 > k0 k2) at this row's strain (a negative c12 is allowed, a "
                             f"positive one up to {MAX_COUPLING:g} sqrt(c11 c22))")


def check_bending_table(table: torch.Tensor, name: str) -> None:
    """Every entry of a bending table is finite and >= 0."""
    t = table.detach()
    for r, row in enumerate(t.tolist()):
        for c, v in enumerate(row):
            if not v >= 0 or v == math.inf:
                raise ValueError(f"{name} row {r}, column {c} must be >= 0, got {v}")


def check_tensor_rule(t: torch.Tensor, rule: str, name: str) -> None:
    """``t`` (a tensor of any shape) against one of the rules of :data:`PARAMETER_RULES`.
    Tables get a leading dimension of one per cloth (``(M, 6, 4)``): each is checked, its
    error naming ``name[i]``."""
    d = t.detach()
    if rule in ("stretching table", "bending table"):
        check = check_stretching_table if rule == "stretching table" else check_bending_table
        tables = d.reshape(-1, *d.shape[-2:]) if d.dim() >= 2 else d
        if d.dim() == 2:
            check(d, name)
        else:
            for i, tab in enumerate(tables):
                check(tab, f"{name}[{i}]")
        return
    if not torch.isfinite(d).all():
        raise ValueError(f"{name} must be finite, got {d.tolist()}")
    if rule == "finite":
        return
    bad = (d <= 0) if rule == "positive" else (d < 0)
    if bool(bad.any()):
        rel = "> 0" if rule == "positive" else ">= 0"
        flat = d.reshape(-1)
        k = int(bad.reshape(-1).nonzero()[0])
        where = f"{name}[{k}]" if d.dim() > 0 else name
        unit = _UNITS.get(name.rsplit(".", 1)[-1], "")
        raise ValueError(f"{where} must be finite and {rel}{unit}, got {_fmt(float(flat[k]))}")


# parameter_values_hold's rule for the tables' entries (the stretching rules are checked apart)
_TABLES_AS_VALUES = {"stretching table": "finite", "bending table": "nonnegative"}


def parameter_values_hold(values: dict) -> bool:
    """Whether every value of ``values`` (``{field: tensor}``) is finite and holds its rule in
    :data:`PARAMETER_RULES` but the stretching tables' own (``"finite"`` for a field without
    one), in three tensor operations instead of a few per field; the tables' rules are left to
    :func:`check_stretching_table`. The fast path of :meth:`diffcloth.state.Parameters.check`:
    on ``False`` the per-field checks find and name the first broken rule."""
    groups: dict = {"finite": [], "positive": [], "nonnegative": []}
    for name, t in values.items():
        if t is not None:
            rule = PARAMETER_RULES.get(name, "finite")
            groups[_TABLES_AS_VALUES.get(rule, rule)].append(t.detach().reshape(-1))
    ok = True
    for rule, parts in groups.items():
        if not parts:
            continue
        v = torch.cat(parts)
        if rule == "finite":
            ok = ok and bool(torch.isfinite(v).all())
        else:  # NaN fails both comparisons; +inf fails the second
            low = (v > 0) if rule == "positive" else (v >= 0)
            ok = ok and bool((low & (v < math.inf)).all())
    return ok


def check_parameter_values(values: dict, prefix: str = "params.") -> None:
    """Each value of ``values`` (``{field: tensor}``, the fields of
    :class:`~diffcloth.state.Parameters`) against its rule in :data:`PARAMETER_RULES`; the
    error names ``prefix + field``."""
    for name, t in values.items():
        rule = PARAMETER_RULES.get(name)
        if rule is not None and t is not None:
            check_tensor_rule(t, rule, prefix + name)


def check_time(value, name: str) -> float:
    """A time in seconds: a real number (a Python or NumPy number, or a one-element tensor),
    finite. Returns it as a float."""
    if isinstance(value, torch.Tensor):
        if value.numel() != 1 or not (value.is_floating_point() or value.dtype in (
                torch.int64, torch.int32)):
            raise TypeError(f"{name} must be a number (seconds), got a tensor of shape "
                            f"{tuple(value.shape)} and dtype {value.dtype}")
        v = float(value.detach())
    elif isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number (seconds), got {value!r}")
    else:
        v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def check_keyframes(keyframes, name: str = "motion.keyframes", transform_type=None) -> list:
    """A motion's keyframes: a list of ``(time, transform)`` pairs, the times finite and
    strictly increasing (the JSON reader sorts a file's keyframes first; two at the same time
    would make the motion jump). Returns the list with the times as floats."""
    if isinstance(keyframes, (str, bytes)) or not hasattr(keyframes, "__iter__"):
        raise TypeError(f"{name} must be a list of (time, Transform) pairs, got "
                        f"{type(keyframes).__name__}")
    out = []
    for k, kf in enumerate(keyframes):
        if not isinstance(kf, (tuple, list)) or len(kf) != 2:
            raise TypeError(f"{name}[{k}] must be a (time, Transform) pair, got {kf!r}")
        t = check_time(kf[0], f"{name}[{k}] time")
        if transform_type is not None and not isinstance(kf[1], transform_type):
            raise TypeError(f"{name}[{k}] transform must be a Transform, got "
                            f"{type(kf[1]).__name__}")
        if out and not t > out[-1][0]:
            prev = out[-1][0]
            problem = ("two keyframes at the same time (the motion would jump)" if t == prev
                       else "the keyframes are not sorted by time")
            raise ValueError(f"{name}[{k}]: {problem}: time {t} after {prev}; keyframes must be "
                             "strictly increasing in time")
        out.append((t, kf[1]))
    return out


def warn_thick_contact(scene, stacklevel: int = 3) -> None:
    """A ``UserWarning`` when the proximity repulsion's thickness
    (``magic.repulsion_thickness``) or the collision thickness
    (``magic.projection_thickness``) exceeds a cloth's size (the largest extent of its
    bounding box) or its cells (its shortest edge): the
    repulsion then pushes on vertices of the same cell or across the cloth and throws resting
    cloth. Checked when the scene handles contact (obstacles or self-collision, not
    disabled)."""
    disabled = {d.lower() for d in scene.disable}
    if {"collision", "collisions"} & disabled or "proximity" in disabled:
        return
    if not (scene.obstacles or scene.self_collision) or not scene.proximity:
        return
    magic = scene.magic
    for name in ("repulsion_thickness", "projection_thickness"):
        value = float(getattr(magic, name))
        for i, c in enumerate(scene.cloths):
            x = c.mesh.vertices.detach() * c.transform.scale
            size = float((x.max(0).values - x.min(0).values).max())
            e = c.mesh.edges
            shortest = float((x[e[:, 0]] - x[e[:, 1]]).norm(dim=1).min()) if len(e) else size
            what = None
            if value > size:
                what = f"the size of cloth {i} ({size:g} m)"
            elif value > shortest:
                what = f"the shortest edge of cloth {i} ({shortest:g} m), its cells"
            if what:
                warnings.warn(f"magic.{name} = {value:g} m exceeds {what}: the contact "
                              "forces act across the cloth's cells and throw resting cloth; "
                              "expected a thickness well below the cells (ArcSim's default "
                              "repulsion_thickness: 1e-3 m)", UserWarning, stacklevel=stacklevel)
                return


def check_action(action, shape: tuple[int, ...], what: str = "") -> np.ndarray:
    """An environment's action: numbers that reshape to ``shape`` (``(4, 3)``: given flat,
    ``(12,)``, or as ``shape``), finite. Returns them as a float64 array of ``shape``;
    ``ValueError`` naming the expected shape otherwise."""
    size = int(np.prod(shape))
    expected = f"({size},) or {shape}" + (f" ({what})" if what else "")
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"action must be numbers of shape {expected}, got {action!r}") from e
    if a.shape not in ((size,), tuple(shape)):
        raise ValueError(f"action must have shape {expected}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"action must be finite, got {a.reshape(-1).tolist()}")
    return a.reshape(shape)
