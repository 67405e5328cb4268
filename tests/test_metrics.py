# SPDX-License-Identifier: Apache-2.0
"""Tests of ``sqwarp.metrics`` on synthetic deposits whose answers are known by construction: lattice piles
of spheres and prolates (stepped, sloped, with detached particles), hand-computed energies and contact graphs,
particles rotated by known angles, and the closed-form extents against the device support function."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from sqwarp import metrics
from sqwarp.shapes import Superquadric

EPS32 = float(np.finfo(np.float32).eps)
D_EQ = 3.17e-3  # the paper's volume-equivalent diameter [m]
R_EQ = 0.5 * D_EQ


# ------------------------------------------------------------------------------------------------------------
# helpers (independent of the package)


def lattice(sites: list[tuple[int, int, int]], spacing: tuple[float, float, float], half: tuple[float, ...]):
    """Particles on lattice sites (i, j, k), centres ``half + index * spacing`` (so the lattice starts flush
    with the wall x = 0, side wall y = 0 and floor z = 0), and the contact graph of lattice neighbours (sites
    one step apart along one axis touch exactly when the spacing equals the particle's full extent)."""
    sites = sorted(set(sites))
    index = {s: n for n, s in enumerate(sites)}
    idx = np.array(sites, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(half) + idx * np.asarray(spacing)
    pairs = []
    for s, n in index.items():
        for ax in range(3):
            t = list(s)
            t[ax] += 1
            m = index.get(tuple(t))
            if m is not None:
                pairs.append((n, m))
    return x, np.array(pairs, dtype=np.int64).reshape(-1, 2)


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions: rotation ``q`` first, then ``p``."""
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    return np.array(
        [
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz,
        ]
    )


def quat_axis_angle(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return np.append(a * math.sin(0.5 * angle), math.cos(0.5 * angle))


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``q v q*`` by quaternion products (independent of ``metrics.rotation_matrices``)."""
    qc = np.array([-q[0], -q[1], -q[2], q[3]])
    return quat_mul(quat_mul(q, np.append(v, 0.0)), qc)[:3]


def bfs_components(n: int, pairs: np.ndarray) -> np.ndarray:
    """Reference labelling by breadth-first search, labels in order of smallest member."""
    adj: list[list[int]] = [[] for _ in range(n)]
    for a, b in pairs:
        adj[a].append(b)
        adj[b].append(a)
    lab = np.full(n, -1, dtype=np.int64)
    c = 0
    for s in range(n):
        if lab[s] >= 0:
            continue
        lab[s] = c
        dq = deque([s])
        while dq:
            u = dq.popleft()
            for w in adj[u]:
                if lab[w] < 0:
                    lab[w] = c
                    dq.append(w)
        c += 1
    return lab


def sphere_ext(n: int) -> np.ndarray:
    return np.full((n, 3), R_EQ)


# ------------------------------------------------------------------------------------------------------------
# stepped sphere pile

X_4, X_3, X_2, X_1 = 0.05, 0.08, 0.12, 0.20  # layer counts 4, 3, 2, 1 for centres below these x [m]
NY = 5  # rows across y


def stepped_pile(gap_column: bool = True, stray_on_tail: bool = True):
    """Simple cubic sphere pile (spacing d_eq, touching), rows j < NY across y, with 4 layers for centre
    x < 0.05 m, 3 below 0.08, 2 below 0.12, 1 out to x + r <= 0.20; optionally one column in the two-layer
    part missing its top layer (a gap) and one sphere sitting on the one-layer tail (a stray stack, in
    contact with the pile). Then detached particles beyond the front: a touching pair on the floor, a stack of
    two, and a single sphere, none touching the pile.

    Returns x, pairs, the index set of the detached particles, the constructed network front (end of the
    one-layer run) and the constructed end of the two-layer part."""
    sites = []
    i = 0
    last2 = last1 = None
    gap_i = None
    while True:
        xc = R_EQ + i * D_EQ
        if xc + R_EQ > X_1 + 1e-12:
            break
        nl = 4 if xc < X_4 else 3 if xc < X_3 else 2 if xc < X_2 else 1
        if nl == 2:
            last2 = i
            if gap_i is None and xc > 0.5 * (X_3 + X_2):
                gap_i = i  # a column in the middle of the two-layer part loses its top particle
                if gap_column:
                    nl = 1
        last1 = i
        sites += [(i, j, k) for j in range(NY) for k in range(nl)]
        i += 1
    stray_i = int(round((0.16 - R_EQ) / D_EQ))
    if stray_on_tail:
        sites.append((stray_i, 2, 1))
    x, pairs = lattice(sites, (D_EQ, D_EQ, D_EQ), (R_EQ, R_EQ, R_EQ))
    # detached: a pair touching each other at x = 0.23 m, a stack of two at 0.25 m, a single at 0.27 m
    det = np.array(
        [
            [0.23, R_EQ, R_EQ],
            [0.23 + D_EQ, R_EQ, R_EQ],
            [0.25, 2 * R_EQ, R_EQ],
            [0.25, 2 * R_EQ, 3 * R_EQ],
            [0.27, 3 * R_EQ, R_EQ],
        ]
    )
    n0 = x.shape[0]
    det_pairs = np.array([[n0, n0 + 1], [n0 + 2, n0 + 3]])
    x = np.vstack([x, det])
    pairs = np.vstack([pairs, det_pairs])
    front_network = R_EQ + last1 * D_EQ + R_EQ
    end_two_layers = R_EQ + last2 * D_EQ + R_EQ
    return x, pairs, set(range(n0, n0 + 5)), front_network, end_two_layers


def test_deposit_excludes_detached() -> None:
    """Reference: the stepped pile's construction, in which every lattice particle is linked to the wall
    column through lattice neighbours and the five front particles touch none of them (gaps of > 1 cm). The
    mask is a set identity, so it is checked exactly."""
    x, pairs, detached, _, _ = stepped_pile()
    dep = metrics.deposit_mask(x.shape[0], pairs)
    assert set(np.flatnonzero(~dep)) == detached
    assert not metrics.deposit_mask(4, np.zeros((0, 2))).any()


def test_runout_both_definitions_stepped_pile() -> None:
    """Reference: the stepped pile (4, 3, 2, then 1 layer out to x = 0.20 m, with a one-column gap in the
    two-layer part and a stray sphere stacked on the one-layer tail) with detached particles beyond.

    Network definition: the constructed front of the one-layer run, ``(i_last + 1) d_eq``. It is the exact
    extreme of the same sums, so the tolerance is float64 round-off (1e-12 m), well inside the one-d_eq bound;
    without the deposit mask it would be the detached single at 0.27 m + r.

    Layer definition: the constructed end of the two-layer part, ``(i_last2 + 1) d_eq``; bins of one d_eq
    resolve it to within one bin, hence the tolerance of one d_eq. The gap column (one bin below threshold)
    must be bridged and the stray stack (many bins further) must not extend the two-layer part. A fixed layer
    thickness d_eq is the same for spheres, so it must give the same value."""
    x, pairs, _, front_ref, end2_ref = stepped_pile()
    ext = sphere_ext(x.shape[0])
    dep = metrics.deposit_mask(x.shape[0], pairs)
    l_net = metrics.runout_network(x, ext, dep)
    assert abs(l_net - front_ref) < 1e-12
    assert front_ref <= X_1 + 1e-12 and front_ref > X_1 - D_EQ
    assert metrics.runout_network(x, ext, None) == pytest.approx(0.27 + R_EQ, abs=1e-12)

    l_lay = metrics.runout_layers(x, ext, dep, D_EQ)
    assert abs(l_lay - end2_ref) <= D_EQ
    assert abs(l_lay - X_2) <= D_EQ
    assert metrics.runout_layers(x, ext, dep, D_EQ, layer_thickness=D_EQ) == l_lay
    # bridging every gap would let the stray stack at x = 0.16 m extend the two-layer part
    assert metrics.runout_layers(x, ext, dep, D_EQ, max_gap=100) > 0.16
    # without gap bridging the gap column ends the two-layer part early (before the constructed end)
    assert metrics.runout_layers(x, ext, dep, D_EQ, max_gap=0) < end2_ref - 2 * D_EQ


def test_runout_layers_robust_to_jitter() -> None:
    """Reference: the same stepped pile with every centre displaced randomly by up to 0.05 d_eq in x and y
    (the contact graph kept), as in a real, imperfect deposit. The constructed end of the two-layer part moves
    by at most 0.05 d_eq and the bins by one at most, so one d_eq (+ the jitter) bounds the error."""
    rng = np.random.default_rng(3)
    x, pairs, _, front_ref, end2_ref = stepped_pile()
    x = x.copy()
    x[:, :2] += rng.uniform(-0.05, 0.05, size=(x.shape[0], 2)) * D_EQ
    ext = sphere_ext(x.shape[0])
    dep = metrics.deposit_mask(x.shape[0], pairs)
    assert abs(metrics.runout_layers(x, ext, dep, D_EQ) - end2_ref) <= 1.05 * D_EQ
    assert abs(metrics.runout_network(x, ext, dep) - front_ref) <= 0.05 * D_EQ + 1e-12


def test_runout_layers_flat_prolates() -> None:
    """Reference: a pile of A = 3 prolate ellipsoids (volume of a d_eq sphere) lying flat with their long axis
    along x, on a touching lattice: two layers for x < 0.06 m, one layer beyond to 0.12 m. Two flat layers are
    4a = 1.39 d_eq high, below 1.5 d_eq, so only the default shape-aware layer thickness (mean vertical extent
    2a of the bin's particles) detects them; the constructed end of the two-layer part must be found within
    one bin (d_eq). With a fixed d_eq thickness no bin reaches 1.5 layers, giving NaN by definition."""
    s = Superquadric.from_aspect(3.0, 2.0, D_EQ)
    a, c = s.a, s.c
    sites = []
    last2 = None
    for i in range(int(0.12 / (2 * c))):
        nl = 2 if c + i * 2 * c < 0.06 else 1
        if nl == 2:
            last2 = i
        sites += [(i, j, k) for j in range(4) for k in range(nl)]
    x, pairs = lattice(sites, (2 * c, 2 * a, 2 * a), (c, a, a))
    n = x.shape[0]
    q = np.tile(quat_axis_angle((0, 1, 0), 0.5 * math.pi), (n, 1))  # body z -> world x
    ext = metrics.axis_extents(q, np.tile([a, a, c], (n, 1)), np.full((n, 2), 2.0))
    np.testing.assert_allclose(ext, np.tile([c, a, a], (n, 1)), rtol=1e-12)
    dep = metrics.deposit_mask(n, pairs)
    end2 = (last2 + 1) * 2 * c
    assert abs(metrics.runout_layers(x, ext, dep, D_EQ) - end2) <= D_EQ
    assert math.isnan(metrics.runout_layers(x, ext, dep, D_EQ, layer_thickness=D_EQ))
    with pytest.raises(ValueError, match="empty"):
        metrics.runout_layers(x, ext, np.zeros(n, bool), D_EQ)


# ------------------------------------------------------------------------------------------------------------
# deposit height


def test_deposit_height_sloped_left_face() -> None:
    """Reference: a sphere pile against the left wall whose wall column has 5, 4, 3, 4, 5 layers across the
    rows y = 0..4 d_eq (a wall effect) and one layer fewer per column away from the wall (down to one), plus a
    6-high tower 10 d_eq from the wall (outside the wall band) on the connected tail. The lowest height at the
    wall is the 3-layer top, exactly 3 d_eq; the box is 6 d_eq wide so the last y bin is empty and must be
    ignored (else H_f would be 0). Sums of d_eq multiples, so the tolerance is float64 round-off."""
    heights = [5, 4, 3, 4, 5]
    sites = []
    for i in range(12):
        for j, h in enumerate(heights):
            nl = max(h - i, 1)
            if i == 10:
                nl = 6
            sites += [(i, j, k) for k in range(nl)]
    x, pairs = lattice(sites, (D_EQ, D_EQ, D_EQ), (R_EQ, R_EQ, R_EQ))
    ext = sphere_ext(x.shape[0])
    dep = metrics.deposit_mask(x.shape[0], pairs)
    assert dep.all()
    h_f = metrics.deposit_height(x, ext, dep, d_eq=D_EQ, width=6 * D_EQ)
    assert h_f == pytest.approx(3 * D_EQ, rel=1e-12)
    # a band reaching the tower sees its 6 layers in every row, so the minimum becomes 6 d_eq
    h_wide = metrics.deposit_height(x, ext, dep, d_eq=D_EQ, width=6 * D_EQ, band=11 * D_EQ)
    assert h_wide == pytest.approx(6 * D_EQ, rel=1e-12)
    assert metrics.deposit_height(x + [1.0, 0, 0], ext, dep, d_eq=D_EQ, width=6 * D_EQ) == 0.0


def test_normalized_and_collapse_metrics() -> None:
    """Reference: the definitions (L_f - L_i)/L_i and H_f/H_i with hand values, and collapse_metrics on
    the stepped pile (spheres, identity orientation) agreeing exactly with the functions it combines (its
    H_f is the 4-layer wall column, 4 d_eq)."""
    out = metrics.normalized(0.15, 0.03, 0.06, 0.06)
    assert out["normalized_runout"] == pytest.approx(1.5, rel=1e-14)
    assert out["normalized_height"] == pytest.approx(0.5, rel=1e-14)

    x, pairs, _, _, _ = stepped_pile()
    n = x.shape[0]
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    res = metrics.collapse_metrics(
        x, q, np.full((n, 3), R_EQ), np.full((n, 2), 2.0), pairs,
        d_eq=D_EQ, initial_length=0.06, initial_height=0.06, width=NY * D_EQ, packing_fraction_initial=0.6,
    )  # fmt: skip
    ext = sphere_ext(n)
    dep = metrics.deposit_mask(n, pairs)
    assert res["runout_distance_layers"] == metrics.runout_layers(x, ext, dep, D_EQ)
    assert res["runout_distance_network"] == metrics.runout_network(x, ext, dep)
    assert res["runout_distance"] == res["runout_distance_layers"]
    assert res["deposit_height"] == pytest.approx(4 * D_EQ, rel=1e-12)
    assert res["normalized_runout"] == pytest.approx((res["runout_distance"] - 0.06) / 0.06, rel=1e-14)
    assert res["packing_fraction_initial"] == 0.6


# ------------------------------------------------------------------------------------------------------------
# energies, contacts


def test_energies_normalized_hand_state() -> None:
    """Reference: three particles (1, 2, 3 kg) at z = 0.1, 0.2, 0.3 m, so E_p0 = 9.81 * 1.4 J by hand; a
    second sample at z = 0.05, 0.1, 0.1 m with speeds 1, 0, 2 m/s (E_t = 0.5 + 6 = 6.5 J), E_r = 0.25 J and
    the dissipated energy closing the balance. Ratios of hand-computed numbers: float64 round-off
    tolerance."""
    m = np.array([1.0, 2.0, 3.0])
    x0 = np.array([[0, 0, 0.1], [0, 0, 0.2], [0, 0, 0.3]])
    x1 = np.array([[0, 0, 0.05], [0, 0, 0.1], [0, 0, 0.1]])
    e0 = 9.81 * 1.4
    e1 = 9.81 * (0.05 + 0.2 + 0.3)
    assert metrics.potential_energy(x0, m) == pytest.approx(e0, rel=1e-14)
    assert metrics.potential_energy(x1, m) == pytest.approx(e1, rel=1e-14)
    et, er = 6.5, 0.25
    ed = e0 - e1 - et - er
    series = {
        "time": np.array([0.0, 0.1]),
        "potential_energy": np.array([e0, e1]),
        "kinetic_energy_translational": np.array([0.0, et]),
        "kinetic_energy_rotational": np.array([0.0, er]),
        "dissipated_energy": np.array([0.0, ed]),
    }
    out = metrics.energies_normalized(series, e0)
    np.testing.assert_allclose(out["potential_energy"], [1.0, e1 / e0], rtol=1e-14)
    np.testing.assert_allclose(out["kinetic_energy_translational"], [0.0, 6.5 / 13.734], rtol=1e-12)
    np.testing.assert_allclose(out["kinetic_energy_rotational"], [0.0, 0.25 / 13.734], rtol=1e-12)
    np.testing.assert_allclose(out["total"], [1.0, 1.0], rtol=1e-14)
    np.testing.assert_array_equal(out["time"], series["time"])
    default = metrics.energies_normalized(series)  # E_p0 taken from the first sample
    np.testing.assert_array_equal(default["potential_energy"], out["potential_energy"])
    with pytest.raises(ValueError, match="E_p0"):
        metrics.energies_normalized(series, 0.0)


def test_coordination_and_mean_normal_force() -> None:
    """Reference: a hand-made contact graph on 6 particles, a triangle (0, 1, 2), a pair (3, 4) and a rattler
    (5): K = 4, so Z = 2 K / N = 8/6 and, without the rattler, 8/5; normal forces 1, 2, 3 and a signed -4 N
    give sum |F_n| / K = 2.5 N. Exact rational values: float64 round-off tolerance."""
    pairs = np.array([[0, 1], [1, 2], [2, 0], [3, 4]])
    assert metrics.coordination_number(6, pairs) == pytest.approx(8 / 6, rel=1e-15)
    assert metrics.coordination_number(6, pairs, exclude_rattlers=True) == pytest.approx(8 / 5, rel=1e-15)
    assert metrics.coordination_number(6, np.zeros((0, 2))) == 0.0
    assert metrics.mean_normal_force(np.array([1.0, 2.0, 3.0, -4.0])) == pytest.approx(2.5, rel=1e-15)
    assert metrics.mean_normal_force(np.zeros(0)) == 0.0


def test_connected_components_vs_bfs() -> None:
    """Reference: breadth-first search (written here) on the hand graph above and on a random graph of the
    production size, 25,000 particles and 100,000 edges (plus a long chain, the worst case for label
    propagation); labellings are integer partitions, compared exactly."""
    lab = metrics.connected_components(6, np.array([[0, 1], [1, 2], [2, 0], [3, 4]]))
    np.testing.assert_array_equal(lab, [0, 0, 0, 1, 1, 2])
    rng = np.random.default_rng(7)
    n = 25_000
    pairs = rng.integers(0, n, size=(100_000, 2))
    chain = rng.permutation(n)[:5000]
    pairs = np.vstack([pairs, np.stack([chain[:-1], chain[1:]], axis=1)])
    np.testing.assert_array_equal(metrics.connected_components(n, pairs), bfs_components(n, pairs))
    sparse = rng.integers(0, n, size=(12_000, 2))  # below the percolation threshold: many components
    np.testing.assert_array_equal(metrics.connected_components(n, sparse), bfs_components(n, sparse))
    with pytest.raises(ValueError, match="pair indices"):
        metrics.connected_components(3, np.array([[0, 3]]))


# ------------------------------------------------------------------------------------------------------------
# orientation


@pytest.mark.parametrize("theta", [0.0, 45.0, 90.0, 135.0])
@pytest.mark.parametrize("A", [3.0, 1.0 / 3.0])
def test_long_axis_angle_known_rotations(theta: float, A: float) -> None:
    """Reference: particles whose long axis is put at a known angle theta in the x-z plane by a rotation
    about y (prolate A = 3: long body axis z, rotated by 90 - theta deg; oblate A = 1/3: long axis body x,
    rotated by -theta deg), after an arbitrary spin about that long axis, which must not change the angle.
    The quaternions are exact to float64 round-off, so the angle is checked to 1e-9 deg (modulo 180)."""
    s = Superquadric.from_aspect(A, 2.0, D_EQ)
    abc = np.array([s.a, s.b, s.c])
    long_body = (0, 0, 1) if A > 1 else (1, 0, 0)
    phi = 90.0 - theta if A > 1 else -theta
    spins = np.linspace(0.0, 2 * math.pi, 5)
    q = np.array(
        [quat_mul(quat_axis_angle((0, 1, 0), math.radians(phi)), quat_axis_angle(long_body, w)) for w in spins]
    )
    for qi in q:  # the construction itself: long axis at (cos theta, 0, sin theta) up to sign
        d = rotate(qi, np.array(long_body, dtype=float))
        assert abs(abs(d @ [math.cos(math.radians(theta)), 0, math.sin(math.radians(theta))]) - 1) < 1e-12
    ang = metrics.long_axis_angles(q, np.tile(abc, (len(q), 1)))
    err = np.abs(ang - theta) % 180.0
    assert np.all(np.minimum(err, 180.0 - err) < 1e-9)
    assert np.all((ang >= 0.0) & (ang < 180.0))


def test_long_axis_special_cases_and_histogram() -> None:
    """Reference: the documented conventions. A sphere reports body z (identity: 90 deg; rotated by 30 deg
    about +y, body z goes to (sin 30, 0, cos 30): 60 deg); an oblate reports body x, its symmetry axis is
    available through body_axis=2; an axis along y has no x-z angle (NaN). Histogram counts of hand-placed
    angles over 10-degree bins, exact."""
    sph = np.full((1, 3), R_EQ)
    ident = np.array([[0.0, 0.0, 0.0, 1.0]])
    assert metrics.long_axis_angles(ident, sph)[0] == pytest.approx(90.0, abs=1e-12)
    tilt = quat_axis_angle((0, 1, 0), math.radians(30.0))[None, :]  # body z -> (sin 30, 0, cos 30): 60 deg
    assert metrics.long_axis_angles(tilt, sph)[0] == pytest.approx(60.0, abs=1e-9)
    oblate = np.array([[2.0, 2.0, 1.0]])
    assert metrics.long_axis_angles(ident, oblate)[0] == pytest.approx(0.0, abs=1e-12)
    assert metrics.long_axis_angles(ident, oblate, body_axis=2)[0] == pytest.approx(90.0, abs=1e-12)
    along_y = quat_axis_angle((1, 0, 0), 0.5 * math.pi)[None, :]  # body z -> -y
    assert math.isnan(metrics.long_axis_angles(along_y, np.array([[1.0, 1.0, 3.0]]))[0])

    counts, edges = metrics.orientation_histogram(np.array([0.0, 5.0, 45.0, 90.0, 135.0, 179.9, np.nan]))
    assert edges[0] == 0.0 and edges[-1] == 180.0 and len(edges) == 19
    expected = np.zeros(18, dtype=int)
    expected[[4, 9, 13, 17]] = 1  # 45, 90, 135 open their bins; 179.9 is in the last; NaN dropped
    expected[0] = 2  # 0 and 5
    np.testing.assert_array_equal(counts, expected)


# ------------------------------------------------------------------------------------------------------------
# extents


EXTENT_SHAPES = [
    Superquadric.from_aspect(3.0, 2.0, D_EQ),
    Superquadric.from_aspect(1.0 / 3.0, 5.0, D_EQ),
    Superquadric.from_aspect(1.0, 8.0, D_EQ),
    Superquadric(1.0e-3, 2.0e-3, 3.0e-3, 4.0, 4.0),
    Superquadric(1.5e-3, 1.0e-3, 2.5e-3, 2.0, 6.0),  # m != n: cylinder-like
    Superquadric(1.0e-3, 1.2e-3, 0.8e-3, 5.0, 3.0),  # m != n, m > n
]


@pytest.mark.parametrize("s", EXTENT_SHAPES, ids=lambda s: f"{s.a:.1e}-{s.b:.1e}-{s.c:.1e}-m{s.m:g}-n{s.n:g}")
def test_axis_extents_vs_device_support(s: Superquadric) -> None:
    """Reference: the device support function (``Superquadric.support``, Warp CPU, float32) evaluated at the
    world axes expressed in the body frame, ``e_k = support(R^T e_k) . R^T e_k``, for 12 random orientations,
    and along -e_k (point symmetry). The closed form is float64, so the tolerance is the device function's
    float32 budget, 10 eps32 relative (tests/test_shapes.py). Identity orientation must give (a, b, c)."""
    rng = np.random.default_rng(11)
    q = rng.normal(size=(12, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    ext = metrics.axis_extents(q, np.tile([s.a, s.b, s.c], (12, 1)), np.tile([s.m, s.n], (12, 1)))
    qc = q * [-1, -1, -1, 1]  # inverse rotations
    u = np.array([rotate(qi, e) for qi in qc for e in np.eye(3)])  # world axes in body frames, (36, 3)
    ref = np.asarray(s.support_height(u)).reshape(12, 3)
    ref_neg = np.asarray(s.support_height(-u)).reshape(12, 3)
    np.testing.assert_allclose(ext, ref, rtol=10 * EPS32, atol=0)
    np.testing.assert_allclose(ext, ref_neg, rtol=10 * EPS32, atol=0)
    ident = metrics.axis_extents(np.array([[0, 0, 0, 1.0]]), np.array([[s.a, s.b, s.c]]), np.array([[s.m, s.n]]))
    np.testing.assert_allclose(ident[0], [s.a, s.b, s.c], rtol=1e-14)


# ------------------------------------------------------------------------------------------------------------
# packing, velocity field


def test_column_packing_fraction_cubic_lattice() -> None:
    """Reference: a 4 x 4 x 4 simple cubic lattice of touching spheres fills the box L = W = H = 4 d_eq, whose
    solid fraction is pi/6 exactly; float64 round-off tolerance."""
    x, _ = lattice([(i, j, k) for i in range(4) for j in range(4) for k in range(4)], (D_EQ,) * 3, (R_EQ,) * 3)
    vol = np.full(x.shape[0], math.pi * D_EQ**3 / 6.0)
    phi = metrics.column_packing_fraction(x, sphere_ext(x.shape[0]), vol, 4 * D_EQ, 4 * D_EQ)
    assert phi == pytest.approx(math.pi / 6.0, rel=1e-12)
    assert metrics.packing_fraction(1.0, 4.0) == 0.25


def test_velocity_field_binning() -> None:
    """Reference: hand-placed particles on a 4 x 2 (x, z) grid over [0, 4] x [0, 2] m: two in cell (x 0, z 0)
    with speeds |(3, 4, 0)| = 5 and 1 (mean 3; y is projected out), one in cell (x 3, z 1) with speed 2, one
    outside the grid (dropped); all other cells NaN. Exact arithmetic."""
    x = np.array([[0.5, 0.0, 0.5], [0.2, 9.0, 0.9], [3.5, 0.0, 1.5], [5.0, 0.0, 0.5]])
    v = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0], [0.0, 2.0, 0.0], [9.0, 9.0, 9.0]])
    speed, xe, ze = metrics.velocity_field(x, v, bins=(4, 2), extent=(0.0, 4.0, 0.0, 2.0))
    assert speed.shape == (2, 4)
    np.testing.assert_array_equal(xe, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(ze, [0, 1, 2])
    assert speed[0, 0] == 3.0 and speed[1, 3] == 2.0
    assert np.isnan(speed).sum() == 6


def test_reaches_end_wall_threshold() -> None:
    """Reference: the definition, front >= L_box - d_eq / 2 (a particle end within half a diameter of the end
    wall rests against it). On the stepped pile the flag follows the deposit front (runout_distance_network):
    a box ending 0.4 d_eq beyond the front is reached, one ending 0.6 d_eq beyond is not, and without a box
    length collapse_metrics leaves the key out. Exact comparisons of float64 sums: no tolerance needed beyond
    keeping the test lengths 0.1 d_eq away from the threshold."""
    assert metrics.reaches_end_wall(0.5 - 0.4 * D_EQ, 0.5, D_EQ)
    assert not metrics.reaches_end_wall(0.5 - 0.6 * D_EQ, 0.5, D_EQ)
    assert metrics.reaches_end_wall(0.5, 0.5, D_EQ)
    x, pairs, _, _, _ = stepped_pile()
    n = x.shape[0]
    args = (x, np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), np.full((n, 3), R_EQ), np.full((n, 2), 2.0), pairs)
    kw = {"d_eq": D_EQ, "initial_length": 0.06, "initial_height": 0.06, "width": NY * D_EQ}
    front = metrics.collapse_metrics(*args, **kw)["runout_distance_network"]
    assert "runout_end_wall" not in metrics.collapse_metrics(*args, **kw)
    assert metrics.collapse_metrics(*args, **kw, domain_length=front + 0.4 * D_EQ)["runout_end_wall"] is True
    assert metrics.collapse_metrics(*args, **kw, domain_length=front + 0.6 * D_EQ)["runout_end_wall"] is False


# ------------------------------------------------------------------------------------------------------------
# proximity graph (the deposit with gaps)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1)[:, None]


def brute_pairs(x: np.ndarray, linked) -> set[tuple[int, int]]:
    """All pairs i < j for which ``linked(i, j)`` holds, by a double loop."""
    n = x.shape[0]
    return {(i, j) for i in range(n) for j in range(i + 1, n) if linked(i, j)}


def test_candidate_pairs_vs_double_loop() -> None:
    """Reference: a double loop over all pairs of 400 random centres (float64 distances compared with the same
    cutoff, so the sets are identical unless a distance equals the cutoff to the last bit, which random draws
    do not produce). Also checks each pair is found once, from its smaller index."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.05, 0.05, size=(400, 3)) * np.array([1.0, 0.5, 0.2])
    cut = 0.011
    got = metrics._candidate_pairs(x, cut)
    assert got.shape[0] == len({tuple(r) for r in got})
    assert (got[:, 0] < got[:, 1]).all()
    ref = brute_pairs(x, lambda i, j: float(np.sum((x[j] - x[i]) ** 2)) <= cut * cut)
    assert {tuple(map(int, r)) for r in got} == ref
    assert len(ref) > 100  # the scene is dense enough to test something


def test_proximity_pairs_spheres_and_ellipsoids_exact() -> None:
    """Reference: the closed forms of the test for spheres, ``|x_j - x_i| <= r_i + r_j + gap`` (there it is the
    exact surface-gap test), and for ellipsoids (B = 2) on the same seven axes (line of centres, both particles'
    body axes) with the ellipsoid's support function ``h(u) = sqrt(u^T R diag(a^2, b^2, c^2) R^T u)``, a
    formula independent of the dual-norm code path. Same float64 comparisons on both sides up to rounding
    (~1e-16 relative); pairs within 1e-12 m of the threshold are left out of the comparison."""
    rng = np.random.default_rng(5)
    n, gap = 250, 0.4e-3
    x = rng.uniform(0.0, 0.04, size=(n, 3))
    r = rng.uniform(0.8, 1.6, size=n) * R_EQ
    semi = np.repeat(r[:, None], 3, axis=1)
    expo = np.full((n, 2), 2.0)
    ident = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))

    def margin_sphere(i: int, j: int) -> float:
        return float(np.linalg.norm(x[j] - x[i]) - (r[i] + r[j] + gap))

    got = {tuple(map(int, p)) for p in metrics.proximity_pairs(x, ident, semi, expo, gap)}
    ref = brute_pairs(x, lambda i, j: margin_sphere(i, j) <= 0.0)
    close = brute_pairs(x, lambda i, j: abs(margin_sphere(i, j)) < 1e-12)
    assert got - close == ref - close and len(ref) > 20

    abc = np.stack([r, r * rng.uniform(0.4, 1.0, n), r * rng.uniform(1.0, 3.0, n)], axis=1)
    q = random_quats(rng, n)
    M, axes = [], []
    for k in range(n):
        R = np.stack([rotate(q[k], e) for e in np.eye(3)], axis=1)  # columns: body axes in world coordinates
        M.append(R @ np.diag(abc[k] ** 2) @ R.T)
        axes.append(list(R.T))

    def margin_ell(i: int, j: int) -> float:
        d = x[j] - x[i]
        us = [d / np.linalg.norm(d)] + axes[i] + axes[j]
        return max(float(abs(d @ u) - math.sqrt(u @ M[i] @ u) - math.sqrt(u @ M[j] @ u) - gap) for u in us)

    got = {tuple(map(int, p)) for p in metrics.proximity_pairs(x, q, abc, expo, gap)}
    ref = brute_pairs(x, lambda i, j: margin_ell(i, j) <= 0.0)
    close = brute_pairs(x, lambda i, j: abs(margin_ell(i, j)) < 1e-12)
    assert got - close == ref - close and len(ref) > 20


def test_proximity_pairs_facing_boxes() -> None:
    """Reference: two axis-aligned blocky particles (B = 8, half-edge a) side by side along x, shifted by a
    along y so that their faces x = +-a face each other over half their width, with a face gap g' = 0.2 a.
    Along the face normal x the support is exactly a (``h(e_x) = a`` for any exponent), so the pair is at least
    g' apart: not linked at gap 0 or 0.15 a (the line of centres alone would link it at gap 0: its separation
    there is negative). The true distance is at most the sampled surface distance (about 0.2 a, the faces are
    flat near their centres), so at gap 0.5 a it is linked. Margins of 0.05 a against float64 rounding."""
    a = 5e-3
    x = np.array([[0.0, 0.0, 0.0], [2 * a + 0.2 * a, a, 0.0]])
    args = (x, np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)), np.full((2, 3), a), np.full((2, 2), 8.0))
    assert metrics.proximity_pairs(*args, 0.0).shape == (0, 2)
    assert metrics.proximity_pairs(*args, 0.15 * a).shape == (0, 2)
    u = x[1] / np.linalg.norm(x[1])
    h = metrics.support_function(u[None, :], np.full((1, 3), a), np.full((1, 2), 8.0))[0]
    assert np.linalg.norm(x[1]) - 2 * h < 0.0
    s0 = sampled_surface(np.full(3, a), 8.0, np.array([0.0, 0.0, 0.0, 1.0]), x[0])
    s1 = sampled_surface(np.full(3, a), 8.0, np.array([0.0, 0.0, 0.0, 1.0]), x[1])
    diff = s0[:, None, :] - s1[None, :, :]
    assert float(np.sqrt(np.einsum("abk,abk->ab", diff, diff).min())) < 0.5 * a
    assert metrics.proximity_pairs(*args, 0.5 * a).tolist() == [[0, 1]]


def sampled_surface(abc: np.ndarray, B: float, q: np.ndarray, x: np.ndarray, k: int = 24) -> np.ndarray:
    """Points on a superquadric surface (m = n = B) from its parametric form, in world coordinates, shape
    (k * 2k, 3): ``(a C(eta) C(w), b C(eta) S(w), c S(eta))`` with ``C(t) = sgn(cos t) |cos t|^(2/B)``."""
    eta, w = np.meshgrid(np.linspace(-0.5 * np.pi, 0.5 * np.pi, k), np.linspace(-np.pi, np.pi, 2 * k))

    def f(t, fn):
        v = fn(t)
        return np.sign(v) * np.abs(v) ** (2.0 / B)

    body = np.stack(
        [abc[0] * f(eta, np.cos) * f(w, np.cos), abc[1] * f(eta, np.cos) * f(w, np.sin), abc[2] * f(eta, np.sin)], -1
    )
    R = np.stack([rotate(q, e) for e in np.eye(3)], axis=1)
    return x + body.reshape(-1, 3) @ R.T


def test_proximity_pairs_link_every_pair_within_the_gap() -> None:
    """Reference: brute-force surface distances of random blocky superquadrics (A in [1/3, 3], B in [2, 8]),
    the minimum over 1,152 x 1,152 sampled surface points of each nearby pair. A sampled distance is at least the
    true one, so a pair whose sampled distance is within ``gap`` truly is, and the test must link it (it is a
    necessary condition, proved in the docstring): asserted with no tolerance. Pairs farther apart than the
    circumradii plus the gap must not be linked."""
    rng = np.random.default_rng(11)
    n, gap = 60, 0.3 * R_EQ
    x = rng.uniform(0.0, 0.012, size=(n, 3))
    A = np.exp(rng.uniform(np.log(1 / 3), np.log(3), n))
    B = rng.uniform(2.0, 8.0, n)
    abc = np.stack([R_EQ * np.ones(n), R_EQ * np.ones(n), R_EQ * A], axis=1) / np.cbrt(A)[:, None]
    q = random_quats(rng, n)
    got = {tuple(map(int, p)) for p in metrics.proximity_pairs(x, q, abc, np.stack([B, B], 1), gap)}
    surf = [sampled_surface(abc[k], B[k], q[k], x[k]) for k in range(n)]
    circ = np.linalg.norm(abc, axis=1)
    within = 0
    for i in range(n):
        for j in range(i + 1, n):
            d = float(np.linalg.norm(x[j] - x[i]))
            if d > circ[i] + circ[j] + gap:
                assert (i, j) not in got
                continue
            diff = surf[i][:, None, :] - surf[j][None, :, :]
            if float(np.sqrt(np.einsum("abk,abk->ab", diff, diff).min())) <= gap:
                within += 1
                assert (i, j) in got
    assert within > 20


def test_proximity_deposit_bridges_gaps_up_to_the_gap() -> None:
    """Reference: a row of 10 spheres whose surfaces are 0.2 d_eq apart (spacing 1.2 d_eq) plus one sphere
    whose surface is 2 d_eq from the row's last. With a gap of 0.25 d_eq the row is one deposit and the far
    sphere is not; with 0.15 d_eq no pair is linked (no deposit at all); with 2.05 d_eq all eleven are.
    Margins of 0.05 d_eq or more against float64 rounding: exact set identities."""
    x = np.zeros((11, 3))
    x[:10, 0] = np.arange(10) * 1.2 * D_EQ
    x[10, 0] = x[9, 0] + 3.0 * D_EQ
    args = (x, np.tile([0.0, 0.0, 0.0, 1.0], (11, 1)), np.full((11, 3), R_EQ), np.full((11, 2), 2.0))
    dep = metrics.deposit_mask(11, metrics.proximity_pairs(*args, 0.25 * D_EQ))
    assert dep[:10].all() and not dep[10]
    assert metrics.proximity_pairs(*args, 0.15 * D_EQ).shape == (0, 2)
    assert metrics.deposit_mask(11, metrics.proximity_pairs(*args, 2.05 * D_EQ)).all()
    with pytest.raises(ValueError, match="gap"):
        metrics.proximity_pairs(*args, -1e-3)


def test_runout_radius_closed_forms() -> None:
    """Reference: reaches by hand. Spheres at distances 0.05, 0.08, 0.11 m from an axis at (0.3, 0.2) reach
    r + R_EQ; an ellipsoid (a, b, c) = (3, 1, 1) R_EQ with its long axis turned 90 degrees about z, sitting on the
    y line through the axis, reaches r + 3 R_EQ (its long axis is radial), and a detached sphere farther out
    is ignored through the deposit mask. float64 arithmetic of a few operations: 1e-12 m."""
    c = (0.3, 0.2)
    x = np.array([[0.35, 0.2, 0.0], [0.3, 0.12, 0.0], [0.3 - 0.11 / math.sqrt(2), 0.2 + 0.11 / math.sqrt(2), 0.0]])
    n = 3
    args = (np.full((n, 3), R_EQ), np.full((n, 2), 2.0))
    ident = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    assert metrics.runout_radius(x, ident, *args, None, c) == pytest.approx(0.11 + R_EQ, abs=1e-12)
    assert metrics.runout_radius(x, ident, *args, np.array([True, True, False]), c) == pytest.approx(
        0.08 + R_EQ, abs=1e-12
    )
    assert math.isnan(metrics.runout_radius(x, ident, *args, np.zeros(n, dtype=bool), c))
    xe = np.array([[0.3, 0.2 + 0.09, 0.0], [0.3, 0.2 + 0.5, 0.0]])
    qe = np.stack([quat_axis_angle((0, 0, 1), 0.5 * math.pi), [0.0, 0.0, 0.0, 1.0]])
    semi = np.array([[3 * R_EQ, R_EQ, R_EQ], [R_EQ, R_EQ, R_EQ]])
    got = metrics.runout_radius(xe, qe, semi, np.full((2, 2), 2.0), np.array([True, False]), c)
    assert got == pytest.approx(0.09 + 3 * R_EQ, abs=1e-12)


def test_front_end_time_by_hand():
    """Reference: the definition, by hand, on a made-up front (d_eq = 1 mm): the front advances 10 mm by t = 0.3 s,
    then creeps 0.5 mm until t = 0.6 s and 0.4 mm more until 1.0 s. After t = 0.3 s it advances 0.9 mm < d_eq in
    all, after 0.2 s (front 7 mm) 3.9 mm, so the end is 0.3 s; a NaN sample (no two-layer bin) is skipped; with a
    larger d_eq (5 mm) the end moves to the first sample within 5 mm of the furthest front (0.2 s); all NaN gives
    NaN."""
    from sqwarp.metrics import front_end_time

    t = np.array([0.0, 0.1, 0.2, 0.3, 0.45, 0.6, 1.0])
    f = np.array([0.0, 3.0, 7.0, 10.0, np.nan, 10.5, 10.9]) * 1e-3
    assert front_end_time(t, f, 1e-3) == 0.3
    assert front_end_time(t, f, 5e-3) == 0.2
    assert np.isnan(front_end_time(t, np.full(7, np.nan), 1e-3))
