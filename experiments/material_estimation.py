"""Material estimation, the paper's Table 2: a cloth hanging in wind, ten fabrics.

For each fabric the ground truth is simulated on the embedded wind scene
(``diffcloth/configs/wind.json``); each method fits the first ``--frames`` frames from the
mean material and is scored on all ``--score-frames``. Writes ``material_estimation.md``,
``material_estimation.json`` and figures into ``--out``.

``--reference`` runs the table on the paper's own data instead: the four sequences of its
Table 2 (the compact copy in ``tests/data/arcsim_wind``, or a folder in the paper's layout),
each fitted on its first ``--frames`` frames and scored on ``--score-frames``, with errors
against the fabric's true material; it writes ``material_estimation_reference.md`` / ``.json``.

The inputs (scene, observed trajectory, reference sequences) and the output folder are checked
before any work: a mistake is one line on stderr and exit status 2. The JSON is rewritten after
every method of every fabric, marked ``"partial": true`` until the run ends, so an interrupted
run keeps what it finished (``--resume`` runs only the rest); the report and figures come at the
end. ``--backend ray`` runs the fabrics (or sequences) as Ray tasks (:mod:`diffcloth.distributed`,
``docs/distributed.md``), on this machine or on the cluster of ``--address``.

Examples::

    python experiments/material_estimation.py --reference --jobs 2
    python experiments/material_estimation.py --reference --backend ray --address HOST:6379
    python experiments/material_estimation.py --reference --backend ray --resume
    python experiments/material_estimation.py --reference --quick
    python experiments/material_estimation.py --quick
    python experiments/material_estimation.py --fabrics all --jobs 2 --iterations 100
    python experiments/material_estimation.py --observed frames.npy --methods sgd
    python experiments/material_estimation.py --reference --methods sgd --batch
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from diffcloth import MeshError, distributed, list_presets, load_scene
from diffcloth.builtin_scenes import wind_config_path
from diffcloth.estimation import check_observed, load_observed
from diffcloth.estimation import experiment as ex
from diffcloth.runinfo import (
    ArgumentParser,
    nonnegative_float,
    nonnegative_int,
    output_dir,
    positive_float,
    positive_int,
)

REFERENCE = Path(__file__).resolve().parent.parent / "tests" / "data" / "arcsim_wind"


def momentum(text: str) -> float:
    """argparse type: an SGD momentum, a number in [0, 1)."""
    value = nonnegative_float(text)
    if not value < 1:
        raise argparse.ArgumentTypeError(f"expected a momentum in [0, 1), got {text!r}")
    return value


def read_results(path: str) -> dict:
    """A results file for ``--merge``; a missing or malformed file raises ``ValueError`` with
    a one-line message naming it."""
    import json

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as e:
        raise ValueError(f"--merge: cannot read '{path}': {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"--merge: '{path}' is not valid JSON: {e}") from None
    missing = [k for k in ("settings", "machine", "wall_time", "methods", "fabrics")
               if not isinstance(data, dict) or k not in data]
    if missing:
        raise ValueError(f"--merge: '{path}' is not a material_estimation.json file "
                         f"(no {missing[0]!r})")
    return data


def build_parser() -> ArgumentParser:
    p = ArgumentParser(description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--fabrics", nargs="+", default=["all"], choices=["all", *list_presets()],
                   help=f"fabric names or 'all' ({', '.join(list_presets())})")
    p.add_argument("--frames", type=positive_int, default=25, help="frames fitted")
    p.add_argument("--score-frames", type=positive_int, default=50, help="frames scored")
    p.add_argument("--iterations", type=positive_int, default=150, help="SGD iterations")
    p.add_argument("--lr", type=positive_float, default=0.05,
                   help="SGD learning rate of the table scales (density: 0.01, entries: same)")
    p.add_argument("--momentum", type=momentum, default=0.9, help="SGD momentum, in [0, 1)")
    p.add_argument("--restarts", type=momentum, nargs="*", default=[], metavar="MOMENTUM",
                   help="further SGD runs from every start with these momenta (e.g. "
                        "--restarts 0.95); the run with the lowest loss on the fitted frames "
                        "is kept (all runs count in the runtime); ignored with --quick")
    p.add_argument("--starts", type=positive_int, default=2,
                   help="SGD starts: the best distinct points of the forward-only scale "
                        "search, each run with every momentum; the run with the lowest loss "
                        "on the fitted frames is kept (all runs and the search count in the "
                        "runtime); 1 with --quick")
    p.add_argument("--search-frames", type=nonnegative_int, default=8,
                   help="frames of the forward-only scale search before SGD (0: no search, "
                        "SGD from the mean material)")
    p.add_argument("--threshold", type=nonnegative_float, default=1.0,
                   help="curriculum: add a frame when the loss is below this")
    p.add_argument("--fd-iterations", type=positive_int, default=2, help="L-BFGS iterations")
    p.add_argument("--fd-eps", type=positive_float, default=1e-4,
                   help="finite-difference step")
    p.add_argument("--methods", nargs="+", default=list(ex.METHODS), choices=ex.METHODS)
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads per process")
    p.add_argument("--jobs", type=positive_int, default=1,
                   help="fabrics run in parallel (processes)")
    p.add_argument("--batch", action="store_true",
                   help="fit the SGD runs of all fabrics or sequences (every start and "
                        "momentum) as one batch, one batched rollout per iteration (the same "
                        "numbers; each fit's wall time is its share of the batch's); one "
                        "process, no --jobs")
    p.add_argument("--split-starts", action="store_true",
                   help="each SGD run (start and momentum) of each fabric or sequence its own "
                        "task, after a task of its scale search; the scoring after (the same "
                        "numbers, more and shorter tasks); with --backend ray or --jobs N; not "
                        "with --batch")
    distributed.add_arguments(p, "fabrics (or sequences)")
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
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def _saver(args, stem: str):
    """The ``on_progress`` of a run: the results so far into ``<stem>.json`` in ``--out``."""
    def save(results):
        results["settings"]["quick"] = args.quick
        ex.write_partial(results, Path(args.out), stem)
    return save


def _runner(p: ArgumentParser, args, stem: str, kind: str, fit: dict):
    """The job dispatch of ``--backend`` and ``--resume`` (None: ``--jobs``'s own): each
    fabric (``kind`` "fabric") or sequence a task, labelled ``"<kind> <name>"``; with
    ``--resume``, the records of ``<stem>.json`` in ``--out`` that have every method."""
    if args.backend == "local" and not args.resume and not args.split_starts:
        return None
    done = {}
    if args.resume:
        try:
            data = distributed.read_partial(Path(args.out) / f"{stem}.json",
                                            {**fit, "methods": list(args.methods)})
        except ValueError as e:
            p.error(str(e))
        for rec in (data or {}).get("fabrics", []):
            if all(m in rec.get("methods", {}) for m in args.methods):
                done[f"{kind} {rec['fabric']}"] = rec
        print(f"--resume: {len(done)} finished ({', '.join(done) or 'none'})", flush=True)

    try:
        return distributed.make_runner(args.backend, label=ex.job_label(kind), done=done,
                                       jobs=args.jobs,
                                       threads=args.threads, address=args.address,
                                       max_retries=args.max_retries)
    except ImportError as e:
        p.error(str(e))


def _dispatched(run):
    """``run()``, a failed task's error (its fabric or sequence named) as the exit message."""
    try:
        return run()
    except distributed.TaskError as e:
        raise SystemExit(f"material_estimation.py: error: {e} (the finished ones are in the "
                         "partial JSON; --resume runs the rest)") from None


def _os_message(e: OSError) -> str:
    if e.strerror and e.filename:
        return f"{e.strerror}: '{e.filename}'"
    return str(e)


def check_inputs(p: ArgumentParser, args):
    """Everything the run reads, read (or looked up) before any work: the scene, the observed
    trajectory or the reference sequences, and the output folder (made and checked for
    writing last). A problem is a one-line usage error (exit status 2). Returns the observed
    trajectory (or None)."""
    if args.split_starts and args.batch:
        p.error("--split-starts and --batch exclude each other (a batch fits every start in "
                "one process)")
    observed = _check_sources(p, args)
    try:
        output_dir(args.out)  # fail now rather than after the run
    except OSError as e:
        p.error(str(e))
    return observed


def _check_sources(p: ArgumentParser, args):
    if args.sequences and args.reference is None:
        p.error("--sequences needs --reference")
    if args.batch and args.jobs != 1:
        p.error(f"--batch fits every sequence in one process: it takes no --jobs "
                f"(got --jobs {args.jobs})")
    if args.reference is not None:
        if args.observed or args.config:
            p.error("--reference fits the paper's own sequences: it takes no --observed or "
                    "--config")
        try:
            seqs = ex.reference_sequences(Path(args.reference))
        except OSError as e:
            p.error(f"--reference: {_os_message(e)}")
        if args.quick and not args.sequences:  # --quick fits one sequence
            args.sequences = ["camel"] if "camel" in seqs else list(seqs)[:1]
        unknown = [n for n in args.sequences or () if n not in seqs]
        if unknown:
            p.error(f"--sequences: unknown sequence {unknown[0]!r} (available: "
                    f"{', '.join(seqs)})")
        missing = [str(c) for n, (c, _) in seqs.items()
                   if (not args.sequences or n in args.sequences) and not Path(c).is_file()]
        if missing:
            p.error(f"--reference: the sequence's conf '{missing[0]}' is missing")
        return None
    if args.frames > args.score_frames and not args.quick and not args.observed:
        p.error(f"--frames {args.frames}: more than the frames scored (--score-frames "
                f"{args.score_frames}), which are all the ground truth simulated")
    try:
        scene = load_scene(args.config if args.config is not None else wind_config_path(),
                           convention=args.convention)
    except OSError as e:
        p.error(f"--config: {_os_message(e)}")
    except (ValueError, MeshError) as e:  # a MeshError is a ValueError too
        p.error(f"--config: {e}")
    if not args.observed:
        return None
    try:
        observed = load_observed(args.observed)
    except OSError as e:
        p.error(f"--observed: {_os_message(e)}")
    except ValueError as e:
        p.error(f"--observed: {e}")
    try:
        return check_observed(observed, scene, args.observed)
    except ValueError as e:
        p.error(f"--observed: {e}")


def main(argv=None) -> dict:
    p = build_parser()
    args = p.parse_args(argv)
    if args.merge:
        try:
            parts = [read_results(f) for f in args.merge]
            output_dir(args.out)
        except (OSError, ValueError) as e:
            p.error(str(e))
        results = ex.merge_results(parts)
        ex.write_report(results, Path(args.out))
        print(ex.format_table(results))
        return results
    observed = check_inputs(p, args)
    if args.reference is not None:
        return run_reference(args, p)
    fabrics = list_presets() if args.fabrics == ["all"] else args.fabrics
    frames, score, iters, fd_iters = args.frames, args.score_frames, args.iterations, \
        args.fd_iterations
    if args.quick:
        fabrics = fabrics[:1] if args.fabrics != ["all"] else ["gray-interlock"]
        frames, score, iters, fd_iters = 10, 25, 30, 1
        args.restarts, args.starts = [], 1
    torch.set_num_threads(args.threads)
    fit = dict(frames=frames, score_frames=score, iterations=iters, lr=args.lr,
               momentum=args.momentum, threshold=args.threshold, fd_iterations=fd_iters,
               fd_eps=args.fd_eps, restarts=list(args.restarts), starts=args.starts,
               search_frames=args.search_frames)
    runner = _runner(p, args, "material_estimation", "fabric", fit)
    results = _dispatched(lambda: ex.run_experiment(
        fabrics=fabrics, methods=args.methods, jobs=args.jobs, threads=args.threads,
        observed=observed, config=args.config, convention=args.convention,
        batch=args.batch, on_progress=_saver(args, "material_estimation"), runner=runner,
        split_starts=args.split_starts, **fit))
    results["settings"]["quick"] = args.quick
    paths = ex.write_report(results, Path(args.out))
    print(ex.format_table(results))
    print(f"wall time {results['wall_time']:.0f} s; wrote "
          + ", ".join(str(p) for p in paths.values()))
    return results


def run_reference(args, p=None) -> dict:
    frames, score, iters, fd_iters = args.frames, args.score_frames, args.iterations, \
        args.fd_iterations
    names = args.sequences
    if args.quick:
        names = names or ["camel"]
        frames, score, iters, fd_iters = 10, 25, 30, 1
        args.restarts, args.starts = [], 1
    torch.set_num_threads(args.threads)
    stem = "material_estimation_reference"
    fit = dict(frames=frames, score_frames=score, iterations=iters, lr=args.lr,
               momentum=args.momentum, threshold=args.threshold, fd_iterations=fd_iters,
               fd_eps=args.fd_eps, restarts=list(args.restarts), starts=args.starts,
               search_frames=args.search_frames)
    runner = _runner(p or build_parser(), args, stem, "sequence", fit)
    results = _dispatched(lambda: ex.run_reference(
        args.reference, methods=args.methods, jobs=args.jobs, threads=args.threads,
        names=names, batch=args.batch, on_progress=_saver(args, stem), runner=runner,
        split_starts=args.split_starts, **fit))
    results["settings"]["quick"] = args.quick
    paths = ex.write_report(results, Path(args.out), stem=stem,
                            title="Material estimation on the paper's own sequences "
                                  "(paper, Table 2)")
    print(ex.format_table(results))
    print(f"wall time {results['wall_time']:.0f} s; wrote "
          + ", ".join(str(p) for p in paths.values()))
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
