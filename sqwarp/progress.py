# SPDX-License-Identifier: Apache-2.0
"""A dependency-free progress line for long runs: simulated time, steps/s and ETA, on stderr, and one line per
phase (:meth:`Progress.phase`).

ETA: the wall time to the phase's stop condition at the simulated-time rate measured since the phase's first
update (``ETA --`` until it can be measured). The stop time is ``t_end`` (``time.end_time``, or a deposition
stage's ``deposition.max_time``) unless the caller passes an earlier estimate, ``t_stop``: a run that stops once a
kinetic-energy measure falls below a threshold after a minimum time (the collapse's rest criterion, a deposition
stage's equilibrium) gets :func:`estimate_stop_time`, a log-linear extrapolation of the last few samples of that
measure to the threshold.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence

ETA_WINDOW = 6
"""Samples of the decaying measure used by :func:`estimate_stop_time` (the most recent ones)."""


def estimate_stop_time(
    t: float,
    t_end: float,
    times: Sequence[float],
    values: Sequence[float],
    threshold: float | None,
    min_time: float = 0.0,
    window: int = ETA_WINDOW,
) -> float:
    """The simulated time [s] at which a run is expected to stop, for its progress line's ETA.

    The run stops at ``t_end``, or earlier at the first sample at or after ``min_time`` whose value (e.g. the
    deposit's kinetic energy) is below ``threshold``. Before ``min_time``, or without a threshold, this returns
    ``t_end``. After it: ``t`` when the latest value is below the threshold already; else the time at which the
    least-squares line through ``(time, log value)`` of the last ``window`` positive samples reaches
    ``log(threshold)``, clamped to ``[t, t_end]``, and ``t_end`` when fewer than 3 samples are usable or the
    fitted line does not decrease (no decay to extrapolate). An exponential decay is extrapolated exactly.

    Args:
        t: the current simulated time [s].
        t_end: the latest stop time [s].
        times, values: the samples so far (same length, increasing times); only the last ``window`` are used.
        threshold: the value below which the run stops (None: no such criterion).
        min_time: the earliest time the criterion applies [s].
    """
    if t >= t_end:
        return t_end
    if threshold is None or not threshold > 0.0 or t < min_time:
        return t_end
    pts = [(float(a), float(b)) for a, b in zip(times[-window:], values[-window:]) if math.isfinite(b)]
    if pts and pts[-1][1] < threshold:
        return t
    pts = [(a, math.log(b)) for a, b in pts if b > 0.0]
    if len(pts) < 3:
        return t_end
    n = len(pts)
    tm = sum(a for a, _ in pts) / n
    ym = sum(b for _, b in pts) / n
    sxx = sum((a - tm) ** 2 for a, _ in pts)
    if sxx <= 0.0:
        return t_end
    slope = sum((a - tm) * (b - ym) for a, b in pts) / sxx
    if not slope < 0.0:
        return t_end
    t_hit = tm + (math.log(threshold) - ym) / slope
    return min(max(t_hit, t), t_end)


def eta_seconds(t: float, t_stop: float, t_ref: float, wall_elapsed: float) -> float | None:
    """Wall seconds until simulated time ``t_stop``, at the rate measured since ``(t_ref, 0 s wall)``:
    ``(t_stop - t) * wall_elapsed / (t - t_ref)``; None when no rate can be measured yet (no simulated time or no
    wall time elapsed)."""
    if not (t > t_ref and wall_elapsed > 0.0):
        return None
    return max(t_stop - t, 0.0) * wall_elapsed / (t - t_ref)


def format_eta(seconds: float | None) -> str:
    """``--`` (unknown), ``42 s``, ``17 min`` or ``3.2 h``."""
    if seconds is None or not math.isfinite(seconds):
        return "--"
    if seconds < 90.0:
        return f"{seconds:.0f} s"
    if seconds < 5400.0:
        return f"{seconds / 60.0:.0f} min"
    return f"{seconds / 3600.0:.1f} h"


class Progress:
    """Rewrites one status line (``\\r``) at most ``min_interval`` seconds apart; ``enabled=False`` is silent."""

    def __init__(self, enabled: bool = True, stream=None, min_interval: float = 0.5) -> None:
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.min_interval = min_interval
        self._last = 0.0
        self._label = None
        self._ref = (time.perf_counter(), 0.0, 0)  # (wall, simulated time, steps) at the phase's first update

    def phase(self, message: str) -> None:
        """Announce a phase on a line of its own (ending the current status line first); the next update starts
        a new rate and ETA measurement."""
        if not self.enabled:
            return
        self.done()
        self.stream.write(message + "\n")
        self.stream.flush()

    def update(
        self, label: str, t: float, t_end: float, steps: int, extra: str = "", t_stop: float | None = None
    ) -> None:
        """Report simulated time ``t`` of ``t_end`` [s] after ``steps`` steps of the current phase ``label``;
        ``t_stop``: the expected stop time when earlier than ``t_end`` (:func:`estimate_stop_time`)."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if label != self._label:
            if self._label is not None:
                self.stream.write("\n")
            self._label, self._ref, self._last = label, (now, t, steps), 0.0
        if now - self._last < self.min_interval and t < t_end:
            return
        self._last = now
        w0, t0, s0 = self._ref
        el = now - w0
        rate = (steps - s0) / el if el > 0 else 0.0
        frac = min(max(t / t_end, 0.0), 1.0) if t_end > 0 else 1.0
        stop = t_end if t_stop is None else min(t_stop, t_end)
        eta = format_eta(eta_seconds(t, stop, t0, el))
        if stop < t_end and eta != "--":
            eta = f"~{eta} (est. stop at t = {stop:.3f} s)"
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        self.stream.write(f"\r[{label}] [{bar}] t = {t:.4f}/{t_end:.4f} s  {rate:,.0f} steps/s  ETA {eta} {extra}   ")
        self.stream.flush()

    def done(self) -> None:
        if self.enabled and self._label is not None:
            self.stream.write("\n")
            self.stream.flush()
            self._label = None
