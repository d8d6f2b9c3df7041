"""What a measurement needs besides the measurement: the machine it ran on and its result files.

Benchmark and experiment scripts (``benchmarks/``, ``experiments/``) record
:func:`machine_info` beside their figures and write them with :func:`save_json`, whose folder
is made (and checked for writing) by :func:`output_dir` before any work starts.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
from pathlib import Path

import torch

__all__ = ["machine_info", "output_dir", "positive_int", "save_json"]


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


def machine_info() -> dict:
    """Platform, CPU model, core count, torch version and threads, load average, Python
    version and (in a git checkout) the commit of the package."""
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"platform": platform.platform(), "cpu": _cpu_model(), "cores": os.cpu_count(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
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


def save_json(path, payload: dict) -> Path:
    """Write ``payload`` as indented JSON to ``path`` (its folder is created); returns it."""
    path = Path(path)
    output_dir(path.parent)
    path.write_text(json.dumps(payload, indent=2), encoding="utf-8")
    return path


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (else a usage error naming the value)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value
