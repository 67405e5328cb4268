# SPDX-License-Identifier: Apache-2.0
"""Broad phase: a Verlet-style pair list of bounding spheres with a skin, built on a uniform cell grid.

A pair is an unordered particle pair ``(i, j)``, ``i < j``, whose centres are strictly closer than
``r_i + r_j + skin`` (``r`` = bounding radius, float32 comparison ``|x_j - x_i|^2 < (r_i + r_j + skin)^2``).
While no particle has moved more than ``skin / 2`` from its position at the last build, every pair of
overlapping bounding spheres is in the list, so the list is rebuilt only when
:func:`launch_check_displacement` says so.

The build is count -> exclusive scan -> fill (JAX-MD / Verlet-list style, no atomics), so the list is
deterministic and identical on CPU and GPU: pairs are stored row by row in increasing ``i``, and within each
row ``j`` is sorted ascending. Nothing in the build reads back to the host or allocates (the scan is a tiled
one with preallocated scratch), so it can be captured in a CUDA graph or run in a conditional node
(``wp.capture_if``).

Capacity is fixed. The total pair count is always stored (even when larger than the capacity) and a sticky
overflow word records the largest count that did not fit, so the host can check every K steps, grow the
list and redo the block (JAX-MD ``NeighborList.did_buffer_overflow`` protocol).

Per-pair persistent data (tangential spring, warm starts) is carried across rebuilds by ``remap``: for each
new slot the slot of the same ``(i, j)`` in the previous list, or -1 (DEM-Engine's history mapping, keyed on
``(i, j)``); :func:`launch_gather_pair_data` applies it.

Also :func:`obb_overlap`, a separating-axis test for two oriented boxes (the superquadrics' bounding boxes),
for narrow-phase culling, and, optionally, in the build itself (:func:`make_pair_kernels` with ``box=True``):
a pair must then also have overlapping bounding boxes, each inflated by ``skin / 2``, and the rebuild trigger
bounds the motion of every surface point, rotation included (:func:`launch_check_motion`). For elongated bodies
that keeps about half the pairs of the sphere test (A = 3: 6.5 instead of 11.3 per particle in a settled bed).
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


# -- cell grid ----------------------------------------------------------------------------------------------
# A uniform grid hashed by modulo onto a dims^3 table (Warp's HashGrid layout), but built with a counting sort
# (atomic per-cell counters, the allocation-free scan below, a scatter) instead of ``wp.HashGrid.build``: the
# latter's radix sort cannot be instantiated inside a CUDA conditional-node body (Warp 1.19 fails with
# "radix_sort_temp_size: invalid device ordinal", then "wp_cuda_graph_create_exec: invalid argument"), and
# the broad phase must run under ``wp.capture_if``. The order of points within a cell is therefore not
# deterministic on the GPU, which is why each pair row is sorted afterwards.


@wp.func
def _cell_hash(cx: int, cy: int, cz: int, dims: int) -> int:
    # Positive modulo, so negative coordinates wrap like positive ones.
    mx = cx % dims
    my = cy % dims
    mz = cz % dims
    if mx < 0:
        mx += dims
    if my < 0:
        my += dims
    if mz < 0:
        mz += dims
    return (mx * dims + my) * dims + mz


@wp.func
def _cell_of(p: wp.vec3, inv_w: float) -> wp.vec3i:
    return wp.vec3i(int(wp.floor(p[0] * inv_w)), int(wp.floor(p[1] * inv_w)), int(wp.floor(p[2] * inv_w)))


@wp.func
def _cell_range_hi(lo: wp.vec3i, hi: wp.vec3i) -> wp.vec3i:
    # At most 4 cells per axis (query radius <= cell width, plus the margin); the clamp also keeps a NaN or
    # huge position from producing an endless loop (the solver's finiteness check reports those).
    return wp.vec3i(wp.min(hi[0], lo[0] + 3), wp.min(hi[1], lo[1] + 3), wp.min(hi[2], lo[2] + 3))


@wp.kernel
def assign_cells_kernel(
    x: wp.array(dtype=wp.vec3),
    inv_w: float,
    dims: int,
    # outputs
    cell_count: wp.array(dtype=wp.int32),
    point_cell: wp.array(dtype=wp.int32),
    point_rank: wp.array(dtype=wp.int32),
):
    """Table cell of each point and its rank within the cell (cell_count must be zero on entry)."""
    i = wp.tid()
    c = _cell_of(x[i], inv_w)
    h = _cell_hash(c[0], c[1], c[2], dims)
    point_cell[i] = h
    point_rank[i] = wp.atomic_add(cell_count, h, 1)


@wp.kernel
def scatter_cells_kernel(
    point_cell: wp.array(dtype=wp.int32),
    point_rank: wp.array(dtype=wp.int32),
    cell_start: wp.array(dtype=wp.int32),
    # outputs
    sorted_ids: wp.array(dtype=wp.int32),
):
    """Point ids grouped by table cell: cell h holds sorted_ids[cell_start[h] + k], k < cell_count[h]."""
    i = wp.tid()
    sorted_ids[cell_start[point_cell[i]] + point_rank[i]] = i


# Relative enlargement of the query box: the cell range must cover every point that passes the float32
# distance test, also when rounding puts x_j just past x_i + query radius.
_QUERY_MARGIN = wp.constant(1.0e-5)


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


_PAIR_KERNELS: dict = {}


def make_pair_kernels(box: bool) -> tuple:
    """The ``(count, fill)`` kernels of the pair build. ``box=False``: a pair is ``|x_j - x_i| < r_i + r_j +
    skin``. ``box=True``: additionally the particles' bounding boxes, each inflated by ``skin / 2`` on every
    side, overlap (:func:`obb_overlap`); such a list stays complete while no surface point of any particle has
    moved more than ``skin / 2`` (:func:`launch_check_motion`), which for elongated bodies keeps far fewer pairs
    than the bounding spheres (whose volume is 4.7 times the box's at A = 3). Both take the same arguments
    (``q`` and ``semi_axes`` are not read by the sphere variant). Cached."""
    if bool(box) in _PAIR_KERNELS:
        return _PAIR_KERNELS[bool(box)]
    BOX = bool(box)

    @wp.func
    def is_pair(
        i: int,
        j: int,
        xi: wp.vec3,
        ri: float,
        x: wp.array(dtype=wp.vec3),
        radius: wp.array(dtype=wp.float32),
        q: wp.array(dtype=wp.quat),
        semi_axes: wp.array(dtype=wp.vec3),
        skin: float,
    ) -> int:
        cut = ri + radius[j] + skin
        if wp.length_sq(x[j] - xi) >= cut * cut:
            return 0
        if wp.static(BOX):
            s = wp.vec3(0.5 * skin)
            return obb_overlap(xi, q[i], semi_axes[i] + s, x[j], q[j], semi_axes[j] + s)
        return 1

    @wp.kernel(enable_backward=False)
    def count_pairs(
        sorted_ids: wp.array(dtype=wp.int32),
        cell_start: wp.array(dtype=wp.int32),
        cell_count: wp.array(dtype=wp.int32),
        dims: int,
        inv_w: float,
        x: wp.array(dtype=wp.vec3),
        radius: wp.array(dtype=wp.float32),
        q: wp.array(dtype=wp.quat),
        semi_axes: wp.array(dtype=wp.vec3),
        r_max: float,
        skin: float,
        # outputs
        counts: wp.array(dtype=wp.int32),
    ):
        """counts[i] = number of j > i that form a pair with i (see :func:`make_pair_kernels`)."""
        # Cell-ordered threads: neighbouring threads read neighbouring cells.
        i = sorted_ids[wp.tid()]
        xi = x[i]
        ri = radius[i]
        qr = (ri + r_max + skin) * (1.0 + _QUERY_MARGIN)
        lo = _cell_of(xi - wp.vec3(qr, qr, qr), inv_w)
        hi = _cell_range_hi(lo, _cell_of(xi + wp.vec3(qr, qr, qr), inv_w))
        c = int(0)  # noqa: UP018 (a dynamic Warp variable, mutated in the loop)
        for gx in range(lo[0], hi[0] + 1):
            for gy in range(lo[1], hi[1] + 1):
                for gz in range(lo[2], hi[2] + 1):
                    h = _cell_hash(gx, gy, gz, dims)
                    s = cell_start[h]
                    for k in range(s, s + cell_count[h]):
                        j = sorted_ids[k]
                        # Cells alias (modulo table): the distance test is what decides.
                        if j > i:
                            c += is_pair(i, j, xi, ri, x, radius, q, semi_axes, skin)
        counts[i] = c

    @wp.kernel(enable_backward=False)
    def fill_pairs(
        sorted_ids: wp.array(dtype=wp.int32),
        cell_start: wp.array(dtype=wp.int32),
        cell_count: wp.array(dtype=wp.int32),
        dims: int,
        inv_w: float,
        x: wp.array(dtype=wp.vec3),
        radius: wp.array(dtype=wp.float32),
        q: wp.array(dtype=wp.quat),
        semi_axes: wp.array(dtype=wp.vec3),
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
        i = sorted_ids[wp.tid()]
        xi = x[i]
        ri = radius[i]
        start = row_start[i]
        end = wp.min(start + counts[i], capacity)
        qr = (ri + r_max + skin) * (1.0 + _QUERY_MARGIN)
        lo = _cell_of(xi - wp.vec3(qr, qr, qr), inv_w)
        hi = _cell_range_hi(lo, _cell_of(xi + wp.vec3(qr, qr, qr), inv_w))
        n = start
        for gx in range(lo[0], hi[0] + 1):
            for gy in range(lo[1], hi[1] + 1):
                for gz in range(lo[2], hi[2] + 1):
                    h = _cell_hash(gx, gy, gz, dims)
                    s = cell_start[h]
                    for k in range(s, s + cell_count[h]):
                        j = sorted_ids[k]
                        if j > i:
                            if is_pair(i, j, xi, ri, x, radius, q, semi_axes, skin) != 0:
                                if n < end:
                                    pair_i[n] = i
                                    pair_j[n] = j
                                n += 1
        # Insertion sort of the row: the order within a cell is that of the atomic counters, a sorted row makes
        # the list identical across runs and devices and lets the remap binary-search it. Rows are short (tens).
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

    _PAIR_KERNELS[BOX] = (count_pairs, fill_pairs)
    return count_pairs, fill_pairs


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


for _dtype in (wp.vec3, wp.vec2, wp.float32, wp.int32, wp.int8):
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


@wp.kernel
def check_motion_kernel(
    x: wp.array(dtype=wp.vec3),
    x_ref: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    q_ref: wp.array(dtype=wp.quat),
    radius: wp.array(dtype=wp.float32),
    half_skin: float,
    # outputs
    need_rebuild: wp.array(dtype=wp.int32),
):
    """need_rebuild[0] = 1 if some surface point may have moved more than skin / 2: a body point at distance
    <= r (the bounding radius) from the centre moves at most |x - x_ref| + 2 r sin(theta / 2) under a
    translation and a rotation by theta, and sin(theta / 2) = |vector part of conj(q_ref) q| (either sign of q)."""
    i = wp.tid()
    dq = wp.mul(wp.quat_inverse(q_ref[i]), q[i])
    s = wp.length(wp.vec3(dq[0], dq[1], dq[2]))
    if wp.length(x[i] - x_ref[i]) + 2.0 * radius[i] * s > half_skin:
        need_rebuild[0] = 1


# Exclusive scan of the row counts. Warp's ``wp.utils.array_scan`` allocates CUB temporary storage on CUDA,
# which a conditional-node body graph (``wp.capture_if``) rejects ("unsupported operation (memory
# allocation)"), so the build uses this allocation-free tiled scan: each level scans tiles of SCAN_TILE
# counts and writes one sum per tile, the tile sums are scanned the same way (one level per factor
# SCAN_TILE of N), and the offsets are added back level by level. Integer arithmetic: exact, deterministic.
SCAN_TILE = wp.constant(1024)
SCAN_BLOCK_DIM = 256


@wp.kernel
def tile_scan_kernel(
    src: wp.array(dtype=wp.int32),
    # outputs
    dst: wp.array(dtype=wp.int32),
    tile_sums: wp.array(dtype=wp.int32),
):
    """Exclusive scan within each tile of SCAN_TILE elements, and each tile's total (zero-padded tail)."""
    b = wp.tid()
    t = wp.tile_load(src, shape=SCAN_TILE, offset=b * SCAN_TILE)
    wp.tile_store(dst, wp.tile_scan_exclusive(t), offset=b * SCAN_TILE)
    wp.tile_store(tile_sums, wp.tile_sum(t), offset=b)


@wp.kernel
def add_tile_offsets_kernel(
    offsets: wp.array(dtype=wp.int32),
    # outputs
    dst: wp.array(dtype=wp.int32),
):
    """dst[i] += offsets[i // SCAN_TILE]: turns per-tile scans into a global one."""
    i = wp.tid()
    dst[i] = dst[i] + offsets[i // SCAN_TILE]


def scan_scratch(n: int, device) -> list[tuple[wp.array, wp.array]]:
    """Scratch arrays for :func:`launch_exclusive_scan` of ``n`` int32 values: per level above the first,
    (tile sums of the level below, their scan); plus a final 1-element sink. Allocate once, outside any
    capture."""
    levels = []
    m = n
    while m > SCAN_TILE:
        m = (m + SCAN_TILE - 1) // SCAN_TILE
        levels.append((wp.zeros(m, dtype=wp.int32, device=device), wp.zeros(m, dtype=wp.int32, device=device)))
    levels.append((wp.zeros(1, dtype=wp.int32, device=device), None))
    return levels


def launch_exclusive_scan(src: wp.array, dst: wp.array, scratch: list[tuple[wp.array, wp.array]]) -> None:
    """``dst[i] = sum(src[:i])`` for int32 arrays of length n (n >= 1), without allocating (capturable, also
    inside conditional nodes).

    Args:
        src: int32, shape (n,).
        dst: Output, int32, shape (n,); must not alias ``src``.
        scratch: From ``scan_scratch(n, device)``.
    """
    device = dst.device
    level_src = [src] + [s for s, _ in scratch[:-1]]
    level_dst = [dst] + [e for _, e in scratch[:-1]]
    level_sums = [s for s, _ in scratch]
    for a, d, sums in zip(level_src, level_dst, level_sums, strict=True):
        tiles = (a.shape[0] + SCAN_TILE - 1) // SCAN_TILE
        wp.launch_tiled(
            tile_scan_kernel,
            dim=[tiles],
            inputs=[a],
            outputs=[d, sums],
            block_dim=SCAN_BLOCK_DIM,
            device=device,
        )
    for lvl in range(len(level_dst) - 2, -1, -1):
        d = level_dst[lvl]
        wp.launch(add_tile_offsets_kernel, dim=d.shape[0], inputs=[level_dst[lvl + 1]], outputs=[d], device=device)


def grid_dims(particle_count: int, max_dim: int = 128) -> int:
    """Table cells per axis for ``particle_count`` points: about ``2 N^(1/3)``, in [4, max_dim].

    With cell width ``2 r_max + skin`` a dense pack has roughly one to a few points per cell, so ~N^(1/3)
    cells per axis span it; the factor 2 leaves room for looser packs before distant cells alias. At least
    4, so that the up to 4 cells a query visits per axis are distinct table entries (no double counting).
    """
    return max(4, min(max_dim, int(math.ceil(2.0 * max(particle_count, 1) ** (1.0 / 3.0)))))


class CellGrid:
    """Uniform grid of the particle centres, hashed onto a ``dims^3`` table, built without allocation.

    Args:
        particle_count: Number of points N (fixed).
        dims: Table cells per axis (see :func:`grid_dims`; at least 4).
        device: Warp device.
    """

    def __init__(self, particle_count: int, dims: int, device) -> None:
        if dims < 4:
            raise ValueError(f"dims must be >= 4, got {dims}")
        n = max(int(particle_count), 1)
        self.dims = int(dims)
        """Table cells per axis."""
        self.cell_width = 1.0
        """Cell width of the last build [m]."""
        cells = self.dims**3
        self.cell_count = wp.zeros(cells, dtype=wp.int32, device=device)
        """Points per table cell, int32, shape (dims^3,)."""
        self.cell_start = wp.zeros(cells, dtype=wp.int32, device=device)
        """First slot of each table cell in ``sorted_ids``, int32, shape (dims^3,)."""
        self.sorted_ids = wp.zeros(n, dtype=wp.int32, device=device)
        """Point ids grouped by table cell, int32, shape (N,)."""
        self.point_cell = wp.zeros(n, dtype=wp.int32, device=device)
        self.point_rank = wp.zeros(n, dtype=wp.int32, device=device)
        self._scan_scratch = scan_scratch(cells, device)

    def build(self, x: wp.array, cell_width: float) -> None:
        """Bins the points ``x`` (vec3, shape (N,)) [m] into cells of width ``cell_width`` [m] (a Python
        scalar, baked into a captured graph). Launch-only: memset, two kernels and the tiled scan."""
        self.cell_width = float(cell_width)
        d = x.device
        self.cell_count.zero_()
        wp.launch(
            assign_cells_kernel,
            dim=x.shape[0],
            inputs=[x, 1.0 / self.cell_width, self.dims],
            outputs=[self.cell_count, self.point_cell, self.point_rank],
            device=d,
        )
        launch_exclusive_scan(self.cell_count, self.cell_start, self._scan_scratch)
        wp.launch(
            scatter_cells_kernel,
            dim=x.shape[0],
            inputs=[self.point_cell, self.point_rank, self.cell_start],
            outputs=[self.sorted_ids],
            device=d,
        )

    def query_args(self) -> list:
        """Leading arguments of the query kernels: sorted_ids, cell_start, cell_count, dims, 1 / width."""
        return [self.sorted_ids, self.cell_start, self.cell_count, self.dims, 1.0 / self.cell_width]


_EMPTY: dict = {}


def _box_args(x: wp.array, q: wp.array | None, semi_axes: wp.array | None) -> tuple[bool, list]:
    # the box variant needs orientations and semi-axes; the sphere variant gets empty arrays it never reads
    # (made once per device: nothing is created while a graph is being captured after the first build)
    if (q is None) != (semi_axes is None):
        raise ValueError("the box filter needs both q and semi_axes")
    if q is None:
        key = str(x.device)
        if key not in _EMPTY:
            _EMPTY[key] = [wp.empty(0, dtype=wp.quat, device=x.device), wp.empty(0, dtype=wp.vec3, device=x.device)]
        return False, _EMPTY[key]
    if q.shape[0] != x.shape[0] or semi_axes.shape[0] != x.shape[0]:
        raise ValueError(f"expected {x.shape[0]} orientations and semi-axes, got {q.shape}, {semi_axes.shape}")
    return True, [q, semi_axes]


def launch_count_pairs(
    grid: CellGrid,
    x: wp.array,
    bounding_radius: wp.array,
    r_max: float,
    skin: float,
    counts: wp.array,
    q: wp.array | None = None,
    semi_axes: wp.array | None = None,
) -> None:
    """Per-row pair counts (grid must be built on ``x`` with cell width >= ``2 r_max + skin``).

    Args:
        grid: Cell grid built on ``x``.
        x: Particle centres [m], vec3, shape (N,).
        bounding_radius: Bounding-sphere radii [m], float32, shape (N,).
        r_max: Upper bound of ``bounding_radius`` [m] (sets the query radius; baked into a captured graph).
        skin: Verlet skin [m].
        counts: Output, int32, shape (N,).
        q, semi_axes: Orientations (quat, (N,)) and semi-axes [m] (vec3, (N,)): given, pairs must also pass
            the inflated box test (:func:`make_pair_kernels`).
    """
    if 2.0 * r_max + skin > grid.cell_width * (1.0 + 1.0e-6):
        raise ValueError(f"cell width {grid.cell_width} < 2 r_max + skin = {2.0 * r_max + skin}")
    box, extra = _box_args(x, q, semi_axes)
    wp.launch(
        make_pair_kernels(box)[0],
        dim=x.shape[0],
        inputs=[*grid.query_args(), x, bounding_radius, *extra, float(r_max), float(skin)],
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
    grid: CellGrid,
    x: wp.array,
    bounding_radius: wp.array,
    r_max: float,
    skin: float,
    row_start: wp.array,
    counts: wp.array,
    pair_i: wp.array,
    pair_j: wp.array,
    q: wp.array | None = None,
    semi_axes: wp.array | None = None,
) -> None:
    """Writes the pairs (row-major in i, j ascending) into ``pair_i`` / ``pair_j`` (int32, (capacity,));
    ``q``/``semi_axes`` as for :func:`launch_count_pairs`."""
    box, extra = _box_args(x, q, semi_axes)
    wp.launch(
        make_pair_kernels(box)[1],
        dim=x.shape[0],
        inputs=[
            *grid.query_args(),
            x,
            bounding_radius,
            *extra,
            float(r_max),
            float(skin),
            row_start,
            counts,
            pair_i.shape[0],
        ],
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
        src: Per-pair data indexed by the previous list (vec3, vec2, float32 or int32), any length.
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
        pairs: The ``sqwarp.pairlist.PairList``, right after a build.
        old: Data indexed by the previous list (vec3, vec2, float32, int32 or int8), any length.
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


def launch_check_motion(
    x: wp.array,
    x_ref: wp.array,
    q: wp.array,
    q_ref: wp.array,
    bounding_radius: wp.array,
    half_skin: float,
    need_rebuild: wp.array,
) -> None:
    """Sets ``need_rebuild[0] = 1`` if any surface point may have moved more than ``half_skin`` [m] since
    ``x_ref``/``q_ref`` (translation plus rotation, :func:`check_motion_kernel`): the rebuild trigger of a list
    built with the box filter. The caller zeroes ``need_rebuild`` first."""
    wp.launch(
        check_motion_kernel,
        dim=x.shape[0],
        inputs=[x, x_ref, q, q_ref, bounding_radius, float(half_skin)],
        outputs=[need_rebuild],
        device=x.device,
    )


__all__ = [
    "OBB_EPS",
    "CellGrid",
    "assign_cells_kernel",
    "scatter_cells_kernel",
    "add_tile_offsets_kernel",
    "check_displacement_kernel",
    "check_motion_kernel",
    "finalize_count_kernel",
    "gather_pair_data",
    "gather_pair_data_kernel",
    "grid_dims",
    "launch_check_displacement",
    "launch_check_motion",
    "launch_count_pairs",
    "launch_exclusive_scan",
    "launch_fill_pairs",
    "launch_finalize_count",
    "launch_gather_pair_data",
    "launch_remap_pairs",
    "make_pair_kernels",
    "obb_overlap",
    "remap_pairs_kernel",
    "scan_scratch",
    "tile_scan_kernel",
]
