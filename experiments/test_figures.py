"""Run the tests whose measured figures docs/contact.md's tables show, and keep the figures.

The friction table (``friction-tests``) comes from tests/test_friction.py and the table of the
contact response as a function of the state (``contact-continuity``) from
tests/test_contact_continuity.py: each test asserts its bound and keeps what it measured
(``summary.figure``), and ``pytest --figures PATH`` writes those values. This script runs the
two files in one pytest process and writes ``OUT/test_figures.json`` (the machine, the
tests, pytest's exit status and the figures); ``--quick`` runs two of the fast tests only.

    python experiments/test_figures.py --out results/test_figures
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from diffcloth.runinfo import ArgumentParser, script_output_dir  # noqa: E402

TESTS = ["tests/test_friction.py", "tests/test_contact_continuity.py"]
QUICK = ["tests/test_contact_continuity.py::test_flat_landing_does_not_depend_on_the_winding",
         "tests/test_friction.py::test_friction_drop_breaks_away_at_once"]


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="test_figures.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="two fast tests only")
    p.add_argument("--out", type=Path, default=None,
                   help="results folder (default results/test_figures)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    out = script_output_dir(args.out or ROOT / "results" / "test_figures")
    path = out / "test_figures.json"
    path.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
           *(QUICK if args.quick else TESTS), "--figures", str(path)]
    rc = subprocess.run(cmd, cwd=ROOT).returncode
    if not path.is_file():
        print(f"test_figures.py: pytest wrote no figures (exit {rc})", file=sys.stderr)
        return rc or 1
    figures = json.loads(path.read_text(encoding="utf-8"))["figures"]
    print(f"wrote {path}: " + ", ".join(f"{t} ({len(c)} cases)" for t, c in figures.items()))
    return rc


if __name__ == "__main__":
    sys.exit(main())
