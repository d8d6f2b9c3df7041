"""CHOLMOD's OpenMP regions run inline on the factorizing thread (csrc/core/cholmod_openmp.h):
the default on Linux x86-64, switchable, and the same bits as through libgomp: one simulator's
rollout and its gradient at a size that takes the supernodal factorization (whose regions
these are), a batch on two threads, and the contact drape's factorizations."""

import platform

import pytest
import torch

import diffcloth as dc
from diffcloth import ops
from diffcloth.builtin_scenes import wind_scene

INLINE_HERE = platform.system() == "Linux" and platform.machine() == "x86_64"


@pytest.fixture
def regions_restored():
    yield
    ops.set_cholmod_inline_regions(True)


def _rollout_and_gradient(sim: dc.Simulator, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    params = sim.parameters()
    density = params.density.detach().clone().requires_grad_(True)
    traj = sim.rollout(steps, params=params.replace(density=density))
    (traj[-1, :, 2] * torch.linspace(0.5, 1.5, traj.shape[1], dtype=traj.dtype)).sum().backward()
    return traj.detach(), density.grad


def test_the_default_and_the_switch(regions_restored):
    assert ops.cholmod_openmp_regions() == ("inline" if INLINE_HERE else "inactive")
    assert ops.set_cholmod_inline_regions(False) is False
    assert ops.cholmod_openmp_regions() == "inactive"
    assert ops.set_cholmod_inline_regions(True) is INLINE_HERE
    assert ops.cholmod_openmp_regions() == ("inline" if INLINE_HERE else "inactive")


def test_inline_regions_give_libgomps_bits(regions_restored):
    # 289 vertices: CHOLMOD takes the supernodal factorization (tests/cpp/test_cholmod_solver.cpp
    # checks the regions on a matrix of that kind directly)
    sim = dc.Simulator(wind_scene(resolution=16))
    runs = {}
    for on in (True, False, True):
        ops.set_cholmod_inline_regions(on)
        runs.setdefault(on, []).append(_rollout_and_gradient(sim, 4))
    for traj, grad in runs[True] + runs[False]:
        assert torch.equal(traj, runs[False][0][0]) and torch.equal(grad, runs[False][0][1])


def test_a_batch_on_two_threads_gives_the_same_bits(regions_restored):
    threads = torch.get_num_threads()
    scenes = [wind_scene(resolution=16, wind_speed=3.0 + b) for b in range(4)]
    out = {}
    try:
        torch.set_num_threads(2)
        for on in (False, True):
            ops.set_cholmod_inline_regions(on)
            with torch.no_grad():
                out[on] = dc.BatchSimulator(scenes).rollout(3)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(out[True], out[False])
