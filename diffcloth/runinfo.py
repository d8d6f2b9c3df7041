"""What a measurement needs besides the measurement: the machine it ran on and its result files.

Benchmark and experiment scripts (``benchmarks/``, ``experiments/``) record
:func:`machine_info` beside their figures and write them with :func:`save_json`, whose folder
is made (and checked for writing) by :func:`output_dir` before any work starts.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path

__all__ = ["ArgumentParser", "machine_info", "nonnegative_float", "nonnegative_int",
           "output_dir", "positive_float", "positive_int", "save_json"]


class ArgumentParser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line, ``PROG: error: MESSAGE``, with exit
    status 2 and no traceback. Scripts report their users' other mistakes (a missing file,
    an output folder that cannot be written) with :meth:`error` too, before any work."""

    def error(self, message):
        text = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {text}\n")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or ""


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=Path(__file__).parent, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def _torch():
    import torch  # here, not at import: the command line's --version needs no torch

    return torch


def machine_info() -> dict:
    """Platform, CPU model, core count, torch version and threads, load average, Python
    version and (in a git checkout) the commit of the package."""
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"platform": platform.platform(), "cpu": _cpu_model(), "cores": os.cpu_count(),
            "torch": _torch().__version__, "torch_threads": _torch().get_num_threads(),
            "python": platform.python_version(), "load_average": load, "commit": _commit()}


def output_dir(path) -> Path:
    """Create folder ``path`` (with parents) and check that files can be written into it;
    raise ``OSError`` naming the folder otherwise. Call it before a long run."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise OSError(f"cannot write to output folder '{out}': {e.strerror or e}") from e
    return out


def script_output_dir(path) -> Path:
    """:func:`output_dir` for a command-line script: a folder that cannot be written ends the
    script before any work with one line on stderr and exit status 2."""
    try:
        return output_dir(path)
    except OSError as e:
        print(f"{Path(sys.argv[0]).name}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def save_json(path, payload: dict, indent: int = 2) -> Path:
    """Write ``payload`` as indented JSON to ``path`` (its folder is created); returns it.

    The file is written beside ``path`` and then renamed onto it, so a run interrupted while
    writing keeps the previous complete file (scripts rewrite their results as they go)."""
    path = Path(path)
    output_dir(path.parent)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=indent), encoding="utf-8")
    os.replace(tmp, path)
    return path


def save_study(out, stem: str, result: dict, plot=None) -> None:
    """A study's outputs: ``<stem>.json`` under ``out`` and, with ``plot(result, path)``, the
    picture ``<stem>.png``; prints where they went (and the run's ``seconds``)."""
    out = Path(out)
    save_json(out / f"{stem}.json", result)
    if plot is not None:
        plot(result, out / f"{stem}.png")
        print(f"wrote {out / f'{stem}.png'}")
    print(f"wrote {out / f'{stem}.json'} ({result.get('seconds', 0):.0f} s)")


def _parsed(text: str, parse, ok, what: str, show_value: bool = False):
    """``parse(text)`` if it parses and ``ok`` holds of it; an argparse error naming ``what``
    (and the parsed value, or the text as given)."""
    try:
        value = parse(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not ok(value):
        got = value if show_value else repr(text)
        raise argparse.ArgumentTypeError(f"expected {what}, got {got}")
    return value


def _int(text: str, minimum: int, what: str) -> int:
    return _parsed(text, int, lambda v: v >= minimum, what, show_value=True)


def _float(text: str, strict: bool, what: str) -> float:
    return _parsed(text, float,
                   lambda v: math.isfinite(v) and (v > 0 if strict else v >= 0), what)


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (else a usage error naming the value)."""
    return _int(text, 1, "a positive integer")


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int(text, 0, "a non-negative integer")


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (``nan`` and ``inf`` are usage errors too)."""
    return _float(text, True, "a finite positive number")


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    return _float(text, False, "a finite non-negative number")
