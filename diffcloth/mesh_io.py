"""Wavefront OBJ files: reading meshes (with ArcSim's per-node lines) and writing them."""

from __future__ import annotations

import io
import math
import os
import warnings
from pathlib import Path

import numpy as np
import torch

from .mesh import Mesh
from .mesh_checks import MeshError, _as_float_tensor
from .tensors import DTYPE, ITYPE

__all__ = ["load_obj", "save_obj"]


def _obj_index(token: str, count: int, what: str, where: str) -> int:
    try:
        k = int(token)
    except ValueError:
        raise MeshError(f"{where}: {what} index {token!r} is not an integer") from None
    if k > 0:
        idx = k - 1
    elif k < 0:
        idx = count + k  # OBJ relative index: -1 is the latest one
    else:
        raise MeshError(f"{where}: {what} index 0 is invalid (OBJ indices start at 1)")
    if not 0 <= idx < count:
        raise MeshError(
            f"{where}: {what} index {k} out of range, {count} defined so far"
        )
    return idx


def load_obj(path, weld: bool = False) -> Mesh:
    """Read a triangle mesh from a Wavefront OBJ file.

    Reads ``v x y z`` (meters), ``vt u v`` (material coordinates, meters) and ``f`` lines in the
    forms ``v``, ``v/vt``, ``v/vt/vn``, ``v//vn`` (negative relative indices allowed), and
    ArcSim's per-node lines, which follow their ``v`` line: ``nv x y z`` (velocity, m/s;
    ``Mesh.velocities``, zero for nodes without one) and ``ny x y z`` (plastic embedding,
    ``Mesh.plastic``; the position itself for nodes without one). Polygons are
    fan-triangulated; comments (``#``), blank lines and other statements (``vn``, ``o``,
    ``g``, ``s``, ``usemtl``, ArcSim's labels ...) are skipped. When every face has ``vt``
    indices the mesh gets per-corner material coordinates ``face_uv``; when none has, it
    has none (an obstacle).

    Coincident vertices that share no edge (:meth:`Mesh.coincident_vertices`: a seam or a
    duplicated rim left unwelded, as pattern tools export garments) give a ``UserWarning``
    naming the file and their count; ``weld=True`` merges them instead (:meth:`Mesh.weld`;
    the material coordinates stay per corner) and returns the welded mesh.

    Raises:
        FileNotFoundError: the file does not exist.
        IsADirectoryError: the path is a directory.
        OSError: the file cannot be read (the message names the path and the cause).
        MeshError: a binary file, a file without a vertex (``v``) or face (``f``) line, a
            malformed line (with path and line number), faces mixing corners with and without
            ``vt``, or a mesh that fails :meth:`Mesh.validate`.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"OBJ file '{path}' is a directory, expected a file")
    if not path.is_file():
        raise FileNotFoundError(f"OBJ file not found: '{path}'")
    text = _read_text(path)
    verts: list[list[float]] = []
    node_v: dict[int, list[float]] = {}
    node_y: dict[int, list[float]] = {}
    tex: list[list[float]] = []
    faces: list[list[int]] = []
    fuv: list[list[int]] = []
    with_vt = without_vt = 0
    for lineno, raw in enumerate(io.StringIO(text, newline=None), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        tag, args = parts[0], parts[1:]
        where = f"{path}:{lineno}"
        if tag in ("v", "vt"):
            need = 3 if tag == "v" else 2
            if len(args) < need:
                raise MeshError(
                    f"{where}: '{tag}' needs {need} numbers, got {len(args)}: {raw.strip()!r}"
                )
            try:
                nums = [float(a) for a in args[:need]]
            except ValueError:
                raise MeshError(f"{where}: malformed '{tag}' line {raw.strip()!r}") from None
            (verts if tag == "v" else tex).append(nums)
        elif tag in ("nv", "ny"):
            if not verts:
                raise MeshError(f"{where}: '{tag}' before any 'v' line")
            if len(args) < 3:
                raise MeshError(
                    f"{where}: '{tag}' needs 3 numbers, got {len(args)}: {raw.strip()!r}"
                )
            try:
                nums = [float(a) for a in args[:3]]
            except ValueError:
                raise MeshError(f"{where}: malformed '{tag}' line {raw.strip()!r}") from None
            if not all(math.isfinite(a) for a in nums):
                raise MeshError(f"{where}: '{tag}' must be finite, got {raw.strip()!r}")
            (node_v if tag == "nv" else node_y)[len(verts) - 1] = nums
        elif tag == "f":
            if len(args) < 3:
                raise MeshError(
                    f"{where}: a face needs at least 3 corners, got {len(args)}: "
                    f"{raw.strip()!r}"
                )
            vi, ti = [], []
            for tok in args:
                sub = tok.split("/")
                if len(sub) > 3 or sub[0] == "":
                    raise MeshError(f"{where}: malformed face corner {tok!r}")
                vi.append(_obj_index(sub[0], len(verts), "vertex", where))
                if len(sub) >= 2 and sub[1] != "":
                    ti.append(_obj_index(sub[1], len(tex), "texture", where))
            if ti and len(ti) != len(vi):
                raise MeshError(f"{where}: some corners of this face have vt, some do not")
            if ti:
                with_vt += 1
            else:
                without_vt += 1
            if with_vt and without_vt:
                raise MeshError(
                    f"{where}: faces mix corners with and without texture (vt) indices; "
                    "expected all or none"
                )
            for k in range(1, len(vi) - 1):
                faces.append([vi[0], vi[k], vi[k + 1]])
                if ti:
                    fuv.append([ti[0], ti[k], ti[k + 1]])
    if not verts or not faces:
        missing = "vertex ('v')" if not verts else "face ('f')"
        raise MeshError(f"{path}: no {missing} line: not an OBJ mesh (a mesh needs 'v x y z' "
                        "and 'f a b c' lines)")
    v = torch.tensor(verts, dtype=DTYPE).reshape(-1, 3)
    f = torch.tensor(faces, dtype=ITYPE).reshape(-1, 3)
    velocities = plastic = None
    if node_v:
        velocities = torch.zeros_like(v)
        for i, nums in node_v.items():
            velocities[i] = torch.tensor(nums, dtype=DTYPE)
    if node_y:
        plastic = v.clone()
        for i, nums in node_y.items():
            plastic[i] = torch.tensor(nums, dtype=DTYPE)
    face_uv = None
    if with_vt:
        t = torch.tensor(tex, dtype=DTYPE).reshape(-1, 2)
        face_uv = t[torch.tensor(fuv, dtype=ITYPE)]
    try:
        mesh = Mesh(v, f, face_uv=face_uv, velocities=velocities, plastic=plastic)
        groups = mesh.coincident_vertices()
        if groups and weld:
            return mesh.weld()
    except MeshError as e:
        raise MeshError(f"{path}: {e}") from e
    if groups:
        count = sum(len(g) for g in groups)
        warnings.warn(f"{path}: {count} vertices in {len(groups)} group(s) lie at the same "
                      "position without sharing an edge (a seam or a duplicated rim left "
                      "unwelded, e.g. vertices "
                      f"{groups[0].tolist()}); the simulator keeps the sides apart as one vertex "
                      "for collisions only. To merge them: load_obj(path, weld=True) or "
                      "mesh.weld()", UserWarning, stacklevel=2)
    return mesh


def _read_text(path: Path) -> str:
    """The text of an OBJ file (UTF-8, undecodable bytes replaced); ``MeshError`` for a
    binary file (a NUL byte, or mostly bytes that are not text), ``OSError`` naming the path
    when it cannot be read."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise type(e)(e.errno, f"cannot read OBJ file '{path}': {e.strerror or e}") from e
    text = data.decode("utf-8", errors="replace")
    bad = text.count("\ufffd") + sum(1 for ch in text if ch < " " and ch not in "\t\n\r\f\v")
    if b"\x00" in data or (text and bad > 0.1 * len(text)):
        raise MeshError(f"{path}: not a text file (binary data): an OBJ mesh is text with "
                        "'v' and 'f' lines")
    return text


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same float64


def save_obj(path, mesh: Mesh, vertices=None, velocities=None) -> None:
    """Write ``mesh`` to a Wavefront OBJ file (readable by ArcSim and :func:`load_obj`).

    Writes ``v`` lines (``vertices`` (n, 3) if given, else ``mesh.vertices``; meters, full
    float64 precision), each followed by ArcSim's ``ny`` line (``mesh.plastic``, when the mesh
    has one) and ``nv`` line (``velocities`` (n, 3) m/s if given, else ``mesh.velocities``,
    when there is one), ``vt`` lines for the distinct per-corner material coordinates (when
    the mesh has them) and ``f v/vt`` lines (1-based; ``f v`` without material coordinates).
    A state saved with its velocities is the start of a new simulation. Non-finite
    positions, velocities or plastic embeddings raise ``MeshError`` (the file would not read
    back).
    """
    x = mesh.vertices if vertices is None else _as_float_tensor(vertices, "vertices", (3,))
    if x.shape[0] != mesh.num_vertices:
        raise MeshError(f"vertices must have shape ({mesh.num_vertices}, 3), got {tuple(x.shape)}")
    vel = (mesh.velocities if velocities is None
           else _as_float_tensor(velocities, "velocities", (3,)))
    if vel is not None and vel.shape[0] != mesh.num_vertices:
        raise MeshError(
            f"velocities must have shape ({mesh.num_vertices}, 3), got {tuple(vel.shape)}")
    xn = x.detach().cpu().numpy()
    yn = None if mesh.plastic is None else mesh.plastic.detach().cpu().numpy()
    vn = None if vel is None else vel.detach().cpu().numpy()
    for name, a in (("vertices", xn), ("velocities", vn), ("mesh.plastic", yn)):
        if a is not None and not np.isfinite(a).all():
            i = int(np.nonzero(~np.isfinite(a).all(axis=1))[0][0])
            raise MeshError(f"{name} must be finite to be saved, got {a[i].tolist()} at vertex "
                            f"{i} (load_obj refuses NaN and Inf)")
    fn = mesh.faces.detach().cpu().numpy()
    lines = [f"# diffcloth mesh: {mesh.num_vertices} vertices, {mesh.num_faces} faces"]
    for i, p in enumerate(xn):
        lines.append(f"v {_fmt(p[0])} {_fmt(p[1])} {_fmt(p[2])}")
        if yn is not None:
            lines.append(f"ny {_fmt(yn[i, 0])} {_fmt(yn[i, 1])} {_fmt(yn[i, 2])}")
        if vn is not None:
            lines.append(f"nv {_fmt(vn[i, 0])} {_fmt(vn[i, 1])} {_fmt(vn[i, 2])}")
    if mesh.has_material_coords:
        corners = mesh.face_uv.detach().cpu().numpy().reshape(-1, 2)
        uniq, inv = np.unique(corners, axis=0, return_inverse=True)
        inv = inv.reshape(-1, 3)
        lines += [f"vt {_fmt(t[0])} {_fmt(t[1])}" for t in uniq]
        for face, tf in zip(fn, inv):
            lines.append("f " + " ".join(f"{a + 1}/{b + 1}" for a, b in zip(face, tf)))
    else:
        lines += ["f " + " ".join(str(a + 1) for a in face) for face in fn]
    tmp = Path(str(path) + ".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    os.replace(tmp, path)
