"""The scene reader: ArcSim JSON scene files (and dicts of the same form) to a :class:`Scene`."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from . import ops
from . import scene_checks as checks
from .material import Material, check_scalar, list_presets, read_json_object
from .mesh import MeshError
from .mesh_io import load_obj
from .scene import Cloth, Handle, Magic, ModelOptions, Motion, Obstacle, Scene, Transform, Wind
from .tensors import DTYPE

__all__ = ["CONVENTIONS", "load_scene"]

# ArcSim keys this simulator does not model, per place: accepted with a warning, ignored.
_ARCSIM_IGNORED = {
    "scene": {"morphs", "obs_motions", "remeshing", "strain_limits",
              "plasticity", "popfilter"},
    "cloth": {"remeshing", "strain_limits", "yield_curv", "weakening", "plasticity", "morphs"},
    "material": {"strain_limits", "yield_curv", "weakening", "plastic_stiffness",
                 "plastic_yield", "plasticity"},
    "handle": {"fade_time", "label"},
    "obstacle": {"start_time", "end_time", "slide"},
    "keyframe": {"velocity"},
    "magic": {"edge_flip_threshold", "rib_stiffening", "combine_tensors", "preserve_creases",
              "fixed_high_res_mesh", "tearing", "separation_step", "relative_aniso",
              "popfilter"},
}
_KNOWN = {
    "scene": {"frame_time", "frame_steps", "end_time", "end_frame", "cloths", "handles",
              "motions", "gravity", "wind", "magic", "obstacles", "disable", "description",
              "comment", "friction", "obs_friction"},
    "cloth": {"mesh", "transform", "materials", "velocity"},
    "material": {"data", "density_mult", "stretching_mult", "bending_mult", "thicken",
                 "damping"},
    "handle": {"nodes", "cloth", "start_time", "end_time", "motion", "type"},
    "obstacle": {"mesh", "transform", "motion"},
    "keyframe": {"time", "transform"},
    "transform": {"translate", "rotate", "scale"},
    "wind": {f.name for f in dataclasses.fields(Wind)},
    "magic": {f.name for f in dataclasses.fields(Magic)},
}


def _check_keys(entry, kind: str, where: str) -> None:
    """Raise for keys unknown to ArcSim and this reader; warn for ArcSim keys we ignore."""
    if not isinstance(entry, Mapping):
        raise ValueError(f"{where}: expected a JSON object, got {type(entry).__name__}")
    ignored_set = _ARCSIM_IGNORED.get(kind, set())
    known = _KNOWN[kind]
    for key in entry:
        if key not in known and key not in ignored_set:
            raise ValueError(
                f"{where}: unknown key {key!r} (expected one of {', '.join(sorted(known))})"
            )
    ignored = sorted(k for k in entry if k in ignored_set)
    if ignored:
        warnings.warn(
            f"{where}: ignoring ArcSim keys this simulator does not model: {', '.join(ignored)}",
            stacklevel=3,
        )


def _number(value, where: str, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where}: expected a number, got {value!r}")
    v = float(value)
    if math.isnan(v):
        raise ValueError(f"{where}: expected a number, got {value!r}")
    if minimum is not None and v < minimum:
        raise ValueError(f"{where}: expected a number >= {minimum}, got {value!r}")
    return v


def _floats(value, n: int, where: str, finite: bool = True) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ValueError(f"{where}: expected a list of {n} numbers, got {value!r}")
    out = tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(value))
    if finite and not all(math.isfinite(v) for v in out):
        raise ValueError(f"{where}: expected finite numbers, got {value!r}")
    return out


def _parse_velocity(value, n: int, where: str) -> torch.Tensor:
    """A cloth's initial velocity: ``[vx, vy, vz]`` (every node) or ``n`` such lists, finite
    numbers; ``(n, 3)`` float64."""
    def is_vec3(v):
        return (isinstance(v, list) and len(v) == 3
                and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v))

    rows = value if isinstance(value, list) and value and isinstance(value[0], list) else [value]
    if not all(is_vec3(r) for r in rows):
        text = repr(value)
        raise ValueError(f"{where}: expected a list of 3 numbers or {n} such lists (one per "
                         f"vertex), got {text if len(text) < 80 else text[:77] + '...'}")
    if rows is value and len(rows) != n:
        raise ValueError(f"{where}: expected one [vx, vy, vz] or {n} of them (one per vertex), "
                         f"got {len(rows)}")
    t = torch.tensor(rows, dtype=DTYPE).expand(n, 3).clone()
    if not torch.isfinite(t).all():
        raise ValueError(f"{where}: expected finite numbers, got NaN or Inf")
    return t


def _parse_transform(entry, where: str) -> Transform:
    if entry is None:
        return Transform()
    _check_keys(entry, "transform", where)
    kw = {}
    for key, n, check in (("translate", 3, checks.check_translate),
                          ("rotate", 4, checks.check_rotate)):
        if key in entry:
            w = f"{where}.{key}"
            kw[key] = check(_floats(entry[key], n, w, finite=False), w)
    if "scale" in entry:
        kw["scale"] = checks.check_scale(entry["scale"], f"{where}.scale")
    return Transform(**kw)


def _parse_motion(entry, where: str) -> Motion:
    if not isinstance(entry, list):
        raise ValueError(f"{where}: expected a list of keyframes, got {type(entry).__name__}")
    frames = []
    for k, kf in enumerate(entry):
        w = f"{where}[{k}]"
        _check_keys(kf, "keyframe", w)
        if "time" not in kf:
            raise ValueError(f"{w}: missing key 'time'")
        frames.append((_number(kf["time"], f"{w}.time"),
                       _parse_transform(kf.get("transform"), f"{w}.transform")))
    frames.sort(key=lambda f: f[0])
    for (t0, _), (t1, _) in zip(frames, frames[1:]):
        if t1 == t0:
            raise ValueError(f"{where}: two keyframes at the same time {t0}")
    return Motion(keyframes=frames)


def _motion_ref(entry, motions: list[Motion], where: str) -> Motion | None:
    if "motion" not in entry or entry["motion"] is None:
        return None
    m = entry["motion"]
    if isinstance(m, list):  # an inline list of keyframes
        return _parse_motion(m, f"{where}.motion")
    if isinstance(m, bool) or not isinstance(m, int) or not 0 <= m < len(motions):
        raise ValueError(
            f"{where}.motion: expected an index into motions (0..{len(motions) - 1}), got {m!r}"
        )
    return motions[m]


def _resolve_file(name, base: Path, what: str, where: str) -> Path:
    if not isinstance(name, str):
        raise ValueError(f"{where}: expected a file path (string), got {name!r}")
    path = Path(name)
    if not path.is_absolute():
        path = base / path
    if path.is_dir():
        raise IsADirectoryError(f"{where}: {what} file '{name}' is a directory ('{path}'), "
                                f"expected a file")
    if not path.is_file():
        raise FileNotFoundError(f"{where}: {what} file '{name}' not found (looked for '{path}')")
    return path


def _load_mesh(entry, base: Path, where: str):
    if "mesh" not in entry:
        raise ValueError(f"{where}: missing key 'mesh'")
    path = _resolve_file(entry["mesh"], base, "mesh", f"{where}.mesh")
    try:
        return load_obj(path)
    except MeshError as e:
        raise MeshError(f"{where}.mesh '{path}': {e}") from e
    except OSError as e:  # unreadable (a disk error, no permission): the entry and the path
        raise type(e)(f"{where}.mesh: {e}") from e


# The paper's modified ArcSim scales the tables of a material file in its loader (conf.cpp,
# load_material_data) before the scene's multipliers apply.
_PAPER_SCALE = {"stretching": 1e3, "bending": 1e-4}
# Peak entries of the effective tables that measured fabrics can have: Wang et al.'s ten span
# 170-2200 N/m and 3.6e-5-3.0e-4 N m, times thicken. A conf read in the wrong convention lands
# a factor 1e3 (stretching) or 1e4 (bending) outside.
_PLAUSIBLE = {"stretching": (10.0, 1e5, "N/m"), "bending": (1e-6, 5e-2, "N m")}
CONVENTIONS = ("arcsim", "paper")


def _check_units(material: Material, convention: str, where: str) -> None:
    for name, (lo, hi, unit) in _PLAUSIBLE.items():
        peak = float(getattr(material, f"effective_{name}")().detach().abs().max())
        if lo <= peak <= hi:
            continue
        other = "paper" if convention == "arcsim" else "arcsim"
        scale = _PAPER_SCALE[name] if other == "paper" else 1.0 / _PAPER_SCALE[name]
        hint = (f"; read with convention={other!r} it would be {peak * scale:.3g} {unit}, which "
                "is in range" if lo <= peak * scale <= hi else "")
        raise ValueError(
            f"{where}: the effective {name} table peaks at {peak:.3g} {unit}, outside the "
            f"range of measured fabrics ({lo:g} to {hi:g} {unit}) when read with "
            f"convention={convention!r}{hint}. The paper's confs (stretching_mult 1e-3, "
            "bending_mult 1e4) need convention='paper'; pass check_units=False to load an "
            "unusual material anyway")


def _parse_material(entry, base: Path, materials_dir, where: str,
                    convention: str = "arcsim") -> Material:
    _check_keys(entry, "material", where)
    if "data" not in entry:
        raise ValueError(f"{where}: missing key 'data' (a material file, preset name or dict)")
    data = entry["data"]
    overrides = {}
    for key in ("density_mult", "stretching_mult", "bending_mult", "thicken", "damping"):
        if key in entry:
            # checked here, so that the error names the scene's entry, not the material file
            overrides[key] = check_scalar(_number(entry[key], f"{where}.{key}"), key,
                                          f"{where}.{key}")
    if convention == "paper":
        for name, scale in _PAPER_SCALE.items():
            overrides[f"{name}_mult"] = overrides.get(f"{name}_mult", 1.0) * scale
    try:
        if isinstance(data, Mapping):
            return Material.from_json(data, **overrides)
        if not isinstance(data, str):
            raise ValueError(f"{where}.data: expected a path, preset name or dict, got {data!r}")
        tried = []
        p = Path(data)
        candidates = [p] if p.is_absolute() else [base / p]
        if materials_dir is not None and not p.is_absolute():
            candidates += [Path(materials_dir) / p, Path(materials_dir) / p.name]
        for c in candidates:
            tried.append(str(c))
            if c.is_file():
                return Material.from_json(c, **overrides)
        presets = list_presets()
        stem = p.stem if p.suffix == ".json" else data
        if stem in presets:
            return Material.preset(stem, **overrides)
    except ValueError as e:
        if str(e).startswith(where):
            raise
        raise ValueError(f"{where}: {e}") from e
    raise FileNotFoundError(
        f"{where}.data: material file '{data}' not found (looked for "
        f"{', '.join(repr(t) for t in tried)}) and '{stem}' is not a preset "
        f"(available: {', '.join(presets)})"
    )


def load_scene(path_or_dict, materials_dir=None, base_dir=None, convention: str = "arcsim",
               check_units: bool = True) -> Scene:
    """Read an ArcSim-style JSON scene into a :class:`Scene`.

    Args:
        path_or_dict: path of a ``.json`` scene file, or the parsed dict.
        materials_dir: optional extra folder to look for material files in.
        base_dir: folder that relative paths in a dict scene are resolved against (default:
            the current directory). For a file, paths are relative to the file's folder.
        convention: how the conf's material multipliers are meant. ``"arcsim"`` (ArcSim's
            loader): the tables of the material file times the multipliers and ``thicken``.
            ``"paper"`` (the loader of Liang et al.'s modified ArcSim, whose confs carry
            ``stretching_mult: 1e-3`` and ``bending_mult: 1e4``): the file's stretching table
            is first scaled by 1e3 and its bending table by 1e-4, so those confs give the
            file's material times ``thicken``; it also selects :meth:`ModelOptions.paper`, the
            model with which diffcloth retraces the paper's sequences.
        check_units: raise a ``ValueError`` when an effective material table lies a factor
            1e3 or more outside the range of measured fabrics (the mark of a conf read in the
            wrong convention); ``False`` skips the check.

    Reads ``frame_time`` (s), ``frame_steps``, ``end_time`` (s; or ``end_frame``),
    ``cloths`` (``mesh`` OBJ path, ``transform`` {``translate`` m, ``rotate`` [deg, ax, ay,
    az], ``scale``}, ``materials`` (the first is used; ``data`` is a material JSON path, a
    preset name or an inline dict; ``density_mult``, ``stretching_mult``, ``bending_mult``,
    ``thicken``, ``damping``), ``velocity`` (3,) or (n, 3) m/s), ``handles`` (``nodes``,
    ``cloth``, ``start_time``, ``end_time``, ``motion``), ``motions`` (lists of keyframes
    ``{"time", "transform"}``), ``gravity`` (m/s^2), ``wind`` {``velocity`` m/s, ``density``
    kg/m^3, ``drag``}, ``magic``, ``obstacles`` (``mesh``, ``transform``, ``motion``) and
    ``disable``.

    A cloth's initial velocity is its ``velocity`` entry, else the mesh's ``nv`` lines (a
    saved ArcSim frame), else zero. As in ArcSim, proximity repulsion (:attr:`Scene.proximity`)
    is on unless ``disable`` names ``"proximity"``, and collisions unless it names
    ``"collision"``; ``friction`` (cloth-cloth, default 0.6) and ``obs_friction``
    (cloth-obstacle, default 0.3) are read.

    Material ``data`` strings resolve relative to the scene folder, then in
    ``materials_dir``, then as a preset name (``"materials/gray-interlock.json"`` falls back
    to the preset ``gray-interlock``). Cloth transforms are stored on :class:`Cloth`, not
    applied to the mesh: the mesh is kept as read, and the transform's scale scales the
    cloth as a whole, rest shape included, as for a cloth built in Python (see
    :class:`Transform`). Values are checked by the same checks as the Python API's
    (:mod:`diffcloth.scene_checks`), with the same messages prefixed by the entry's place.

    ArcSim keys this simulator does not model (``remeshing``, ``strain_limits``,
    ``yield_curv``, ``weakening``, ``plasticity``, ``morphs``, ``obs_motions`` ...) raise a
    warning and are ignored.

    Raises:
        ValueError: an unknown key (named with its place, e.g.
            ``cloths[0].materials[0]: unknown key 'desnity'``), a malformed value, a handle
            node or cloth index out of range, a bad motion index.
        FileNotFoundError: a missing scene, mesh or material file, naming the entry.
        MeshError: a mesh that fails validation.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    if isinstance(path_or_dict, Mapping):
        data = dict(path_or_dict)
        base = Path(base_dir) if base_dir is not None else Path.cwd()
    elif isinstance(path_or_dict, (str, Path)):
        path = Path(path_or_dict)
        data = read_json_object(path, "scene file")
        base = Path(base_dir) if base_dir is not None else path.resolve().parent
    else:
        raise TypeError(f"path_or_dict must be a path or a dict, got {type(path_or_dict).__name__}")
    _check_keys(data, "scene", "scene")

    def as_list(key):
        v = data.get(key, [])
        if not isinstance(v, list):
            raise ValueError(f"scene.{key}: expected a list, got {type(v).__name__}")
        return v

    motions = [_parse_motion(m, f"motions[{i}]") for i, m in enumerate(as_list("motions"))]

    cloths = []
    for i, c in enumerate(as_list("cloths")):
        where = f"cloths[{i}]"
        _check_keys(c, "cloth", where)
        mesh = _load_mesh(c, base, where)
        try:
            mesh.require_material_coords()
        except MeshError as e:
            raise MeshError(f"{where}.mesh '{c['mesh']}': {e}") from e
        transform = _parse_transform(c.get("transform"), f"{where}.transform")
        mats = c.get("materials")
        if not isinstance(mats, list) or not mats:
            raise ValueError(f"{where}.materials: expected a non-empty list, got {mats!r}")
        if len(mats) > 1:
            warnings.warn(
                f"{where}.materials: {len(mats)} materials given, using the first only",
                stacklevel=2,
            )
        material = _parse_material(mats[0], base, materials_dir, f"{where}.materials[0]",
                                   convention)
        if check_units:
            _check_units(material, convention, f"{where}.materials[0]")
        velocity = mesh.velocities
        if c.get("velocity") is not None:
            velocity = _parse_velocity(c["velocity"], mesh.num_vertices, f"{where}.velocity")
        try:
            cloths.append(Cloth(mesh=mesh, material=material, transform=transform,
                                velocity=velocity))
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from e

    handles = []
    for i, h in enumerate(as_list("handles")):
        where = f"handles[{i}]"
        _check_keys(h, "handle", where)
        if h.get("type", "node") != "node":
            raise ValueError(f"{where}.type: only 'node' handles are supported, got {h['type']!r}")
        ci = h.get("cloth", 0)
        if isinstance(ci, bool) or not isinstance(ci, int) or not 0 <= ci < len(cloths):
            raise ValueError(
                f"{where}.cloth: expected a cloth index in [0, {len(cloths) - 1}], got {ci!r}"
            )
        nodes = h.get("nodes")
        if not isinstance(nodes, list):
            raise ValueError(f"{where}.nodes: expected a non-empty list of vertex indices, "
                             f"got {nodes!r}")
        n = cloths[ci].mesh.num_vertices
        for k, v in enumerate(nodes):  # the range first: here the vertex count is known
            if isinstance(v, int) and not isinstance(v, bool) and not 0 <= v < n:
                raise ValueError(
                    f"{where}.nodes[{k}]: vertex index {v!r} out of range, cloth {ci} has "
                    f"{n} vertices (expected 0..{n - 1})"
                )
        nodes = checks.check_nodes(nodes, f"{where}.nodes")
        start = _number(h.get("start_time", 0.0), f"{where}.start_time")
        end = _number(h.get("end_time", float("inf")), f"{where}.end_time")
        if end < start:
            raise ValueError(f"{where}: end_time {end} is before start_time {start}")
        handles.append(Handle(nodes=list(nodes), cloth=ci, start_time=start, end_time=end,
                              motion=_motion_ref(h, motions, where)))

    obstacles = []
    for i, o in enumerate(as_list("obstacles")):
        where = f"obstacles[{i}]"
        _check_keys(o, "obstacle", where)
        obstacles.append(Obstacle(
            mesh=_load_mesh(o, base, where),
            transform=_parse_transform(o.get("transform"), f"{where}.transform"),
            motion=_motion_ref(o, motions, where),
        ))

    kwargs: dict[str, Any] = {}
    if "frame_time" in data:
        kwargs["frame_time"] = _number(data["frame_time"], "scene.frame_time")
    if "frame_steps" in data:
        fs = data["frame_steps"]
        if isinstance(fs, bool) or not isinstance(fs, int) or fs < 1:
            raise ValueError(f"scene.frame_steps: expected a positive integer, got {fs!r}")
        kwargs["frame_steps"] = fs
    if "end_time" in data:
        kwargs["end_time"] = _number(data["end_time"], "scene.end_time", minimum=0.0)
    elif "end_frame" in data:
        frame_time = kwargs.get("frame_time", Scene.frame_time)
        kwargs["end_time"] = _number(data["end_frame"], "scene.end_frame", 0.0) * frame_time
    if "gravity" in data:
        kwargs["gravity"] = checks.check_vec3(_floats(data["gravity"], 3, "gravity", finite=False),
                                       "gravity")
    if "wind" in data:
        w = data["wind"]
        _check_keys(w, "wind", "wind")
        wk: dict[str, Any] = {}
        for key in _KNOWN["wind"] & set(w):  # a number or a list of 3, by the step's table
            shape, where = ops.STEP_SHAPES[f"wind_{key}"], f"wind.{key}"
            value = (_floats(w[key], int(shape), where, finite=False) if shape
                     else _number(w[key], where))
            wk[key] = checks.check_parameter(value, f"wind_{key}", where)
        kwargs["wind"] = Wind(**wk)
    if "magic" in data:
        m = data["magic"]
        _check_keys(m, "magic", "magic")
        # projection_thickness or repulsion_linear_depth null: the default, as None
        kwargs["magic"] = Magic(**{k: _number(v, f"magic.{k}") for k, v in m.items()
                                   if k in _KNOWN["magic"]
                                   and not (k in ("projection_thickness", "repulsion_linear_depth")
                                            and v is None)})
    if "disable" in data:
        kwargs["disable"] = checks.check_disable(data["disable"], "disable")
    for key, name in (("friction", "friction"), ("obs_friction", "obstacle_friction")):
        if key in data:  # checked here to name the file's key (obs_friction)
            kwargs[name] = checks.check_nonnegative(_number(data[key], f"scene.{key}"),
                                                    f"scene.{key}")
    kwargs["proximity"] = "proximity" not in {d.lower() for d in kwargs.get("disable", [])}
    if convention == "paper":
        kwargs["model"] = ModelOptions.paper()
    return Scene(cloths=cloths, handles=handles, obstacles=obstacles, **kwargs)
