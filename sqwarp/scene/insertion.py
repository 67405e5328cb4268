# SPDX-License-Identifier: Apache-2.0
"""Random sequential insertion: non-overlapping particles placed at random in a region, tested exactly.

The dense alternative to the bounding-sphere lattice of :func:`sqwarp.scene.packing.lattice_pack` for the first
step of a deposition (``deposition.insertion = "random"``). A lattice spaced by bounding spheres wastes most of its
volume on elongated and flat particles (an A3-B2 ellipsoid fills 6 % of its bounding cube), so a tall column of
them starts metres above the floor; here the particles are placed where they fit, so the inserted column stands
about ``0.7 H / packing`` tall (``packing`` the insertion's packing fraction).

Algorithm (random sequential addition, in rounds):

1. draw a batch of candidates: the orientation first (uniform on SO(3), or the prescribed tilt), then the centre
   uniformly among the positions where the particle lies inside the region (its exact half-extents along x, y, z
   for a box, its exact radial support for a cylinder, :func:`sqwarp.metrics.support_function`);
2. test the placed particles and the batch together with the solver's own narrow phase
   (:meth:`sqwarp.solver.Solver.contact_geometry`: bounding-sphere and box filters, deepest-point solve) on
   particles enlarged by ``1 + gap``, so any two kept particles are apart by a margin far above the float32
   resolution of the test;
3. keep a candidate that touches no placed particle and no earlier candidate of the batch that was kept
   (sequential addition in the order drawn, :func:`_sequential_keep`; independent of thread order), append the
   kept ones and repeat.

When a round keeps less than :data:`MIN_ACCEPT` of its candidates (the region is close to jammed), the region
grows upward by a tenth of its height and the candidates are drawn from the new top slab (and one bounding
diameter below it) on, so the insertion always ends; the report says how often. Deterministic for a seed on the
CPU (the test is Warp's, the draws NumPy's).

Host code: NumPy draws, the device narrow phase through the solver (Warp is imported when the insertion runs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from sqwarp.shapes import Superquadric

MIN_ACCEPT = 0.02
"""A round that keeps fewer than this fraction of its candidates grows the region (see the module docstring)."""
GROWTH = 0.1
"""Relative height added to the region when it grows."""
DEFAULT_GAP = 0.01
"""Relative enlargement of the particles in the overlap test: kept particles are apart by about this fraction of
their semi-axes (a float32 deepest-point solve resolves overlaps to about 1e-6 of a particle's size)."""


@dataclass(frozen=True)
class InsertionRegion:
    """Where particles are inserted: the box ``[lo, hi]`` [m], or, with ``radius``, the vertical cylinder of that
    radius about ``(centre_x, centre_y)`` between ``lo[2]`` and ``hi[2]`` (``lo``/``hi`` then bound it in x, y)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    radius: float | None = None
    centre: tuple[float, float] | None = None

    def volume(self) -> float:
        """Volume of the region [m^3]."""
        h = self.hi[2] - self.lo[2]
        if self.radius is not None:
            return math.pi * self.radius**2 * h
        return (self.hi[0] - self.lo[0]) * (self.hi[1] - self.lo[1]) * h


@dataclass
class Insertion:
    """The inserted particles and what the insertion did."""

    x: np.ndarray
    """(N, 3) float64 centres [m]."""
    q: np.ndarray
    """(N, 4) float64 unit quaternions (x, y, z, w), body-to-world."""
    report: dict = field(default_factory=dict)
    """``method``, ``count``, ``requested``, ``rounds``, ``candidates``, ``region_top`` [m] (the final height
    of the region), ``top`` [m] (the highest particle top), ``packing_fraction`` (particle volume over the region
    below ``top``), ``growths`` (times the region grew), ``gap``."""


def _draw(
    shape: Superquadric, count: int, region: InsertionRegion, z_lo: float, orientation, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` candidates ``(x, q)`` lying inside ``region`` with centres above ``z_lo``; fewer where a drawn
    orientation does not fit the region at all (never for the study's regions)."""
    from sqwarp.metrics import axis_extents, support_function
    from sqwarp.quat import rotation_matrices
    from sqwarp.scene.packing import orientations

    q = orientations(count, orientation, rng)
    semi = np.tile([shape.a, shape.b, shape.c], (count, 1))
    expo = np.tile([shape.m, shape.n], (count, 1))
    e = axis_extents(q, semi, expo)
    lo, hi = np.asarray(region.lo, np.float64), np.asarray(region.hi, np.float64)
    lo_c = lo + e
    lo_c[:, 2] = np.maximum(lo_c[:, 2], z_lo)
    hi_c = hi - e
    u = rng.uniform(0.0, 1.0, (count, 3))
    x = lo_c + u * (hi_c - lo_c)
    ok = np.all(hi_c >= lo_c, axis=1)
    if region.radius is not None:
        # uniform over the disc the centre may occupy: r = R_c sqrt(U), with R_c the radius at which the
        # particle's support along the radial direction just reaches the wall (checked exactly after the draw)
        cx, cy = region.centre
        phi = 2.0 * np.pi * u[:, 0]
        radial = np.stack([np.cos(phi), np.sin(phi), np.zeros(count)], axis=1)
        R = rotation_matrices(q)
        h = support_function(np.einsum("nji,nj->ni", R, radial), semi, expo)
        r = (region.radius - h) * np.sqrt(u[:, 1])
        x[:, 0] = cx + r * radial[:, 0]
        x[:, 1] = cy + r * radial[:, 1]
        ok &= region.radius - h >= 0.0
    return x[ok], q[ok]


def _touching(shape: Superquadric, x: np.ndarray, q: np.ndarray, gap: float, device: str) -> np.ndarray:
    """The pairs ``(i, j)``, ``i < j``, of particles enlarged by ``1 + gap`` that touch, by the solver's narrow
    phase (pair list with the box filter, deepest-point solves from the centre line)."""
    from sqwarp.model import Model
    from sqwarp.solver import Solver
    from sqwarp.state import State

    big = replace(shape, a=shape.a * (1.0 + gap), b=shape.b * (1.0 + gap), c=shape.c * (1.0 + gap))
    n = len(x)
    model = Model.from_shapes([big] * n, device=device, gravity=(0.0, 0.0, 0.0))
    state = State(n, device)
    state.set_from_numpy(x, q)
    capacity = max(64, 16 * n)
    while True:
        solver = Solver(model, 1.0, skin=1e-6 * big.bounding_radius, capacity=capacity, pair_filter="box")
        geom = solver.contact_geometry(state)
        if not solver.pairs.overflowed():
            break
        capacity *= 2
    cnt = int(min(solver.pairs.pair_count.numpy()[0], solver.pairs.capacity))
    touch = geom.status.numpy()[:cnt] == 1
    pi = solver.pairs.pair_i.numpy()[:cnt][touch].astype(np.int64)
    pj = solver.pairs.pair_j.numpy()[:cnt][touch].astype(np.int64)
    return np.stack([np.minimum(pi, pj), np.maximum(pi, pj)], axis=1)


def _sequential_keep(pairs: np.ndarray, n0: int, k: int) -> np.ndarray:
    """Which of the ``k`` candidates (indices ``n0 ..``) sequential addition in index order keeps: one that
    touches no placed particle (index < ``n0``) and no earlier candidate that was kept. ``pairs``: (P, 2) touching
    pairs ``i < j``. Returns a (k,) bool mask."""
    keep = np.ones(k, bool)
    i, j = pairs[:, 0], pairs[:, 1]
    cand = j >= n0
    keep[j[cand & (i < n0)] - n0] = False  # touches a placed particle
    among = cand & (i >= n0)
    if not np.any(among):
        return keep
    ci, cj = i[among] - n0, j[among] - n0  # ci < cj: the earlier candidate ci decides about cj if it is kept
    order = np.lexsort((ci, cj))
    ci, cj = ci[order], cj[order]
    start = np.searchsorted(cj, np.arange(k), "left")
    stop = np.searchsorted(cj, np.arange(k), "right")
    for c in np.unique(cj):
        if keep[c] and np.any(keep[ci[start[c] : stop[c]]]):
            keep[c] = False
    return keep


def random_insertion(
    shape: Superquadric,
    count: int,
    region: InsertionRegion,
    *,
    rng: np.random.Generator | int | None,
    orientation: str | float | None = "random",
    device: str = "cpu",
    gap: float = DEFAULT_GAP,
    max_rounds: int = 400,
) -> Insertion:
    """Insert ``count`` non-overlapping particles of ``shape`` at random into ``region`` (module docstring).

    Args:
        shape: The particles' shape.
        count: Particles to insert, >= 1.
        region: Box or cylinder to insert into; it grows upward if it cannot hold ``count``.
        rng: Generator (or integer seed) for the orientations and positions.
        orientation: ``"random"`` (uniform on SO(3)), a tilt angle [deg] of the long axis above +x in the xz
            plane (:func:`sqwarp.scene.packing.tilt_quaternion`), or ``None`` (identity).
        device: Warp device of the overlap test.
        gap: Relative enlargement of the particles in the overlap test, in [0, 0.5].
        max_rounds: Rounds before giving up (RuntimeError; not reached by a region that grows).

    Returns:
        An :class:`Insertion`, its particles in insertion order.
    """
    from sqwarp.scene.packing import _as_rng

    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    if not (0.0 <= float(gap) <= 0.5):
        raise ValueError(f"gap must lie in [0, 0.5] (relative enlargement), got {gap!r}")
    g = _as_rng(rng)
    x = np.zeros((0, 3))
    q = np.zeros((0, 4))
    z_lo, candidates, growths, rounds = region.lo[2], 0, 0, 0
    two_rb = 2.0 * shape.bounding_radius * (1.0 + gap)
    while len(x) < count:
        rounds += 1
        if rounds > max_rounds:
            raise RuntimeError(f"random insertion placed {len(x)} of {count} particles in {max_rounds} rounds")
        want = count - len(x)
        batch = int(min(max(2 * want, 64), 20000))
        cx, cq = _draw(shape, batch, region, z_lo, orientation, g)
        candidates += batch
        n0 = len(x)
        allx, allq = np.concatenate([x, cx]), np.concatenate([q, cq])
        pairs = _touching(shape, allx, allq, gap, device)
        keep = _sequential_keep(pairs, n0, len(cx))
        kx, kq = cx[keep][:want], cq[keep][:want]
        x, q = np.concatenate([x, kx]), np.concatenate([q, kq])
        if len(x) < count and len(kx) < MIN_ACCEPT * batch:
            # nearly jammed: add a slab on top and draw from it (and one bounding diameter below it) on
            h = region.hi[2] - region.lo[2]
            top = region.hi[2] + GROWTH * h
            z_lo = max(region.lo[2], region.hi[2] - two_rb)
            region = replace(region, hi=(region.hi[0], region.hi[1], top))
            growths += 1
    from sqwarp.metrics import axis_extents

    e = axis_extents(q, np.tile([shape.a, shape.b, shape.c], (len(q), 1)), np.tile([shape.m, shape.n], (len(q), 1)))
    top = float(np.max(x[:, 2] + e[:, 2]))
    below = replace(region, hi=(region.hi[0], region.hi[1], top))
    report = {
        "method": "random",
        "count": int(len(x)),
        "requested": int(count),
        "rounds": rounds,
        "candidates": candidates,
        "region_top": float(region.hi[2]),
        "top": top,
        "packing_fraction": len(x) * shape.volume / below.volume(),
        "growths": growths,
        "gap": float(gap),
    }
    return Insertion(x=x, q=q, report=report)


def insertion_height(count: int, shape: Superquadric, footprint: float, packing: float) -> float:
    """Height [m] of a region of ``footprint`` [m^2] that ``count`` particles fill at ``packing``."""
    return count * shape.volume / (packing * footprint)


__all__: Sequence[str] = ["Insertion", "InsertionRegion", "insertion_height", "random_insertion"]
