"""Newton iterations of the implicit step (``newton_iterations > 1``): the converged step
solves the implicit Euler equations (checked against the dense reference's forces), the
default is the linearized step unchanged, and the backward is the implicit function theorem's
exact gradient of the converged solution (against central differences, every input)."""

import pytest
import torch
from reference_step import reference_forces, vertex_masses
from summary import record
from test_step import DIFF, GC_EPS, _central_jacobian, make_case, rel, run_op

import diffcloth as dc
from diffcloth import ops
from diffcloth.mesh import grid

D = torch.float64
SUMMARY = "Newton iterations: converged step and its gradient"
CONVERGED = dict(newton_iterations=200, newton_tol=1e-12)
# Finite-difference steps: the converged forward is exact to its tolerance only, so the steps
# are larger than the linearized step's (about 1e-5 of each input's scale).
# central-difference steps: the converged step's outputs carry the Newton tolerance's rounding,
# so an input whose effect is small (the obstacle's velocity) takes a larger step (1e-5: 1.1e-6
# against the analytic Jacobian, 1.2e-5 at 1e-6 and 8.2e-5 at 1e-7)
NEWTON_EPS = {**GC_EPS, "gravity": 1e-4, "handle_stiffness": 1e-2, "stretching": 1e-3,
              "obstacle_v": 1e-5}


def residual(kw, v1):
    """R(w) = M (w - v) - dt F(x + dt w) of the dense reference (no wind, no damping)."""
    kw = {k: t.detach() if isinstance(t, torch.Tensor) else t for k, t in kw.items()}
    m = vertex_masses(kw["x"].shape[0], kw["faces"], kw["face_material"], kw["face_area"],
                      kw["density"])
    xe = kw["x"] + kw["dt"] * v1
    force = reference_forces(**dict(kw, x=xe))
    return m[:, None] * (v1 - kw["v"]) - kw["dt"] * force, m


def no_wind_case():
    kw, sim = make_case("one")
    kw.update(wind_density=torch.tensor(0.0, dtype=D), wind_drag=torch.tensor(0.0, dtype=D),
              damping=torch.zeros_like(kw["damping"]))
    return kw, sim


def jacobian_error(kw, name):
    """max |analytic - central FD| / max |FD| of the step's outputs with respect to ``name``."""

    def f(t):
        x1, v1 = run_op(kw, **{name: t})
        return torch.cat([x1.reshape(-1), v1.reshape(-1)])

    t0 = kw[name].detach().clone()
    analytic = torch.autograd.functional.jacobian(f, t0.clone()).reshape(-1, t0.numel())
    numeric = _central_jacobian(lambda t: f(t).detach(), t0, NEWTON_EPS.get(name, 1e-6))
    assert numeric.abs().max() > 0  # the input acts on the step
    return rel(analytic, numeric)


def test_one_iteration_is_the_linearized_step():
    kw, _ = make_case("one")
    x1, v1, info = ops.implicit_step(**kw, return_info=True)
    assert (info.iterations, info.residual) == (1, -1.0)
    x2, v2 = ops.implicit_step(**{k: v for k, v in kw.items()
                                  if k not in ("newton_iterations", "newton_tol")})
    assert torch.equal(x1, x2) and torch.equal(v1, v2)


def test_converged_step_solves_the_implicit_euler_equations():
    kw, _ = no_wind_case()
    _, v_lin = run_op(kw)
    _, v1, report = ops.implicit_step(**dict(kw, **CONVERGED), return_info=True)
    iterations, res = report.iterations, report.residual
    r_lin, m = residual(kw, v_lin.detach())
    r, _ = residual(kw, v1.detach())
    scale = (m[:, None] * (v1.detach() - kw["v"].detach())).norm()
    record(SUMMARY, f"3x3 cloth, dt {kw['dt']}: linearized step residual "
           f"{float(r_lin.norm() / scale):.2e}, converged {float(r.norm() / scale):.2e} in "
           f"{iterations} iterations (reported {res:.2e})")
    assert res <= 1e-12 and iterations < 200
    assert float(r.norm() / scale) < 1e-11
    assert float(r_lin.norm() / scale) > 1e-4  # the linearized step is not the solution


def test_residual_decreases_with_iterations():
    kw, _ = make_case("one")
    res = [ops.implicit_step(**dict(kw, newton_iterations=k), return_info=True)[2][1]
           for k in (2, 4, 8, 16)]
    assert all(b < a for a, b in zip(res, res[1:], strict=False))


@pytest.mark.parametrize("name", [k for k in DIFF if k not in ("friction", "obstacle_friction",
                                                                 "obstacle_x", "obstacle_v")])
def test_gradient_of_the_converged_step(name):
    kw, _ = make_case("one", model="paper" if name == "geometry_x" else "plain")
    kw.update(CONVERGED)
    err = jacobian_error(kw, name)
    record(SUMMARY, f"gradient of the converged step vs central FD: {name:16s} {err:.2e}")
    assert err < 1e-6


@pytest.mark.parametrize("name", ["x", "v", "density", "obstacle_x", "obstacle_v",
                                  "obstacle_friction"])
def test_gradient_of_the_converged_step_with_an_obstacle(name):
    """Cloth-obstacle repulsion, friction against the moving obstacle and the projection."""
    kw, _ = make_case("obstacle")
    kw.update(CONVERGED)
    assert ops.implicit_step(**kw, return_info=True)[2][1] <= 1e-12
    assert jacobian_error(kw, name) < 1e-5


def test_gradcheck_converged_step():
    kw, _ = make_case("one")
    kw.update(CONVERGED)

    def f(t):
        x1, v1 = run_op(kw, v=t)
        return torch.cat([x1.reshape(-1), v1.reshape(-1)])

    assert torch.autograd.gradcheck(f, (kw["v"].detach().clone().requires_grad_(True),),
                                    eps=1e-5, atol=1e-6, rtol=1e-4)


def hanging_scene():
    cloth = dc.Cloth(grid(6, 6, size=0.5, plane="xz"), dc.Material.preset("gray-interlock"))
    return dc.Scene(cloths=[cloth], handles=[dc.Handle([42, 48])],
                    wind=dc.Wind(velocity=[0.0, 3.0, 0.0]), disable=["collisions"])


def test_simulator_reports_the_iterations():
    scene = hanging_scene()
    sim = dc.Simulator(scene, newton_iterations=100, newton_tol=1e-9)
    state = sim.reset()
    for _ in range(4):
        state = sim.step(state)
        assert 1 < state.status.newton_iterations <= 100
        assert 0 <= state.status.newton_residual <= 1e-9
    plain = dc.Simulator(scene).step(dc.Simulator(scene).reset())
    assert (plain.status.newton_iterations, plain.status.newton_residual) == (1, -1.0)


@pytest.mark.parametrize("bad, match", [
    (dict(newton_iterations=0), "newton_iterations must be a positive integer, got 0"),
    (dict(newton_iterations=2.5), "newton_iterations must be a positive integer, got 2.5"),
    (dict(newton_tol=-1.0), r"newton_tol must be a finite number >= 0, got -1\.0"),
    (dict(newton_tol=float("nan")), "newton_tol must be a finite number >= 0, got nan"),
])
def test_bad_newton_settings(bad, match):
    with pytest.raises(ValueError, match=match):
        dc.Simulator(hanging_scene(), **bad)


def test_rollout_gradient_matches_finite_differences():
    """Five converged steps of the hanging cloth in wind: d(loss)/d(density) and
    d(loss)/d(wind velocity) against central differences."""
    scene = hanging_scene()
    sim = dc.Simulator(scene, newton_iterations=100, newton_tol=1e-13)
    params = sim.parameters()
    target = sim.reset().x + 0.01

    def loss(density, wind):
        X = sim.rollout(5, params=params.replace(density=density, wind_velocity=wind))
        return ((X[-1] - target) ** 2).sum()

    d0, w0 = params.density.detach().clone(), params.wind_velocity.detach().clone()
    d, w = d0.clone().requires_grad_(True), w0.clone().requires_grad_(True)
    gd, gw = torch.autograd.grad(loss(d, w), [d, w])
    with torch.no_grad():
        h = 1e-6
        fd_d = (loss(d0 + h, w0) - loss(d0 - h, w0)) / (2 * h)
        e = torch.tensor([0.0, 1e-5, 0.0], dtype=D)
        fd_w = (loss(d0, w0 + e) - loss(d0, w0 - e)) / (2 * 1e-5)
    err_d = float((gd - fd_d).abs().max() / fd_d.abs().max())
    err_w = abs(float(gw[1] - fd_w)) / abs(float(fd_w))
    record(SUMMARY, f"5 converged steps, loss gradient vs central FD: density {err_d:.2e}, "
           f"wind velocity {err_w:.2e}")
    assert err_d < 1e-6 and err_w < 1e-6
