"""The contact response as a function of the state (the default model: continuous proximity
pairs, the contact at the end of the step, csrc/core/contact.h): a flat cloth landing on a box
responds to a perturbation of its start in proportion to it, the same for its mirror winding,
with and without self-collision, and on another cloth; and the gradient through long resting
contact stays bounded and agrees with finite differences of the same loss.

Under ArcSim's rules (``ModelOptions.paper()``: the closest pair per primitive and side,
linearized at the start) the same landing jumps by millimetres for a 1e-12 m change of its
start: a pair that appears or vanishes with its full penalty decides where the cloth goes.
"""

import math
import warnings

import pytest
import summary
import torch

import diffcloth as dc
from diffcloth import obstacles

D = torch.float64
SECTION = "contact as a function of the state: perturbations, winding, resting gradient"
FIG = "contact-continuity"  # the table of docs/contact.md these figures fill


def _landing(flip=False, self_collision=True, model=None, n=8, on_cloth=False):
    """An n x n cloth, 0.5 m, 5 cm above a 0.4 m box (dt 0.01 s); ``flip``: every face's
    winding reversed; ``on_cloth``: a second, 0.45 m cloth resting 2 mm above the box top,
    under the first (cloth-cloth contact)."""
    mesh = dc.grid(n, n, size=0.5, origin=(-0.25, -0.25, 0.05))
    if flip:
        mesh = dc.Mesh(mesh.vertices, mesh.faces[:, [0, 2, 1]], uv=mesh.uv)
    cloths = [dc.Cloth(mesh, dc.Material.preset("gray-interlock"))]
    if on_cloth:
        cloths.append(dc.Cloth(dc.grid(n, n, size=0.45, origin=(-0.225, -0.225, 0.002)),
                               dc.Material.preset("gray-interlock")))
    box = dc.Obstacle(dc.Mesh(*obstacles.box((0.4, 0.4, 0.4), (0.0, 0.0, -0.2))))
    return dc.Scene(cloths=cloths, obstacles=[box], frame_time=0.01, frame_steps=1,
                    self_collision=self_collision, model=model or dc.ModelOptions())


def _positions(scene, steps, eps=0.0):
    """The positions after each step; ``eps``: a seeded perturbation of that size (m) of every
    initial position."""
    sim = dc.Simulator(scene)
    s = sim.reset()
    if eps:
        gen = torch.Generator().manual_seed(0)
        s = dc.State(x=s.x + eps * torch.randn(s.x.shape, generator=gen, dtype=D), v=s.v,
                     obstacle_x=s.obstacle_x)
    out, first_contact = [], None
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in range(steps):
            s = sim.step(s)
            out.append(s.x.clone())
            if first_contact is None and s.status.proximity > 0:
                first_contact = k
    return out, first_contact


def _gap(a, b):
    return [float((p - q).norm(dim=1).max()) for p, q in zip(a, b, strict=True)]


@pytest.mark.parametrize("self_collision", [True, False])
def test_flat_landing_responds_in_proportion_to_a_perturbation(self_collision):
    """A 1e-12 m perturbation of the start moves the state after the first contact step (the
    first with proximity pairs, after the landing's impacts) by at most 1e-9 m, and by at most
    1e-9 m after 60 steps; a 1e-10 m one by at most 1e-7 m at every step (measured: about 40
    times the perturbation, where ArcSim's rules jumped by 8.7 mm). The rest of the response
    to the smallest perturbations is the stretching table's: its principal direction at an
    isotropic stretch is ill-conditioned (docs/contact.md), a cloth model property."""
    base, first = _positions(_landing(self_collision=self_collision), 60)
    tiny, _ = _positions(_landing(self_collision=self_collision), 60, eps=1e-12)
    small, _ = _positions(_landing(self_collision=self_collision), 60, eps=1e-10)
    g_tiny, g_small = _gap(base, tiny), _gap(base, small)
    summary.record(SECTION, f"flat landing (self-collision {self_collision}): first contact step "
                   f"{first + 1}; a 1e-12 m perturbation moves it by {g_tiny[first]:.2e} m there "
                   f"and {g_tiny[-1]:.2e} m after 60 steps (largest {max(g_tiny):.2e}); 1e-10 m: "
                   f"largest {max(g_small):.2e} m ({max(g_small) / 1e-10:.0f}x)")
    summary.figure(FIG, f"perturbation self {self_collision}", first_contact_step=first + 1,
                   tiny_at_first_contact=g_tiny[first], tiny_after=g_tiny[-1],
                   tiny_largest=max(g_tiny), small_largest=max(g_small), steps=60)
    assert first is not None and first >= 9
    assert g_tiny[first] <= 1e-9 and g_tiny[-1] <= 1e-9
    assert max(g_small) <= 1e-7


def test_flat_landing_does_not_depend_on_the_winding():
    """Every face's winding reversed: the same landing to 1e-12 m at every step (ArcSim's rules
    jumped by 8.7 mm at the first contact step)."""
    a, _ = _positions(_landing(), 60)
    b, _ = _positions(_landing(flip=True), 60)
    gap = max(_gap(a, b))
    summary.record(SECTION, f"flat landing, reversed winding: largest difference over 60 steps "
                   f"{gap:.2e} m")
    summary.figure(FIG, "winding", largest=gap, steps=60)
    assert gap <= 1e-12


def test_landing_on_a_cloth_responds_in_proportion_to_a_perturbation():
    """The cloth landing on a second cloth that rests on the box (cloth-cloth contact): a
    1e-10 m perturbation of the start moves the state by at most 1e-7 m over 40 steps."""
    base, first = _positions(_landing(on_cloth=True), 40)
    small, _ = _positions(_landing(on_cloth=True), 40, eps=1e-10)
    gap = _gap(base, small)
    summary.record(SECTION, f"landing on a cloth: first contact step {first + 1}; a 1e-10 m "
                   f"perturbation moves the state by at most {max(gap):.2e} m over 40 steps")
    summary.figure(FIG, "on a cloth", largest=max(gap), steps=40)
    assert max(gap) <= 1e-7


def test_arcsim_rules_jump():
    """The same landing under ArcSim's rules: the 1e-12 m perturbation moves the state after
    the first contact step by more than 1e-4 m (what the continuous rules remove)."""
    model = dc.ModelOptions(proximity_pairs="arcsim", contact="linearized")
    base, first = _positions(_landing(model=model), 14)
    tiny, _ = _positions(_landing(model=model), 14, eps=1e-12)
    gap = _gap(base, tiny)
    summary.record(SECTION, f"flat landing under ArcSim's rules: a 1e-12 m perturbation moves "
                   f"it by {gap[first]:.2e} m at the first contact step")
    summary.figure(FIG, "arcsim rules", at_first_contact=gap[first])
    assert gap[first] > 1e-4


# --- the gradient through long resting contact ------------------------------------------------


def _resting(collisions=True):
    """A 0.5 m cloth (10x10 cells, the preset material, no damping) dropped 5 cm onto a 0.4 m
    box and left resting (or falling freely with collisions disabled), dt 0.01 s."""
    cloth = dc.Cloth(dc.grid(10, 10, size=0.5, origin=(-0.25, -0.25, 0.05)),
                     dc.Material.preset("gray-interlock"))
    box = dc.Obstacle(dc.Mesh(*obstacles.box((0.4, 0.4, 0.4), (0.0, 0.0, -0.2))))
    return dc.Simulator(dc.Scene(cloths=[cloth], obstacles=[box], frame_time=0.01,
                                 frame_steps=1, self_collision=False,
                                 disable=[] if collisions else ["collisions"]))


def _mean_height(sim, steps, rho, grad=False):
    params = sim.parameters()
    with torch.set_grad_enabled(grad):
        x = sim.rollout(steps, params=params.replace(density=rho))
    return x[-1][:, 2].mean()


@pytest.mark.slow
def test_resting_gradient_is_bounded_and_agrees_with_finite_differences():
    """d(mean final height)/d(density) after 200 steps of resting on the box, undamped, the
    default options: within 100 times the free fall's (-6.5), and within 10% of the slope of a
    least-squares line through the loss at relative density changes of +-1e-3, 3e-3 and 1e-2
    (the smoothed central difference), which itself is steady over those steps (measured:
    -0.00222 analytic, -0.0022 to -0.0023 from each step). The gradient's growth backwards
    through the 200 steps stays below 1e3."""
    sim = _resting()
    rho0 = sim.parameters().density.detach().clone()
    rho = rho0.clone().requires_grad_()
    (grad,) = torch.autograd.grad(_mean_height(sim, 200, rho, grad=True), rho)
    grad = float(grad)
    growth = sim.gradient_monitor.growth
    free = _resting(collisions=False)
    rf = rho0.clone().requires_grad_()
    (g_free,) = torch.autograd.grad(_mean_height(free, 200, rf, grad=True), rf)
    rels = (-1e-2, -3e-3, -1e-3, 1e-3, 3e-3, 1e-2)
    base = float(_mean_height(sim, 200, rho0))
    d = torch.tensor([r * float(rho0) for r in rels], dtype=D)
    dl = torch.tensor([float(_mean_height(sim, 200, rho0 * (1 + r))) - base for r in rels],
                      dtype=D)
    slope = float((d * dl).sum() / (d * d).sum())
    each = (dl / d).tolist()
    summary.record(SECTION, f"resting on the box, 200 steps, no damping: d(mean height)/d(rho) "
                   f"{grad:.5f} (free fall {float(g_free):.3f}); smoothed difference {slope:.5f} "
                   f"(each step {min(each):.5f} .. {max(each):.5f}); growth backwards "
                   f"{growth:.3g}")
    assert abs(grad) < 100 * abs(float(g_free))
    assert grad * slope > 0 and abs(grad / slope - 1) < 0.1
    assert max(each) - min(each) < 0.2 * abs(slope)
    assert growth < 1e3
    assert math.isfinite(grad)


def test_gradient_through_a_landing_agrees_with_finite_differences():
    """The gradient of the positions after a landing and 10 resting steps with respect to the
    initial velocity, the cloth off the box's grid lines (shifted 1.3 mm, -0.7 mm), against
    central differences: the stretching stiffness's direction is undefined at the isotropic
    strain of a cloth lying flat, and without the blend near it (csrc/core/cloth_model.h,
    kIsotropyScale) the gradient was 9.5e7 against a difference of -1.5."""
    sim = _resting()
    s0 = sim.reset()
    s0 = dc.State(x=s0.x + torch.tensor([0.0013, -0.0007, 0.0], dtype=D), v=s0.v,
                  obstacle_x=s0.obstacle_x)
    gen = torch.Generator().manual_seed(0)
    u = torch.randn(s0.v.shape, generator=gen, dtype=D)
    weights = torch.linspace(0.5, 1.5, s0.x.numel(), dtype=D).reshape(s0.x.shape)

    def loss(v0, grad=False):
        with warnings.catch_warnings(), torch.set_grad_enabled(grad):
            warnings.simplefilter("ignore", RuntimeWarning)
            x = sim.rollout(20, state=dc.State(x=s0.x, v=v0, obstacle_x=s0.obstacle_x))
        return (x[-1] * weights).sum()

    v = s0.v.clone().requires_grad_()
    (g,) = torch.autograd.grad(loss(v, grad=True), v)
    analytic = float((g * u).sum())
    fd = [(float(loss(s0.v + e * u)) - float(loss(s0.v - e * u))) / (2 * e) for e in (1e-6, 1e-7)]
    summary.record(SECTION, f"landing and 10 resting steps, off the grid lines: d(loss)/d(v0) . u "
                   f"{analytic:.5f}, central differences {fd[0]:.5f} (1e-6), {fd[1]:.5f} (1e-7); "
                   f"growth backwards {sim.gradient_monitor.growth:.3g}")
    assert abs(fd[0] - fd[1]) < 0.02 * abs(fd[1])
    assert abs(analytic - fd[1]) < 0.05 * abs(fd[1])
    assert sim.gradient_monitor.growth < 1e3
