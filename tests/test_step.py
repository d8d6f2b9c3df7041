"""Tests of the implicit step operator: C++ vs the dense reference, gradcheck, opcheck,
gradient masks, kept/refactored factors, input validation."""

import gc
import re

import pytest
import torch
from reference_step import _dihedral, reference_step, stretching_stiffness
from summary import record

from diffcloth import Cloth, Handle, Material, Scene, Simulator, Wind, ops
from diffcloth.cloth_model import arcsim_edges
from diffcloth.mesh import grid

D = torch.float64
DIFF = ops.STEP_DIFFERENTIABLE

# Measured errors, printed by the last test: {(check, case, input): relative error}.
REFERENCE = "implicit_step: relative error against the dense reference"


# --- cases ------------------------------------------------------------------------------------


def make_case(kind: str = "one", seed: int = 0, dt: float = 0.01, model: str = "plain"):
    """Keyword arguments of ``ops.implicit_step`` on perturbed 3x3 grid(s) of side 0.3 m.

    kind: ``"one"`` (one cloth), ``"two"`` (two cloths of different materials), ``"mixed"``
    (the two-cloth scene with face and hinge materials shuffled at random, so that hinges
    join faces of different materials and ``ke`` is the smaller of two), ``"contact"`` (the
    second cloth 3 mm over the first, half a cell aside: proximity pairs of both kinds, some
    closer than the projection thickness, with friction), ``"obstacle"`` (one cloth 3 mm over
    a perturbed, tilted, moving obstacle sheet: cloth-obstacle pairs of all three kinds, with
    obstacle friction).
    model: ``"plain"`` (the default options, the contact linearized with ArcSim's pairs),
    ``"paper"`` (the stretching cache, the signed bending angle and separate geometry
    positions: ``ModelOptions.paper()``'s step), ``"no_handle_velocity"``
    (``ModelOptions(handle_velocity=False)``), ``"continuous"`` (the contact cases with the
    continuous pairs, linearized) and ``"implicit"`` (the continuous pairs at the end of the
    step, ``ModelFlag.CONTACT_IMPLICIT``, with a linear depth of the penalty).
    """
    gen = torch.Generator().manual_seed(seed)
    size = 0.3  # kappa index = |theta| (l = 0.1, aA + aB = 0.01)
    cloths = [Cloth(grid(3, 3, size=size), Material.preset("11oz-black-denim", damping=0.01))]
    if kind in ("two", "mixed"):
        cloths.append(Cloth(grid(3, 3, size=size, origin=(0.5, 0.0, 0.1)),
                            Material.preset("white-swim-solid", damping=0.003)))
    if kind == "contact":
        cloths.append(Cloth(grid(3, 3, size=size, origin=(0.047, 0.052, 0.003)),
                            Material.preset("white-swim-solid", damping=0.003)))
    scene = Scene(cloths=cloths, handles=[Handle([12, 15])],
                  wind=Wind(velocity=[1.0, -2.0, 3.0], density=1.2, drag=0.3))
    sim = Simulator(scene)
    m = sim.model
    n = m.num_vertices
    noise = 0.0005 if kind in ("contact", "obstacle") else 0.006
    x = (m.x0 * torch.tensor([1.03, 1.0, 1.0], dtype=D)
         + noise * torch.randn(n, 3, generator=gen, dtype=D))
    v = 0.3 * torch.randn(n, 3, generator=gen, dtype=D)
    nodes = sim.handle_nodes.clone()
    kw = dict(
        x=x, v=v, faces=m.faces, face_material=m.face_material, dm_inv=m.dm_inv,
        face_area=m.face_area, hinges=m.hinges, hinge_material=m.hinge_material,
        hinge_data=m.hinge_data,
        # every Parameters field (materials, gravity, wind, handle stiffness 1e3 N/m)
        **{k: t.detach().clone() for k, t in sim.parameters().as_dict().items()},
        external_force=0.01 * torch.randn(n, 3, generator=gen, dtype=D),
        handle_nodes=nodes,
        handle_targets=m.x0[nodes] + 0.01 * torch.randn(len(nodes), 3, generator=gen, dtype=D),
        dt=dt,
        geometry_x=torch.zeros(0, 3, dtype=D),
        proximity_verts=torch.zeros(0, 4, dtype=torch.long),
        proximity_kind=torch.zeros(0, dtype=torch.long),
        proximity_stiffness=torch.zeros(0, dtype=D),
        obstacle_x=torch.zeros(0, 3, dtype=D), obstacle_v=torch.zeros(0, 3, dtype=D),
        model_flags=0, repulsion_thickness=5e-3, projection_thickness=1e-4, friction_cap=1.0,
        newton_iterations=1, newton_tol=0.0, repulsion_linear_depth=0.0,
    )
    kw.update(friction=torch.tensor(0.0, dtype=D), obstacle_friction=torch.tensor(0.0, dtype=D))
    if model == "no_handle_velocity":
        kw["model_flags"] = 4
    if model == "paper":
        kw["model_flags"] = 3 | 16  # the explicit wind force, as ModelOptions.paper()
        kw["geometry_x"] = x + 0.004 * torch.randn(n, 3, generator=gen, dtype=D)
    continuous = model in ("continuous", "implicit")
    if model == "implicit":
        kw.update(model_flags=int(ops.ModelFlag.CONTACT_IMPLICIT), repulsion_linear_depth=5e-4)
    if kind == "contact":
        pv, pk, pa = ops.proximity_pairs(x, x, m.faces, m.proximity_edges,
                                         m.proximity_edge_faces, m.face_area, m.vertex_area,
                                         m.edge_area, 5e-3, continuous=continuous)
        # Stiff and soft pairs: friction at its cap (1 / (dt sum w^2/m)) and below it.
        soft = torch.where(torch.arange(pv.shape[0]) % 2 == 1, 1e-3, 1.0).to(D)
        kw.update(proximity_verts=pv, proximity_kind=pk, proximity_stiffness=1e6 * pa * soft,
                  projection_thickness=3.0e-3, friction=torch.tensor(0.6, dtype=D))
    if kind == "obstacle":
        # A perturbed, tilted and moving 4x4 obstacle sheet 3 mm under the cloth.
        ob = grid(4, 4, size=0.5, origin=(-0.1, -0.1, -0.003))
        ox = ob.vertices + 0.0005 * torch.randn(ob.vertices.shape, generator=gen, dtype=D)
        ox[:, 2] += 0.01 * ox[:, 0]
        oe, oef = arcsim_edges(ob.faces)
        pv, pk, pa = ops.proximity_pairs(x, x, m.faces, m.proximity_edges,
                                         m.proximity_edge_faces, m.face_area, m.vertex_area,
                                         m.edge_area, 5e-3, obstacles=(ox, ob.faces, oe, oef),
                                         self_pairs=False, continuous=continuous)
        soft = torch.where(torch.arange(pv.shape[0]) % 2 == 1, 1e-3, 1.0).to(D)
        kw.update(proximity_verts=pv, proximity_kind=pk, proximity_stiffness=1e6 * pa * soft,
                  projection_thickness=1.5e-3, obstacle_x=ox,
                  obstacle_v=0.2 * torch.randn(ox.shape, generator=gen, dtype=D),
                  obstacle_friction=torch.tensor(0.4, dtype=D),
                  friction_cap=30.0)  # a raised cap, as ModelOptions(static_friction="stick")
    key = m.topology_key
    if kind == "mixed":
        kw["face_material"] = torch.randint(0, 2, (m.faces.shape[0],), generator=gen)
        kw["hinge_material"] = torch.randint(0, 2, (m.hinges.shape[0], 2), generator=gen)
        key = ops.new_topology_key()  # the material indices are part of the cached topology
    kw["topology_key"] = key
    return kw, sim  # keep sim alive: its finalizer releases the topology


def run_op(kw, **changes):
    args = dict(kw, **changes)
    return ops.implicit_step(**args)


def run_ref(kw, **changes):
    args = dict(kw, **changes)
    args.pop("topology_key")
    return reference_step(**args)


def rel(a, b):
    """max |a - b| / max |b|."""
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max() / b.abs().max().clamp(min=1e-300))


CASES = ["one", "two", "mixed", "contact", "obstacle"]
MODELS = ["plain", "paper", "no_handle_velocity"]
# (kind, model) of every case compared with the reference: each model on each case, and the
# contact cases with the continuous pairs, linearized and at the end of the step
CASE_MODELS = ([(k, m) for m in MODELS for k in CASES]
               + [(k, m) for m in ("continuous", "implicit") for k in ("contact", "obstacle")])


# --- the case exercises the model -------------------------------------------------------------


@pytest.mark.parametrize("kind", ["one", "two", "mixed"])
def test_case_exercises_every_regime(kind):
    """Strains in all three ranges of the table interpolation (s < 0, 0 < s < 1, s > 1),
    compressed and stretched directions (the G+ clamps), bent hinges, non-axis directions."""
    kw, _ = make_case(kind)
    d = kw["dm_inv"]
    du = torch.stack([-(d[:, 0, 0] + d[:, 1, 0]), d[:, 0, 0], d[:, 1, 0]], 1)
    dv = torch.stack([-(d[:, 0, 1] + d[:, 1, 1]), d[:, 0, 1], d[:, 1, 1]], 1)
    X = kw["x"][kw["faces"]]
    xu, xv = (du[:, :, None] * X).sum(1), (dv[:, :, None] * X).sum(1)
    C00, C11, C01 = (xu * xu).sum(1), (xv * xv).sum(1), (xu * xv).sum(1)
    w = 0.5 * (C00 + C11 + ((C00 - C11) ** 2 + 4 * C01**2).sqrt())
    s = 6 * (w.sqrt() - 1)
    assert (s < 0).any() and ((s > 0) & (s < 1)).sum() >= 3 and (s > 1).any()
    G00, G11 = (C00 - 1) / 2, (C11 - 1) / 2
    assert (G00 < 0).any() and (G00 > 0).any() and (G11 < 0).any() and (G11 > 0).any()
    assert (C01.abs() > 1e-3).all()
    k = stretching_stiffness(C00, C11, C01, kw["stretching"][kw["face_material"]])
    assert (k > 0).sum() > k.numel() // 2
    if kind != "one":
        assert (k == 0).any()  # white-swim-solid's table has negative entries: the max(0, .)
    theta = _dihedral(kw["x"][kw["hinges"]])
    kidx = theta.abs() * kw["hinge_data"][:, 1]
    assert (kidx > 0.05).sum() >= kw["hinges"].shape[0] // 2
    if kind == "mixed":
        hm = kw["hinge_material"]
        assert (hm[:, 0] != hm[:, 1]).any()
        assert (kw["face_material"] == 0).any() and (kw["face_material"] == 1).any()


def test_contact_case_exercises_every_regime():
    """Proximity pairs of both kinds, penalties active, some pairs projected and some not,
    friction at its cap and below it."""
    from reference_step import proximity_geometry, vertex_masses

    kw, _ = make_case("contact")
    kind, verts, k = kw["proximity_kind"], kw["proximity_verts"], kw["proximity_stiffness"]
    assert (kind == 0).any() and (kind == 1).any()
    nrm, w, d = proximity_geometry(kind, kw["x"][verts])
    r, pt = kw["repulsion_thickness"], kw["projection_thickness"]
    assert (d < r).all()
    assert (d < pt).sum() >= 5 and (d > pt).sum() >= 5
    m = vertex_masses(kw["x"].shape[0], kw["faces"], kw["face_material"], kw["face_area"],
                      kw["density"])
    vrel = (w[:, :, None] * kw["v"][verts]).sum(1)
    vt = (vrel - nrm * (nrm * vrel).sum(1, keepdim=True)).norm(dim=1)
    fn = k * (r - d) ** 2 / (2 * r)
    capped = kw["friction"] * fn / vt >= 1 / (kw["dt"] * (w**2 / m[verts]).sum(1))
    assert capped.sum() >= 5 and (~capped).sum() >= 5


# --- C++ vs reference -------------------------------------------------------------------------


@pytest.mark.parametrize("kind,model", CASE_MODELS)
def test_forward_matches_reference(kind, model):
    kw, _ = make_case(kind, model=model)
    x1, v1 = run_op(kw)
    xr, vr = run_ref(kw)
    ex, ev = rel(x1, xr), rel(v1 - kw["v"], vr - kw["v"])
    record(REFERENCE, f"forward  {kind}/{model:6s} x' {ex:.2e}, v'-v {ev:.2e}")
    # the implicit contact: both solves converged to their tolerances (1e-11 and 1e-13 of the
    # potential's gradient), not to the same bits
    tol = 1e-9 if model == "implicit" else 1e-10
    assert ex < tol
    assert ev < tol  # relative to the velocity change, a stricter measure than to v'
    assert rel(v1, vr) < tol


def test_reference_refuses_what_it_does_not_model():
    """The dense reference computes what it models or raises: an unknown input, a model flag
    outside its set, or Newton iterations past the linearized step."""
    kw, _ = make_case("one", model="plain")
    with pytest.raises(TypeError, match="inputs it does not model: surface_tension"):
        run_ref(kw, surface_tension=1.0)
    with pytest.raises(ValueError, match="model flags it does not model: 0x100"):
        run_ref(kw, model_flags=256)
    with pytest.raises(ValueError, match="linearized step only"):
        run_ref(kw, newton_iterations=3)
    run_ref(kw, newton_iterations=1, newton_tol=1e-12)  # no physics: accepted


@pytest.mark.parametrize("kind,model", CASE_MODELS)
@pytest.mark.parametrize("seed", [0, 1])
def test_backward_matches_reference(kind, seed, model):
    kw, _ = make_case(kind, seed=seed, model=model)
    gen = torch.Generator().manual_seed(100 + seed)
    n = kw["x"].shape[0]
    wx, wv = torch.randn(n, 3, generator=gen, dtype=D), torch.randn(n, 3, generator=gen, dtype=D)
    grads = {}
    names = [k for k in DIFF if kw[k].numel()]
    for name, fn in (("op", run_op), ("ref", run_ref)):
        leaves = {k: kw[k].detach().clone().requires_grad_(True) for k in names}
        x1, v1 = fn(kw, **leaves)
        loss = (x1 * wx).sum() + (v1 * wv).sum()
        got = torch.autograd.grad(loss, [leaves[k] for k in names], allow_unused=True)
        # The reference leaves out the inputs of absent terms (friction without contact).
        grads[name] = [torch.zeros_like(leaves[k]) if g is None else g
                       for k, g in zip(names, got, strict=True)]
    for k, a, b in zip(names, grads["op"], grads["ref"], strict=True):
        assert a.shape == b.shape
        e = rel(a, b)
        record(REFERENCE, f"backward {kind}/{model:6s} seed {seed} {k:16s} {e:.2e}")
        assert e < (1e-8 if model != "implicit" else 3e-8), (k, e)


# --- gradcheck --------------------------------------------------------------------------------


def _central_jacobian(f, t, eps):
    cols = []
    flat = t.detach().reshape(-1)
    for j in range(flat.numel()):
        tp, tm = flat.clone(), flat.clone()
        tp[j] += eps
        tm[j] -= eps
        cols.append((f(tp.reshape(t.shape)) - f(tm.reshape(t.shape))) / (2 * eps))
    return torch.stack(cols, dim=1)


def _richardson_jacobian(f, t, eps):
    """Central differences at eps and eps/2 combined to cancel the eps^2 error term."""
    return (4 * _central_jacobian(f, t, eps / 2) - _central_jacobian(f, t, eps)) / 3


# Finite-difference steps: about 1e-6 of each input's scale.
GC_EPS = {"stretching": 1e-4, "handle_stiffness": 1e-4, "density": 1e-7, "friction": 1e-4,
          "obstacle_friction": 1e-4}


# Inputs that only act through proximity constraints: gradchecked on the contact cases below.
CONTACT_ONLY = ("obstacle_x", "obstacle_v", "friction", "obstacle_friction")


@pytest.mark.parametrize("name", [k for k in DIFF if k not in CONTACT_ONLY])
def test_gradcheck(name):
    kw, _ = make_case("one", model="paper" if name == "geometry_x" else "plain")

    def f(t):
        x1, v1 = run_op(kw, **{name: t})
        return torch.cat([x1.reshape(-1), v1.reshape(-1)])

    t0 = kw[name].detach().clone()
    eps = GC_EPS.get(name, 1e-6)
    assert torch.autograd.gradcheck(f, (t0.clone().requires_grad_(True),), eps=eps,
                                    atol=1e-7, rtol=1e-5)
    # The error itself: analytic Jacobian (one backward per output) vs central differences.
    analytic = torch.autograd.functional.jacobian(f, t0.clone()).reshape(-1, t0.numel())
    numeric = _central_jacobian(lambda t: f(t).detach(), t0, eps)
    err = rel(analytic, numeric)
    record("implicit_step: gradcheck, max |analytic - central FD| / max |FD|",
           f"{name:16s} {err:.2e}")
    assert err < 1e-6


RICHARDSON_EPS = {"density": 1e-5, "stretching": 1e-3, "friction": 1e-3, "obstacle_friction": 1e-3}
CONTACT_DIFF = ["x", "v", "geometry_x", "density", "stretching", "bending", "damping",
                "wind_velocity", "friction"]
OBSTACLE_DIFF = ["x", "v", "density", "obstacle_x", "obstacle_v", "obstacle_friction"]


def _gradcheck_contact(kind, model, name):
    kw, _ = make_case(kind, model=model)

    def f(t):
        x1, v1 = run_op(kw, **{name: t})
        return torch.cat([x1.reshape(-1), v1.reshape(-1)])

    t0 = kw[name].detach().clone()
    # Contact makes the step strongly curved in the positions (the cubic penalty, the
    # projection): plain central differences have a truncation error of ~1e-6 at steps where
    # rounding does not yet dominate, so gradcheck runs with looser tolerances, and the strict
    # comparison is with Richardson-extrapolated central differences (error O(eps^4)).
    eps = GC_EPS.get(name, 1e-6)
    assert torch.autograd.gradcheck(f, (t0.clone().requires_grad_(True),), eps=eps / 10,
                                    atol=1e-6, rtol=1e-4)
    analytic = torch.autograd.functional.jacobian(f, t0.clone()).reshape(-1, t0.numel())
    # the implicit contact's end-of-step penalty between two cloths is steeper still in the
    # positions: smaller steps
    steep = model == "implicit" and kind == "contact" and name == "x"
    fd_eps = RICHARDSON_EPS.get(name, eps) / (10 if steep else 1)
    numeric = _richardson_jacobian(lambda t: f(t).detach(), t0, fd_eps)
    assert numeric.abs().max() > 0  # the input acts on the step
    err = rel(analytic, numeric)
    record("implicit_step: gradcheck, max |analytic - central FD| / max |FD|",
           f"{name + f' ({kind}, {model})':16s} {err:.2e}")
    assert err < 1e-7
    torch.testing.assert_close(analytic, numeric, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("name", CONTACT_DIFF)
def test_gradcheck_contact_paper(name):
    """The step with proximity (penalty, friction below and at its cap, projection) and the
    paper's model options (stretching cache, signed bending angle, geometry positions)."""
    _gradcheck_contact("contact", "paper", name)


@pytest.mark.parametrize("name", OBSTACLE_DIFF)
def test_gradcheck_obstacle(name):
    """The step with cloth-obstacle proximity: repulsion, friction against a moving obstacle
    (its positions, velocities and coefficient), projection of the cloth alone."""
    _gradcheck_contact("obstacle", "plain", name)


@pytest.mark.parametrize("kind,name", [("contact", n) for n in ("x", "v", "density", "friction")]
                         + [("obstacle", n) for n in OBSTACLE_DIFF])
def test_gradcheck_implicit_contact(kind, name):
    """The step with the continuous pairs at the end of the step (ModelFlag.CONTACT_IMPLICIT):
    the implicit function theorem's gradient of the converged contact solve, through the
    pairs' clamped distances and the mollifier, the repulsion of the end positions and the
    friction of the end velocities."""
    _gradcheck_contact(kind, "implicit", name)


# --- opcheck ----------------------------------------------------------------------------------


def test_opcheck():
    kw, _ = make_case("one")
    args = [kw[k] for k in ops.STEP_TENSORS]
    args = [a.detach().clone().requires_grad_(True) if k in DIFF else a
            for k, a in zip(ops.STEP_TENSORS, args, strict=True)]
    # keep_factor=False: the calls opcheck makes directly on the op would otherwise leave
    # factors in the C++ registry (only the Python wrapper's autograd node frees them).
    gc.collect()  # factors of earlier tests' graphs that are garbage by now
    before = ops.factor_memory()["factors"]
    scalars = [kw[k] for k in ops.STEP_SCALARS]
    torch.library.opcheck(torch.ops.diffcloth.implicit_step, (*args, *scalars, False))
    gc.collect()
    assert ops.factor_memory()["factors"] == before


def test_opcheck_keep_factor():
    """keep_factor=True. test_aot_dispatch_dynamic is left out on purpose: the op's third
    output is the registry id of the factor it kept, a fresh number on every call, so eager and
    traced runs can never return equal outputs (the documented contract of that output; the
    two real outputs are covered by test_opcheck with keep_factor=False). Raw op calls with
    keep_factor=True outside autograd leave the kept factor to the caller (the Python wrapper
    only asks for one when a graph will own it), so this test does not check factor_memory."""
    kw, _ = make_case("one")
    args = [kw[k].detach().clone().requires_grad_(True) if k in DIFF else kw[k]
            for k in ops.STEP_TENSORS]
    scalars = [kw[k] for k in ops.STEP_SCALARS]
    torch.library.opcheck(torch.ops.diffcloth.implicit_step, (*args, *scalars, True),
                          test_utils=("test_schema", "test_autograd_registration",
                                      "test_faketensor"))


# --- gradient masks, kept factors -------------------------------------------------------------


def _loss_grads(kw, names, keep_factor=None, seed=5):
    gen = torch.Generator().manual_seed(seed)
    n = kw["x"].shape[0]
    wx, wv = torch.randn(n, 3, generator=gen, dtype=D), torch.randn(n, 3, generator=gen, dtype=D)
    leaves = {k: kw[k].detach().clone().requires_grad_(True) for k in names}
    x1, v1 = run_op(kw, keep_factor=keep_factor, **leaves)
    loss = (x1 * wx).sum() + (v1 * wv).sum()
    return dict(zip(names, torch.autograd.grad(loss, [leaves[k] for k in names]), strict=True))


@pytest.mark.parametrize("only", ["density", "stretching", "bending", "wind_velocity", "v"])
def test_only_needed_gradients(only):
    kw, _ = make_case("two")
    full = _loss_grads(kw, DIFF)
    single = _loss_grads(kw, [only])
    # Same up to rounding: without x requiring grad the C++ evaluates the element adjoints in
    # double instead of dual numbers, which changes the last bits.
    scale = float(full[only].abs().max())
    torch.testing.assert_close(single[only], full[only], rtol=1e-12, atol=1e-14 * scale)


def test_refactor_gives_identical_gradients():
    kw, _ = make_case("mixed")
    kept = _loss_grads(kw, DIFF, keep_factor=True)
    refactored = _loss_grads(kw, DIFF, keep_factor=False)
    for k in DIFF:
        torch.testing.assert_close(refactored[k], kept[k], rtol=1e-14, atol=0)


def test_factor_memory_returns_to_baseline():
    kw, _ = make_case("one")
    gc.collect()
    base = ops.factor_memory()
    x = kw["x"].clone().requires_grad_(True)
    # After backward.
    x1, v1 = run_op(kw, x=x)
    held = ops.factor_memory()
    assert held["factors"] == base["factors"] + 1 and held["bytes"] > base["bytes"]
    (x1.sum() + v1.sum()).backward()
    assert ops.factor_memory()["factors"] == base["factors"]
    assert ops.factor_memory()["bytes"] == base["bytes"]
    del x1, v1
    # Graph deleted without backward.
    x1, v1 = run_op(kw, x=x)
    assert ops.factor_memory()["factors"] == base["factors"] + 1
    del x1, v1
    gc.collect()
    assert ops.factor_memory() == base
    # keep_factor=False and no-grad calls keep nothing.
    x1, v1 = run_op(kw, x=x, keep_factor=False)
    assert ops.factor_memory()["factors"] == base["factors"]
    (x1.sum() + v1.sum()).backward()
    with torch.no_grad():
        run_op(kw, x=x)
    assert ops.factor_memory() == base


def test_retain_graph_second_backward_refactors():
    kw, _ = make_case("one")
    x = kw["x"].clone().requires_grad_(True)
    x1, v1 = run_op(kw, x=x)
    loss = (x1**2).sum() + v1.sum()
    (g1,) = torch.autograd.grad(loss, x, retain_graph=True)
    (g2,) = torch.autograd.grad(loss, x)
    torch.testing.assert_close(g2, g1, rtol=1e-14, atol=0)


def test_factor_memory_limit_falls_back_to_refactoring():
    kw, _ = make_case("one")
    ref = _loss_grads(kw, ["x", "density"])
    limit = ops.factor_memory()["limit_bytes"]
    try:
        ops.set_factor_memory_limit(0)
        got = _loss_grads(kw, ["x", "density"])
    finally:
        ops.set_factor_memory_limit(limit)
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], rtol=1e-14, atol=0)


# --- bad input --------------------------------------------------------------------------------


def _raises(kw, name, **changes):
    with pytest.raises((RuntimeError, ValueError, TypeError)) as info:
        run_op(kw, **changes)
    assert re.search(rf"\b{name}\b", str(info.value)), str(info.value)
    return str(info.value)


def test_missing_and_unknown_inputs_are_named():
    kw, _ = make_case("one")
    kw = dict(kw)
    kw.pop("density")
    with pytest.raises(TypeError, match=r"missing inputs \['density'\], unknown inputs "
                                        r"\['dens'\]"):
        ops.implicit_step(**kw, dens=1.0)


def test_step_without_tape_equals_the_taped_step_and_keeps_no_graph():
    """Without a tape (no grad mode, or no input requiring grad) the op's kernel runs directly,
    not through the autograd formula: the same values, no graph, no factor kept."""
    kw, _ = make_case("contact")
    taped = dict(kw, density=kw["density"].clone().requires_grad_(True))
    x_t, v_t, report_t = ops.implicit_step(**taped, return_info=True)
    assert x_t.requires_grad and v_t.grad_fn is not None
    held = ops.factor_memory()["factors"]
    with torch.no_grad():
        x_n, v_n, report_n = ops.implicit_step(**taped, return_info=True)
    x_p, v_p = ops.implicit_step(**kw)  # grad mode on, nothing requiring grad
    assert ops.factor_memory()["factors"] == held
    for x, v in ((x_n, v_n), (x_p, v_p)):
        assert not x.requires_grad and v.grad_fn is None
        assert torch.equal(x, x_t.detach()) and torch.equal(v, v_t.detach())
    assert report_n.iterations == report_t.iterations
    assert report_n.assembly_elements == report_t.assembly_elements
    # the simulator's report, built when first read, is the same report
    x_d, v_d, deferred = ops._implicit_step_deferred(**kw)
    assert torch.equal(x_d, x_p) and deferred().assembly_elements == report_t.assembly_elements


def test_bad_dtype():
    kw, _ = make_case("one")
    _raises(kw, "x", x=kw["x"].float())
    _raises(kw, "v", v=kw["v"].float())
    _raises(kw, "density", density=kw["density"].float())
    _raises(kw, "handle_nodes", handle_nodes=kw["handle_nodes"].int())


def test_bad_shapes():
    kw, _ = make_case("one")
    n = kw["x"].shape[0]
    _raises(kw, "v", v=kw["v"][:-1])
    _raises(kw, "x", x=kw["x"].reshape(-1))
    _raises(kw, "stretching", stretching=kw["stretching"][:, :, :3])
    _raises(kw, "bending", bending=kw["bending"][:, :2])
    _raises(kw, "external_force", external_force=torch.zeros(n + 1, 3, dtype=D))
    _raises(kw, "handle_targets", handle_targets=torch.zeros(3, 3, dtype=D))
    _raises(kw, "gravity", gravity=torch.zeros(2, dtype=D))


@pytest.mark.parametrize("name", ["x", "v", "density", "stretching"])
def test_nan_input(name):
    kw, _ = make_case("one")
    bad = kw[name].clone()
    bad.view(-1)[bad.numel() // 2] = float("nan")
    msg = _raises(kw, name, **{name: bad})
    assert "non-finite" in msg


def test_negative_density_and_bad_handle():
    kw, _ = make_case("one")
    _raises(kw, "density", density=-kw["density"])
    n = kw["x"].shape[0]
    _raises(kw, "handle_nodes", handle_nodes=torch.tensor([0, n]))
    _raises(kw, "handle_nodes", handle_nodes=torch.tensor([-1, 2]))




def test_collapsed_elements_stay_finite():
    """A state where an edge and a face have collapsed to a point: the hinges touching them
    have no dihedral angle and must exert no force (not read outside the tables)."""
    from diffcloth import Cloth, Material, Scene, Simulator
    from diffcloth.mesh import grid

    sim = Simulator(Scene(cloths=[Cloth(grid(2, 2, size=0.5), Material.preset("gray-interlock"))],
                          disable=["collisions"]))
    state = sim.reset()
    x = state.x.clone()
    x[1] = x[0]  # collapse the edge (0, 1)
    x[4] = x[0]  # and the faces around vertex 4
    x = x.requires_grad_()
    nxt = sim.step(type(state)(x=x, v=state.v))
    assert torch.isfinite(nxt.x).all() and torch.isfinite(nxt.v).all()
    nxt.x.sum().backward()
    assert torch.isfinite(x.grad).all()
