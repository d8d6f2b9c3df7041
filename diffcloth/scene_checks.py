"""Checks of scene values shared by the Python API (the dataclasses of :mod:`diffcloth.scene`)
and the JSON reader (:mod:`diffcloth.scene_config`), so both reject the same input with the
same message. Each check takes the value and the name to report (``"wind.density"``,
``"cloths[0].transform.scale"`` ...) and returns the value in its stored form or raises
``ValueError``."""

from __future__ import annotations

import math
import numbers

import torch

from .tensors import DTYPE

__all__ = ["DISABLE_MODELED", "DISABLE_NAMES", "DISABLE_NOT_MODELED", "check_device",
           "check_disable", "check_nodes", "check_nonnegative", "check_rotate", "check_scale",
           "check_bending_table", "check_stretching_table", "check_vec3", "float_tensor"]

# ``Scene.disable`` names the simulator reads (case-insensitive): "collision" / "collisions"
# switch off collision handling, "proximity" the proximity repulsion.
DISABLE_MODELED = ("collision", "collisions", "proximity")
# ArcSim modules this simulator does not have (they are always off), so disabling them is
# accepted and changes nothing.
DISABLE_NOT_MODELED = ("plasticity", "popfilter", "remeshing", "separation", "strainlimiting")
DISABLE_NAMES = DISABLE_MODELED + DISABLE_NOT_MODELED


def check_device(t, name: str) -> None:
    """Raise ``ValueError`` naming ``name`` and the device when ``t`` is a tensor off the CPU."""
    if isinstance(t, torch.Tensor) and t.device.type != "cpu":
        raise ValueError(f"{name} must be a CPU tensor, got a tensor on {t.device}")


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def float_tensor(value, name: str, shape: tuple) -> torch.Tensor:
    """A float64 CPU tensor of ``shape`` (float64 tensors pass through as the same object);
    ``ValueError`` naming ``name`` otherwise."""
    check_device(value, name)
    if isinstance(value, bool) or (shape == () and isinstance(value, (str, bytes, type(None)))):
        raise ValueError(f"{name} must be a number, got {value!r}")
    kind = (str(value.dtype).replace("torch.", "") if isinstance(value, torch.Tensor)
            and not (value.is_floating_point() or value.is_complex()) else None)
    if kind is None and hasattr(value, "dtype") and getattr(value.dtype, "kind", "f") in "iub":
        kind = str(value.dtype)
    if kind is not None:  # a float32 tensor is converted; an integer one is a mistake
        raise ValueError(f"{name} must hold floating-point numbers, got a {kind} "
                         f"{'tensor' if isinstance(value, torch.Tensor) else 'array'}")
    try:
        t = torch.as_tensor(value, dtype=DTYPE)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{name} must be numbers of shape {shape}, got {value!r}") from e
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    return t


def check_vec3(value, name: str) -> torch.Tensor:
    """A finite ``(3,)`` float64 CPU tensor (a float64 tensor passes through as the same
    object, so ``requires_grad`` is kept)."""
    t = float_tensor(value, name, (3,))
    if not torch.isfinite(t.detach()).all():
        raise ValueError(f"{name} must be finite, got {t.detach().tolist()}")
    return t


def check_nonnegative(value, name: str) -> torch.Tensor:
    """A finite ``()`` float64 CPU tensor >= 0 (same object for a float64 tensor)."""
    t = float_tensor(value, name, ())
    v = float(t.detach())
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {v}")
    return t


def check_scale(value, name: str) -> float:
    """A uniform scale: a finite number > 0."""
    check_device(value, name)
    if isinstance(value, torch.Tensor) and value.dim() == 0 and value.is_floating_point():
        value = float(value)
    if not _is_real(value):
        raise ValueError(f"{name} must be one number (a uniform scale), got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be finite and > 0, got {v}")
    return v


def check_translate(value, name: str) -> tuple[float, float, float]:
    return tuple(float(c) for c in check_vec3(value, name).detach().tolist())


def check_rotate(value, name: str) -> tuple[float, float, float, float]:
    """ArcSim's ``[angle_degrees, axis_x, axis_y, axis_z]``: finite; a non-zero angle needs a
    non-zero axis."""
    t = float_tensor(value, name, (4,))
    r = tuple(float(c) for c in t.detach().tolist())
    if not all(math.isfinite(c) for c in r):
        raise ValueError(f"{name} must be finite, got {list(r)}")
    if r[0] != 0.0 and r[1] == r[2] == r[3] == 0.0:
        raise ValueError(f"{name} rotates by {r[0]} degrees about a zero axis {list(r[1:])}")
    return r


def check_nodes(nodes, name: str) -> list[int]:
    """Handle node indices: a non-empty list of distinct integers (Python or NumPy ints, or an
    integer tensor). Floats are rejected, also those holding whole numbers (``1.0``): node
    indices are integers. The range (0 to the cloth's vertex count) is checked where the mesh
    is known (the JSON reader, :class:`~diffcloth.Simulator`)."""
    check_device(nodes, name)
    if isinstance(nodes, torch.Tensor):
        if nodes.is_floating_point() or nodes.is_complex() or nodes.dtype == torch.bool:
            raise ValueError(f"{name} must hold integer vertex indices, got a "
                             f"{str(nodes.dtype).removeprefix('torch.')} tensor")
        if nodes.dim() != 1:
            raise ValueError(f"{name} must be 1-D, got shape {tuple(nodes.shape)}")
        nodes = nodes.tolist()
    elif hasattr(nodes, "tolist") and hasattr(nodes, "dtype"):  # a NumPy array
        if nodes.dtype.kind not in "iu":
            raise ValueError(f"{name} must hold integer vertex indices, got a {nodes.dtype} "
                             "array")
        nodes = nodes.tolist()
    if isinstance(nodes, (str, bytes)) or not hasattr(nodes, "__iter__"):
        raise ValueError(f"{name} must be a list of vertex indices, got {nodes!r}")
    nodes = list(nodes)
    if not nodes:
        raise ValueError(f"{name} must name at least one vertex, got an empty list")
    out, seen = [], set()
    for k, v in enumerate(nodes):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise ValueError(f"{name}[{k}] must be an integer vertex index, got {v!r}")
        v = int(v)
        if v in seen:
            raise ValueError(f"{name}[{k}]: vertex {v} appears twice")
        seen.add(v)
        out.append(v)
    return out


def check_disable(values, name: str = "disable") -> list[str]:
    """``Scene.disable``: a list of names from :data:`DISABLE_NAMES` (case-insensitive; one
    string is taken as a list of one). Returns the list as given."""
    if isinstance(values, str):
        values = [values]
    if not isinstance(values, (list, tuple)) or not all(isinstance(s, str) for s in values):
        raise ValueError(f"{name} must be a list of strings, got {values!r}")
    for k, s in enumerate(values):
        if s.lower() not in DISABLE_NAMES:
            raise ValueError(f"{name}[{k}]: unknown name {s!r} (known: "
                             f"{', '.join(DISABLE_NAMES)})")
    return list(values)


def check_parameter(value, param: str, name: str) -> torch.Tensor:
    """``value`` as the step's parameter ``param`` (a field of
    :class:`~diffcloth.state.Parameters` of a fixed shape: ``(3,)`` or ``()``, by the step's
    table), a float64 CPU tensor (same object for a float64 tensor) that keeps its rule in
    :data:`~diffcloth.validation.PARAMETER_RULES`; errors name ``name``."""
    shape = tuple(int(s) for s in ops.STEP_SHAPES[param].split(",") if s)
    rule = PARAMETER_RULES[param]
    if shape == () and rule == "nonnegative":
        return check_nonnegative(value, name)
    if shape == (3,) and rule == "finite":
        return check_vec3(value, name)
    t = float_tensor(value, name, shape)
    check_tensor_rule(t, rule, name)
    return t


# The table rules live with the step's other rules (diffcloth.validation).
from . import ops  # noqa: E402
from .validation import (  # noqa: E402
    PARAMETER_RULES,
    check_bending_table,
    check_stretching_table,
    check_tensor_rule,
)
