"""Seams of duplicated vertices (coincident at rest, sharing no edge), unwelded and welded:
the seam issue's scene (an 8x8 grid cut along its middle column, dropped 5 cm on a 0.4 m box,
self-collision on) without a crossing at any step either way, the collision aliases of the
model and their opening, and the crossing check at a seam (reset() and
Simulator.intersections)."""

import dataclasses
import warnings

import pytest
import summary
import torch
from seam_meshes import box_scene, seam_column, seam_grid

import diffcloth as dc
from diffcloth import collision

f64 = torch.float64
SECTION = "seams: crossings of the cut grid dropped on a box (60 steps)"


def _drop(mesh, steps=60):
    """The seam scene: crossings per step by the simulator's check (aliases) and by the plain
    check (no aliases), the statuses, the seam's widest opening."""
    sim = dc.Simulator(box_scene(mesh))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning at reset: the seam is no crossing
        s = sim.reset()
    m = sim.model
    counts = dict(crossings=0, plain=0, fallbacks=0, unconverged=0, impacts=0)
    gap = 0.0
    with torch.no_grad():
        for _ in range(steps):
            s = sim.step(s)
            counts["crossings"] += len(sim.intersections(s))
            counts["plain"] += len(collision.intersections(
                s.x, m.faces, (s.obstacle_x, sim.obstacle_faces), edges=m.edges))
            counts["fallbacks"] += int(s.status.fallback)
            counts["unconverged"] += int(not s.status.converged)
            counts["impacts"] += s.status.impacts
            if mesh.num_vertices == 90:  # kept: the seam's sides
                pairs = seam_column()
                gap = max(gap, float((s.x[pairs[:, 0]] - s.x[pairs[:, 1]]).norm(dim=1).max()))
    return counts, gap, s


@pytest.mark.parametrize("weld", [False, True], ids=["kept", "welded"])
def test_seam_dropped_on_a_box_never_crosses(weld):
    mesh = seam_grid()
    if weld:
        mesh = mesh.weld()
    counts, gap, s = _drop(mesh)
    summary.record(SECTION, f"{'welded' if weld else 'kept':>6}: {counts}, seam open by "
                            f"{gap:.3g} m at most")
    assert counts["crossings"] == 0 and counts["plain"] == 0
    assert counts["fallbacks"] == 0 and counts["unconverged"] == 0
    assert counts["impacts"] > 0  # in contact with the box
    assert float(s.x[:, 2].min()) < -0.05  # draped over the box's sides


def test_model_aliases():
    sim = dc.Simulator(box_scene(seam_grid()))
    a = sim.model.aliases
    pairs = seam_column()
    expected = torch.arange(90)
    expected[pairs[:, 1]] = pairs[:, 0]
    assert torch.equal(a, expected)
    assert [g.tolist() for g in sim.model.seams] == pairs.tolist()
    assert dc.Simulator(box_scene(dc.grid(8, 8))).model.aliases is None
    # two cloths: the second's seam in merged indices
    scene = box_scene(dc.grid(2, 2))
    scene = scene.replace(cloths=[scene.cloths[0], dc.Cloth(seam_grid(), scene.cloths[0].material)])
    model = dc.Simulator(scene).model
    assert model.seams[0].tolist() == [9 + 4, 9 + 81]
    assert int(model.aliases[9 + 81]) == 9 + 4 and int(model.aliases[3]) == 3


def test_simulator_opens_a_seam_by_a_hairline():
    """With self-collision handled the seam starts open by twice the collision thickness
    (0.2 mm), each side moved across it towards its own panel; every other vertex is where the
    mesh has it, to the bit. Without self-collision, and for a welded or plain mesh, nothing
    moves."""
    mesh = seam_grid()
    sim = dc.Simulator(box_scene(mesh))
    x0, x = sim.model.x0, mesh.vertices
    pairs = seam_column()
    gap = 2 * sim.scene.magic.projection_thickness
    part = x0[pairs[:, 1]] - x0[pairs[:, 0]]
    torch.testing.assert_close(part, torch.tensor([gap, 0.0, 0.0], dtype=f64).expand(9, 3),
                               rtol=0, atol=1e-12)
    moved = torch.zeros(90, dtype=torch.bool)
    moved[pairs.reshape(-1)] = True
    assert torch.equal(x0[~moved], x[~moved])
    assert sim.collision_aliases(x0) is None  # apart: two sheets touching along a line
    state = sim.reset()
    assert torch.equal(state.x, x0)
    plain = box_scene(mesh).replace(self_collision=False)
    assert torch.equal(dc.Simulator(plain).model.x0, x)
    welded = mesh.weld()
    assert torch.equal(dc.Simulator(box_scene(welded)).model.x0, welded.vertices)


def test_aliases_hold_while_the_seam_touches():
    """A seam vertex is its representative's alias while within the coincidence tolerance of
    it: a state with the seam closed (given by the caller, or not opened) is one vertex for the
    collision topology there."""
    mesh = seam_grid()
    sim = dc.Simulator(box_scene(mesh))
    x = mesh.vertices.clone()
    assert torch.equal(sim.collision_aliases(x), sim.model.aliases)
    tol = sim.model.alias_tolerance
    assert tol == pytest.approx(1e-9 * 0.0854, rel=1e-2)  # 1e-9 of the mean edge
    x[81, 0] += 0.5 * tol
    x[82, 2] += 2 * tol
    a = sim.collision_aliases(x)
    assert int(a[81]) == 4 and int(a[82]) == 82
    assert torch.equal(a[83:], sim.model.aliases[83:])


H = 0.6 / 8  # the cell


def _crossed_seam(how):
    """Positions of the seam grid, its seam moved: ``"touching"``, the left side's seam vertices
    4 and 13 3e-11 m off their twins 81 and 82 (within the coincidence tolerance), 4 below the
    right panel and 13 above it, so that the edge [4, 13] lying on its twin [81, 82] cuts a
    sliver of the right panel's face [81, 14, 82]: the seam itself; ``"opened"``, 4 and 13
    moved over the right panel (x = h/3), 4 1 cm below and 13 1 cm above: the left side's seam
    edge through that face; ``"folded"``, the seam closed, the left side's next vertices 3 and
    12 moved over the right panel, 3 below and 12 above: its edge [3, 12] through it."""
    x = seam_grid().vertices.clone()
    move = {"touching": {4: (3e-11, 0.0, -3e-11), 13: (3e-11, 0.0, 3e-11)},
            "opened": {4: (H / 3, 0.0, -0.01), 13: (H / 3, 0.0, 0.01)},
            "folded": {3: (4 * H / 3, 0.0, -0.01), 12: (4 * H / 3, 0.0, 0.01)}}[how]
    for v, d in move.items():
        x[v] += torch.tensor(d, dtype=f64)
    return x


def test_crossing_check_at_a_seam():
    """Both ways: the seam touching (an edge on its twin) is no crossing with the aliases, where
    the plain check counts it; a sheet passing through the other at the seam is one with the
    aliases as without, the seam closed or opened."""
    sim = dc.Simulator(box_scene(seam_grid()))
    m = sim.model

    def check(x, aliases):
        return collision.intersections(x, m.faces, edges=m.edges, aliases=aliases)

    x = _crossed_seam("touching")
    plain = check(x, None)
    assert len(plain) > 0  # what the check saw before the aliases: the seam itself
    assert [4, 13] in m.edges[plain.edge].tolist()
    assert len(check(x, sim.collision_aliases(x))) == 0
    for how, edge in (("folded", [3, 12]), ("opened", [4, 13])):
        x = _crossed_seam(how)
        through = check(x, sim.collision_aliases(x))
        assert edge in m.edges[through.edge].tolist(), how
        assert torch.equal(through.edge, check(x, None).edge), how
    # the aliases at rest alone would hide the opened seam's crossing
    assert len(check(x, m.aliases)) == 0


def test_reset_counts_a_crossing_through_a_seam():
    """reset() warns for a sheet through the other at a seam, not for the seam itself: a mesh
    whose seam touches within its tolerance starts open and clean, a state with the seam
    closed has no crossing for Simulator.intersections (the aliases), and one through the seam
    has."""
    touching = _crossed_seam("touching")
    sim = dc.Simulator(box_scene(seam_grid().with_vertices(touching)))
    assert sim.model.aliases is not None  # still a seam
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        state = sim.reset()
    assert len(sim.intersections(state)) == 0
    closed = dataclasses.replace(state, x=touching)
    assert len(sim.intersections(closed)) == 0
    assert len(collision.intersections(touching, sim.model.faces, edges=sim.model.edges)) > 0
    opened = dataclasses.replace(state, x=_crossed_seam("opened"))
    assert len(sim.intersections(opened)) > 0
    folded = dc.Simulator(box_scene(seam_grid().with_vertices(_crossed_seam("folded"))))
    with pytest.warns(RuntimeWarning, match=r"starts intersected: [1-9]\d* edge\(s\) "
                                            r"cross a triangle \([1-9]\d* cloth-cloth"):
        state = folded.reset()
    assert len(folded.intersections(state)) > 0


def test_opening_keeps_the_gradient_of_the_start():
    """The seam's opening is a constant shift: the initial positions' gradient passes through
    it unchanged, and a mesh without seams comes back as it is."""
    from diffcloth import seams

    mesh = seam_grid()
    x = mesh.vertices.clone().requires_grad_()
    opened = seams.open_seams(x, mesh.edges, mesh.coincident_vertices(), 2e-4)
    assert opened.requires_grad
    (opened * torch.arange(90, dtype=f64)[:, None]).sum().backward()
    assert torch.equal(x.grad, torch.arange(90, dtype=f64)[:, None].expand(90, 3))
    gap = opened[seam_column()[:, 1]] - opened[seam_column()[:, 0]]
    torch.testing.assert_close(gap.norm(dim=1), torch.full((9,), 2e-4, dtype=f64),
                               rtol=0, atol=1e-12)
    assert seams.open_seams(x, mesh.edges, [], 2e-4) is x
