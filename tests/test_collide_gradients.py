"""Gradients of the collision response: gradchecks on tiny stable scenes (vertex-face impacts,
self-collision, the vertex masses, a clamped contact point, edge-edge impacts, later detection
rounds), the QR and dense KKT backwards against each other and the forward, and the backward's
records."""

import numpy as np
import pytest
import torch
from collide_scenes import OBSTACLES, f64, grid, random_rotation, tiny_scene

from diffcloth import _collision_ops, collision, obstacles


@pytest.mark.parametrize("backward", ["qr", "kkt"])
def test_gradcheck_tiny_scene(backward):
    xs, xe, faces, mass, os_, oe, of = tiny_scene()
    z, status = collision.resolve(xs, xe, faces, mass, (os_, oe, of), thickness=1e-3)
    assert status.converged and status.impacts == 4
    inputs = tuple(t.clone().requires_grad_() for t in (xs, xe, os_, oe))

    def fn(a, b, o1, o2):
        return collision.resolve(
            a, b, faces, mass, (o1, o2, of), thickness=1e-3, backward=backward
        )[0]

    assert torch.autograd.gradcheck(fn, inputs)


def test_gradcheck_self_collision_scene():
    # A single vertex (with its triangle) falling through a larger cloth triangle.
    xs = torch.tensor(
        [
            [0, 0, 0.0],
            [1, 0, 0.0],
            [0, 1, 0.0],
            [0.25, 0.25, 0.1],
            [1.6, 0.3, 0.5],
            [0.3, 1.6, 0.5],
        ],
        dtype=f64,
    )
    xe = xs.clone()
    xe[3] += torch.tensor([0.02, 0.01, -0.2], dtype=f64)
    xe[:3, 2] += torch.tensor([0.01, -0.02, 0.03], dtype=f64)
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]])
    mass = torch.tensor([1.0, 1.2, 0.8, 0.5, 1.0, 1.0], dtype=f64)
    z, status = collision.resolve(xs, xe, faces, mass, thickness=1e-3)
    assert status.converged and status.impacts == 1
    inputs = (xs.clone().requires_grad_(), xe.clone().requires_grad_())
    assert torch.autograd.gradcheck(
        lambda a, b: collision.resolve(a, b, faces, mass, thickness=1e-3)[0], inputs
    )


def test_gradcheck_self_collision_masses():
    """The response depends on the vertex masses (the QPs' metric) wherever an impact joins
    vertices of unequal mass: gradchecked with respect to them, and the mass gradient is not
    zero."""
    xs = torch.tensor([[0, 0, 0.0], [1, 0, 0.0], [0, 1, 0.0], [0.25, 0.25, 0.1],
                       [1.6, 0.3, 0.5], [0.3, 1.6, 0.5]], dtype=f64)
    xe = xs.clone()
    xe[3] += torch.tensor([0.02, 0.01, -0.2], dtype=f64)
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]])
    mass = torch.tensor([1.0, 1.2, 0.8, 0.5, 1.0, 1.0], dtype=f64, requires_grad=True)
    z = collision.resolve(xs, xe, faces, mass, thickness=1e-3)[0]
    (g,) = torch.autograd.grad((z * torch.linspace(-1, 1, 18, dtype=f64).reshape(6, 3)).sum(),
                               mass)
    assert g[:4].abs().min() > 0 and torch.all(g[4:] == 0)
    assert torch.autograd.gradcheck(
        lambda m: collision.resolve(xs, xe, faces, m, thickness=1e-3)[0], (mass,))


def test_gradcheck_clamped_contact():
    """A vertex passing a tilting obstacle triangle just beyond its edge (within the thickness):
    the contact point is clamped to that edge, and its place along it moves with the
    positions (held constant, the gradient fails this check)."""
    obs = torch.tensor([[0, 0, 0.0], [1, 0, 0.0], [0, 1, 0.0]], dtype=f64)
    obs_end = obs.clone()
    obs_end[1, 2], obs_end[2, 2] = 0.03, -0.02
    of = torch.tensor([[0, 1, 2]])
    xs = torch.tensor([[0.7002, 0.3002, 0.05], [0.9, 0.8, 0.3], [0.6, 0.9, 0.35]], dtype=f64)
    xe = xs.clone()
    xe[0, 2], xe[0, 0] = -0.05, xe[0, 0] + 0.001
    faces = torch.tensor([[0, 1, 2]])
    mass = torch.tensor([1.0, 1.3, 0.7], dtype=f64)

    def fn(a, b, o1, o2):
        return collision.resolve(a, b, faces, mass, (o1, o2, of), thickness=1e-3,
                                 self_collision=False)[0]

    z, status = collision.resolve(xs, xe, faces, mass, (obs, obs_end, of), thickness=1e-3,
                                  self_collision=False)
    assert status.impacts > 0 and z[0, 2] > 0  # held above the face's edge
    inputs = tuple(t.clone().requires_grad_() for t in (xs, xe, obs, obs_end))
    assert torch.autograd.gradcheck(fn, inputs)


def test_gradient_through_later_detection_rounds():
    """A box drop whose response needs three detection rounds (68, 2 and 2 impacts): the
    impacts of rounds 1 and 2 met the motion to the previous round's solution, and the gradient
    follows that solution (the rounds' projections rebuilt); with those ends held constant it
    was 16% off."""
    rng = np.random.default_rng(5)
    ov, of = OBSTACLES["box"]()
    v, faces = grid(6, 0.7)
    xs = v.numpy() @ random_rotation(rng, 0.4).T + np.array(
        [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.0])
    xs[:, 2] += 0.03 - xs[:, 2].min()
    xe = xs + np.array([0.0, 0.0, -rng.uniform(0.15, 0.4)]) + rng.normal(0, 0.02, xs.shape)
    xs, xe = torch.tensor(xs), torch.tensor(xe)
    mass = torch.full((xs.shape[0],), 0.01, dtype=f64)

    def fn(a, b):
        return collision.resolve(a, b, faces, mass, (ov, ov, of), thickness=1e-3)[0]

    status = collision.resolve(xs, xe, faces, mass, (ov, ov, of), thickness=1e-3)[1]
    assert [r[1] for r in status.rounds] == [68, 2, 2, 0] and not status.fallback
    assert torch.autograd.gradcheck(fn, (xs.clone().requires_grad_(),
                                         xe.clone().requires_grad_()))


def test_compare_backwards_records_pairs_only_while_recording():
    xs, xe, faces, mass, os_, oe, of = tiny_scene()

    def backward():
        xe_g = xe.clone().requires_grad_()
        z, status = collision.resolve(xs, xe_g, faces, mass, (os_, oe, of), thickness=1e-3)
        z.sum().backward()
        return status.zones, xe_g.grad

    collision.reset_collision_stats()
    with collision.compare_backwards():
        backward()
    assert collision.collision_stats().shape == (0, 4)  # not recording: no comparison
    with (collision.recording_stats(), collision.compare_backwards(),
          collision.capture_zone_backwards() as calls):
        zones, grad = backward()
    rec = collision.collision_stats()
    assert rec.shape == (2 * zones, 4) and len(calls) == 1
    assert (rec[0::2, 0] == 0).all() and (rec[1::2, 0] == 1).all()  # QR, KKT on the same QP
    assert torch.equal(rec[0::2, 2], rec[1::2, 2])
    collision.reset_collision_stats()
    with collision.recording_stats():
        gx, _, _, _ = calls[0].replay()  # the same backward, timed again
    torch.testing.assert_close(gx, grad)
    assert torch.equal(collision.collision_stats()[:, 2], rec[0::2, 2])
    collision.reset_collision_stats()


def test_qr_and_kkt_gradients_agree_on_a_drop():
    rng = np.random.default_rng(4)
    ov, of = obstacles.plane(2.0, resolution=3)
    v, faces = grid(5, 0.5)
    xs = torch.tensor(v.numpy() + np.array([0.03, 0.02, 0.05]))
    xe = (
        xs + torch.tensor(rng.normal(0, 0.01, xs.shape)) - torch.tensor([0, 0, 0.1])
    ).requires_grad_()
    mass = torch.full((xs.shape[0],), 0.01, dtype=f64)
    w = torch.randn(xs.shape, dtype=f64)
    grads = []
    for backward in ("qr", "kkt"):
        z, status = collision.resolve(
            xs, xe, faces, mass, (ov, ov, of), thickness=1e-3, backward=backward
        )
        (g,) = torch.autograd.grad((z * w).sum(), xe)
        grads.append(g)
    assert status.impacts > 0
    torch.testing.assert_close(grads[0], grads[1], atol=1e-9, rtol=1e-9)


def test_matches_the_forward_solution():
    xs, xe, faces, mass, os_, oe, of = tiny_scene()
    z0, _ = collision.resolve(xs, xe, faces, mass, (os_, oe, of), thickness=1e-3)
    z1, _ = collision.resolve(
        xs, xe.clone().requires_grad_(), faces, mass, (os_, oe, of), thickness=1e-3
    )
    torch.testing.assert_close(z0, z1.detach(), atol=1e-12, rtol=0)
    # every vertex ends at least the thickness above the (moved) obstacle plane
    n = torch.linalg.cross(oe[1] - oe[0], oe[2] - oe[0])
    n = n / n.norm()
    assert float(((z0 - oe[0]) @ n).min()) >= 1e-3 - 1e-12


def test_no_impact_is_identity():
    v, faces = grid(4, 0.5)
    xs = v + torch.tensor([0, 0, 1.0], dtype=f64)
    xe = (xs + 0.01).requires_grad_()
    z, status = collision.resolve(xs, xe, faces, torch.ones(16, dtype=f64))
    assert status.impacts == 0 and status.converged and not status.fallback
    (g,) = torch.autograd.grad(z.sum(), xe)
    torch.testing.assert_close(g, torch.ones_like(g))


def test_gradcheck_edge_edge_scene():
    # A cloth triangle falls across the top edge of a vertical, moving obstacle triangle: two
    # edge-edge impacts in one zone.
    obs_start = torch.tensor([[0.0, -2, 0.0], [0.02, 2, 0.01], [0, 0, -1.0]], dtype=f64)
    obs_end = obs_start + torch.tensor([0.01, 0, 0], dtype=f64)
    obs_faces = torch.tensor([[0, 1, 2]])
    xs = torch.tensor([[-0.3, -0.2, 0.1], [0.35, -0.25, 0.12], [0.05, 0.3, 0.11]], dtype=f64)
    xe = xs - torch.tensor([[0, -0.02, 0.2], [0, -0.02, 0.25], [0, -0.02, 0.22]], dtype=f64)
    faces = torch.tensor([[0, 1, 2]])
    mass = torch.tensor([1.0, 2.0, 1.5], dtype=f64)
    out = _collision_ops.collide(
        xs,
        xe,
        faces,
        collision.mesh_edges(faces),
        mass,
        obs_start,
        obs_end,
        obs_faces,
        collision.mesh_edges(obs_faces),
        True,
        1e-3,
        30,
    )
    assert out.kind.tolist() == [collision.EDGE_EDGE] * 2
    inputs = tuple(t.clone().requires_grad_() for t in (xs, xe, obs_start, obs_end))
    for backward in ("qr", "kkt"):
        assert torch.autograd.gradcheck(
            lambda a, b, o1, o2, backward=backward: collision.resolve(
                a, b, faces, mass, (o1, o2, obs_faces), thickness=1e-3, backward=backward
            )[0],
            inputs,
        )
