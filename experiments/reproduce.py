"""Rerun the experiments and benchmarks that README.md and docs/ quote, into one folder.

Each part is one script run as a subprocess with its own results folder
(``OUT/<part>/``, its JSON there); a part that fails is reported and the others still run.
``OUT/reproduce.json`` records the machine, the commit, each part's command, exit status,
wall time and JSON files. ``--quick`` runs each part in a reduced configuration (the
pipeline, not the documented figures); ``--only NAME ...`` runs some parts.

``--update-docs`` rewrites every marked figure table of README.md and docs/*.md from its
source JSON (experiments/doc_tables.py); with ``--from OUT`` the tables computed from a run
(the fold, the throw over five seeds) take their JSON from that run's folder first, which is
copied to the committed source.

    python experiments/reproduce.py --quick --out results/reproduce-quick
    python experiments/reproduce.py --only fidelity table3_seeds_ours table3_seeds_fc
    python experiments/reproduce.py --update-docs --from results/reproduce
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import doc_tables  # noqa: E402

from diffcloth.runinfo import ArgumentParser, machine_info, output_dir, save_json  # noqa: E402

# name: (script, arguments of the full run, arguments of the quick run, what the docs quote)
PARTS = {
    "fidelity": ("experiments/fidelity.py", ["--ablation"], ["--quick"],
                 "the paper's four wind sequences retraced (README, docs/arcsim_differences.md)"),
    "table1": ("experiments/ablation_pyramid.py", [], ["--quick"],
               "Table 1 on the paper's scene, QR against dense KKT (README)"),
    "table2": ("experiments/material_estimation.py", ["--fabrics", "all", "--jobs", "2"],
               ["--quick"], "Table 2 over the ten fabrics (docs/material_estimation.md)"),
    "table2_reference": ("experiments/material_estimation.py", ["--reference", "--jobs", "2"],
                         ["--reference", "--quick"],
                         "Table 2 on the paper's data (docs/material_estimation.md)"),
    "table3": ("experiments/motion_control.py", [], ["--quick", "--methods", "point_mass", "ours"],
               "Table 3, one run of each method (docs/motion_control.md)"),
    "table3_seeds_ours": ("experiments/motion_control.py",
                          ["--methods", "ours", "--seeds", "0", "1", "2", "3", "4",
                           "--samples", "53", "--target-ours", "17"],
                          ["--quick", "--methods", "ours", "--seeds", "0", "1"],
                          "the throw, ours over five seeds (README, docs/motion_control.md)"),
    "table3_seeds_fc": ("experiments/motion_control.py",
                        ["--methods", "ours_fc", "--seeds", "0", "1", "2", "3", "4",
                         "--samples", "108", "--target-fc", "39"],
                        ["--quick", "--methods", "ours_fc", "--seeds", "0", "1"],
                        "the throw, ours + FC over five seeds (README, docs/motion_control.md)"),
    "ppo_rllib": ("experiments/motion_control.py",
                  ["--methods", "ppo_rllib", "--ppo-episodes", "10000"],
                  ["--quick", "--methods", "ppo_rllib"],
                  "the throw's PPO on Ray RLlib, the paper's budget (docs/motion_control.md)"),
    "test_figures": ("experiments/test_figures.py", [], ["--quick"],
                     "the friction and contact-response tests' figures (docs/contact.md)"),
    "accuracy": ("experiments/accuracy_vs_cost.py", [], ["--quick"],
                 "accuracy against cost (docs/accuracy.md)"),
    "stability": ("experiments/stability.py", [], ["--quick"],
                  "stability over dt, stiffness and wind (docs/accuracy.md)"),
    "stress": ("experiments/stress.py", ["--perturb", "4"], ["--quick", "--perturb", "1"],
               "the contact stress scenes (docs/contact.md)"),
    "bench_contact": ("benchmarks/bench_contact.py", [], ["--quick"],
                      "contact and friction timings (docs/contact.md)"),
    "bench_step": ("benchmarks/bench_step.py", [],
                   ["--sizes", "16", "--threads", "1", "--steps", "3", "--repeats", "1"],
                   "the step's time (README, Benchmarks)"),
    "reuse": ("benchmarks/bench_step.py",
              ["--sizes", "16", "32", "64", "128", "--threads", "1", "--steps", "10",
               "--repeats", "3"], ["--sizes", "16", "--threads", "1", "--steps", "3",
                                   "--repeats", "1"],
              "factor reuse against the direct solve, the wind scene (docs/factor_reuse.md)"),
    "reuse_drape": ("benchmarks/bench_step.py",
                    ["--drape", "--sizes", "32", "64", "--steps", "10", "--repeats", "3"],
                    ["--drape", "--sizes", "8", "--steps", "2", "--repeats", "1"],
                    "factor reuse on the sphere drape (docs/factor_reuse.md)"),
    "newton": ("benchmarks/bench_step.py",
               ["--newton", "--sizes", "16", "32", "--threads", "1", "--newton-tols", "1e-4",
                "1e-6", "1e-8", "--newton-iterations", "200"],
               ["--newton", "--sizes", "8", "--threads", "1"],
               "the converged step against the linearized one (docs/accuracy.md)"),
    "bench_batch": ("benchmarks/bench_batch.py", [], ["--quick"], "batches (README)"),
    "bench_memory": ("benchmarks/bench_memory.py",
                     ["--sizes", "32", "64", "--every", "0", "10", "--refactor", "--repeats",
                      "3", "--large", "128"], ["--quick"], "memory of a rollout (README)"),
    "bench_overhead": ("benchmarks/bench_overhead.py", [], ["--quick"],
                       "the Python around the step (README)"),
    "fold": ("experiments/fold.py", ["--jobs", "2", "--samples", "15", "--cma-samples", "26"],
             ["--quick"], "the fold (docs/fold.md)"),
    "fold_half": ("experiments/fold.py",
                  ["--jobs", "2", "--resolution", "16", "--start", "half", "--optimizer", "adam",
                   "--backtrack", "--lr", "0.02", "--samples", "14", "--cma-samples", "39"],
                  ["--quick", "--start", "half", "--optimizer", "adam", "--backtrack",
                   "--methods", "ours", "cmaes"],
                  "the fold from the half-way start (docs/fold.md)"),
    "fold_half32": ("experiments/fold.py",
                    ["--jobs", "2", "--methods", "ours", "cmaes", "--start", "half",
                     "--optimizer", "adam", "--backtrack", "--lr", "0.02", "--samples", "14",
                     "--cma-samples", "39"],
                    ["--quick", "--start", "half", "--methods", "cmaes"],
                    "the 32x32 fold from the half-way start (docs/fold.md)"),
    "fold_seeds": ("experiments/fold.py",
                   ["--jobs", "2", "--seeds", "0", "1", "2", "3", "4", "--samples", "20",
                    "--cma-samples", "20"], ["--quick", "--jobs", "2", "--seeds", "0", "1"],
                   "the fold over five seeds, samples to 2% (docs/fold.md)"),
    "fold16": ("experiments/fold.py",
               ["--resolution", "16", "--samples", "12", "--cma-samples", "26", "--horizons",
                "150", "--horizon-samples", "5"], ["--quick", "--horizons", "30"],
               "the fold at 16x16 with a truncated gradient (docs/fold.md)"),
}


def command(name: str, quick: bool, out: Path) -> list[str]:
    script, full, reduced, _ = PARTS[name]
    return [sys.executable, str(ROOT / script), *(reduced if quick else full),
            "--out", str(out / name)]


def _children_cpu() -> float:
    """CPU seconds (user and system) of the finished subprocesses so far: with the wall time,
    what a part would take on an idle machine (one that runs on one core at a time)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_part(name: str, quick: bool, out: Path, log) -> dict:
    """Run one part; its record (the script and its arguments before ``--out OUT/name``, exit
    status, wall and CPU time, load average, JSON files, error tail)."""
    cmd = command(name, quick, out)
    folder = output_dir(out / name)
    log(f"[reproduce] {name}: {' '.join(cmd[1:])}")
    load = [round(v, 2) for v in os.getloadavg()]
    start, cpu = time.perf_counter(), _children_cpu()
    with open(folder / "stdout.txt", "w") as so, open(folder / "stderr.txt", "w") as se:
        rc = subprocess.run(cmd, cwd=ROOT, stdout=so, stderr=se).returncode
    wall, cpu = time.perf_counter() - start, _children_cpu() - cpu
    files = sorted(str(p.relative_to(out)) for p in folder.rglob("*.json"))
    record = {"command": [PARTS[name][0], *cmd[2:-2]], "returncode": rc, "wall_s": round(wall, 2),
              "cpu_s": round(cpu, 2), "load_average": load, "json": files,
              "ok": rc == 0 and bool(files)}
    if not record["ok"]:
        tail = (folder / "stderr.txt").read_text(errors="replace").strip().splitlines()[-5:]
        record["error"] = "\n".join(tail) or ("no JSON written" if rc == 0 else f"exit {rc}")
    log(f"[reproduce] {name}: {'ok' if record['ok'] else 'FAILED'} in {wall:.1f} s "
        f"({cpu:.1f} CPU s)")
    return record


def run(names: list[str], quick: bool, out: Path, log=print) -> dict:
    """Run the parts ``names`` into ``out``; write and return ``out/reproduce.json``."""
    report = {"machine": machine_info(), "quick": quick, "parts": {}, "failed": []}
    start = time.perf_counter()
    for name in names:
        report["parts"][name] = run_part(name, quick, out, log)
        if not report["parts"][name]["ok"]:
            report["failed"].append(name)
        report["wall_s"] = round(time.perf_counter() - start, 2)
        save_json(out / "reproduce.json", report)
    report["machine_after"] = {"load_average": machine_info()["load_average"]}
    save_json(out / "reproduce.json", report)
    return report


def update_docs(results: Path | None, root: Path = ROOT, log=print) -> list[str]:
    """Re-render every marked table of the documents; with ``results`` (a full run's folder)
    the run-computed tables' sources are replaced by that run's JSON first. Returns the
    documents that changed."""
    if results is not None:
        info = results / "reproduce.json"
        if not info.is_file():
            raise ValueError(f"{results} holds no reproduce.json")
        if json.loads(info.read_text())["quick"]:
            raise ValueError(f"{results} is a --quick run: its figures are not the documents'")
        for doc in doc_tables.documents(root):
            for b in doc_tables.blocks(doc.read_text(encoding="utf-8")):
                if b.name not in doc_tables.RENDERERS:
                    continue
                old = doc_tables.load_source(b.source, root)
                if doc_tables.is_table_file(old):  # its cells, from no run's JSON
                    continue
                new = doc_tables.source_from_results(b.name, old, results)
                if new is None:
                    log(f"[reproduce] {b.name}: not in {results}, kept")
                elif new != old:
                    save_json(root / b.source, new, indent=1)
                    log(f"[reproduce] {b.name}: {b.source} from {results}")
    changed = []
    for doc in doc_tables.documents(root):
        text = doc.read_text(encoding="utf-8")
        new = doc_tables.update_text(text, root)
        if new != text:
            doc.write_text(new, encoding="utf-8")
            changed.append(str(doc.relative_to(root)))
            log(f"[reproduce] rewrote the tables of {doc.relative_to(root)}")
    return changed


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="reproduce.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="each part in a reduced configuration (minutes in all)")
    p.add_argument("--only", nargs="+", metavar="NAME", default=None,
                   help=f"run only these parts: {', '.join(PARTS)}")
    p.add_argument("--out", type=Path, default=None,
                   help="results folder (default results/reproduce, or -quick)")
    p.add_argument("--list", action="store_true", help="print the parts and their commands")
    p.add_argument("--update-docs", action="store_true",
                   help="rewrite the documents' marked tables from their JSON, run nothing")
    p.add_argument("--from", dest="from_", type=Path, default=None, metavar="OUT",
                   help="with --update-docs: a full run's folder to take the JSON from")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.from_ is not None and not args.update_docs:
        p.error("--from needs --update-docs")
    if args.update_docs:
        if args.only or args.quick:
            p.error("--update-docs runs nothing: it takes neither --only nor --quick")
        try:
            update_docs(args.from_)
        except ValueError as e:
            p.error(str(e))
        return 0
    names = args.only or list(PARTS)
    unknown = [n for n in names if n not in PARTS]
    if unknown:
        p.error(f"unknown part(s) {', '.join(unknown)}; the parts: {', '.join(PARTS)}")
    if len(set(names)) != len(names):
        p.error("--only names a part twice")
    out = args.out or ROOT / "results" / ("reproduce-quick" if args.quick else "reproduce")
    if args.list:
        for n in names:
            print(f"{n}: {' '.join(command(n, args.quick, out)[1:])}  # {PARTS[n][3]}")
        return 0
    try:
        output_dir(out)
    except OSError as e:
        p.error(str(e))
    report = run(names, args.quick, out)
    print(f"[reproduce] {len(names) - len(report['failed'])} of {len(names)} parts ok in "
          f"{report['wall_s']:.0f} s; wrote {out / 'reproduce.json'}")
    if report["failed"]:
        print(f"[reproduce] failed: {', '.join(report['failed'])}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
