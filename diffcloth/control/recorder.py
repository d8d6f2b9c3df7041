"""The record of one method's run: its learning curve against samples (full simulations) and
wall time, the best sample, the totals of what the steps reported, and the process's memory."""

from __future__ import annotations

import resource
import time
from pathlib import Path

from .episode import IN_BASKET, Episode, StepCounts

__all__ = ["LABELS", "METHODS", "Recorder", "peak_rss_mb", "rss_mb"]

METHODS = ("point_mass", "ours", "ours_fc", "ppo", "ppo_rllib")
LABELS = {"point_mass": "point mass", "ours": "ours", "ours_fc": "ours + FC", "ppo": "PPO",
          "ppo_rllib": "PPO (RLlib)"}


def rss_mb() -> float:
    """The resident set size of this process now, MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def peak_rss_mb() -> float:
    """The peak resident set size of this process so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Recorder:
    """Learning curve and totals of one method (``name``, one of :data:`METHODS`)."""

    def __init__(self, name: str):
        self.name = name
        self.t0 = time.perf_counter()
        self.curve: list[dict] = []
        self.best: Episode | None = None
        self.best_sample = 0
        self.first_in_basket = None
        self.forward_seconds = 0.0
        self.backward_seconds = 0.0
        self.steps = 0
        self.backward_steps = 0
        self.totals = StepCounts()

    def add(self, ep: Episode, extra: dict | None = None, wall: float | None = None):
        """Records sample ``ep`` (the next one); returns its row of the curve."""
        sample = len(self.curve) + 1
        self.forward_seconds += ep.forward_seconds
        self.steps += ep.steps
        self.totals.add(ep.counts)
        if self.best is None or ep.error < self.best.error:
            self.best, self.best_sample = ep, sample
        if self.first_in_basket is None and ep.error < IN_BASKET:
            self.first_in_basket = sample
        row = {"sample": sample, "error": 100 * ep.error, "best": 100 * self.best.error,
               "wall": (time.perf_counter() - self.t0) if wall is None else wall,
               "fallback_steps": ep.counts.fallback_steps,
               "bounded_zones": ep.counts.bounded_zones,
               "intersections_max": ep.counts.intersections_max}
        row.update(extra or {})
        self.curve.append(row)
        return row

    def samples_to(self, target: float | None) -> int | None:
        """The first sample whose error (%) is at or below ``target``; ``None`` if none is
        (or no target)."""
        if target is None:
            return None
        return next((r["sample"] for r in self.curve if r["error"] <= target), None)

    def add_backward(self, seconds: float, steps: int):
        self.backward_seconds += seconds
        self.backward_steps += steps

    def result(self, **extra) -> dict:
        """The method's entry of ``motion_control.json``."""
        best = self.best
        fwd = self.forward_seconds / max(self.steps, 1)
        out = {
            "label": LABELS[self.name],
            "best_error": 100 * best.error if best else None,
            "samples_to_best": self.best_sample,
            "first_in_basket": self.first_in_basket,
            "samples": len(self.curve),
            "wall_time": time.perf_counter() - self.t0,
            "seconds_per_step_forward": fwd,
            "seconds_per_step_forward_backward": (
                fwd + self.backward_seconds / self.backward_steps if self.backward_steps
                else None),
            "steps_simulated": self.steps,
            **self.totals.stats(),
            "best_episode": best.stats() if best else None,
            "best_final_com": None if best is None else best.com,
            "curve": self.curve,
        }
        out.update(extra)
        return out
