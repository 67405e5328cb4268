# SPDX-License-Identifier: Apache-2.0
"""Host-side generation of non-overlapping initial particle sets for deposition, and box walls.

Packing rule (:func:`lattice_pack`): particle centres sit on a simple cubic lattice of spacing
``s = spacing_factor * 2 * r_b``, with ``r_b`` the largest exact bounding-sphere radius of the shapes
(:attr:`sqwarp.shapes.Superquadric.bounding_radius`). Two bounding spheres whose centres are ``>= 2 r_b``
apart cannot intersect, and each particle lies inside its bounding sphere whatever its orientation, so the set
is non-overlapping for *any* orientations. An optional positional jitter moves each centre by at most half the
slack ``s - 2 r_b``, which keeps every centre distance ``>= 2 r_b`` (and every bounding sphere inside the
region).

The lattice is filled bottom-up (increasing z), row by row (increasing y), then along x, so a partial last
layer is a set of complete rows from the ``y_lo`` side. It is centred in x and y and starts at the bottom of
the region in z.

Orientation conventions (quaternions (x, y, z, w), body-to-world, float64):

* ``"random"``: uniform on SO(3) (normalised 4-D standard normal samples: the normalised Gaussian is
  uniform on S^3, and the 2:1 covering S^3 -> SO(3) maps that measure to the Haar measure).
* a number ``theta`` [deg]: the long axis (body z) lies in the xz plane at angle ``theta`` above the +x axis,
  ``R e_z = (cos theta, 0, sin theta)``: a rotation about +y by ``90 deg - theta`` (the orientation series of
  Jin et al., theta measured from the horizontal x axis). ``theta = 90`` is upright, ``theta = 0`` lies
  along x.
* ``None``: identity (body axes = world axes, long axis vertical).

Host code, NumPy only (``import sqwarp.scene`` does not import Warp).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from sqwarp.shapes import Superquadric

if TYPE_CHECKING:
    from sqwarp.model import PlaneWall

Orientation = str | float | None


# ----------------------------------------------------------------------------------------------- validation
def _as_rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, numbers.Integral):
        return np.random.default_rng(rng)
    raise ValueError(f"rng must be a numpy.random.Generator or an integer seed, got {type(rng).__name__}")


def _as_box(region_lo: Sequence[float], region_hi: Sequence[float], what: str) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(region_lo, np.float64)
    hi = np.asarray(region_hi, np.float64)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"{what} corners must be 3-vectors [m], got shapes {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"{what} corners must be finite, got {lo.tolist()} and {hi.tolist()}")
    if not np.all(hi > lo):
        raise ValueError(f"{what} is empty: need hi > lo in every component, got lo={lo.tolist()}, hi={hi.tolist()}")
    return lo, hi


def _shape_list(shape_or_shapes: Superquadric | Sequence[Superquadric]) -> tuple[list[Superquadric], bool]:
    """The shapes as a list and whether one shape was given (``True``) or one per particle (``False``)."""
    if isinstance(shape_or_shapes, Superquadric):
        return [shape_or_shapes], True
    shapes = list(shape_or_shapes)
    if not all(isinstance(s, Superquadric) for s in shapes):
        raise ValueError("shape_or_shapes must be a Superquadric or a sequence of Superquadric (one per particle)")
    return shapes, False


# ------------------------------------------------------------------------------------------------ rotations
def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton products ``p q`` of (..., 4) arrays in (x, y, z, w) order."""
    pv, pw = p[..., :3], p[..., 3:]
    qv, qw = q[..., :3], q[..., 3:]
    v = pw * qv + qw * pv + np.cross(pv, qv)
    w = pw * qw - np.sum(pv * qv, axis=-1, keepdims=True)
    return np.concatenate([v, w], axis=-1)


def _canonical(q: np.ndarray) -> np.ndarray:
    """Unit quaternions with w >= 0 (q and -q are the same rotation)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0.0, -q, q)


def random_quaternions(count: int, rng: np.random.Generator | int | None) -> np.ndarray:
    """``count`` rotations drawn uniformly from SO(3) (Haar measure).

    Args:
        count: Number of rotations, >= 0.
        rng: Generator (or integer seed) for the samples.

    Returns:
        (count, 4) float64 unit quaternions (x, y, z, w), w >= 0.
    """
    g = _as_rng(rng)
    q = g.standard_normal((int(count), 4))
    # a normalised 4-D Gaussian is uniform on S^3; resample the (probability ~0) near-zero draws
    small = np.linalg.norm(q, axis=1) < 1e-12
    while np.any(small):
        q[small] = g.standard_normal((int(small.sum()), 4))
        small = np.linalg.norm(q, axis=1) < 1e-12
    return _canonical(q)


def tilt_quaternion(theta_deg: float) -> np.ndarray:
    """The rotation that puts the body z axis at ``theta_deg`` above +x in the xz plane,
    ``R e_z = (cos theta, 0, sin theta)``: a rotation about +y by ``90 deg - theta``.

    Returns:
        (4,) float64 unit quaternion (x, y, z, w).
    """
    t = float(theta_deg)
    if not math.isfinite(t):
        raise ValueError(f"orientation angle must be finite [deg], got {theta_deg!r}")
    half = 0.5 * math.radians(90.0 - t)
    return _canonical(np.array([0.0, math.sin(half), 0.0, math.cos(half)]))


def orientations(count: int, orientation: Orientation, rng: np.random.Generator) -> np.ndarray:
    """``count`` quaternions for an orientation setting (module docstring): ``"random"`` (uniform on SO(3), drawn
    from ``rng``), a tilt angle [deg] (all the same, :func:`tilt_quaternion`) or ``None`` (identity).

    Returns:
        (count, 4) float64 unit quaternions (x, y, z, w).
    """
    if isinstance(orientation, str):
        return random_quaternions(count, rng)
    if orientation is None:
        return np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (count, 1))
    return np.tile(tilt_quaternion(float(orientation)), (count, 1))


def _small_rotations(count: int, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Rotations about uniformly random axes by angles uniform in [0, max_deg]."""
    axis = rng.standard_normal((count, 3))
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-300)
    half = 0.5 * np.radians(rng.uniform(0.0, max_deg, count))[:, None]
    return np.concatenate([axis * np.sin(half), np.cos(half)], axis=1)


# -------------------------------------------------------------------------------------------------- lattice
def lattice_capacity(
    bounding_radius: float,
    region_lo: Sequence[float],
    region_hi: Sequence[float],
    *,
    spacing_factor: float = 1.02,
    jitter: float = 0.0,
) -> tuple[int, int, int]:
    """Lattice sites ``(nx, ny, nz)`` of :func:`lattice_pack` that fit a box region.

    Args:
        bounding_radius: Largest bounding-sphere radius r_b [m], > 0.
        region_lo, region_hi: Opposite corners of the region [m], ``hi > lo`` componentwise.
        spacing_factor: Lattice spacing in units of ``2 r_b`` [-], > 1.
        jitter: Positional jitter as a fraction of the spacing slack, in [0, 1].

    Returns:
        Sites along x, y, z (0 along an axis where not even one bounding sphere fits).
    """
    lo, hi = _as_box(region_lo, region_hi, "region")
    spacing, margin = _spacing_margin(bounding_radius, spacing_factor, jitter)
    free = hi - lo - 2.0 * margin
    # the relative 1e-9 keeps a region sized exactly to k sites from losing one to round-off
    n = np.where(free >= -1e-9 * spacing, np.floor(free / spacing + 1e-9) + 1.0, 0.0)
    return int(n[0]), int(n[1]), int(n[2])


def _spacing_margin(bounding_radius: float, spacing_factor: float, jitter: float) -> tuple[float, float]:
    r = float(bounding_radius)
    if not (math.isfinite(r) and r > 0.0):
        raise ValueError(f"bounding radius must be finite and > 0 [m], got {bounding_radius!r}")
    f = float(spacing_factor)
    if not (math.isfinite(f) and f > 1.0):
        raise ValueError(f"spacing_factor must be finite and > 1 (units of 2 r_b), got {spacing_factor!r}")
    j = float(jitter)
    if not (0.0 <= j <= 1.0):
        raise ValueError(f"jitter must lie in [0, 1] (fraction of the spacing slack), got {jitter!r}")
    spacing = 2.0 * r * f
    # a jittered centre moves at most j (s - 2 r) / 2, so its bounding sphere stays within r + that of a face
    margin = r + 0.5 * j * (spacing - 2.0 * r)
    return spacing, margin


def lattice_pack(
    shape_or_shapes: Superquadric | Sequence[Superquadric],
    region_lo: Sequence[float],
    region_hi: Sequence[float],
    count: int | None = None,
    *,
    rng: np.random.Generator | int | None,
    orientation: Orientation = "random",
    spacing_factor: float = 1.02,
    jitter: float = 0.0,
    orientation_jitter_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Non-overlapping particle positions and orientations on a simple cubic lattice in a box region.

    See the module docstring for the packing rule, fill order and orientation conventions. Every particle's
    bounding sphere lies inside the region and no two bounding spheres intersect (so no two particles do).

    Args:
        shape_or_shapes: One :class:`Superquadric` for all particles, or a sequence of them, one per particle
            (then ``count`` defaults to, and must equal, its length); the spacing uses the largest bounding
            radius.
        region_lo, region_hi: Opposite corners of the box the particles must lie in [m], ``hi > lo``.
        count: Number of particles; ``None`` fills every lattice site (or one per given shape).
        rng: Generator (or integer seed) for random orientations and jitter.
        orientation: ``"random"`` (uniform on SO(3)), a tilt angle [deg] of the long axis above +x in the xz
            plane, or ``None`` (identity).
        spacing_factor: Lattice spacing in units of ``2 r_b`` [-], > 1 (1.01-1.05 gives a compact pack).
        jitter: Positional jitter, a fraction in [0, 1] of the largest displacement that keeps bounding
            spheres apart (half the slack ``s - 2 r_b``); the displacement is uniform in a ball of that
            radius. The region margin grows with it, so the region may hold fewer sites.
        orientation_jitter_deg: If > 0, each orientation is followed by a rotation about a uniformly random
            axis by an angle uniform in [0, this] [deg] (applied in the world frame).

    Returns:
        ``(positions, quaternions)``: (N, 3) float64 centres [m] and (N, 4) float64 unit quaternions
        (x, y, z, w), body-to-world, w >= 0.

    Raises:
        ValueError: invalid arguments, an empty region, or ``count`` larger than the number of sites (the
            message says how many fit).
    """
    shapes, single = _shape_list(shape_or_shapes)
    if not single:
        if count is not None and int(count) != len(shapes):
            raise ValueError(f"count={count} but {len(shapes)} shapes were given (one per particle)")
        count = len(shapes)
    if count is not None:
        if isinstance(count, bool) or not isinstance(count, numbers.Integral) or count < 0:
            raise ValueError(f"count must be a non-negative integer or None, got {count!r}")
        count = int(count)
    if not single and count == 0:
        return np.zeros((0, 3)), np.zeros((0, 4))
    r_b = max(s.bounding_radius for s in shapes)
    lo, hi = _as_box(region_lo, region_hi, "region")
    g = _as_rng(rng)
    if isinstance(orientation, str):
        if orientation != "random":
            raise ValueError(f'orientation must be "random", an angle [deg] or None, got {orientation!r}')
    elif orientation is not None and (isinstance(orientation, bool) or not isinstance(orientation, numbers.Real)):
        raise ValueError(f'orientation must be "random", an angle [deg] or None, got {orientation!r}')
    oj = float(orientation_jitter_deg)
    if not (math.isfinite(oj) and oj >= 0.0):
        raise ValueError(f"orientation_jitter_deg must be finite and >= 0, got {orientation_jitter_deg!r}")

    spacing, margin = _spacing_margin(r_b, spacing_factor, jitter)
    nx, ny, nz = lattice_capacity(r_b, lo, hi, spacing_factor=spacing_factor, jitter=jitter)
    capacity = nx * ny * nz
    size = (hi - lo).tolist()
    if capacity == 0:
        raise ValueError(
            f"region {size} m holds no particle: each side must be >= 2 x (r_b + jitter margin) = "
            f"{2.0 * margin:.6g} m (bounding radius r_b = {r_b:.6g} m)"
        )
    n = capacity if count is None else count
    if n > capacity:
        raise ValueError(
            f"count={n} does not fit: region {size} m holds only {capacity} particles "
            f"({nx} x {ny} x {nz} lattice, spacing {spacing:.6g} m = {spacing_factor} x 2 r_b, "
            f"r_b = {r_b:.6g} m)"
        )

    # centred in x and y, resting on the bottom of the region in z
    start = lo + margin
    used = (np.array([nx, ny, nz]) - 1) * spacing
    start[:2] = lo[:2] + 0.5 * ((hi - lo)[:2] - used[:2])
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    sites = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)[:n]
    pos = start + sites * spacing
    if jitter > 0.0 and n > 0:
        # uniform in a ball of radius jitter * slack / 2: direction uniform, radius ~ u^(1/3)
        d = g.standard_normal((n, 3))
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        rad = 0.5 * float(jitter) * (spacing - 2.0 * r_b) * g.uniform(0.0, 1.0, n) ** (1.0 / 3.0)
        pos = pos + d * rad[:, None]

    quat = orientations(n, orientation, g)
    if oj > 0.0 and n > 0:
        quat = _canonical(_quat_mul(_small_rotations(n, oj, g), quat))
    return pos.astype(np.float64), quat.astype(np.float64)


# -------------------------------------------------------------------------------------------------- walls
def box_walls(lo: Sequence[float], hi: Sequence[float], *, top: bool = False) -> list[PlaneWall]:
    """Plane walls of an open (or closed) box with inward normals.

    Args:
        lo, hi: Opposite corners of the box [m], ``hi > lo``.
        top: Also add a lid at ``z = hi[2]`` facing down.

    Returns:
        ``[floor (z = lo_z, +z), x_lo (+x), x_hi (-x), y_lo (+y), y_hi (-y)]`` (+ ``top`` (-z)), named so.
    """
    from sqwarp.model import PlaneWall  # the model brings Warp: imported when walls are built, not with the module

    lo_, hi_ = _as_box(lo, hi, "box")
    lo3 = tuple(float(c) for c in lo_)
    hi3 = tuple(float(c) for c in hi_)
    walls = [
        PlaneWall(point=lo3, normal=(0.0, 0.0, 1.0), name="floor"),
        PlaneWall(point=lo3, normal=(1.0, 0.0, 0.0), name="x_lo"),
        PlaneWall(point=hi3, normal=(-1.0, 0.0, 0.0), name="x_hi"),
        PlaneWall(point=lo3, normal=(0.0, 1.0, 0.0), name="y_lo"),
        PlaneWall(point=hi3, normal=(0.0, -1.0, 0.0), name="y_hi"),
    ]
    if top:
        walls.append(PlaneWall(point=hi3, normal=(0.0, 0.0, -1.0), name="top"))
    return walls


# ------------------------------------------------------------------------------------------ overlap check
def overlapping_pairs(positions: np.ndarray, radii: np.ndarray | float) -> np.ndarray:
    """Pairs of spheres that intersect, ``|x_i - x_j| < r_i + r_j``, found through a uniform cell grid.

    Args:
        positions: (N, 3) centres [m].
        radii: (N,) radii [m], or one radius for all.

    Returns:
        (K, 2) int64 pairs ``(i, j)``, ``i < j``, sorted.
    """
    x = np.asarray(positions, np.float64).reshape(-1, 3)
    n = len(x)
    r = np.broadcast_to(np.asarray(radii, np.float64), (n,))
    if n < 2:
        return np.zeros((0, 2), np.int64)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(r)) and np.all(r >= 0.0)):
        raise ValueError("positions and radii must be finite and radii >= 0")
    h = max(2.0 * float(r.max()), 1e-300)
    # an intersecting pair is at most 2 r_max apart, i.e. in the same or a neighbouring cell of side 2 r_max;
    # one empty cell of padding on each side keeps neighbour keys from wrapping onto occupied cells
    c = np.floor((x - x.min(axis=0)) / h).astype(np.int64) + 1
    dims = c.max(axis=0) + 2
    if float(np.prod(dims.astype(np.float64))) > 2.0**62:
        raise ValueError("positions span too many cells for the overlap check (far-apart outliers?)")
    key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
    order = np.argsort(key, kind="stable")
    skey = key[order]
    out = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                nk = key + (dx * dims[1] + dy) * dims[2] + dz
                a = np.searchsorted(skey, nk, "left")
                cnt = np.searchsorted(skey, nk, "right") - a
                total = int(cnt.sum())
                if total == 0:
                    continue
                ii = np.repeat(np.arange(n), cnt)
                offs = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
                jj = order[np.repeat(a, cnt) + offs]
                keep = ii < jj
                ii, jj = ii[keep], jj[keep]
                d2 = np.sum((x[ii] - x[jj]) ** 2, axis=1)
                hit = d2 < (r[ii] + r[jj]) ** 2
                out.append(np.stack([ii[hit], jj[hit]], axis=1))
    if not out:
        return np.zeros((0, 2), np.int64)
    pairs = np.concatenate(out)
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def check_no_overlap(
    positions: np.ndarray,
    quats: np.ndarray | None,
    shapes: Superquadric | Sequence[Superquadric],
) -> bool:
    """True if no two particles can overlap, judged by their bounding spheres.

    A bounding sphere about the centre contains the particle in every orientation, so disjoint bounding
    spheres prove the particles disjoint; the check is conservative (it may flag pairs whose spheres intersect
    while the bodies do not) and therefore ignores ``quats``, which are only validated. That is exact enough
    for :func:`lattice_pack` output, which is non-overlapping by construction through the same bounding
    spheres; an exact superquadric-superquadric test is the narrow phase's job, not this one's.

    Args:
        positions: (N, 3) centres [m].
        quats: (N, 4) quaternions (x, y, z, w), or ``None``.
        shapes: One shape for all particles or one per particle.

    Returns:
        ``True`` when no pair of bounding spheres intersects.
    """
    x = np.asarray(positions, np.float64).reshape(-1, 3)
    n = len(x)
    shp, single = _shape_list(shapes)
    if not single and len(shp) != n:
        raise ValueError(f"{len(shp)} shapes for {n} positions")
    if quats is not None:
        q = np.asarray(quats, np.float64)
        if q.shape != (n, 4) or not np.all(np.isfinite(q)) or np.any(np.linalg.norm(q, axis=1) == 0.0):
            raise ValueError(f"quats must be (N, 4) = ({n}, 4) finite non-zero quaternions, got shape {q.shape}")
    radii = shp[0].bounding_radius if single else np.array([s.bounding_radius for s in shp])
    return len(overlapping_pairs(x, radii)) == 0


__all__ = [
    "box_walls",
    "check_no_overlap",
    "lattice_capacity",
    "lattice_pack",
    "orientations",
    "overlapping_pairs",
    "random_quaternions",
    "tilt_quaternion",
]
