"""The figure tables of README.md and docs/*.md, rendered from JSON.

Every figure table in the documentation sits between two markers,

    <!-- table:NAME source=docs/FILE.json -->
    | ... the table ... |
    <!-- /table:NAME -->

and its text is a function of the JSON named by ``source``: :func:`render` gives it, and
:func:`update_text` rewrites every table of a document from its source. Two kinds of source:

* a run's own JSON, written by an experiment or benchmark script (fidelity, Table 2, accuracy
  against cost, memory, the fold, the throw over five seeds, resting contact): the table is
  computed from the run's results by a function of :data:`RENDERERS`;
* a table file (``docs/tables/*.json``, ``{"tables": {NAME: {"header", "rule", "rows"}}}``)
  holding the cells of tables whose run's JSON was not kept: the figures as measured (the
  document names the command beside each table).

Tables that hold no figures (option lists, file lists, scene descriptions) need no marker;
their header rows are listed in :data:`NON_FIGURE_HEADERS`.
"""

from __future__ import annotations

import json
import math
import re
import statistics
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN = re.compile(r"^<!-- table:(?P<name>[A-Za-z0-9_.-]+) source=(?P<source>\S+) -->$")
END = "<!-- /table:{name} -->"

# Header rows of the tables that hold no figures: they need no marker.
NON_FIGURE_HEADERS = frozenset({
    "| name | what it is |",
    "| layer | folder | knows about |",
    "| use | setting | why |",
    "| group | parameters | lr |",
    "| module | what it holds |",
    "| | |",
    "| value | rule |",
    "| key | unit | default | meaning; ArcSim compatibility |",
    "| script | a task's arguments | its result |",
    "| setting | value (stable-baselines3's name; RLlib's) |",
})


def documents(root: Path = ROOT) -> list[Path]:
    """README.md and docs/*.md (not the tutorials)."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


@dataclass
class Block:
    """One marked table: its name, its source (relative to the repository root) and the
    lines between its markers (``start`` and ``end`` index the marker lines)."""

    name: str
    source: str
    start: int
    end: int
    body: list[str]


def blocks(text: str) -> list[Block]:
    """The marked tables of a document, in order; a marker without its end, an end without
    its start, a name used twice or a marker inside another raise ``ValueError``."""
    lines = text.split("\n")
    found, names, open_block = [], set(), None
    for i, line in enumerate(lines):
        m = BEGIN.match(line.strip())
        if m:
            if open_block is not None:
                raise ValueError(f"line {i + 1}: table marker {m['name']!r} inside "
                                 f"{open_block[0]!r}")
            if m["name"] in names:
                raise ValueError(f"line {i + 1}: table name {m['name']!r} used twice")
            names.add(m["name"])
            open_block = (m["name"], m["source"], i)
        elif line.strip().startswith("<!-- /table:"):
            if open_block is None or line.strip() != END.format(name=open_block[0]):
                raise ValueError(f"line {i + 1}: {line.strip()} without its start")
            name, source, start = open_block
            found.append(Block(name, source, start, i, lines[start + 1:i]))
            open_block = None
    if open_block is not None:
        raise ValueError(f"table {open_block[0]!r} has no end marker")
    return found


def tables(text: str) -> list[tuple[int, list[str]]]:
    """Every Markdown table outside code fences: (index of its first line, its lines)."""
    lines, found, fence, i = text.split("\n"), [], False, 0
    while i < len(lines):
        if lines[i].lstrip().startswith("```"):
            fence = not fence
        if not fence and lines[i].startswith("|"):
            j = i
            while j < len(lines) and lines[j].startswith("|"):
                j += 1
            found.append((i, lines[i:j]))
            i = j
            continue
        i += 1
    return found


def unmarked_figure_tables(text: str) -> list[str]:
    """The header rows of the figure tables of a document that sit between no markers."""
    inside = set()
    for b in blocks(text):
        inside.update(range(b.start, b.end + 1))
    return [rows[0] for start, rows in tables(text)
            if start not in inside and rows[0].strip() not in NON_FIGURE_HEADERS]


# --- cells --------------------------------------------------------------------------------

def split_row(line: str) -> list[str]:
    """The cells of one table row (``|`` inside backticks or escaped as ``\\|`` is text)."""
    line = line.strip()
    if not (line.startswith("|") and line.endswith("|")):
        raise ValueError(f"not a table row: {line!r}")
    cells, cell, code, i = [], "", False, 1
    body = line[1:-1]
    for i, ch in enumerate(body):
        if ch == "`":
            code = not code
        if ch == "|" and not code and (i == 0 or body[i - 1] != "\\"):
            cells.append(cell)
            cell = ""
        else:
            cell += ch
    cells.append(cell)
    return [c.strip() for c in cells]


def join_row(cells: list[str]) -> str:
    """A table row of ``cells`` (an empty cell is one space)."""
    return "|" + "|".join(f" {c} " if c else " " for c in cells) + "|"


def render_cells(table: dict) -> list[str]:
    """A table file's table: its header, rule (the alignment row, as written) and rows."""
    return [join_row(table["header"]), table["rule"], *(join_row(r) for r in table["rows"])]


def table_from_lines(lines: list[str]) -> dict:
    """The table-file form of a Markdown table (its cells), checked to render back exactly."""
    table = {"header": split_row(lines[0]), "rule": lines[1],
             "rows": [split_row(line) for line in lines[2:]]}
    if render_cells(table) != lines:
        raise ValueError(f"table {lines[0]!r} does not render back to its text")
    return table


# --- tables computed from a run's JSON ----------------------------------------------------

def _mesh_size(mesh: str) -> int:
    """The cells along a side of a mesh label ``"NxN"``: the order of a table's rows."""
    return int(mesh.split("x")[0])


def _fold(data: dict) -> list[str]:
    """docs/fold.md's table: the one experiments/fold.py writes into its JSON."""
    return data["table"].strip().split("\n")


def _fold_seeds(data: dict) -> list[str]:
    """docs/fold.md's table over seeds: experiments/fold.py --seeds's JSON, per method the
    samples to the target per seed (a seed that did not get there: more than the budget), their
    median and range, and the best errors."""
    target, seeds = data["settings"]["stop_at"], data["settings"]["seeds"]
    lines = [f"| method | target % / budget | samples to the target, seeds "
             f"{seeds[0]}-{seeds[-1]} | median (min-max) | seeds within the budget | best error "
             "% (at the stop), per seed | median (min-max) | samples run | intersections |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m in data["methods"].values():
        runs = [m["seeds"][str(k)] for k in seeds]
        budget = m["budget"]
        reached = [r["samples_to_target"] for r in runs]
        med_text, span = _budget_spread(reached, budget)
        best = [r["best_error"] for r in runs]
        hits = sum(r["checks_intersected"] for r in runs)
        checks = sum(r["intersection_checks"] for r in runs)
        lines.append(
            f"| {m['label']} | {target:g} / {budget} | "
            f"{', '.join(str(h) if h is not None else f'>{budget}' for h in reached)} | "
            f"**{med_text}** ({span}) | "
            f"{sum(h is not None for h in reached)} of {len(seeds)} | "
            f"{', '.join(f'{b:.2f}' for b in best)} | "
            f"{_spread(best, lambda v: f'{v:.2f}')} | {sum(r['samples'] for r in runs)} | "
            f"{hits} of {checks} checks |")
    return lines


def _budget_spread(reached: list, budget: int) -> tuple[str, str]:
    """The median and the range of samples to a target over seeds (``None``: not reached
    within ``budget``, more than it), as ``("3", "2-5")``, ``(">20", "1->20")`` or
    ``(">20", ">20")``."""
    counted = [h if h is not None else budget + 1 for h in reached]
    med, lo, hi = statistics.median(counted), min(counted), max(counted)
    med_text = _samples(med) if med <= budget else f">{budget}"
    span = (f"{lo}-{hi}" if hi <= budget else f"{lo}->{budget}" if lo <= budget
            else f">{budget}")
    return med_text, span


def fold_seeds_source(data: dict) -> dict:
    """docs/fold.md's table over seeds: a finished full ``fold.py --seeds`` run's JSON."""
    s = data.get("settings", {})
    if s.get("seeds") is None or s.get("quick", True) or not data.get("complete"):
        raise ValueError("the fold's seeds table's source is a finished full run of "
                         "fold.py --seeds")
    return data


def _spread(values, fmt) -> str:
    """``median (min-max)`` of the values, each through ``fmt``."""
    return f"{fmt(statistics.median(values))} ({fmt(min(values))}-{fmt(max(values))})"


def _samples(v) -> str:
    return f"{v:g}"


def _error(v) -> str:
    return f"{v:.1f}"


def _seed_rows(run: dict, name: str, label: str, optimizer: str) -> list[str]:
    """The rows of one ``motion_control.py --seeds`` run (its JSON ``motion_control_seeds``)."""
    method = run["methods"][name]
    seeds = sorted(method["seeds"], key=int)
    budget = method["budget"]
    reached = [method["samples_to_target"][s] for s in seeds]
    best = [method["best_error"][s] for s in seeds]
    shown = [str(h) if h is not None else f">{budget}" for h in reached]
    med_text, span = _budget_spread(reached, budget)
    samples_run, wall = method["samples_run"], method["wall_time"]
    within = sum(h is not None for h in reached)
    return [f"| {label} | {optimizer} | {method['target']:g} / {budget} | {', '.join(shown)} | "
            f"**{med_text}** ({span}) | {within} of {len(seeds)} | "
            f"{', '.join(_error(b) for b in best)} | {_spread(best, _error)} | {samples_run} | "
            f"{wall:.0f} |"]


def _throw_seeds(data: dict) -> list[str]:
    """docs/motion_control.md's five-seed table: ours and ours + FC from their runs' JSON
    (``data["runs"]``), then the earlier method's rows kept as cells (``data["earlier"]``)."""
    lines = ["| method | optimizer | target % / budget | samples to the target, seeds 0-4 | "
             "median (min-max) | seeds within the budget | best error % (at the stop), "
             "seeds 0-4 | median (min-max) | samples run (all seeds) | wall s (all seeds) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for run, name, label in ((data["runs"]["ours"], "ours", "ours"),
                             (data["runs"]["ours_fc"], "ours_fc", "ours + FC")):
        lines += _seed_rows(run, name, label, run["settings"]["optimizer"].replace("_", " "))
    lines += [join_row(r) for r in data.get("earlier", [])]
    return lines


def throw_seeds_source(ours: dict, ours_fc: dict, earlier: list | None = None) -> dict:
    """The throw table's source from the two runs' ``motion_control_seeds.json``."""
    for run, name in ((ours, "ours"), (ours_fc, "ours_fc")):
        if name not in run.get("methods", {}) or run["settings"].get("seeds") is None:
            raise ValueError(f"not a --seeds run of {name}")
    return {"runs": {"ours": ours, "ours_fc": ours_fc}, "earlier": earlier or []}


def _scene(items: list[dict], scene: str) -> dict:
    try:
        return next(x for x in items if x["scene"] == scene)
    except StopIteration:
        raise ValueError(f"no scene {scene!r} in the accuracy study") from None


def _cost(scene: str):
    """docs/accuracy.md's accuracy-against-cost table of one scene, from
    experiments/accuracy_vs_cost.py's JSON: the settings by cost, the Pareto front marked."""
    def table(data: dict) -> list[str]:
        sc = _scene(data["forward"], scene)
        default = next(r for r in sc["settings"] if r["default"])["cost"]
        lines = ["| setting | E(X) % | final state % | s per simulated s | x the default's cost "
                 "| on the front |", "|---|---|---|---|---|---|"]
        for r in sorted(sc["settings"], key=lambda r: r["cost"]):
            front = "yes" if r["label"] in sc["pareto"] else ""
            lines.append(f"| {r['label']} | {100 * r['ex']:.2f} | {100 * r['final']:.2f} | "
                         f"{r['cost']:.3f} | {r['cost'] / default:.2f} | {front} |")
        return lines
    return table


def _backward(scene: str):
    """docs/accuracy.md's gradient table of one scene, from accuracy_vs_cost.py's JSON."""
    def table(data: dict) -> list[str]:
        g = _scene(data["gradients"], scene)
        lines = ["| backward | error against central FD | against the exact backward | "
                 "backward ms |", "|---|---|---|---|"]
        lines += [f"| {m['method']} | {m['error_vs_fd']:.2e} | {m['error_vs_exact']:.2e} | "
                  f"{1000 * m['backward_s']:.1f} |" for m in g["methods"]]
        return lines
    return table


def _stages(data: dict) -> list[str]:
    """docs/accuracy.md's stage table: the default step's ``stage_ms`` of each scene of
    accuracy_vs_cost.py (those of at least 0.005 ms by size; those that did not run)."""
    lines = ["| scene | ms per default step, by stage | stages that did not run |",
             "|---|---|---|"]
    for sc in data["forward"]:
        stages = next(r for r in sc["settings"] if r["default"])["stage_ms"]
        ran = sorted(((v, k) for k, v in stages.items() if f"{v:.2f}" != "0.00"), reverse=True)
        idle = [k for k, v in stages.items() if v == 0]
        lines.append(f"| {sc['scene']} | {', '.join(f'{k} {v:.2f}' for v, k in ran)} | "
                     f"{', '.join(idle)} |")
    return lines


FIDELITY_LABELS = {
    "paper model": "the paper's model",
    "direct stretching": "direct stretching stiffness (1)",
    "absolute bending angle": "bending table at the absolute angle (2)",
    "fresh geometry": "fresh geometry (3)",
    "thickness impacts": "thickness impact rule (7)",
    "no handle velocity term": "no handle velocity term (4)",
    "no friction": "no friction (5)",
    "no repulsion": "no repulsion (5)",
    "integrated wind": "integrated wind force (13)",
    "plain model": "plain model (defaults, no repulsion)",
    "initial nv velocities": "start from demo_wind.obj's nv (6)",
}


def _fidelity(data: dict) -> list[str]:
    """docs/arcsim_differences.md's ablation from experiments/fidelity.py's JSON: E(X) in % at
    frame 1 / over 1-25 / over 1-50 per sequence, and the mean over 1-50."""
    names = list(data["sequences"])
    lines = ["| variant | " + " | ".join(names) + " | mean 1-50 % |",
             "|---" * (len(names) + 2) + "|"]
    for v in data["sequences"][names[0]]:
        rows = [data["sequences"][n][v] for n in names]
        cells = [f"{100 * r['frame1']:.5f} / {100 * r['e_1_25']:.4f} / {100 * r['e_1_50']:.4f}"
                 for r in rows]
        mean = 100 * statistics.mean(r["e_1_50"] for r in rows)
        mean_text = f"{mean:.3g}" if mean >= 1 else f"{mean:.2g}"
        lines.append(f"| {FIDELITY_LABELS.get(v, v)} | " + " | ".join(cells)
                     + f" | {mean_text} |")
    return lines


def _resting_gradients(data: dict) -> list[str]:
    """docs/contact.md's gradients through resting contact from experiments/stress.py's JSON
    (``--perturb``): per damping and horizon the median [min, max] over the start and its
    perturbations with their spread (max - min over the median's size), and the free fall's
    gradient."""
    base = data["gradient_growth"]
    horizons = sorted({r["steps"] for r in base})
    dampings = sorted({r["damping"] for r in base})
    starts = 1 + len({r["seed"] for r in data.get("gradient_growth_perturbed", [])})
    lines = ["| damping (s) | " + " | ".join([f"{horizons[0]} steps", *map(str, horizons[1:])])
             + " |", "|---" * (len(horizons) + 1) + "|"]
    for damping in dampings:
        cells = []
        for steps in horizons:
            runs = [r["gradient"] for r in base + data.get("gradient_growth_perturbed", [])
                    if r["steps"] == steps and r["damping"] == damping]
            med, lo, hi = statistics.median(runs), min(runs), max(runs)
            cells.append(f"{med:#.3g} [{lo:#.3g}, {hi:#.3g}], spread {(hi - lo) / abs(med):.0e}"
                         if len(runs) > 1 else f"{med:#.3g}")
        label = "0 (the preset)" if damping == 0 else f"{damping:g}"
        lines.append(f"| {label}, {starts} starts | " + " | ".join(cells) + " |")
    free = {r["steps"]: r["gradient_collisions_off"] for r in base if r["damping"] == 0}
    lines.append("| collisions off (free fall) | "
                 + " | ".join(f"{free[h]:.2f}" for h in horizons) + " |")
    return lines


def _estimation(data: dict) -> list[str]:
    """A Table 2 table, mean (std) over fabrics: material_estimation.py's own formatter."""
    from diffcloth.estimation.experiment import format_table

    return format_table(data).split("\n")


def _estimation_per_fabric(first: str):
    """Table 2 per fabric (or sequence, the first column's name): each method's errors."""
    def table(data: dict) -> list[str]:
        from diffcloth.estimation.experiment import COLUMNS, HEADERS

        lines = [f"| {first} | method | " + " | ".join(HEADERS[1:]) + " |",
                 "|---" * (len(HEADERS) + 1) + "|"]
        for fabric in data["fabrics"]:
            for entry in fabric["methods"].values():
                cells = ["-" if entry.get(c) is None else f"{100 * entry[c]:.3g}"
                         for c in COLUMNS[1:]]
                lines.append(f"| {fabric['fabric']} | {entry['label']} | " + " | ".join(cells)
                             + " |")
        return lines
    return table


def _memory(data: dict) -> list[str]:
    """README's checkpointing table from benchmarks/bench_memory.py's JSON: the medians over
    its rounds, the ratios to the whole graph's (medians of each round's ratios)."""
    summary = {(s["mesh"], s["checkpoint_every"], s["keep_factors"]): s
               for s in data["summary"]}
    configs = ((10, True), (None, False), (10, False))
    lines = ["| 100 steps with backward | whole graph | `checkpoint_every=10` | "
             "`keep_factors=False` | both |", "|---|---|---|---|---|"]
    meshes = sorted({s["mesh"] for s in data["summary"]}, key=_mesh_size)
    for mesh in meshes:
        plain = summary.get((mesh, None, True))
        if plain is None:
            continue
        cells = [summary.get((mesh, *c)) for c in configs]
        lines.append(f"| {mesh} peak memory | {plain['peak_rss_mib']:.0f} MiB | " + " | ".join(
            f"{c['peak_rss_mib']:.0f} MiB (x{c['memory_over_plain']:.2g})" if c else ""
            for c in cells) + " |")
        lines.append(f"| {mesh} time, CPU time | {plain['total_s']:.2f} s, "
                     f"{plain['total_cpu_s']:.2f} s | " + " | ".join(
                         f"x{c['time_over_plain']:.2f}, x{c['cpu_time_over_plain']:.2f}"
                         if c else "" for c in cells) + " |")
    for mesh in meshes:
        if (mesh, None, True) in summary:
            continue
        rows = [r for r in data["rows"] if r["mesh"] == mesh]
        factor_gib = max(r["factor_mib_after_forward"] / r["factors_after_forward"]
                         for r in rows) * data["steps"] / 1024
        got = [summary.get((mesh, *c)) for c in configs]
        lines.append(join_row([f"{mesh} peak memory, time",
                               f"not run (factors alone {factor_gib:.1f} GiB)",
                               *(f"{c['peak_rss_mib']:.0f} MiB, {c['total_s']:.1f} s" if c
                                 else "" for c in got)]))
    return lines


def _reproduce_times(data: dict) -> list[str]:
    """README's table of a ``reproduce.py`` run's parts: wall and CPU seconds, the load."""
    lines = ["| part | arguments | wall s | CPU s | load average at its start | result |",
             "|---|---|---|---|---|---|"]
    for name, part in data["parts"].items():
        args = " ".join(part["command"][1:])
        args = f"`{args}`" if args else "(none)"
        lines.append(f"| {name} | {args} | {part['wall_s']:.1f} | {part['cpu_s']:.1f} | "
                     f"{part['load_average'][0]:.1f} | {'ok' if part['ok'] else 'failed'} |")
    parts = data["parts"].values()
    lines.append(f"| all | | {sum(p['wall_s'] for p in parts):.0f} | "
                 f"{sum(p['cpu_s'] for p in parts):.0f} | | {len(data['failed'])} failed |")
    return lines


def _peers(data: dict) -> list[str]:
    """The README's table of benchmarks/bench_peers.py: median ms per frame of each solver, the
    peer's substeps (x iterations) in brackets, "-" where it did not run or found no stable
    count; diffcloth's figure from the first run of each row."""
    solvers = ("diffcloth", "semi_implicit", "xpbd", "style3d", "vbd")
    scenes = {"hanging": "hanging, forward", "sphere": "sphere drape, forward",
              "gradient": "hanging, forward on the tape + backward"}
    cells: dict = {}
    for r in [*data["rows"], *data["gradient"]]:
        if r.get("median_ms") is None or r.get("stable") is False:
            continue
        ms = f"{r['median_ms']:.1f}"
        if r["solver"] != "diffcloth":
            ms += f" ({r['substeps']}" + (f"x{r['iterations']})" if r.get("iterations")
                                          else ")")
        cells.setdefault((r["scene"], r["mesh"]), {}).setdefault(r["solver"], ms)
    lines = ["| scene | mesh | diffcloth | semi-implicit | XPBD | Style3D | VBD |",
             "|---|---|---|---|---|---|---|"]
    order = list(scenes)
    for (scene, mesh), row in sorted(cells.items(), key=lambda c: (
            order.index(c[0][0]), _mesh_size(c[0][1]))):
        lines.append(join_row([scenes[scene], mesh, *(row.get(s, "–") for s in solvers)]))
    return lines


def _distributed(data: dict) -> list[str]:
    """docs/distributed.md's table: per run of benchmarks/bench_distributed.py (``runs``, each
    ``{"label": ..., "data": its JSON}``), the one process against the Ray cluster."""
    runs = data["runs"]
    head = [""]
    for r in runs:
        nodes = r["data"]["nodes"]
        head += [f"{r['label']}: one process (`--jobs 1`)",
                 f"{r['label']}: Ray, {nodes} nodes x {r['data']['cpus_per_node']} CPU"]
    names = list(runs[0]["data"]["one_process"]["sequence_seconds"])
    jobs = "each job's own time: " + ", ".join(names)
    rows = {k: [k] for k in ("wall time", "load average, before -> after", jobs,
                             "throughput ratio (one process / Ray)",
                             "overhead per task (node time)")}
    for r in runs:
        d = r["data"]
        one, ray = d["one_process"], d["ray"]
        rows["wall time"] += [f"{one['wall']:.0f} s", f"{ray['wall']:.0f} s"]
        rows["load average, before -> after"] += [
            f"{run['load_before'][0]:.1f} -> {run['load_after'][0]:.1f}" for run in (one, ray)]
        split = d.get("split_starts", False)  # a sequence's search, runs and scoring, summed

        def job(n, ray=ray, split=split):
            return sum(v for k, v in ray["job_seconds"].items() if k == f"sequence {n}"
                       or split and k.startswith(f"sequence {n} "))

        rows[jobs] += [
            ", ".join(f"{one['sequence_seconds'][n]:.0f}" for n in names) + " s (SGD)",
            ", ".join(f"{job(n):.0f}" for n in names)
            + (" s (its tasks, --split-starts)" if split else " s (whole job)")]
        rows["throughput ratio (one process / Ray)"] += ["", f"{d['throughput_ratio']:.2f}x"]
        rows["overhead per task (node time)"] += ["", f"{ray['overhead_per_task']:.3g} s"]
    return [join_row(head), "|" + "---|" * len(head), *(join_row(r) for r in rows.values())]


def _estimation_batch(data: dict) -> list[str]:
    """docs/material_estimation.md's batched-fit table: the rows of each
    benchmarks/bench_estimation_batch.py run in ``runs`` (its JSON as written)."""
    lines = ["| fit | threads | unbatched s (search) | batched s (search) | speedup | "
             "largest relative difference | load (1 min) |", "|" + "---|" * 7]
    for run in data["runs"]:
        fabrics = run["options"]["fabrics"]
        for r in run["rows"]:
            diff = r["max_relative_difference"]
            lines.append(join_row([
                f"{fabrics} fabric{'s' if fabrics > 1 else ''}, {r['sgd_runs']} SGD runs",
                str(r["threads"]), f"{r['unbatched_s']:.2f} ({r['unbatched_search_s']:.2f})",
                f"{r['batched_s']:.2f} ({r['batched_search_s']:.2f})", f"{r['speedup']:.2f}",
                "0" if diff == 0 else f"{diff:.1e}",
                f"{r['runs']['batched'][-1]['load_after'][0]:.1f}"]))
    return lines


def _bracket(p: dict | None, key: str, fmt: str, scale: float = 1.0, std: bool = False) -> str:
    """The paper's figure ``p[key]`` in brackets (its mean, or ``mean (std)``), ``[-]`` for a
    mesh the paper has no entry for."""
    if p is None:
        return "[-]"
    value = p[key]
    if isinstance(value, list):
        text = f"{value[0] * scale:{fmt}}" + (f" ({value[1] * scale:{fmt}})" if std else "")
    else:
        text = f"{value * scale:{fmt}}"
    return f"[{text}]"


def _table1_all(data: dict) -> list[str]:
    """README's Table 1 over all of a run's QPs, from experiments/ablation_pyramid.py's JSON:
    mean (std) sizes, mean ms per QP, the paper's figures in brackets."""
    lines = ["| mesh (steps) | KKT size | KKT ms | QR rank | QR ms | speedup | QPs |",
             "|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        p = data["paper"].get(r["mesh"])
        lines.append(join_row([
            f"{r['mesh']} ({r['steps']})",
            f"{r['baseline_size_mean']:.0f} ({r['baseline_size_std']:.0f}) "
            + _bracket(p, "baseline_size", ".0f"),
            f"{1e3 * r['baseline_time_mean']:.3g} " + _bracket(p, "baseline_s", ".0f", 1e3),
            f"{r['ours_size_mean']:.0f} ({r['ours_size_std']:.0f}) "
            + _bracket(p, "ours_size", ".0f"),
            f"{1e3 * r['ours_time_mean']:.3f} " + _bracket(p, "ours_s", ".0f", 1e3),
            f"{r['speedup']:.0f} " + _bracket(p, "speedup", ".0f"), str(r["qp_count"])]))
    return lines


def _table1_regime(data: dict) -> list[str]:
    """README's Table 1 over the QPs in the paper's regime (KKT size within 2x of the paper's
    mean), from the same JSON; a mesh without such QPs says so."""
    lines = ["| mesh | QPs | KKT size | QR rank | KKT ms | QR ms | speedup (best QR timing) | "
             "median, min per QP |", "|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        p = data["paper"].get(r["mesh"])
        if p is None:
            continue
        if not r.get("regime_qp_count"):
            lines.append(join_row([r["mesh"], "0", *([""] * 6)]))
            continue
        lines.append(join_row([
            r["mesh"], str(r["regime_qp_count"]),
            f"{r['regime_baseline_size_mean']:.0f} ({r['regime_baseline_size_std']:.0f}) "
            + _bracket(p, "baseline_size", ".0f", std=True),
            f"{r['regime_ours_size_mean']:.0f} ({r['regime_ours_size_std']:.0f}) "
            + _bracket(p, "ours_size", ".0f", std=True),
            f"{1e3 * r['regime_baseline_time_mean']:.3g} "
            + _bracket(p, "baseline_s", ".0f", 1e3),
            f"{1e3 * r['regime_ours_time_mean']:.3f} " + _bracket(p, "ours_s", ".0f", 1e3),
            f"{r['regime_speedup']:.0f} ({r['regime_speedup_best_of_replays']:.0f}) "
            + _bracket(p, "speedup", ".0f"),
            f"{r['regime_speedup_median_per_qp']:.0f}, {r['regime_speedup_min_per_qp']:.0f}"]))
    return lines


def _stability(data: dict) -> list[str]:
    """docs/accuracy.md's stability table: per run of experiments/stability.py (``runs``, each
    ``{"label": ..., "data": its JSON}``), its cells, failures and the worst figures."""
    lines = ["| | cells | failing | NaN or an error | failing without a named cause | "
             "largest unforced energy / start | penetrations | fallbacks |", "|" + "---|" * 8]
    for run in data["runs"]:
        d = run["data"]
        cells = [c for sweep in d["sweeps"] for c in sweep["cells"]]
        broken = [c for c in cells if not c["finite"] or c["error"]]
        kinds = sorted({(c["error"] or "NaN").split(": ", 1)[-1].split(" (")[0]
                        for c in broken})
        energy = max((c["energy_ratio"] for c in cells if c["unforced"] and c["finite"]),
                     default=float("nan"))
        lines.append(join_row([
            run["label"], str(len(cells)), str(len(d["failing"])),
            f"{len(broken)}" + (f" ({'; '.join(kinds)})" if kinds else ""),
            str(d["silent_failures"]), f"{energy:.1f}" if energy < 10 else f"{energy:.3g}",
            str(sum(c["intersections"] for c in cells)),
            str(sum(c["fallbacks"] for c in cells))]))
    return lines


def stability_source(data: dict, old: dict) -> dict:
    """The stability table's new source: a full run of experiments/stability.py with the
    default wind in place of the old source's run of the same wind force."""
    if data.get("quick") or "sweeps" not in data:
        raise ValueError("not a full run of experiments/stability.py")
    force = data.get("wind_force", "integrated")
    runs = [r if r["data"].get("wind_force", "integrated") != force else {**r, "data": data}
            for r in old["runs"]]
    return {**old, "runs": runs}


def _solver_rows(data: dict) -> list[tuple[str, dict, dict]]:
    """(mesh, direct row, reuse row) of a benchmarks/bench_step.py run on 1 thread."""
    rows = {(r["mesh"], r["solver"]): r for r in data["rows"]
            if r.get("threads", data.get("threads", 1)) == 1}
    meshes = sorted({m for m, _ in rows}, key=_mesh_size)
    return [(m, rows[m, "direct"], rows[m, "reuse"]) for m in meshes
            if (m, "direct") in rows and (m, "reuse") in rows]


def _ms_pair(r: dict) -> str:
    return f"{1e3 * r['forward_s']:.3g} / {1e3 * r['backward_s']:.3g}"


def _ratio_pair(d: dict, r: dict) -> str:
    return f"{r['forward_s'] / d['forward_s']:.2f}x / {r['backward_s'] / d['backward_s']:.2f}x"


def _reuse_wind(data: dict) -> list[str]:
    """docs/factor_reuse.md's wind-scene table from benchmarks/bench_step.py's JSON (both
    solvers, 1 thread): ms per step, the ratios, the reuse's factorizations and iterations."""
    lines = ["| mesh | direct forward / backward | reuse forward / backward | "
             "reuse / direct, forward / backward | factorizations per step (reuse) | "
             "CG iterations per attempt |", "|" + "---|" * 6]
    for mesh, d, r in _solver_rows(data):
        lines.append(join_row([mesh, _ms_pair(d), _ms_pair(r), _ratio_pair(d, r),
                               f"{r['forward_factorizations_per_step']:.2f}",
                               f"{r['forward_cg_per_solve']:.3g}"]))
    return lines


def _reuse_drape(data: dict) -> list[str]:
    """docs/factor_reuse.md's sphere-drape table from ``bench_step.py --drape``'s JSON."""
    lines = ["| mesh | direct forward / backward ms | reuse forward / backward ms | "
             "reuse / direct | factorizations per step, forward / backward: direct, reuse |",
             "|" + "---|" * 5]
    for mesh, d, r in _solver_rows(data):
        counts = ", ".join(f"{x['forward_factorizations_per_step']:.1f} / "
                           f"{x['backward_factorizations_per_step']:.1f}" for x in (d, r))
        lines.append(join_row([mesh, _ms_pair(d), _ms_pair(r), _ratio_pair(d, r), counts]))
    return lines


def _builds(data: dict) -> list[str]:
    """benchmarks/bench_builds.py's table: per mesh, the baseline build's and this build's
    median forward and backward ms per step, and their ratio with its range over the rounds."""
    def ratio(r: dict, part: str) -> str:
        low, high = min(r[f"{part}_ratios"]), max(r[f"{part}_ratios"])
        return f"**{r[f'{part}_ratio']:.2f}x** ({low:.2f}-{high:.2f})"

    def ms(r: dict, part: str) -> str:  # three significant digits, trailing zeros kept
        def one(x: float) -> str:
            return f"{x:.{max(0, 2 - math.floor(math.log10(x)))}f}"
        return f"{one(1e3 * r[f'baseline_{part}_s'])} / {one(1e3 * r[f'current_{part}_s'])}"

    builds = f"{data['baseline_commit']} / {data['current_commit']}"
    lines = [f"| mesh | forward ms, {builds} | forward ratio (rounds) | backward ms, {builds} | "
             "backward ratio (rounds) |", "|" + "---|" * 5]
    for r in data["rows"]:
        lines.append(join_row([r["mesh"], ms(r, "forward"), ratio(r, "forward"),
                               ms(r, "backward"), ratio(r, "backward")]))
    return lines


def _figures(data: dict, table: str) -> dict:
    """The cases of ``table`` that the tests kept (experiments/test_figures.py's JSON)."""
    try:
        return data["figures"][table]
    except KeyError:
        raise ValueError(f"the tests' figures hold no table {table!r}") from None


def _both(a: float, b: float, fmt: str) -> str:
    """``a / b``, or one figure where both print the same."""
    x, y = f"{a:{fmt}}", f"{b:{fmt}}"
    return x if x == y else f"{x} / {y}"


def _friction(data: dict) -> list[str]:
    """docs/contact.md's friction table from the figures of tests/test_friction.py."""
    f = _figures(data, "friction-tests")
    slopes = {k: v for k, v in f.items() if k.startswith("slope ")}
    steep = [v for v in slopes.values() if abs(v["tan_over_mu"] - 2.0) < 1e-9]
    hold = {k.split()[1]: v for k, v in f.items() if k.startswith("hold ")}
    low, high = (min(v["low"] for k, v in f.items() if k.startswith("threshold ")),
                 max(v["high"] for k, v in f.items() if k.startswith("threshold ")))
    drop, below = f["friction drop"], f["pull 0.9 0.01"]
    pulls = [f["pull 1.1 0.01"], f["pull 1.1 0.005"]]
    drag = {m: max(abs(v["pull_over_coulomb"] / v["expected_over_coulomb"] - 1)
                   for k, v in f.items() if k.startswith(f"drag {m} "))
            for m in ("implicit", "arcsim")}
    e = f["energy"]
    grads = {k.removeprefix("gradient "): v["error"] for k, v in f.items()
             if k.startswith("gradient ")}
    a, b = slopes["slope 0.3 30.00 0.01"], slopes["slope 0.3 30.00 0.005"]
    rows = [
        (f"slope from rest, mu 0.3 at 30 degrees (tan / mu {a['tan_over_mu']:.2f}), dt 0.01 "
         "and 0.005",
         "speed at steps 1, 2, 5: " + ", ".join(f"{x:.6f}" for x in a["speeds"])
         + " m/s, against `g (sin - mu cos) t` " + ", ".join(f"{x:.6f}" for x in a["expected"])
         + f"; largest relative error over {a['seconds']:g} s {a['error']:.1e} / "
         f"{b['error']:.1e}"),
        ("the same at tan / mu 2.00, mu 0.3 and 0.6", ", ".join(f"{v['error']:.1e}"
                                                               for v in steep)),
        (f"slope at mu 0.8 (tan / mu {hold['0.8']['tan_over_mu']:.2f}), 1 s",
         f"speed {hold['0.8']['speed']:.2e} m/s (the creep `dt g sin / K` "
         f"{hold['0.8']['creep']:.1e}), acceleration {hold['0.8']['acceleration']:+.1e} m/s^2"),
        ("slope just below the angle (tan / mu 0.95), mu 0.3 / 0.6",
         f"{hold['0.3']['speed']:.2e} / {hold['0.6']['speed']:.2e} m/s after 1 s, acceleration "
         f"{hold['0.3']['acceleration']:+.1e} / {hold['0.6']['acceleration']:+.1e} m/s^2"),
        ("stick/slip threshold, mu 0.3 and 0.6, both contact models",
         f"tan(theta) / mu in [{low:.4f}, {high:.4f}]"),
        ("friction dropped from 0.8 to 0.3 on 30 degrees after settling",
         f"{drop['speeds'][0]:.5f}, {drop['speeds'][1]:.5f} m/s after 1, 2 steps against "
         f"{drop['expected'][0]:.5f}, {drop['expected'][1]:.5f} ({drop['error']:.1e} over 5 "
         "steps)"),
        ("uniform pull 1.1 mu M g, dt 0.01 / 0.005",
         f"acceleration {pulls[0]['error']:+.1e} / {pulls[1]['error']:+.1e} from "
         f"`(F - mu M g) / M`, first step {pulls[0]['first_step_error']:+.1e} / "
         f"{pulls[1]['first_step_error']:+.1e}"),
        ("uniform pull 0.9 mu M g, 1 s",
         f"speed {below['speed']:.2e} m/s, acceleration {below['acceleration']:+.1e} m/s^2"),
        ("handle dragging the cloth at 0.01-1 m/s",
         f"pull = mu M g to {drag['implicit']:.0e} (ArcSim's cap: `M v / dt` below `mu g dt`,"
         f" to {drag['arcsim']:.0e})"),
        ("energy, sliding at tan / mu 2, 1 s",
         f"largest change in a step {e['largest_step_change']:+.1e} J; the loss "
         f"{e['loss']:.4e} J is Coulomb's work {e['coulomb_work']:.4e} J plus implicit Euler's"
         f" own {e['euler_loss']:.1e} J, to {e['error']:+.0e}"),
        ("gradient through 50 sliding steps, against central differences (Richardson)",
         ", ".join(f"{k} {v:.0e}" for k, v in grads.items())),
    ]
    return ["| test | result |", "|---|---|", *(join_row(list(r)) for r in rows)]


def _continuity(data: dict) -> list[str]:
    """docs/contact.md's table of the response to perturbations of the landing's start, from
    the figures of tests/test_contact_continuity.py."""
    f = _figures(data, "contact-continuity")
    on, off = f["perturbation self True"], f["perturbation self False"]
    step = _both(on["first_contact_step"], off["first_contact_step"], "d")
    rows = [
        ("1e-12 m perturbation of every initial position, self-collision on / off",
         f"{_both(on['tiny_at_first_contact'], off['tiny_at_first_contact'], '.2e')} m at the "
         f"first contact step (step {step}), {_both(on['tiny_after'], off['tiny_after'], '.2e')}"
         f" m after {on['steps']} steps, at most "
         f"{_both(on['tiny_largest'], off['tiny_largest'], '.2e')} m at any step"),
        ("1e-10 m perturbation, self-collision on / off",
         f"at most {_both(on['small_largest'], off['small_largest'], '.2e')} m over "
         f"{on['steps']} steps ("
         f"{_both(on['small_largest'] / 1e-10, off['small_largest'] / 1e-10, '.0f')} times the"
         " perturbation)"),
        ("every face's winding reversed",
         f"at most {f['winding']['largest']:.2e} m from the original over "
         f"{f['winding']['steps']} steps"),
        ("landing on a second cloth resting on the box, 1e-10 m",
         f"at most {f['on a cloth']['largest']:.2e} m over {f['on a cloth']['steps']} steps"),
        ('ArcSim\'s pairs and linearized contact (`proximity_pairs="arcsim"`, '
         '`contact="linearized"`), 1e-12 m',
         f"{f['arcsim rules']['at_first_contact']:.2e} m at the first contact step"),
    ]
    return ["| case | result |", "|---|---|", *(join_row(list(r)) for r in rows)]


STRESS_LABELS = {
    "pyramid 32x32": "pyramid 32x32, thicken 2, dropped 0.15 m",
    "stacked on box": "two cloths stacked on a box",
    "wall 20 m/s": "thrown edge-on into a wall, 20 m/s",
    "box 50 m/s": "thrown onto a box, 50 m/s",
    "twist": "twisted by two handles, opposite ways",
    "thickness 0.0001": "thickness 1e-4, released 5 cm above a box",
    "thickness 0.001": "thickness 1e-3",
    "thickness 0.01": "thickness 1e-2",
    "thickness 0.1": "thickness 1e-1",
}


def _stress_scenes(data: dict) -> list[str]:
    """docs/contact.md's stress-scene table from experiments/stress.py's JSON (its scenes)."""
    if not data.get("scenes"):
        raise ValueError("the stress run holds no scenes")
    lines = ["| scene | steps | intersections | max speed / limit (m/s) | fallbacks | "
             "bounded zones | bounded velocities | impacts per step (max) |", "|" + "---|" * 8]
    for r in data["scenes"]:
        lines.append(join_row([
            STRESS_LABELS.get(r["scene"], r["scene"]), str(r["steps"]), str(r["intersections"]),
            f"{r['max_speed']:.2f} / {r['speed_limit']:.2f}", str(r["fallbacks"]),
            str(r["bounded_zones"]), str(r["velocity_bounded"]),
            f"{r['impacts_mean']:.0f} ({r['impacts_max']})"]))
    return lines


def _newton(data: dict) -> list[str]:
    """docs/accuracy.md's converged-step table from ``bench_step.py --newton``'s JSON: each
    mesh's linearized step, then the converged one at each tolerance."""
    lines = ["| cloth | setting | ms per step | iterations per step (mean / max) | "
             "residual reached (max) |", "|" + "---|" * 5]
    for r in data["rows"]:
        if r["setting"] == "linearized":
            setting, residual = "linearized (default)", "-"
        else:
            tol = f"{r['newton_tol']:.0e}".replace("e-0", "e-")
            setting = f"Newton, tol {tol}, at most {r['newton_iterations']}"
            residual = f"{r['largest_residual']:.2g}"
        lines.append(join_row([r["mesh"], setting, f"{r['mean_ms']:.3g}",
                               f"{r['iterations_mean']:.3g} / {r['iterations_max']}",
                               residual]))
    return lines


def table1_source(data: dict) -> dict:
    """The committed source of README's Table 1: the run's JSON without its per-QP lists."""
    if "rows" not in data or "paper" not in data:
        raise ValueError("not experiments/ablation_pyramid.py's JSON")
    if data.get("partial") or data.get("quick") or data.get("scene") != "paper":
        raise ValueError("Table 1's source is a finished full run on the paper's scene")
    rows = [{k: v for k, v in r.items() if not isinstance(v, list) or k.startswith("regime_")
             or k == "step_speedup_vs_paper"} for r in data["rows"]]
    return {**data, "rows": rows}


def ppo_rllib_source(data: dict, beside: list | None = None) -> dict:
    """docs/motion_control.md's PPO table's source: a finished full run of
    ``motion_control.py --methods ppo_rllib`` (its JSON), its learning curve replaced by the
    counts the table reads (the episodes in the basket; the best so far every 500 episodes),
    and ``beside``, the rows of the other PPO run kept as cells."""
    methods = data.get("methods", {})
    if "ppo_rllib" not in methods or data.get("settings", {}).get("quick", True):
        raise ValueError("the RLlib PPO table's source is a full run of --methods ppo_rllib")
    run = dict(methods["ppo_rllib"])
    curve = run.pop("curve")
    run["in_basket"] = sum(1 for r in curve if r["error"] < 50)
    run["best_every_500"] = [{k: r[k] for k in ("sample", "best", "wall")}
                             for r in curve if r["sample"] % 500 == 0]
    return {"settings": data["settings"], "machine": data["machine"],
            "memory": data["memory"], "paper": data["paper"], "methods": {"ppo_rllib": run},
            "beside": beside or []}


def _ppo_rllib(data: dict) -> list[str]:
    """docs/motion_control.md's PPO table (:func:`ppo_rllib_source`'s JSON): the RLlib run,
    then the rows kept beside it."""
    r = data["methods"]["ppo_rllib"]
    paper = data["paper"]["ppo"]
    label = f"PPO on RLlib {r['ray_version']}"
    if r.get("resumed_at"):
        label += f" (resumed at episode {r['resumed_at']})"
    first = "-" if r["first_in_basket"] is None else r["first_in_basket"]
    return [
        "| method | best error % | episodes to it (of all) | first in the basket | episodes "
        "in the basket | wall s | s per episode | s/step fwd | env runners | fallback steps "
        "/ bounded zones | intersections: most; checks that found any | paper error % / "
        "episodes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        f"| {label} | **{r['best_error']:.1f}** | {r['samples_to_best']} (of "
        f"{r['samples']:,}) | {first} | {r['in_basket']} | {r['wall_time']:.0f} | "
        f"{r['wall_time'] / r['samples']:.2f} | {r['seconds_per_step_forward']:.2e} | "
        f"{r['env_runners']} | {r['fallback_steps']} / {r['bounded_zones']} | "
        f"{r['intersections_max']}; {r['checks_intersected']} of {r['intersection_checks']:,} "
        f"| {paper['error']} / {paper['samples']:,} |",
        *(join_row(r) for r in data.get("beside", [])),
    ]


# name: (render, result files of a reproduce run it is made of, relative to its folder)
RENDERERS = {
    "fold": (_fold, ("fold/fold.json",)),
    "fold-half": (_fold, ("fold_half/fold.json",)),
    "fold-16": (_fold, ("fold16/fold.json",)),
    "fold-16-earlier": (_fold, ()),
    "fold-half-32": (_fold, ("fold_half32/fold.json",)),
    "fold-seeds": (_fold_seeds, ("fold_seeds/fold_seeds.json",)),
    "bench_peers": (_peers, ()),
    "bench-builds": (_builds, ()),
    "bench-builds-drape": (_builds, ()),
    "distributed-runs": (_distributed, ()),
    "estimation-batch": (_estimation_batch, ()),
    "damping-sweep": (_resting_gradients, ("stress/stress.json",)),
    "fidelity-ablation": (_fidelity, ("fidelity/fidelity.json",)),
    "reproduce-quick": (_reproduce_times, ()),
    "reproduce-full": (_reproduce_times, ("reproduce.json",)),
    "stage-times": (_stages, ("accuracy/accuracy_vs_cost.json",)),
    "memory-checkpointing": (_memory, ("bench_memory/bench_memory.json",)),
    "table2-fabrics": (_estimation, ("table2/material_estimation.json",)),
    "table2-per-fabric": (_estimation_per_fabric("fabric"),
                          ("table2/material_estimation.json",)),
    "table2-reference": (_estimation,
                         ("table2_reference/material_estimation_reference.json",)),
    "table2-reference-sequences": (_estimation_per_fabric("sequence"), (
        "table2_reference/material_estimation_reference.json",)),
    **{f"cost-{sc}": (_cost(sc), ("accuracy/accuracy_vs_cost.json",))
       for sc in ("wind", "sphere", "pyramid")},
    **{f"backward-{sc}": (_backward(sc), ("accuracy/accuracy_vs_cost.json",))
       for sc in ("wind", "sphere", "pyramid")},
    "reuse-wind": (_reuse_wind, ("reuse/bench_step.json",)),
    "reuse-drape": (_reuse_drape, ("reuse_drape/bench_step_drape.json",)),
    "friction-tests": (_friction, ("test_figures/test_figures.json",)),
    "contact-continuity": (_continuity, ("test_figures/test_figures.json",)),
    "stress-scenes": (_stress_scenes, ("stress/stress.json",)),
    "newton-convergence": (_newton, ("newton/bench_step_newton.json",)),
    "stability-sweeps": (_stability, ("stability/stability.json",)),
    "table1-all-qps": (_table1_all, ("table1/ablation.json",)),
    "table1-paper-regime": (_table1_regime, ("table1/ablation.json",)),
    "throw-seeds": (_throw_seeds, ("table3_seeds_ours/motion_control_seeds.json",
                                   "table3_seeds_fc/motion_control_seeds.json")),
    "ppo-rllib": (_ppo_rllib, ("ppo_rllib/motion_control.json",)),
}


# name: how a table's new source is made from its result files' JSON (``runs``, in the order
# of RENDERERS) and its old source; a table not named here takes its first file as it is.
SOURCES = {
    "throw-seeds": lambda runs, old: throw_seeds_source(*runs, earlier=old.get("earlier")),
    "table1-all-qps": lambda runs, _old: table1_source(runs[0]),
    "table1-paper-regime": lambda runs, _old: table1_source(runs[0]),
    "stability-sweeps": lambda runs, old: stability_source(runs[0], old),
    "ppo-rllib": lambda runs, old: ppo_rllib_source(runs[0], beside=old.get("beside")),
    "fold-seeds": lambda runs, _old: fold_seeds_source(runs[0]),
    "reproduce-full": lambda runs, _old: full_run_source(runs[0]),
}


def full_run_source(run: dict) -> dict | None:
    """The full run's table's source from a run's ``reproduce.json``: the run itself when every
    one of its parts finished ok (None, the table kept, for a record without parts or with a
    failed one)."""
    parts = run.get("parts") or {}
    if not parts or run.get("failed") or not all(p.get("ok") for p in parts.values()):
        return None
    return run


def render(name: str, data: dict) -> list[str]:
    """The lines of table ``name`` from its source's JSON ``data``."""
    if is_table_file(data):
        if name not in data["tables"]:
            raise ValueError(f"table {name!r}: its source holds no table of that name")
        return render_cells(data["tables"][name])
    if name not in RENDERERS:
        raise ValueError(f"table {name!r}: its source holds no table of that name")
    return RENDERERS[name][0](data)


def is_table_file(data: dict) -> bool:
    """Whether ``data`` is a table file (cells), not a run's JSON."""
    return isinstance(data, dict) and isinstance(data.get("tables"), dict)


def load_source(source: str, root: Path = ROOT) -> dict:
    path = root / source
    if not path.is_file():
        raise ValueError(f"table source {source} does not exist")
    return json.loads(path.read_text(encoding="utf-8"))


def update_text(text: str, root: Path = ROOT) -> str:
    """``text`` with every marked table rendered from its source."""
    lines = text.split("\n")
    for b in reversed(blocks(text)):
        lines[b.start + 1:b.end] = render(b.name, load_source(b.source, root))
    return "\n".join(lines)


def source_from_results(name: str, source: dict, results: Path) -> dict | None:
    """Table ``name``'s new source from a reproduce run's folder ``results``: its result files
    read from there (the earlier rows of the throw kept from ``source``); None when the run
    did not make them (a run of some parts)."""
    files = [results / f for f in RENDERERS[name][1]]
    if not files or not all(f.is_file() for f in files):
        return None
    runs = [json.loads(f.read_text(encoding="utf-8")) for f in files]
    return SOURCES.get(name, lambda runs, _old: runs[0])(runs, source)
