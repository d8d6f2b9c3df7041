"""Fidelity to the paper's own simulator: retrace its Table 2 sequences.

For each reference sequence (the cloth hanging in wind, simulated by the paper's modified
ArcSim with the true Wang 2011 material of a fabric), the scene is loaded from the sequence's
own conf (``convention="paper"``), simulated from its frame 0, and compared frame by frame:
``E(X)`` per frame (mean node distance over the cloth size), the frame-1 error, and E(X) over
frames 1-25 and 1-50. ``--ablation`` repeats the run with each of the paper model's choices
undone in turn (docs/arcsim_differences.md), which measures what each is worth.

Writes ``fidelity.json`` and ``fidelity.png`` (error against frame, one curve per fabric) to
``--out``; the JSON after every run (``"partial": true`` until the end). The sequences, the
initial velocities and the output folder are checked before any run (a mistake: one line,
exit status 2).

Examples::

    python experiments/fidelity.py --quick
    python experiments/fidelity.py --ablation
    python experiments/fidelity.py --reference ../arcsim_reference   # folders of OBJ frames
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

import diffcloth as dc
from diffcloth.estimation import experiment as ex
from diffcloth.estimation import scene_size
from diffcloth.runinfo import ArgumentParser, machine_info, output_dir, positive_int, save_json

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_REFERENCE = ROOT / "tests" / "data" / "arcsim_wind"

# name -> (what it undoes, how): each applied on top of the paper's model.
VARIANTS = {
    "paper model": ("nothing", {}),
    "direct stretching": ("the 30^3 stretching cache", {"stretching_lookup": "direct"}),
    "absolute bending angle": ("the signed bending-table angle", {"bending_angle": "absolute"}),
    "fresh geometry": ("the lagged wind normals and bending angle", {"lagged_geometry": False}),
    "thickness impacts": ("ArcSim's impact rules", {"impacts": "thickness"}),
    "no handle velocity term": ("the handles' dt^2 J v in b", {"handle_velocity": False}),
    "no friction": ("friction in the repulsion", {"friction": 0.0}),
    "no repulsion": ("the proximity repulsion", {"proximity": False}),
    "integrated wind": ("the explicit wind force", {"wind": "integrated"}),
    "plain model": ("all of the above", {"stretching_lookup": "direct",
                                         "bending_angle": "absolute", "lagged_geometry": False,
                                         "impacts": "thickness", "proximity": False,
                                         "wind": "integrated"}),
}


def build_parser() -> ArgumentParser:
    p = ArgumentParser(description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--reference", default=str(DEFAULT_REFERENCE),
                   help="the sequences: a folder with frames.npz and <fabric>.json confs (the "
                        "compact copy in tests/data), or one with a <fabric>/ folder per "
                        "sequence holding 0000_00.obj ... and conf.json (the paper's layout)")
    p.add_argument("--frames", type=positive_int, default=50, help="frames simulated and scored")
    p.add_argument("--ablation", action="store_true",
                   help="also run with each of the paper model's choices undone")
    p.add_argument("--initial-velocity", default=None, metavar="OBJ",
                   help="with --ablation: also start from the nv velocities of this OBJ (e.g. "
                        "the paper's demo_wind.obj) instead of the sequence's frame 0 (at rest)")
    p.add_argument("--out", default="results", help="results folder")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    p.add_argument("--quick", action="store_true", help="10 frames (seconds)")
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def variant_scene(scene: dc.Scene, changes: dict) -> dc.Scene:
    fields = {f.name for f in dataclasses.fields(dc.ModelOptions)}
    model = {k: v for k, v in changes.items() if k in fields}
    other = {k: v for k, v in changes.items() if k not in model}
    options = dataclasses.replace(scene.model, **model)
    return scene.replace(model=options, **other)


def run_sequence(scene: dc.Scene, frames: np.ndarray, num_frames: int) -> dict:
    sim = dc.Simulator(scene)
    state = sim.reset()
    xs, impacts, pairs = [state.x], 0, 0
    t0 = time.perf_counter()
    with torch.no_grad():
        for k in range(num_frames * scene.frame_steps):
            state = sim.step(state)
            impacts += state.status.impacts
            pairs = max(pairs, state.status.proximity)
            if (k + 1) % scene.frame_steps == 0:
                xs.append(state.x)
    wall = time.perf_counter() - t0
    X = torch.stack(xs).numpy()
    size = scene_size(scene)
    err = np.linalg.norm(X - frames[: num_frames + 1], axis=2).mean(1) / size
    return {"per_frame": err.tolist(), "frame1": float(err[1]),
            "e_1_25": float(err[1:min(26, num_frames + 1)].mean()),
            "e_1_50": float(err[1:].mean()), "impacts": impacts, "max_pairs": pairs,
            "seconds": wall, "ms_per_step": 1e3 * wall / (num_frames * scene.frame_steps)}


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, row in results["sequences"].items():
        err = 100 * np.asarray(row["paper model"]["per_frame"][1:])
        (line,) = ax.semilogy(np.arange(1, len(err) + 1), np.maximum(err, 1e-6), label=name)
        if "plain model" in row:
            plain = 100 * np.asarray(row["plain model"]["per_frame"][1:])
            ax.semilogy(np.arange(1, len(plain) + 1), plain, "--", color=line.get_color(),
                        alpha=0.6)
    ax.set_xlabel("frame (0.04 s)")
    ax.set_ylabel("E(X) of the frame, % of the cloth size")
    title = "diffcloth against the paper's simulated sequences"
    if any("plain model" in r for r in results["sequences"].values()):
        title += " (dashed: plain model)"
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _os_message(e: OSError) -> str:
    if e.strerror and e.filename:
        return f"{e.strerror}: '{e.filename}'"
    return str(e)


def load_inputs(p: ArgumentParser, args, frames: int):
    """The reference sequences, the initial velocities and the output folder (made and checked
    for writing last), checked before any simulation: a problem is a one-line usage error
    (exit status 2). Returns ``(output folder, {name: (scene, observed frames)}, nv velocities
    or None)``."""
    if args.initial_velocity and not args.ablation:
        p.error("--initial-velocity needs --ablation")
    try:
        reference = ex.reference_sequences(Path(args.reference))
    except OSError as e:
        p.error(f"--reference: {_os_message(e)}")
    sequences = {}
    for name, (conf, frames_path) in reference.items():
        try:
            scene, observed, _ = ex.load_reference_sequence(conf, frames_path, name)
        except OSError as e:
            p.error(f"--reference: sequence {name}: {_os_message(e)}")
        except (ValueError, KeyError) as e:  # a bad conf or mesh; frames.npz without it
            p.error(f"--reference: sequence {name}: {e}")
        seq = observed.numpy()
        if seq.shape[0] < frames + 1:
            p.error(f"--frames {frames}: the reference {name} has {seq.shape[0] - 1} frames")
        sequences[name] = (scene, seq)
    nv = None
    if args.initial_velocity:
        try:
            nv = dc.load_obj(args.initial_velocity).velocities
        except OSError as e:
            p.error(f"--initial-velocity: {_os_message(e)}")
        except ValueError as e:  # MeshError
            p.error(f"--initial-velocity: {e}")
        if nv is None:
            p.error(f"--initial-velocity: {args.initial_velocity} has no nv lines")
        for name, (scene, _) in sequences.items():
            n = scene.cloths[0].mesh.num_vertices
            if tuple(nv.shape) != (n, 3):
                p.error(f"--initial-velocity: {args.initial_velocity} has {nv.shape[0]} "
                        f"velocities, the cloth of {name} {n} vertices")
    try:
        out = output_dir(args.out)  # fail now rather than after the run
    except OSError as e:
        p.error(str(e))
    return out, sequences, nv


def main(argv=None) -> dict:
    p = build_parser()
    args = p.parse_args(argv)
    frames = 10 if args.quick else args.frames
    out, sequences, nv = load_inputs(p, args, frames)
    torch.set_num_threads(args.threads)
    variants = list(VARIANTS) if args.ablation else ["paper model"]
    results = {"reference": str(args.reference), "frames": frames,
               "machine": machine_info(), "partial": True, "sequences": {}}
    for name, (scene, seq) in sequences.items():
        rows = results["sequences"][name] = {}
        runs = [(v, variant_scene(scene, VARIANTS[v][1])) for v in variants]
        if nv is not None:
            cloth = dataclasses.replace(scene.cloths[0], velocity=nv)
            runs.append(("initial nv velocities", scene.replace(cloths=[cloth])))
        for label, variant in runs:
            rows[label] = run_sequence(variant, seq, frames)
            save_json(out / "fidelity.json", results, indent=1)  # what is done so far
    results["partial"] = False
    save_json(out / "fidelity.json", results, indent=1)
    plot(results, out / "fidelity.png")
    print(format_table(results))
    print(f"wrote {out / 'fidelity.json'}, {out / 'fidelity.png'}")
    return results


def format_table(results: dict) -> str:
    names = list(results["sequences"])
    variants = list(next(iter(results["sequences"].values())))
    T = results["frames"]
    lines = ["| variant | " + " | ".join(f"{n} frame 1 / 1-{min(25, T)} / 1-{T} %"
                                        for n in names) + f" | mean 1-{T} % | ms/step |",
             "|---" * (len(names) + 3) + "|"]
    for v in variants:
        cells = []
        for n in names:
            r = results["sequences"][n][v]
            cells.append(f"{100 * r['frame1']:.5f} / {100 * r['e_1_25']:.4f} / "
                         f"{100 * r['e_1_50']:.4f}")
        mean = np.mean([results["sequences"][n][v]["e_1_50"] for n in names])
        ms = np.mean([results["sequences"][n][v]["ms_per_step"] for n in names])
        lines.append(f"| {v} | " + " | ".join(cells) + f" | {100 * mean:.4f} | {ms:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main(sys.argv[1:])
