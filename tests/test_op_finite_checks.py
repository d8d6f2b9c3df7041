"""The compiled ops' checks of non-finite positions: a NaN or an infinity anywhere in a float64
input (contiguous or not, a first, middle or last entry) raises a ValueError naming it."""

import pytest
import torch

import diffcloth as dc
from diffcloth import ops
from diffcloth.envs.basket_throw import build_scene

D = torch.float64
BAD = [float("nan"), float("inf"), float("-inf")]


@pytest.fixture(scope="module")
def throw():
    sim = dc.Simulator(build_scene(4))
    state = sim.reset()
    m = sim.model
    kw = dict(faces=m.faces, edges=m.proximity_edges, edge_faces=m.proximity_edge_faces,
              face_area=m.face_area, vertex_area=m.vertex_area, edge_area=m.edge_area,
              repulsion_thickness=5e-3)
    obstacles = (state.obstacle_x, sim.obstacles.faces, *sim.obstacles.edges)
    return state.x, obstacles, kw


def _spoiled(t: torch.Tensor, flat: int, value: float) -> torch.Tensor:
    out = t.clone()
    out.view(-1)[flat] = value
    return out


@pytest.mark.parametrize("value", BAD)
@pytest.mark.parametrize("where", ["first", "middle", "last"])
def test_proximity_pairs_names_the_non_finite_input(throw, value, where):
    x, obstacles, kw = throw
    for name in ("x", "geometry_x", "obstacle_x"):
        t = obstacles[0] if name == "obstacle_x" else x
        flat = {"first": 0, "middle": t.numel() // 2, "last": t.numel() - 1}[where]
        bad = _spoiled(t, flat, value)
        args = {"x": x, "geometry_x": x, "obstacles": obstacles}
        if name == "obstacle_x":
            args["obstacles"] = (bad, *obstacles[1:])
        else:
            args[name] = bad
        with pytest.raises(ValueError, match=rf"\b{name} contains NaN or Inf"):
            ops.proximity_pairs(args["x"], args["geometry_x"], **kw, obstacles=args["obstacles"])
        batched = {k: (v[None] if k != "obstacles" else (v[0][None], *v[1:]))
                   for k, v in args.items()}
        with pytest.raises(ValueError, match=rf"proximity_pairs_batch: {name} contains NaN"):
            ops.proximity_pairs_batch(batched["x"], batched["geometry_x"], **kw,
                                      obstacles=batched["obstacles"])


def test_proximity_pairs_checks_non_contiguous_positions(throw):
    x, obstacles, kw = throw
    bad = _spoiled(x, 7, float("nan")).t().contiguous().t()  # the same values, transposed
    assert not bad.is_contiguous()
    with pytest.raises(ValueError, match="x contains NaN or Inf"):
        ops.proximity_pairs(bad, x, **kw, obstacles=obstacles)
    pv, pk, pa = ops.proximity_pairs(x.t().contiguous().t(), x, **kw, obstacles=obstacles)
    ref = ops.proximity_pairs(x, x, **kw, obstacles=obstacles)
    assert torch.equal(pv, ref[0]) and torch.equal(pk, ref[1]) and torch.equal(pa, ref[2])


@pytest.mark.parametrize("value", BAD)
def test_ccd_names_the_non_finite_input(value):
    gen = torch.Generator().manual_seed(0)
    xs = torch.rand(5, 4, 3, generator=gen, dtype=D)
    xe = xs + 0.01 * torch.rand(5, 4, 3, generator=gen, dtype=D)
    for name, flat in (("x_start", 0), ("x_end", 59), ("x_start", 31)):
        args = {"x_start": xs, "x_end": xe}
        args[name] = _spoiled(args[name], flat, value)
        with pytest.raises(ValueError, match=rf"{name}: expected finite values"):
            torch.ops.diffcloth.ccd(args["x_start"], args["x_end"], 0, 1e-3)
    hit = torch.ops.diffcloth.ccd(xs, xe, 0, 1e-3)[0]
    assert hit.shape == (5,)


@pytest.mark.parametrize("where", [0, 4, 8])
def test_collide_names_a_mass_that_is_not_positive(where):
    """The least mass is found wherever it is, in one scene and in a batch."""
    from diffcloth.collision import resolve, resolve_batch
    from diffcloth.mesh import grid

    mesh = grid(2, 2, size=0.1)
    x0 = mesh.vertices.to(D)
    x1 = x0 + torch.tensor([0.0, 0.0, -0.01], dtype=D)
    mass = torch.full((9,), 0.01, dtype=D)
    z, _ = resolve(x0, x1, mesh.faces, mass)
    assert torch.equal(z, x1)  # a falling sheet alone: no impact
    for bad in (0.0, -2.5):
        m = mass.clone()
        m[where] = bad
        with pytest.raises(ValueError, match=rf"mass: expected positive entries, got minimum "
                                             rf"{bad:g}"):
            resolve(x0, x1, mesh.faces, m)
        with pytest.raises(ValueError, match=rf"mass: expected positive entries, got minimum "
                                             rf"{bad:g}"):
            resolve_batch([x0, x0], [x1, x1], mesh.faces, [mass, m])
