"""Command line: ``diffcloth --version``, ``diffcloth info`` (version, build, machine, presets)
and ``diffcloth simulate`` (a scene file to OBJ frames, a status file and an animation).

The experiments (``make demo`` among them) are scripts in the repository's ``experiments/``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

SIMULATE_EPILOG = """\
example:
  diffcloth simulate configs/cloth_on_box.json --out out/box --frames 50 --gif

writes out/box/frame_0000.obj ... frame_0050.obj (positions and velocities, the first the
initial state; frame_0000_00.obj, frame_0000_01.obj ... when the scene has several cloths),
out/box/status.json (what each step did, wall times) and out/box/animation.gif (--gif).
"""


class UserError(Exception):
    """A mistake of the command's user: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """Argument errors in one line, ``diffcloth: error: ...``, exit status 2."""

    def error(self, message):
        _report(message)
        sys.exit(2)


def _report(message) -> None:
    text = " ".join(str(message).splitlines())
    print(f"diffcloth: error: {text}", file=sys.stderr)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def build_info() -> dict:
    """How the installed extension was compiled: ``native`` (built with -march=native) and
    its extra compiler flags, from the record the build leaves beside it; ``native`` is
    ``None`` when there is no record (an extension built without one)."""
    path = Path(__file__).with_name("_build_info.json")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {"native": None, "extra_compile_args": None}
    return {"native": info.get("native"), "extra_compile_args": info.get("extra_compile_args")}


def _info() -> int:
    import torch

    from . import __version__
    from .material import list_presets
    from .runinfo import machine_info

    info = {"diffcloth": __version__, "build": build_info(),
            "torch_threads": torch.get_num_threads(), "machine": machine_info(),
            "presets": list_presets()}
    print(json.dumps(info, indent=2))
    return 0


def _check_writable(out: Path) -> None:
    """Raise :class:`UserError` unless folder ``out`` exists and is writable or can be made:
    checked before any work, without creating anything."""
    if out.exists():
        if not out.is_dir():
            raise UserError(f"output path '{out}' exists and is not a folder")
        if not os.access(out, os.W_OK | os.X_OK):
            raise UserError(f"cannot write to output folder '{out}'")
        return
    parent = out.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"cannot create output folder '{out}': '{parent}' is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"cannot create output folder '{out}': '{parent}' is not writable")


def _frame_paths(out: Path, frame: int, num_cloths: int) -> list[Path]:
    if num_cloths == 1:
        return [out / f"frame_{frame:04d}.obj"]
    return [out / f"frame_{frame:04d}_{i:02d}.obj" for i in range(num_cloths)]


def _save_frame(out: Path, frame: int, scene, offsets, state) -> None:
    from .mesh_io import save_obj

    paths = _frame_paths(out, frame, len(scene.cloths))
    for i, (cloth, path) in enumerate(zip(scene.cloths, paths, strict=True)):
        a, b = offsets[i], offsets[i + 1]
        save_obj(path, cloth.mesh, state.x[a:b], velocities=state.v[a:b])


def _simulate(args) -> int:
    import dataclasses

    import torch

    from . import __version__
    from .mesh_checks import MeshError
    from .scene_config import load_scene
    from .simulator import Simulator

    if args.gif:
        from .viz import require_matplotlib

        try:
            require_matplotlib()
        except ImportError as e:
            raise UserError(str(e)) from None
    _check_writable(args.out)
    try:
        scene = load_scene(args.scene, convention=args.convention)
        sim = Simulator(scene)
    except (OSError, ValueError, MeshError) as e:
        raise UserError(str(e)) from None
    frames = args.frames
    if frames is None:
        if scene.end_time is None:
            raise UserError(f"the scene '{args.scene}' has no end_time: give the number of "
                            "frames with --frames N")
        frames = int(round(scene.end_time / scene.frame_time))
        if frames <= 0:
            raise UserError(f"the scene's end_time {scene.end_time} s is less than one frame "
                            f"({scene.frame_time} s): give the number of frames with --frames N")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create output folder '{args.out}': {e.strerror or e}") from None

    offsets = sim.model.vertex_offsets
    cloth_faces = [sim.model.faces[sim.model.face_material == i] for i in range(len(scene.cloths))]
    state = sim.reset()
    xs, obs, times = [state.x], [state.obstacle_x], [state.time]
    steps = []
    start = time.perf_counter()
    with torch.no_grad():
        _save_frame(args.out, 0, scene, offsets, state)
        for frame in range(1, frames + 1):
            for _ in range(scene.frame_steps):
                t0 = time.perf_counter()
                state = sim.step(state)
                wall = time.perf_counter() - t0
                steps.append({"step": state.step, "time": state.time, "wall_seconds": wall,
                              **dataclasses.asdict(state.status)})
            _save_frame(args.out, frame, scene, offsets, state)
            xs.append(state.x)
            obs.append(state.obstacle_x)
            times.append(state.time)
    sim_seconds = time.perf_counter() - start
    report = {"diffcloth": __version__, "scene": str(args.scene), "convention": args.convention,
              "frames": frames, "frame_steps": scene.frame_steps, "dt": scene.dt,
              "vertices": sim.num_vertices, "cloths": len(scene.cloths),
              "torch_threads": torch.get_num_threads(), "wall_seconds": sim_seconds,
              "steps": steps}
    (args.out / "status.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
    message = (f"wrote {frames + 1} frames ({len(steps)} steps, {sim_seconds:.2f} s) "
               f"to {args.out}")
    if args.gif:
        from .viz import save_animation

        t0 = time.perf_counter()
        has_obstacles = sim.num_obstacle_vertices > 0
        save_animation(args.out / "animation.gif", xs, cloth_faces, times,
                       obstacle_frames=obs if has_obstacles else None,
                       obstacle_faces=sim.obstacle_faces if has_obstacles else None,
                       fps=min(50.0, 1.0 / scene.frame_time), title=Path(args.scene).stem)
        message += f"; animation.gif in {time.perf_counter() - t0:.2f} s"
    print(message)
    return 0


def main(argv=None) -> int:
    from . import __version__

    p = _Parser(prog="diffcloth", description="diffcloth command line")
    p.add_argument("--version", action="version", version=f"diffcloth {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="print the version, the build, the machine and the presets")
    s = sub.add_parser(
        "simulate", help="simulate a scene file, write OBJ frames (and an animation)",
        description="Simulate an ArcSim-style JSON scene and write its frames as OBJ files "
                    "with velocities, the status of every step and optionally an animation.",
        epilog=SIMULATE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("scene", type=Path, help="the scene, a .json file")
    s.add_argument("--out", type=Path, required=True, help="output folder (made if needed)")
    s.add_argument("--frames", type=_positive_int, default=None,
                   help="frames to simulate, each frame_steps steps (default: up to the "
                        "scene's end_time)")
    s.add_argument("--gif", action="store_true",
                   help="also write animation.gif (needs matplotlib)")
    s.add_argument("--convention", choices=["arcsim", "paper"], default="arcsim",
                   help="how the scene's material multipliers are meant (see "
                        "diffcloth.load_scene; default: arcsim)")
    args = p.parse_args(argv)
    if args.command == "info":
        return _info()
    try:
        return _simulate(args)
    except UserError as e:
        _report(e)
        return 2


if __name__ == "__main__":
    sys.exit(main())
