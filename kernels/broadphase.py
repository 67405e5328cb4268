# SPDX-License-Identifier: Apache-2.0
"""Broad phase: a Verlet-style pair list of bounding spheres with a skin, built on ``wp.HashGrid``.

A pair is an unordered particle pair ``(i, j)``, ``i < j``, whose centres are strictly closer than
``r_i + r_j + skin`` (``r`` = bounding radius, float32 comparison ``|x_j - x_i|^2 < (r_i + r_j + skin)^2``).
While no particle has moved more than ``skin / 2`` from its position at the last build, every pair of
overlapping bounding spheres is in the list, so the list is rebuilt only when
:func:`launch_check_displacement` says so.

The build is count -> exclusive scan -> fill (JAX-MD / Verlet-list style, no atomics), so the list is
deterministic and identical on CPU and GPU: pairs are stored row by row in increasing ``i``, and within each
row ``j`` is sorted ascending. Nothing in the build reads back to the host, so it can be captured in a CUDA
graph or run in a conditional node (``wp.capture_if``).

Capacity is fixed. The total pair count is always stored (even when larger than the capacity) and a sticky
overflow word records the largest count that did not fit, so the host can check every K steps, grow the
list and redo the block (JAX-MD ``NeighborList.did_buffer_overflow`` protocol).

Per-pair persistent data (tangential spring, warm starts) is carried across rebuilds by ``remap``: for each
new slot the slot of the same ``(i, j)`` in the previous list, or -1 (DEM-Engine's history mapping, keyed on
``(i, j)``); :func:`launch_gather_pair_data` applies it.

Also :func:`obb_overlap`, a separating-axis test for two oriented boxes (the superquadrics' bounding boxes),
for narrow-phase culling.
"""

from __future__ import annotations

import math
from typing import Any

import warp as wp

# Added to every |R_ij| of the box-box test (Ericson, Real-Time Collision Detection, section 4.4.1): keeps
# the cross-product axes of near-parallel edges, whose length is ~0 and whose projections are pure
# round-off, from reporting a false separation. It inflates each projected radius by about
# OBB_EPS * (sum of half extents), 170x float32 machine epsilon, so the test is conservative by a relative
# 1e-5 of the box size.
OBB_EPS = 1.0e-5


@wp.func
def obb_overlap(xa: wp.vec3, qa: wp.quat, ha: wp.vec3, xb: wp.vec3, qb: wp.quat, hb: wp.vec3) -> int:
    """Separating-axis test of two oriented boxes (Gottschalk et al. 1996; Ericson 2005, section 4.4.1).

    Tests the 15 candidate axes (3 face normals of each box, 9 edge-edge cross products). Conservative:
    every projected radius is inflated by ``OBB_EPS * |R_ij|``-terms, so touching or overlapping boxes are
    never reported separated (boxes closer than about 1e-5 of their size may be reported overlapping).
    A superquadric ``(|x|/a)^m ...`` always lies inside its box ``[-a, a] x [-b, b] x [-c, c]``, so a
    0 here proves the two particles are apart.

    Args:
        xa: Centre of box A [m].
        qa: Orientation of box A, (x, y, z, w), body-to-world.
        ha: Half extents of box A along its body axes [m] (the semi-axes a, b, c).
        xb: Centre of box B [m].
        qb: Orientation of box B, (x, y, z, w), body-to-world.
        hb: Half extents of box B [m].

    Returns:
        1 if the boxes overlap (or are within the tolerance), 0 if a separating axis was found.
    """
    Ra = wp.quat_to_matrix(qa)
    Rb = wp.quat_to_matrix(qb)
    RaT = wp.transpose(Ra)
    # R[i, j] = A_i . B_j: box B's axes in A's frame; t: centre offset in A's frame.
    R = RaT * Rb
    t = RaT * (xb - xa)
    AR = wp.mat33(
        wp.abs(R[0, 0]) + OBB_EPS,
        wp.abs(R[0, 1]) + OBB_EPS,
        wp.abs(R[0, 2]) + OBB_EPS,
        wp.abs(R[1, 0]) + OBB_EPS,
        wp.abs(R[1, 1]) + OBB_EPS,
        wp.abs(R[1, 2]) + OBB_EPS,
        wp.abs(R[2, 0]) + OBB_EPS,
        wp.abs(R[2, 1]) + OBB_EPS,
        wp.abs(R[2, 2]) + OBB_EPS,
    )
    # Face normals of A.
    for i in range(3):
        rb = hb[0] * AR[i, 0] + hb[1] * AR[i, 1] + hb[2] * AR[i, 2]
        if wp.abs(t[i]) > ha[i] + rb:
            return 0
    # Face normals of B.
    for j in range(3):
        ra = ha[0] * AR[0, j] + ha[1] * AR[1, j] + ha[2] * AR[2, j]
        tl = t[0] * R[0, j] + t[1] * R[1, j] + t[2] * R[2, j]
        if wp.abs(tl) > ra + hb[j]:
            return 0
    # Edge-edge axes A_i x B_j, written in A's frame (Ericson's table in index form).
    for i in range(3):
        i1 = (i + 1) % 3
        i2 = (i + 2) % 3
        for j in range(3):
            j1 = (j + 1) % 3
            j2 = (j + 2) % 3
            ra = ha[i1] * AR[i2, j] + ha[i2] * AR[i1, j]
            rb = hb[j1] * AR[i, j2] + hb[j2] * AR[i, j1]
            tl = t[i2] * R[i1, j] - t[i1] * R[i2, j]
            if wp.abs(tl) > ra + rb:
                return 0
    return 1


@wp.func
def _grid_row(grid: wp.uint64, tid: int) -> int:
    # Cell-sorted thread order (neighbouring threads query neighbouring cells); -1 only before the first
    # grid build, which the launchers never allow, but fall back to the identity then.
    i = wp.hash_grid_point_id(grid, tid)
    if i < 0:
        i = tid
    return i


@wp.kernel
def count_pairs_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=wp.float32),
    r_max: float,
    skin: float,
    # outputs
    counts: wp.array(dtype=wp.int32),
):
    """counts[i] = number of j > i with |x_j - x_i| < r_i + r_j + skin."""
    i = _grid_row(grid, wp.tid())
    xi = x[i]
    ri = radius[i]
    query = wp.hash_grid_query(grid, xi, ri + r_max + skin)
    j = int(0)  # noqa: UP018 (a dynamic Warp variable, mutated in the loop)
    c = int(0)  # noqa: UP018
    while wp.hash_grid_query_next(query, j):
        # The grid returns every point of the visited cells, including aliased far-away cells.
        if j > i:
            cut = ri + radius[j] + skin
            if wp.length_sq(x[j] - xi) < cut * cut:
                c += 1
    counts[i] = c


@wp.kernel
def finalize_count_kernel(
    row_start: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    capacity: int,
    # outputs
    pair_count: wp.array(dtype=wp.int32),
    valid_count: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    rebuild_count: wp.array(dtype=wp.int32),
):
    """One thread: total pair count, the stored (valid) count, the sticky overflow word, the build counter."""
    n = counts.shape[0]
    total = row_start[n - 1] + counts[n - 1]
    pair_count[0] = total
    valid_count[0] = wp.min(total, capacity)
    # Sticky: a later build that fits must not hide an earlier overflow inside the same block of steps.
    if total > capacity:
        overflow[0] = wp.max(overflow[0], total)
    rebuild_count[0] = rebuild_count[0] + 1


@wp.kernel
def fill_pairs_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=wp.float32),
    r_max: float,
    skin: float,
    row_start: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    capacity: int,
    # outputs
    pair_i: wp.array(dtype=wp.int32),
    pair_j: wp.array(dtype=wp.int32),
):
    """Writes row i into slots row_start[i] ... row_start[i] + counts[i] - 1 (those below capacity), j
    ascending within the row."""
    i = _grid_row(grid, wp.tid())
    xi = x[i]
    ri = radius[i]
    start = row_start[i]
    end = wp.min(start + counts[i], capacity)
    query = wp.hash_grid_query(grid, xi, ri + r_max + skin)
    j = int(0)  # noqa: UP018 (a dynamic Warp variable, mutated in the loop)
    k = start
    while wp.hash_grid_query_next(query, j):
        if j > i:
            cut = ri + radius[j] + skin
            if wp.length_sq(x[j] - xi) < cut * cut:
                if k < end:
                    pair_i[k] = i
                    pair_j[k] = j
                k += 1
    # Insertion sort of the row: the grid's visiting order is an implementation detail, a sorted row makes
    # the list identical across devices and lets the remap binary-search it. Rows are short (tens).
    for a in range(start + 1, end):
        v = pair_j[a]
        b = a - 1
        while b >= start:
            w = pair_j[b]
            if w <= v:
                break
            pair_j[b + 1] = w
            b -= 1
        pair_j[b + 1] = v


@wp.kernel
def remap_pairs_kernel(
    pair_i: wp.array(dtype=wp.int32),
    pair_j: wp.array(dtype=wp.int32),
    valid_count: wp.array(dtype=wp.int32),
    old_pair_j: wp.array(dtype=wp.int32),
    old_row_start: wp.array(dtype=wp.int32),
    old_counts: wp.array(dtype=wp.int32),
    old_valid_count: wp.array(dtype=wp.int32),
    # outputs
    remap: wp.array(dtype=wp.int32),
):
    """remap[p] = slot of pair p's (i, j) in the previous list; -1 if absent or p beyond the stored pairs."""
    p = wp.tid()
    if p >= valid_count[0]:
        remap[p] = -1
        return
    i = pair_i[p]
    j = pair_j[p]
    s = old_row_start[i]
    # Clip to what the previous build actually stored (it may have overflowed).
    e = wp.min(s + old_counts[i], old_valid_count[0])
    lo = s
    hi = e
    while lo < hi:
        mid = lo + (hi - lo) // 2
        if old_pair_j[mid] < j:
            lo = mid + 1
        else:
            hi = mid
    r = int(-1)  # noqa: UP018
    if lo < e:
        if old_pair_j[lo] == j:
            r = lo
    remap[p] = r


@wp.kernel
def gather_pair_data_kernel(
    remap: wp.array(dtype=wp.int32),
    valid_count: wp.array(dtype=wp.int32),
    src: wp.array(dtype=Any),
    # outputs
    dst: wp.array(dtype=Any),
):
    """dst[p] = src[remap[p]] for remapped slots, zero for new pairs and unused slots."""
    p = wp.tid()
    r = remap[p]
    if p < valid_count[0] and r >= 0 and r < src.shape[0]:
        dst[p] = src[r]
    else:
        dst[p] = dst.dtype(0)


for _dtype in (wp.vec3, wp.float32, wp.int32):
    wp.overload(gather_pair_data_kernel, {"src": wp.array(dtype=_dtype), "dst": wp.array(dtype=_dtype)})


@wp.kernel
def check_displacement_kernel(
    x: wp.array(dtype=wp.vec3),
    x_ref: wp.array(dtype=wp.vec3),
    half_skin: float,
    # outputs
    need_rebuild: wp.array(dtype=wp.int32),
):
    """need_rebuild[0] = 1 if some |x_i - x_ref_i| > skin / 2 (plain store: all writers store the same 1)."""
    i = wp.tid()
    if wp.length_sq(x[i] - x_ref[i]) > half_skin * half_skin:
        need_rebuild[0] = 1


def grid_dims(particle_count: int, max_dim: int = 128) -> int:
    """Hash-table cells per axis for ``particle_count`` points: about ``2 N^(1/3)``, in [1, max_dim].

    With cell width ``2 r_max + skin`` a dense pack has roughly one to a few points per cell, so ~N^(1/3)
    cells per axis span it; the factor 2 leaves room for looser packs before distant cells alias.
    """
    return max(1, min(max_dim, int(math.ceil(2.0 * max(particle_count, 1) ** (1.0 / 3.0)))))


def launch_count_pairs(
    grid: wp.HashGrid,
    x: wp.array,
    bounding_radius: wp.array,
    r_max: float,
    skin: float,
    counts: wp.array,
) -> None:
    """Per-row pair counts (grid must be built on ``x`` with cell width >= ``2 r_max + skin``).

    Args:
        grid: Hash grid built on ``x``.
        x: Particle centres [m], vec3, shape (N,).
        bounding_radius: Bounding-sphere radii [m], float32, shape (N,).
        r_max: Upper bound of ``bounding_radius`` [m] (sets the query radius; baked into a captured graph).
        skin: Verlet skin [m].
        counts: Output, int32, shape (N,).
    """
    wp.launch(
        count_pairs_kernel,
        dim=x.shape[0],
        inputs=[grid.id, x, bounding_radius, float(r_max), float(skin)],
        outputs=[counts],
        device=x.device,
    )


def launch_finalize_count(
    row_start: wp.array,
    counts: wp.array,
    capacity: int,
    pair_count: wp.array,
    valid_count: wp.array,
    overflow: wp.array,
    rebuild_count: wp.array,
) -> None:
    """Total and stored pair counts, sticky overflow and build counter (all int32, shape (1,))."""
    wp.launch(
        finalize_count_kernel,
        dim=1,
        inputs=[row_start, counts, int(capacity)],
        outputs=[pair_count, valid_count, overflow, rebuild_count],
        device=counts.device,
    )


def launch_fill_pairs(
    grid: wp.HashGrid,
    x: wp.array,
    bounding_radius: wp.array,
    r_max: float,
    skin: float,
    row_start: wp.array,
    counts: wp.array,
    pair_i: wp.array,
    pair_j: wp.array,
) -> None:
    """Writes the pairs (row-major in i, j ascending) into ``pair_i`` / ``pair_j`` (int32, (capacity,))."""
    wp.launch(
        fill_pairs_kernel,
        dim=x.shape[0],
        inputs=[grid.id, x, bounding_radius, float(r_max), float(skin), row_start, counts, pair_i.shape[0]],
        outputs=[pair_i, pair_j],
        device=x.device,
    )


def launch_remap_pairs(
    pair_i: wp.array,
    pair_j: wp.array,
    valid_count: wp.array,
    old_pair_j: wp.array,
    old_row_start: wp.array,
    old_counts: wp.array,
    old_valid_count: wp.array,
    remap: wp.array,
) -> None:
    """Slot of each new pair in the previous list, or -1 (int32, shape (capacity,))."""
    wp.launch(
        remap_pairs_kernel,
        dim=remap.shape[0],
        inputs=[pair_i, pair_j, valid_count, old_pair_j, old_row_start, old_counts, old_valid_count],
        outputs=[remap],
        device=remap.device,
    )


def launch_gather_pair_data(remap: wp.array, valid_count: wp.array, src: wp.array, dst: wp.array) -> None:
    """``dst[p] = src[remap[p]]``, zero where ``remap[p] = -1`` or ``p`` is beyond the stored pairs.

    Args:
        remap: int32, shape (capacity,), from the last build.
        valid_count: int32, shape (1,), number of stored pairs ``min(pair_count, capacity)``.
        src: Per-pair data indexed by the previous list (vec3, float32 or int32), any length.
        dst: Output, same dtype, shape (capacity,); must not alias ``src``.
    """
    wp.launch(
        gather_pair_data_kernel,
        dim=dst.shape[0],
        inputs=[remap, valid_count, src],
        outputs=[dst],
        device=dst.device,
    )


def gather_pair_data(pairs: Any, old: wp.array, new: wp.array) -> None:
    """Carries per-pair data across the last ``pairs.build``: ``new[p] = old[pairs.remap[p]]``, zero for
    pairs new in that build and for unused slots. Launch-only.

    Args:
        pairs: The ``sqwarp.contacts.PairList``, right after a build.
        old: Data indexed by the previous list (vec3, float32 or int32), any length.
        new: Output, same dtype, shape (capacity,); must not alias ``old`` (double-buffer, or gather into
            a scratch array and ``wp.copy`` back).
    """
    launch_gather_pair_data(pairs.remap, pairs.valid_count, old, new)


def launch_check_displacement(x: wp.array, x_ref: wp.array, half_skin: float, need_rebuild: wp.array) -> None:
    """Sets ``need_rebuild[0] = 1`` if any particle moved more than ``half_skin`` [m] since ``x_ref``.

    The caller zeroes ``need_rebuild`` first (the kernel only ever stores 1).
    """
    wp.launch(
        check_displacement_kernel,
        dim=x.shape[0],
        inputs=[x, x_ref, float(half_skin)],
        outputs=[need_rebuild],
        device=x.device,
    )


__all__ = [
    "OBB_EPS",
    "check_displacement_kernel",
    "count_pairs_kernel",
    "fill_pairs_kernel",
    "finalize_count_kernel",
    "gather_pair_data",
    "gather_pair_data_kernel",
    "grid_dims",
    "launch_check_displacement",
    "launch_count_pairs",
    "launch_fill_pairs",
    "launch_finalize_count",
    "launch_gather_pair_data",
    "launch_remap_pairs",
    "obb_overlap",
    "remap_pairs_kernel",
]
