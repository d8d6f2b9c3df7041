"""Per-QP backward cost of the collision response, QR (SPQR) vs dense KKT, on a cloth dropped
into an upside-down square pyramid with self-collision (the set-up of Table 1 of Liang et al.
2019, one step).

Usage: python benchmarks/bench_collision.py [--grid 16] [--drop 0.15] [--seed 0]
Prints mean (std) of the per-QP system size and wall time for both backward routes.
"""

import argparse
import time

import numpy as np
import torch

import diffcloth as dc
from diffcloth import collision, obstacles


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--grid", type=int, default=16)
    p.add_argument("--drop", type=float, default=0.15)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rng = np.random.default_rng(args.seed)
    ov, of = obstacles.inverted_pyramid(1.0, 0.5, center=(0.0, 0.0, -0.5))
    cloth = dc.grid(args.grid, args.grid, size=1.0, origin=(-0.5, -0.5, 0.0))
    v, faces = cloth.vertices.to(torch.float64), cloth.faces
    xs = v.clone()
    xs[:, 2] = 0.01 + 0.3 * torch.tensor(rng.uniform(0, 1, len(v))) * 0.01
    # a crumpling motion: inward and downward with noise
    xe = xs * torch.tensor([0.7, 0.7, 1.0], dtype=torch.float64)
    xe[:, 2] -= args.drop
    xe += torch.tensor(rng.normal(0, 0.01, xe.shape))
    mass = torch.full((len(v),), 0.1 / len(v), dtype=torch.float64)
    for backward in ("qr", "kkt"):
        xe_g = xe.clone().requires_grad_()
        t0 = time.perf_counter()
        z, status = collision.resolve(
            xs, xe_g, faces, mass, (ov, ov, of), thickness=1e-3, backward=backward
        )
        t1 = time.perf_counter()
        collision.reset_collision_stats()
        z.sum().backward()
        t2 = time.perf_counter()
        st = collision.collision_stats()
        st = st[st[:, 1] > 0]
        print(f"{backward}: {status}")
        print(
            f"  forward (detect + QPs + differentiable rebuild) {t1 - t0:.4f} s, "
            f"backward {t2 - t1:.4f} s, {len(st)} zones"
        )
        if len(st):
            print(
                f"  per-QP size {st[:, 1].mean():.1f} ({st[:, 1].std():.1f}), "
                f"max {st[:, 1].max():.0f}; time {1e3 * st[:, 3].mean():.4f} ms "
                f"({1e3 * st[:, 3].std():.4f}), max {1e3 * st[:, 3].max():.3f} ms"
            )


if __name__ == "__main__":
    main()
