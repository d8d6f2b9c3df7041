"""Random small scenes, built through the Python API and read from JSON scene files.

Each example is one scene: 1-2 cloths of 1-4 x 1-4 cells (or a malformed mesh), a preset or
inline material with multipliers, initial velocities, transforms, gravity, wind, handles, an
obstacle from :mod:`diffcloth.obstacles` (half of the time just under the cloth, so that they
meet; or a malformed mesh), ``disable``, frame time and steps, magic numbers, friction, the
model's options and 3 steps of controls (external forces, handle targets, obstacle positions,
of right or wrong shapes and dtypes). Each field is drawn moderate, extreme (finite, far
outside physical ranges; in a fifth of the examples) or invalid (wrong type, shape, sign, 0,
NaN, Inf, out of range, duplicates); an example makes one chosen field invalid, or none, or
(a tenth of them) any number of fields.

What must happen:

* with an invalid field: building the scene, the simulator or a step raises ``ValueError`` or
  ``TypeError`` (``diffcloth.MeshError`` is a ``ValueError``; from a JSON file also
  ``FileNotFoundError`` for a material that is neither a file nor a preset) whose message names
  one of the invalid fields;
* with none: nothing raises, and the steps give finite positions and velocities; when every
  value is moderate the positions also stay within a bound of free flight
  (:func:`motion_bound`, which says why it holds);
* with extreme values a step may also stop with the step's own ``RuntimeError`` on a
  non-finite result (the state overflowed: its guard, rather than a silent NaN).

Input regions left out (comments where they would be drawn): non-numeric strings for the API's
``frame_time``, ``frame_steps``, ``end_time``, magic numbers and cloth velocity, objects of the
wrong class in ``Scene.cloths`` / ``handles`` / ``obstacles`` and ``Obstacle.mesh`` /
``transform``, and NaN or Inf in the controls' external forces and handle targets (each has its
case in tests/test_validation.py); cloth scales beyond 1e+-150; ``obstacles.box`` with two
sizes, ``uv_sphere`` with fractional rings, ``plane`` with an infinite size or a fractional
resolution (not yet checked).

Deterministic (``derandomize``), 500 examples; ``FUZZ_N=5000 FUZZ_RANDOM=1`` runs a longer,
random search.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import warnings
from pathlib import Path

import pytest
import torch
from fuzz_scenes import NAN, D, examples, make_mesh
from hypothesis import HealthCheck, event, given, note, settings
from hypothesis import strategies as st

import diffcloth as dc
from diffcloth import obstacles as obs

# --- building the scene both ways ---------------------------------------------------------------

def obstacle_arrays(spec):
    kind, *args = spec["spec"]
    if kind == "box":
        v, faces = obs.box(size=args[0], center=args[1])
    elif kind == "plane":
        v, faces = obs.plane(size=args[0], resolution=args[1], center=args[2])
    else:
        v, faces = obs.uv_sphere(radius=args[0], rings=args[1], segments=args[2],
                                 center=args[3])
    v, faces = v.clone(), faces.clone()
    if spec["malformed"] == "index out of range":
        faces[0, 0] = v.shape[0] + 1
    elif spec["malformed"] == "NaN vertex":
        v[0, 0] = NAN
    elif spec["malformed"] == "2-D vertices":
        v = v[:, :2]
    elif spec["malformed"] == "float faces":
        faces = faces.double()
    elif spec["malformed"] == "faces of 4":
        faces = torch.cat([faces, faces[:, :1]], 1)
    return v, faces


def build_api(ex) -> dc.Scene:
    s = ex["scene"]
    cloths = []
    for c in s["cloths"]:
        entry = c["materials"][0]
        mults = {k: v for k, v in entry.items() if k != "data"}
        data = entry["data"]
        if isinstance(data, str):
            material = dc.Material.preset(data, **mults)
        else:
            material = dc.Material(density=data["density"], stretching=data["stretching"],
                                   bending=data["bending"], **mults)
        t = c.get("transform", {})
        transform = dc.Transform(**{k: tuple(v) if isinstance(v, list) and k != "scale" else v
                                    for k, v in t.items()})
        cloths.append(dc.Cloth(make_mesh(ex["meshes"][c["mesh"]]), material, transform,
                               velocity=c.get("velocity")))
    handles = [dc.Handle(**h) for h in s["handles"]]
    obstacles = []
    for o in ex["obstacles"]:
        v, faces = obstacle_arrays(o)
        t = {k: tuple(v) if isinstance(v, list) and k != "scale" else v
             for k, v in o["transform"].items()}
        obstacles.append(dc.Obstacle(dc.Mesh(v, faces), dc.Transform(**t)))
    kw = {k: s[k] for k in ("gravity", "disable", "frame_time", "frame_steps", "end_time",
                            "friction", "self_collision") if k in s}
    if "model" in s:
        kw["model"] = (dc.ModelOptions.paper() if s["model"] == "paper"
                       else dc.ModelOptions(**s["model"]))
    if "obs_friction" in s:
        kw["obstacle_friction"] = s["obs_friction"]
    if "wind" in s:
        kw["wind"] = dc.Wind(**s["wind"])
    if "magic" in s:
        kw["magic"] = dc.Magic(**s["magic"])
    return dc.Scene(cloths=cloths, handles=handles, obstacles=obstacles, **kw)


def write_obj(path: Path, v, faces, uv=None) -> None:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in v]
    if uv is not None:
        lines += [f"vt {a!r} {b!r}" for a, b in uv]
        lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in faces]
    else:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def build_json(ex, folder: Path) -> dc.Scene:
    s = json.loads(json.dumps(ex["scene"]))
    for i, c in enumerate(s["cloths"]):
        spec = ex["meshes"][c["mesh"]]
        path = folder / f"cloth{i}.obj"
        if spec[0] == "grid":
            dc.save_obj(path, make_mesh(spec))
        else:
            write_obj(path, *spec[1:])
        c["mesh"] = path.name
    s["obstacles"] = []
    for k, o in enumerate(ex["obstacles"]):
        v, faces = obstacle_arrays(o)  # bad generator arguments raise here, as from the API
        path = folder / f"obstacle{k}.obj"
        write_obj(path, v.tolist(), faces.tolist())
        s["obstacles"].append({"mesh": path.name, **({"transform": o["transform"]}
                                                     if o["transform"] else {})})
    scene_path = folder / "scene.json"
    scene_path.write_text(json.dumps(s))  # NaN and Infinity as Python's json writes them
    return dc.load_scene(scene_path)


def _dtype(t: torch.Tensor, kind: str) -> torch.Tensor:
    """A control tensor as drawn: float32 (accepted, computed in float64), int64 (rejected)."""
    return {"float32": t.float(), "int64": t.long()}.get(kind, t)


def make_control(spec, sim: dc.Simulator, step: int):
    if spec is None:
        return None
    what, kind, scale, seed = spec
    gen = torch.Generator().manual_seed(seed)
    n, k = sim.num_vertices, sim.num_handle_nodes
    if what == "obstacles":  # rigid motion along one direction, scale m a step
        base = sim.obstacle_positions(0.0)
        if base is None:
            return dc.Control(obstacle_positions=torch.zeros(4, 3, dtype=D))
        direction = torch.randn(3, generator=gen, dtype=D)
        x = base + (step + 1) * scale * direction / direction.norm()
        if kind == "shape (m+1, 3)":
            x = torch.cat([x, x[:1]])
        elif kind == "NaN":
            x[0, 1] = NAN
        return dc.Control(obstacle_positions=_dtype(x, kind))
    if what == "force":
        shape = {"shape (n+1, 3)": (n + 1, 3), "shape (3n,)": (3 * n,)}.get(kind, (n, 3))
        force = scale * torch.randn(shape, generator=gen, dtype=D)
        if kind in ("float32", "int64"):
            return _dtype(force, kind)
        if kind == "a list":
            return force.tolist()
        if kind == "Control(list)":
            return dc.Control(external_force=force.tolist())
        return force
    if k == 0:
        return None
    shape = (k + 1, 3) if kind == "shape (k+1, 3)" else (k, 3)
    base = sim.handle_targets(0.0)
    targets = torch.cat([base, base[:1]]) if shape[0] > k else base.clone()
    targets = targets + scale * torch.rand(shape, generator=gen, dtype=D)
    return dc.Control(handle_targets=_dtype(targets, kind))


# --- the bound ------------------------------------------------------------------------------------

def motion_bound(sim: dc.Simulator, controls) -> float:
    """How far any vertex may move in the steps of a moderate example.

    The fastest free flight first: each step, a vertex's speed grows at most by dt times the
    largest acceleration it can receive from outside the cloth (gravity, the external force
    over the lightest vertex mass, and the explicit wind force, pressure plus drag, per unit
    mass at the relative speed so far, ``(rho_air (|w| + v)^2 + drag (|w| + v)) / rho``).
    The cloth's own forces are implicit (stretching, bending, handles, damping, repulsion: no
    energy gained), but they pass momentum between vertices whose masses differ up to 6 times
    on these grids, so the flight is counted 3 times (> sqrt(6)). Then the cloth may move
    within its own extent (elastic and handle forces), twice its bounding-box diagonal; the
    handles pull towards targets up to the controls' offsets away (twice that), obstacles
    moved by the controls carry it along (twice their displacement); plus 1 m for the
    collision response (a move bound of the thickness and the step's own motion).
    """
    scene, dt = sim.scene, sim.dt
    mass = float(sim.vertex_masses().min())
    rho = float(sim.parameters().density.min())  # the lightest material's areal density
    g = float(scene.gravity.norm())
    w = float(scene.wind.velocity.norm())
    air, drag = float(scene.wind.density), float(scene.wind.drag)
    v = float(sim.model.v0.norm(dim=1).max())
    x, offsets, carried = 0.0, 0.0, 0.0
    base = sim.obstacle_positions(0.0)
    for c in controls:
        if isinstance(c, dc.Control) and c.obstacle_positions is not None:
            carried = max(carried, float((c.obstacle_positions - base).norm(dim=1).max()))
        a = g + (air * (w + v) ** 2 + drag * (w + v)) / rho
        if isinstance(c, torch.Tensor):
            a += float(c.norm(dim=1).max()) / mass
        elif isinstance(c, dc.Control) and c.handle_targets is not None:
            offsets = max(offsets, float((c.handle_targets - sim.handle_targets(0.0))
                                         .norm(dim=1).max()))
        v += dt * a
        x += dt * v
    x0 = sim.model.x0
    diag = float((x0.max(0).values - x0.min(0).values).norm())
    return 3 * x + 2 * diag + 2 * offsets + 2 * carried + 1.0


# --- the test -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def folder():
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


def describe(ex) -> str:
    f = ex["fields"]
    return (f"path {ex['path']}, invalid {[b[0] for b in f.bad]}, extreme {f.extreme}\n"
            f"scene {ex['scene']}\nmeshes {ex['meshes']}\nobstacles {ex['obstacles']}\n"
            f"controls {ex['controls']}")


@settings(max_examples=int(os.environ.get("FUZZ_N", 500)), deadline=None,
          derandomize=os.environ.get("FUZZ_RANDOM") is None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                 HealthCheck.filter_too_much])
@given(data=st.data())
def test_random_scenes_fail_clearly_or_run_finite(data, folder):
    ex = examples(data.draw)
    f = ex["fields"]
    note(describe(ex))
    with warnings.catch_warnings():
        # collision fallbacks, thick collision layers, intersecting starts, ArcSim keys
        warnings.simplefilter("ignore")
        try:
            scene = build_api(ex) if ex["path"] == "api" else build_json(ex, folder)
            sim = dc.Simulator(scene)
            state = sim.reset()
            x0 = state.x
            controls = [make_control(c, sim, k) for k, c in enumerate(ex["controls"])]
            contact = False
            for c in controls:
                state = sim.step(state, c)
                contact |= state.status.impacts > 0 or state.status.proximity > 0
        except (ValueError, TypeError, FileNotFoundError) as e:  # MeshError is a ValueError
            # load_scene reports a material name that is neither a file nor a preset as a
            # missing file (FileNotFoundError, documented): the JSON path only
            assert not isinstance(e, FileNotFoundError) or ex["path"] == "json", e
            message = f"{type(e).__name__}: {e}"
            assert f.bad, f"a valid scene was rejected: {message}"
            names = [n for _, texts in f.bad for n in texts]
            assert any(n in str(e) for n in names), \
                f"the message names none of {names}: {message}"
            event(f"rejected ({type(e).__name__})")
            return
        except RuntimeError as e:
            assert not f.bad, f"invalid input {f.bad} reached the step: {e}"
            assert f.extreme and "non-finite" in str(e), f"RuntimeError: {e}"
            event("extreme: stopped by the step's non-finite guard")
            return
    assert not f.bad, f"invalid input accepted: {f.bad}"
    assert torch.isfinite(state.x).all() and torch.isfinite(state.v).all()
    event(("ran, extreme" if f.extreme else "ran, moderate")
          + (", in contact" if contact else ""))
    if not f.extreme:
        moved = float((state.x - x0).norm(dim=1).max())
        bound = motion_bound(sim, controls)
        assert moved <= bound, f"a vertex moved {moved:.3g} m, bound {bound:.3g} m"


# --- the other doors into the step: parameters, states, motions, the rollout module, the env ----

_DOOR_SIM = {}


def _door_sim():
    if not _DOOR_SIM:
        m = dc.Material.preset("gray-interlock")
        scene = dc.Scene(cloths=[dc.scene.Cloth(dc.mesh.grid(2, 2, size=0.3), m)],
                         handles=[dc.scene.Handle(nodes=[0, 2])])
        from diffcloth.nn import ClothRollout

        _DOOR_SIM.update(sim=dc.Simulator(scene), layer=ClothRollout(scene))
    return _DOOR_SIM["sim"], _DOOR_SIM["layer"]


BAD_NUMBERS = st.sampled_from([NAN, float("inf"), -float("inf"), -1.0, -1e-3])


@settings(max_examples=int(os.environ.get("FUZZ_N", 500)) // 5, deadline=None,
          derandomize=os.environ.get("FUZZ_RANDOM") is None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_random_step_inputs_fail_clearly_or_run_finite(data):
    """Parameters, a state's time, a motion's keyframes, the rollout module's inputs and the
    env's actions: an invalid value raises ValueError or TypeError naming its field before any
    work; a valid one runs to finite positions."""
    sim, layer = _door_sim()
    door = data.draw(st.sampled_from(["params", "state", "motion", "module"]), label="door")
    bad = data.draw(st.booleans(), label="invalid")
    p = sim.parameters()
    fields = ["density", "stretching", "bending", "damping", "wind_density", "wind_drag",
              "handle_stiffness", "friction", "obstacle_friction", "gravity"]
    name = data.draw(st.sampled_from(fields if door == "params" else
                                     ["density", "stretching", "bending"]), label="field")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            if door in ("params", "module"):
                t = getattr(p, name).detach().clone()
                if bad:
                    v = data.draw(BAD_NUMBERS, label="value")
                    flat = t.reshape(-1)
                    k = data.draw(st.integers(0, flat.numel() - 1), label="entry")
                    if name in ("bending", "gravity") and math.isfinite(v):
                        v = NAN  # any sign is valid for gravity; bending: NaN or < 0
                        if name == "bending":
                            v = data.draw(st.sampled_from([NAN, -1e-6]), label="bending")
                    flat[k] = v if name != "stretching" or k % 4 != 1 or not math.isfinite(v) \
                        else 3.0 * abs(float(flat[k])) + 1e3  # c12: too large
                    if name == "stretching" and k % 4 == 3 and k >= 4 and math.isfinite(v):
                        flat[0] = -1.0  # c33 < 0 at a strained row is valid: break c11
                else:
                    t = t * data.draw(st.floats(0.5, 2.0), label="scale")
                if door == "params":
                    X = sim.rollout(2, params=p.replace(**{name: t}))
                else:
                    if name == "density":
                        t = t.reshape(()) / 1.0
                    X = layer(**{name: t[0] if t.dim() > 2 or name == "density" and t.dim()
                                 else t}, num_steps=2)
            elif door == "state":
                time = data.draw(BAD_NUMBERS if bad else st.floats(0.0, 10.0), label="time")
                if not bad or time == -1.0 or time == -1e-3:
                    bad = False  # a negative finite time is a valid time
                s, name = sim.reset(), "state.time"
                X = sim.rollout(2, state=dc.State(s.x, s.v, time=time))
            else:
                times = data.draw(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=4),
                                  label="times")
                if bad:
                    times = times + [data.draw(st.sampled_from([NAN, times[-1]]))]
                else:
                    times = sorted(set(times))
                bad = bad or times != sorted(set(times))
                name, X = "motion.keyframes", torch.zeros(1)
                dc.scene.Motion([(t, dc.scene.Transform()) for t in times])
        except (ValueError, TypeError) as e:
            assert bad, f"a valid {door} input was rejected: {e}"
            assert name.split(".")[-1] in str(e), f"the message does not name {name}: {e}"
            event(f"{door}: rejected")
            return
    assert not bad, f"invalid {door} input accepted: {name}"
    assert torch.isfinite(X).all()
    event(f"{door}: ran")
