"""Material estimation, the paper's Table 2: a cloth hanging in wind, ten fabrics.

For each fabric the ground truth is simulated on the embedded wind scene
(``diffcloth/configs/wind.json``); each method fits the first ``--frames`` frames from the
mean material and is scored on all ``--score-frames``. Writes ``material_estimation.md``,
``material_estimation.json`` and figures into ``--out``.

``--reference`` runs the table on the paper's own data instead: the four sequences of its
Table 2 (the compact copy in ``tests/data/arcsim_wind``, or a folder in the paper's layout),
each fitted on its first ``--frames`` frames and scored on ``--score-frames``, with errors
against the fabric's true material; it writes ``material_estimation_reference.md`` / ``.json``.

Examples::

    python experiments/material_estimation.py --reference --jobs 2
    python experiments/material_estimation.py --reference --quick
    python experiments/material_estimation.py --quick
    python experiments/material_estimation.py --fabrics all --jobs 2 --iterations 100
    python experiments/material_estimation.py --observed frames.npy --methods sgd
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import estimation_runner as ex
import torch

from diffcloth import list_presets
from diffcloth.estimation import load_observed
from diffcloth.runinfo import output_dir, positive_int

REFERENCE = Path(__file__).resolve().parent.parent / "tests" / "data" / "arcsim_wind"


def read_results(path: str) -> dict:
    """A results file for ``--merge``; a missing or malformed file is a one-line error."""
    import json

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as e:
        raise SystemExit(f"--merge: cannot read '{path}': {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        raise SystemExit(f"--merge: '{path}' is not valid JSON: {e}") from None
    missing = [k for k in ("settings", "machine", "wall_time", "methods", "fabrics")
               if not isinstance(data, dict) or k not in data]
    if missing:
        raise SystemExit(f"--merge: '{path}' is not a material_estimation.json file "
                         f"(no {missing[0]!r})")
    return data


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--fabrics", nargs="+", default=["all"], choices=["all", *list_presets()],
                   help=f"fabric names or 'all' ({', '.join(list_presets())})")
    p.add_argument("--frames", type=positive_int, default=25, help="frames fitted")
    p.add_argument("--score-frames", type=positive_int, default=50, help="frames scored")
    p.add_argument("--iterations", type=positive_int, default=150, help="SGD iterations")
    p.add_argument("--lr", type=float, default=0.05,
                   help="SGD learning rate of the table scales (density: 0.01, entries: same)")
    p.add_argument("--momentum", type=float, default=0.9, help="SGD momentum")
    p.add_argument("--restarts", type=float, nargs="*", default=[], metavar="MOMENTUM",
                   help="further SGD runs from every start with these momenta (e.g. "
                        "--restarts 0.95); the run with the lowest loss on the fitted frames "
                        "is kept (all runs count in the runtime); ignored with --quick")
    p.add_argument("--starts", type=positive_int, default=2,
                   help="SGD starts: the best distinct points of the forward-only scale "
                        "search, each run with every momentum; the run with the lowest loss "
                        "on the fitted frames is kept (all runs and the search count in the "
                        "runtime); 1 with --quick")
    p.add_argument("--search-frames", type=positive_int, default=8,
                   help="frames of the forward-only scale search before SGD (0: no search, "
                        "SGD from the mean material)")
    p.add_argument("--threshold", type=float, default=1.0,
                   help="curriculum: add a frame when the loss is below this")
    p.add_argument("--fd-iterations", type=positive_int, default=2, help="L-BFGS iterations")
    p.add_argument("--fd-eps", type=float, default=1e-4, help="finite-difference step")
    p.add_argument("--methods", nargs="+", default=list(ex.METHODS), choices=ex.METHODS)
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads per process")
    p.add_argument("--jobs", type=positive_int, default=1,
                   help="fabrics run in parallel (processes)")
    p.add_argument("--out", default="results", help="results folder")
    p.add_argument("--config", default=None, help="scene JSON (default: the embedded one)")
    p.add_argument("--observed", default=None,
                   help="fit this observed trajectory (.npy (T, n, 3) or a folder of OBJ "
                        "frames) instead of simulated fabrics")
    p.add_argument("--reference", nargs="?", const=str(REFERENCE), default=None,
                   metavar="DIR",
                   help="fit the paper's own sequences in DIR (default: the compact copy in "
                        "tests/data/arcsim_wind)")
    p.add_argument("--sequences", nargs="+", default=None,
                   help="with --reference: only these sequences (e.g. camel navy)")
    p.add_argument("--convention", default="arcsim", choices=("arcsim", "paper"),
                   help="how --config's material multipliers are meant (see load_scene)")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="only merge these material_estimation.json files into --out")
    p.add_argument("--quick", action="store_true",
                   help="one fabric, 10 fit frames, few iterations (under a minute)")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    output_dir(args.out)  # fail now rather than after the run
    if args.merge:
        results = ex.merge_results([read_results(f) for f in args.merge])
        ex.write_report(results, Path(args.out))
        print(ex.format_table(results))
        return results
    if args.reference is not None:
        return run_reference(args)
    fabrics = list_presets() if args.fabrics == ["all"] else args.fabrics
    frames, score, iters, fd_iters = args.frames, args.score_frames, args.iterations, \
        args.fd_iterations
    if args.quick:
        fabrics = fabrics[:1] if args.fabrics != ["all"] else ["gray-interlock"]
        frames, score, iters, fd_iters = 10, 25, 30, 1
        args.restarts, args.starts = [], 1
    observed = load_observed(args.observed) if args.observed else None
    torch.set_num_threads(args.threads)
    results = ex.run_experiment(
        fabrics=fabrics, methods=args.methods, jobs=args.jobs, threads=args.threads,
        observed=observed, frames=frames, score_frames=score, iterations=iters, lr=args.lr,
        momentum=args.momentum, threshold=args.threshold, fd_iterations=fd_iters,
        fd_eps=args.fd_eps, config=args.config, restarts=list(args.restarts),
        starts=args.starts, search_frames=args.search_frames, convention=args.convention)
    results["settings"]["quick"] = args.quick
    paths = ex.write_report(results, Path(args.out))
    print(ex.format_table(results))
    print(f"wall time {results['wall_time']:.0f} s; wrote "
          + ", ".join(str(p) for p in paths.values()))
    return results


def run_reference(args) -> dict:
    frames, score, iters, fd_iters = args.frames, args.score_frames, args.iterations, \
        args.fd_iterations
    names = args.sequences
    if args.quick:
        names = names or ["camel"]
        frames, score, iters, fd_iters = 10, 25, 30, 1
        args.restarts, args.starts = [], 1
    torch.set_num_threads(args.threads)
    results = ex.run_reference(
        args.reference, methods=args.methods, jobs=args.jobs, threads=args.threads,
        names=names, frames=frames, score_frames=score, iterations=iters, lr=args.lr,
        momentum=args.momentum, threshold=args.threshold, fd_iterations=fd_iters,
        fd_eps=args.fd_eps, restarts=list(args.restarts), starts=args.starts,
        search_frames=args.search_frames)
    results["settings"]["quick"] = args.quick
    paths = ex.write_report(results, Path(args.out), stem="material_estimation_reference",
                            title="Material estimation on the paper's own sequences "
                                  "(paper, Table 2)")
    print(ex.format_table(results))
    print(f"wall time {results['wall_time']:.0f} s; wrote "
          + ", ".join(str(p) for p in paths.values()))
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
