# SPDX-License-Identifier: Apache-2.0
"""Deposit and time-series metrics of a granular column collapse (host side, numpy, float64).

Geometry of the collapse box (the box of Jin, Ye & Sun 2025; ``docs/reproduction.md``): the floor is ``z = 0``,
the left wall ``x = 0``, the gate is at ``x = L_i``; the column initially fills ``[0, L_i]`` in x and
``[0, W]`` in y and flows towards +x. All lengths are in metres and all positions are measured from these
planes, so a runout ``L_f`` is a distance from the left wall and ``(L_f - L_i) / L_i`` the normalised runout.

Inputs are plain numpy arrays, the layout of ``result.h5``:

- positions ``x`` (N, 3) [m], quaternions ``q`` (N, 4) in (x, y, z, w) order, body-to-world;
- ``semi_axes`` (N, 3) (a, b, c) [m] and ``exponents`` (N, 2) (m, n) of
  ``((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n <= 1`` in the body frame;
- contacts as ``pairs`` (K, 2) of particle indices of touching particles (overlap > 0, one row per contact,
  particle-particle only) and their normal force magnitudes ``fn`` (K,) [N].

Definitions follow our reading of Jin, Ye & Sun (2025), "Measurements the paper reports":

- **deposit**: the largest connected component of the particle-particle contact graph
  (:func:`deposit_mask`); particles that detached from the front (alone or as small clusters) are not part
  of it.
- **L_f, network definition** (:func:`runout_network`): the most advanced point ``max(x + e_x)`` of the
  deposit, i.e. the end of the connected contact network.
- **L_f, layer definition** (:func:`runout_layers`): the front-view position where the deposit changes from
  two particle layers to one.
- **H_f** (:func:`deposit_height`): the lowest deposit top height across the width, seen in the left view at
  the left wall.

Here ``e_x, e_y, e_z`` are a particle's half-extents along the world axes (:func:`axis_extents`), so a
particle occupies ``[x - e_x, x + e_x]`` etc. exactly (superquadrics are point symmetric about their centre).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from sqwarp.quat import rotation_matrices

# names of the energy series in result.h5 (/series/...) normalised by energies_normalized
ENERGY_KEYS = (
    "potential_energy",
    "kinetic_energy_translational",
    "kinetic_energy_rotational",
    "dissipated_energy",
)

STANDARD_GRAVITY = 9.81  # [m/s^2], the magnitude used by the paper's set-up


# ------------------------------------------------------------------------------------------------------------
# geometry helpers


def _dual(p: np.ndarray) -> np.ndarray:
    """Hoelder conjugate ``p / (p - 1)`` of exponents ``p >= 2`` (so the result lies in (1, 2])."""
    return p / (p - 1.0)


def _pnorm2(s: np.ndarray, t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``(|s|^p + |t|^p)^(1/p)`` elementwise, scaled by ``max(|s|, |t|)`` so no power under/overflows."""
    s = np.abs(s)
    t = np.abs(t)
    big = np.maximum(s, t)
    safe = np.where(big > 0.0, big, 1.0)
    return big * ((s / safe) ** p + (t / safe) ** p) ** (1.0 / p)


def support_function(u_body: np.ndarray, semi_axes: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Support function ``h(u) = max over the body of u . x`` [m] for unit body-frame directions, closed form.

    The superquadric is the unit ball of the nested norm
    ``g(x) = (((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n)^(1/n)``; its support function is the dual norm

    ``h(u) = ((|a u_x|^m' + |b u_y|^m')^(n'/m') + |c u_z|^n')^(1/n')``, ``m' = m/(m-1)``, ``n' = n/(n-1)``,

    which for ``m = n = B`` is ``(|a u_x|^q + |b u_y|^q + |c u_z|^q)^(1/q)``, ``q = B/(B-1)``.

    Args:
        u_body: Directions in the body frame, shape (N, 3), unit length (not normalised here).
        semi_axes: (a, b, c) [m], shape (N, 3).
        exponents: (m, n), shape (N, 2), each >= 2.

    Returns:
        ``numpy.ndarray`` float64 of shape (N,) [m].
    """
    u = np.asarray(u_body, dtype=np.float64)
    abc = np.asarray(semi_axes, dtype=np.float64)
    mn = np.asarray(exponents, dtype=np.float64)
    mp = _dual(mn[:, 0])
    np_ = _dual(mn[:, 1])
    inner = _pnorm2(abc[:, 0] * u[:, 0], abc[:, 1] * u[:, 1], mp)
    return _pnorm2(inner, abc[:, 2] * u[:, 2], np_)


def axis_extents(q: np.ndarray, semi_axes: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Half-extents of each particle along the world axes +x, +y, +z [m] (exact, closed form).

    The extent along world axis ``e_k`` is the support function evaluated at that axis expressed in the body
    frame, ``e_k = h(R^T e_k)`` (row ``k`` of ``R``), see :func:`support_function`. Superquadrics are point
    symmetric about their centre, so the extent along ``-e_k`` is the same: particle ``i`` spans
    ``[x_ik - e_ik, x_ik + e_ik]`` along axis ``k``, and a particle resting on the floor ``z = 0`` has its
    centre at ``z = e_z``. Handles ``m = n`` and ``m != n`` alike (the general nested dual norm).

    Args:
        q: Quaternions (x, y, z, w), body-to-world, shape (N, 4).
        semi_axes: (a, b, c) [m], shape (N, 3).
        exponents: (m, n), shape (N, 2), each >= 2.

    Returns:
        ``numpy.ndarray`` float64 of shape (N, 3): (e_x, e_y, e_z) [m].
    """
    R = rotation_matrices(np.asarray(q, dtype=np.float64).reshape(-1, 4))
    abc = np.asarray(semi_axes, dtype=np.float64).reshape(-1, 3)
    mn = np.asarray(exponents, dtype=np.float64).reshape(-1, 2)
    return np.stack([support_function(R[:, k, :], abc, mn) for k in range(3)], axis=1)


# ------------------------------------------------------------------------------------------------------------
# contact graph


def _as_pairs(pairs: np.ndarray | None) -> np.ndarray:
    """``pairs`` as an int64 array of shape (K, 2) (K may be 0)."""
    if pairs is None:
        return np.zeros((0, 2), dtype=np.int64)
    p = np.asarray(pairs, dtype=np.int64)
    if p.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"pairs must have shape (K, 2), got {p.shape}")
    return p


def connected_components(n: int, pairs: np.ndarray) -> np.ndarray:
    """Connected components of the undirected graph on ``n`` particles with edges ``pairs``.

    Vectorised union-find (hooking of the larger root onto the smaller one along every edge, then pointer
    jumping to full compression, repeated until no edge joins two roots); each round at least halves the work
    in practice, so 25,000 particles and 100,000 contacts take milliseconds.

    Args:
        n: Number of particles (vertices), >= 0.
        pairs: Edges, shape (K, 2), integer indices in ``[0, n)``; self-loops and duplicates are harmless.

    Returns:
        ``numpy.ndarray`` int64 of shape (n,): component labels ``0 .. C-1``, numbered in order of each
        component's smallest particle index (an isolated particle is its own component).

    Raises:
        ValueError: an index is outside ``[0, n)``.
    """
    p = _as_pairs(pairs)
    if p.size and (p.min() < 0 or p.max() >= n):
        raise ValueError(f"pair indices must lie in [0, {n}), got range [{p.min()}, {p.max()}]")
    parent = np.arange(n, dtype=np.int64)
    u, v = p[:, 0], p[:, 1]
    while u.size:
        ru, rv = parent[u], parent[v]
        cross = ru != rv
        if not np.any(cross):
            break
        u, v, ru, rv = u[cross], v[cross], ru[cross], rv[cross]
        # hook roots onto smaller labels only: labels decrease along parent links, so no cycle can form
        np.minimum.at(parent, np.maximum(ru, rv), np.minimum(ru, rv))
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    # roots are each component's smallest index; relabel consecutively in that order
    _, labels = np.unique(parent, return_inverse=True)
    return labels.astype(np.int64).reshape(n)


def deposit_mask(n: int, pairs: np.ndarray) -> np.ndarray:
    """The deposit: particles of the largest connected component of the particle-particle contact graph.

    Two particles are connected when they touch (a row of ``pairs``); floor and wall contacts do not connect
    particles. Isolated particles and detached clusters smaller than the main pile (particles that left the
    front, as the paper ignores them) are excluded. Ties between equally large components go to the one with
    the smallest particle index.

    Args:
        n: Number of particles.
        pairs: Touching particle pairs, shape (K, 2).

    Returns:
        ``numpy.ndarray`` bool of shape (n,); all False when there are no contacts (no pile exists).
    """
    p = _as_pairs(pairs)
    if n == 0 or p.shape[0] == 0:
        return np.zeros(n, dtype=bool)
    labels = connected_components(n, p)
    return labels == int(np.argmax(np.bincount(labels)))


def coordination_number(n: int, pairs: np.ndarray, *, exclude_rattlers: bool = False) -> float:
    """Mean number of particle-particle contacts per particle, ``Z = 2 K / N`` [-].

    Each contact (row of ``pairs``) counts for both of its particles; floor and wall contacts are not counted.
    With ``exclude_rattlers`` the mean is over particles with at least one contact only,
    ``Z = 2 K / N_c`` (``N_c`` = number of distinct indices in ``pairs``), the usual variant that leaves out
    rattlers and detached particles.

    Args:
        n: Number of particles N.
        pairs: Contacts, shape (K, 2), one row per contact.
        exclude_rattlers: Divide by the number of particles with >= 1 contact instead of N.

    Returns:
        Z as a float; 0.0 when the divisor is 0.
    """
    p = _as_pairs(pairs)
    k = p.shape[0]
    denom = np.unique(p).size if exclude_rattlers else int(n)
    return 2.0 * k / denom if denom > 0 else 0.0


def mean_normal_force(fn: np.ndarray) -> float:
    """Mean contact normal force ``sum |F_n| / K`` [N] over the K contacts (0.0 when K = 0).

    Args:
        fn: Normal force magnitudes (or signed normal components) of the contacts, shape (K,) [N].
    """
    f = np.abs(np.asarray(fn, dtype=np.float64).ravel())
    return float(f.sum() / f.size) if f.size else 0.0


def _candidate_pairs(x: np.ndarray, cutoff: float) -> np.ndarray:
    """Every pair ``i < j`` of centres closer than ``cutoff`` [m], by a cell list (cells of edge ``cutoff``).

    Each particle looks into the 27 cells around its own; a pair is found once, from its smaller index.
    Returns int64 of shape (K, 2), rows sorted by (i, j).
    """
    xx = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    n = xx.shape[0]
    if n < 2 or not cutoff > 0.0:
        return np.zeros((0, 2), dtype=np.int64)
    c = np.floor((xx - xx.min(axis=0)) / cutoff).astype(np.int64) + 1  # >= 1, so a neighbour index is >= 0
    dims = c.max(axis=0) + 2

    def key(cc: np.ndarray) -> np.ndarray:
        return (cc[:, 0] * dims[1] + cc[:, 1]) * dims[2] + cc[:, 2]

    order = np.argsort(key(c), kind="stable")
    sorted_keys = key(c)[order]
    found = []
    for off in np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), axis=-1).reshape(-1, 3):
        k = key(c + off)
        start = np.searchsorted(sorted_keys, k, side="left")
        count = np.searchsorted(sorted_keys, k, side="right") - start
        i = np.repeat(np.arange(n), count)
        first = np.repeat(np.cumsum(count) - count, count)
        j = order[np.repeat(start, count) + np.arange(i.size) - first]
        keep = i < j
        found.append(np.stack([i[keep], j[keep]], axis=1))
    p = np.concatenate(found)
    d = xx[p[:, 1]] - xx[p[:, 0]]
    p = p[np.einsum("ij,ij->i", d, d) <= cutoff * cutoff]
    return p[np.lexsort((p[:, 1], p[:, 0]))]


def proximity_pairs(
    x: np.ndarray, q: np.ndarray, semi_axes: np.ndarray, exponents: np.ndarray, gap: float
) -> np.ndarray:
    """Particle pairs that may lie within ``gap`` of each other [m]: a separating-axis test widened by ``gap``.

    Along a unit axis ``u``, particles ``i`` and ``j`` are at least ``s(u) = |u . (x_j - x_i)| - h_i(u) - h_j(u)``
    apart, with ``h`` the support function (the particle's half-extent along ``u``, :func:`support_function`;
    superquadrics are point symmetric, so ``h(-u) = h(u)``). For surface points ``p_i``, ``p_j`` with
    ``|p_j - p_i| <= gap``, ``u . (x_j - x_i) = u . (p_i - x_i) + u . (p_j - p_i) + u . (x_j - p_j)``, and the
    three terms are at most ``h_i(u)``, ``gap`` and ``h_j(u)``: every pair whose surfaces come within ``gap``
    has ``s(u) <= gap`` on every axis. The pair is linked when that holds on seven axes: the line of centres
    and the three body axes of each particle (a box's face normals). Touching pairs are linked at ``gap = 0``.
    The test is exact for spheres (the line of centres) and for two boxes facing each other (a face normal);
    for other placements it may also link a pair a little farther apart than ``gap``, as the seven axes are not
    all the separating directions there are.

    This is the deposit as a photograph shows it, a pile with gaps up to ``gap`` still counted as one,
    where :func:`deposit_mask` of the contact pairs keeps only what touches.

    Args:
        x: Centres, shape (N, 3) [m].
        q: Quaternions (x, y, z, w), body-to-world, shape (N, 4).
        semi_axes: (a, b, c) [m], shape (N, 3).
        exponents: (m, n), shape (N, 2), each >= 2.
        gap: Largest surface gap that still links two particles [m], >= 0.

    Returns:
        ``numpy.ndarray`` int64 of shape (K, 2), ``i < j``, rows sorted.

    Raises:
        ValueError: ``gap`` is negative or not finite.
    """
    if not (np.isfinite(gap) and gap >= 0.0):
        raise ValueError(f"gap must be a finite length >= 0 [m], got {gap!r}")
    xx = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    abc = np.asarray(semi_axes, dtype=np.float64).reshape(-1, 3)
    mn = np.asarray(exponents, dtype=np.float64).reshape(-1, 2)
    if xx.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.int64)
    # |(a, b, c)| bounds every superquadric's circumradius (its bounding box's corner)
    reach = float(np.linalg.norm(abc, axis=1).max())
    p = _candidate_pairs(xx, 2.0 * reach + gap)
    i, j = p[:, 0], p[:, 1]
    d = xx[j] - xx[i]
    dist = np.linalg.norm(d, axis=1)
    R = rotation_matrices(np.asarray(q, dtype=np.float64).reshape(-1, 4))
    Ri, Rj = R[i], R[j]
    axes = [d / np.maximum(dist, 1e-300)[:, None]] + [Ri[:, :, k] for k in range(3)] + [Rj[:, :, k] for k in range(3)]
    linked = np.ones(p.shape[0], dtype=bool)
    for u in axes:
        hi = support_function(np.einsum("kji,kj->ki", Ri, u), abc[i], mn[i])
        hj = support_function(np.einsum("kji,kj->ki", Rj, u), abc[j], mn[j])
        linked &= np.abs(np.einsum("ki,ki->k", d, u)) - hi - hj <= gap
    return p[linked]


# ------------------------------------------------------------------------------------------------------------
# runout and height


def _deposit_arrays(x: np.ndarray, ext: np.ndarray, deposit: np.ndarray | None) -> tuple[np.ndarray, ...]:
    xx = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    ee = np.asarray(ext, dtype=np.float64).reshape(-1, 3)
    if deposit is not None:
        mask = np.asarray(deposit, dtype=bool).reshape(-1)
        xx, ee = xx[mask], ee[mask]
    return xx, ee


def runout_network(x: np.ndarray, ext: np.ndarray, deposit: np.ndarray | None, *, wall_x: float = 0.0) -> float:
    """Final runout ``L_f`` by the network definition [m]: the front of the connected contact network.

    ``L_f = max over deposit particles of (x + e_x) - wall_x``: the most advanced point of any particle that
    is connected to the main pile through particle-particle contacts. Detached particles are excluded by
    ``deposit`` (:func:`deposit_mask`).

    Args:
        x: Centres, shape (N, 3) [m].
        ext: World-axis half-extents, shape (N, 3) [m] (:func:`axis_extents`).
        deposit: Bool mask (N,) of the deposit; ``None`` uses every particle.
        wall_x: Position of the left wall [m].

    Returns:
        L_f [m], measured from the left wall.

    Raises:
        ValueError: the deposit is empty.
    """
    xx, ee = _deposit_arrays(x, ext, deposit)
    if xx.shape[0] == 0:
        raise ValueError("the deposit is empty (no particle-particle contacts)")
    return float(np.max(xx[:, 0] + ee[:, 0]) - wall_x)


def runout_radius(
    x: np.ndarray,
    q: np.ndarray,
    semi_axes: np.ndarray,
    exponents: np.ndarray,
    deposit: np.ndarray | None,
    centre: tuple[float, float],
) -> float:
    """Final runout radius ``R_f`` of an axisymmetric collapse (a lifted tube) [m]: the deposit's farthest reach
    from the vertical axis through ``centre``.

    Each particle reaches ``r + h(u)`` along the horizontal radial direction ``u`` through its centre (``r`` the
    centre's distance from the axis, ``h`` the support function, :func:`support_function`); ``R_f`` is the
    largest reach over the deposit.

    Args:
        x: Centres, shape (N, 3) [m].
        q: Quaternions (x, y, z, w), body-to-world, shape (N, 4).
        semi_axes: (a, b, c) [m], shape (N, 3).
        exponents: (m, n), shape (N, 2), each >= 2.
        deposit: Bool mask (N,) of the deposit (:func:`deposit_mask`); ``None`` uses every particle.
        centre: (x, y) of the axis [m].

    Returns:
        R_f [m]; NaN when the deposit is empty.
    """
    xx = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    dep = np.ones(xx.shape[0], dtype=bool) if deposit is None else np.asarray(deposit, dtype=bool).reshape(-1)
    if not dep.any():
        return float("nan")
    rel = xx[dep, :2] - np.asarray(centre, dtype=np.float64)
    r = np.linalg.norm(rel, axis=1)
    u = np.zeros((rel.shape[0], 3))
    u[:, :2] = rel / np.maximum(r, 1e-300)[:, None]
    R = rotation_matrices(np.asarray(q, dtype=np.float64).reshape(-1, 4)[dep])
    ub = np.einsum("nji,nj->ni", R, u)
    h = support_function(
        ub,
        np.asarray(semi_axes, dtype=np.float64).reshape(-1, 3)[dep],
        np.asarray(exponents, dtype=np.float64).reshape(-1, 2)[dep],
    )
    return float((r + h).max())


def layer_profile(
    x: np.ndarray,
    ext: np.ndarray,
    deposit: np.ndarray | None,
    d_eq: float,
    *,
    bin_width: float | None = None,
    wall_x: float = 0.0,
    layer_thickness: float | None = None,
) -> dict[str, np.ndarray]:
    """Front-view profile of the deposit along x: top height and number of particle layers per bin.

    Bins ``j = 0, 1, ...`` are ``[wall_x + j w, wall_x + (j + 1) w)`` with ``w = bin_width`` (default
    ``d_eq``); a particle belongs to the bin holding its centre. Per bin:

    - ``top``: ``h_j = max(z + e_z)`` [m] over its deposit particles (0 for an empty bin);
    - ``thickness``: the thickness ``t_j`` of one layer [m], ``layer_thickness`` if given, else the mean
      vertical full extent ``2 e_z`` of the bin's particles (one layer of particles resting on the floor then
      counts exactly 1 whatever their shape and orientation; for spheres ``t_j = d_eq``);
    - ``layers``: ``n_j = h_j / t_j`` (0 for an empty bin).

    Args:
        x: Centres, shape (N, 3) [m].
        ext: World-axis half-extents, shape (N, 3) [m].
        deposit: Bool mask (N,) of the deposit; ``None`` uses every particle.
        d_eq: Volume-equivalent particle diameter [m] (default bin width).
        bin_width: Bin width along x [m]; default ``d_eq``.
        wall_x: Left wall position [m], the left edge of bin 0.
        layer_thickness: Fixed layer thickness [m]; default per-bin mean ``2 e_z``.

    Returns:
        dict with ``edges`` (J + 1,) [m], ``top`` (J,) [m], ``thickness`` (J,) [m], ``layers`` (J,) [-],
        ``count`` (J,) particles per bin, and ``front`` (J,) [m] = max(x + e_x) of the bin's particles
        (-inf for an empty bin).
    """
    w = float(d_eq if bin_width is None else bin_width)
    if not w > 0.0:
        raise ValueError(f"bin_width must be > 0, got {w}")
    xx, ee = _deposit_arrays(x, ext, deposit)
    if xx.shape[0] == 0:
        edges = np.array([wall_x], dtype=np.float64)
        empty = np.zeros(0)
        return dict(edges=edges, top=empty, thickness=empty, layers=empty, count=empty.astype(int), front=empty)
    j = np.floor((xx[:, 0] - wall_x) / w).astype(np.int64)
    j = np.maximum(j, 0)  # a centre left of the wall (overlap) belongs to the first bin
    nb = int(j.max()) + 1
    top = np.zeros(nb)
    np.maximum.at(top, j, xx[:, 2] + ee[:, 2])
    front = np.full(nb, -np.inf)
    np.maximum.at(front, j, xx[:, 0] + ee[:, 0])
    count = np.bincount(j, minlength=nb)
    if layer_thickness is None:
        thick_sum = np.bincount(j, weights=2.0 * ee[:, 2], minlength=nb)
        thickness = np.where(count > 0, thick_sum / np.maximum(count, 1), 0.0)
    else:
        thickness = np.full(nb, float(layer_thickness))
    layers = np.where(count > 0, top / np.where(thickness > 0.0, thickness, 1.0), 0.0)
    edges = wall_x + w * np.arange(nb + 1, dtype=np.float64)
    return dict(edges=edges, top=top, thickness=thickness, layers=layers, count=count, front=front)


def runout_layers(
    x: np.ndarray,
    ext: np.ndarray,
    deposit: np.ndarray | None,
    d_eq: float,
    *,
    bin_width: float | None = None,
    wall_x: float = 0.0,
    layer_thickness: float | None = None,
    threshold: float = 1.5,
    max_gap: int = 1,
) -> float:
    """Final runout ``L_f`` by the front-view layer definition [m]: where two particle layers become one.

    From the profile of :func:`layer_profile` (bins of width ``d_eq`` along x, ``n_j`` = top height / layer
    thickness), a bin is *multi-layer* when ``n_j >= threshold`` (default 1.5, midway between one and two
    layers). The multi-layer region is the run of bins that starts at the first multi-layer bin (next to the
    wall for a collapsed column) and continues outwards while at most ``max_gap`` consecutive bins (default
    1: a single bin with a missing top particle or no centre) fall below the threshold; a longer break ends
    it, so a stray stacked pair on the one-layer tail does not extend the two-layer part. ``L_f`` is the front
    ``max(x + e_x)`` of the particles whose centre lies in the last multi-layer bin, minus ``wall_x``.
    The discretisation limits the resolution to about one bin width (one ``d_eq``).

    Args:
        x: Centres, shape (N, 3) [m].
        ext: World-axis half-extents, shape (N, 3) [m].
        deposit: Bool mask (N,) of the deposit (:func:`deposit_mask`); ``None`` uses every particle.
        d_eq: Volume-equivalent particle diameter [m].
        bin_width: Bin width along x [m]; default ``d_eq``.
        wall_x: Left wall position [m].
        layer_thickness: Fixed layer thickness [m] (e.g. ``d_eq``); default the per-bin mean ``2 e_z``.
        threshold: Layer count from which a bin counts as (at least) two layers.
        max_gap: Largest number of consecutive below-threshold bins bridged inside the multi-layer region.

    Returns:
        L_f [m] from the left wall, or NaN when no bin reaches ``threshold`` (a deposit of a single layer has
        no two-to-one transition; use :func:`runout_network` then).

    Raises:
        ValueError: the deposit is empty.
    """
    xx, ee = _deposit_arrays(x, ext, deposit)
    if xx.shape[0] == 0:
        raise ValueError("the deposit is empty (no particle-particle contacts)")
    prof = layer_profile(xx, ee, None, d_eq, bin_width=bin_width, wall_x=wall_x, layer_thickness=layer_thickness)
    multi = np.flatnonzero(prof["layers"] >= threshold)
    if multi.size == 0:
        return float("nan")
    last = int(multi[0])
    for jb in multi[1:]:
        if jb - last - 1 > max_gap:
            break
        last = int(jb)
    return float(prof["front"][last] - wall_x)


def front_end_time(time: np.ndarray, front: np.ndarray, d_eq: float) -> float:
    """End of motion by the front [s]: the earliest sample time after which the front advances less than one
    ``d_eq``, ``min {t_k : max_(j >= k) front_j - front_k < d_eq}`` over the samples with a finite front.

    Args:
        time: Sample times, shape (S,) [s], increasing.
        front: Front position at each sample, shape (S,) [m] (``/series/front``: :func:`runout_layers` of all
            particles; NaN where undefined).
        d_eq: Volume-equivalent particle diameter [m].

    Returns:
        The time [s], or NaN when no sample has a finite front.
    """
    t = np.asarray(time, dtype=np.float64)
    f = np.asarray(front, dtype=np.float64)
    ok = np.isfinite(f)
    if not ok.any():
        return float("nan")
    t, f = t[ok], f[ok]
    ahead = np.maximum.accumulate(f[::-1])[::-1]  # the furthest front at or after each sample
    return float(t[int(np.argmax(ahead - f < d_eq))])


def deposit_height(
    x: np.ndarray,
    ext: np.ndarray,
    deposit: np.ndarray | None,
    *,
    d_eq: float,
    width: float,
    wall_x: float = 0.0,
    band: float | None = None,
    bin_width: float | None = None,
) -> float:
    """Final deposit height ``H_f`` [m]: the lowest top height across the width at the left wall (left view).

    Particles of the deposit whose left end lies within ``band`` (default ``d_eq``) of the wall,
    ``x - e_x < wall_x + band``, are binned by their centre's y into ``round(width / bin_width)`` equal bins
    over ``[0, width]`` (``bin_width`` default ``d_eq``; centres outside are clipped into the end bins). The
    top of bin ``j`` is ``max(z + e_z)`` of its particles, and ``H_f = min_j top_j`` over the bins that hold
    at least one particle; empty bins are ignored (with bins one particle wide, an empty bin is a sampling
    hole, not a hole in the pile). The height varies across y because of the side-wall effect; the paper
    reports the lowest.

    Args:
        x: Centres, shape (N, 3) [m].
        ext: World-axis half-extents, shape (N, 3) [m].
        deposit: Bool mask (N,) of the deposit; ``None`` uses every particle.
        d_eq: Volume-equivalent particle diameter [m].
        width: Box width W along y [m].
        wall_x: Left wall position [m].
        band: Distance from the wall within which a particle counts as at the wall [m]; default ``d_eq``.
        bin_width: Bin width along y [m]; default ``d_eq``.

    Returns:
        H_f [m] above the floor; 0.0 when no deposit particle is at the wall.
    """
    xx, ee = _deposit_arrays(x, ext, deposit)
    band = float(d_eq if band is None else band)
    bw = float(d_eq if bin_width is None else bin_width)
    at_wall = xx[:, 0] - ee[:, 0] < wall_x + band
    if not np.any(at_wall):
        return 0.0
    xx, ee = xx[at_wall], ee[at_wall]
    nb = max(1, int(round(width / bw)))
    j = np.clip(np.floor(xx[:, 1] / width * nb).astype(np.int64), 0, nb - 1)
    top = np.full(nb, -np.inf)
    np.maximum.at(top, j, xx[:, 2] + ee[:, 2])
    return float(np.min(top[np.isfinite(top)]))


def normalized(Lf: float, Hf: float, Li: float, Hi: float) -> dict[str, float]:
    """Normalised runout and height of a collapse.

    Args:
        Lf: Final runout from the left wall [m].
        Hf: Final deposit height [m].
        Li: Initial column length (gate position) [m].
        Hi: Initial column height [m].

    Returns:
        ``{"normalized_runout": (Lf - Li) / Li, "normalized_height": Hf / Hi}`` (both dimensionless).
    """
    return {"normalized_runout": (Lf - Li) / Li, "normalized_height": Hf / Hi}


def reaches_end_wall(front: float, domain_length: float, d_eq: float) -> bool:
    """Whether a deposit front reached the far end wall of the box, so that its runout is the box's, not its own.

    True when ``front >= domain_length - d_eq / 2``: a particle whose outer end is within half a diameter of the
    end wall at ``x = domain_length`` is taken as resting against it. The runout of such a deposit is a lower
    bound of the free runout (the wall stopped the front).

    Args:
        front: The deposit front ``max(x + e_x)`` from the left wall [m] (``runout_distance_network``).
        domain_length: Box length along x, the end wall's position [m].
        d_eq: Volume-equivalent particle diameter [m].
    """
    return bool(front >= domain_length - 0.5 * d_eq)


def collapse_metrics(
    x: np.ndarray,
    q: np.ndarray,
    semi_axes: np.ndarray,
    exponents: np.ndarray,
    pairs: np.ndarray,
    *,
    d_eq: float,
    initial_length: float,
    initial_height: float,
    width: float,
    primary: str = "layers",
    packing_fraction_initial: float | None = None,
    domain_length: float | None = None,
) -> dict[str, float | bool]:
    """All deposit metrics of ``/metrics`` from one final state.

    The deposit is :func:`deposit_mask` of ``pairs``; ``runout_distance_network`` is :func:`runout_network`,
    ``runout_distance_layers`` :func:`runout_layers` (defaults), ``deposit_height`` :func:`deposit_height`.
    ``runout_distance`` is the ``primary`` one (``"layers"``, the paper's front-view definition, or
    ``"network"``); if the layer definition is undefined (single-layer deposit, NaN) it falls back to the
    network value. Normalised values by :func:`normalized`.

    Args:
        x, q, semi_axes, exponents: Final state and shapes (see module docstring).
        pairs: Touching particle pairs of the final state, shape (K, 2).
        d_eq: Volume-equivalent particle diameter [m].
        initial_length: L_i [m]; initial_height: H_i [m]; width: W [m].
        primary: ``"layers"`` or ``"network"``.
        packing_fraction_initial: Passed through when given.
        domain_length: Box length along x [m]; when given, ``runout_end_wall`` says whether the deposit reached
            the end wall (:func:`reaches_end_wall`).

    Returns:
        dict with ``runout_distance``, ``runout_distance_network``, ``runout_distance_layers``,
        ``deposit_height``, ``initial_length``, ``initial_height``, ``normalized_runout``,
        ``normalized_height`` (and ``packing_fraction_initial``, ``runout_end_wall`` when given).
    """
    if primary not in ("layers", "network"):
        raise ValueError(f"primary must be 'layers' or 'network', got {primary!r}")
    xx = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    ext = axis_extents(q, semi_axes, exponents)
    dep = deposit_mask(xx.shape[0], pairs)
    l_net = runout_network(xx, ext, dep)
    l_lay = runout_layers(xx, ext, dep, d_eq)
    l_f = l_lay if primary == "layers" and np.isfinite(l_lay) else l_net
    h_f = deposit_height(xx, ext, dep, d_eq=d_eq, width=width)
    out = {
        "runout_distance": l_f,
        "runout_distance_network": l_net,
        "runout_distance_layers": l_lay,
        "deposit_height": h_f,
        "initial_length": float(initial_length),
        "initial_height": float(initial_height),
    }
    out.update(normalized(l_f, h_f, initial_length, initial_height))
    if packing_fraction_initial is not None:
        out["packing_fraction_initial"] = float(packing_fraction_initial)
    if domain_length is not None:
        out["runout_end_wall"] = reaches_end_wall(l_net, float(domain_length), d_eq)
    return out


# ------------------------------------------------------------------------------------------------------------
# energies


def potential_energy(
    x: np.ndarray, masses: np.ndarray, *, gravity: float = STANDARD_GRAVITY, floor_z: float = 0.0
) -> float:
    """Gravitational potential energy ``E_p = sum m_i g (z_i - floor_z)`` [J], zero at the floor plane.

    Args:
        x: Centres, shape (N, 3) [m].
        masses: Masses, shape (N,) [kg].
        gravity: Magnitude g of gravity (acting along -z) [m/s^2].
        floor_z: Height of the reference plane [m].
    """
    xx = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    return float(gravity * np.dot(np.asarray(masses, dtype=np.float64).ravel(), xx[:, 2] - floor_z))


def energies_normalized(series: Mapping[str, np.ndarray], E_p0: float | None = None) -> dict[str, np.ndarray]:
    """Energy time series normalised by the column's initial potential energy (the paper's Figs. 6, 13).

    Each of ``potential_energy``, ``kinetic_energy_translational``, ``kinetic_energy_rotational`` and
    ``dissipated_energy`` present in ``series`` is divided by ``E_p0``; ``time`` is passed through; when all
    four are present ``total`` = their normalised sum (1 for an energy-conserving record, as the dissipated
    energy is the accumulated work of damping and friction).

    Args:
        series: ``/series`` arrays by name, each shape (S,) [J] (``time`` [s]).
        E_p0: Initial potential energy of the column [J] (:func:`potential_energy` of the initial state,
            floor at z = 0); default ``series["potential_energy"][0]``.

    Returns:
        dict of float64 arrays, shape (S,), dimensionless.

    Raises:
        ValueError: ``E_p0`` is not finite and > 0.
    """
    if E_p0 is None:
        E_p0 = float(np.asarray(series["potential_energy"], dtype=np.float64).ravel()[0])
    e0 = float(E_p0)
    if not np.isfinite(e0) or e0 <= 0.0:
        raise ValueError(f"E_p0 must be a finite number > 0, got {E_p0!r}")
    out: dict[str, np.ndarray] = {}
    if "time" in series:
        out["time"] = np.asarray(series["time"], dtype=np.float64)
    for key in ENERGY_KEYS:
        if key in series:
            out[key] = np.asarray(series[key], dtype=np.float64) / e0
    if all(k in out for k in ENERGY_KEYS):
        out["total"] = sum(out[k] for k in ENERGY_KEYS)
    return out


# ------------------------------------------------------------------------------------------------------------
# orientation


def long_axis_angles(q: np.ndarray, semi_axes: np.ndarray, *, body_axis: int | None = None) -> np.ndarray:
    """Angle of each particle's long axis in the side (x-z) plane, measured from +x, in degrees [0, 180).

    The long axis is the body axis of the largest semi-axis; ties prefer body z (so ``a = b < c`` prolate and
    ``a = b = c`` give body z), then body x (so for ``a = b > c`` oblate particles, whose in-plane long axis
    is not unique, body x is reported). ``body_axis`` (0, 1, 2) forces a given body axis instead, e.g. 2 for
    the symmetry axis of oblate particles. The axis direction ``d`` in the world frame is projected onto the
    x-z plane and the angle is ``atan2(d_z, d_x)`` modulo 180 deg (an axis has no sign), i.e.
    counter-clockwise from +x in a side view with x to the right and z up (looking along +y). An axis along
    x is 0 deg, vertical is 90 deg, and 135 deg descends towards +x (the flow direction). A particle
    whose prescribed angle is theta is obtained by the rotation taking its long axis to
    ``(cos theta, 0, sin theta)``, a rotation by -theta about +y from the x-aligned state. Axes (near)
    parallel to y (projection below 1e-9) have no defined angle and give NaN.

    Args:
        q: Quaternions (x, y, z, w), body-to-world, shape (N, 4).
        semi_axes: (a, b, c) [m], shape (N, 3).
        body_axis: Body axis index to use for every particle; default the long-axis rule above.

    Returns:
        ``numpy.ndarray`` float64 of shape (N,) [deg].
    """
    R = rotation_matrices(np.asarray(q, dtype=np.float64).reshape(-1, 4))
    abc = np.asarray(semi_axes, dtype=np.float64).reshape(-1, 3)
    n = R.shape[0]
    if body_axis is None:
        # order of preference on ties: z, x, y (argmax takes the first maximum)
        order = np.array([2, 0, 1])
        k = order[np.argmax(abc[:, order], axis=1)]
    else:
        if body_axis not in (0, 1, 2):
            raise ValueError(f"body_axis must be 0, 1 or 2, got {body_axis!r}")
        k = np.full(n, body_axis)
    d = R[np.arange(n), :, k]  # column k: body axis k in world coordinates
    ang = np.degrees(np.arctan2(d[:, 2], d[:, 0])) % 180.0
    # an axis a round-off below 180 deg is the same line as 0 deg: keep the range [0, 180) meaningful
    ang = np.where(ang >= 180.0 - 1e-9, 0.0, ang)
    ang[np.hypot(d[:, 0], d[:, 2]) < 1e-9] = np.nan
    return ang


def orientation_histogram(
    angles: np.ndarray, bins: int = 18, *, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Histogram of axis angles over [0, 180] deg (the paper's polar histograms, Fig. 12); NaN angles dropped.

    Args:
        angles: Angles [deg], shape (N,), as from :func:`long_axis_angles`.
        bins: Number of equal bins (18: 10 deg each).
        weights: Optional weights, shape (N,).

    Returns:
        ``(counts, edges)``: counts (bins,) (float64 if weighted, else int64) and edges (bins + 1,) [deg].
    """
    a = np.asarray(angles, dtype=np.float64).ravel()
    ok = np.isfinite(a)
    w = None if weights is None else np.asarray(weights, dtype=np.float64).ravel()[ok]
    return np.histogram(a[ok], bins=bins, range=(0.0, 180.0), weights=w)


# ------------------------------------------------------------------------------------------------------------
# packing


def packing_fraction(volume_total: float, region_volume: float) -> float:
    """Solid fraction ``phi = V_solid / V_region`` [-].

    Args:
        volume_total: Total particle volume [m^3].
        region_volume: Volume of the region they fill [m^3], > 0.
    """
    if not region_volume > 0.0:
        raise ValueError(f"region_volume must be > 0, got {region_volume!r}")
    return float(volume_total) / float(region_volume)


def column_packing_fraction(x: np.ndarray, ext: np.ndarray, volumes: np.ndarray, L: float, W: float) -> float:
    """Packing fraction of the settled column, ``phi = sum V_i / (L W H_c)`` [-].

    ``H_c = max(z + e_z)`` is the top of the highest particle, so the box ``[0, L] x [0, W] x [0, H_c]``
    contains every particle of the column; the rough free surface makes ``phi`` a slight underestimate of the
    bulk value (the surface layer is partly empty, a relative bias of order ``d_eq / (2 H_c)``).

    Args:
        x: Centres of the column's particles, shape (N, 3) [m].
        ext: World-axis half-extents, shape (N, 3) [m].
        volumes: Particle volumes, shape (N,) [m^3].
        L: Column length (gate position) [m].
        W: Column width [m].
    """
    xx = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    ee = np.asarray(ext, dtype=np.float64).reshape(-1, 3)
    h_c = float(np.max(xx[:, 2] + ee[:, 2]))
    return packing_fraction(float(np.sum(volumes)), L * W * h_c)


# ------------------------------------------------------------------------------------------------------------
# velocity field


def velocity_field(
    x: np.ndarray,
    v: np.ndarray,
    *,
    bins: int | tuple[int, int],
    extent: tuple[float, float, float, float],
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Side-view (x-z) velocity field: mean particle speed per grid cell, for the velocity contours.

    Each particle contributes its speed ``|v|`` (all three components) [m/s] to the cell holding its centre
    (projected along y); a cell's value is the mean over its particles, NaN for an empty cell (so contour
    plots leave it blank). Particles outside ``extent`` are dropped.

    Args:
        x: Centres, shape (N, 3) [m].
        v: Velocities, shape (N, 3) [m/s].
        bins: Number of cells along x and z, one int for both or ``(nx, nz)``.
        extent: ``(x_min, x_max, z_min, z_max)`` of the grid [m].
        mask: Optional bool mask (N,) selecting the particles.

    Returns:
        ``(speed, x_edges, z_edges)``: ``speed`` (nz, nx) [m/s] (row = z, as for ``imshow``/``contourf``),
        ``x_edges`` (nx + 1,) and ``z_edges`` (nz + 1,) [m].
    """
    xx = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    vv = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    if mask is not None:
        sel = np.asarray(mask, dtype=bool).reshape(-1)
        xx, vv = xx[sel], vv[sel]
    nx, nz = (bins, bins) if np.isscalar(bins) else (int(bins[0]), int(bins[1]))
    rng = [[extent[0], extent[1]], [extent[2], extent[3]]]
    speed = np.linalg.norm(vv, axis=1)
    total, xe, ze = np.histogram2d(xx[:, 0], xx[:, 2], bins=(nx, nz), range=rng, weights=speed)
    count, _, _ = np.histogram2d(xx[:, 0], xx[:, 2], bins=(nx, nz), range=rng)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / count, np.nan)
    return mean.T, xe, ze


__all__ = [
    "ENERGY_KEYS",
    "STANDARD_GRAVITY",
    "axis_extents",
    "collapse_metrics",
    "column_packing_fraction",
    "connected_components",
    "coordination_number",
    "deposit_height",
    "deposit_mask",
    "energies_normalized",
    "layer_profile",
    "long_axis_angles",
    "mean_normal_force",
    "normalized",
    "orientation_histogram",
    "packing_fraction",
    "potential_energy",
    "proximity_pairs",
    "reaches_end_wall",
    "rotation_matrices",
    "runout_layers",
    "runout_network",
    "runout_radius",
    "support_function",
    "velocity_field",
]
