# SPDX-License-Identifier: Apache-2.0
"""A dependency-free progress line for long runs: simulated time, steps/s and ETA, on stderr."""

from __future__ import annotations

import sys
import time


class Progress:
    """Rewrites one status line (``\\r``) at most ``min_interval`` seconds apart; ``enabled=False`` is silent."""

    def __init__(self, enabled: bool = True, stream=None, min_interval: float = 0.5) -> None:
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.min_interval = min_interval
        self._last = 0.0
        self._label = None
        self._t0 = time.perf_counter()
        self._s0 = 0

    def update(self, label: str, t: float, t_end: float, steps: int, extra: str = "") -> None:
        """Report simulated time ``t`` of ``t_end`` [s] after ``steps`` steps of the current phase ``label``."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if label != self._label:
            if self._label is not None:
                self.stream.write("\n")
            self._label, self._t0, self._s0 = label, now, steps
        if now - self._last < self.min_interval and t < t_end:
            return
        self._last = now
        el = max(now - self._t0, 1e-9)
        rate = (steps - self._s0) / el
        frac = min(max(t / t_end, 0.0), 1.0) if t_end > 0 else 1.0
        eta = el * (1.0 - frac) / frac if frac > 0 else float("inf")
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        self.stream.write(
            f"\r[{label}] [{bar}] t = {t:.4f}/{t_end:.4f} s  {rate:,.0f} steps/s  ETA {eta:,.0f} s {extra}   "
        )
        self.stream.flush()

    def done(self) -> None:
        if self.enabled and self._label is not None:
            self.stream.write("\n")
            self.stream.flush()
            self._label = None
