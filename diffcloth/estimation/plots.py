"""Figures of the material-estimation runs (matplotlib, the ``experiments`` extra): the loss
against iteration with the curriculum's frame count, each error against wall time, and the
observed against the fitted cloth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

__all__ = ["plot_cloth", "plot_histories"]

COLORS = {"sgd": "C0", "lbfgs_fd": "C1", "physical": "C2"}
ERROR_PANELS = {"density_err": "density", "nonlinear_stretch_err": "non-linear stretching",
                "linear_stretch_err": "linear stretching", "bending_err": "bending",
                "trajectory_err": "trajectory E(X)"}
LOSS_CAPTION = ("The loss is taken over the frames fitted so far (dashed, right axis). The "
                "curriculum adds a frame whenever the loss falls below its threshold (and at "
                "the latest after a few iterations), and each added frame, later in the "
                "motion and harder to fit, raises the loss: it climbs while frames are added "
                "and falls once their number stays fixed.")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _which(results: dict) -> str:
    """``"gray-interlock"`` for one run, ``"10 fabrics"`` for several."""
    names = [p["fabric"] for p in results["fabrics"]]
    if len(names) == 1:
        return names[0]
    return f"{len(names)} fabrics" if not results["settings"].get("reference") else \
        f"{len(names)} sequences"


def _plot_loss(results: dict, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.8))
    frames_ax = None
    fabrics = results["fabrics"]
    for p in fabrics:
        for m, row in p["methods"].items():
            h = row["history"]
            if not h:
                continue
            it = [r["iteration"] for r in h]
            ax.semilogy(it, [r["loss"] for r in h], color=COLORS[m], alpha=0.7, lw=1,
                        label=row["label"] if p is fabrics[0] else None)
            frames = [r["frames"] for r in h]
            if m == "sgd" and len(set(frames)) > 1:
                if frames_ax is None:
                    frames_ax = ax.twinx()
                    frames_ax.set_ylabel("frames in the loss (curriculum)")
                    frames_ax.yaxis.get_major_locator().set_params(integer=True)
                frames_ax.step(it, frames, where="post", color="0.4", ls="--", lw=0.9,
                               alpha=0.8, label="SGD: frames in the loss"
                               if p is fabrics[0] else None)
    ax.set_xlabel("iteration (L-BFGS: function evaluation)")
    ax.set_ylabel("loss (mean sq. error / L^2 x 1e4)")
    ax.set_title(f"fitting loss, {_which(results)}")
    handles, labels = ax.get_legend_handles_labels()
    if frames_ax is not None:
        h2, l2 = frames_ax.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    if handles:  # below the axes, clear of the curves
        ax.legend(handles, labels, fontsize=8, loc="upper center", ncol=3,
                  bbox_to_anchor=(0.5, -0.14), frameon=False)
    if frames_ax is not None:
        fig.text(0.01, 0.01, LOSS_CAPTION, fontsize=7, wrap=True, va="bottom", ha="left")
    fig.tight_layout(rect=(0, 0.12 if frames_ax is not None else 0, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _has_data(results: dict, key: str) -> bool:
    return any(any(key in r for r in row["history"]) or row.get(key) is not None
               for p in results["fabrics"] for row in p["methods"].values())


def _plot_errors(results: dict, path: Path) -> None:
    plt = _pyplot()
    keys = [k for k in ERROR_PANELS if _has_data(results, k)] or ["trajectory_err"]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys) + 0.4, 3.9), squeeze=False)
    fabrics = results["fabrics"]
    for ax, key in zip(axes[0], keys, strict=True):
        for p in fabrics:
            for m, row in p["methods"].items():
                h = [r for r in row["history"] if key in r]
                label = row["label"] if p is fabrics[0] else None
                if h:
                    ax.semilogy([r["wall"] for r in h], [100 * r[key] for r in h],
                                color=COLORS[m], alpha=0.7, lw=1,
                                marker="." if key == "trajectory_err" else None, label=label)
                elif row.get(key) is not None:
                    ax.semilogy([row["wall_time"]], [100 * row[key]], "o", color=COLORS[m],
                                label=label)
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlabel("wall time (s)")
        ax.set_ylabel(f"{ERROR_PANELS[key]} error (%)")
        ax.set_title(ERROR_PANELS[key])
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle(f"errors against wall time, {_which(results)}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_histories(results: dict, out: Path, prefix: str = "") -> dict:
    """``<prefix>loss.png``: the loss against iteration for every method, with the frames of
    the SGD curriculum on a second axis and a caption on why the loss climbs; and
    ``<prefix>errors_vs_time.png``: each error that the run measured against wall time, one
    panel each, with a legend in every panel. Titles name the fabric (or the number of
    fabrics). Returns the paths."""
    out = Path(out)
    paths = {"loss_plot": out / f"{prefix}loss.png",
             "errors_plot": out / f"{prefix}errors_vs_time.png"}
    _plot_loss(results, paths["loss_plot"])
    _plot_errors(results, paths["errors_plot"])
    return paths


def plot_cloth(observed: torch.Tensor, fitted: torch.Tensor, faces: torch.Tensor, path,
               frames=(0, 10, 25, 50), frame_time: float = 0.04, title: str = "") -> Path:
    """Observed (gray surface) against fitted (blue wireframe) cloth at a few ``frames``
    (those the trajectories have), 3-D, the same labelled axes (m) in every panel, times from
    ``frame_time`` (s)."""
    plt = _pyplot()
    frames = [f for f in frames if f < min(observed.shape[0], fitted.shape[0])]
    y_all = observed[: max(frames) + 1].detach().numpy()
    x_all = fitted[: max(frames) + 1].detach().numpy()
    pts = np.concatenate([y_all.reshape(-1, 3), x_all.reshape(-1, 3)])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    center, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3) * 1.05
    fig = plt.figure(figsize=(4 * len(frames), 4.2))
    tri = faces.numpy()
    for k, f in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), k + 1, projection="3d")
        y, x = y_all[f], x_all[f]
        ax.plot_trisurf(y[:, 0], y[:, 1], y[:, 2], triangles=tri, color="0.7", alpha=0.5,
                        edgecolor="0.5", linewidth=0.2)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            seg = np.stack([x[tri[:, a]], x[tri[:, b]]], axis=1)
            for s in seg[:: 2]:
                ax.plot(s[:, 0], s[:, 1], s[:, 2], color="C0", lw=0.3)
        ax.set_title(f"frame {f} (t = {frame_time * f:.2f} s)")
        for axis, c, h in zip("xyz", center, (half, half, half), strict=True):
            getattr(ax, f"set_{axis}lim")(c - h, c + h)
            getattr(ax, f"set_{axis}label")(f"{axis} (m)")
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=20, azim=-60)
    fig.suptitle(title or "observed (gray surface) vs fitted (blue wireframe)")
    fig.tight_layout(rect=(0, 0, 1, 0.92))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
