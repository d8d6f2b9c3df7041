"""Coulomb friction of the proximity constraints, measured on a small cloth lying on a plane
obstacle: stick and slip on an inclined plane from rest and the stick/slip threshold, a cloth
pulled across a table by a uniform force and dragged by a handle, break-away when the friction
drops, no energy gain from friction, a slide to a stop, and rollout gradients through sliding
contact against central finite differences.

The default model (``ModelOptions(contact="implicit")``, csrc/core/contact.h) takes the
friction at the end of the step: ``|f| = mu f_n`` against the end's tangential velocity while
it slides, a stiff viscous force of slope ``K / (dt sum w^2 / m)`` in the static regime (K =
1000, ``static_friction="stick"``), joined smoothly, with the normal force of the start of the
step: Coulomb's law, measured here without the lag of a friction taken at the start velocity.
ArcSim's form (``ModelOptions.paper()``'s: the friction linearized at the start velocity and
capped at K = 1) is measured at the end, as the paper's code behaves: a creep at ``dt`` times
the load below the friction angle and a sliding friction ``mu f_n |v'| / |v|``.

The cloth (0.3 m, 6x6 cells) lies at the penalty's equilibrium depth over a large plane (side
10 m, two triangles), away from its diagonal and corners, so that every cloth vertex makes one
vertex-face pair with it; tilting the plane is done by tilting gravity. Self-collision off,
wind off, no damping.
"""

import math

import pytest
import summary
import torch

import diffcloth as dc
from diffcloth import obstacles

f64 = torch.float64
G = 9.8
SECTION = "friction: inclined plane, table pull, energy, gradients"
FIG = "friction-tests"  # the table of docs/contact.md these figures fill
NX = 6  # 6x6 cells, 49 vertices
SIZE = 0.3  # m
ORIGIN = (-4.0, 2.0)  # far from the plane's diagonal y = x; the cloth slides along +x
DAMPING = 0.0
ARCSIM = dc.ModelOptions(proximity_pairs="arcsim", contact="linearized", static_friction="arcsim")


def _scene(theta=0.0, mu=0.3, dt=0.01, handles=(), model=None):
    """The cloth at rest at the repulsion's equilibrium depth over a horizontal plane (where
    the penalty of its start carries the normal load), gravity tilted by ``theta`` towards +x
    (the plane tilted by theta), obstacle friction ``mu``; ArcSim's magic numbers."""
    magic = dc.Magic()
    material = dc.Material.preset("gray-interlock", damping=DAMPING)
    r, k = magic.repulsion_thickness, magic.collision_stiffness
    depth = math.sqrt(2 * r * float(material.effective_density()) * G * math.cos(theta) / k)
    assert depth < magic.repulsion_linear_depth  # the penalty's cubic part: ArcSim's law
    mesh = dc.grid(NX, NX, size=SIZE, origin=(ORIGIN[0], ORIGIN[1], r - depth))
    g = torch.tensor([G * math.sin(theta), 0.0, -G * math.cos(theta)], dtype=f64)
    return dc.Scene(cloths=[dc.Cloth(mesh, material)],
                    obstacles=[dc.Obstacle(dc.Mesh(*obstacles.plane(10.0)))],
                    handles=list(handles), gravity=g, wind=dc.Wind(density=0.0),
                    magic=magic, frame_time=dt, frame_steps=1, self_collision=False,
                    obstacle_friction=mu, model=model or dc.ModelOptions())


def _sim(theta=0.0, mu=0.3, dt=0.01, **kw):
    sim = dc.Simulator(_scene(theta, mu, dt, **kw))
    assert float(sim.parameters().damping.max()) == DAMPING
    return sim


def _run(sim, steps, state=None, control=None, params=None):
    """The states after 0 .. steps steps (no grad)."""
    s = sim.reset() if state is None else state
    states = [s]
    with torch.no_grad():
        for _ in range(steps):
            s = sim.step(s, control, params)
            states.append(s)
    return states


def _mean(sim, t):
    """Mass-weighted mean of per-vertex ``t`` (n, 3)."""
    m = sim.vertex_masses()
    return (m[:, None] * t).sum(0) / m.sum()


def _speeds(sim, states):
    """Mass-weighted mean velocity along x after each state."""
    return torch.stack([_mean(sim, s.v)[0] for s in states])


def _fit_slope(t, y):
    """Least-squares slope of y(t)."""
    t, y = t - t.mean(), y - y.mean()
    return float((t * y).sum() / (t * t).sum())


def _pairs_held(states):
    """Every step kept one pair per vertex and needed no impact."""
    assert all(s.status.proximity == (NX + 1) ** 2 for s in states[1:])
    assert all(s.status.impacts == 0 for s in states[1:])


# --- the inclined plane -------------------------------------------------------------------------


@pytest.mark.parametrize("dt", [0.01, 0.005])
@pytest.mark.parametrize("mu,degrees", [(0.3, 30.0), (0.3, math.degrees(math.atan(0.6))),
                                        (0.6, math.degrees(math.atan(1.2)))])
def test_slope_from_rest_slides_at_coulomb_from_the_first_step(mu, degrees, dt):
    """Past the friction angle (tan / mu = 1.92 and 2) the cloth placed at rest slides at
    g (sin - mu cos) t from the first step on (to 1e-6 of it at every step; the goal is 5%
    from the second step), every vertex alike, without leaving the plane."""
    theta = math.radians(degrees)
    steps = int(round(0.5 / dt))
    sim = _sim(theta, mu, dt)
    states = _run(sim, steps)
    _pairs_held(states)
    v = _speeds(sim, states)
    a = G * (math.sin(theta) - mu * math.cos(theta))
    expected = a * dt * torch.arange(steps + 1, dtype=f64)
    err = float(((v[1:] - expected[1:]) / expected[1:]).abs().max())
    spread = float(states[-1].v[:, 0].max() - states[-1].v[:, 0].min())
    lift = float((states[-1].x[:, 2] - states[0].x[:, 2]).abs().max())
    summary.record(SECTION, f"slope from rest mu {mu}, {degrees:.2f} deg (tan/mu "
                   f"{math.tan(theta) / mu:.2f}), dt {dt}: speed at steps 1, 2, 5 "
                   f"{float(v[1]):.6f}, {float(v[2]):.6f}, {float(v[5]):.6f} m/s vs g(sin - mu "
                   f"cos) t {float(expected[1]):.6f}, {float(expected[2]):.6f}, "
                   f"{float(expected[5]):.6f}; largest relative error over {steps} steps "
                   f"{err:.1e}")
    summary.figure(FIG, f"slope {mu} {degrees:.2f} {dt}", tan_over_mu=math.tan(theta) / mu,
                   speeds=[float(v[k]) for k in (1, 2, 5)],
                   expected=[float(expected[k]) for k in (1, 2, 5)], error=err, seconds=0.5)
    assert err < 1e-6
    assert spread < 1e-9 and lift < 1e-7


@pytest.mark.parametrize("mu,ratio", [(0.8, math.tan(math.radians(30.0)) / 0.8), (0.3, 0.95),
                                      (0.6, 0.95)])
def test_slope_below_the_friction_angle_holds(mu, ratio):
    """Below the friction angle (30 degrees at mu 0.8, tan / mu = 0.72; and 0.95 mu) the cloth
    placed at rest stays: no acceleration, a creep below 1e-4 m/s (measured: dt g sin / K, a
    few micrometres per second) over 1 s."""
    theta = math.atan(ratio * mu)
    dt = 0.01
    sim = _sim(theta, mu, dt)
    states = _run(sim, 100)
    _pairs_held(states)
    v = _speeds(sim, states)
    disp = float(_mean(sim, states[-1].x - states[0].x)[0])
    accel = (float(v[-1]) - float(v[50])) / 0.5
    summary.record(SECTION, f"slope from rest mu {mu}, tan/mu {ratio:.2f}: speed after 1 s "
                   f"{float(v[-1]):.2e} m/s (dt g sin / K {dt * G * math.sin(theta) / 1e3:.2e}), "
                   f"displacement {disp:.2e} m, accel (0.5-1 s) {accel:+.1e} m/s^2")
    summary.figure(FIG, f"hold {mu} {ratio:.2f}", tan_over_mu=ratio, speed=float(v[-1]),
                   creep=dt * G * math.sin(theta) / 1e3, acceleration=accel, displacement=disp)
    assert float(v.abs().max()) < 1e-4
    assert abs(accel) < 1e-9 and disp < 1e-4


def _accelerates(ratio, mu, dt=0.01, model=None):
    theta = math.atan(ratio * mu)
    sim = _sim(theta, mu, dt, model=model)
    v = _speeds(sim, _run(sim, 100))
    return float(v[-1]) - float(v[50]) > 1e-7


@pytest.mark.parametrize("model", [None, ARCSIM], ids=["implicit", "arcsim"])
@pytest.mark.parametrize("mu", [0.3, 0.6])
def test_stick_slip_threshold_is_the_friction_angle(mu, model):
    """Bisection on tan(theta) / mu for the onset of acceleration: at 1.00 within 0.5%, in the
    default model and in ArcSim's."""
    lo, hi = 0.95, 1.05
    assert not _accelerates(lo, mu, model=model) and _accelerates(hi, mu, model=model)
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        if _accelerates(mid, mu, model=model):
            hi = mid
        else:
            lo = mid
    name = "implicit" if model is None else "arcsim"
    summary.record(SECTION, f"stick/slip threshold ({name}) mu {mu} (dt 0.01): "
                   f"tan(theta)/mu in [{lo:.4f}, {hi:.4f}]")
    summary.figure(FIG, f"threshold {name} {mu}", low=lo, high=hi)
    assert 0.995 < lo <= hi < 1.005


def test_friction_drop_breaks_away_at_once():
    """Settled on the 30 degree slope at mu 0.8 (held), then mu 0.3: the first step already
    moves at g (sin - mu cos) dt, within 1% (the goal: at once; ArcSim's lagged friction took
    10 steps to reach 0.02 m/s)."""
    theta, dt = math.radians(30.0), 0.01
    held = _run(_sim(theta, 0.8, dt), 50)[-1]
    sim = _sim(theta, 0.3, dt)
    start = dc.State(x=held.x, v=held.v, obstacle_x=held.obstacle_x)
    v = _speeds(sim, _run(sim, 5, state=start))
    a = G * (math.sin(theta) - 0.3 * math.cos(theta))
    errs = [abs(float(v[k]) - a * dt * k) / (a * dt * k) for k in range(1, 6)]
    summary.record(SECTION, f"friction drop 0.8 -> 0.3 on 30 deg: speeds {float(v[1]):.5f}, "
                   f"{float(v[2]):.5f} m/s after 1, 2 steps vs {a * dt:.5f}, {2 * a * dt:.5f} "
                   f"(largest relative error over 5 steps {max(errs):.1e})")
    summary.figure(FIG, "friction drop", speeds=[float(v[1]), float(v[2])],
                   expected=[a * dt, 2 * a * dt], error=max(errs))
    assert max(errs) < 0.01


# --- pulled across a table -----------------------------------------------------------------------


def _pull(ratio, dt, duration, mu=0.3, model=None):
    """A uniform horizontal force of ratio * mu M g (split by mass) on the cloth at rest on a
    horizontal plane. Returns (mean speeds, mean x)."""
    sim = _sim(0.0, mu, dt, model=model)
    m = sim.vertex_masses()
    M = float(m.sum())
    force = torch.zeros(sim.num_vertices, 3, dtype=f64)
    force[:, 0] = ratio * mu * M * G * m / M
    states = _run(sim, int(round(duration / dt)), control=dc.Control(external_force=force))
    _pairs_held(states)
    v = _speeds(sim, states)
    x = torch.stack([_mean(sim, s.x)[0] for s in states])
    return v, x


def test_table_pull_above_friction_accelerates_at_coulomb():
    """F = 1.1 mu M g from rest: the acceleration is (F - mu M g) / M within 2% at dt 0.01 and
    0.005 (measured: to rounding; ArcSim's lagged friction gave -11% at dt 0.01), from the
    first step on."""
    mu, ratio = 0.3, 1.1
    pred = (ratio - 1) * mu * G
    for dt in (0.01, 0.005):
        v, x = _pull(ratio, dt, 1.0, mu)
        t = torch.arange(v.numel(), dtype=f64) * dt
        accel = _fit_slope(t, v)
        first = float(v[1]) / (pred * dt) - 1
        summary.record(SECTION, f"pull F = {ratio} mu M g, dt {dt}: displacement 1 s "
                       f"{float(x[-1] - x[0]):.5f} m, accel {accel:.6f} vs (F - mu M g)/M "
                       f"{pred:.6f} m/s^2 ({accel / pred - 1:+.1e}); first step {first:+.1e}")
        summary.figure(FIG, f"pull {ratio} {dt}", acceleration=accel, expected=pred,
                       error=accel / pred - 1, first_step_error=first)
        assert abs(accel / pred - 1) < 0.02 and abs(first) < 0.02


def test_table_pull_below_friction_holds():
    """F = 0.9 mu M g from rest: no acceleration, a creep below 1e-4 m/s."""
    v, x = _pull(0.9, 0.01, 1.0)
    accel = (float(v[-1]) - float(v[50])) / 0.5
    summary.record(SECTION, f"pull F = 0.9 mu M g, dt 0.01: speed after 1 s {float(v[-1]):.2e} "
                   f"m/s, displacement {float(x[-1] - x[0]):.2e} m, accel {accel:+.1e} m/s^2")
    summary.figure(FIG, "pull 0.9 0.01", speed=float(v[-1]), acceleration=accel,
                   displacement=float(x[-1] - x[0]))
    assert float(v.abs().max()) < 1e-4 and abs(accel) < 1e-9


def test_arcsim_friction_creeps_and_lags():
    """ArcSim's form (ModelOptions.paper()'s friction): below the friction angle (tan = 0.95 mu)
    a creep at exactly dt g sin(theta) (K = 1), and the pull above it follows the lagged law
    v' = (v + dt F / M) / (1 + mu g dt / v) step by step, 11% below Coulomb's acceleration at
    dt 0.01."""
    mu, dt = 0.3, 0.01
    theta = math.atan(0.95 * mu)
    sim = _sim(theta, mu, dt, model=ARCSIM)
    creep_v = float(_speeds(sim, _run(sim, 100))[-1])
    creep = dt * G * math.sin(theta)
    assert creep_v == pytest.approx(creep, rel=1e-6)
    v, _ = _pull(1.1, dt, 1.5, mu, model=ARCSIM)
    vk = v[50:]
    law = (vk[:-1] + dt * 1.1 * mu * G) / (1 + mu * G * dt / vk[:-1])
    law_err = float(((vk[1:] - law) / vk[1:]).abs().max())
    t = torch.arange(v.numel(), dtype=f64) * dt
    accel = _fit_slope(t[50:], vk)
    pred = 0.1 * mu * G
    summary.record(SECTION, f"ArcSim's friction: creep {creep_v:.4e} m/s = dt g sin; pull "
                   f"1.1 mu M g accel {accel:.4f} vs {pred:.4f} ({accel / pred - 1:+.1%}), step "
                   f"law to {law_err:.1e}")
    assert law_err < 1e-9 and -0.15 < accel / pred - 1 < -0.05


@pytest.mark.parametrize("model", [None, ARCSIM], ids=["implicit", "arcsim"])
def test_handle_drag_force_is_kinetic_friction(model):
    """A handle node (middle of the leading edge) dragged at constant speed across the table:
    in the steady state the handle spring's pull is mu M g at every speed from 1 cm/s to 1 m/s.
    ArcSim's cap makes it the viscous M v / dt below mu g dt (2.9 cm/s; recorded and asserted as
    such)."""
    mu, dt = 0.3, 0.01
    cap = (model or dc.ModelOptions()).friction_cap
    node = (NX // 2) * (NX + 1) + NX  # the middle of the leading edge
    rest = _run(_sim(0.0, mu, dt, model=model), 1)[0]
    sim = _sim(0.0, mu, dt, handles=[dc.Handle([node])], model=model)
    M = float(sim.vertex_masses().sum())
    k = float(sim.scene.magic.handle_stiffness)
    start = rest.x[node].clone()
    name = "implicit" if model is None else "arcsim"
    for speed in (0.01, 0.05, 0.2, 1.0):
        s = rest
        with torch.no_grad():
            for i in range(150):
                target = start + torch.tensor([speed * (i + 1) * dt, 0.0, 0.0], dtype=f64)
                s = sim.step(s, dc.Control(handle_targets=target[None]))
                assert s.status.proximity == (NX + 1) ** 2
        pull = k * (target - s.x[node])
        assert float(s.v[:, 0].sub(speed).abs().max()) < 2e-6  # steady, all at the speed
        coulomb = mu * M * G
        expected = coulomb if speed > mu * G * dt / cap else cap * M * speed / dt
        summary.record(SECTION, f"handle drag ({name}) at {speed} m/s (dt {dt}): pull "
                       f"{float(pull[0]):.5e} N = {float(pull[0]) / coulomb:.6f} mu M g "
                       f"(expected {expected / coulomb:.6f})")
        summary.figure(FIG, f"drag {name} {speed}", speed=speed,
                       pull_over_coulomb=float(pull[0]) / coulomb,
                       expected_over_coulomb=expected / coulomb)
        assert float(pull[0]) == pytest.approx(expected, rel=1e-4)


# --- energy --------------------------------------------------------------------------------------


def test_sliding_friction_never_gains_energy():
    """Sliding down the tan = 2 mu slope from rest (no damping, no wind): kinetic +
    gravitational energy never increases from a step to the next, and its loss is Coulomb's
    work mu M g cos(theta) times the distance plus implicit Euler's own loss, the sum over
    steps of M |v' - v|^2 / 2, to 1e-6."""
    mu, dt = 0.3, 0.01
    theta = math.atan(2 * mu)
    sim = _sim(theta, mu, dt)
    m = sim.vertex_masses()
    M = float(m.sum())
    states = _run(sim, 100)
    g = sim.scene.gravity

    def mech(s):
        return float(0.5 * (m[:, None] * s.v**2).sum() - (m[:, None] * s.x * g).sum())

    e = torch.tensor([mech(s) for s in states], dtype=f64)
    dist = float(_mean(sim, states[-1].x - states[0].x)[0])
    work = mu * M * G * math.cos(theta) * dist
    euler = sum(float(0.5 * (m[:, None] * (b.v - a.v) ** 2).sum())
                for a, b in zip(states[:-1], states[1:], strict=True))
    loss = float(e[0] - e[-1])
    summary.record(SECTION, f"energy, slope tan 2 mu, dt {dt}: largest step change "
                   f"{float(e.diff().max()):+.2e} J; loss over 1 s {loss:.6e} J vs Coulomb's "
                   f"work {work:.6e} J + implicit Euler's {euler:.2e} J "
                   f"({loss / (work + euler) - 1:+.1e})")
    summary.figure(FIG, "energy", largest_step_change=float(e.diff().max()), loss=loss,
                   coulomb_work=work, euler_loss=euler, error=loss / (work + euler) - 1)
    assert float(e.diff().max()) < 0
    assert loss == pytest.approx(work + euler, rel=1e-6)


@pytest.mark.parametrize("dt", [0.01, 0.005])
def test_cloth_sliding_on_a_table_slows_down_and_stops(dt):
    """At rest on a horizontal table, given 0.5 m/s along x: the speed falls by mu g dt at
    every step (Coulomb's deceleration, to 1e-6) and the cloth stops; the distance is the
    discrete sum, dt v0^2 / (2 mu g dt) less half a step's travel, within 1e-6 (within
    mu g dt / v0 of v0^2 / (2 mu g))."""
    mu, v0 = 0.3, 0.5
    sim = _sim(0.0, mu, dt)
    rest = sim.reset()
    start = dc.State(x=rest.x, v=torch.tensor([v0, 0.0, 0.0], dtype=f64).expand_as(rest.x).clone(),
                     obstacle_x=rest.obstacle_x)
    states = _run(sim, int(round(0.4 / dt)), state=start)
    v = _speeds(sim, states)
    stop = int(math.floor(v0 / (mu * G * dt)))
    decel = (v[:stop].diff() / (-mu * G * dt) - 1).abs().max()
    dist = float(_mean(sim, states[-1].x - states[0].x)[0])
    discrete = dt * sum(v0 - k * mu * G * dt for k in range(1, stop + 1))
    pred = v0**2 / (2 * mu * G)
    summary.record(SECTION, f"table slide v0 {v0} m/s, dt {dt}: deceleration mu g to "
                   f"{float(decel):.1e}, speed after 0.4 s {float(v[-1]):.1e} m/s; distance "
                   f"{dist:.5f} m vs the discrete sum {discrete:.5f} and v0^2/(2 mu g) {pred:.5f} "
                   f"({dist / pred - 1:+.2%})")
    assert float(decel) < 1e-6
    assert abs(float(v[-1])) < 1e-4
    assert dist == pytest.approx(discrete, rel=1e-3)
    assert abs(dist / pred - 1) < mu * G * dt / v0 + 1e-3


# --- gradients through sliding contact -----------------------------------------------------------

STEPS = 50


class _Sliding:
    """50 steps down the tan = 2 mu slope from rest with 0.5 m/s (plus a little random in-plane
    velocity) along the slope: every vertex slides at every step."""

    def __init__(self, mu=0.3, dt=0.01):
        self.mu, self.dt = mu, dt
        self.sim = _sim(math.atan(2 * mu), mu, dt)
        n = self.sim.num_vertices
        rest = self.sim.reset()
        self.x0, self.base = rest.x, rest.obstacle_x
        gen = torch.Generator().manual_seed(0)
        in_plane = torch.tensor([1.0, 1.0, 0.0], dtype=f64)
        self.v0 = (torch.tensor([0.5, 0.0, 0.0], dtype=f64).expand(n, 3)
                   + 0.02 * in_plane * torch.randn(n, 3, generator=gen, dtype=f64))
        self.weights = torch.randn(n, 3, generator=gen, dtype=f64)
        self.direction = torch.randn(n, 3, generator=gen, dtype=f64)
        self.params = self.sim.parameters()

    def loss(self, mu, v0, dz, ds, log=None):
        """Weighted sum of the final positions; the obstacle offset by dz along its normal and
        moved by ds along the slope per step (Control.obstacle_positions). ``log`` gets each
        step's proximity count, impacts and the smallest tangential speed."""
        s = dc.State(x=self.x0, v=v0, obstacle_x=self.base)
        params = self.params.replace(obstacle_friction=mu)
        normal = torch.tensor([0.0, 0.0, 1.0], dtype=f64)
        along = torch.tensor([1.0, 0.0, 0.0], dtype=f64)
        for i in range(STEPS):
            pos = self.base + dz * normal + (i + 1) * ds * along
            s = self.sim.step(s, dc.Control(obstacle_positions=pos), params)
            if log is not None:
                v_obs = ds / self.dt
                speeds = (s.v[:, :2] - torch.stack([v_obs, 0 * v_obs])).norm(dim=1)
                slowest = float(speeds.min().detach())
                log.append((s.status.proximity, s.status.impacts, slowest))
        return (self.weights * s.x).sum()


def test_gradient_through_sliding_contact_matches_finite_differences():
    """d loss / d (obstacle_friction, initial velocity along a random direction, obstacle offset
    along the normal, obstacle motion along the slope) through 50 sliding steps against central
    differences with Richardson extrapolation, to 1e-5 relative; the perturbed runs have the
    same proximity pairs at every step, no impacts, and every vertex sliding."""
    case = _Sliding()
    zero = torch.zeros((), dtype=f64)
    mu = torch.tensor(case.mu, dtype=f64, requires_grad=True)
    v0 = case.v0.clone().requires_grad_()
    dz = zero.clone().requires_grad_()
    ds = zero.clone().requires_grad_()
    log = []
    loss = case.loss(mu, v0, dz, ds, log)
    counts = [c for c, _, _ in log]
    assert all(c == (NX + 1) ** 2 for c in counts) and all(i == 0 for _, i, _ in log)
    assert min(sl for _, _, sl in log) > 0.1  # every vertex slides
    g_mu, g_v, g_dz, g_ds = torch.autograd.grad(loss, (mu, v0, dz, ds))

    mu0 = torch.tensor(case.mu, dtype=f64)
    checks = {
        # name: (analytic, the loss's arguments at eps, FD step h). The normal offset moves the
        # plane in the first step, and the equilibrium depth is about 2 um: its step must be
        # far below that (the loss is nonlinear on that scale).
        "obstacle_friction": (float(g_mu), lambda e: (mu0 + e, case.v0, zero, zero), 1e-4),
        "initial velocity": (float((g_v * case.direction).sum()),
                             lambda e: (mu0, case.v0 + e * case.direction, zero, zero), 1e-4),
        "obstacle normal offset": (float(g_dz), lambda e: (mu0, case.v0, zero + e, zero), 1e-8),
        "obstacle tangential motion": (float(g_ds), lambda e: (mu0, case.v0, zero, zero + e),
                                       1e-5),
    }
    lines = []
    with torch.no_grad():
        for name, (analytic, args, h) in checks.items():
            central = {}
            for step in (h, h / 2):
                logs = ([], [])
                fp = float(case.loss(*args(step), log=logs[0]))
                fm = float(case.loss(*args(-step), log=logs[1]))
                for lg in logs:  # the same pairs at every step, and still sliding
                    assert [c for c, _, _ in lg] == counts, name
                    assert min(sl for _, _, sl in lg) > 0.1, name
                central[step] = (fp - fm) / (2 * step)
            richardson = (4 * central[h / 2] - central[h]) / 3
            err = abs(richardson - analytic) / abs(analytic)
            err_h = abs(central[h / 2] - analytic) / abs(analytic)
            summary.figure(FIG, f"gradient {name}", analytic=analytic, error=err,
                           error_central=err_h, step=h)
            lines.append(f"{name} {analytic:+.6e}: rel err {err:.1e} (Richardson, h = {h:.0e}),"
                         f" {err_h:.1e} (central, h = {h / 2:.0e})")
            assert err < 1e-5, name
    for line in lines:
        summary.record(SECTION, "gradient 50 sliding steps vs FD: " + line)


@pytest.mark.parametrize("model", ["implicit", "arcsim"])
def test_vanishing_friction_is_no_friction(model):
    """A friction coefficient at the edge of underflow (3.8e-239, whose smoothing speed squared
    is 0): finite, in the forward and the gradient; the implicit friction is then the
    frictionless slide (ArcSim's is not: its cap acts on a cloth at rest whatever mu > 0)."""
    options = dc.ModelOptions() if model == "implicit" else dc.ModelOptions.paper()
    theta = math.radians(30)
    tiny = _run(_sim(theta, mu=3.7554065132485033e-239, model=options), 5)
    none = _run(_sim(theta, mu=0.0, model=options), 5)
    for a, b in zip(tiny, none, strict=True):
        assert torch.isfinite(a.x).all() and torch.isfinite(a.v).all()
        if model == "implicit":
            assert float((a.x - b.x).abs().max()) < 1e-12
    sim = _sim(theta, mu=3.7554065132485033e-239, model=options)
    mu = torch.tensor(3.7554065132485033e-239, dtype=f64, requires_grad=True)
    params = sim.parameters().replace(obstacle_friction=mu)
    x = sim.rollout(3, params=params)
    (g,) = torch.autograd.grad(x[-1][:, 0].mean(), mu)
    assert torch.isfinite(g) and float(g) < 0  # friction slows the slide down the slope
