"""Command line: ``python -m diffcloth.cli demo [--out DIR] [--fabric NAME]``."""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="diffcloth", description="diffcloth command line")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="material estimation on the embedded wind scene")
    d.add_argument("--out", default="results/demo", help="output folder")
    d.add_argument("--fabric", default="gray-interlock", help="ground-truth fabric")
    d.add_argument("--iterations", type=int, default=150, help="SGD iterations")
    d.add_argument("--fd-iterations", type=int, default=2, help="L-BFGS (finite diff.) iterations")
    args = p.parse_args(argv)
    if args.command == "demo":
        from .estimation_experiment import demo

        demo(out_dir=args.out, fabric=args.fabric, iterations=args.iterations,
             fd_iterations=args.fd_iterations)
    return 0


if __name__ == "__main__":
    sys.exit(main())
