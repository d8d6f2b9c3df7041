"""Tests of factor reuse (``ModelOptions(linear_solver="reuse")``, csrc/core/factor_reuse.h):
the step's systems solved by conjugate gradients preconditioned with a recent factor equal the
direct solve's results and gradients (the wind scene, the implicit contact, a batch on two
threads), the op's gradcheck and a central difference with it on, and the refactorizations: a
pattern change, a factor made stale, a fallback."""

import dataclasses
import warnings

import pytest
import torch
from test_step import make_case

import diffcloth as dc
from diffcloth import obstacles, ops
from diffcloth.builtin_scenes import wind_scene

D = torch.float64
REUSE = int(ops.ModelFlag.LINEAR_SOLVER_REUSE)


def reuse(scene: dc.Scene) -> dc.Scene:
    return dataclasses.replace(scene, model=dataclasses.replace(scene.model,
                                                                linear_solver="reuse"))


def relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def counts_of(run):
    """``run()``'s result and the linear solves it did, forward and backward."""
    f0, b0 = ops.solver_totals(False), ops.solver_totals(True)
    out = run()
    f1, b1 = ops.solver_totals(False), ops.solver_totals(True)
    return out, {k: f1[k] - f0[k] for k in f1}, {k: b1[k] - b0[k] for k in b1}


def test_model_option():
    assert dc.ModelOptions().linear_solver == "direct"
    assert dc.ModelOptions(linear_solver="reuse").flags & REUSE
    assert not dc.ModelOptions().flags & REUSE
    with pytest.raises(ValueError, match="linear_solver"):
        dc.ModelOptions(linear_solver="iterative")


def rollout_with_gradient(scene: dc.Scene, steps: int):
    """The trajectory of ``steps`` steps and the gradient of a loss on it by the density."""
    material = scene.cloths[0].material
    material.density.requires_grad_(True)
    try:
        sim = dc.Simulator(scene)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            traj = sim.rollout(steps)
        loss = (traj * torch.linspace(0.0, 1.0, traj.numel(), dtype=D).view_as(traj)).sum()
        (grad,) = torch.autograd.grad(loss, material.density)
    finally:
        material.density.requires_grad_(False)
    return traj.detach(), grad


def falling_cloth() -> dc.Scene:
    """A flat cloth falling freely: its matrix hardly changes from step to step."""
    cloth = dc.Cloth(dc.grid(8, 8, size=1.0), dc.Material.preset("gray-interlock"))
    return dc.Scene(cloths=[cloth], frame_time=0.02, frame_steps=1, disable=["collisions"])


def test_slowly_changing_matrix_reuses_the_factor():
    """20 steps of a falling cloth: one factorization, then the conjugate gradients with its
    factor in a few iterations, forward and backward; the results and the gradient equal the
    direct solve's to 1e-10."""
    scene = falling_cloth()
    direct, fd, bd = counts_of(lambda: rollout_with_gradient(scene, 20))
    reused, fr, br = counts_of(lambda: rollout_with_gradient(reuse(scene), 20))
    assert relative(reused[0], direct[0]) < 1e-10
    assert relative(reused[1], direct[1]) < 1e-10
    assert fd["factorizations"] == 20 and fd["pcg_solves"] == 0
    assert fr["factorizations"] == 1 and fr["pcg_solves"] == 19 and fr["fallbacks"] == 0
    assert fr["cg_iterations"] <= 3 * 19
    assert br["factorizations"] == 0 and br["pcg_solves"] == 19 and br["fallbacks"] == 0


def test_wind_scene_equals_direct():
    """20 steps of the flapping cloth in wind, whose stiff matrix turns with the cloth from
    step to step: the factor is reused, or refactored (stale or not converging: counted), and
    the results and the gradient equal the direct solve's to 1e-10."""
    scene = wind_scene(resolution=8, frames=10)
    direct, fd, _ = counts_of(lambda: rollout_with_gradient(scene, 20))
    reused, fr, br = counts_of(lambda: rollout_with_gradient(reuse(scene), 20))
    assert relative(reused[0], direct[0]) < 1e-10
    assert relative(reused[1], direct[1]) < 1e-10
    assert fd["factorizations"] == 20
    assert fr["pcg_solves"] > 0
    # every step solved once: by its own factor (after a fallback too), or by the conjugate
    # gradients that converged
    assert fr["factorizations"] + fr["pcg_solves"] - fr["fallbacks"] == 20
    assert br["factorizations"] == br["fallbacks"]


def drape(n: int = 8) -> dc.Scene:
    sphere = obstacles.uv_sphere(radius=0.25, rings=8, segments=16)
    cloth = dc.Cloth(dc.grid(n, n, size=1.0, origin=(-0.5, -0.5, 0.27)),
                     dc.Material.preset("gray-interlock"))
    return dc.Scene(cloths=[cloth], obstacles=[dc.Obstacle(dc.Mesh(*sphere))],
                    frame_time=0.02, frame_steps=1, self_collision=True, proximity=True)


def test_implicit_contact_equals_direct():
    """The sphere drape with the implicit contact (proximity pairs, their patterns changing):
    the results and the gradient equal the direct solve's, with fewer factorizations."""
    scene = drape()
    direct, fd, _ = counts_of(lambda: rollout_with_gradient(scene, 12))
    reused, fr, br = counts_of(lambda: rollout_with_gradient(reuse(scene), 12))
    assert relative(reused[0], direct[0]) < 1e-10
    assert relative(reused[1], direct[1]) < 1e-8
    assert fr["factorizations"] < fd["factorizations"]
    assert br["pcg_solves"] > 0


@pytest.mark.parametrize("kind", ["one", "contact"])
def test_op_gradcheck(kind):
    """The op with the flag on: every call after the first solves with the previous call's
    factor (a perturbed matrix), the backward by the conjugate gradients too. A second backward
    of one step (gradcheck's reentrancy check) finds its factor released and refactors: the
    direct solve's result, equal to the conjugate gradients' to rounding (nondet_tol)."""
    kw, _ = make_case(kind, model="implicit" if kind == "contact" else "plain")
    kw = {**kw, "model_flags": kw["model_flags"] | REUSE, "topology_key": ops.new_topology_key()}
    f0 = ops.solver_totals(True)

    def f(v):
        x1, v1 = ops.implicit_step(**{**kw, "v": v})
        return torch.cat([x1.reshape(-1), v1.reshape(-1)])

    v0 = kw["v"].detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (v0,), eps=1e-6, atol=1e-7, rtol=1e-5, nondet_tol=1e-11)
    assert ops.solver_totals(True)["pcg_solves"] > f0["pcg_solves"]


def test_central_difference():
    """d(loss)/d(v0) of 6 steps of the wind scene with reuse against a central difference."""
    scene = reuse(wind_scene(resolution=6, frames=3))
    sim = dc.Simulator(scene)
    s0 = sim.reset()
    gen = torch.Generator().manual_seed(3)
    v0 = 0.1 * torch.randn(s0.v.shape, generator=gen, dtype=D)
    d = torch.randn(s0.v.shape, generator=gen, dtype=D)

    def loss(v):
        state = dataclasses.replace(s0, v=v)
        for _ in range(6):
            state = sim.step(state)
        return (state.x * torch.linspace(0.0, 1.0, state.x.numel(), dtype=D).view_as(
            state.x)).sum() + state.v.square().sum()

    v = v0.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(loss(v), v)
    h = 1e-6
    with torch.no_grad():
        fd = (loss(v0 + h * d) - loss(v0 - h * d)) / (2 * h)
    assert float((g * d).sum()) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.parametrize("threads", [1, 2])
def test_batch_equals_direct(threads):
    """A batch of three scenes, each with its own recent factor, on 1 and 2 threads: equal to
    the direct batch's results and gradients."""
    scenes = [wind_scene(material=m, resolution=8, wind_speed=w, frames=3)
              for m, w in [("gray-interlock", 5.0), ("11oz-black-denim", 2.0),
                           ("white-swim-solid", 8.0)]]
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        results = []
        for group in (scenes, [reuse(s) for s in scenes]):
            batch = dc.BatchSimulator(group)
            states = batch.reset()
            vs = [s.v.clone().requires_grad_(True) for s in states]
            traj = batch.rollout(6, states=[dataclasses.replace(s, v=v)
                                            for s, v in zip(states, vs, strict=True)])
            g = torch.autograd.grad(traj.square().sum(), vs)
            results.append((traj.detach(), torch.stack(g)))
    finally:
        torch.set_num_threads(old)
    (td, gd), (tr, gr) = results
    assert relative(tr, td) < 1e-10
    assert relative(gr, gd) < 1e-10


def test_pattern_change_refactors():
    """A step whose pattern differs from the recent factor's (new proximity pairs, then none
    again) factors; a step of the same pattern reuses."""
    kw, _ = make_case("contact", model="continuous")
    kw = {**kw, "model_flags": kw["model_flags"] | REUSE, "topology_key": ops.new_topology_key()}
    plain = {**kw, "proximity_verts": kw["proximity_verts"][:0],
             "proximity_kind": kw["proximity_kind"][:0],
             "proximity_stiffness": kw["proximity_stiffness"][:0]}
    assert kw["proximity_verts"].shape[0] > 0
    factorizations = []
    for args in (plain, plain, kw, kw, plain):
        _, f, _ = counts_of(lambda a=args: ops.implicit_step(**a))
        factorizations.append(f["factorizations"])
    assert factorizations[1:] == [0, 1, 0, 1]


def test_stale_and_fallback_refactor():
    """A matrix far from the recent factor's (the stiffness 10^4 times larger): the conjugate
    gradients do not converge within their bound, the step refactors and says so, and its
    result equals the direct solve's."""
    kw, _ = make_case("one")
    kw = {**kw, "model_flags": kw["model_flags"] | REUSE, "topology_key": ops.new_topology_key()}
    ops.implicit_step(**kw)
    stiff = {**kw, "stretching": kw["stretching"] * 1e4, "bending": kw["bending"] * 1e4}
    (x1, v1), f, _ = counts_of(lambda: ops.implicit_step(**stiff))
    assert f["fallbacks"] == 1 and f["factorizations"] == 1
    x2, v2 = ops.implicit_step(**{**stiff, "model_flags": kw["model_flags"] & ~REUSE})
    assert relative(v1, v2) < 1e-12 and relative(x1, x2) < 1e-12
