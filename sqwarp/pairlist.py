# SPDX-License-Identifier: Apache-2.0
"""Host side of the broad phase: :class:`PairList`, a fixed-capacity Verlet pair list with a skin.

Protocol (JAX-MD neighbour list, DEM-Engine history mapping):

* ``check_displacement(x)`` every step (or every few), then ``build(...)`` when ``need_rebuild[0] == 1``,
  e.g. inside ``wp.capture_if(pairs.need_rebuild, ...)``. Neither reads anything back to the host, and all
  arrays are allocated once and never replaced (except by :meth:`PairList.grow`), so both are safe to
  capture in a graph.
* After each build ``remap[p]`` is the slot pair ``p`` had in the previous list (-1 for a new pair);
  :func:`gather_pair_data` moves per-pair history (tangential springs, warm starts) owned by the caller.
* Every K steps the host calls :meth:`PairList.overflowed`. The overflow word is sticky (the largest pair
  count that did not fit since the last :meth:`grow` / :meth:`clear_overflow`), so an overflowing build in
  the middle of a block is not hidden by a later one that fits. On overflow the caller rolls the block
  back (including :meth:`PairList.persistent_arrays`, so the list stays consistent with rolled-back
  per-pair data), calls :meth:`PairList.grow`, re-sizes its per-pair arrays (:meth:`PairList.resized`),
  rebuilds and re-captures its graphs (grow replaces the arrays a graph refers to).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from sqwarp.kernels import broadphase as bp
from sqwarp.kernels.broadphase import gather_pair_data


class PairList:
    """Fixed-capacity list of unordered particle pairs ``(i, j)``, ``i < j``, with
    ``|x_i - x_j| < r_i + r_j + skin`` at the last build (``r`` = bounding radius) and, with ``box_filter``,
    whose bounding boxes inflated by ``skin / 2`` overlap.

    Pairs are stored row-major (increasing ``i``, then increasing ``j``); the list is deterministic and the
    same on every device.

    Args:
        particle_count: Number of particles N.
        capacity: Number of pair slots.
        skin: Verlet skin [m]; the list stays complete while no particle moves more than ``skin / 2`` (with
            ``box_filter``: while no surface point does, rotation included).
        device: Warp device.
        box_filter: also require the inflated bounding boxes to overlap (far fewer pairs for elongated
            bodies; :meth:`build` and :meth:`check_displacement` then need the orientations).
    """

    def __init__(
        self, particle_count: int, capacity: int, skin: float, device: str | wp.Device, *, box_filter: bool = False
    ) -> None:
        if particle_count < 0 or capacity < 1:
            raise ValueError(f"need particle_count >= 0 and capacity >= 1, got {particle_count}, {capacity}")
        if not skin >= 0.0:
            raise ValueError(f"skin must be >= 0, got {skin}")
        self.device = wp.get_device(device)
        self.particle_count = int(particle_count)
        """Number of particles N."""
        self.skin = float(skin)
        """Verlet skin [m]."""
        self.capacity = int(capacity)
        """Number of pair slots."""
        n = self.particle_count
        d = self.device
        self.grid = bp.CellGrid(n, bp.grid_dims(n), d)
        """Cell grid over the particle centres (allocation-free, see ``kernels/broadphase.py``), rebuilt
        by every :meth:`build`."""
        self.counts = wp.zeros(n, dtype=wp.int32, device=d)
        """Pairs per row i (j > i) at the last build, int32, shape (N,)."""
        self.row_start = wp.zeros(n, dtype=wp.int32, device=d)
        """First slot of row i (exclusive scan of ``counts``), int32, shape (N,)."""
        self.x_ref = wp.zeros(n, dtype=wp.vec3, device=d)
        """Particle centres at the last build [m], vec3, shape (N,)."""
        self.box_filter = bool(box_filter)
        """Pairs must also pass the inflated bounding-box test."""
        self.q_ref = wp.zeros(n if self.box_filter else 0, dtype=wp.quat, device=d)
        """Orientations at the last build (box filter only, else empty), quat, shape (N,)."""
        self.pair_count = wp.zeros(1, dtype=wp.int32, device=d)
        """Number of pairs found by the last build (may exceed ``capacity``), int32, shape (1,)."""
        self.valid_count = wp.zeros(1, dtype=wp.int32, device=d)
        """Number of stored pairs, ``min(pair_count, capacity)``, int32, shape (1,)."""
        self.overflow = wp.zeros(1, dtype=wp.int32, device=d)
        """Sticky: 0, or the largest ``pair_count > capacity`` since the last grow/clear, int32, (1,)."""
        self.need_rebuild = wp.ones(1, dtype=wp.int32, device=d)
        """1 if the last displacement check found a move beyond ``skin / 2`` (starts at 1), int32, (1,)."""
        self.rebuild_count = wp.zeros(1, dtype=wp.int32, device=d)
        """Number of builds so far, counted on the device (so also inside graphs), int32, shape (1,)."""
        self._scan_scratch = bp.scan_scratch(n, d)
        self._alloc_pairs(self.capacity)

    # -- allocation ---------------------------------------------------------------------------------------

    def _alloc_pairs(self, capacity: int) -> None:
        n, d = self.particle_count, self.device
        self.pair_i = wp.zeros(capacity, dtype=wp.int32, device=d)
        """First particle of each pair, int32, shape (capacity,)."""
        self.pair_j = wp.zeros(capacity, dtype=wp.int32, device=d)
        """Second particle of each pair (> pair_i), int32, shape (capacity,)."""
        self.remap = wp.full(capacity, -1, dtype=wp.int32, device=d)
        """Slot of each pair in the previous build's list, -1 if new, int32, shape (capacity,)."""
        # Previous build, copied (not swapped) at the start of each build: a Python-side swap would be
        # baked into a captured graph, and consumers' graphs refer to ``pair_i``/``pair_j`` directly. The per-slot
        # copy is needed only until the build's remap is done: it doubles as ``scratch`` for the caller.
        self._old_pair_j = wp.zeros(capacity, dtype=wp.int32, device=d)
        self._old_row_start = wp.zeros(n, dtype=wp.int32, device=d)
        self._old_counts = wp.zeros(n, dtype=wp.int32, device=d)
        self._old_valid_count = wp.zeros(1, dtype=wp.int32, device=d)

    @property
    def scratch(self) -> wp.array:
        """An int32 buffer of shape (capacity,) the caller may overwrite between one :meth:`build` and the next,
        e.g. to carry per-pair data over through :func:`gather_pair_data` (``ContactData.carry_over`` does) and
        then to hold a step's list of active pairs (the compacted contact stage does): the previous list's rows it
        holds during a build are not needed once the build's remap is done. Replaced by :meth:`grow`."""
        return self._old_pair_j

    # -- device work (launch only, capturable) -------------------------------------------------------------

    def build(
        self,
        x: wp.array,
        bounding_radius: wp.array,
        r_max: float,
        q: wp.array | None = None,
        semi_axes: wp.array | None = None,
    ) -> None:
        """Rebuilds the list at positions ``x`` and computes ``remap`` against the previous list.

        Launch-only (no host synchronisation, no allocation), so it may be captured in a graph or a
        conditional node. ``r_max`` is a Python scalar and is baked into a capture: pass a bound that holds
        for the whole run.

        Args:
            x: Particle centres [m], vec3, shape (N,).
            bounding_radius: Bounding-sphere radii [m], float32, shape (N,) (``model.bounding_radius``).
            r_max: Upper bound of ``bounding_radius`` [m].
            q: Orientations, quat, shape (N,) (box filter only).
            semi_axes: Semi-axes [m], vec3, shape (N,) (``model.semi_axes``; box filter only).
        """
        n = self.particle_count
        if x.shape[0] != n or bounding_radius.shape[0] != n:
            raise ValueError(f"expected {n} particles, got x {x.shape} and radius {bounding_radius.shape}")
        if self.box_filter and (q is None or semi_axes is None):
            raise ValueError("a PairList with box_filter needs q and semi_axes in build()")
        if not self.box_filter:
            q = semi_axes = None
        if n == 0:
            return
        wp.copy(self._old_pair_j, self.pair_j)
        wp.copy(self._old_row_start, self.row_start)
        wp.copy(self._old_counts, self.counts)
        wp.copy(self._old_valid_count, self.valid_count)
        # Cell width >= the largest query radius r_i + r_max + skin: a query visits at most 3 (rarely 4)
        # cells per axis.
        self.grid.build(x, 2.0 * float(r_max) + self.skin)
        bp.launch_count_pairs(self.grid, x, bounding_radius, r_max, self.skin, self.counts, q, semi_axes)
        bp.launch_exclusive_scan(self.counts, self.row_start, self._scan_scratch)
        bp.launch_finalize_count(
            self.row_start,
            self.counts,
            self.capacity,
            self.pair_count,
            self.valid_count,
            self.overflow,
            self.rebuild_count,
        )
        bp.launch_fill_pairs(
            self.grid,
            x,
            bounding_radius,
            r_max,
            self.skin,
            self.row_start,
            self.counts,
            self.pair_i,
            self.pair_j,
            q,
            semi_axes,
        )
        bp.launch_remap_pairs(
            self.pair_i,
            self.pair_j,
            self.valid_count,
            self._old_pair_j,
            self._old_row_start,
            self._old_counts,
            self._old_valid_count,
            self.remap,
        )
        wp.copy(self.x_ref, x)
        if self.box_filter:
            wp.copy(self.q_ref, q)

    def check_displacement(
        self, x: wp.array, q: wp.array | None = None, bounding_radius: wp.array | None = None
    ) -> None:
        """Sets ``need_rebuild[0]`` to 1 if some particle moved more than ``skin / 2`` since the last build
        (with the box filter: if some surface point may have, counting the rotation), else to 0. Launch-only.

        Args:
            x: Particle centres [m], vec3, shape (N,).
            q: Orientations, quat, shape (N,) (box filter only).
            bounding_radius: Bounding radii [m], float32, shape (N,) (box filter only).
        """
        self.need_rebuild.zero_()
        if not self.particle_count:
            return
        if self.box_filter:
            if q is None or bounding_radius is None:
                raise ValueError("a PairList with box_filter needs q and bounding_radius in check_displacement()")
            bp.launch_check_motion(x, self.x_ref, q, self.q_ref, bounding_radius, 0.5 * self.skin, self.need_rebuild)
        else:
            bp.launch_check_displacement(x, self.x_ref, 0.5 * self.skin, self.need_rebuild)

    def persistent_dict(self) -> dict[str, wp.array]:
        """The device arrays that define the current list, by name, for a caller that snapshots them at the start
        of a block of steps and copies them back on rollback (then the next :meth:`build` remaps against the
        restored list, consistent with per-pair data rolled back alongside), or checkpoints them. The overflow
        word, the build counter and ``need_rebuild`` are deliberately not included. Replaced by :meth:`grow`."""
        names = ["pair_i", "pair_j", "row_start", "counts", "pair_count", "valid_count", "x_ref"]
        names += ["q_ref"] if self.box_filter else []
        return {k: getattr(self, k) for k in names}

    def persistent_arrays(self) -> list[wp.array]:
        """The arrays of :meth:`persistent_dict`, in its order."""
        return list(self.persistent_dict().values())

    # -- host checks and maintenance ------------------------------------------------------------------------

    def overflowed(self) -> bool:
        """True if a build since the last :meth:`grow` / :meth:`clear_overflow` found more pairs than
        ``capacity`` (pairs were dropped). Reads back from the device."""
        return bool(self.overflow.numpy()[0] > 0)

    def needs_rebuild(self) -> bool:
        """Host read of ``need_rebuild[0]`` (set by :meth:`check_displacement`)."""
        return bool(self.need_rebuild.numpy()[0] != 0)

    def clear_overflow(self) -> None:
        """Resets the sticky overflow word."""
        self.overflow.zero_()

    def grow(self, min_capacity: int | None = None, factor: float = 1.25) -> None:
        """Reallocates the pair arrays with capacity ``max(ceil(factor * n), min_capacity, capacity)``, ``n``
        the largest pair count seen (overflow word or last count); never shrinks.

        Keeps the current and previous lists (so a following :meth:`build` remaps against the current list)
        and clears the overflow word. Host-side and allocating: not capturable, and
        graphs holding the old arrays must be re-captured; per-pair arrays of the caller need
        :meth:`resized`. The caller rebuilds afterwards.

        Args:
            min_capacity: Lower bound of the new capacity.
            factor: Headroom over the largest count seen.
        """
        seen = max(int(self.overflow.numpy()[0]), int(self.pair_count.numpy()[0]))
        new_capacity = max(int(math.ceil(factor * seen)), int(min_capacity or 0), self.capacity)
        if new_capacity != self.capacity:
            self._realloc(new_capacity)
        self.overflow.zero_()

    def shrink(self, capacity: int) -> None:
        """Reallocates the pair arrays with a smaller ``capacity``, which must hold the current list
        (``pair_count``); slots ``[0, capacity)`` are kept, so the list, its order and a caller's per-pair data
        (re-sized alike) stay valid without a rebuild. Host-side and allocating, like :meth:`grow`."""
        count = int(self.pair_count.numpy()[0])
        if capacity < count or capacity < 1:
            raise ValueError(f"cannot shrink the pair list to {capacity} slots: it holds {count} pairs")
        if capacity < self.capacity:
            self._realloc(int(capacity))

    def _realloc(self, new_capacity: int) -> None:
        # per-slot arrays re-allocated, the first min(old, new) slots copied; the row arrays and counts do not
        # depend on the capacity and are kept as they are (valid_count and _old_valid_count count what was stored,
        # which the copied slots hold)
        old = {
            "pair_i": self.pair_i,
            "pair_j": self.pair_j,
            "remap": self.remap,
        }
        keep = {k: getattr(self, k) for k in ("_old_row_start", "_old_counts", "_old_valid_count")}
        self._alloc_pairs(new_capacity)
        for k, a in old.items():
            wp.copy(getattr(self, k), a, count=min(a.shape[0], new_capacity))
        for k, a in keep.items():
            setattr(self, k, a)
        if new_capacity < self.capacity:
            # the previous build's stored count must not exceed the arrays that now hold it
            v = self._old_valid_count.numpy()
            self._old_valid_count.assign(np.minimum(v, new_capacity).astype(np.int32))
        self.capacity = new_capacity

    def resized(self, data: wp.array) -> wp.array:
        """Returns per-pair ``data`` re-allocated to the current capacity, the old slots copied (for the
        caller's history arrays after :meth:`grow`)."""
        if data.shape[0] == self.capacity:
            return data
        out = wp.zeros(self.capacity, dtype=data.dtype, device=data.device)
        wp.copy(out, data, count=min(data.shape[0], self.capacity))
        return out

    def pairs_numpy(self) -> np.ndarray:
        """Stored pairs as an int32 array of shape (K, 2), K = ``min(pair_count, capacity)`` (host copy)."""
        k = int(self.valid_count.numpy()[0])
        return np.stack([self.pair_i.numpy()[:k], self.pair_j.numpy()[:k]], axis=1)


__all__ = ["PairList", "gather_pair_data"]
