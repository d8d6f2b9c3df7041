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

def _fold(data: dict) -> list[str]:
    """docs/fold.md's table: the one experiments/fold.py writes into its JSON."""
    return data["table"].strip().split("\n")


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
    counted = [h if h is not None else budget + 1 for h in reached]
    med = statistics.median(counted)
    med_text = _samples(med) if med <= budget else f">{budget}"
    lo, hi = min(counted), max(counted)
    span = f"{lo}-{hi}" if hi <= budget else f"{lo}->{budget}"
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
    meshes = sorted({s["mesh"] for s in data["summary"]}, key=lambda m: int(m.split("x")[0]))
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
        lines.append(f"| {name} | `{args}` | {part['wall_s']:.1f} | {part['cpu_s']:.1f} | "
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
    for (scene, mesh), row in cells.items():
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


# name: (render, result files of a reproduce run it is made of, relative to its folder)
RENDERERS = {
    "fold": (_fold, ("fold/fold.json",)),
    "fold-half": (_fold, ("fold_half/fold.json",)),
    "fold-16": (_fold, ("fold16/fold.json",)),
    "fold-half-32": (_fold, ("fold_half32/fold.json",)),
    "bench_peers": (_peers, ()),
    "distributed-runs": (_distributed, ()),
    "estimation-batch": (_estimation_batch, ()),
    "damping-sweep": (_resting_gradients, ("stress/stress.json",)),
    "fidelity-ablation": (_fidelity, ("fidelity/fidelity.json",)),
    "reproduce-quick": (_reproduce_times, ()),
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
    "throw-seeds": (_throw_seeds, ("table3_seeds_ours/motion_control_seeds.json",
                                   "table3_seeds_fc/motion_control_seeds.json")),
}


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
    if name == "throw-seeds":
        return throw_seeds_source(*runs, earlier=source.get("earlier"))
    return runs[0]
