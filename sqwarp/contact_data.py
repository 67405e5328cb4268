# SPDX-License-Identifier: Apache-2.0
"""Per-pair contact arrays, indexed like the pair list's slots: the narrow phase's outputs, the persistent
per-pair data (warm starts, tangential history) and the diagnostics counters."""

from __future__ import annotations

import numpy as np
import warp as wp

# Persistent arrays: carried from one pair-list build to the next through the remap (slot -> previous slot).
PERSISTENT = ("warm_a", "warm_b", "warm_flag", "hist_xi", "hist_es", "hist_rs")
# Outputs of the last contact evaluation: a rebuild inside a step is followed by a new evaluation, but one made
# by the host between steps (a pre-emptive grow) carries them over too, so that they still describe the
# current contacts (output samples, the rest criterion) until the next step.
OUTPUTS = ("status", "overlap", "normal_force", "elastic")
GEOMETRY = ("normal", "point_a", "point_b", "radii", "info")


class ContactData:
    """Arrays of length ``capacity`` (one entry per pair-list slot) on one device. With ``geometry=False`` (the
    solver's fused contact kernel) ``normal``, ``point_a``, ``point_b``, ``radii`` and ``info`` are empty.

    ``status`` (int8): 1 if touching at the last evaluation, else 0.
    Geometry outputs of the narrow phase (valid where ``status == 1``): ``normal`` (vec3, from the pair's first
    particle i to j), ``overlap`` [m], ``point_a``/``point_b`` (the deepest points on i and j, or with the
    common-normal option their support points in +-normal; world frame [m]), ``radii`` (vec2, curvature radii of
    i and j at their points [m], unclamped), ``info`` (int32: bits 0-3 the flags, bit 0 fallback used, bit 1
    failed, bit 2 common-normal refinement short of its tolerance, bit 3 culled (proved apart by the separating-axis
    test, no solve: ``NarrowphaseSettings.separating_axis_cull``); bits 4 and up the Newton iterations of both
    solves; read them with :meth:`flags_numpy` and :meth:`iterations_numpy`).
    Contact law output: ``normal_force`` [N] and ``elastic``, the contact's elastic energy [J] (Hertz 2/5 F_e delta
    plus the tangential spring energy; 0 where not touching; ``Solver.pair_elastic_energy``).
    Persistent: ``warm_a``/``warm_b`` (vec2: the direction of the last deepest point in each body's frame,
    octahedral-encoded, ``kernels/narrowphase.py:oct_encode``; the solve projects it radially onto the surface, so
    the direction is all it needs, in 8 bytes instead of 12), ``warm_flag`` (int8; bit 0: warm_a is a converged
    solution, bit 1: warm_b is, bit 2: the pair was apart at its last evaluation), ``hist_xi`` (tangential spring
    displacement, world frame [m]), ``hist_es`` (its energy [J]), ``hist_rs`` (the contact radius R* of a contact
    that keeps its onset value, ``Material.curvature_radius_update = "onset"``, 0 for none [m]; allocated only with
    ``onset_radius``, else empty: the kernels touch it only under that rule, and 4 bytes per slot are saved
    otherwise).
    ``stats`` (int32, 4): failures after fallback, fallbacks run, unconverged common-normal refinements, (reserved),
    cumulative until reset.
    """

    def __init__(self, capacity: int, device: str, *, geometry: bool = True, onset_radius: bool = False) -> None:
        self.device = device
        self.capacity = int(capacity)
        self.geometry = bool(geometry)
        self.onset_radius = bool(onset_radius)
        self._alloc(self.capacity)
        self.stats = wp.zeros(4, dtype=wp.int32, device=device)

    def _alloc(self, cap: int) -> None:
        d = self.device
        g = cap if self.geometry else 0  # the fused contact kernel keeps these in registers
        self.status = wp.zeros(cap, dtype=wp.int8, device=d)
        self.normal = wp.zeros(g, dtype=wp.vec3, device=d)
        self.overlap = wp.zeros(cap, dtype=float, device=d)
        self.point_a = wp.zeros(g, dtype=wp.vec3, device=d)
        self.point_b = wp.zeros(g, dtype=wp.vec3, device=d)
        self.radii = wp.zeros(g, dtype=wp.vec2, device=d)
        self.info = wp.zeros(g, dtype=wp.int32, device=d)
        self.normal_force = wp.zeros(cap, dtype=float, device=d)
        self.elastic = wp.zeros(cap, dtype=float, device=d)
        self.warm_a = wp.zeros(cap, dtype=wp.vec2, device=d)
        self.warm_b = wp.zeros(cap, dtype=wp.vec2, device=d)
        self.warm_flag = wp.zeros(cap, dtype=wp.int8, device=d)
        self.hist_xi = wp.zeros(cap, dtype=wp.vec3, device=d)
        self.hist_es = wp.zeros(cap, dtype=float, device=d)
        self.hist_rs = wp.zeros(cap if self.onset_radius else 0, dtype=float, device=d)
        # the remap gather goes through one 4-byte-per-slot scratch buffer, reused for every persistent array in
        # turn: vec3 and vec2 arrays one component at a time (strided float32 views of each component). The buffer
        # is the pair list's own (``PairList.scratch``, free once a build's remap is done), so the previous
        # build's copies cost no memory of their own (12 B/slot for a buffer per array type, 36 for a copy of each)
        self._scratch_views: tuple = (None, ())
        self._components = {
            name: self._component_views(getattr(self, name)) for name in PERSISTENT + OUTPUTS + GEOMETRY
        }

    def _component_views(self, a: wp.array) -> list[wp.array]:
        """``a`` itself for a scalar array, else a strided float32 view of each vector component (same memory)."""
        if a.dtype in (wp.float32, wp.int32, wp.int8):
            return [a]
        k = {wp.vec3: 3, wp.vec2: 2}[a.dtype]
        size = 4 * k
        return [
            wp.array(ptr=a.ptr + 4 * c, dtype=wp.float32, shape=a.shape, strides=(size,), device=self.device)
            if a.shape[0]
            else wp.zeros(0, dtype=wp.float32, device=self.device)
            for c in range(k)
        ]

    def persistent_names(self) -> tuple[str, ...]:
        """Names of the persistent arrays allocated (``PERSISTENT`` less ``hist_rs`` without ``onset_radius``)."""
        return tuple(n for n in PERSISTENT if n != "hist_rs" or self.onset_radius)

    def set_onset_radius(self, on: bool) -> None:
        """Allocate (``on``) or release ``hist_rs``, zeroed either way: a change of the curvature-radius rule starts
        every contact's kept radius clean. Host-side and allocating, like :meth:`grow` (a captured graph that
        refers to the old array must be recaptured)."""
        self.onset_radius = bool(on)
        self.hist_rs = wp.zeros(self.capacity if self.onset_radius else 0, dtype=float, device=self.device)
        self._components["hist_rs"] = self._component_views(self.hist_rs)

    def _slot_names(self, outputs: bool) -> tuple[str, ...]:
        return self.persistent_names() + ((OUTPUTS + (GEOMETRY if self.geometry else ())) if outputs else ())

    def grow(self, capacity: int) -> None:
        """Reallocate to another capacity (larger, or smaller after :meth:`PairList.shrink`), keeping the persistent
        data and the last outputs of the first ``min(old, new)`` slots."""
        keep = {name: getattr(self, name) for name in self._slot_names(True)}
        n = min(self.capacity, int(capacity))
        self.capacity = int(capacity)
        self._alloc(self.capacity)
        for name, a in keep.items():
            if n:
                wp.copy(getattr(self, name), a, count=n)

    def carry_over(self, pairs, outputs: bool = False) -> None:
        """Re-index every persistent array (and with ``outputs`` the last evaluation's outputs) to the pair list
        just built (``pairs.remap``: new slot -> previous slot; zero for new pairs, which were beyond the skin, so
        not touching), one array at a time through the pair list's scratch buffer (``pairs.scratch``). Launch-only
        (capturable).

        Args:
            pairs: the :class:`sqwarp.pairlist.PairList`, right after its ``build``.
            outputs: also the outputs (for a rebuild between steps, which no evaluation follows).
        """
        from sqwarp.kernels.broadphase import gather_pair_data

        scratch = pairs.scratch
        if scratch.shape[0] != self.capacity:
            raise ValueError(f"pair list capacity {scratch.shape[0]} != contact arrays' {self.capacity}")
        if self._scratch_views[0] != (scratch.ptr, self.capacity):
            # typed views of the same memory, made once per buffer (a grow replaces it)
            views = {
                t: wp.array(ptr=scratch.ptr, dtype=t, shape=(self.capacity,), device=self.device)
                for t in (wp.float32, wp.int8)
            }
            views[wp.int32] = scratch
            self._scratch_views = ((scratch.ptr, self.capacity), views)
        views = self._scratch_views[1]
        for name in self._slot_names(outputs):
            for a in self._components[name]:
                tmp = views[a.dtype]
                wp.copy(tmp, a)
                gather_pair_data(pairs, tmp, a)

    def arrays(self) -> dict[str, wp.array]:
        """Every per-slot array by name."""
        names = "status normal overlap point_a point_b radii info normal_force elastic".split() + list(PERSISTENT)
        return {n: getattr(self, n) for n in names}

    def flags_numpy(self) -> np.ndarray:
        """Per-slot flags (int32, shape (capacity,)): bit 0 fallback used, bit 1 failed, bit 2 common-normal
        refinement short of its tolerance, bit 3 culled (no solve: proved apart). Synchronises."""
        from sqwarp.kernels.narrowphase import INFO_ITER_SHIFT

        return self.info.numpy() & ((1 << INFO_ITER_SHIFT) - 1)

    def iterations_numpy(self) -> np.ndarray:
        """Per-slot Newton iterations of both solves (int32, shape (capacity,)). Synchronises."""
        from sqwarp.kernels.narrowphase import INFO_ITER_SHIFT

        return self.info.numpy() >> INFO_ITER_SHIFT

    def stats_numpy(self) -> np.ndarray:
        """Host copy of the counters (synchronises)."""
        return self.stats.numpy()
