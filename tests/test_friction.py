"""Coulomb friction of the proximity constraints (ArcSim's add_friction_forces), measured on a
small cloth lying on a plane obstacle: stick and slip on an inclined plane and the stick/slip
threshold, the acceleration of a sliding cloth, a cloth pulled across a table by a uniform force
and dragged by a handle, no energy gain from friction, and rollout gradients through sliding
contact against central finite differences.

The friction is kinetic Coulomb friction, f = -mu f_n v_t / |v_t|, with f_n the repulsion at the
start of the step and v_t the start-of-step tangential velocity, with |f| / |v_t| capped at
K / (dt sum_i w_i^2 / m_i), and applied implicitly: the force is -(|f| / |v_t|) v_t' at the
end-of-step velocity v_t'. K is ``ModelOptions.static_friction``'s: 1000 (``"stick"``, the
default) or ArcSim's 1 (``"arcsim"``). Measured here and asserted as what the simulator does:

* Below the friction angle the capped force leaves the velocity (v + dt g_t) / (1 + K) each
  step: the cloth creeps at the fixed point v = dt g_t / K without accelerating, 27 micrometres
  per second on a 15.9 degree slope at dt = 0.01 with K = 1000 (it stays put), 2.7 cm/s with
  ArcSim's K = 1. A handle dragging the cloth slower than mu g_n dt / K feels a viscous
  K M v / dt, not mu M g. The cap is reached exactly while mu f_n exceeds the load, so the
  stick/slip threshold is Coulomb's for either K.
* Sliding friction is mu f_n |v'| / |v|: it lags the velocity change, so the acceleration of a
  sliding cloth is (g_t - mu g_n) / (1 + mu g_n dt / |v|), O(dt / |v|) below Coulomb's, and a
  cloth just past the friction angle breaks away slowly from its creep. The tests that compare
  with g (sin - mu cos) or (F - mu M g) / M choose dt and the fit interval so that this is
  within the tolerance, and record the larger error at dt = 0.01.

The cloth lies in the repulsion zone of a large plane (side 10 m, two triangles), away from its
diagonal and corners, so that every cloth vertex makes one vertex-face pair with it; tilting the
plane is done by tilting gravity. Self-collision off, wind off, no damping.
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
NX = 4  # 4x4 cells, 25 vertices
SIZE = 0.1  # m
ORIGIN = (-4.0, 2.0)  # far from the plane's diagonal y = x; the cloth slides along +x


def _scene(theta=0.0, mu=0.3, dt=0.01, handles=(), static="stick"):
    """The cloth 0.5 r above a horizontal plane, at rest, gravity tilted by ``theta`` towards
    +x (the plane tilted by theta), obstacle friction ``mu``; ArcSim's magic numbers;
    ``static``: ``ModelOptions.static_friction`` (the friction's cap K = 1000, or ArcSim's
    K = 1)."""
    magic = dc.Magic()
    h = 0.5 * magic.repulsion_thickness
    mesh = dc.grid(NX, NX, size=SIZE, origin=(ORIGIN[0], ORIGIN[1], h))
    g = torch.tensor([G * math.sin(theta), 0.0, -G * math.cos(theta)], dtype=f64)
    return dc.Scene(cloths=[dc.Cloth(mesh, dc.Material.preset("gray-interlock"))],
                    obstacles=[dc.Obstacle(dc.Mesh(*obstacles.plane(10.0)))],
                    handles=list(handles), gravity=g, wind=dc.Wind(density=0.0),
                    magic=magic, frame_time=dt, frame_steps=1, self_collision=False,
                    obstacle_friction=mu, model=dc.ModelOptions(static_friction=static))


def _sim(theta=0.0, mu=0.3, dt=0.01, **kw):
    sim = dc.Simulator(_scene(theta, mu, dt, **kw))
    assert float(sim.parameters().damping.max()) == 0.0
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


def _settled(sim, steps=60):
    """The cloth at rest at its equilibrium height over the plane: settled under the normal
    component of gravity alone (no tangential load), then its velocity zeroed."""
    g = sim.scene.gravity
    params = sim.parameters().replace(gravity=torch.tensor([0.0, 0.0, float(g[2])], dtype=f64))
    s = _run(sim, steps, params=params)[-1]
    assert float(s.v.abs().max()) < 1e-9
    return dc.State(x=s.x, v=torch.zeros_like(s.v), obstacle_x=s.obstacle_x)


def _slope_speeds(sim, steps):
    """Mass-weighted mean velocity along the slope (x) after each step, and the states."""
    states = _run(sim, steps)
    return torch.stack([_mean(sim, s.v)[0] for s in states]), states


def _fit_slope(t, y):
    """Least-squares slope of y(t)."""
    t, y = t - t.mean(), y - y.mean()
    return float((t * y).sum() / (t * t).sum())


# --- inclined plane: stick and slip ------------------------------------------------------------


@pytest.mark.parametrize("static", ["stick", "arcsim"])
@pytest.mark.parametrize("dt", [0.01, 0.005])
@pytest.mark.parametrize("mu", [0.3, 0.6])
def test_inclined_plane_sticks_below_and_slides_above_the_friction_angle(mu, dt, static):
    """tan(theta) = 0.95 mu: no acceleration, and a creep at dt g sin(theta) / K, K the cap's
    factor (``static_friction="stick"``: K = 1000, the cloth stays put; ArcSim's K = 1: a
    creep of dt g sin(theta), see the module docstring); 1.05 mu: it accelerates."""
    cap = dc.ModelOptions(static_friction=static).friction_cap
    steps = int(round(1.0 / dt))
    rows = {}
    for ratio in (0.95, 1.05):
        theta = math.atan(ratio * mu)
        sim = _sim(theta, mu, dt, static=static)
        v, states = _slope_speeds(sim, steps)
        end = states[-1]
        assert all(s.status.proximity == (NX + 1) ** 2 for s in states[1:])
        assert all(s.status.impacts == 0 for s in states[1:])
        disp = float(_mean(sim, end.x - states[0].x)[0])
        creep = dt * G * math.sin(theta) / cap
        accel = (float(v[-1]) - float(v[steps // 2])) / (0.5 * steps * dt)
        rows[ratio] = (theta, disp, float(v[-1]), accel, creep)
        spread = float(end.v[:, 0].max() - end.v[:, 0].min())
        if ratio < 1:
            # Sticks: no acceleration over the second half second (the velocity is constant
            # to rounding) and every vertex moves alike, at the fixed point dt g sin / K of the
            # capped implicit friction (27 micrometres per second at K = 1000, dt = 0.01).
            assert abs(accel) < 1e-9
            assert spread < 1e-12
            assert float(v[-1]) == pytest.approx(creep, rel=1e-6)
            assert disp < 1.05 * creep * steps * dt + 1e-6
        else:
            # slides: it accelerates, the speed well past the creep. Just past the friction
            # angle the lagged friction (mu f_n |v'| / |v|) lets the speed grow only by the
            # factor tan / mu per step from the creep, so the break-away is slow from K = 1000's
            # tiny creep (3% of Coulomb's acceleration over the first second at dt 0.01,
            # recorded); at tan = 2 mu the acceleration is Coulomb's (the test below).
            assert accel > 0
            assert float(v[-1]) > 2 * creep and float(v[-1]) > float(v[steps // 2])
    for ratio, (theta, disp, speed, accel, creep) in rows.items():
        pred = G * (math.sin(theta) - mu * math.cos(theta))
        summary.record(SECTION, f"slope ({static}) mu {mu} dt {dt}: angle "
                       f"{math.degrees(theta):5.2f} deg, tan/mu {ratio:.2f}: displacement 1 s "
                       f"{disp:.4e} m, speed {speed:.4e} m/s (dt g sin / K {creep:.4e}), accel "
                       f"(0.5-1 s) {accel:+.4e} vs Coulomb {max(pred, 0.0):.4e} m/s^2")


def _accelerates(ratio, mu, dt=0.01, static="stick"):
    theta = math.atan(ratio * mu)
    steps = int(round(1.0 / dt))
    v, _ = _slope_speeds(_sim(theta, mu, dt, static=static), steps)
    return float(v[-1]) - float(v[steps // 2]) > 1e-7


@pytest.mark.parametrize("static", ["stick", "arcsim"])
@pytest.mark.parametrize("mu", [0.3, 0.6])
def test_stick_slip_threshold_is_the_friction_angle(mu, static):
    """Bisection on tan(theta) / mu for the onset of acceleration: at 1.00 within 0.5%."""
    lo, hi = 0.95, 1.05
    assert not _accelerates(lo, mu, static=static) and _accelerates(hi, mu, static=static)
    while hi - lo > 1e-3:
        mid = 0.5 * (lo + hi)
        if _accelerates(mid, mu, static=static):
            hi = mid
        else:
            lo = mid
    summary.record(SECTION, f"stick/slip threshold ({static}) mu {mu} (dt 0.01): "
                   f"tan(theta)/mu in [{lo:.4f}, {hi:.4f}]")
    assert 0.995 < lo <= hi < 1.005


@pytest.mark.parametrize("mu", [0.3, 0.6])
def test_sliding_acceleration_matches_coulomb(mu):
    """tan(theta) = 2 mu: the acceleration along the slope, fitted over 0.5 .. 1 s, is
    g (sin - mu cos) within 2% at dt = 0.005 (recorded: dt = 0.01, where the velocity lag of
    the implicit friction costs about 1.6%)."""
    theta = math.atan(2 * mu)
    pred = G * (math.sin(theta) - mu * math.cos(theta))
    errs = {}
    for dt in (0.01, 0.005):
        steps = int(round(1.0 / dt))
        sim = _sim(theta, mu, dt)
        v, states = _slope_speeds(sim, steps)
        assert all(s.status.proximity == (NX + 1) ** 2 for s in states[1:])
        t = torch.arange(steps + 1, dtype=f64) * dt
        keep = t >= 0.5 - 1e-12
        accel = _fit_slope(t[keep], v[keep])
        disp = float(_mean(sim, states[-1].x - states[0].x)[0])
        # the drift normal to the slope and across it is nil
        assert float(states[-1].x[:, 1].sub(states[0].x[:, 1]).abs().max()) < 1e-9
        errs[dt] = accel / pred - 1
        summary.record(SECTION, f"slide mu {mu} dt {dt}: angle {math.degrees(theta):5.2f} deg, "
                       f"tan/mu 2.00: displacement 1 s {disp:.4f} m, speed {float(v[-1]):.4f} "
                       f"m/s, accel (0.5-1 s) {accel:.4f} vs g(sin - mu cos) {pred:.4f} m/s^2 "
                       f"({errs[dt]:+.2%})")
    assert abs(errs[0.005]) < 0.02
    assert abs(errs[0.01]) < 0.03
    assert errs[0.01] < errs[0.005] < 0  # the lag makes the friction too strong, O(dt / v)


# --- pulled across a table -----------------------------------------------------------------------


def _pull(ratio, dt, duration, mu=0.3, static="stick"):
    """A uniform horizontal force of ratio * mu M g (split by mass) on the cloth settled on a
    horizontal plane. Returns (mean speeds, mean x, total mass)."""
    sim = _sim(0.0, mu, dt, static=static)
    m = sim.vertex_masses()
    M = float(m.sum())
    force = torch.zeros(sim.num_vertices, 3, dtype=f64)
    force[:, 0] = ratio * mu * M * G * m / M
    states = _run(sim, int(round(duration / dt)), state=_settled(sim),
                  control=dc.Control(external_force=force))
    assert all(s.status.proximity == (NX + 1) ** 2 for s in states[1:])
    v = torch.stack([_mean(sim, s.v)[0] for s in states])
    x = torch.stack([_mean(sim, s.x)[0] for s in states])
    return v, x, M


@pytest.mark.parametrize("static", ["stick", "arcsim"])
def test_table_pull_below_friction_holds(static):
    """F = 0.9 mu M g from rest: no acceleration, and a creep at dt F / (M K) (K = 1000: held;
    ArcSim's K = 1: a creep at dt F / M, see the module docstring)."""
    mu, ratio = 0.3, 0.9
    cap = dc.ModelOptions(static_friction=static).friction_cap
    for dt in (0.01, 0.005):
        steps = int(round(1.0 / dt))
        v, x, _ = _pull(ratio, dt, 1.0, mu, static)
        creep = dt * ratio * mu * G / cap
        accel = (float(v[-1]) - float(v[steps // 2])) / 0.5
        summary.record(SECTION, f"pull ({static}) F = {ratio} mu M g, dt {dt}: displacement "
                       f"1 s {float(x[-1] - x[0]):.4e} m, speed {float(v[-1]):.4e} m/s (dt F/(M K) "
                       f"{creep:.4e}), accel (0.5-1 s) {accel:+.1e} m/s^2")
        assert abs(accel) < 1e-9
        assert float(v[-1]) == pytest.approx(creep, rel=1e-6)
        assert float(x[-1] - x[0]) < 1.01 * creep * 1.0 + 1e-6


def test_table_pull_above_friction_accelerates_at_coulomb():
    """F = 1.1 mu M g from rest: the acceleration, fitted over 0.5 .. 1.5 s, is
    (F - mu M g) / M within 3% at dt = 0.001. At dt = 0.01 and 0.005 (recorded, asserted only
    against the discrete law) the net force is a tenth of the friction and the velocity lag of
    the implicit friction, mu g dt / v, costs 11% and 6%: the measured acceleration follows
    (F/M - mu g) / (1 + mu g dt / v) instead."""
    mu, ratio = 0.3, 1.1
    pred = (ratio - 1) * mu * G
    errs = {}
    for dt, duration in ((0.01, 1.5), (0.005, 1.5), (0.001, 1.5)):
        v, x, _ = _pull(ratio, dt, duration, mu)
        t = torch.arange(v.numel(), dtype=f64) * dt
        keep = t >= 0.5 - 1e-12
        accel = _fit_slope(t[keep], v[keep])
        errs[dt] = accel / pred - 1
        # the discrete law of the lagged friction, step by step, once sliding
        vk = v[keep]
        law = (vk[:-1] + dt * ratio * mu * G) / (1 + mu * G * dt / vk[:-1])
        law_err = float(((vk[1:] - law) / vk[1:]).abs().max())
        summary.record(SECTION, f"pull F = {ratio} mu M g, dt {dt}: displacement "
                       f"{duration} s {float(x[-1] - x[0]):.4f} m, speed {float(v[-1]):.4f} m/s, "
                       f"accel (0.5-{duration} s) {accel:.4f} vs (F - mu M g)/M {pred:.4f} m/s^2 "
                       f"({errs[dt]:+.2%}); step law v' = (v + dt F/M)/(1 + mu g dt/v) to "
                       f"{law_err:.1e}")
        assert law_err < 1e-9
    assert abs(errs[0.001]) < 0.03
    assert errs[0.01] < errs[0.005] < errs[0.001] < 0


@pytest.mark.parametrize("static", ["stick", "arcsim"])
def test_handle_drag_force_is_kinetic_friction(static):
    """A handle node (middle of the leading edge) dragged at constant speed across the table:
    in the steady state the handle spring's pull is mu M g (sliding at constant velocity the
    velocity lag vanishes). Below the speed mu g dt / K the friction is capped and the pull is
    the viscous K M v / dt instead: with ArcSim's K = 1 that is every speed below 2.9 cm/s
    (recorded and asserted as such, ``static_friction="arcsim"``), with K = 1000 below 29
    micrometres per second."""
    mu, dt = 0.3, 0.01
    cap = dc.ModelOptions(static_friction=static).friction_cap
    node = 2 * (NX + 1) + NX
    rest = _settled(_sim(0.0, mu, dt, static=static))
    sim = _sim(0.0, mu, dt, handles=[dc.Handle([node])], static=static)
    M = float(sim.vertex_masses().sum())
    k = float(sim.scene.magic.handle_stiffness)
    start = rest.x[node].clone()  # at the settled height: the spring does not press down
    for speed in (0.01, 0.05, 0.2, 1.0):
        s = rest
        with torch.no_grad():
            for i in range(100):
                target = start + torch.tensor([speed * (i + 1) * dt, 0.0, 0.0], dtype=f64)
                s = sim.step(s, dc.Control(handle_targets=target[None]))
                assert s.status.proximity == (NX + 1) ** 2
        pull = k * (target - s.x[node])
        assert float(s.v[:, 0].sub(speed).abs().max()) < 1e-9  # steady, all at the speed
        assert abs(float(pull[2])) < 1e-9
        coulomb = mu * M * G
        expected = coulomb if speed > mu * G * dt / cap else cap * M * speed / dt
        summary.record(SECTION, f"handle drag ({static}) at {speed} m/s (dt {dt}): pull "
                       f"{float(pull[0]):.5e} N = {float(pull[0]) / coulomb:.6f} mu M g "
                       f"(expected {expected / coulomb:.6f})")
        assert float(pull[0]) == pytest.approx(expected, rel=1e-6)


# --- energy --------------------------------------------------------------------------------------


def _energies(sim, s):
    """(kinetic + gravitational potential, repulsion penalty) energies, J."""
    m = sim.vertex_masses()
    mech = 0.5 * (m[:, None] * s.v ** 2).sum() - (m[:, None] * s.x * sim.scene.gravity).sum()
    r = float(sim.scene.magic.repulsion_thickness)
    k = float(sim.scene.magic.collision_stiffness) * sim.model.vertex_area
    viol = (r - (s.x[:, 2] - float(s.obstacle_x[:, 2].mean()))).clamp(min=0)
    return float(mech), float((k * viol ** 3 / (6 * r)).sum())


def test_sliding_friction_never_gains_energy():
    """Sliding down the tan = 2 mu slope from the 0.5 r start (no damping, no wind): kinetic +
    gravitational + repulsion energy never increases from a step to the next; from the end of
    the lift-off (step 20) kinetic + gravitational alone does not. Its loss over the slide is
    the discrete one, sum over steps and vertices of mu m g cos (|v'| / |v|) |v'| dt (the lagged
    friction's work) + m |v' - v|^2 / 2 (implicit Euler's own loss), to 1e-9, and Coulomb's
    mu M g cos(theta) times the distance within 5% (the lag adds about 2%, implicit Euler 1%)."""
    mu, dt = 0.3, 0.01
    theta = math.atan(2 * mu)
    sim = _sim(theta, mu, dt)
    m = sim.vertex_masses()
    states = _run(sim, 100)
    e = torch.tensor([_energies(sim, s) for s in states], dtype=f64)
    total = e.sum(1)
    scale = float(total.abs().max())
    d_total = total.diff()
    d_mech = e[20:, 0].diff()
    M = float(m.sum())
    dist = float(_mean(sim, states[-1].x - states[20].x)[0])
    work = mu * M * G * math.cos(theta) * dist
    loss = float(e[20, 0] - e[-1, 0])
    discrete = 0.0
    for a, b in zip(states[20:-1], states[21:], strict=True):
        va, vb = a.v[:, :2].norm(dim=1), b.v[:, :2].norm(dim=1)
        discrete += float((m * (mu * G * math.cos(theta) * vb / va * vb * dt
                                + 0.5 * ((b.v - a.v) ** 2).sum(1))).sum())
    summary.record(SECTION, f"energy, slope tan 2 mu, dt {dt}: max step change of total "
                   f"{float(d_total.max()):+.2e} J (first step {float(d_total[0]):+.2e}, "
                   f"penalty released in the lift-off), of kinetic + gravitational after step 20 "
                   f"{float(d_mech.max()):+.2e} J; loss 0.2-1 s {loss:.6e} J vs discrete "
                   f"{discrete:.6e} J ({loss / discrete - 1:+.1e}), vs Coulomb's work "
                   f"{work:.6e} J ({loss / work - 1:+.2%})")
    assert float(d_total.max()) <= 1e-13 * scale
    assert float(d_mech.max()) <= 1e-13 * scale
    assert loss == pytest.approx(discrete, rel=1e-9)
    assert loss == pytest.approx(work, rel=0.05) and loss > work


@pytest.mark.parametrize("dt", [0.01, 0.005])
def test_cloth_sliding_on_a_table_slows_down_and_stops(dt):
    """Settled on a horizontal table, given 0.5 m/s along x: kinetic energy decreases at every
    step and the cloth stops. The distance is v0^2 / (2 mu g) within 7% (the lagged friction
    decelerates a little less than Coulomb's, O(dt); then the capped friction halves the speed
    each step)."""
    mu, v0 = 0.3, 0.5
    sim = _sim(0.0, mu, dt)
    m = sim.vertex_masses()
    rest = _settled(sim)
    start = dc.State(x=rest.x, v=torch.tensor([v0, 0.0, 0.0], dtype=f64).expand_as(rest.x).clone(),
                     obstacle_x=rest.obstacle_x)
    states = _run(sim, int(round(0.6 / dt)), state=start)
    ke = torch.tensor([float(0.5 * (m[:, None] * s.v ** 2).sum()) for s in states], dtype=f64)
    speed = torch.stack([s.v.norm(dim=1).max() for s in states])
    dist = float(_mean(sim, states[-1].x - states[0].x)[0])
    pred = v0 ** 2 / (2 * mu * G)
    t_slow = float((speed < 1e-3).nonzero()[0, 0]) * dt
    summary.record(SECTION, f"table slide v0 {v0} m/s, dt {dt}: max step change of kinetic "
                   f"energy {float(ke.diff().max()):+.1e} J, speed after 0.6 s "
                   f"{float(speed[-1]):.1e} m/s, below 1 mm/s at {t_slow:.2f} s (Coulomb stops at "
                   f"{v0 / (mu * G):.3f} s); distance {dist:.5f} m vs v0^2/(2 mu g) {pred:.5f} m "
                   f"({dist / pred - 1:+.2%})")
    assert float(ke.diff().max()) <= 1e-12 * float(ke[0])  # rounding once stopped
    assert (ke.diff()[: int(0.15 / dt)] < 0).all()  # strictly while it slides
    assert float(speed[-1]) < 1e-9
    assert dist == pytest.approx(pred, rel=0.07)


# --- gradients through sliding contact -----------------------------------------------------------

STEPS = 50


class _Sliding:
    """50 steps down the tan = 2 mu slope from the settled cloth given 0.5 m/s (plus a little
    random in-plane velocity) along the slope: every vertex slides at every step."""

    def __init__(self, mu=0.3, dt=0.01):
        self.mu, self.dt = mu, dt
        self.sim = _sim(math.atan(2 * mu), mu, dt)
        n = self.sim.num_vertices
        rest = _settled(self.sim)
        self.x0, self.base = rest.x, rest.obstacle_x
        gen = torch.Generator().manual_seed(0)
        in_plane = torch.tensor([1.0, 1.0, 0.0], dtype=f64)
        self.v0 = (torch.tensor([0.5, 0.0, 0.0], dtype=f64).expand(n, 3)
                   + 0.02 * in_plane * torch.randn(n, 3, generator=gen, dtype=f64))
        self.weights = torch.randn(n, 3, generator=gen, dtype=f64)
        self.direction = torch.randn(n, 3, generator=gen, dtype=f64)
        self.params = self.sim.parameters()
        self.mass = self.sim.vertex_masses()
        self.k = float(self.sim.scene.magic.collision_stiffness) * self.sim.model.vertex_area
        self.r = float(self.sim.scene.magic.repulsion_thickness)

    def loss(self, mu, v0, dz, ds, log=None):
        """Weighted sum of the final positions; the obstacle offset by dz along its normal and
        moved by ds along the slope per step (Control.obstacle_positions). ``log`` gets each
        step's proximity count and the smallest ratio of a vertex's tangential relative speed to
        the speed mu f_n dt / m below which its friction is capped (sticks)."""
        s = dc.State(x=self.x0, v=v0, obstacle_x=self.base)
        params = self.params.replace(obstacle_friction=mu)
        normal = torch.tensor([0.0, 0.0, 1.0], dtype=f64)
        along = torch.tensor([1.0, 0.0, 0.0], dtype=f64)
        for i in range(STEPS):
            pos = self.base + dz * normal + (i + 1) * ds * along
            if log is not None:
                with torch.no_grad():
                    gap = s.x[:, 2] - s.obstacle_x[:, 2].mean()
                    fn = self.k * (self.r - gap).clamp(min=0) ** 2 / (2 * self.r)
                    v_obs = ((pos - s.obstacle_x) / self.dt).mean(0)
                    vt = (s.v - v_obs)[:, :2].norm(dim=1)
                    margin = float((vt / (float(mu) * fn * self.dt / self.mass)).min())
            s = self.sim.step(s, dc.Control(obstacle_positions=pos), params)
            if log is not None:
                log.append((s.status.proximity, s.status.impacts, margin))
        return (self.weights * s.x).sum()


def test_gradient_through_sliding_contact_matches_finite_differences():
    """d loss / d (obstacle_friction, initial velocity along a random direction, obstacle offset
    along the normal, obstacle motion along the slope) through 50 sliding steps against central
    differences with Richardson extrapolation, to 1e-5 relative; the perturbed runs have the
    same proximity pairs at every step, no impacts, and no vertex within a factor 2 of its
    friction cap."""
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
    assert min(mg for _, _, mg in log) > 2  # no vertex near its cap: all slide
    g_mu, g_v, g_dz, g_ds = torch.autograd.grad(loss, (mu, v0, dz, ds))

    mu0 = torch.tensor(case.mu, dtype=f64)
    checks = {
        # name: (analytic, the loss's arguments at eps, FD step h). The normal offset moves the
        # plane in the first step, and the equilibrium penetration is about 2.4 um: its step
        # must be far below that (the loss is nonlinear on that scale).
        "obstacle_friction": (float(g_mu), lambda e: (mu0 + e, case.v0, zero, zero), 1e-4),
        "initial velocity": (float((g_v * case.direction).sum()),
                             lambda e: (mu0, case.v0 + e * case.direction, zero, zero), 1e-4),
        "obstacle normal offset": (float(g_dz), lambda e: (mu0, case.v0, zero + e, zero), 2e-9),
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
                    assert min(mg for _, _, mg in lg) > 2, name
                central[step] = (fp - fm) / (2 * step)
            richardson = (4 * central[h / 2] - central[h]) / 3
            err = abs(richardson - analytic) / abs(analytic)
            err_h = abs(central[h / 2] - analytic) / abs(analytic)
            lines.append(f"{name} {analytic:+.6e}: rel err {err:.1e} (Richardson, h = {h:.0e}),"
                         f" {err_h:.1e} (central, h = {h / 2:.0e})")
            assert err < 1e-5, name
    for line in lines:
        summary.record(SECTION, "gradient 50 sliding steps vs FD: " + line)
