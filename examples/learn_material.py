"""Learn to predict a material from an observed trajectory, training through the simulator.

A small MLP reads a few frames of an observed trajectory (the cloth hanging in wind) and
predicts log-multipliers of the density and of the stretching and bending tables relative to
the mean fabric. The predicted material is simulated with :class:`diffcloth.nn.ClothRollout`
and the network is trained on the position error, the gradient flowing through the simulator.

The network is an ordinary float32 model: the layer takes its float32 outputs, simulates in
float64 and returns a float32 trajectory, so nothing needs ``.double()``. ``--compile`` runs
the model under ``torch.compile`` (the layer itself runs eagerly inside it).

    python examples/learn_material.py --iterations 10
    python examples/learn_material.py --iterations 2 --frames 3 --resolution 4 --compile
"""

from __future__ import annotations

import argparse

import torch

from diffcloth import Material, list_presets
from diffcloth.builtin_scenes import wind_scene
from diffcloth.estimation import mean_material, trajectory_loss
from diffcloth.nn import ClothRollout


class MaterialNet(torch.nn.Module):
    """Trajectory features -> (log density multiplier, 6x4 and 3x5 log multipliers)."""

    def __init__(self, num_inputs: int, hidden: int = 32):
        super().__init__()
        self.net = torch.nn.Sequential(
            torch.nn.Linear(num_inputs, hidden), torch.nn.Tanh(),
            torch.nn.Linear(hidden, 1 + 24 + 15))
        torch.nn.init.zeros_(self.net[-1].weight)  # start at the mean material
        torch.nn.init.zeros_(self.net[-1].bias)

    def forward(self, features):
        out = 0.5 * self.net(features)
        return out[0], out[1:25].reshape(6, 4), out[25:].reshape(3, 5)


def features(traj: torch.Tensor) -> torch.Tensor:
    """Mean displacement of the cloth at a few frames (a small, fixed-size summary), float32."""
    return ((traj[1:] - traj[:1]).mean(dim=1).reshape(-1) * 10).float()


class Predictor(torch.nn.Module):
    """Observed trajectory -> predicted material -> simulated trajectory (float32)."""

    def __init__(self, net: MaterialNet, layer: ClothRollout, mean: Material, steps: int):
        super().__init__()
        self.net, self.layer, self.steps = net, layer, steps
        self.mean = [t.float() for t in (mean.density, mean.stretching, mean.bending)]

    def forward(self, observed):
        a, s, b = self.net(features(observed))
        d0, s0, b0 = self.mean
        return self.layer(density=d0 * a.exp(), stretching=s0 * s.exp(), bending=b0 * b.exp(),
                          num_steps=self.steps)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--frames", type=int, default=8, help="frames simulated per sample")
    p.add_argument("--resolution", type=int, default=8)
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--compile", action="store_true", help="run the model under torch.compile")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    torch.set_num_threads(1)
    fabrics = list_presets()[:4]
    mean = mean_material()
    scene = wind_scene(mean.clone(), resolution=args.resolution)
    layer = ClothRollout(scene)
    steps = args.frames * scene.frame_steps
    # observed trajectories of a few fabrics (no gradient needed)
    observed = {}
    with torch.no_grad():
        for f in fabrics:
            m = Material.preset(f)
            observed[f] = layer(density=m.density, stretching=m.stretching,
                                bending=m.bending, num_steps=steps)[:: scene.frame_steps]
    net = MaterialNet(features(observed[fabrics[0]]).numel())
    model = Predictor(net, layer, mean, steps)
    if args.compile:
        model = torch.compile(model, backend="aot_eager")
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    losses = []
    for it in range(args.iterations):
        opt.zero_grad()
        total = 0.0
        for f in fabrics:
            X = model(observed[f])[:: scene.frame_steps]
            loss = trajectory_loss(X, observed[f].float(), 1.0) / len(fabrics)
            loss.backward()
            total += float(loss.detach())
        opt.step()
        losses.append(total)
        print(f"iteration {it:3d}  loss {total:.4f}  ({X.dtype})")
    return {"losses": losses, "dtype": X.dtype,
            "grad_dtype": net.net[0].weight.grad.dtype}


if __name__ == "__main__":
    main()
