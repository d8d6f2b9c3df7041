"""The scenes of the fuzz test (tests/test_fuzz.py), drawn field by field: hypothesis
strategies for meshes, materials, transforms, obstacles, handles and controls, each value
moderate, extreme or invalid (:class:`Fields` records which).

:func:`examples` takes a draw function, ``data.draw`` of hypothesis's public
``st.data()`` strategy, which accepts a ``label`` for each value it draws.
"""

from __future__ import annotations

import math

import torch
from hypothesis import strategies as st

import diffcloth as dc
from diffcloth.scene_checks import DISABLE_NAMES
from diffcloth.scene_config import _PLAUSIBLE

D = torch.float64
PRESETS = dc.list_presets()
STEPS = 3
NAN, INF = float("nan"), float("inf")


def floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


NONFINITE = st.sampled_from([NAN, INF, -INF])


def pick(*strategies):
    """One of ``strategies``, each as likely (``st.one_of`` favours the first)."""
    return st.sampled_from(strategies).flatmap(lambda s: s)


class Fields:
    """Draws the values of one example and records what they are: the invalid fields (each
    with the texts an error message may name it by) and whether any value is extreme."""

    def __init__(self, draw, target: str | None, chaos: bool, wild: bool, path: str):
        self.draw, self.target, self.chaos, self.wild, self.path = draw, target, chaos, wild, path
        self.bad: list[tuple[str, tuple[str, ...]]] = []
        self.extreme = False

    def __call__(self, field: str, ok, extreme=None, bad=None, names=None):
        """A value of ``field``: from ``bad`` when it is the field chosen invalid (or, in a
        chaotic example, by chance), from ``extreme`` now and then in a wild example, else
        from ``ok``."""
        r = self.draw(st.integers(0, 19), label=f"{field} kind")
        if bad is not None and (field == self.target or (self.chaos and r < 2)):
            value = self.draw(bad, label=field)
            self.invalid(field, names)
            return value
        if extreme is not None and self.wild and r >= 15:
            self.extreme = True
            return self.draw(extreme, label=field)
        return self.draw(ok, label=field)

    def invalid(self, field: str, names=None):
        self.bad.append((field, tuple(names or (field,))))


# --- the scene, as the JSON reader takes it (the API builds the same objects) ------------------

def vec3(lo, hi):
    return st.lists(floats(lo, hi), min_size=3, max_size=3)


BAD_VEC3 = pick(
    st.tuples(vec3(-1, 1), st.integers(0, 2), NONFINITE).map(
        lambda t: [t[2] if k == t[1] else c for k, c in enumerate(t[0])]),
    st.lists(floats(-1, 1), min_size=2, max_size=2),
    st.lists(floats(-1, 1), min_size=4, max_size=4))


def mesh_spec(f: Fields):
    """``("grid", nx, ny, size)`` or a malformed mesh ``("raw", vertices, faces, uv)``."""
    nx, ny = f.draw(st.integers(1, 4)), f.draw(st.integers(1, 4))
    size = f("mesh size", floats(0.2, 2.0), extreme=st.sampled_from([1e-3, 50.0]))
    good = ("grid", nx, ny, size)
    g = dc.grid(nx, ny, size=size)
    v, faces, uv = g.vertices.tolist(), g.faces.tolist(), g.uv.tolist()
    defect = f("mesh", st.just(None), bad=st.sampled_from(
        ["index out of range", "negative index", "duplicate face", "NaN vertex", "no uv",
         "collinear face", "flipped face"]), names=("mesh", "face", "vert", "uv", "material space",
                                           "material coordinates"))
    if defect is None:
        return good
    if defect == "index out of range":
        faces[0][1] = len(v) + 2
    elif defect == "negative index":
        faces[-1][2] = -len(v) - 5
    elif defect == "duplicate face":
        faces.append(list(reversed(faces[0])))
    elif defect == "NaN vertex":
        v[1][2] = NAN
    elif defect == "no uv":
        uv = None
    elif defect == "collinear face":  # a vertex on the line of its face's other two
        a, b, c = faces[0]
        v[c] = [(v[a][k] + v[b][k]) / 2 for k in range(3)]
        if uv is not None:
            uv[c] = [(uv[a][k] + uv[b][k]) / 2 for k in range(2)]
    elif defect == "flipped face":  # a grid has 2 faces at least
        faces[1] = [faces[1][0], faces[1][2], faces[1][1]]
    return ("raw", v, faces, uv)


def material_spec(f: Fields, i: int):
    entry = {}
    preset = f.draw(st.sampled_from(PRESETS))
    inline = f.draw(st.booleans())
    if inline:
        m = dc.Material.preset(preset)
        density = f("material.density", floats(0.05, 1.0), extreme=st.just(1e-6),
                    bad=pick(st.sampled_from([0.0, -0.1]), NONFINITE),
                    names=("density",))
        s, b = m.stretching.clone(), m.bending.clone()
        flip = f.draw(st.booleans())
        if flip:  # c12 may have either sign, a positive one up to sqrt(c11 c22)
            s[:, 1] = torch.minimum(-s[:, 1], (s[:, 0] * s[:, 2]).sqrt())
        table = f("material.table", st.just(None), bad=st.sampled_from(
            ["c11 <= 0", "c22 <= 0", "c33 row 0 <= 0", "c12 indefinite", "bending < 0", "NaN",
             "shape"]),
            names=("stretching", "bending"))
        row = f.draw(st.integers(0, 5))
        if table == "c11 <= 0":
            s[row, 0] = -s[row, 0] * f.draw(st.sampled_from([0.0, 1.0]))
        elif table == "c22 <= 0":
            s[row, 2] = -abs(float(s[row, 2]))
        elif table == "c33 row 0 <= 0":
            s[0, 3] = 0.0
        elif table == "c12 indefinite":
            s[row, 1] = f.draw(st.sampled_from([1.5, 5.0])) * (s[row, 0] * s[row, 2]).sqrt()
        elif table == "bending < 0":
            b[row % 3, row % 5] = -1e-5
        elif table == "NaN":
            s[row, 1] = NAN
        sl, bl = s.tolist(), b.tolist()
        if table == "shape":
            sl = sl[:5]
        entry["data"] = {"density": density, "stretching": sl, "bending": bl}
    else:
        name = f("material.preset", st.just(preset),
                 bad=st.sampled_from(["velvet", "gray_interlock", ""]),
                 names=("velvet", "gray_interlock", "preset", "data"))
        entry["data"] = name
    mult = pick(st.sampled_from([1.0]), floats(0.2, 5.0))
    for key, extreme, bad in (
            ("density_mult", st.just(1e3), pick(st.sampled_from([0.0, -1.0]), NONFINITE)),
            ("stretching_mult", st.just(1e3),  # 0: no in-plane stiffness, refused
             pick(st.sampled_from([0.0, -0.5]), NONFINITE)),
            ("bending_mult", st.sampled_from([0.0, 1e3]), pick(st.just(-2.0), NONFINITE)),
            ("thicken", st.just(1e-3), pick(st.sampled_from([0.0, -1.0]), NONFINITE)),
            ("damping", st.just(1.0), pick(st.just(-1e-3), NONFINITE))):
        if f.draw(st.integers(0, 3)) == 0 or f.target == f"material.{key}":
            ok = floats(0.0, 0.01) if key == "damping" else mult
            entry[key] = f(f"material.{key}", ok, extreme=extreme, bad=bad, names=(key,))
    # The JSON reader also checks the effective tables' units (a conf read in the wrong
    # convention): the same material from the API is only unusual, not invalid.
    if f.path == "json" and not any(k.startswith("material.") for k, _ in f.bad):
        m = (dc.Material.preset(preset) if not inline else None)
        s = (m.stretching if m is not None else torch.tensor(entry["data"]["stretching"]))
        b = (m.bending if m is not None else torch.tensor(entry["data"]["bending"]))
        thicken = entry.get("thicken", 1.0)
        for name, table in (("stretching", s), ("bending", b)):
            peak = float(table.abs().max()) * entry.get(f"{name}_mult", 1.0) * thicken
            lo, hi, _ = _PLAUSIBLE[name]
            if not lo <= peak <= hi:
                f.invalid(f"material.{name} units", names=(f"effective {name}",))
    return entry


def transform_spec(f: Fields, what: str, translate_ok):
    t = {}
    if f.draw(st.booleans()) or f.target and f.target.startswith(f"{what}.transform"):
        t["translate"] = f(f"{what}.transform.translate", translate_ok, bad=BAD_VEC3,
                           names=("transform.translate",))
    if f.draw(st.booleans()) or f.target == f"{what}.transform.rotate":
        zero = st.tuples(st.just(0.0), st.just(0.0), st.just(0.0), st.just(0.0))
        ok = pick(zero, st.tuples(floats(-360, 360), floats(-1, 1), floats(-1, 1),
                                       floats(-1, 1)).filter(
            lambda r: r[0] == 0 or any(abs(c) > 1e-3 for c in r[1:])))
        bad = pick(st.tuples(floats(1, 360), st.just(0.0), st.just(0.0), st.just(0.0)),
                        st.tuples(NONFINITE, floats(-1, 1), floats(-1, 1), floats(-1, 1)),
                        st.tuples(floats(-90, 90), floats(-1, 1), floats(-1, 1)))
        t["rotate"] = list(f(f"{what}.transform.rotate", ok, bad=bad,
                             names=("transform.rotate",)))
    if f.draw(st.booleans()) or f.target == f"{what}.transform.scale":
        # Scales beyond 1e+-150 overflow or underflow the rest areas of the scaled cloth:
        # the mesh check then fails without naming the scale (not yet checked); not drawn.
        t["scale"] = f(f"{what}.transform.scale", floats(0.25, 4.0),
                       extreme=st.sampled_from([1e-3, 1e3]),
                       bad=pick(st.sampled_from([0.0, -1.0, -0.5]), NONFINITE,
                                     st.just([1.0, 1.0, 1.0])),
                       names=("transform.scale",))
    return t


def obstacle_spec(f: Fields, k: int, cloth: torch.Tensor | None):
    """An obstacle from :mod:`diffcloth.obstacles`, half of the time just under the first
    cloth (``cloth``: its world positions): its top under a vertex, within the repulsion
    distance of the cloth's lowest point or up to 2 cm below it or 5 mm into it."""
    kind = f.draw(st.sampled_from(["box", "plane", "sphere"]))
    under = cloth is not None and f.draw(st.booleans())
    center = f.draw(vec3(-1.0, 1.0))
    if under:
        vertex = cloth[f.draw(st.integers(0, cloth.shape[0] - 1))]
        gap = f.draw(pick(floats(0.0, 2e-3), floats(-5e-3, 0.02)))
        center = [float(vertex[0]), float(vertex[1]), float(cloth[:, 2].min()) - gap]

    def below(half_height):
        return [*center[:2], center[2] - half_height] if under else center

    if kind == "box":
        size = f(f"obstacles[{k}]", vec3(0.1, 2.0),
                 bad=st.lists(st.sampled_from([0.0, -1.0, NAN]), min_size=3, max_size=3),
                 names=("size",))
        spec = ("box", size, below(size[2] / 2 if math.isfinite(size[2]) else 0.0))
    elif kind == "plane":
        # plane(size=inf) gives NaN vertices and a fractional resolution is truncated
        # (not yet checked); not drawn.
        size = f(f"obstacles[{k}]", floats(0.5, 4.0), bad=st.sampled_from([0.0, -2.0, NAN]),
                 names=("size",))
        spec = ("plane", size, f.draw(st.integers(1, 3)), center)
    else:
        rings, segments = f.draw(st.integers(2, 5)), f.draw(st.integers(3, 6))
        bad = f.draw(st.sampled_from(["radius", "rings", "segments"]))
        value = f(f"obstacles[{k}]", st.just(None),
                  bad=st.just({"radius": 0.0, "rings": 1, "segments": 2}[bad]), names=(bad,))
        radius = f.draw(floats(0.1, 1.0))
        if value is not None:
            radius, rings, segments = {"radius": (value, rings, segments),
                                       "rings": (radius, value, segments),
                                       "segments": (radius, rings, value)}[bad]
        spec = ("sphere", radius, rings, segments, below(radius))
    # box() with 2 sizes, uv_sphere() with fractional rings and plane() with an infinite size
    # fail without naming the argument (not yet checked); not drawn.
    defects = ["index out of range", "NaN vertex"]
    if f.path == "api":  # arrays an OBJ file cannot hold
        defects += ["2-D vertices", "float faces", "faces of 4"]
    malformed = f(f"obstacles[{k}].mesh", st.just(None), bad=st.sampled_from(defects),
                  names=("mesh", "vert", "face"))
    moved = not under or f.target and f.target.startswith(f"obstacles[{k}].transform")
    return {"spec": spec, "malformed": malformed,
            "transform": transform_spec(f, f"obstacles[{k}]", vec3(-0.5, 0.5)) if moved else {}}


def handle_spec(f: Fields, k: int, sizes: list[int]):
    h = {}
    cloth = f(f"handles[{k}].cloth", st.integers(0, len(sizes) - 1),
              bad=st.sampled_from([len(sizes), -1]),
              names=(f"handles[{k}].cloth", "handle.cloth"))
    n = sizes[cloth] if 0 <= cloth < len(sizes) else sizes[0]
    if cloth != 0 or f.draw(st.booleans()):
        h["cloth"] = cloth
    good = st.lists(st.integers(0, n - 1), min_size=1, max_size=min(3, n), unique=True)
    bad = pick(
        st.lists(st.integers(n, n + 3), min_size=1, max_size=2),  # out of range
        st.lists(st.integers(-3, -1), min_size=1, max_size=2),  # negative
        st.integers(0, n - 1).map(lambda i: [i, i]),  # a duplicate
        st.just([]), st.just([0.5]), st.just([True]))
    h["nodes"] = f(f"handles[{k}].nodes", good, bad=bad,
                   names=(f"handles[{k}].nodes", "handle.nodes"))
    if f.draw(st.booleans()) or f.target == f"handles[{k}].times":
        start = f.draw(floats(0.0, 0.1))
        end = f(f"handles[{k}].times", pick(st.just(INF), floats(start, 1.0)),
                bad=pick(st.just(NAN), floats(-1.0, start - 1e-3)),
                names=(f"handles[{k}]", "handle.end_time", "handle.start_time"))
        h["start_time"], h["end_time"] = start, end
    return h


def examples(draw):
    """One example: the scene's fields as a dict, its meshes, obstacles and controls, and the
    :class:`Fields` record; ``draw`` is ``data.draw`` of ``st.data()``."""
    path = draw(st.sampled_from(["api", "json"]))
    fields = ["mesh", "material.density", "material.table", "material.preset",
              "material.density_mult", "material.stretching_mult", "material.bending_mult",
              "material.thicken", "material.damping", "cloths[0].transform.translate",
              "cloths[0].transform.rotate", "cloths[0].transform.scale", "velocity", "gravity",
              "wind.velocity", "wind.density", "wind.drag", "handles[0].nodes",
              "handles[0].cloth", "handles[0].times", "obstacles[0]", "obstacles[0].mesh",
              "disable", "frame_time", "frame_steps", "end_time", "magic.handle_stiffness",
              "magic.collision_stiffness", "magic.repulsion_thickness",
              "magic.projection_thickness", "friction", "obstacle_friction", "control.force",
              "control.targets", "control.obstacles"]
    target = draw(pick(st.none(), st.none(), st.sampled_from(fields)))
    f = Fields(draw, target, chaos=draw(st.integers(0, 9)) == 0,
               wild=draw(st.integers(0, 4)) == 0, path=path)
    scene: dict = {"cloths": []}
    meshes = []
    for i in range(draw(st.integers(1, 2))):
        mesh = mesh_spec(f)
        meshes.append(mesh)
        cloth = {"mesh": i, "materials": [material_spec(f, i)]}
        offset = (0.0, 0.0, 0.3 * i)
        t = transform_spec(f, f"cloths[{i}]", vec3(-0.5, 0.5).map(
            lambda v, o=offset: [a + b for a, b in zip(v, o)]))
        if i and "translate" not in t:
            t["translate"] = list(offset)
        if t:
            cloth["transform"] = t
        n = len(dc.grid(mesh[1], mesh[2]).vertices) if mesh[0] == "grid" else len(mesh[1])
        if f.draw(st.integers(0, 3)) == 0 or f.target == "velocity":
            # Strings and ragged lists: drawn for JSON only (the API's cases are in
            # tests/test_validation.py).
            bad = pick(BAD_VEC3, st.lists(vec3(-1, 1), min_size=n + 1, max_size=n + 1))
            if path == "json":
                bad = pick(bad, st.sampled_from(["fast", [[1.0, 2.0], [3.0]],
                                                      [None, 0.0, 0.0]]))
            cloth["velocity"] = f("velocity", pick(
                vec3(-5, 5), st.lists(vec3(-5, 5), min_size=n, max_size=n)),
                extreme=vec3(-1e3, 1e3), bad=bad, names=("velocity",))
        scene["cloths"].append(cloth)
    sizes = [len(dc.grid(m[1], m[2]).vertices) if m[0] == "grid" else len(m[1]) for m in meshes]
    n_handles = draw(st.integers(0, 2))
    if (target or "").startswith("handles[0]"):
        n_handles = max(n_handles, 1)
    scene["handles"] = [handle_spec(f, k, sizes) for k in range(n_handles)]
    obstacles = []
    if draw(st.integers(0, 2)) or "obstacles" in (target or ""):
        obstacles = [obstacle_spec(f, 0, world_positions(meshes[0], scene["cloths"][0]))]
    if f.draw(st.booleans()) or target == "gravity":
        scene["gravity"] = f("gravity", vec3(-20, 20), extreme=vec3(-1e4, 1e4), bad=BAD_VEC3)
    wind = {}
    if f.draw(st.booleans()) or target == "wind.velocity":
        wind["velocity"] = f("wind.velocity", vec3(-20, 20), extreme=vec3(-1e3, 1e3),
                             bad=BAD_VEC3)
    for key in ("density", "drag"):
        if f.draw(st.booleans()) or target == f"wind.{key}":
            wind[key] = f(f"wind.{key}", floats(0.0, 2.0), extreme=st.just(1e3),
                          bad=pick(st.just(-1.0), NONFINITE))
    if wind:
        scene["wind"] = wind
    magic = {}
    for key, ok, extreme, bad in (
            ("handle_stiffness", floats(0, 1e5), st.just(1e12), pick(st.just(-1.0),
                                                                            NONFINITE)),
            ("collision_stiffness", floats(0, 1e9), st.just(1e15),
             pick(st.just(-1.0), NONFINITE)),
            ("repulsion_thickness", floats(1e-4, 0.05), st.just(1.0),
             pick(st.sampled_from([0.0, -1e-3]), NONFINITE)),
            ("projection_thickness", floats(0, 5e-3), st.just(0.5),
             pick(st.just(-1e-3), NONFINITE))):
        if f.draw(st.integers(0, 3)) == 0 or target == f"magic.{key}":
            magic[key] = f(f"magic.{key}", ok, extreme=extreme, bad=bad)
    if magic:
        scene["magic"] = magic
    if f.draw(st.booleans()) or target == "disable":
        names = st.lists(st.sampled_from(DISABLE_NAMES).flatmap(
            lambda s: st.sampled_from([s, s.upper(), s.capitalize()])), max_size=3)
        scene["disable"] = f("disable", names, bad=pick(
            st.sampled_from([["colision"], ["proximity", "friction"], [1], "remesh"]),
            st.just(None)))
    # Non-numeric strings for frame_time and end_time: drawn for JSON only (the API's cases
    # are in tests/test_validation.py).
    text = st.sampled_from(["0.04", "fast"]) if path == "json" else st.just(-1.0)
    if f.draw(st.booleans()) or target == "frame_time":
        scene["frame_time"] = f("frame_time", floats(0.005, 0.1),
                                extreme=st.sampled_from([1e-9, 1.0]),
                                bad=pick(st.sampled_from([0.0, -0.04]), NONFINITE, text))
    if f.draw(st.booleans()) or target == "frame_steps":
        scene["frame_steps"] = f("frame_steps", st.integers(1, 3),
                                 bad=pick(st.sampled_from([0, -1, 1.5]), text))
    if f.draw(st.integers(0, 3)) == 0 or target == "end_time":
        scene["end_time"] = f("end_time", floats(0.0, 10.0),
                              bad=pick(st.just(-1.0), NONFINITE, text))
    for key, json_key in (("friction", "friction"), ("obstacle_friction", "obs_friction")):
        if f.draw(st.integers(0, 3)) == 0 or target == key:
            scene[json_key] = f(key, floats(0.0, 1.0), extreme=st.just(1e6),
                                bad=pick(st.just(-0.1), NONFINITE),
                                names=(key, json_key))
    if path == "api":  # the model's options and self-collision: Scene fields without a JSON key
        scene["model"] = draw(pick(st.just({}), st.just("paper"), st.fixed_dictionaries({
            "stretching_lookup": st.sampled_from(["direct", "grid"]),
            "bending_angle": st.sampled_from(["absolute", "signed"]),
            "lagged_geometry": st.booleans(), "impacts": st.sampled_from(["thickness", "arcsim"]),
            "handle_velocity": st.booleans(),
            "degenerate_pairs": st.sampled_from(["relative", "absolute"]),
            "impact_velocity": st.sampled_from(["bounded", "arcsim"])})))
        scene["self_collision"] = draw(st.booleans())
    controls = control_specs(f, sum(sizes), sum(len(h.get("nodes", [])) for h in
                                                 scene["handles"]), bool(obstacles))
    return {"path": path, "scene": scene, "meshes": meshes, "obstacles": obstacles,
            "controls": controls, "fields": f}


def make_mesh(spec) -> dc.Mesh:
    if spec[0] == "grid":
        return dc.grid(spec[1], spec[2], size=spec[3])
    _, v, faces, uv = spec
    return dc.Mesh(torch.tensor(v, dtype=D), torch.tensor(faces),
                   uv=None if uv is None else torch.tensor(uv, dtype=D))


def world_positions(mesh, cloth: dict) -> torch.Tensor | None:
    """The positions of a drawn cloth, or None where its mesh or transform is invalid."""
    try:
        t = cloth.get("transform", {})
        transform = dc.Transform(**{k: tuple(v) if isinstance(v, list) and k != "scale" else v
                                    for k, v in t.items()})
        return transform.apply(make_mesh(mesh).vertices)
    except (ValueError, TypeError):
        return None


def control_specs(f: Fields, n: int, k: int, obstacles: bool):
    """Per step: None, or ``(what, kind, scale, seed)`` of an external force, handle targets
    or obstacle positions."""
    out = []
    for step in range(STEPS):
        c = f.draw(st.integers(0, 5), label="control")
        if c == 2 or f.target == "control.obstacles" and step == 1:
            kind = f("control.obstacles", st.sampled_from(["ok", "float32"]),
                     bad=st.sampled_from(["shape (m+1, 3)", "NaN", "int64"]),
                     names=("obstacle_positions",))
            if not obstacles:
                f.invalid("control.obstacles", names=("obstacle_positions",))
            out.append(("obstacles", kind, f.draw(floats(0.0, 0.05)), f.draw(st.integers(0, 9))))
            continue
        if c == 0 or f.target == "control.force" and step == 1:
            # NaN or Inf forces: not drawn (tests/test_validation.py has them).
            bad = st.sampled_from(["shape (n+1, 3)", "shape (3n,)", "int64", "a list",
                                   "Control(list)"])
            kind = f("control.force", st.sampled_from(["ok", "float32"]), bad=bad,
                     names=("external_force", "control"))
            out.append(("force", kind, f.draw(floats(0.0, 2.0)), f.draw(st.integers(0, 99))))
        elif k and (c == 1 or f.target == "control.targets" and step == 1):
            # NaN or Inf targets: as for forces.
            kind = f("control.targets", st.sampled_from(["ok", "float32"]),
                     bad=st.sampled_from(["shape (k+1, 3)", "int64"]),
                     names=("handle_targets",))
            out.append(("targets", kind, f.draw(floats(0.0, 0.5)), f.draw(st.integers(0, 99))))
        else:
            out.append(None)
    return out
