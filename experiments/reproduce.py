"""Rerun the experiments and benchmarks that README.md and docs/ quote, into one folder.

Each part is one script run as a subprocess with its own results folder
(``OUT/<part>/``, its JSON there); a part that fails is reported and the others still run.
``OUT/reproduce.json`` records the machine, the commit, each part's command, exit status,
wall time and JSON files. ``--quick`` runs each part in a reduced configuration (the
pipeline, not the documented figures); ``--only NAME ...`` runs some parts.

``--resume`` continues a run in ``OUT`` (a full run takes hours): the parts that finished
keep their records, the others run again, and a part whose script can continue (``--resume``
of its own: the estimation, the throw over seeds, PPO on RLlib, accuracy against cost, the
fold over seeds) continues from what it saved. While a part runs, its record is saved every
minute, so a run that is killed keeps the time it spent; each part's record sums its attempts
(``attempts``, ``wall_s``, ``cpu_s``, each attempt's commit), and ``parts_wall_s`` is the run's
wall time over all of them.

``--update-docs`` rewrites every marked figure table of README.md and docs/*.md from its
source JSON (experiments/doc_tables.py); with ``--from OUT`` the tables computed from a run
(the fold, the throw over five seeds) take their JSON from that run's folder first, which is
copied to the committed source.

    python experiments/reproduce.py --quick --out results/reproduce-quick
    python experiments/reproduce.py --only fidelity table3_seeds_ours table3_seeds_fc
    python experiments/reproduce.py --resume            # after an interruption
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
    "bench_regions": ("benchmarks/bench_regions.py", [], ["--quick"],
                      "CHOLMOD's OpenMP regions (docs/factor_reuse.md)"),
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


# the parts whose script continues an interrupted run of the same command (its --resume)
RESUMABLE = frozenset({"table2", "table2_reference", "table3_seeds_ours", "table3_seeds_fc",
                       "ppo_rllib", "accuracy", "fold_seeds"})

# seconds between the saves of a running part's record
HEARTBEAT_S = 60.0


def command(name: str, quick: bool, out: Path, resume: bool = False) -> list[str]:
    """The part's command line; ``resume``: with its script's own ``--resume``."""
    script, full, reduced, _ = PARTS[name]
    return [sys.executable, str(ROOT / script), *(reduced if quick else full),
            *(["--resume"] if resume else []), "--out", str(out / name)]


def _children_cpu() -> float:
    """CPU seconds (user and system) of the finished subprocesses so far: with the wall time,
    what a part would take on an idle machine (one that runs on one core at a time)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_part(name: str, quick: bool, out: Path, log, earlier: dict | None = None,
             save=lambda record: None) -> dict:
    """Run one part; its record (the script and its arguments before ``--out OUT/name``, exit
    status, wall and CPU time, load average, JSON files, error tail). ``earlier``: the part's
    record from an interrupted or failed attempt (``--resume``), whose times and attempts the
    new record adds to; a part in :data:`RESUMABLE` then continues with its own ``--resume``.
    ``save(record)`` is called with the record so far every :data:`HEARTBEAT_S` seconds."""
    resume = earlier is not None and name in RESUMABLE
    cmd = command(name, quick, out, resume)
    folder = output_dir(out / name)
    log(f"[reproduce] {name}: {' '.join(cmd[1:])}")
    load = [round(v, 2) for v in os.getloadavg()]
    before = earlier or {}
    attempts = [*before.get("attempts", []), {"commit": machine_info()["commit"],
                                              "resumed": resume, "wall_s": 0.0}]
    record = {"command": [PARTS[name][0], *cmd[2:-2]], "returncode": None,
              "wall_s": before.get("wall_s", 0.0), "cpu_s": before.get("cpu_s", 0.0),
              "load_average": load, "json": [], "ok": False, "running": True,
              "attempts": attempts}
    start, cpu = time.perf_counter(), _children_cpu()
    mode = "a" if resume else "w"
    with open(folder / "stdout.txt", mode) as so, open(folder / "stderr.txt", mode) as se:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=so, stderr=se)
        while True:
            try:
                rc = proc.wait(timeout=HEARTBEAT_S)
                break
            except subprocess.TimeoutExpired:
                attempts[-1]["wall_s"] = round(time.perf_counter() - start, 2)
                record["wall_s"] = round(before.get("wall_s", 0.0) + attempts[-1]["wall_s"], 2)
                save(record)
            except BaseException:
                proc.kill()
                proc.wait()
                raise
    wall, cpu = time.perf_counter() - start, _children_cpu() - cpu
    attempts[-1].update(wall_s=round(wall, 2), cpu_s=round(cpu, 2), returncode=rc)
    files = sorted(str(p.relative_to(out)) for p in folder.rglob("*.json"))
    record.update(returncode=rc, wall_s=round(before.get("wall_s", 0.0) + wall, 2),
                  cpu_s=round(before.get("cpu_s", 0.0) + cpu, 2), json=files,
                  ok=rc == 0 and bool(files))
    del record["running"]
    if not record["ok"]:
        tail = (folder / "stderr.txt").read_text(errors="replace").strip().splitlines()[-5:]
        record["error"] = "\n".join(tail) or ("no JSON written" if rc == 0 else f"exit {rc}")
    log(f"[reproduce] {name}: {'ok' if record['ok'] else 'FAILED'} in {wall:.1f} s "
        f"({cpu:.1f} CPU s)")
    return record


def _earlier_run(out: Path, quick: bool) -> dict:
    """``--resume``: the parts' records of the run in ``out`` (``ValueError`` when it is of the
    other kind, quick or full, or unreadable); ``{}`` when there is none."""
    path = out / "reproduce.json"
    if not path.is_file():
        return {}
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--resume: cannot read {path}: {e}") from None
    if not isinstance(report, dict) or not isinstance(report.get("parts"), dict):
        raise ValueError(f"--resume: {path} is not a reproduce.json")
    if bool(report.get("quick")) != quick:
        kind = "--quick" if report.get("quick") else "full"
        raise ValueError(f"--resume: {path} is a {kind} run; resume it with"
                         f"{'' if report.get('quick') else 'out'} --quick")
    return report["parts"]


def run(names: list[str], quick: bool, out: Path, log=print, resume: bool = False) -> dict:
    """Run the parts ``names`` into ``out``; write and return ``out/reproduce.json``. With
    ``resume``, the parts that finished in the run already in ``out`` are kept (``"kept"``)
    and the others run again, adding to their earlier attempts."""
    earlier = _earlier_run(out, quick) if resume else {}
    report = {"machine": machine_info(), "quick": quick, "parts": {}, "failed": []}
    start = time.perf_counter()

    def save():
        report["wall_s"] = round(time.perf_counter() - start, 2)
        report["parts_wall_s"] = round(sum(r.get("wall_s", 0.0)
                                           for r in report["parts"].values()), 2)
        save_json(out / "reproduce.json", report)

    for name, record in earlier.items():  # parts of the earlier run not named now stay
        if name not in names:
            report["parts"][name] = record
    for name in names:
        before = earlier.get(name)
        if before is not None and before.get("ok"):
            report["parts"][name] = {**before, "kept": True}
            log(f"[reproduce] {name}: kept (finished in {before.get('wall_s', 0):.0f} s)")
            save()
            continue

        def heartbeat(record, name=name):
            report["parts"][name] = record
            save()

        report["parts"][name] = run_part(name, quick, out, log, before, heartbeat)
        if not report["parts"][name]["ok"]:
            report["failed"].append(name)
        save()
    report["machine_after"] = {"load_average": machine_info()["load_average"]}
    save()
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
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out: keep the finished parts, run the others "
                        "(the resumable ones from what they saved)")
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
        if args.only or args.quick or args.resume:
            p.error("--update-docs runs nothing: it takes neither --only, --quick nor --resume")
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
    try:
        report = run(names, args.quick, out, resume=args.resume)
    except ValueError as e:
        p.error(str(e))
    print(f"[reproduce] {len(names) - len(report['failed'])} of {len(names)} parts ok in "
          f"{report['wall_s']:.0f} s ({report['parts_wall_s']:.0f} s over all attempts); "
          f"wrote {out / 'reproduce.json'}")
    if report["failed"]:
        print(f"[reproduce] failed: {', '.join(report['failed'])}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
