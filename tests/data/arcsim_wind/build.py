"""Builds this folder's compact copy of the paper's reference sequences.

Source: the public repository of Liang, Lin and Koltun, "Differentiable Cloth Simulation for
Inverse Problems" (NeurIPS 2019), github.com/williamljb/DifferentiableCloth: its
``demo/target/<fabric>/`` sequences (the "observed" data of the paper's Table 2, simulated by
its modified ArcSim with the true Wang 2011 material of each fabric), laid out as
``<source>/<fabric>/{0000_00.obj .. 0050_00.obj, conf.json}``.

Writes ``frames.npz`` (per fabric, the 51 frames' node positions as float32, m: the OBJ files
hold 6 significant digits, float32 keeps them to 6e-8 m), ``demo_wind.obj`` (frame 0, the
scene's mesh), one conf per fabric with its mesh path pointed at it, and ``camel_0003.obj``
(a saved frame with its node velocities, ``nv``, for restarting from a frame).

    python tests/data/arcsim_wind/build.py <source folder>
"""

import json
import shutil
import sys
from pathlib import Path

import numpy as np

FABRICS = {"camel": "camel-ponte-roma", "navy": "navy-sparkle-sweat", "royal": "royal-target",
           "white-dots": "white-dots-on-blk"}


def positions(path: Path) -> np.ndarray:
    return np.array([[float(a) for a in line.split()[1:4]]
                     for line in path.read_text().splitlines() if line.startswith("v ")])


def main(source: str) -> None:
    src, out = Path(source), Path(__file__).resolve().parent
    frames = {}
    for name in FABRICS:
        frames[name] = np.stack([positions(src / name / f"{k:04d}_00.obj")
                                 for k in range(51)]).astype(np.float32)
        conf = json.loads((src / name / "conf.json").read_text())
        conf["cloths"][0]["mesh"] = "demo_wind.obj"
        (out / f"{name}.json").write_text(json.dumps(conf, indent=2) + "\n")
    np.savez_compressed(out / "frames.npz", **frames)
    shutil.copyfile(src / "camel" / "0000_00.obj", out / "demo_wind.obj")
    shutil.copyfile(src / "camel" / "0003_00.obj", out / "camel_0003.obj")


if __name__ == "__main__":
    main(sys.argv[1])
