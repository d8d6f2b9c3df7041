"""Pictures of a simulation: an animation of the cloths and obstacles (matplotlib), as an
animated GIF or an MP4 video.

matplotlib, imageio and its ffmpeg plugin (imageio-ffmpeg, which carries an ffmpeg binary) are
optional dependencies (``pip install "diffcloth[experiments]"``); they are imported when a
function here is called, not with the package. GIFs need matplotlib only.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["FORMATS", "require_ffmpeg", "require_matplotlib", "save_animation"]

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
