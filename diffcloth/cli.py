"""Command line: ``diffcloth --version``, ``diffcloth info`` (version, build, machine, presets),
``diffcloth simulate`` (a scene file to OBJ frames, a status file and an animation),
``diffcloth estimate`` (a material fitted to an observed trajectory, written as an ArcSim
material file, with the report and figures) and ``diffcloth demo`` (the material-estimation
demo of ``make demo``, :mod:`diffcloth.demo`).

A user's mistake (a missing or malformed file, a bad argument, an output folder that cannot be
written) is one line on stderr, ``diffcloth: error: ...``, with exit status 2, before anything
is written. The paper's other experiments are scripts in the repository's ``experiments/``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from .runinfo import nonnegative_int, positive_int

SIMULATE_EPILOG = """\
example:
  diffcloth simulate configs/cloth_on_box.json --out out/box --frames 50 --gif

writes out/box/frame_0000.obj ... frame_0050.obj (positions and velocities, the first the
initial state; frame_0000_00.obj, frame_0000_01.obj ... when the scene has several cloths),
out/box/status.json (what each step did, wall times), out/box/animation.gif (--gif) and
out/box/animation.mp4 (--mp4).
"""

ESTIMATE_EPILOG = """\
examples:
  diffcloth estimate --observed frames/ --config scene.json --out fit
  diffcloth estimate --observed frames.npy --config scene.json --out fit --frames 15 \\
      --methods sgd physical
  diffcloth estimate --observed frames.npy --config scene.json --out fit --starts 4 --batch

--observed is a folder of OBJ frames (sorted by name, frame 0 first, each with the vertices of
the scene's first cloth) or a .npy array (T, n, 3) of positions in m, one frame every
frame_time of the scene. Writes fit/material.json (the fitted material, an ArcSim material
file: use it as a scene's material "data", or Material.from_json), fit/material_estimation.md
and .json (the report), fit/loss.png, fit/errors_vs_time.png, fit/observed_vs_fitted.png and
fit/fitted_frames/*.obj (the fitted simulation).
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
    from .ops import cholmod_openmp_regions
    from .runinfo import machine_info

    info = {"diffcloth": __version__, "build": build_info(),
            "torch_threads": torch.get_num_threads(),
            "cholmod_openmp_regions": cholmod_openmp_regions(), "machine": machine_info(),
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


def _make_folder(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create output folder '{out}': {e.strerror or e}") from None


def _require_animation(gif: bool, mp4: bool) -> None:
    """Raise :class:`UserError` naming what to install when an asked-for animation's
    packages are missing."""
    from .viz import require_ffmpeg, require_matplotlib

    try:
        if gif or mp4:
            require_matplotlib()
        if mp4:
            require_ffmpeg()
    except (ImportError, RuntimeError) as e:
        raise UserError(str(e)) from None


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

    _require_animation(args.gif, args.mp4)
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
    _make_folder(args.out)

    offsets = sim.model.vertex_offsets
    cloth_faces = [sim.model.faces[sim.model.face_material == i] for i in range(len(scene.cloths))]
    state = sim.reset()
    xs, obs, times = [state.x], [state.obstacle_x], [state.time]
    steps = []
    start = time.perf_counter()
    done, failure = 0, None
    with torch.no_grad():
        _save_frame(args.out, 0, scene, offsets, state)
        try:
            for frame in range(1, frames + 1):
                for _ in range(scene.frame_steps):
                    t0 = time.perf_counter()
                    next_state = sim.step(state)
                    wall = time.perf_counter() - t0
                    state = next_state
                    steps.append({"step": state.step, "time": state.time, "wall_seconds": wall,
                                  **dataclasses.asdict(state.status)})
                _save_frame(args.out, frame, scene, offsets, state)
                done = frame
                xs.append(state.x)
                obs.append(state.obstacle_x)
                times.append(state.time)
        except (RuntimeError, ValueError, ArithmeticError, OSError) as e:
            # the step (or writing its frame) failed: the frames so far stay, status.json says
            # where it stopped and why
            failure = {"step": state.step + 1, "time": state.time,
                       "error": " ".join(str(e).splitlines()),
                       "error_type": type(e).__name__}
    sim_seconds = time.perf_counter() - start
    report = {"diffcloth": __version__, "scene": str(args.scene), "convention": args.convention,
              "frames": frames, "frames_done": done, "frame_steps": scene.frame_steps,
              "dt": scene.dt, "vertices": sim.num_vertices, "cloths": len(scene.cloths),
              "torch_threads": torch.get_num_threads(), "wall_seconds": sim_seconds,
              "failed": failure, "steps": steps}
    (args.out / "status.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
    if failure is not None:
        _report(f"step {failure['step']} (t = {failure['time']:.6g} s) failed after "
                f"{done} of {frames} frames: {failure['error']} (frames 0-{done} and "
                f"status.json are in {args.out})")
        return 1
    message = (f"wrote {frames + 1} frames ({len(steps)} steps, {sim_seconds:.2f} s) "
               f"to {args.out}")
    from .viz import save_animation

    has_obstacles = sim.num_obstacle_vertices > 0
    for wanted, name in ((args.gif, "animation.gif"), (args.mp4, "animation.mp4")):
        if not wanted:
            continue
        t0 = time.perf_counter()
        save_animation(args.out / name, xs, cloth_faces, times,
                       obstacle_frames=obs if has_obstacles else None,
                       obstacle_faces=sim.obstacle_faces if has_obstacles else None,
                       fps=min(50.0, 1.0 / scene.frame_time), title=Path(args.scene).stem)
        message += f"; {name} in {time.perf_counter() - t0:.2f} s"
    print(message)
    return 0


def _frame_counts(args, available: int) -> tuple[int, int]:
    """``(fitted, scored)`` frames of ``diffcloth estimate`` for an observed trajectory of
    ``available + 1`` frames (frame 0 the start): ``--score-frames`` (default all),
    ``--frames`` (default 25 or all scored); a count the trajectory cannot give is a
    :class:`UserError`."""
    has = f"the observed trajectory has {available + 1} frames (0 to {available})"
    if args.score_frames is not None and args.score_frames > available:
        raise UserError(f"--score-frames {args.score_frames}: {has}, so at most {available} "
                        "can be scored")
    if args.frames is not None and args.frames > available:
        raise UserError(f"--frames {args.frames}: {has}, so at most {available} can be fitted")
    score = available if args.score_frames is None else args.score_frames
    frames = min(25, score) if args.frames is None else args.frames
    if frames > score:
        raise UserError(f"--frames {frames}: more than the {score} frames scored "
                        f"(--score-frames {score})")
    return frames, score


def _estimate(args) -> int:
    import torch

    from .estimation import check_observed, load_observed
    from .estimation import experiment as ex
    from .mesh_checks import MeshError
    from .scene_config import load_scene
    from .viz import require_matplotlib

    figures = not args.no_figures
    if figures:
        try:
            require_matplotlib("the report's figures")
        except ImportError as e:
            figures = False
            print(f"{e}; writing the material and the report without figures "
                  "(--no-figures says so at once)")
    _check_writable(args.out)
    try:
        scene = load_scene(args.config, convention=args.convention)
    except (OSError, ValueError, MeshError) as e:
        raise UserError(f"--config: {e}") from None
    try:
        observed = check_observed(load_observed(args.observed), scene, args.observed)
    except (OSError, ValueError) as e:
        raise UserError(f"--observed: {e}") from None
    frames, score = _frame_counts(args, observed.shape[0] - 1)
    _make_folder(args.out)

    torch.set_num_threads(args.threads)
    print(f"fitting {frames} of the {observed.shape[0]} frames of {args.observed} (scored on "
          f"{score}) with {', '.join(args.methods)}, {args.threads} thread(s)")
    results = ex.run_experiment(
        methods=args.methods, threads=args.threads, observed=observed, frames=frames,
        score_frames=score, iterations=args.iterations, search_frames=args.search_frames,
        starts=args.starts, batch=args.batch, lr=0.05, momentum=0.9, threshold=1.0,
        fd_iterations=2, fd_eps=1e-4,
        config=str(args.config), convention=args.convention, keep_trajectories=True,
        on_progress=lambda partial: ex.write_partial(partial, args.out))
    per = results["fabrics"][0]
    rows = per["methods"]
    scored = [m for m in args.methods if rows[m]["trajectory_err"] is not None]
    best = min(scored, key=lambda m: rows[m]["trajectory_err"]) if scored else args.methods[0]
    results["settings"].update(observed=str(args.observed), config=str(args.config),
                               material_method=best)
    paths = ex.write_report(results, args.out, paper=False,
                            title="Material fitted to an observed trajectory", figures=figures)
    written = ["material.json"] + [p.name for p in paths.values()]

    def describe(m):
        err = rows[m]["trajectory_err"]
        return (f"fitted by diffcloth estimate ({rows[m]['label']}) to {frames} frames of "
                f"{args.observed} in the scene {args.config}"
                + (f"; E(X) {100 * err:.3g}% over {score} frames" if err is not None else ""))

    ex.write_material(rows[best]["material"], args.out / "material.json", describe(best))
    if len(args.methods) > 1:
        for m in args.methods:
            ex.write_material(rows[m]["material"], args.out / f"material_{m}.json",
                              describe(m))
            written.append(f"material_{m}.json")
    written += ex.write_fitted(per, best, args.out, title=f"{Path(args.observed).name}: "
                               "observed (gray) vs fitted (blue)", figures=figures)
    for m in args.methods:
        r, err = rows[m], rows[m]["trajectory_err"]
        print(f"{r['label']}: E(X) "
              + (f"{100 * err:.3g}%" if err is not None else "- (did not simulate)")
              + f" over {score} frames, {r['wall_time']:.1f} s"
              + (" (material.json)" if m == best else ""))
    print(f"wall time {results['wall_time']:.0f} s; wrote {args.out}/ ({', '.join(written)})")
    return 0


def _demo(args) -> int:
    from .demo import run

    def error(message):
        raise UserError(message)

    return run(args, error)


def _add_simulate(sub) -> None:
    s = sub.add_parser(
        "simulate", help="simulate a scene file, write OBJ frames (and an animation)",
        description="Simulate an ArcSim-style JSON scene and write its frames as OBJ files "
                    "with velocities, the status of every step and optionally an animation.",
        epilog=SIMULATE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("scene", type=Path, help="the scene, a .json file")
    s.add_argument("--out", type=Path, required=True, help="output folder (made if needed)")
    s.add_argument("--frames", type=positive_int, default=None,
                   help="frames to simulate, each frame_steps steps (default: up to the "
                        "scene's end_time)")
    s.add_argument("--gif", action="store_true",
                   help="also write animation.gif (needs matplotlib)")
    s.add_argument("--mp4", action="store_true",
                   help="also write animation.mp4 (needs matplotlib, imageio and "
                        "imageio-ffmpeg)")
    _add_convention(s)


def _add_convention(p) -> None:
    p.add_argument("--convention", choices=["arcsim", "paper"], default="arcsim",
                   help="how the scene's material multipliers are meant (see "
                        "diffcloth.load_scene; default: arcsim)")


def _add_estimate(sub) -> None:
    from .estimation.experiment import METHODS

    e = sub.add_parser(
        "estimate", help="fit a material to an observed trajectory, write it as a material "
                         "file",
        description="Fit the material (density, stretching and bending tables) of a scene's "
                    "cloth to an observed trajectory by gradient descent through the "
                    "simulator (the paper's method; the two baselines on request), and write "
                    "it as an ArcSim material file with the report and its figures.",
        epilog=ESTIMATE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("--observed", type=Path, required=True,
                   help="the observed trajectory: a folder of OBJ frames or a .npy (T, n, 3)")
    e.add_argument("--config", type=Path, required=True,
                   help="the scene it was observed in, a .json file (its first cloth is "
                        "fitted)")
    e.add_argument("--out", type=Path, required=True, help="output folder (made if needed)")
    e.add_argument("--frames", type=positive_int, default=None,
                   help="frames fitted (default: 25, or all scored when fewer)")
    e.add_argument("--score-frames", type=positive_int, default=None,
                   help="frames the fit is scored on, E(X) (default: all observed)")
    e.add_argument("--iterations", type=positive_int, default=150, help="SGD iterations "
                                                                         "(default: 150)")
    e.add_argument("--search-frames", type=nonnegative_int, default=8,
                   help="frames of the forward-only scale search before SGD (0: none; "
                        "default: 8)")
    e.add_argument("--starts", type=positive_int, default=1,
                   help="SGD runs from that many distinct points of the scale search; the "
                        "run with the lowest fit loss is kept (default: 1)")
    e.add_argument("--batch", action="store_true",
                   help="fit the SGD runs of all starts as one batch (one batched rollout "
                        "per iteration; the same material, the time shared)")
    e.add_argument("--methods", nargs="+", choices=METHODS, default=["sgd"],
                   help="methods to run (default: sgd); material.json is the material of "
                        "the one with the lowest E(X)")
    e.add_argument("--threads", type=positive_int, default=1,
                   help="torch threads (default: 1)")
    e.add_argument("--no-figures", action="store_true",
                   help="write the material, the report and the fitted frames without the "
                        "figures (no matplotlib needed; without matplotlib this is the "
                        "default)")
    _add_convention(e)


def _add_demo(sub) -> None:
    from .demo import DEMO_EPILOG, add_arguments

    d = sub.add_parser(
        "demo", help="material estimation on the embedded default scene (make demo)",
        description="Estimate a fabric's material on the embedded default scene "
                    "(diffcloth/configs/wind.json) with the paper's method and its two "
                    "baselines; print the table and write the report, the figures and the "
                    "fitted frames.",
        epilog=DEMO_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(d)


COMMANDS = {"simulate": _simulate, "estimate": _estimate, "demo": _demo}


def main(argv=None) -> int:
    from . import __version__

    # --version first, before the commands' parsers import their modules (and torch)
    first = argparse.ArgumentParser(prog="diffcloth", add_help=False)
    first.add_argument("--version", action="version", version=f"diffcloth {__version__}")
    first.parse_known_args(argv)
    p = _Parser(prog="diffcloth", description="diffcloth command line")
    p.add_argument("--version", action="version", version=f"diffcloth {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="print the version, the build, the machine and the presets")
    _add_simulate(sub)
    _add_estimate(sub)
    _add_demo(sub)
    args = p.parse_args(argv)
    if args.command == "info":
        return _info()
    try:
        return COMMANDS[args.command](args)
    except UserError as e:
        _report(e)
        return 2
    except KeyboardInterrupt:
        # one line, no traceback; what the command wrote so far stays (estimate and demo
        # write their partial results as they go)
        out = getattr(args, "out", None)
        print(f"diffcloth {args.command}: interrupted"
              + (f"; the results so far are in {out}" if out else ""), file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
