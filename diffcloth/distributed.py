"""Independent simulation jobs as Ray tasks, on this machine or on a cluster.

The experiments' jobs (a fabric or a sequence of the material estimation, a seed and method of
the motion control, a point of a sweep) share nothing while they run, so each can run as one
Ray task: :func:`run_tasks` submits them, gathers their results in task order, and hands each
to a callback as it arrives (the experiments save their partial JSON there, as ``--jobs``
does). :func:`make_runner` wraps it in the interface of the experiments' job dispatch, with
``--resume``'s finished records skipped.

* Where: :func:`connect` joins the cluster at ``address`` (or ``RAY_ADDRESS``) or, without
  either, starts a local Ray instance on this machine. A driver already connected (``ray.init``
  called before) is used as it is.
* Threads: each task asks Ray for ``num_cpus = threads`` and sets torch's threads to that
  number, so a node runs as many tasks at once as it has CPUs over ``threads``.
* The extension: each worker imports :mod:`diffcloth` (which loads ``diffcloth._C``) before
  the job runs; every node needs diffcloth installed, as on the driver.
* Faults: a task whose worker process dies (killed, out of memory, its node lost) is run
  again, up to ``max_retries`` times (:data:`DEFAULT_MAX_RETRIES`); a job that raises is not
  retried (it would raise again), the other tasks go on, and :class:`TaskError` names the
  failed jobs at the end. Ctrl-C cancels the tasks still running; what finished was already
  handed to the callback.

Ray is an optional dependency: ``pip install "diffcloth[ray]"``.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

__all__ = ["DEFAULT_MAX_RETRIES", "TaskError", "TaskTiming", "connect", "make_runner",
           "require_ray", "run_tasks"]

# Runs of a task after its worker died (so at most 1 + 3 attempts), Ray's own default made
# explicit: a node lost mid-run costs that node's tasks one attempt each.
DEFAULT_MAX_RETRIES = 3


class TaskError(RuntimeError):
    """One or more jobs raised (or their workers died ``max_retries + 1`` times).
    ``failures``: ``[(label, exception)]`` in task order."""

    def __init__(self, failures: list[tuple[str, BaseException]]):
        self.failures = failures
        lines = [f"{label}: {type(e).__name__}: {_first_line(e)}" for label, e in failures]
        super().__init__(f"{len(failures)} task(s) failed: " + "; ".join(lines))


@dataclass
class TaskTiming:
    """Where and how long one task ran: ``seconds`` of the job inside the worker, ``setup``
    the worker's import of torch and diffcloth before it (nearly 0 in a worker that ran a task
    before), ``latency`` from the submission to the result back in the driver."""

    label: str
    node: str
    pid: int
    seconds: float
    setup: float
    latency: float


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[-1] if text else repr(e)


def require_ray():
    """The ``ray`` module, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as e:
        raise ImportError('diffcloth.distributed needs Ray, an optional dependency: '
                          'pip install "diffcloth[ray]"') from e
    return ray


def connect(address: str | None = None, **init_kwargs):
    """Connect this process to Ray and return the ``ray`` module: to the cluster at
    ``address`` (``"auto"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"``), else at
    ``RAY_ADDRESS``, else a new local instance on this machine (stopped when the process
    ends). A connection made before (``ray.init``) is kept. ``init_kwargs`` go to
    ``ray.init`` (e.g. ``num_cpus`` of a local instance)."""
    ray = require_ray()
    if not ray.is_initialized():
        address = address or os.environ.get("RAY_ADDRESS") or None
        ray.init(address=address, log_to_driver=False, **init_kwargs)
    return ray


def _run_job(job: bytes, kwargs: dict, threads: int):
    """In the worker: torch's threads, the extension, the job function (unpickled here, so
    that the import of its module counts in the setup), then the job; returns its result and
    where and how long it ran."""
    t0 = time.perf_counter()
    import ray
    import torch
    from ray import cloudpickle

    import diffcloth  # noqa: F401  (loads the compiled extension in this worker)

    torch.set_num_threads(threads)
    fn = cloudpickle.loads(job)
    t1 = time.perf_counter()
    result = fn(kwargs)
    node = ray.get_runtime_context().get_node_id()
    return result, (node, os.getpid(), time.perf_counter() - t1, t1 - t0)


def _by_value(fn) -> None:
    """A job function from a script or a test module (not importable on the workers by its
    module's name) travels by value."""
    module = getattr(fn, "__module__", None) or ""
    if module == "__main__" or module.split(".")[0] == "diffcloth":
        return
    mod = sys.modules.get(module)
    if mod is not None:
        from ray import cloudpickle

        cloudpickle.register_pickle_by_value(mod)


def run_tasks(fn: Callable[[dict], object], tasks: Sequence[dict], labels: Sequence[str], *,
              threads: int = 1, address: str | None = None,
              max_retries: int = DEFAULT_MAX_RETRIES,
              on_result: Callable[[int, object], None] | None = None,
              timings: list | None = None) -> list:
    """``fn(task)`` for every task dict as a Ray task; returns the results in task order.

    Args:
        fn: the job, a module-level function of one dict (it and the dicts are pickled to the
            workers; keep large inputs out of them, or pass paths).
        tasks: the jobs' arguments.
        labels: one per task, what the user knows it by (``"fabric camel"``, ``"seed 3"``),
            for error messages.
        threads: torch threads of each task, and the CPUs it asks Ray for.
        address: the cluster (see :func:`connect`).
        max_retries: runs of a task after its worker died.
        on_result: ``on_result(index, result)`` in this process as each task finishes (in
            the order they finish, each task once).
        timings: if given, a :class:`TaskTiming` is appended for each finished task.

    Raises:
        TaskError: after the others finished, naming every job that raised.
        KeyboardInterrupt: Ctrl-C; the tasks still running are cancelled.
    """
    if len(labels) != len(tasks):
        raise ValueError(f"labels: expected one per task ({len(tasks)}), got {len(labels)}")
    if threads < 1 or max_retries < 0:
        raise ValueError(f"threads must be >= 1 and max_retries >= 0, got {threads}, "
                         f"{max_retries}")
    ray = connect(address)
    _by_value(fn)
    from ray import cloudpickle

    job = ray.put(cloudpickle.dumps(fn))
    remote = ray.remote(_run_job)
    refs = {}
    sent = time.perf_counter()
    for i, (task, label) in enumerate(zip(tasks, labels)):
        ref = remote.options(num_cpus=threads, max_retries=max_retries, retry_exceptions=False,
                             name=f"diffcloth: {label}").remote(job, task, threads)
        refs[ref] = i
    results, failures, pending = {}, [], list(refs)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                i = refs[ref]
                try:
                    result, where = ray.get(ref)
                except ray.exceptions.RayTaskError as e:  # the job raised
                    failures.append((i, e.cause if e.cause is not None else e))
                    continue
                except ray.exceptions.RayError as e:  # its workers died, its node is gone
                    failures.append((i, e))
                    continue
                results[i] = result
                if timings is not None:
                    timings.append(TaskTiming(labels[i], *where, time.perf_counter() - sent))
                if on_result is not None:
                    on_result(i, result)
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    if failures:
        failures.sort(key=lambda f: f[0])
        raise TaskError([(labels[i], e) for i, e in failures])
    return [results[i] for i in range(len(tasks))]


def _run_local(fn, tasks, labels, jobs: int, on_result) -> list:
    """The same contract in this machine's processes (``jobs`` > 1: a spawn pool)."""
    results, failures = {}, []
    if jobs <= 1 or len(tasks) <= 1:
        for i, task in enumerate(tasks):
            results[i] = fn(task)
            on_result(i, results[i])
        return [results[i] for i in range(len(tasks))]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(fn, task): i for i, task in enumerate(tasks)}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                results[i] = fut.result()
            except Exception as e:
                failures.append((i, e))
                continue
            on_result(i, results[i])
    if failures:
        failures.sort(key=lambda f: f[0])
        raise TaskError([(labels[i], e) for i, e in failures])
    return [results[i] for i in range(len(tasks))]


def make_runner(backend: str = "ray", *, label: Callable[[dict], str], done: dict | None = None,
                jobs: int = 1, threads: int = 1, address: str | None = None,
                max_retries: int = DEFAULT_MAX_RETRIES, timings: list | None = None):
    """A job dispatcher ``runner(job, jobs_args, progress) -> records`` for the experiments.

    ``label(kwargs)`` names a job (also in errors); ``done`` maps the labels of jobs finished
    before (``--resume``: read from the partial JSON) to their records, which are returned in
    their places without running again (``runner.done``; ``runner.label`` is ``label``).
    ``progress(records)`` is called with the records finished so far, in task order, after
    each one. ``backend``: ``"ray"``
    (:func:`run_tasks`) or ``"local"`` (``jobs`` processes on this machine)."""
    if backend not in ("ray", "local"):
        raise ValueError(f"backend: expected 'ray' or 'local', got {backend!r}")
    if backend == "ray":
        require_ray()
    done = dict(done or {})

    def runner(job, jobs_args: Sequence[dict], progress=None) -> list:
        names = [label(a) for a in jobs_args]
        records = {i: done[n] for i, n in enumerate(names) if n in done}
        todo = [i for i in range(len(jobs_args)) if i not in records]

        def finished(j, record):
            records[todo[j]] = record
            if progress is not None:
                progress([records[i] for i in sorted(records)])

        args = [jobs_args[i] for i in todo]
        labels = [names[i] for i in todo]
        if backend == "ray":
            run_tasks(job, args, labels, threads=threads, address=address,
                      max_retries=max_retries, on_result=finished, timings=timings)
        else:
            _run_local(job, args, labels, jobs, finished)
        return [records[i] for i in range(len(jobs_args))]

    runner.done, runner.label = done, label  # the jobs it skips, and how it names them
    return runner


def add_arguments(parser, what: str = "jobs") -> None:
    """The experiments' options of this module: ``--backend``, ``--address``, ``--resume``
    and ``--max-retries``; ``what`` names the scripts' jobs in the help."""
    parser.add_argument("--backend", default="local", choices=("local", "ray"),
                        help=f"where the {what} run: this machine's processes, or Ray tasks "
                             "(a local Ray instance, or the cluster of --address)")
    parser.add_argument("--address", default=None,
                        help="with --backend ray: the cluster to join (HOST:PORT, ray://... or "
                             "auto; default: RAY_ADDRESS, else a local instance)")
    parser.add_argument("--resume", action="store_true",
                        help=f"skip the {what} finished in --out's partial JSON (of an "
                             "interrupted run with the same settings)")
    from .runinfo import nonnegative_int

    parser.add_argument("--max-retries", type=nonnegative_int, default=DEFAULT_MAX_RETRIES,
                        help="with --backend ray: runs of a task after its worker died")


def read_partial(path, settings: dict) -> dict | None:
    """The results JSON at ``path`` for ``--resume`` (None when there is none), checked to
    have been made with ``settings`` (a ``ValueError`` names the first that differs)."""
    import json
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"--resume: '{path}' is not valid JSON: {e}") from None
    saved = data.get("settings", {}) if isinstance(data, dict) else {}
    for k, v in settings.items():
        if k in saved and saved[k] != v:
            raise ValueError(f"--resume: '{path}' was made with {k} = {saved[k]!r}, this run "
                             f"has {v!r}")
    return data
