"""Fit a material to a sequence of OBJ frames, then simulate with the fitted material.

With ``--observed DIR --config SCENE.json`` the frames are yours (one OBJ per frame, sorted by
name, frame 0 first, the vertices of the scene's first cloth). Without them the script first
makes a stand-in: the embedded wind scene (``diffcloth/configs/wind.json``) simulated with the
``--fabric`` preset, saved as ``OUT/observed/frame_NNNN.obj``; the fit then does not know the
fabric, and the script compares its result with it at the end.

The fit is ``diffcloth estimate`` (SGD through the simulator after a forward-only scale
search); it writes ``OUT/fit/material.json``, which a scene uses as its material's ``data``.

    python examples/fit_obj_sequence.py                         # 20 frames, 60 iterations
    python examples/fit_obj_sequence.py --observed frames/ --config scene.json
    python examples/fit_obj_sequence.py --frames 4 --iterations 5 --search-frames 2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

import diffcloth as dc
from diffcloth import cli
from diffcloth import estimation as est
from diffcloth.builtin_scenes import wind_config_path


def make_sequence(folder: Path, fabric: str, frames: int) -> Path:
    """``frames`` + 1 OBJ frames of the embedded wind scene with ``fabric`` into ``folder``."""
    scene = est.with_material(dc.load_scene(wind_config_path()), dc.Material.preset(fabric))
    with torch.no_grad():
        X = est.simulate_frames(scene, frames)
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(X.shape[0]):
        dc.save_obj(folder / f"frame_{k:04d}.obj", scene.cloths[0].mesh, X[k])
    return folder


def scene_with_material(config: Path, material_file: Path) -> dc.Scene:
    """The scene of ``config`` with its first cloth's material read from ``material_file``
    (as a scene file would name it: ``"materials": [{"data": "material.json"}]``)."""
    data = json.loads(config.read_text())
    data["cloths"][0]["materials"] = [{"data": str(material_file.resolve())}]
    return dc.load_scene(data, base_dir=config.resolve().parent)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--observed", type=Path, default=None, help="folder of OBJ frames")
    p.add_argument("--config", type=Path, default=None, help="the scene of the frames")
    p.add_argument("--out", type=Path, default=Path("results/fit_obj_sequence"))
    p.add_argument("--fabric", default="camel-ponte-roma", choices=dc.list_presets(),
                   help="the stand-in sequence's fabric (without --observed)")
    p.add_argument("--frames", type=int, default=20, help="frames fitted (and made)")
    p.add_argument("--iterations", type=int, default=60, help="SGD iterations")
    p.add_argument("--search-frames", type=int, default=8, help="frames of the scale search")
    args = p.parse_args(argv)
    if (args.observed is None) != (args.config is None):
        p.error("--observed and --config go together")

    config, observed = args.config, args.observed
    if observed is None:
        config = wind_config_path()
        observed = make_sequence(args.out / "observed", args.fabric, args.frames)
        print(f"made {args.frames + 1} frames of {args.fabric} in {observed}")

    # the fit: the same as `diffcloth estimate --observed ... --config ... --out ...`
    fit = args.out / "fit"
    code = cli.main(["estimate", "--observed", str(observed), "--config", str(config),
                     "--out", str(fit), "--frames", str(args.frames),
                     "--iterations", str(args.iterations),
                     "--search-frames", str(args.search_frames)])
    if code != 0:
        raise SystemExit(code)

    # the fitted material, read back as a material file and as a scene's material
    material = dc.Material.from_json(fit / "material.json")
    scene = scene_with_material(config, fit / "material.json")
    Y = est.load_observed(observed)
    size = est.scene_size(scene)
    with torch.no_grad():
        X = est.simulate_frames(scene, Y.shape[0] - 1)
        X_start = est.simulate_frames(scene, Y.shape[0] - 1, est.start_material(scene))
    err, err_start = est.trajectory_error(X, Y, size), est.trajectory_error(X_start, Y, size)
    print(f"fitted density {float(material.density):.4f} kg/m^2; E(X) over "
          f"{Y.shape[0] - 1} frames {100 * err:.3f}% (the fit's start, the mean of the ten "
          f"fabrics: {100 * err_start:.3f}%)")
    result = {"material": material, "trajectory_err": err, "start_trajectory_err": err_start,
              "fit": fit}
    if args.observed is None:  # the stand-in's fabric is known: how close did the fit get?
        errors = est.parameter_errors(material, dc.Material.preset(args.fabric))
        start = est.parameter_errors(est.mean_material(), dc.Material.preset(args.fabric))
        print(f"density error {100 * errors['density_err']:.1f}% (the start, the mean of "
              f"the ten fabrics: {100 * start['density_err']:.1f}%)")
        result.update(errors=errors, start_errors=start)
    return result


if __name__ == "__main__":
    main()
