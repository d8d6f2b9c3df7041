"""``diffcloth demo`` (and ``make demo``): material estimation on the embedded default scene.

Estimates one fabric's material on ``diffcloth/configs/wind.json`` (installed with the
package) with the three methods of the paper's Table 2, prints the table and the time per
step, and writes the report, the figures, a picture of the observed against the fitted cloth
and OBJ frames of the fitted simulation. ``--quick`` runs the same pipeline at a reduced size
(10 fitted frames scored on 25, 30 SGD iterations, one L-BFGS iteration).
"""

from __future__ import annotations

import time
from pathlib import Path

from .estimation.experiment import (
    COLUMNS,
    METHODS,
    format_table,
    run_fabric,
    summarize,
    write_fitted,
    write_partial,
    write_report,
)
from .runinfo import machine_info, output_dir, positive_int

__all__ = ["FULL", "QUICK", "add_arguments", "demo", "main"]

DEMO_EPILOG = """\
examples:
  diffcloth demo                       the full demo into results/demo (a few minutes)
  diffcloth demo --quick --out demo    the reduced run into demo/
  diffcloth demo --fabric camel-ponte-roma --iterations 60

writes material_estimation.md/.json, loss.png, errors_vs_time.png, observed_vs_fitted.png and
fitted_frames/*.obj (the fitted simulation, one OBJ per frame) into the output folder.
"""

# The run's sizes: fitted frames, scored frames, SGD and L-BFGS iterations.
FULL = {"frames": 25, "score_frames": 50, "iterations": 150, "fd_iterations": 2}
QUICK = {"frames": 10, "score_frames": 25, "iterations": 30, "fd_iterations": 1}
SEARCH_FRAMES = 8


def _results(per: dict, fabric: str, methods, sizes: dict, lr: float, momentum: float,
             quick: bool, wall: float, partial: bool) -> dict:
    """The results dict of the methods run so far on ``fabric``."""
    done = [m for m in methods if m in per["methods"]]
    results = {"settings": {"fabrics": [fabric], "methods": list(methods), "jobs": 1,
                            "threads": 1, **sizes, "lr": lr, "momentum": momentum,
                            "threshold": 1.0, "fd_eps": 1e-4, "starts": 1,
                            "search_frames": SEARCH_FRAMES, "quick": quick},
               "machine": machine_info(), "wall_time": wall, "partial": partial,
               "methods": {}, "fabrics": [per]}
    for m in done:
        row = per["methods"][m]
        results["methods"][m] = {"label": row["label"],
                                 **{c: summarize([row.get(c)]) for c in COLUMNS}}
    return results


def demo(out_dir="results/demo", fabric: str = "gray-interlock", iterations: int | None = None,
         fd_iterations: int | None = None, methods=METHODS, lr: float = 0.05,
         momentum: float = 0.9, quick: bool = False) -> dict:
    """Estimate one fabric's material on the embedded default scene
    (``diffcloth/configs/wind.json``), print the table and the time per step, write the
    report, the figures, a picture of observed against fitted cloth and OBJ frames of the
    fitted simulation into ``out_dir``. ``quick``: the reduced sizes of :data:`QUICK` instead
    of :data:`FULL`; ``iterations`` and ``fd_iterations`` override the SGD and L-BFGS
    iterations. One torch thread. ``material_estimation.json`` is rewritten after each
    method (``"partial": true`` until the end), so an interrupted run keeps the methods it
    finished."""
    import torch

    out = output_dir(out_dir)
    torch.set_num_threads(1)
    sizes = dict(QUICK if quick else FULL)
    if iterations is not None:
        sizes["iterations"] = iterations
    if fd_iterations is not None:
        sizes["fd_iterations"] = fd_iterations
    t0 = time.perf_counter()
    settings = dict(fabric=fabric, methods=methods, sizes=sizes, lr=lr, momentum=momentum,
                    quick=quick)

    def save_partial(per):
        write_partial(_results(per, wall=time.perf_counter() - t0, partial=True, **settings),
                      out)

    per = run_fabric(fabric, methods=methods, lr=lr, momentum=momentum,
                     search_frames=SEARCH_FRAMES, keep_trajectories=True,
                     on_method=save_partial, **sizes)
    results = _results(per, wall=time.perf_counter() - t0, partial=False, **settings)
    paths = write_report(results, out)
    written = [p.name for p in paths.values()]
    if "sgd" in methods:
        written += write_fitted(per, "sgd", out,
                                title=f"{fabric}: observed (gray) vs fitted (blue)")
    print(format_table(results))
    for m in methods:
        r = per["methods"][m]
        if r["runtime_per_step_iter"]:
            print(f"{r['label']}: {1e3 * r['runtime_per_step_iter']:.2f} ms per step per "
                  f"iteration ({r['iterations']} iterations, {r['steps_simulated']} steps "
                  f"simulated in {r['wall_time']:.1f} s)")
    print(f"wall time {results['wall_time']:.0f} s; wrote {out}/ ({', '.join(written)})")
    return results


def add_arguments(p) -> None:
    """The demo's options on argparse parser ``p`` (``diffcloth demo`` and
    ``experiments/demo.py`` share them)."""
    from .material import list_presets

    p.add_argument("--out", default="results/demo",
                   help="output folder, made if needed (default: results/demo under the "
                        "current folder)")
    p.add_argument("--fabric", default="gray-interlock", choices=list_presets(),
                   metavar="FABRIC", help="ground-truth fabric, one of the presets "
                                          f"({', '.join(list_presets())}; default: "
                                          "gray-interlock)")
    p.add_argument("--quick", action="store_true",
                   help="the reduced run: 10 fitted frames scored on 25, 30 SGD iterations, "
                        "1 L-BFGS iteration")
    p.add_argument("--iterations", type=positive_int, default=None,
                   help=f"SGD iterations (default: {FULL['iterations']}, "
                        f"{QUICK['iterations']} with --quick)")
    p.add_argument("--fd-iterations", type=positive_int, default=None,
                   help=f"L-BFGS (finite differences) iterations (default: "
                        f"{FULL['fd_iterations']}, {QUICK['fd_iterations']} with --quick)")


def run(args, error) -> int:
    """Run the demo for parsed ``args``; ``error(message)`` reports a user mistake (it does
    not return). matplotlib (for the figures) and the output folder (made here) are checked
    before any work."""
    from .viz import require_matplotlib

    try:
        require_matplotlib("the demo's figures")
    except ImportError as e:
        error(str(e))
    try:
        output_dir(args.out)
    except OSError as e:
        error(str(e))
    demo(out_dir=Path(args.out), fabric=args.fabric, iterations=args.iterations,
         fd_iterations=args.fd_iterations, quick=args.quick)
    return 0


def main(argv=None, prog: str | None = None) -> int:
    """The demo as a program of its own (``experiments/demo.py``)."""
    import argparse

    from .runinfo import ArgumentParser

    p = ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0], epilog=DEMO_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    return run(args, p.error)
