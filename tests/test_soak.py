"""Memory over a training run: repeated rollouts with contact and their backward passes must
not grow the process (statistics off by default, kept factors freed with their graphs)."""

import dataclasses
import gc
import os

import pytest
import torch

import diffcloth as dc
from diffcloth import collision, ops


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _iteration(sim, density):
    params = sim.parameters([dataclasses.replace(sim.scene.cloths[0].material, density=density)])
    X = sim.rollout(8, params=params)
    loss = X[-1, :, 2].mean()
    (grad,) = torch.autograd.grad(loss, density)
    return float(loss.detach()), float(grad)


@pytest.mark.slow
def test_training_loop_memory_is_flat():
    cloth = dc.grid(6, 6, size=0.4, origin=(-0.2, -0.2, 0.21))
    box = dc.Mesh(*dc.obstacles.box(size=(0.3, 0.3, 0.2), center=(0.0, 0.0, 0.1)))
    scene = dc.Scene(cloths=[dc.Cloth(cloth, dc.Material.preset("gray-interlock"),
                                      velocity=torch.tensor([0.0, 0.0, -1.0]))],
                     obstacles=[dc.Obstacle(box)], frame_time=0.01, frame_steps=1)
    sim = dc.Simulator(scene)
    assert not collision.collision_stats_info().recording
    collision.reset_collision_stats()
    density = torch.tensor(0.2, dtype=torch.float64, requires_grad=True)
    baseline_factors = ops.factor_memory()["factors"]
    with collision.record_status() as log:
        _iteration(sim, density)
    assert sum(st.impacts for st in log) > 0  # the rollouts are in contact
    for _ in range(20):  # warm-up: caches, allocator pools
        _iteration(sim, density)
    gc.collect()
    before = _rss_bytes()
    losses = [_iteration(sim, density) for _ in range(200)]
    gc.collect()
    growth = _rss_bytes() - before
    assert all(l == losses[0] for l in losses)  # the same rollout each time
    assert growth < 10 * 2**20, f"resident memory grew by {growth / 2**20:.1f} MB"
    assert ops.factor_memory()["factors"] == baseline_factors  # none outlives its graph
    assert collision.collision_stats().shape[0] == 0  # nothing recorded while off
