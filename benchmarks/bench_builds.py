"""The step benchmark of two builds of diffcloth by turns: a baseline checkout and this one.

Each round runs ``benchmarks/bench_step.py`` of the baseline checkout and then of this one,
each in its own process importing its own ``diffcloth`` (PYTHONPATH set to its checkout), on
the hanging cloth in wind (1 thread, the direct solve). The medians over the rounds of each
build's forward and backward ms per step are reported beside their ratio (this build over the
baseline), so that a change of machine speed during the run (shared hosts) falls on both
alike. Prints a table and writes ``results/bench_builds.json`` with the machine, both commits
and every round.

The baseline is a checkout with its extension built in place, for example::

    git worktree add ../baseline REV
    (cd ../baseline && python setup.py build_ext --inplace)
    python benchmarks/bench_builds.py --baseline ../baseline --sizes 16 32 64 128

Both builds' ``bench_step.py`` must take ``--sizes --threads --steps --repeats --out``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
sys.path.insert(0, str(ROOT))

from diffcloth.runinfo import machine_info, save_json  # noqa: E402


def commit_of(checkout: Path) -> str:
    """The checkout's short commit, with ``+`` when its tracked files differ from it."""
    def git(*args):
        return subprocess.run(["git", "-C", str(checkout), *args], capture_output=True,
                              text=True).stdout.strip()
    rev = git("rev-parse", "--short", "HEAD") or "unknown"
    return rev + ("+" if git("status", "--porcelain", "--untracked-files=no") else "")


def check_checkout(checkout: Path) -> None:
    """A clear error unless ``checkout`` holds bench_step.py and a built extension."""
    if not (checkout / "benchmarks" / "bench_step.py").is_file():
        raise SystemExit(f"{checkout} has no benchmarks/bench_step.py: not a diffcloth checkout")
    if not list((checkout / "diffcloth").glob("_C*.so")):
        raise SystemExit(f"{checkout} has no built extension (diffcloth/_C*.so): run "
                         f"'python setup.py build_ext --inplace' there first")


def run_bench_step(checkout: Path, sizes: list[int], steps: int, repeats: int,
                   extra: list[str], drape: bool = False) -> dict:
    """One run of ``checkout``'s bench_step.py (of this checkout's, importing ``checkout``'s
    diffcloth, for the drape): its rows by mesh."""
    script = (ROOT if drape else checkout) / "benchmarks" / "bench_step.py"
    if drape:  # this checkout's script on both builds: the same options for both
        extra = ["--drape", "--solvers", "direct"]
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, str(script),
               "--sizes", *map(str, sizes), "--threads", "1", "--steps", str(steps),
               "--repeats", str(repeats), "--out", out, *extra]
        env = {**os.environ, "PYTHONPATH": str(checkout)}
        proc = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"bench_step.py of {checkout} failed:\n{proc.stderr[-4000:]}")
        name = "bench_step_drape.json" if drape else "bench_step.json"
        rows = json.loads((Path(out) / name).read_text())["rows"]
    # the drape's end positions and gradient, summed: the two builds simulate the same motion
    keep = ("forward_s", "backward_s", "x_sum", "grad_sum")
    return {r["mesh"]: {k: r[k] for k in keep if k in r}
            for r in rows if r.get("solver", "direct") == "direct"}


def summarize(rounds: list[dict]) -> list[dict]:
    """Per mesh: each build's median forward and backward over the rounds, and the ratios."""
    rows = []
    for mesh in rounds[0]["current"]:
        row = {"mesh": mesh}
        for build in ("baseline", "current"):
            for part in ("forward_s", "backward_s"):
                row[f"{build}_{part}"] = statistics.median(r[build][mesh][part] for r in rounds)
        for part in ("forward", "backward"):
            row[f"{part}_ratio"] = row[f"current_{part}_s"] / row[f"baseline_{part}_s"]
            # the ratio per round, to show its spread
            row[f"{part}_ratios"] = [r["current"][mesh][f"{part}_s"] /
                                     r["baseline"][mesh][f"{part}_s"] for r in rounds]
        for key in ("x_sum", "grad_sum"):
            for build in ("baseline", "current"):
                if key in rounds[0][build][mesh]:
                    row[f"{build}_{key}"] = rounds[0][build][mesh][key]
        rows.append(row)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, required=True,
                    help="a diffcloth checkout with its extension built in place")
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--steps", type=int, default=10, help="steps per timed rollout")
    ap.add_argument("--repeats", type=int, default=3, help="bench_step's repeats per round")
    ap.add_argument("--rounds", type=int, default=3, help="runs of each build, by turns")
    ap.add_argument("--out", type=Path, default=None, help="results folder (default results/)")
    ap.add_argument("--drape", action="store_true",
                    help="the sphere drape (forward with the tape and backward of steps 11 on) "
                         "instead of the wind; this checkout's bench_step.py runs it on both "
                         "builds, so the baseline needs no drape benchmark of its own")
    args = ap.parse_args(argv)
    baseline = args.baseline.resolve()
    for checkout in (baseline, ROOT):
        check_checkout(checkout)
    # this build's bench_step measures both linear solvers unless told; the baseline may have
    # only the direct one
    current_extra = ["--solvers", "direct"]
    rounds = []
    for k in range(args.rounds):
        rounds.append({
            "baseline": run_bench_step(baseline, args.sizes, args.steps, args.repeats, [],
                                       args.drape),
            "current": run_bench_step(ROOT, args.sizes, args.steps, args.repeats,
                                      current_extra, args.drape)})
        print(f"round {k + 1} of {args.rounds} done", flush=True)
    rows = summarize(rounds)
    print(f"{'mesh':>8} {'fwd base':>9} {'fwd now':>8} {'ratio':>6} "
          f"{'bwd base':>9} {'bwd now':>8} {'ratio':>6}   (ms per step, medians)")
    for r in rows:
        print(f"{r['mesh']:>8} {1e3 * r['baseline_forward_s']:9.2f} "
              f"{1e3 * r['current_forward_s']:8.2f} {r['forward_ratio']:6.2f} "
              f"{1e3 * r['baseline_backward_s']:9.2f} {1e3 * r['current_backward_s']:8.2f} "
              f"{r['backward_ratio']:6.2f}")
        if "current_x_sum" in r and "baseline_x_sum" in r:
            print(f"{'':>8} end positions' sum {r['baseline_x_sum']:.12g} / "
                  f"{r['current_x_sum']:.12g}, gradient's sum {r['baseline_grad_sum']:.6g} / "
                  f"{r['current_grad_sum']:.6g} (baseline / this build)")
    payload = {"machine": machine_info(), "baseline": str(baseline),
               "baseline_commit": commit_of(baseline), "current_commit": commit_of(ROOT),
               "scene": "drape" if args.drape else "wind", "steps": args.steps,
               "repeats": args.repeats, "threads": 1, "rows": rows,
               "rounds": rounds}
    name = "bench_builds_drape.json" if args.drape else "bench_builds.json"
    path = save_json((args.out or RESULTS) / name, payload)
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
