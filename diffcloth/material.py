"""Cloth materials: the data-driven model of Wang, Ramamoorthi, O'Brien (SIGGRAPH 2011).

A :class:`Material` holds an areal density, a 6x4 stretching table and a 3x5 bending table
as float64 tensors (set ``requires_grad`` on them to estimate materials), plus ArcSim's scalar
factors. The simulator reads :meth:`Material.effective_density`,
:meth:`Material.effective_stretching` and :meth:`Material.effective_bending`, which fold the
multipliers and ``thicken`` in.

Ten measured fabrics ship as presets (``diffcloth/presets/<name>.json``), see
:func:`list_presets` and :meth:`Material.preset`.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from .scene_checks import float_tensor

PRESET_DIR = Path(__file__).resolve().parent / "presets"

STRETCHING_SHAPE = (6, 4)
BENDING_SHAPE = (3, 5)

# Keys of an ArcSim material (data file or scene "materials" entry) that this simulator does
# not model: accepted, warned about, ignored.
ARCSIM_IGNORED_KEYS = frozenset(
    {"yield_curv", "weakening", "strain_limits", "plastic_stiffness", "plastic_yield"}
)
# Descriptive keys that carry no physics: accepted silently.
DESCRIPTIVE_KEYS = frozenset({"source", "description", "comment"})
_SCALAR_FIELDS = ("thicken", "damping", "density_mult", "stretching_mult", "bending_mult")
_FIELDS = ("density", "stretching", "bending", *_SCALAR_FIELDS, "name")

__all__ = ["Material", "list_presets"]


def read_json_object(path: Path, what: str) -> dict:
    """Read a JSON object from ``path``; errors name ``what`` (e.g. "scene file") and the path."""
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: '{path}'")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} '{path}' is not valid JSON: {e}") from e
    except RecursionError as e:
        raise ValueError(f"{what} '{path}' is nested too deeply to read (JSON arrays or "
                         "objects thousands of levels deep)") from e
    if not isinstance(data, dict):
        raise ValueError(f"{what} '{path}' must hold a JSON object, got {type(data).__name__}")
    return data


def _table(value, name: str, shape: tuple[int, ...]) -> torch.Tensor:
    """A finite float64 tensor of ``shape``; float64 tensors pass through unchanged (same
    object)."""
    t = float_tensor(value, name, shape)
    if not torch.isfinite(t.detach()).all():
        raise ValueError(f"{name} must be finite, got {t.detach().tolist()}")
    return t


# The scalar fields' ranges: (minimum, strict): thicken, density_mult and stretching_mult > 0
# (a cloth without mass or without in-plane stiffness), damping and bending_mult >= 0.
SCALAR_LIMITS = {"thicken": (0.0, True), "damping": (0.0, False), "density_mult": (0.0, True),
                 "stretching_mult": (0.0, True), "bending_mult": (0.0, False)}


def check_scalar(value, field_name: str, name: str | None = None) -> float:
    """The material scalar ``field_name`` checked against SCALAR_LIMITS; errors say ``name``
    (default: the field's name)."""
    minimum, strict = SCALAR_LIMITS[field_name]
    return _scalar(value, name or field_name, minimum, strict)


def _scalar(value, name: str, minimum: float, strict: bool) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a number, got {value!r}") from e
    ok = math.isfinite(v) and (v > minimum if strict else v >= minimum)
    if not ok:
        rel = ">" if strict else ">="
        raise ValueError(f"{name} must be finite and {rel} {minimum}, got {v}")
    return v


@dataclass(eq=False)
class Material:
    """A cloth material (Wang 2011 tables in ArcSim's layout).

    Attributes:
        density: ``()`` float64 tensor, areal density in kg/m^2 (> 0).
        stretching: ``(6, 4)`` float64 tensor, N/m. Row 0 is the zero-strain sample, rows 1-5
            the samples at strain 1/6 for stretch directions 0, 22.5, 45, 67.5, 90 degrees;
            columns c11, c12, c22, c33.
        bending: ``(3, 5)`` float64 tensor, N m. Rows are bend directions 0, 45, 90 degrees,
            columns curvatures 0, 10, 20, 30, 40 1/m.
        thicken: float > 0 (default 1); multiplies density, stretching and bending.
        damping: float >= 0, stiffness-proportional damping coefficient in seconds (default 0).
        density_mult, stretching_mult, bending_mult: floats (default 1) multiplying the
            respective quantity (density_mult and stretching_mult > 0, bending_mult >= 0).
        name: optional label.

    Tensors given as float64 tensors are stored as the same objects, so ``requires_grad`` set
    by the caller (before or after construction) is kept; other inputs are converted.
    """

    density: torch.Tensor
    stretching: torch.Tensor
    bending: torch.Tensor
    thicken: float = 1.0
    damping: float = 0.0
    density_mult: float = 1.0
    stretching_mult: float = 1.0
    bending_mult: float = 1.0
    name: str | None = None

    def __post_init__(self):
        self.density = _table(self.density, "density", ())
        if not float(self.density.detach()) > 0:
            raise ValueError(f"density must be > 0 kg/m^2, got {float(self.density.detach())}")
        self.stretching = _table(self.stretching, "stretching", STRETCHING_SHAPE)
        self.bending = _table(self.bending, "bending", BENDING_SHAPE)
        for name in SCALAR_LIMITS:
            setattr(self, name, check_scalar(getattr(self, name), name))
        if self.name is not None and not isinstance(self.name, str):
            raise ValueError(f"name must be a str or None, got {type(self.name).__name__}")

    # --- what the simulator uses ---------------------------------------------------------------

    def effective_density(self) -> torch.Tensor:
        """``()`` float64, kg/m^2: ``density * density_mult * thicken``."""
        return self.density * (self.density_mult * self.thicken)

    def effective_stretching(self) -> torch.Tensor:
        """``(6, 4)`` float64, N/m: ``stretching * stretching_mult * thicken``."""
        return self.stretching * (self.stretching_mult * self.thicken)

    def effective_bending(self) -> torch.Tensor:
        """``(3, 5)`` float64, N m: ``bending * bending_mult * thicken``."""
        return self.bending * (self.bending_mult * self.thicken)

    # --- construction --------------------------------------------------------------------------

    @classmethod
    def from_json(cls, path_or_dict, **overrides) -> Material:
        """Read an ArcSim material (JSON file path or already-parsed dict).

        Required keys: ``density`` (kg/m^2), ``stretching`` (6x4, N/m), ``bending`` (3x5, N m).
        Optional: ``damping``, ``thicken``, ``density_mult``, ``stretching_mult``,
        ``bending_mult``, ``name``. ``source``/``description``/``comment`` are ignored;
        ArcSim keys this simulator does not model (``yield_curv``, ``weakening``,
        ``strain_limits``, ``plastic_stiffness``, ``plastic_yield``) are ignored with a warning.
        ``overrides`` (any field name) replace values from the file. A file's name (without
        ``.json``) is the default ``name``.

        Raises:
            FileNotFoundError: the file does not exist.
            ValueError: invalid JSON, a missing or unknown key, a wrong shape or value.
        """
        where = "material"
        default_name = None
        if isinstance(path_or_dict, Mapping):
            data = dict(path_or_dict)
        elif isinstance(path_or_dict, (str, Path)):
            path = Path(path_or_dict)
            data = read_json_object(path, "material file")
            where = f"material file '{path}'"
            default_name = path.stem
        else:
            raise TypeError(
                f"path_or_dict must be a path or a dict, got {type(path_or_dict).__name__}"
            )
        known = set(_FIELDS)
        ignored = sorted(k for k in data if k in ARCSIM_IGNORED_KEYS)
        unknown = sorted(k for k in data if k not in known | ARCSIM_IGNORED_KEYS | DESCRIPTIVE_KEYS)
        if unknown:
            raise ValueError(
                f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})"
            )
        if ignored:
            warnings.warn(
                f"{where}: ignoring ArcSim material keys this simulator does not model: "
                f"{', '.join(ignored)}",
                stacklevel=2,
            )
        bad = sorted(k for k in overrides if k not in known)
        if bad:
            raise ValueError(f"unknown material override {bad[0]!r} (known: {', '.join(_FIELDS)})")
        fields = {k: v for k, v in data.items() if k in known}
        fields.update(overrides)
        for key in ("density", "stretching", "bending"):
            if key not in fields:
                raise ValueError(f"{where}: missing key {key!r}")
        fields.setdefault("name", default_name)
        try:
            return cls(**fields)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from e

    @classmethod
    def preset(cls, name: str, **overrides) -> Material:
        """One of the ten measured fabrics of Wang 2011 (see :func:`list_presets`).

        ``overrides`` are passed to :meth:`from_json`. Raises ValueError for an unknown name,
        listing the available ones.
        """
        available = list_presets()
        if name not in available:
            raise ValueError(f"unknown material preset {name!r}; available: {', '.join(available)}")
        return cls.from_json(PRESET_DIR / f"{name}.json", **{"name": name, **overrides})

    @classmethod
    def mean(cls, materials: Sequence[Material]) -> Material:
        """The element-wise mean of ``materials`` (all fields, differentiable in the tensors).

        Raises ValueError for an empty sequence.
        """
        materials = list(materials)
        if not materials:
            raise ValueError("materials must be a non-empty sequence, got an empty one")
        for i, m in enumerate(materials):
            if not isinstance(m, Material):
                raise TypeError(f"materials[{i}] must be a Material, got {type(m).__name__}")

        def avg(attr):
            return torch.stack([getattr(m, attr) for m in materials]).mean(dim=0)

        scalars = {
            k: sum(getattr(m, k) for m in materials) / len(materials) for k in _SCALAR_FIELDS
        }
        return cls(
            density=avg("density"),
            stretching=avg("stretching"),
            bending=avg("bending"),
            name="mean",
            **scalars,
        )

    # --- conversion ----------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """A JSON-serializable dict (plain floats and lists) that :meth:`from_json` reads back."""
        return {
            "name": self.name,
            "density": float(self.density.detach()),
            "stretching": self.stretching.detach().cpu().tolist(),
            "bending": self.bending.detach().cpu().tolist(),
            **{k: getattr(self, k) for k in _SCALAR_FIELDS},
        }

    def clone(self, requires_grad: bool = False) -> Material:
        """A copy with detached, cloned tensors; ``requires_grad`` set on all three if asked."""

        def c(t):
            return t.detach().clone().requires_grad_(requires_grad)

        return Material(
            density=c(self.density),
            stretching=c(self.stretching),
            bending=c(self.bending),
            name=self.name,
            **{k: getattr(self, k) for k in _SCALAR_FIELDS},
        )

    def parameters(self) -> list[torch.Tensor]:
        """``[density, stretching, bending]``, e.g. for a ``torch.optim`` optimizer."""
        return [self.density, self.stretching, self.bending]


def list_presets() -> list[str]:
    """Sorted names of the bundled material presets (files ``diffcloth/presets/*.json``)."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.json"))
