# SPDX-License-Identifier: Apache-2.0
"""Per-pair contact arrays, indexed like the pair list's slots: the narrow phase's outputs, the persistent
per-pair data (warm starts, tangential history) and the diagnostics counters."""

from __future__ import annotations

import numpy as np
import warp as wp

# Persistent arrays: carried from one pair-list build to the next through the remap (slot -> previous slot).
PERSISTENT = ("warm_a", "warm_b", "warm_flag", "hist_xi", "hist_es")


class ContactData:
    """Arrays of length ``capacity`` (one entry per pair-list slot) on one device.

    Geometry outputs of the narrow phase (valid where ``status == 1``): ``normal`` (vec3, from the pair's first
    particle i to j), ``overlap`` [m], ``point_a``/``point_b`` (the deepest points on i and j, world frame [m]),
    ``radii`` (vec2, curvature radii of i and j at their points [m], unclamped), ``iterations`` (Newton
    iterations of both solves), ``flags`` (bit 0 fallback used, bit 1 failed).
    Contact law outputs: ``normal_force`` [N], ``elastic_energy`` [J].
    Persistent: ``warm_a``/``warm_b`` (last deepest points in each body's frame [m]), ``warm_flag`` (1 if they
    converged), ``hist_xi`` (tangential spring displacement, world frame [m]), ``hist_es`` (its energy [J]).
    ``stats`` (int32, 4): failures after fallback, fallbacks run, (reserved), (reserved), cumulative until reset.
    """

    def __init__(self, capacity: int, device: str) -> None:
        self.device = device
        self.capacity = int(capacity)
        self._alloc(self.capacity)
        self.stats = wp.zeros(4, dtype=wp.int32, device=device)

    def _alloc(self, cap: int) -> None:
        d = self.device
        self.status = wp.zeros(cap, dtype=wp.int32, device=d)
        self.normal = wp.zeros(cap, dtype=wp.vec3, device=d)
        self.overlap = wp.zeros(cap, dtype=float, device=d)
        self.point_a = wp.zeros(cap, dtype=wp.vec3, device=d)
        self.point_b = wp.zeros(cap, dtype=wp.vec3, device=d)
        self.radii = wp.zeros(cap, dtype=wp.vec2, device=d)
        self.iterations = wp.zeros(cap, dtype=wp.int32, device=d)
        self.flags = wp.zeros(cap, dtype=wp.int32, device=d)
        self.normal_force = wp.zeros(cap, dtype=float, device=d)
        self.elastic_energy = wp.zeros(cap, dtype=float, device=d)
        self.warm_a = wp.zeros(cap, dtype=wp.vec3, device=d)
        self.warm_b = wp.zeros(cap, dtype=wp.vec3, device=d)
        self.warm_flag = wp.zeros(cap, dtype=wp.int32, device=d)
        self.hist_xi = wp.zeros(cap, dtype=wp.vec3, device=d)
        self.hist_es = wp.zeros(cap, dtype=float, device=d)
        # previous build's persistent data, the source of the remap gather
        self.old = {name: wp.zeros_like(getattr(self, name)) for name in PERSISTENT}

    def grow(self, capacity: int) -> None:
        """Reallocate to a larger capacity, keeping the persistent data of the existing slots."""
        keep = {name: getattr(self, name) for name in PERSISTENT}
        n = self.capacity
        self.capacity = int(capacity)
        self._alloc(self.capacity)
        for name, a in keep.items():
            wp.copy(getattr(self, name), a, count=n)

    def save_persistent(self) -> None:
        """Copy the persistent arrays to ``old`` (before a pair-list rebuild). Launch-only."""
        for name in PERSISTENT:
            wp.copy(self.old[name], getattr(self, name))

    def arrays(self) -> dict[str, wp.array]:
        """Every per-slot array by name."""
        names = (
            "status normal overlap point_a point_b radii iterations flags normal_force elastic_energy".split()
            + list(PERSISTENT)
        )
        return {n: getattr(self, n) for n in names}

    def stats_numpy(self) -> np.ndarray:
        """Host copy of the counters (synchronises)."""
        return self.stats.numpy()
