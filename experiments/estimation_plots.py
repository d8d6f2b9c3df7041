"""Figures of the material-estimation experiment: loss and errors against time, and the
observed against the fitted cloth (matplotlib, the ``experiments`` extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


def plot_histories(results: dict, out: Path, prefix: str = "") -> dict:
    """Loss against iteration, and each error against wall time, for every method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"sgd": "C0", "lbfgs_fd": "C1", "physical": "C2"}
    fig, ax = plt.subplots(figsize=(6, 4))
    for p in results["fabrics"]:
        for m, row in p["methods"].items():
            h = row["history"]
            if h:
                ax.semilogy([r["iteration"] for r in h], [r["loss"] for r in h],
                            color=colors[m], alpha=0.6, lw=1,
                            label=row["label"] if p is results["fabrics"][0] else None)
    ax.set_xlabel("iteration (L-BFGS: function evaluation)")
    ax.set_ylabel("loss (mean sq. error / L^2 x 1e4)")
    ax.set_title("fitting loss, every fabric")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / f"{prefix}loss.png", dpi=120)
    plt.close(fig)

    keys = ["density_err", "nonlinear_stretch_err", "linear_stretch_err", "bending_err",
            "trajectory_err"]
    fig, axes = plt.subplots(1, 5, figsize=(18, 3.6))
    for ax, key in zip(axes, keys, strict=True):
        for p in results["fabrics"]:
            for m, row in p["methods"].items():
                h = [r for r in row["history"] if key in r]
                label = row["label"] if p is results["fabrics"][0] else None
                if h:
                    ax.semilogy([r["wall"] for r in h], [100 * r[key] for r in h],
                                color=colors[m], alpha=0.6, lw=1,
                                marker="." if key == "trajectory_err" else None, label=label)
                elif row.get(key) is not None:
                    ax.semilogy([row["wall_time"]], [100 * row[key]], "o", color=colors[m],
                                label=label)
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlabel("wall time (s)")
        ax.set_ylabel(key.replace("_err", "") + " error %")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f"{prefix}errors_vs_time.png", dpi=120)
    plt.close(fig)
    return {"loss_plot": out / f"{prefix}loss.png",
            "errors_plot": out / f"{prefix}errors_vs_time.png"}


def plot_cloth(observed: torch.Tensor, fitted: torch.Tensor, faces: torch.Tensor, path,
               frames=(0, 10, 25, 50), title: str = "") -> Path:
    """Observed (gray) against fitted (blue wireframe) cloth at a few frames, 3-D."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = [f for f in frames if f < observed.shape[0]]
    fig = plt.figure(figsize=(4 * len(frames), 4))
    tri = faces.numpy()
    for k, f in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), k + 1, projection="3d")
        y, x = observed[f].numpy(), fitted[f].detach().numpy()
        ax.plot_trisurf(y[:, 0], y[:, 1], y[:, 2], triangles=tri, color="0.7", alpha=0.5,
                        edgecolor="0.5", linewidth=0.2)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            seg = np.stack([x[tri[:, a]], x[tri[:, b]]], axis=1)
            for s in seg[:: 2]:
                ax.plot(s[:, 0], s[:, 1], s[:, 2], color="C0", lw=0.3)
        ax.set_title(f"frame {f} (t = {0.04 * f:.2f} s)")
        ax.set_xlim(-0.1, 1.1)
        ax.set_ylim(-0.1, 1.1)
        ax.set_zlim(0, 1.2)
        ax.view_init(elev=20, azim=-60)
    fig.suptitle(title or "observed (gray surface) vs fitted (blue wireframe)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
