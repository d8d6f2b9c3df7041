"""The best throw's pictures: it is replayed from its recorded corner forces and written as a
filmstrip, two animations and OBJ frames (drawn by :mod:`diffcloth.viz`; matplotlib and
imageio, the ``experiments`` extra)."""

from __future__ import annotations

from pathlib import Path

import torch

from ..mesh_io import save_obj
from ..runinfo import output_dir
from ..viz import save_animation, save_filmstrip, save_side_gif
from .episode import replay_controller, run_episode
from .recorder import LABELS

__all__ = ["landing_frame", "write_best_throw"]

PANEL_TIMES = (0.0, 0.5, 1.0, 2.0)  # s: the filmstrip's panels before the landing's


def landing_frame(task, frames) -> int:
    """The first frame whose centre of mass is inside the basket (under its rim), else the
    frame closest to the goal."""
    com = torch.stack([task.centre_of_mass(x) for x, _ in frames])
    inside = (com[:, :2].abs() < 0.49).all(1) & (com[:, 2] < 0.7)
    if bool(inside.any()):
        return int(inside.nonzero()[0])
    return int((com - task.goal).norm(dim=1).argmin())


def _panels(task, frames) -> list[int]:
    """The filmstrip's frames: the start, the push, and around the landing, and the last."""
    dt_frame = task.scene.frame_time
    last = len(frames) - 1
    land = landing_frame(task, frames)
    return sorted({min(last, int(round(t / dt_frame))) for t in PANEL_TIMES}
                  | {max(0, land - 5), land, min(last, land + 8), last})


def _scene_animation(task, frames, title: str, path: Path, every: int) -> Path:
    """The throw in the 3-D view of :func:`diffcloth.viz.save_animation`: the cloth with the
    table, the wall and the basket, every ``every``-th frame."""
    sel = list(range(0, len(frames), every))
    if sel[-1] != len(frames) - 1:
        sel.append(len(frames) - 1)
    sim = task.sim
    obstacles = sim.obstacle_positions(0.0)
    save_animation(path, [frames[i][0] for i in sel], [sim.model.faces],
                   [i * task.scene.frame_time for i in sel],
                   obstacle_frames=[obstacles] * len(sel), obstacle_faces=sim.obstacle_faces,
                   fps=1.0 / (every * task.scene.frame_time), title=title)
    return path


def write_best_throw(task, method: str, forces: torch.Tensor, out: Path, gif_every: int,
                     log=print) -> dict:
    """Replays the best throw (recorded corner forces) and writes ``best_throw_filmstrip.png``,
    ``best_throw.gif`` (side and 3-D views), ``best_throw_3d.gif`` and
    ``best_throw_frames/frame_*.obj`` into ``out``. The gradient methods' throws are replayed
    with autograd recording, as they were simulated: the collision response rounds
    differently without it (1e-16 m), and the throw is chaotic enough to turn that into
    centimetres."""
    grad = method in ("ours", "ours_fc")
    forces = forces.clone().requires_grad_(grad)
    with torch.set_grad_enabled(grad):
        ep = run_episode(task, replay_controller(forces), record=True)
    frames = ep.frames
    label = LABELS[method]
    ft = task.scene.frame_time
    com = torch.stack([task.centre_of_mass(x) for x, _ in frames])
    strip = save_filmstrip(out / "best_throw_filmstrip.png", task.sim, frames,
                           _panels(task, frames), com, ft,
                           f"best throw: {label}, error {100 * ep.error:.1f}%")
    gif = save_side_gif(out / "best_throw.gif", task.sim, frames, ft, label, gif_every)
    scene_gif = _scene_animation(task, frames, label, out / "best_throw_3d.gif", gif_every)
    obj_dir = output_dir(out / "best_throw_frames")
    mesh = task.scene.cloths[0].rest_mesh()  # material coordinates: each frame can restart
    for i, (x, v) in enumerate(frames):
        save_obj(obj_dir / f"frame_{i:04d}.obj", mesh, x, velocities=v)
    log(f"best throw ({method}) replayed: error {100 * ep.error:.1f}%; wrote {strip.name}, "
        f"{gif.name}, {scene_gif.name}, {len(frames)} OBJ frames")
    return {"method": method, "error": 100 * ep.error, "filmstrip": strip.name,
            "gif": gif.name, "animation_3d": scene_gif.name,
            "obj_frames": f"{obj_dir.name}/frame_*.obj",
            "frames": len(frames), "frame_time": ft, **ep.stats()}
