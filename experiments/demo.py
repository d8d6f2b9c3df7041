"""``make demo``: material estimation on the embedded default scene.

Usage: python experiments/demo.py [--out results/demo] [--fabric gray-interlock]
                                  [--iterations 150] [--fd-iterations 2]

Estimates one fabric's material on ``diffcloth/configs/wind.json`` with the three methods of
Table 2, prints the table and the time per step, and writes the report, the figures, a picture
of the observed against the fitted cloth and OBJ frames of the fitted simulation.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch
from estimation_plots import plot_cloth
from estimation_runner import (
    COLUMNS,
    METHODS,
    format_table,
    run_fabric,
    summarize,
    write_partial,
    write_report,
)

from diffcloth import list_presets
from diffcloth.mesh_io import save_obj
from diffcloth.runinfo import ArgumentParser, machine_info, output_dir, positive_int


def _results(per: dict, fabric: str, methods, iterations: int, fd_iterations: int, lr: float,
             momentum: float, wall: float, partial: bool) -> dict:
    """The results dict of the methods run so far on ``fabric``."""
    done = [m for m in methods if m in per["methods"]]
    results = {"settings": {"fabrics": [fabric], "methods": list(methods), "jobs": 1,
                            "threads": 1, "frames": 25, "score_frames": 50,
                            "iterations": iterations, "lr": lr, "momentum": momentum,
                            "threshold": 1.0, "fd_iterations": fd_iterations, "fd_eps": 1e-4,
                            "starts": 1, "search_frames": 8},
               "machine": machine_info(), "wall_time": wall, "partial": partial,
               "methods": {}, "fabrics": [per]}
    for m in done:
        row = per["methods"][m]
        results["methods"][m] = {"label": row["label"],
                                 **{c: summarize([row.get(c)]) for c in COLUMNS}}
    return results


def demo(out_dir="results/demo", fabric: str = "gray-interlock", iterations: int = 150,
         fd_iterations: int = 2, methods=METHODS, lr: float = 0.05,
         momentum: float = 0.9) -> dict:
    """``make demo``: estimate one fabric's material on the embedded default scene
    (``diffcloth/configs/wind.json``), print the table and the time per step, write the
    report, the figures, a picture of observed against fitted cloth and OBJ frames of the
    fitted simulation into ``out_dir``. A few minutes on 2 cores. ``material_estimation.json``
    is rewritten after each method (``"partial": true`` until the end), so an interrupted run
    keeps the methods it finished."""
    out = output_dir(out_dir)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    settings = dict(fabric=fabric, methods=methods, iterations=iterations,
                    fd_iterations=fd_iterations, lr=lr, momentum=momentum)

    def save_partial(per):
        write_partial(_results(per, wall=time.perf_counter() - t0, partial=True, **settings),
                      out)

    per = run_fabric(fabric, methods=methods, iterations=iterations, lr=lr, momentum=momentum,
                     fd_iterations=fd_iterations, keep_trajectories=True,
                     on_method=save_partial)
    results = _results(per, wall=time.perf_counter() - t0, partial=False, **settings)
    write_report(results, out)
    scene = per["_scene"]
    mesh = scene.cloths[0].mesh
    fitted = per["methods"]["sgd"]["_trajectory"] if "sgd" in methods else None
    if fitted is not None:
        plot_cloth(per["_observed"], fitted, mesh.faces, out / "observed_vs_fitted.png",
                   title=f"{fabric}: observed (gray) vs fitted (blue)")
        frames_dir = out / "fitted_frames"
        frames_dir.mkdir(exist_ok=True)
        for f in range(fitted.shape[0]):
            save_obj(frames_dir / f"frame_{f:04d}.obj", mesh, fitted[f])
    print(format_table(results))
    for m in methods:
        r = per["methods"][m]
        if r["runtime_per_step_iter"]:
            print(f"{r['label']}: {1e3 * r['runtime_per_step_iter']:.2f} ms per step per "
                  f"iteration ({r['iterations']} iterations, {r['steps_simulated']} steps "
                  f"simulated in {r['wall_time']:.1f} s)")
    print(f"wrote {out}/ (material_estimation.md/.json, loss.png, errors_vs_time.png, "
          "observed_vs_fitted.png, fitted_frames/*.obj)")
    return results


def build_parser() -> ArgumentParser:
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/demo", help="output folder")
    p.add_argument("--fabric", default="gray-interlock", choices=list_presets(),
                   help="ground-truth fabric")
    p.add_argument("--iterations", type=positive_int, default=150, help="SGD iterations")
    p.add_argument("--fd-iterations", type=positive_int, default=2,
                   help="L-BFGS (finite differences) iterations")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    try:
        output_dir(args.out)  # fail now rather than after the run
    except OSError as e:
        p.error(str(e))
    demo(out_dir=args.out, fabric=args.fabric, iterations=args.iterations,
         fd_iterations=args.fd_iterations)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
