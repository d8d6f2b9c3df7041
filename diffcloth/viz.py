"""Pictures of a simulation: an animation of the cloths and obstacles (matplotlib), as an
animated GIF or an MP4 video; a filmstrip of a cloth's flight through a scene (a side view of
the whole flight and 3-D panels) and its animation (:func:`save_filmstrip`,
:func:`save_side_gif`).

matplotlib, imageio and its ffmpeg plugin (imageio-ffmpeg, which carries an ffmpeg binary) are
optional dependencies (``pip install "diffcloth[experiments]"``); they are imported when a
function here is called, not with the package. GIFs need matplotlib only.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["FORMATS", "plot_progress", "require_ffmpeg", "require_matplotlib",
           "save_animation", "save_filmstrip", "save_side_gif", "scene_bounds"]

INSTALL_HINT = 'pip install "diffcloth[experiments]"'
FORMATS = (".gif", ".mp4")


def require_matplotlib(what: str = "the animation"):
    """Import and return matplotlib; raise ``ImportError`` naming ``what`` needs it and the
    install command when it is missing."""
    try:
        import matplotlib
    except ImportError as e:
        raise ImportError(f"{what} needs matplotlib: {INSTALL_HINT}") from e
    return matplotlib


def require_ffmpeg():
    """Import and return ``imageio.v2`` with its ffmpeg plugin (for MP4 videos); raise
    ``ImportError`` naming the missing package and the install command otherwise."""
    try:
        import imageio.v2 as imageio
    except ImportError as e:
        raise ImportError(f"an MP4 video needs imageio: {INSTALL_HINT}") from e
    try:
        import imageio_ffmpeg
    except ImportError as e:
        raise ImportError("an MP4 video needs imageio's ffmpeg plugin (the imageio-ffmpeg "
                          f"package): {INSTALL_HINT}") from e
    imageio_ffmpeg.get_ffmpeg_exe()  # raises when its ffmpeg binary is missing
    return imageio


def _as_array(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=float)


def _edges(faces: np.ndarray) -> np.ndarray:
    """The distinct edges ``(E, 2)`` of triangles ``faces``."""
    if faces.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _bounds(frames: Sequence[np.ndarray]) -> tuple[np.ndarray, float]:
    """Center and half-width of the cube holding every point of every frame."""
    pts = np.concatenate([f.reshape(-1, 3) for f in frames if f.size])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    half = max(float((hi - lo).max()) / 2, 1e-3) * 1.05
    return (lo + hi) / 2, half


def save_animation(path, cloth_frames, cloth_faces, times, obstacle_frames=None,
                   obstacle_faces=None, fps: float = 25.0, dpi: int = 80,
                   title: str = "") -> None:
    """Write an animation of a trajectory to ``path``: an animated GIF for a ``.gif`` path
    (matplotlib's Pillow writer), an H.264 MP4 video for ``.mp4`` (imageio with
    imageio-ffmpeg, see :func:`require_ffmpeg`).

    Args:
        cloth_frames: per frame, the ``(n, 3)`` positions of all cloth vertices (tensors or
            arrays).
        cloth_faces: one ``(F_i, 3)`` triangle array per cloth, indexing the frame's vertices;
            each cloth is drawn as a shaded surface in its own colour.
        times: the time (s) of each frame, shown in the title.
        obstacle_frames: per frame, the ``(m, 3)`` obstacle vertex positions (or ``None``).
        obstacle_faces: ``(G, 3)`` obstacle triangles, drawn as a wireframe.
        fps: frames per second.
        dpi: resolution of the frames (the figure is 6 x 5 inches: 480 x 400 pixels at the
            default 80).
        title: text before the time in the title.

    The axes are the same in every frame: a cube around the whole trajectory's cloths and
    obstacles, so distances keep their proportions.

    Raises:
        ValueError: a path of another format, no frames, or frame and time counts that differ.
        ImportError: matplotlib (or for MP4 imageio or imageio-ffmpeg) is missing.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"an animation is a {' or '.join(FORMATS)} file, got '{path}'")
    require_matplotlib()
    imageio = require_ffmpeg() if suffix == ".mp4" else None
    from matplotlib.animation import PillowWriter
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    xs = [_as_array(x) for x in cloth_frames]
    if not xs:
        raise ValueError("save_animation needs at least one frame")
    if len(times) != len(xs):
        raise ValueError(f"got {len(xs)} frames and {len(times)} times")
    faces = [np.asarray(_as_array(f), dtype=np.int64).reshape(-1, 3) for f in cloth_faces]
    obs = None
    obs_edges = None
    if obstacle_frames is not None and obstacle_faces is not None:
        obs = [_as_array(o) for o in obstacle_frames]
        if len(obs) != len(xs):
            raise ValueError(f"got {len(xs)} cloth frames and {len(obs)} obstacle frames")
        obs_edges = _edges(np.asarray(_as_array(obstacle_faces), dtype=np.int64).reshape(-1, 3))
    center, half = _bounds(xs + (obs or []))
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]

    fig = Figure(figsize=(6, 5), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")

    def draw(k: int) -> None:
        x = xs[k]
        ax.cla()
        if obs is not None and obs_edges.shape[0]:
            ax.add_collection3d(Line3DCollection(obs[k][obs_edges], colors="0.45",
                                                 linewidths=0.5))
        for i, f in enumerate(faces):
            if f.shape[0]:
                ax.plot_trisurf(x[:, 0], x[:, 1], x[:, 2], triangles=f,
                                color=colours[i % len(colours)], shade=True,
                                linewidth=0.2, edgecolor=(0, 0, 0, 0.25))
        ax.set_xlim(center[0] - half, center[0] + half)
        ax.set_ylim(center[1] - half, center[1] + half)
        ax.set_zlim(center[2] - half, center[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_title(f"{title}  t = {float(times[k]):.3f} s".strip())

    if imageio is None:
        writer = PillowWriter(fps=fps)
        with writer.saving(fig, str(path), dpi):
            for k in range(len(xs)):
                draw(k)
                writer.grab_frame()
        return
    # H.264 in yuv420p wants even frame sizes; the writer pads to multiples of 2
    with imageio.get_writer(str(path), format="FFMPEG", fps=fps, codec="libx264",
                            macro_block_size=2, ffmpeg_log_level="error") as video:
        for k in range(len(xs)):
            draw(k)
            canvas.draw()
            video.append_data(np.asarray(canvas.buffer_rgba())[..., :3])


# --- a cloth's flight through a scene: side view and 3-D panels ------------------------------
def _pyplot():
    require_matplotlib("the filmstrip")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _obstacle_edges(sim) -> np.ndarray:
    """The obstacles' edges ``(E, 2, 3)`` along one axis (a box's quad diagonals left out)."""
    x = sim.obstacle_positions(0.0).numpy()
    e = _edges(sim.obstacle_faces.numpy())
    d = np.abs(x[e[:, 0]] - x[e[:, 1]])
    e = e[(d > 1e-9).sum(axis=1) == 1]
    return x[e]


def scene_bounds(sim, headroom: float = 1.0):
    """Obstacle edges ``(E, 2, 3)`` of simulator ``sim`` and the bounds ``lo, hi`` of its
    obstacles and its cloths' initial positions, 5 cm out, ``headroom`` (m) more above."""
    segs = _obstacle_edges(sim)
    pts = np.concatenate([segs.reshape(-1, 3), sim.model.x0.numpy()])
    lo, hi = pts.min(0) - 0.05, pts.max(0) + 0.05
    hi[2] += headroom  # room above the start, for a throw's beginning
    return segs, lo, hi


def _draw_3d(ax, segs, faces, x, lo, hi, title):
    """The scene in 3D within its bounds; a cloth outside them is not drawn (mplot3d does
    not clip) and the title says where it is."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    ax.add_collection3d(Line3DCollection(segs, colors="0.4", linewidths=0.6))
    inside = bool(((x >= lo) & (x <= hi)).all())
    if inside:
        ax.plot_trisurf(x[:, 0], x[:, 1], x[:, 2], triangles=faces, color="tab:blue",
                        linewidth=0.2, edgecolor=(0, 0, 0, 0.3))
    else:
        c = x.mean(0)
        title += f" (cloth out of view, at x {c[0]:.1f}, z {c[2]:.1f} m)"
    for a, l, h in zip("xyz", lo, hi):
        getattr(ax, f"set_{a}lim")(l, h)
    ax.set_box_aspect(tuple(hi - lo), zoom=1.3)
    ax.view_init(elev=14, azim=-70)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


SIDE_AXES = {"x": 0, "y": 1}


def _side_axis(side: str) -> int:
    if side not in SIDE_AXES:
        raise ValueError(f"side must be one of {sorted(SIDE_AXES)}, got {side!r}")
    return SIDE_AXES[side]


def _draw_side(ax, segs, faces, xs, labels, path_xz=None, limits=None, side: str = "x"):
    """Side view (``side``, z) of the obstacles and of the cloth at each of ``xs``, labelled;
    ``limits`` ``((h0, h1), (z0, z1))`` fixes the view (else it holds everything). The axes
    are not to the same scale: a lob is much higher than the scene is long."""
    from matplotlib.collections import LineCollection, PolyCollection

    h = _side_axis(side)
    ax.add_collection(LineCollection(segs[:, :, [h, 2]], colors="0.4", linewidths=0.8))
    if path_xz is not None:
        ax.plot(path_xz[:, 0], path_xz[:, 1], "-", color="tab:orange", lw=0.8,
                label="centre of mass")
    for x, label in zip(xs, labels):
        ax.add_collection(PolyCollection(x[faces][:, :, [h, 2]], facecolors="tab:blue",
                                         edgecolors=(0, 0, 0, 0.3), linewidths=0.2))
        if label:
            c = x.mean(0)
            ax.annotate(label, (c[h], c[2]), xytext=(4, 4), textcoords="offset points",
                        fontsize=7)
    if limits is None:
        ax.autoscale_view()
    else:
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
    ax.set_xlabel(f"{side} (m)")
    ax.set_ylabel("z (m)")
    ax.grid(True, alpha=0.3)


def save_filmstrip(path, sim, frames, panels: Sequence[int], centres, frame_time: float,
                   title: str = "", side: str = "x", headroom: float = 1.0) -> Path:
    """A filmstrip of one cloth's flight through ``sim``'s scene: a side view (x or y, z) of the
    obstacles, the cloth at each frame of ``panels`` and the path of ``centres`` (``(F, 3)``,
    e.g. its centre of mass in every frame), above 3-D panels of the scene at those frames.

    Args:
        frames: per frame, the cloth's positions ``(n, 3)`` (or ``(x, v)`` pairs).
        panels: the indices of the frames drawn.
        frame_time: seconds between frames (the panels' times).
        side: ``"x"`` or ``"y"``, the horizontal axis of the side view.
        headroom: metres of view above the start in the 3-D panels (:func:`scene_bounds`).
    """
    h = _side_axis(side)
    plt = _pyplot()
    xs_all = [_as_array(f[0] if isinstance(f, tuple) else f) for f in frames]
    faces = sim.model.faces.numpy()
    xs = [xs_all[i] for i in panels]
    segs, lo, hi = scene_bounds(sim, headroom)
    com = _as_array(centres)
    cols = 4
    rows = 1 + -(-len(panels) // cols)
    fig = plt.figure(figsize=(4.4 * cols, 3.4 * rows))
    view = fig.add_subplot(rows, 1, 1)
    _draw_side(view, segs, faces, xs, [f"{i * frame_time:.1f} s" for i in panels],
               com[:, [h, 2]], side=side)
    view.set_title("side view")
    view.legend(fontsize=7, loc="upper right")
    for j, (i, x) in enumerate(zip(panels, xs)):
        ax = fig.add_subplot(rows, cols, cols + j + 1, projection="3d")
        _draw_3d(ax, segs, faces, x, lo, hi, f"t = {i * frame_time:.2f} s")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def save_side_gif(path, sim, frames, frame_time: float, title: str = "",
                  every: int = 1, side: str = "x", headroom: float = 1.0) -> Path:
    """An animated GIF (imageio) of every ``every``-th frame (and the last) of one cloth's
    flight through ``sim``'s scene: the side view of the whole flight beside the 3-D view of
    the scene. ``frames``, ``side`` and ``headroom`` as in :func:`save_filmstrip`."""
    h = _side_axis(side)
    import imageio.v3 as iio

    plt = _pyplot()
    xs_all = [_as_array(f[0] if isinstance(f, tuple) else f) for f in frames]
    sel = list(range(0, len(xs_all), every))
    if sel[-1] != len(xs_all) - 1:
        sel.append(len(xs_all) - 1)
    faces = sim.model.faces.numpy()
    segs, lo, hi = scene_bounds(sim, headroom)
    allx = np.concatenate([xs_all[i] for i in sel])
    slo = np.minimum(allx.min(0), lo) - 0.1
    shi = np.maximum(allx.max(0), hi) + 0.1
    fig = plt.figure(figsize=(9, 4.2))
    images = []
    for i in sel:
        x = xs_all[i]
        fig.clf()
        _draw_side(fig.add_subplot(1, 2, 1), segs, faces, [x], [""],
                   limits=((slo[h], shi[h]), (slo[2], shi[2])), side=side)
        ax = fig.add_subplot(1, 2, 2, projection="3d")
        _draw_3d(ax, segs, faces, x, lo, hi, "")
        fig.suptitle(f"{title}  t = {i * frame_time:.2f} s")
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    iio.imwrite(path, np.stack(images), duration=1000 * every * frame_time, loop=0)
    return Path(path)


def plot_progress(results: dict, path, *, colours: dict, goal: float, ylabel: str,
                  title: str, decimals: int = 1, mark=None) -> Path:
    """The progress of optimizers in two log-log panels, against samples and against wall
    time: each sample's error (dots) and the best so far (a line) per method, the goal as a
    dashed line; saved to ``path`` (PNG).

    ``results``: ``{method: {"label", "best_error", "curve"}}``, ``curve`` a list of
    ``{"sample", "wall", "error", "best"}`` (errors in %). ``colours``: ``{method: colour}``.
    ``mark(axes, method, colour)``, if given, adds to the panels per method (a published
    figure, say)."""
    matplotlib = require_matplotlib("the plot")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, res in results.items():
        curve, c = res["curve"], colours.get(name)
        for ax, key in ((axes[0], "sample"), (axes[1], "wall")):
            xs = [max(r[key], 1e-3) for r in curve]
            ax.plot(xs, [r["error"] for r in curve], ".", color=c, alpha=0.3, ms=3)
            ax.plot(xs, [r["best"] for r in curve], "-", color=c,
                    marker="o" if len(xs) == 1 else None,
                    label=f"{res['label']} ({res['best_error']:.{decimals}f}%)")
        if mark is not None:
            mark(axes, name, c)
    for ax, label in ((axes[0], "samples (full simulations)"), (axes[1], "wall time (s)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())  # log axes: the decades only
        ax.axhline(goal, color="k", lw=0.6, ls="--")
        ax.set_xlabel(label)
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title(title)
    axes[1].set_title("against wall time")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
