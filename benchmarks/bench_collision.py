"""Per-QP backward cost of the collision response, QR (SPQR) vs dense KKT, on a cloth dropped
into an upside-down square pyramid with self-collision (the set-up of Table 1 of Liang et al.
2019, one step).

Usage: python benchmarks/bench_collision.py [--grid 16 32] [--drop 0.15] [--seed 0]
                                            [--repeats 5] [--quick]
For each grid and backward route, prints the collision status, the best and median wall time
of the forward (detection, QPs, differentiable rebuild) and of the backward over the repeats,
and the mean (std) of the per-QP system size and wall time (from the repeat with the fastest
backward). ``--quick``: the 16x16 grid, 3 repeats.
"""

import argparse
import statistics
import time

import numpy as np
import torch

import diffcloth as dc
from diffcloth import collision, obstacles


def crumpling_step(grid: int, drop: float, seed: int):
    """Start and end positions, faces and masses of a cloth step into the pyramid."""
    rng = np.random.default_rng(seed)
    cloth = dc.grid(grid, grid, size=1.0, origin=(-0.5, -0.5, 0.0))
    v, faces = cloth.vertices.to(torch.float64), cloth.faces
    xs = v.clone()
    xs[:, 2] = 0.01 + 0.3 * torch.tensor(rng.uniform(0, 1, len(v))) * 0.01
    # a crumpling motion: inward and downward with noise
    xe = xs * torch.tensor([0.7, 0.7, 1.0], dtype=torch.float64)
    xe[:, 2] -= drop
    xe += torch.tensor(rng.normal(0, 0.01, xe.shape))
    mass = torch.full((len(v),), 0.1 / len(v), dtype=torch.float64)
    return xs, xe, faces, mass


def run(grid: int, drop: float, seed: int, repeats: int, backward: str) -> dict:
    ov, of = obstacles.inverted_pyramid(1.0, 0.5, center=(0.0, 0.0, -0.5))
    xs, xe, faces, mass = crumpling_step(grid, drop, seed)
    fwd, bwd, best_stats, status = [], [], None, None
    for _ in range(repeats):
        xe_g = xe.clone().requires_grad_()
        t0 = time.perf_counter()
        z, status = collision.resolve(
            xs, xe_g, faces, mass, (ov, ov, of), thickness=1e-3, backward=backward
        )
        t1 = time.perf_counter()
        collision.reset_collision_stats()
        with collision.recording_stats():
            z.sum().backward()
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        bwd.append(t2 - t1)
        if t2 - t1 <= min(bwd):
            best_stats = collision.collision_stats()
    return {"status": status, "forward": fwd, "backward": bwd, "stats": best_stats}


def report(grid: int, backward: str, r: dict) -> None:
    st = r["stats"]
    st = st[st[:, 1] > 0]
    print(f"{grid}x{grid} {backward}: {r['status']}")
    print(
        f"  forward best {1e3 * min(r['forward']):.2f} ms (median "
        f"{1e3 * statistics.median(r['forward']):.2f}), backward best "
        f"{1e3 * min(r['backward']):.2f} ms (median {1e3 * statistics.median(r['backward']):.2f}),"
        f" {len(st)} zones with an active constraint"
    )
    if len(st):
        print(
            f"  per-QP size {st[:, 1].mean():.1f} ({st[:, 1].std():.1f}), "
            f"max {st[:, 1].max():.0f}; time {1e3 * st[:, 3].mean():.4f} ms "
            f"({1e3 * st[:, 3].std():.4f}), max {1e3 * st[:, 3].max():.3f} ms"
        )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--grid", type=int, nargs="+", default=[16, 32])
    p.add_argument("--drop", type=float, default=0.15)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="16x16, 3 repeats")
    args = p.parse_args(argv)
    if args.quick:
        args.grid, args.repeats = [16], 3
    torch.set_num_threads(1)
    for grid in args.grid:
        for backward in ("qr", "kkt"):
            report(grid, backward, run(grid, args.drop, args.seed, args.repeats, backward))


if __name__ == "__main__":
    main()
