"""The material-estimation experiment (paper, Table 2): runs, tables and the report.

:func:`run_experiment` simulates the ground truth for each fabric (or takes an observed
trajectory), runs the chosen methods of :mod:`diffcloth.estimation`, scores them and returns a
JSON-serializable dict; :func:`run_reference` does the same on the paper's own sequences;
:func:`write_report` writes ``<stem>.md`` / ``.json`` and the figures
(:mod:`diffcloth.estimation.plots`). Used by ``diffcloth demo``, ``diffcloth estimate``
(:mod:`diffcloth.demo`, :mod:`diffcloth.cli`) and the scripts ``material_estimation.py`` and
``fidelity.py`` in ``experiments/``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from .. import estimation as est
from ..builtin_scenes import wind_config_path
from ..material import Material, list_presets
from ..runinfo import machine_info, output_dir, save_json
from ..scene_config import load_scene
from ..tensors import DTYPE
from .batch_jobs import batch_sgd, check_batch, split_sgd
from .observed import load_observed_files
from .parametrization import start_material
from .plots import plot_histories

__all__ = ["METHODS", "PAPER_TABLE", "format_table", "reference_sequences", "run_experiment",
           "run_reference", "summarize", "write_fitted", "write_material", "write_report"]

METHODS = ("physical", "lbfgs_fd", "sgd")
METHOD_LABELS = {"physical": "baseline (force/accel.)", "lbfgs_fd": "L-BFGS, finite diff.",
                 "sgd": "ours (SGD, analytic grad.)"}
COLUMNS = ("runtime_per_step_iter", "density_err", "nonlinear_stretch_err",
           "linear_stretch_err", "bending_err", "trajectory_err")
HEADERS = ("s/step/iter", "density %", "non-ln stretch %", "ln stretch %", "bending %",
           "E(X) %")
# The paper's Table 2: (mean, std) per column, percent except the runtime (s); None = "-".
PAPER_TABLE = {
    "baseline (force/accel.)": (None, (68, 46), (74, 23), (160, 119), (70, 42), (12, 3.0)),
    "L-BFGS, finite diff.": ((2.89, 0.02), (4.2, 5.6), (64, 34), (72, 90), (70, 43), (4.9, 3.3)),
    "paper": ((2.03, 0.06), (1.8, 2.0), (57, 29), (45, 41), (77, 36), (1.6, 1.4)),
}


def summarize(values):
    """``{"mean", "std", "n"}`` of the values that are not None (None when all are)."""
    v = [x for x in values if x is not None]
    if not v:
        return None
    return {"mean": float(np.mean(v)), "std": float(np.std(v)), "n": len(v)}


def _history_errors(result: est.FitResult, truth: Material | None, scene, observed,
                    score_frames: int, checkpoints: int = 8, start: Material | None = None
                    ) -> list[dict]:
    """Per history record: wall time, loss and parameter errors; E(X) at a few checkpoints."""
    if not result.history:
        return []
    param = est.LogMaterial(start if start is not None else est.mean_material())
    out = []
    marks = set(np.linspace(0, len(result.history) - 1, checkpoints).round().astype(int))
    size = est.scene_size(scene)
    for i, rec in enumerate(result.history):
        vec = torch.tensor(rec["params"], dtype=DTYPE)
        mat = param.material(param.unflatten(vec))
        row = {"iteration": rec["iteration"], "wall": rec["wall"], "loss": rec["loss"],
               "frames": rec["frames"]}
        if truth is not None:
            row.update(est.parameter_errors(mat, truth))
        if i in marks:
            try:
                with torch.no_grad():
                    X = est.simulate_frames(scene, score_frames, mat)
                row["trajectory_err"] = est.trajectory_error(X, observed[: score_frames + 1],
                                                             size)
            except RuntimeError:
                pass
        out.append(row)
    return out


def run_fabric(fabric: str | None, methods=METHODS, frames: int = 25, score_frames: int = 50,
               iterations: int = 150, lr: float = 0.05, momentum: float = 0.9,
               threshold: float = 1.0, fd_iterations: int = 2, fd_eps: float = 1e-4,
               observed: torch.Tensor | None = None, config=None, progress: bool = True,
               keep_trajectories: bool = False, restarts=(), starts: int = 1,
               search_frames: int = 8, scene=None, truth: Material | None = None,
               convention: str = "arcsim", on_method=None, sgd_result=None) -> dict:
    """One fabric (or one observed trajectory when ``observed`` is given): all ``methods``.

    ``scene`` (default: loaded from ``config``, in ``convention``, or the embedded wind
    scene) is the scene the methods fit; ``truth`` (with ``observed``) the material that made
    the observation, for the parameter errors. Every method starts from
    :func:`start_material`.

    ``restarts``: further SGD momenta (:func:`diffcloth.estimation.fit_material`); the run
    with the lowest fit loss is kept and all runs' time counts in its runtime. ``starts``: SGD
    starts from that many distinct points of the forward-only scale search on the first
    ``search_frames`` frames (:func:`diffcloth.estimation.scale_search`; 0 frames: no search,
    SGD from the mean material).

    ``on_method``: called with the fabric's result so far after each method (to save
    partial results). ``sgd_result``: the ``sgd`` method's fit, made beforehand (a batch of
    fits, :mod:`diffcloth.estimation.batch_jobs`).

    Returns ``{"fabric", "methods": {method: {errors..., runtime_per_step_iter, wall_time,
    steps_simulated, iterations, material, history}}}``.
    """
    if scene is None:
        scene = load_scene(config if config is not None else wind_config_path(),
                           convention=convention)
    if observed is None:
        truth = Material.preset(fabric)
        scene = est.with_material(scene, truth)
        with torch.no_grad():
            observed = est.simulate_frames(scene, score_frames)
    else:
        score_frames = min(score_frames, observed.shape[0] - 1)
        frames = min(frames, score_frames)
    size = est.scene_size(scene)
    start = start_material(scene)
    out = {"fabric": fabric or "observed", "methods": {}}
    if truth is not None:
        out["start_errors"] = est.parameter_errors(start, truth)
    for method in methods:
        if method == "physical":
            res = est.physical_estimate(scene, observed, frames=frames, start=start)
        elif method == "sgd" and sgd_result is not None:
            res = sgd_result
        elif method == "sgd":
            res = est.fit_material(scene, observed, frames=frames, iterations=iterations, lr=lr,
                                   momentum=momentum, threshold=threshold, start=start,
                                   restarts=tuple(restarts), starts=starts,
                                   search_frames=search_frames, progress=progress)
        elif method == "lbfgs_fd":
            res = est.fit_material_lbfgs_fd(scene, observed, frames=frames,
                                            iterations=fd_iterations, eps=fd_eps, start=start,
                                            progress=progress)
        else:
            raise ValueError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
        try:
            with torch.no_grad():
                X = est.simulate_frames(scene, score_frames, res.material)
            traj_err = est.trajectory_error(X, observed[: score_frames + 1], size)
        except RuntimeError:  # the estimate leaves the positive-definite range later on
            X, traj_err = None, None
        row = {"label": METHOD_LABELS[method], "runtime_per_step_iter": res.runtime_per_step_iter,
               "seconds_per_simulated_step": res.seconds_per_simulated_step,
               "wall_time": res.wall_time, "steps_simulated": res.steps_simulated,
               "iterations": res.iterations, "restarts": res.restarts,
               "search": res.search,
               "trajectory_err": traj_err, "score_failed": traj_err is None,
               "material": res.material.to_dict(),
               "history": _history_errors(res, truth, scene, observed, score_frames,
                                          start=start)}
        if truth is not None:
            row.update(est.parameter_errors(res.material, truth))
        if keep_trajectories:
            row["_trajectory"] = X
        out["methods"][method] = row
        if on_method is not None:
            on_method(out)
    if keep_trajectories:
        out["_observed"] = observed[: score_frames + 1]
        out["_scene"] = scene
    return out


def _run_fabric_job(kwargs):
    torch.set_num_threads(kwargs.pop("threads"))
    return run_fabric(**kwargs)


def _results(settings: dict, per: list[dict], methods, t0: float, partial: bool) -> dict:
    """The results dict of the fabrics run so far (``partial``: the run goes on)."""
    return {"settings": settings, "machine": machine_info(),
            "wall_time": time.perf_counter() - t0, "partial": partial,
            "methods": _summarize(per, methods),
            "start_errors": {p["fabric"]: p.get("start_errors") for p in per}, "fabrics": per}


def _run_all(job, jobs_args: list[dict], jobs: int, settings: dict, methods, on_progress,
             runner=None):
    """``job`` over ``jobs_args`` (``jobs`` processes in parallel, or ``runner(job, jobs_args,
    progress)``, e.g. :func:`diffcloth.distributed.make_runner`), the results in order.
    ``on_progress`` (if given) gets the partial results dict after every finished fabric, and
    in a single process also after every method of the fabric under way."""
    t0 = time.perf_counter()
    per: list[dict] = []

    def report(current=None):
        if on_progress is not None:
            on_progress(_results(settings, per + ([current] if current else []), methods, t0,
                                 partial=True))

    if runner is not None:
        def finished(done):
            per[:] = done
            report()

        per = runner(job, jobs_args, finished)
    elif jobs > 1 and len(jobs_args) > 1:
        import multiprocessing as mp

        done = {}
        with mp.get_context("spawn").Pool(jobs) as pool:
            for k, res in pool.imap_unordered(_indexed, [(job, k, a) for k, a in
                                                          enumerate(jobs_args)], chunksize=1):
                done[k] = res
                per = [done[i] for i in sorted(done)]
                report()
        per = [done[i] for i in range(len(jobs_args))]
    else:
        for a in jobs_args:
            per.append(job({**a, "on_method": report}))
    return _results(settings, per, methods, t0, partial=False)


def _indexed(item):
    job, k, kwargs = item
    return k, job(kwargs)


def run_experiment(fabrics=None, methods=METHODS, jobs: int = 1, threads: int = 1,
                   observed=None, on_progress=None, batch: bool = False, runner=None,
                   split_starts: bool = False, **kwargs) -> dict:
    """Run :func:`run_fabric` for each fabric (default all ten), ``jobs`` processes in
    parallel with ``threads`` torch threads each, and aggregate mean/std per method.
    ``on_progress``: called with the results so far (``"partial": True``) after each fabric,
    and in a single process after each method, e.g. to save them as the run goes.
    ``batch``: the ``sgd`` fits of all fabrics (every start and momentum) as one batch first
    (:func:`~diffcloth.estimation.batch_jobs.batch_sgd`; one process, ``jobs`` 1).
    ``runner``: dispatches the fabrics instead of ``jobs`` (:mod:`diffcloth.distributed`).
    ``split_starts``: each fabric's ``sgd`` fit made by ``runner`` first, its scale search and
    then each of its runs (start and momentum) a task (:func:`~diffcloth.estimation.batch_jobs.
    split_sgd`); the same numbers, in more and shorter tasks."""
    torch.set_num_threads(threads)
    fabrics = list(fabrics or list_presets())
    check_batch(batch, jobs)
    check_split(split_starts, batch, runner)
    settings = {"fabrics": fabrics, "methods": list(methods), "jobs": jobs, "threads": threads,
                "batch": batch, **{k: v for k, v in kwargs.items() if k not in ("config",)}}
    if observed is not None:
        settings["fabrics"] = ["observed"]
        jobs_args = [dict(fabric=None, methods=methods, observed=observed, threads=threads,
                          **kwargs)]
    else:
        if jobs > 1 and len(fabrics) > 1:
            kwargs["progress"] = False  # no progress bars from the pool's processes
        jobs_args = [dict(fabric=f, methods=methods, threads=threads, **kwargs)
                     for f in fabrics]
    if batch and "sgd" in methods:
        jobs_args = batch_sgd(jobs_args, run_fabric)
    if split_starts and "sgd" in methods:
        settings["split_starts"] = True
        jobs_args = split_sgd(jobs_args, run_fabric, runner, job_label("fabric"))
    return _run_all(_run_fabric_job, jobs_args, jobs, settings, methods, on_progress, runner)


def job_label(kind: str):
    """The experiments' name of a job: ``"<kind> <name>"`` (a fabric or a sequence)."""
    def label(job: dict) -> str:
        return job.get("label") or f"{kind} {job.get('name') or job.get('fabric') or 'observed'}"
    return label


def check_split(split_starts: bool, batch: bool, runner) -> None:
    """``ValueError`` for ``split_starts`` with ``batch`` or without a job dispatcher."""
    if split_starts and batch:
        raise ValueError("split_starts and batch exclude each other: a batch fits every start "
                         "in one process")
    if split_starts and runner is None:
        raise ValueError("split_starts needs a job dispatcher (runner): "
                         "diffcloth.distributed.make_runner")


def _run_reference_job(kwargs):
    """A reference job in its process: its sequence read there (:func:`_reference_args`)."""
    return _run_fabric_job(_reference_args(kwargs))


def reference_sequences(folder) -> dict:
    """The sequences of a reference folder: ``{name: (conf path, frames path)}``. Layouts: the
    compact copy (``frames.npz`` with one array per sequence and ``<name>.json`` confs, as in
    ``tests/data/arcsim_wind``) or the paper's (``<name>/conf.json`` and ``<name>/NNNN_00.obj``
    frames)."""
    folder = Path(folder)
    if (folder / "frames.npz").is_file():
        names = np.load(folder / "frames.npz").files
        return {n: (folder / f"{n}.json", folder / "frames.npz") for n in names}
    out = {p.name: (p / "conf.json", p) for p in sorted(folder.iterdir())
           if (p / "conf.json").is_file()}
    if not out:
        raise FileNotFoundError(f"no reference sequences in '{folder}' (expected frames.npz or "
                                "<name>/conf.json folders)")
    return out


def load_reference_sequence(conf, frames_path, name: str):
    """``(scene, observed (T+1, n, 3), truth)`` of one reference sequence: the scene of its
    conf in the paper's convention (with the paper's layout, its own frame 0 as the mesh), the
    frames, and the conf's material (the one that made the sequence)."""
    import warnings

    data = json.loads(Path(conf).read_text())
    frames_path = Path(frames_path)
    if frames_path.is_dir():
        objs = sorted(frames_path.glob("[0-9][0-9][0-9][0-9]_00.obj"))
        data["cloths"][0]["mesh"] = str(objs[0].resolve())
        observed = load_observed_files(objs)
    else:
        observed = torch.as_tensor(np.load(frames_path)[name], dtype=DTYPE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # remeshing keys (not modelled)
        scene = load_scene(data, base_dir=Path(conf).parent, convention="paper")
    return scene, observed, scene.cloths[0].material


def run_reference(folder, methods=METHODS, jobs: int = 1, threads: int = 1, names=None,
                  on_progress=None, batch: bool = False, runner=None,
                  split_starts: bool = False, **kwargs) -> dict:
    """Table 2 on the paper's own data: every sequence of ``folder``
    (:func:`reference_sequences`) fitted by each method from :func:`start_material`, its
    parameter errors against the conf's material, ``jobs`` processes in parallel.
    ``on_progress``, ``batch``, ``runner``, ``split_starts``: as for :func:`run_experiment`."""
    check_batch(batch, jobs)
    check_split(split_starts, batch, runner)
    torch.set_num_threads(threads)
    seqs = reference_sequences(folder)
    if names:
        unknown = [n for n in names if n not in seqs]
        if unknown:
            raise ValueError(f"unknown sequence {unknown[0]!r}; available: {', '.join(seqs)}")
        seqs = {n: seqs[n] for n in names}
    settings = {"reference": str(folder), "fabrics": list(seqs), "methods": list(methods),
                "jobs": jobs, "threads": threads, "batch": batch, **kwargs}
    jobs_args = [dict(name=n, conf=c, frames_path=f, methods=methods, threads=threads,
                      progress=jobs == 1, **kwargs) for n, (c, f) in seqs.items()]
    job = _run_reference_job
    if batch and "sgd" in methods:
        jobs_args, job = batch_sgd([_reference_args(a) for a in jobs_args], run_fabric), \
            _run_fabric_job
    if split_starts and "sgd" in methods:
        settings["split_starts"] = True
        jobs_args = split_sgd(jobs_args, run_fabric, runner, job_label("sequence"),
                              prepare=_reference_args)
    return _run_all(job, jobs_args, jobs, settings, methods, on_progress, runner)


def _reference_args(kwargs: dict) -> dict:
    """A reference job's arguments as :func:`run_fabric`'s, its sequence read."""
    a = dict(kwargs)
    scene, frames, truth = load_reference_sequence(a.pop("conf"), a.pop("frames_path"),
                                                   a["name"])
    return {"fabric": a.pop("name"), "observed": frames, "scene": scene, "truth": truth, **a}


def _summarize(per: list[dict], methods) -> dict:
    """Mean/std over fabrics per method and column, plus the per-fabric values."""
    summary = {}
    for m in methods:
        entry = {"label": METHOD_LABELS[m]}
        done = [p for p in per if m in p["methods"]]  # partial results: not yet run
        for c in COLUMNS:
            entry[c] = summarize([p["methods"][m].get(c) for p in done])
        entry["per_fabric"] = {p["fabric"]: {c: p["methods"][m].get(c) for c in COLUMNS}
                               for p in done}
        summary[m] = entry
    return summary


def merge_results(parts: list[dict]) -> dict:
    """Combine the results of several runs (e.g. fabrics split over processes) into one,
    re-aggregating mean/std per method; settings and machine from the first part."""
    per = [p for part in parts for p in part["fabrics"]]
    methods = list(parts[0]["methods"])
    summary = _summarize(per, methods)
    settings = dict(parts[0]["settings"])
    settings["fabrics"] = [p["fabric"] for p in per]
    settings["jobs"] = len(parts)
    return {"settings": settings, "machine": parts[0]["machine"],
            "wall_time": max(p["wall_time"] for p in parts),
            "partial": any(p.get("partial", False) for p in parts), "methods": summary,
            "start_errors": {p["fabric"]: p.get("start_errors") for p in per}, "fabrics": per}


def _cell(s, percent=True):
    """``mean (std)``; the mean alone for a single value (no std to speak of)."""
    if s is None:
        return "-"
    scale = 100 if percent else 1
    if s.get("n") == 1:
        return f"{scale * s['mean']:.3g}"
    return f"{scale * s['mean']:.3g} ({scale * s['std']:.2g})"


def format_table(results: dict, paper: bool = True) -> str:
    """The markdown table in the paper's layout, measured rows first, then (``paper``) the
    paper's."""
    lines = ["| method | " + " | ".join(HEADERS) + " |", "|---" * (len(HEADERS) + 1) + "|"]
    for entry in results["methods"].values():
        cells = [_cell(entry[c], percent=(c != "runtime_per_step_iter")) for c in COLUMNS]
        lines.append(f"| {entry['label']} (measured) | " + " | ".join(cells) + " |")
    for label, vals in PAPER_TABLE.items() if paper else ():
        cells = ["-" if v is None else f"{v[0]:g} ({v[1]:g})" for v in vals]
        lines.append(f"| {label} (paper) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if not k.startswith("_")}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def write_partial(results: dict, out_dir, stem: str = "material_estimation") -> Path:
    """Write the results so far (``results["partial"]`` true) to ``<stem>.json`` in
    ``out_dir``, replacing the previous file whole; the report and figures come at the end
    (:func:`write_report`)."""
    return save_json(Path(out_dir) / f"{stem}.json", _strip(results), indent=1)


def write_report(results: dict, out_dir, stem: str = "material_estimation",
                 title: str = "Material estimation (paper, Table 2)", paper: bool = True,
                 figures: bool = True) -> dict:
    """Write ``<stem>.md``, ``<stem>.json`` and, with ``figures``, the figures
    (``<prefix>loss.png``, ``<prefix>errors_vs_time.png``, the prefix empty for the default
    stem, else ``<stem>_``; matplotlib) into ``out_dir``; returns the paths. ``paper``: the
    paper's rows in the table."""
    out = output_dir(out_dir)
    table = format_table(results, paper=paper)
    s = results["settings"]
    mach = results["machine"]
    if s.get("reference"):
        source = (f"Observed: the paper's own sequences in {s['reference']} (its modified "
                  "ArcSim, true Wang material of each fabric); errors against that material.")
    elif s.get("observed"):
        source = (f"Observed: the trajectory in {s['observed']} (scene {s.get('config')}); "
                  "its material is unknown, so only the trajectory error E(X) is measured.")
    else:
        source = ("Observed: simulated by diffcloth from each fabric's material (synthetic "
                  "targets).")
    runs = len(results["fabrics"])
    md = [f"# {title}", "", source, "",
          f"Fabrics: {', '.join(s['fabrics'])} ({runs} run{'s' if runs != 1 else ''})"
          + ("; mean (std) over fabrics. " if runs > 1 else ". ")
          + "Errors in percent, runtime in seconds per iteration per time step "
          "of the fitted window (wall time / (iterations x steps)).", "", table, "",
          f"Settings: fit frames {s.get('frames')}, scored frames {s.get('score_frames')}; "
          f"SGD {s.get('iterations')} iterations, lr {s.get('lr')} (table scales and entries; "
          f"density 0.01; per-group normalized gradients), momentum "
          f"{s.get('momentum')}" + (f" plus restarts with momentum {s['restarts']}"
                                    if s.get("restarts") else "")
          + (f", from the best {s.get('starts', 1)} point(s) of a forward-only scale search "
             f"on the first {s['search_frames']} frames" if s.get("search_frames") else
             ", from the mean material")
          + (" (the run with the lowest fit loss is kept; all runs and the search counted in "
             "the runtime)" if s.get("restarts") or s.get("starts", 1) > 1 else "")
          + f", curriculum threshold {s.get('threshold')}"
          + (f"; L-BFGS with central finite differences (eps {s.get('fd_eps')}), "
             f"{s.get('fd_iterations')} iterations (each gradient is 91 rollouts)"
             if "lbfgs_fd" in s.get("methods", METHODS) else "") + ".",
          f"Machine: {mach['cpu']}, {mach['cores']} cores, {mach['platform']}, torch "
          f"{mach['torch']}, {mach['torch_threads']} torch thread(s) per process, "
          f"{s.get('jobs')} process(es) in parallel. Total wall time "
          f"{results['wall_time']:.0f} s.", ""]
    (out / f"{stem}.md").write_text("\n".join(md), encoding="utf-8")
    save_json(out / f"{stem}.json", _strip(results), indent=1)
    paths = {"markdown": out / f"{stem}.md", "json": out / f"{stem}.json"}
    if figures:
        prefix = "" if stem == "material_estimation" else f"{stem}_"
        paths.update(plot_histories(results, out, prefix))
    return paths


def write_fitted(per: dict, method: str, out_dir, title: str, figures: bool = True
                 ) -> list[str]:
    """The fitted simulation of ``method`` in ``per`` (a :func:`run_fabric` result with
    ``keep_trajectories``) into ``out_dir``: ``fitted_frames/frame_NNNN.obj``, one per frame,
    and, with ``figures`` (matplotlib), ``observed_vs_fitted.png`` (the cloth at a few frames)
    and ``observed_vs_fitted.gif`` (the two in motion, :func:`diffcloth.viz.save_animation`).
    Returns the names written (none when the method's material could not be simulated over
    the scored frames)."""
    from ..mesh_io import save_obj

    fitted = per["methods"][method].get("_trajectory")
    if fitted is None:
        return []
    out = Path(out_dir)
    scene = per["_scene"]
    mesh = scene.cloths[0].mesh
    frames_dir = out / "fitted_frames"
    frames_dir.mkdir(exist_ok=True)
    for f in range(fitted.shape[0]):
        save_obj(frames_dir / f"frame_{f:04d}.obj", mesh, fitted[f])
    if not figures:
        return ["fitted_frames/*.obj"]
    from ..viz import save_animation
    from .plots import plot_cloth

    plot_cloth(per["_observed"], fitted, mesh.faces, out / "observed_vs_fitted.png",
               frame_time=scene.frame_time, title=title)
    # The animation: observed (first colour) and fitted (second), side by side in one scene.
    observed = per["_observed"][: fitted.shape[0]]
    n = observed.shape[1]
    both = [torch.cat([observed[f], fitted[f]]) for f in range(observed.shape[0])]
    save_animation(out / "observed_vs_fitted.gif", both, [mesh.faces, mesh.faces + n],
                   [f * scene.frame_time for f in range(len(both))],
                   fps=min(25.0, 1.0 / scene.frame_time), title="observed (blue), fitted (orange)")
    return ["observed_vs_fitted.png", "observed_vs_fitted.gif", "fitted_frames/*.obj"]


def write_material(material: dict | Material, path, description: str = "") -> Path:
    """Write a material (a :class:`Material` or its :meth:`Material.to_dict`) as an ArcSim
    material file: ``density`` (kg/m^2), ``stretching`` (6x4, N/m), ``bending`` (3x5, N m),
    the scalar factors and ``description``. :meth:`Material.from_json` reads it back, and
    :func:`diffcloth.load_scene` as the ``data`` of a scene's material."""
    data = material.to_dict() if isinstance(material, Material) else dict(material)
    Material.from_json(data)  # what is written reads back
    if description:
        data["description"] = description
    return save_json(path, data)
