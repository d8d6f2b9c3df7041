"""The wind force integrated over the step (``ModelOptions.wind = "integrated"``, the default)
against ArcSim's explicit force: exact for a free flat cloth, never reversing the motion
relative to the air, bounded in a hurricane, equal to the explicit force as dt -> 0, and
differentiable (gradcheck of the step op in both forms)."""

import math

import pytest
import torch
from summary import record
from test_step import make_case, run_op

import diffcloth as dc
from diffcloth.builtin_scenes import wind_config_path
from diffcloth.mesh import grid

D = torch.float64
SUMMARY = "wind force: integrated over the step against explicit"


def thrown_cloth(v0, mode, density=1.0, drag=0.0, dt=0.005, velocity=(0.0, 0.0, None)):
    """A free 1 m cloth (8x8 cells, gray-interlock) moving as a whole at ``v0`` m/s along z
    (or in its plane when ``velocity`` names x) through still air; no gravity."""
    v = [0.0, 0.0, v0] if velocity[2] is None else list(velocity)
    cloth = dc.Cloth(grid(8, 8, size=1.0), dc.Material.preset("gray-interlock"), velocity=v)
    scene = dc.Scene(cloths=[cloth], gravity=[0.0, 0.0, 0.0],
                     wind=dc.Wind(velocity=[0.0, 0.0, 0.0], density=density, drag=drag),
                     frame_time=dt, frame_steps=1, model=dc.ModelOptions(wind=mode))
    return dc.Simulator(scene)


def areal_density():
    return float(dc.Material.preset("gray-interlock").density)


@pytest.mark.filterwarnings("ignore:step [0-9]+. the simulation is diverging:RuntimeWarning")
@pytest.mark.parametrize("v0", [-50.0, -500.0])
def test_thrown_cloth_decelerates_as_the_exact_solution(v0):
    """dv/dt = -k |v| v, k = rho / sigma, has v(dt) = v0 / (1 + k |v0| dt): the integrated force
    gives it to rounding for a flat cloth; the explicit force sends the cloth back up."""
    k, dt = 1.0 / areal_density(), 0.005
    exact = v0 / (1 + k * abs(v0) * dt)
    got = {}
    for mode in ("integrated", "explicit"):
        sim = thrown_cloth(v0, mode)
        state = sim.step(sim.reset())
        got[mode] = state.v[:, 2]
        assert float(got[mode].max() - got[mode].min()) < 1e-9 * abs(v0)  # uniform
    record(SUMMARY, f"flat cloth thrown at {v0:g} m/s, one 5 ms step: integrated "
           f"{float(got['integrated'].mean()):+.4f} m/s (exact {exact:+.4f}), explicit "
           f"{float(got['explicit'].mean()):+.2f} m/s")
    torch.testing.assert_close(got["integrated"], torch.full_like(got["integrated"], exact),
                               rtol=1e-9, atol=0.0)
    assert float(got["explicit"].mean()) > 0  # ArcSim's explicit force reverses the motion


def test_thrown_cloth_never_reverses():
    """Over 40 steps at any starting speed the cloth keeps falling (relative to still air) and
    slows down monotonically towards rest."""
    for v0 in (-5.0, -50.0, -5000.0):
        sim = thrown_cloth(v0, "integrated")
        state = sim.reset()
        speed = abs(v0)
        for _ in range(40):
            state = sim.step(state)
            vz = state.v[:, 2]
            assert bool((vz < 0).all())
            assert float(-vz.mean()) < speed
            speed = float(-vz.mean())


def test_tangential_drag_decays_exponentially():
    """The linear drag of a cloth sliding in its plane: v(dt) = v0 exp(-c dt), c = drag /
    sigma, exactly; large drag (c dt = 50) stops the cloth without reversing it."""
    sigma = areal_density()
    for drag, dt in ((0.3, 0.02), (50 * sigma / 0.02, 0.02)):
        sim = thrown_cloth(None, "integrated", density=0.0, drag=drag, dt=dt,
                           velocity=(2.0, 0.0, 0.0))
        state = sim.step(sim.reset())
        exact = 2.0 * math.exp(-drag / sigma * dt)
        torch.testing.assert_close(state.v[:, 0], torch.full_like(state.v[:, 0], exact),
                                   rtol=1e-9, atol=1e-13)


def test_integrated_equals_explicit_as_dt_vanishes():
    """The two forms differ by O(dt): the relative difference of one step's velocity change
    at 20 m/s normal speed falls tenfold per tenfold smaller dt."""
    diffs = []
    for dt in (1e-3, 1e-4, 1e-5):
        dv = {}
        for mode in ("integrated", "explicit"):
            sim = thrown_cloth(-20.0, mode, dt=dt)
            dv[mode] = float(sim.step(sim.reset()).v[:, 2].mean()) + 20.0
        diffs.append(abs(dv["integrated"] - dv["explicit"]) / abs(dv["explicit"]))
    record(SUMMARY, "relative difference of the velocity change at dt 1e-3/1e-4/1e-5 s: "
           + " / ".join(f"{d:.2e}" for d in diffs))
    for a, b in zip(diffs, diffs[1:], strict=False):
        assert 8 < a / b < 12


@pytest.mark.filterwarnings("ignore:step [0-9]+. the simulation is diverging:RuntimeWarning")
def test_hurricane_stays_bounded():
    """The material-estimation scene (hanging from two corners) in a 100 m/s wind, 200 steps:
    the explicit force diverges (its step matrix breaks within 10 steps); the integrated one
    stays bounded. The model has no strain limit, so the first steps blow the 1 m cloth out
    several metres downwind of its handles (a 10 kN load on 100 N/m stiffness) until it lies
    along the wind; then it flaps about its handles: its speed below the wind's throughout,
    within 10 m of its start in the first 20 steps and 3 m after them, its edges less than 10
    times their rest length after them."""
    scene = dc.load_scene(wind_config_path())
    scene = scene.replace(wind=dc.Wind(velocity=[0.0, 100.0, 0.0]))
    sim = dc.Simulator(scene)
    state = sim.reset()
    x0 = state.x
    faces = sim.model.faces
    edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    rest = (x0[edges[:, 0]] - x0[edges[:, 1]]).norm(dim=1)
    stretch, moved = [], []
    with torch.no_grad():
        for _ in range(200):
            state = sim.step(state)
            assert torch.isfinite(state.x).all()
            assert float(state.v.norm(dim=1).max()) < 120.0
            moved.append(float((state.x - x0).norm(dim=1).max()))
            length = (state.x[edges[:, 0]] - state.x[edges[:, 1]]).norm(dim=1)
            stretch.append(float((length / rest).max()))
    late = max(stretch[20:])
    assert max(moved[:20]) < 10.0 and max(moved[20:]) < 3.0
    record(SUMMARY, f"100 m/s wind on the hanging cloth, 200 steps of 20 ms: largest edge "
           f"stretch {max(stretch):.1f}x (step {stretch.index(max(stretch)) + 1}), "
           f"{late:.2f}x over steps 21-200; largest displacement {max(moved):.2f} m, "
           f"{max(moved[20:]):.2f} m over steps 21-200")
    assert late < 10.0


def test_paper_model_keeps_the_explicit_force():
    assert dc.ModelOptions.paper().wind == "explicit"
    assert dc.ModelOptions().wind == "integrated"


WIND_INPUTS = ["x", "v", "density", "wind_velocity", "wind_density", "wind_drag"]


@pytest.mark.parametrize("flags", [0, 16], ids=["integrated", "explicit"])
@pytest.mark.parametrize("name", WIND_INPUTS)
def test_gradcheck_strong_wind(name, flags):
    """The step op in a 40 m/s wind with drag, where the integrated force is far from the
    explicit one (rho |vn| dt / sigma about 2), against central differences."""
    kw, _ = make_case("one")
    kw.update(wind_velocity=torch.tensor([5.0, -10.0, 38.0], dtype=D),
              wind_density=torch.tensor(1.2, dtype=D), wind_drag=torch.tensor(0.8, dtype=D),
              model_flags=flags)
    z = 1.2 * 40.0 * kw["dt"] / float(kw["density"][0])
    assert flags or z > 0.2  # the integrated force is in its nonlinear regime

    def f(t):
        x1, v1 = run_op(kw, **{name: t})
        return torch.cat([x1.reshape(-1), v1.reshape(-1)])

    t0 = kw[name].detach().clone()
    eps = 1e-7 if name == "density" else 1e-6
    assert torch.autograd.gradcheck(f, (t0.requires_grad_(True),), eps=eps, atol=1e-7,
                                    rtol=1e-5)


def test_divergence_guard_warns_once_and_flags_the_steps():
    """The hanging cloth with frame_time 0.2 s in a 30 m/s wind under ArcSim's explicit force
    runs away (metres per step) long before its step matrix breaks: the first such step warns,
    naming dt and the explicit wind force, and every such step is flagged."""
    scene = dc.load_scene(wind_config_path())
    scene = scene.replace(frame_time=0.2, wind=dc.Wind(velocity=[0.0, 30.0, 0.0]),
                          model=dc.ModelOptions(wind="explicit"))
    sim = dc.Simulator(scene)
    state = sim.reset()
    with pytest.warns(RuntimeWarning, match="the simulation is diverging") as caught:
        flagged = 0
        for _ in range(8):
            state = sim.step(state)
            flagged += state.status.diverging
    messages = [str(w.message) for w in caught if "diverging" in str(w.message)]
    assert len(messages) == 1 and flagged >= 2
    assert "dt = 0.1 s too large" in messages[0] and "explicit wind force" in messages[0]
    # the safe setting of the stability map: dt <= 0.01 s at 30 m/s, reached by frame_steps 20
    assert "dt <= 0.01 s for a wind of 30 m/s" in messages[0]
    assert "frame_steps = 20 (dt = 0.01 s) here" in messages[0]


def test_divergence_guard_is_quiet_on_the_default_scene():
    sim = dc.Simulator(dc.load_scene(wind_config_path()))
    state = sim.reset()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for _ in range(50):
            state = sim.step(state)
            assert not state.status.diverging


def test_huge_drag_stays_bounded():
    """A drag coefficient of 1e30 (ArcSim's explicit form: 4e26 m after two steps) makes the
    cloth's tangential motion follow the air's, nothing more."""
    scene = dc.load_scene(wind_config_path())
    sim = dc.Simulator(scene.replace(wind=dc.Wind(velocity=[0.0, 5.0, 0.0], drag=1e30)))
    X = sim.rollout(50)
    assert torch.isfinite(X).all() and float(X.abs().max()) < 1.5
    assert float(sim.last_state.v.norm(dim=1).max()) < 5.0
