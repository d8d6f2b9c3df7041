"""Command line: ``diffcloth --version`` and ``diffcloth info`` (version, machine, presets).

The experiments (``make demo`` among them) are scripts in the repository's ``experiments/``.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    from . import __version__

    p = argparse.ArgumentParser(prog="diffcloth", description="diffcloth command line")
    p.add_argument("--version", action="version", version=f"diffcloth {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="print the version, the machine and the material presets")
    args = p.parse_args(argv)
    if args.command == "info":
        from .material import list_presets
        from .runinfo import machine_info

        info = {"diffcloth": __version__, "machine": machine_info(), "presets": list_presets()}
        print(json.dumps(info, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
