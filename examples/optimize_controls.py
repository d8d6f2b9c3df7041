"""Optimize controls through the simulator: move a cloth's two handles so that its lower
middle vertex ends at a goal point.

A square cloth hangs from its two top corners. The handles' targets move from their rest
positions by two displacement vectors (6 numbers), smoothly over the first half of the rollout;
Adam adjusts them on the squared distance of the cloth's lower middle vertex to the goal at
the last step (0.17 m from where it ends with the handles held still), the gradient flowing
through every implicit step. The displacements are ordinary float32 tensors: the simulator
computes in float64 and returns float32.

    python examples/optimize_controls.py                 # 12x12 cloth, 50 steps, 40 iterations
    python examples/optimize_controls.py --resolution 4 --steps 10 --iterations 5
"""

from __future__ import annotations

import argparse

import torch

import diffcloth as dc
from diffcloth.mesh import grid_corners


def make_scene(resolution: int) -> dc.Scene:
    """A 0.6 m cloth in the xz plane held at its top corners, damped (0.01 s) so that it
    settles; no wind, no collisions."""
    corners = grid_corners(resolution, resolution)
    return dc.Scene(
        cloths=[dc.Cloth(dc.grid(resolution, resolution, size=0.6, plane="xz"),
                         dc.Material.preset("white-swim-solid", damping=0.01))],
        handles=[dc.Handle(nodes=[corners["top_left"], corners["top_right"]])],
        frame_time=0.02, frame_steps=1, disable=["collisions"])


def handle_controls(sim: dc.Simulator, shift: torch.Tensor, steps: int) -> list[dc.Control]:
    """Per step, the handles' targets: rest positions plus ``s(t) * shift`` (``shift``
    ``(K, 3)``, one displacement per handle node), ``s`` rising smoothly from 0 to 1 over
    the first half of the rollout and then held, so the cloth settles by the end."""
    rest = sim.handle_targets(0.0).to(shift.dtype)
    out = []
    for k in range(steps):
        u = min(1.0, 2 * (k + 1) / steps)
        out.append(dc.Control(handle_targets=rest + (3 * u * u - 2 * u ** 3) * shift))
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--resolution", type=int, default=12, help="cells per side")
    p.add_argument("--steps", type=int, default=50, help="time steps of the rollout")
    p.add_argument("--iterations", type=int, default=40, help="Adam iterations")
    p.add_argument("--lr", type=float, default=0.03, help="Adam learning rate (m)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    scene = make_scene(args.resolution)
    sim = dc.Simulator(scene)
    marker = args.resolution // 2  # the lower middle vertex (i = nx/2, j = 0)
    with torch.no_grad():  # where it ends with the handles held still
        start = sim.rollout(args.steps)[-1, marker]
    goal = (start + torch.tensor([0.1, 0.1, 0.1], dtype=torch.float64)).float()

    shift = torch.zeros(sim.num_handle_nodes, 3, requires_grad=True)  # float32
    opt = torch.optim.Adam([shift], lr=args.lr)
    losses = []
    for it in range(args.iterations):
        opt.zero_grad()
        X = sim.rollout(args.steps, controls=handle_controls(sim, shift, args.steps))
        loss = ((X[-1, marker] - goal) ** 2).sum() + 1e-3 * (shift ** 2).sum()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        print(f"iteration {it:3d}  loss {losses[-1]:.3e}  distance "
              f"{float((X[-1, marker] - goal).detach().norm()):.4f} m")
    with torch.no_grad():
        X = sim.rollout(args.steps, controls=handle_controls(sim, shift, args.steps))
    distance = float((X[-1, marker] - goal).norm())
    print(f"final distance to the goal {distance:.4f} m (handles held still: "
          f"{float((start.float() - goal).norm()):.4f} m); handle shifts (m): "
          f"{[[round(c, 3) for c in row] for row in shift.detach().tolist()]}")
    return {"losses": losses, "distance": distance, "start_distance":
            float((start.float() - goal).norm()), "shift": shift.detach(), "dtype": X.dtype}


if __name__ == "__main__":
    main()
