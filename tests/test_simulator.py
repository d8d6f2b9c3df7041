"""Tests of diffcloth.Simulator: free fall, static equilibrium, rollout gradients vs finite
differences, stability under stiff / fast / degenerate inputs, input validation."""


import pytest
import torch
from reference_step import reference_forces, vertex_masses
from summary import record

from diffcloth import Cloth, Handle, Material, Mesh, Scene, Simulator, State, Wind
from diffcloth.mesh import grid, grid_corners

D = torch.float64
G = (0.0, 0.0, -9.8)


def hanging_scene(nx=4, size=1.0, material=None, wind=(0.0, 0.0, 0.0), dt=0.01, mesh=None,
                  held=None, **scene_kw):
    """A cloth in the xz plane (vertical) held by its two top corners."""
    mesh = grid(nx, nx, size=size, plane="xz") if mesh is None else mesh
    if held is None:
        c = grid_corners(nx, nx)
        held = [c["top_left"], c["top_right"]]
    material = Material.preset("11oz-black-denim") if material is None else material
    return Scene(cloths=[Cloth(mesh, material)], handles=[Handle(held)],
                 wind=Wind(velocity=wind), gravity=G, frame_time=dt, frame_steps=1, **scene_kw)


def step_kwargs(sim, state):
    """What Simulator.step passes to the op (no controls, all handles active), for the
    reference's force function."""
    m = sim.model
    return dict(
        x=state.x, v=state.v, faces=m.faces, face_material=m.face_material, dm_inv=m.dm_inv,
        face_area=m.face_area, hinges=m.hinges, hinge_material=m.hinge_material,
        hinge_data=m.hinge_data, **sim.parameters().as_dict(),
        external_force=torch.zeros_like(state.x), handle_nodes=sim.handle_nodes,
        handle_targets=sim.handle_targets(state.time))


# --- free fall --------------------------------------------------------------------------------


def free_fall_sim(dt):
    mesh = grid(4, 4, size=0.5)
    v0 = torch.tensor([0.3, -0.2, 1.5], dtype=D)
    scene = Scene(cloths=[Cloth(mesh, Material.preset("11oz-black-denim", damping=0.01),
                                velocity=v0)],
                  wind=Wind(density=0.0), gravity=G, frame_time=dt, frame_steps=1)
    return Simulator(scene), v0


def test_free_fall_exact():
    dt, n = 0.01, 30
    sim, v0 = free_fall_sim(dt)
    traj = sim.rollout(n)
    g = torch.tensor(G, dtype=D)
    x0 = sim.model.x0
    for k in range(n + 1):
        expected = x0 + k * dt * v0 + k * (k + 1) / 2 * dt**2 * g
        assert (traj[k] - expected).abs().max() < 1e-12, k
    expected_v = v0 + n * dt * g
    assert (sim.last_state.v - expected_v).abs().max() < 1e-12


def test_free_fall_first_order_convergence():
    T = 0.4
    g = torch.tensor(G, dtype=D)
    errors = []
    for steps in (10, 20, 40, 80):
        sim, v0 = free_fall_sim(T / steps)
        x = sim.rollout(steps)[-1]
        exact = sim.model.x0 + v0 * T + g * T**2 / 2
        errors.append(float((x - exact).norm(dim=1).max()))
    # Implicit Euler: error g T dt / 2, first order.
    for e, dt in zip(errors, (T / 10, T / 20, T / 40, T / 80)):
        assert e == pytest.approx(9.8 * T * dt / 2, rel=1e-9)
    for a, b in zip(errors, errors[1:]):
        assert a / b == pytest.approx(2.0, rel=1e-8)


# --- static equilibrium -----------------------------------------------------------------------


@pytest.mark.slow
def test_hanging_cloth_reaches_static_equilibrium():
    """Two corners held, no wind: the linearized implicit step's fixed point (v = 0) is f = 0,
    the static equilibrium. Measured (3x3 grid, damping 0.05 s): dt = 0.03 reaches 3e-8 of the
    weight in 2000 steps and 1e-10 in 3000; larger steps converge worse (dt = 0.05: 1e-6 after
    3000 steps; dt >= 0.1 keeps oscillating at 1e-2 to 0.4, the step being a Gauss-Newton
    iteration on a non-smooth model), so the test uses dt = 0.03."""
    material = Material.preset("11oz-black-denim", damping=0.05)
    sim = Simulator(hanging_scene(nx=3, material=material, dt=0.03))
    sim.scene.wind.density = torch.tensor(0.0, dtype=D)
    state = sim.reset()
    weight = float(vertex_masses(sim.num_vertices, sim.model.faces, sim.model.face_material,
                                 sim.model.face_area, sim.parameters().density).sum()) * 9.8
    with torch.no_grad():
        for _ in range(2500):
            state = sim.step(state)
        f = reference_forces(**step_kwargs(sim, state))
    residual = float(f.norm(dim=1).max())
    record("hanging cloth at rest", f"max |f| / weight = {residual / weight:.2e}, "
           f"max |v| = {float(state.v.abs().max()):.2e}")
    assert residual < 1e-6 * weight
    assert float(state.v.abs().max()) < 1e-6
    # It did sag: the held corners stay, the bottom came down.
    assert float(state.x[:, 2].min()) < float(sim.model.x0[:, 2].min())


# --- rollout gradients vs finite differences ---------------------------------------------------


def wind_rollout_setup():
    material = Material.preset("11oz-black-denim", damping=0.002).clone(requires_grad=True)
    scene = hanging_scene(nx=4, material=material, wind=(0.0, 3.0, 0.5), dt=0.01)
    scene.wind.velocity.requires_grad_(True)
    sim = Simulator(scene)
    gen = torch.Generator().manual_seed(7)
    steps = 20
    weights = torch.randn(steps + 1, sim.num_vertices, 3, generator=gen, dtype=D)
    v0 = 0.1 * torch.randn(sim.num_vertices, 3, generator=gen, dtype=D)
    return sim, material, weights, v0, steps


def _wind_loss(sim, weights, v0, steps):
    s0 = sim.reset()
    traj = sim.rollout(steps, state=State(x=s0.x, v=v0))
    return (traj * weights).sum()


@pytest.mark.slow
def test_rollout_gradients_match_finite_differences():
    sim, mat, weights, v0, steps = wind_rollout_setup()
    v0 = v0.clone().requires_grad_(True)
    wind = sim.scene.wind.velocity
    loss = _wind_loss(sim, weights, v0, steps)
    g_density, g_stretch, g_bend, g_wind, g_v0 = torch.autograd.grad(
        loss, [mat.density, mat.stretching, mat.bending, wind, v0])
    direction = torch.randn(v0.shape, generator=torch.Generator().manual_seed(3), dtype=D)

    def fd(tensor, index, h):
        """Central difference of the loss along ``index`` of ``tensor`` (modified in place)."""
        with torch.no_grad():
            base = tensor.detach().clone()
            out = []
            for sign in (1, -1):
                tensor.copy_(base)
                if index is None:  # the direction for v0
                    tensor.add_(sign * h * direction)
                else:
                    tensor[index] += sign * h
                out.append(float(_wind_loss(sim, weights, v0, steps)))
            tensor.copy_(base)
        return (out[0] - out[1]) / (2 * h)

    checks = {
        "density": (float(g_density), fd(mat.density, (), 1e-5 * float(mat.density.detach()))),
        "stretching[1,0]": (float(g_stretch[1, 0]),
                            fd(mat.stretching, (1, 0),
                               1e-4 * float(mat.stretching.detach()[1, 0]))),
        "stretching[0,2]": (float(g_stretch[0, 2]),
                            fd(mat.stretching, (0, 2),
                               1e-4 * float(mat.stretching.detach()[0, 2]))),
        "bending[0,0]": (float(g_bend[0, 0]),
                         fd(mat.bending, (0, 0), 1e-3 * float(mat.bending.detach()[0, 0]))),
        "wind[1]": (float(g_wind[1]), fd(wind, 1, 1e-5)),
        "wind[2]": (float(g_wind[2]), fd(wind, 2, 1e-5)),
        "v0 . u": (float((g_v0 * direction).sum()), fd(v0, None, 1e-5)),
    }
    for name, (ad, num) in checks.items():
        err = abs(ad - num) / abs(num)
        record("rollout gradients: |autograd - central FD| / |FD|", f"{name:16s} {err:.1e}")
        assert err < 1e-6, name


# --- stability --------------------------------------------------------------------------------


def _check_stable(sim, steps, state=None, max_extent=10.0, max_speed=100.0):
    """Roll out with gradients; no NaN/Inf, positions and speeds bounded, finite gradients
    w.r.t. the density and the initial velocity."""
    mat = sim.scene.cloths[0].material
    mat.density.requires_grad_(True)
    s0 = sim.reset() if state is None else state
    v0 = s0.v.detach().clone().requires_grad_(True)
    traj, last = sim.rollout(steps, state=State(x=s0.x, v=v0), return_state=True)
    assert torch.isfinite(traj).all()
    v = last.v
    assert torch.isfinite(v).all()
    assert float((traj - traj[0]).detach().abs().max()) < max_extent
    assert float(v.detach().norm(dim=1).max()) < max_speed
    m = vertex_masses(sim.num_vertices, sim.model.faces, sim.model.face_material,
                      sim.model.face_area, sim.parameters().density.detach())
    kinetic = 0.5 * float((m[:, None] * v.detach() ** 2).sum())
    loss = traj[-1].sum() + v.sum()
    g_density, g_v0 = torch.autograd.grad(loss, [mat.density, v0])
    assert torch.isfinite(g_density).all() and torch.isfinite(g_v0).all()
    return traj, kinetic


@pytest.mark.parametrize("which", ["stretching_mult", "bending_mult"])
def test_stability_stiff_material(which):
    material = Material.preset("11oz-black-denim", **{which: 1000.0})
    sim = Simulator(hanging_scene(nx=4, material=material, wind=(0.0, 5.0, 0.0)))
    traj, kinetic = _check_stable(sim, 30)
    # Bounded energy: far below the potential energy the cloth could release (m g * 1 m).
    total_mass = float(sim.parameters().density.detach()[0]) * 1.0
    assert kinetic < total_mass * 9.8 * 1.0


@pytest.mark.parametrize("dt", [1e-3, 0.01, 0.05])
def test_stability_time_steps(dt):
    sim = Simulator(hanging_scene(nx=4, dt=dt, wind=(0.0, 5.0, 0.0)))
    steps = max(10, int(round(0.2 / dt)))
    traj, kinetic = _check_stable(sim, steps)
    total_mass = float(sim.parameters().density.detach()[0])
    # Gravity (and the wind) can release at most about m g * 1 m in 0.2 s of fall.
    assert kinetic < total_mass * 9.8 * 1.0 + 5.0


def test_stability_fast_initial_velocity():
    material = Material.preset("11oz-black-denim")
    scene = hanging_scene(nx=4, material=material)
    scene.cloths[0].velocity = torch.tensor([20.0, 0.0, 0.0], dtype=D)
    sim = Simulator(scene)
    traj, kinetic = _check_stable(sim, 30, max_speed=40.0)
    total_mass = float(sim.parameters().density.detach()[0])
    # No energy gain: at most the initial kinetic energy plus what gravity gave.
    assert kinetic <= 0.5 * total_mass * 20.0**2 + total_mass * 9.8 * 2.0


def test_stability_compressed_start():
    base = grid(4, 4, size=1.0)
    gen = torch.Generator().manual_seed(0)
    x = base.vertices * torch.tensor([0.5, 0.5, 1.0], dtype=D)
    x = x + 1e-3 * torch.randn(x.shape, generator=gen, dtype=D) * torch.tensor([0, 0, 1.0], dtype=D)
    mesh = Mesh(x, base.faces, uv=base.uv)
    scene = Scene(cloths=[Cloth(mesh, Material.preset("11oz-black-denim"))], gravity=G,
                  frame_time=0.01, frame_steps=1)
    sim = Simulator(scene)
    traj, _ = _check_stable(sim, 30)
    traj = traj.detach()
    # It expands back towards its rest size.
    span0 = float(traj[0, :, 0].max() - traj[0, :, 0].min())
    span1 = float(traj[-1, :, 0].max() - traj[-1, :, 0].min())
    assert span1 > span0


def sliver_mesh(thin=1e-4):
    """A unit square (vertical, xz) split into four triangles, one of them a sliver of height
    ``thin``: A(0,0) B(1,0) E(0.5,thin) C(1,1) D(0,1) with faces ABE (sliver), AED, EBC, ECD."""
    uv = torch.tensor([[0, 0], [1, 0], [0.5, thin], [1, 1], [0, 1]], dtype=D)
    x = torch.stack([uv[:, 0], torch.zeros(5, dtype=D), uv[:, 1]], dim=1)
    faces = torch.tensor([[0, 1, 2], [0, 2, 4], [2, 1, 3], [2, 3, 4]])
    return Mesh(x, faces, uv=uv)


def test_stability_sliver_triangle():
    mesh = sliver_mesh()
    areas = mesh.rest_areas
    assert float(areas.min() / areas.max()) < 1e-3
    sim = Simulator(hanging_scene(mesh=mesh, held=[3, 4], wind=(0.0, 5.0, 0.0)))
    _check_stable(sim, 40)


# --- bad input through the API ----------------------------------------------------------------


@pytest.fixture
def small_sim():
    return Simulator(hanging_scene(nx=2))


def test_bad_state(small_sim):
    sim = small_sim
    s = sim.reset()
    n = sim.num_vertices
    with pytest.raises(TypeError, match=r"state\.x must be a floating-point tensor"):
        sim.step(State(x=s.x.long(), v=s.v))
    with pytest.raises(TypeError, match=r"state\.v must be a floating-point tensor"):
        sim.step(State(x=s.x, v=s.v.int()))
    with pytest.raises(ValueError, match=r"state\.x"):
        sim.step(State(x=s.x[:-1], v=s.v))
    with pytest.raises(ValueError, match=r"state\.v"):
        sim.step(State(x=s.x, v=torch.zeros(n, 2, dtype=D)))
    with pytest.raises(TypeError, match=r"state\.x"):
        sim.step(State(x=s.x.numpy(), v=s.v))
    bad = s.x.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"state\.x"):
        sim.step(State(x=bad, v=s.v))
    bad = s.v.clone()
    bad[0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"state\.v"):
        sim.step(State(x=s.x, v=bad))


def test_bad_control(small_sim):
    sim = small_sim
    s = sim.reset()
    n = sim.num_vertices
    with pytest.raises(ValueError, match="external_force"):
        sim.step(s, torch.zeros(n + 1, 3, dtype=D))
    with pytest.raises(TypeError, match="external_force must be a floating-point tensor"):
        sim.step(s, torch.zeros(n, 3, dtype=torch.int64))
    from diffcloth import Control

    with pytest.raises(ValueError, match="handle_targets"):
        sim.step(s, Control(handle_targets=torch.zeros(sim.num_handle_nodes + 1, 3, dtype=D)))
    with pytest.raises(TypeError, match="control"):
        sim.step(s, [1.0, 2.0])
    with pytest.raises(ValueError, match="controls"):
        sim.rollout(3, controls=torch.zeros(2, n, 3, dtype=D))
    nan_force = torch.zeros(n, 3, dtype=D)
    nan_force[0, 0] = float("nan")
    with pytest.raises(ValueError, match="external_force"):
        sim.step(s, nan_force)


@pytest.mark.parametrize("nodes", [[0, 9], [-1], [100]])
def test_bad_handle_nodes(nodes):
    with pytest.raises(ValueError, match=r"handles\[0\]\.nodes"):
        Simulator(hanging_scene(nx=2, held=nodes))


def test_bad_handle_cloth():
    scene = hanging_scene(nx=2)
    scene.handles = [Handle([0], cloth=1)]
    with pytest.raises(ValueError, match=r"handles\[0\]\.cloth"):
        Simulator(scene)


def test_explicit_parameters_leave_the_scene_alone():
    """Parameters passed to rollout give the same motion as the same values in the scene, and
    their gradients, without any change to the scene; bad ones are rejected by name."""
    scene = Scene(cloths=[Cloth(grid(3, 3, size=0.3), Material.preset("gray-interlock"))],
                  handles=[Handle(nodes=[0, 3])], disable=["collisions"], frame_steps=1)
    sim = Simulator(scene)
    before = sim.parameters()
    g = torch.tensor([0.0, 0.0, -5.0], dtype=torch.float64, requires_grad=True)
    X = sim.rollout(3, params=before.replace(gravity=g))
    X[-1, :, 2].sum().backward()
    assert g.grad is not None and float(g.grad[2]) > 0  # weaker gravity, higher cloth
    assert torch.equal(scene.gravity, before.gravity) and float(scene.gravity[2]) == -9.8
    scene2 = scene.replace(gravity=torch.tensor([0.0, 0.0, -5.0], dtype=torch.float64))
    assert torch.allclose(X.detach(), Simulator(scene2).rollout(3), atol=1e-14, rtol=0)
    with pytest.raises(ValueError, match=r"params\.wind_drag must have shape \(\), got \(2,\)"):
        sim.rollout(1, params=before.replace(wind_drag=torch.zeros(2, dtype=torch.float64)))
    with pytest.raises(ValueError, match=r"params\.density contains NaN"):
        sim.step(sim.reset(), params=before.replace(density=before.density * float("nan")))
    with pytest.raises(TypeError, match="params must be a Parameters"):
        sim.step(sim.reset(), params={"gravity": g})


def test_bounded_response_velocity_is_differentiable():
    """ModelOptions(impact_velocity="bounded"): where the response would add more velocity than
    undoes a vertex's own motion, its velocity change is scaled to that bound; the bound moves
    with the positions, and the gradient follows it (gradchecked, bounded vertices included)."""
    from diffcloth.state import StepStatus
    from diffcloth.step_collision import response_velocity

    sim = Simulator(Scene(cloths=[Cloth(grid(1, 1, size=0.1), Material.preset("gray-interlock"))]))
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    state = State(x=x, v=torch.zeros_like(x), time=0.0, step=0)
    x_new = x + 0.01 * torch.randn(4, 3, generator=gen, dtype=torch.float64)
    # two vertices pushed far (bounded), two a little (not)
    push = torch.tensor([[0.0, 0, 0.05], [0.04, 0, 0], [0, 0.001, 0], [0, 0, -0.002]],
                        dtype=torch.float64)
    z = x_new + push
    status = StepStatus()
    response_velocity(state, (x_new - x) / sim.dt, x_new, z, None, status, sim.dt, bounded=True)
    assert status.velocity_bounded == 2

    def dv(x0, x1, z1):
        start = State(x=x0, v=torch.zeros_like(x0), time=0.0, step=0)
        return response_velocity(start, (x1 - x0) / sim.dt, x1, z1, None, StepStatus(), sim.dt,
                                 bounded=True)

    inputs = tuple(t.clone().requires_grad_() for t in (x, x_new, z))
    assert torch.autograd.gradcheck(dv, inputs)


def test_masses_are_differentiable_in_the_density():
    """Simulator.masses(params): the lumped vertex masses, on the tape of params.density; their
    sum is the density times the cloth's area."""
    sim = Simulator(Scene(cloths=[Cloth(grid(2, 2, size=0.2), Material.preset("gray-interlock"))]))
    p = sim.parameters()
    d = p.density.detach().clone().requires_grad_()
    m = sim.masses(p.replace(density=d))
    assert m.requires_grad and torch.equal(m.detach(), sim.vertex_masses())
    (g,) = torch.autograd.grad(m.sum(), d)
    assert torch.allclose(g, sim.model.face_area.sum().reshape(1))
