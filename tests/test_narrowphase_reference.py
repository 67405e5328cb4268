# SPDX-License-Identifier: Apache-2.0
"""Self-tests of the float64 narrow-phase oracle (``tests/narrowphase_reference.py``) against closed forms,
brute force and the stationarity condition, so that the Warp narrow-phase tests can trust it.

Tolerances follow from the oracle's error budget (module docstring there): its polish resolves deepest
points to ~eps/h ~ 1e-11 of the particle size (fourth-order stencil with h = 3e-5 max(a, b, c), truncation
below that), the normal inherits that times the curvature ratio (~10 for blocky edges), and the overlap is
stationary in the point errors: it moves only by the normal error times the small tangential part of
p_A - p_B. Each tolerance below keeps a margin of 20-100 over that budget (stated per test), never fitted to
the measured errors.
"""

from __future__ import annotations

import narrowphase_reference as nr
import numpy as np
import pytest

# Shape classes of the narrow-phase tests: aspect ratio A, blockiness B (m = n = B), d_eq = 1.
CLASSES = [(A, B) for A in (1.0 / 3.0, 1.0, 3.0) for B in (2, 3, 5, 8)]
# A few classes (every aspect, both blockiness extremes) for the costlier tests.
SUBSET = [(1.0 / 3.0, 8), (1.0, 2), (3.0, 5), (1.0, 3)]


def _rotate_all(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    return v @ R.T


def _quat_mul(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product, (x, y, z, w) order, broadcast over leading axes."""
    x1, y1, z1, w1 = np.moveaxis(q1, -1, 0)
    x2, y2, z2, w2 = np.moveaxis(q2, -1, 0)
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def _stationarity_residual(p: np.ndarray, n_own: np.ndarray, x_other, q_other, abc_other, mn_other):
    """|n_own x grad N_other / |grad N_other|| at p: zero at a constrained minimiser (Lagrange condition)."""
    R = nr.rotation_matrix(q_other)
    pb = np.einsum("kji,kj->ki", R, p - x_other)
    g = np.einsum("kij,kj->ki", R, nr.gauge_grad(pb, abc_other, mn_other))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    return np.linalg.norm(np.cross(n_own, g), axis=1)


def test_from_aspect_volume():
    """``from_aspect`` sizes: the superquadric volume 8 a b c Gamma(1+1/B)^3 / Gamma(1+3/B) (closed form)
    equals pi d_eq^3 / 6, and B = 2, A = 1 is the sphere of radius d_eq / 2; round-off tolerance."""
    import math

    for A, B in CLASSES:
        abc, mn = nr.from_aspect(A, B, d_eq=1.0)
        k = math.gamma(1 + 1 / B) ** 3 / math.gamma(1 + 3 / B)
        assert 8 * abc.prod() * k == pytest.approx(math.pi / 6, rel=1e-13)
        assert abc[2] == pytest.approx(A * abc[0], rel=1e-14) and mn.tolist() == [B, B]
    abc, _ = nr.from_aspect(1.0, 2)
    np.testing.assert_allclose(abc, 0.5, rtol=1e-14)


@pytest.mark.parametrize("mn", [(2, 2), (3, 3), (8, 8), (4, 8), (8, 3), (2.5, 6.5)])
def test_gauge_on_surface_and_gradient(mn):
    """The signed-power parametrisation lies on the level set N = 1 (closed form, round-off ~1e-15 of pow),
    N is degree-1 homogeneous, and the analytic gradient matches float64 central differences: step 1e-6 gives
    truncation ~1e-12 |N'''| and round-off ~eps/1e-6 = 2e-10 relative, so 1e-7 relative is safe."""
    rng = np.random.default_rng(0)
    abc = np.array([0.7, 0.4, 1.1])
    eta = np.arcsin(rng.uniform(-1, 1, 2000))
    omega = rng.uniform(-np.pi, np.pi, 2000)
    s = nr.surface_points(abc, mn, eta, omega)
    np.testing.assert_allclose(nr.gauge(s, abc, mn), 1.0, atol=1e-13)
    p = rng.normal(size=(500, 3))
    np.testing.assert_allclose(nr.gauge(2.5 * p, abc, mn), 2.5 * nr.gauge(p, abc, mn), rtol=1e-13)
    g = nr.gauge_grad(p, abc, mn)
    h = 1e-6
    fd = np.stack([(nr.gauge(p + h * e, abc, mn) - nr.gauge(p - h * e, abc, mn)) / (2 * h) for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(g, fd, atol=1e-7 * np.abs(g).max())
    # Euler's relation for a degree-1 homogeneous function: p . grad N = N (exact identity, round-off).
    np.testing.assert_allclose(np.einsum("ki,ki->k", p, g), nr.gauge(p, abc, mn), rtol=1e-12)


def test_rotation_matrix():
    """Quaternion (x, y, z, w) = (0, 0, sin 45 deg, cos 45 deg) turns x into y (closed form); random ones give
    proper orthogonal matrices and compose like the Hamilton product; round-off tolerance."""
    s = np.sqrt(0.5)
    R = nr.rotation_matrix(np.array([0.0, 0.0, s, s]))
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    rng = np.random.default_rng(1)
    q1, q2 = nr.random_quaternions(rng, 100), nr.random_quaternions(rng, 100)
    R1, R2 = nr.rotation_matrix(q1), nr.rotation_matrix(q2)
    np.testing.assert_allclose(R1 @ np.swapaxes(R1, 1, 2), np.broadcast_to(np.eye(3), R1.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R1), 1.0, atol=1e-14)
    np.testing.assert_allclose(nr.rotation_matrix(_quat_mul(q1, q2)), R1 @ R2, atol=1e-14)


def test_sphere_sphere_closed_form():
    """Spheres (a = b = c = r, m = n = 2), random radii, poses and centre distances (overlapping and
    separated): overlap = r_A + r_B - |d|, normal = d / |d|, p_A = x_A + r_A d/|d| (closed form). The overlap
    is stationary in the point error, so 1e-10 (absolute, radii ~1 m) is a 1e4 margin over round-off;
    points and normals are tested at 1e-9 against the ~1e-11 polish resolution."""
    rng = np.random.default_rng(2)
    K = 300
    ra, rb = rng.uniform(0.3, 1.5, K), rng.uniform(0.3, 1.5, K)
    u = rng.normal(size=(K, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    d = (ra + rb) * rng.uniform(0.7, 1.1, K)
    xa = rng.uniform(-2, 2, (K, 3))
    xb = xa + d[:, None] * u
    qa, qb = nr.random_quaternions(rng, K), nr.random_quaternions(rng, K)
    r = nr.contact_geometry(xa, qa, np.repeat(ra[:, None], 3, 1), (2, 2), xb, qb, np.repeat(rb[:, None], 3, 1), (2, 2))
    np.testing.assert_allclose(r["overlap"], ra + rb - d, atol=1e-10)
    np.testing.assert_allclose(r["normal"], u, atol=1e-9)
    np.testing.assert_allclose(r["p_a"], xa + ra[:, None] * u, atol=1e-9)
    np.testing.assert_allclose(r["p_b"], xb - rb[:, None] * u, atol=1e-9)
    np.testing.assert_array_equal(r["in_contact"], d < ra + rb)


def _aligned_pairs(rng, K, mn_a, mn_b):
    """Pairs with parallel body axes, B's centre on a principal axis of both, and a common random rigid
    motion. Returns poses, shapes and the closed-form overlap and normal."""
    axis = rng.integers(0, 3, K)
    abc_a, abc_b = rng.uniform(0.2, 1.0, (K, 3)), rng.uniform(0.2, 1.0, (K, 3))
    sign = rng.choice([-1.0, 1.0], K)
    reach = abc_a[np.arange(K), axis] + abc_b[np.arange(K), axis]
    d = reach * rng.uniform(0.8, 1.1, K)
    e = np.zeros((K, 3))
    e[np.arange(K), axis] = sign
    q = nr.random_quaternions(rng, K)
    R = nr.rotation_matrix(q)
    x0 = rng.uniform(-1, 1, (K, 3))
    xa = x0
    xb = x0 + np.einsum("kij,kj->ki", R, d[:, None] * e)
    return xa, q, abc_a, mn_a, xb, q.copy(), abc_b, mn_b, reach - d, np.einsum("kij,kj->ki", R, e)


@pytest.mark.parametrize(
    "mn_a, mn_b, normal_tol",
    [((2, 2), (2, 2), 1e-8), ((2, 2), (3, 3), 1e-8), ((4, 8), (2.5, 6.5), 1e-7)],
)
def test_aligned_axis_closed_form(mn_a, mn_b, normal_tol):
    """Ellipsoids (and superquadrics, m != n included) with parallel axes and centres on a common principal
    axis, in a random common pose: the tangent planes at the axis vertices separate the scaled bodies, so p_A,
    p_B are the vertices and overlap = a_A + a_B - d exactly (closed form), normal = the axis. Overlap: the
    1e-10 budget of the sphere test. Normal: 1e-8 where one body is an ellipsoid (quadratic objective,
    ~1e-11 point budget times curvature ratios ~10-100); where both vertices are flat (exponents >= 2.5 in
    every direction) the objective grows like |s|^2.5, values resolve s only to ~a (60 eps)^(1/2.5) ~ 3e-6 a
    and the normal tilts by ~(s/a)^1.5 ~ 5e-9, so 1e-7."""
    rng = np.random.default_rng(3)
    xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b, overlap, n = _aligned_pairs(rng, 200, mn_a, mn_b)
    r = nr.contact_geometry(xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b)
    np.testing.assert_allclose(r["overlap"], overlap, atol=1e-10)
    np.testing.assert_allclose(r["normal"], n, atol=normal_tol)
    np.testing.assert_array_equal(r["in_contact"], overlap > 0)


@pytest.mark.parametrize("mn", [(8, 8), (8, 4)])
def test_cube_like_face_to_face(mn):
    """Blocky particles (m = 8) face to face with parallel axes, centres on a common axis: overlap along the
    axis = a_A + a_B - d (closed form). The objective is flat to order (s/a)^8 over the face, so the point is
    only defined to s ~ a eps^(1/8) ~ 0.01 a, which moves the overlap by ~a (s/a)^8 ~ eps a and tilts the
    normal by ~(s/a)^7 ~ 1e-14; 1e-6 is the conservative tolerance the narrow-phase tests need."""
    rng = np.random.default_rng(4)
    xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b, overlap, n = _aligned_pairs(rng, 200, mn, mn)
    r = nr.contact_geometry(xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b)
    np.testing.assert_allclose(r["overlap"], overlap, atol=1e-6)
    np.testing.assert_allclose(r["normal"], n, atol=1e-6)


def _class_pairs(rng, K, A, B, overlap_range=(0.005, 0.15)):
    abc, mn = nr.from_aspect(A, B)
    xa, qa, xb, qb = nr.random_overlapping_pairs(rng, K, abc, mn, abc, mn, overlap_range=overlap_range)
    return xa, qa, abc, mn, xb, qb, abc, mn


def test_swap_symmetry_and_rigid_motion():
    """Swapping A and B gives the same overlap and the negated normal (definition: the same two deepest-point
    problems, roles exchanged; round-off). A common rigid motion of both particles rotates normal and points
    and leaves the overlap unchanged (frame invariance; the search sees a 1-ulp different transform, so
    results agree to the polish resolution: 1e-9 on points/normals, 1e-10 on overlaps)."""
    rng = np.random.default_rng(5)
    for A, B in SUBSET:
        xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b = _class_pairs(rng, 60, A, B)
        r = nr.contact_geometry(xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b)
        s = nr.contact_geometry(xb, qb, abc_b, mn_b, xa, qa, abc_a, mn_a)
        np.testing.assert_allclose(s["overlap"], r["overlap"], atol=1e-12)
        np.testing.assert_allclose(s["normal"], -r["normal"], atol=1e-12)
        np.testing.assert_allclose(s["p_a"], r["p_b"], atol=1e-12)
        q = nr.random_quaternions(rng, 1)
        R = nr.rotation_matrix(q)[0]
        shift = rng.uniform(-3, 3, 3)
        qq = np.broadcast_to(q, qa.shape)
        m = nr.contact_geometry(
            _rotate_all(R, xa) + shift,
            _quat_mul(qq, qa),
            abc_a,
            mn_a,
            _rotate_all(R, xb) + shift,
            _quat_mul(qq, qb),
            abc_b,
            mn_b,
        )
        np.testing.assert_allclose(m["overlap"], r["overlap"], atol=1e-10)
        np.testing.assert_allclose(m["normal"], _rotate_all(R, r["normal"]), atol=1e-9)
        np.testing.assert_allclose(m["p_a"], _rotate_all(R, r["p_a"]) + shift, atol=1e-9)


def test_grid_convergence_and_stationarity():
    """Doubling the global sampling grid (16 -> 32 per cube-face edge) changes points, normals and overlaps
    by < 1e-8 (the brief's convergence criterion; the polish budget is ~1e-10), on random overlapping pairs
    of every class plus mixed classes with m != n. Independently of the search, the Lagrange condition
    (n_A antiparallel to grad N_B at p_A, and vice versa) holds to 1e-8 rad (the point budget ~1e-11 of the
    size times curvature ratios <~ 100)."""
    rng = np.random.default_rng(6)
    cases = [_class_pairs(rng, 25, A, B) for A, B in CLASSES]
    abc_a, abc_b = np.array([0.3, 0.5, 0.4]), np.array([0.6, 0.2, 0.35])
    for mn_a, mn_b in [((4, 8), (8, 3)), ((2, 5), (2.5, 6.5))]:
        xa, qa, xb, qb = nr.random_overlapping_pairs(rng, 25, abc_a, mn_a, abc_b, mn_b)
        cases.append((xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b))
    for xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b in cases:
        r = nr.contact_geometry(xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b, grid=16)
        r2 = nr.contact_geometry(xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b, grid=32)
        for key in ("p_a", "p_b", "normal", "overlap"):
            np.testing.assert_allclose(r2[key], r[key], atol=1e-8, err_msg=key)
        assert r["in_contact"].all()
        assert _stationarity_residual(r["p_a"], r["n_a"], xb, qb, abc_b, mn_b).max() < 1e-8
        assert _stationarity_residual(r["p_b"], r["n_b"], xa, qa, abc_a, mn_a).max() < 1e-8


def test_brute_force_global_minimum():
    """No point of a dense random sample of A's surface (20000 points from the signed-power parametrisation,
    an independent float64 brute force) lies deeper in B than the oracle's p_A; tolerance 1e-13 is
    round-off of N near 1. Covers overlapping and separated pairs of blocky and elongated classes."""
    rng = np.random.default_rng(7)
    eta = np.arcsin(rng.uniform(-1, 1, 20000))
    omega = rng.uniform(-np.pi, np.pi, 20000)
    for (A, B), rng_ov in [
        ((1.0 / 3.0, 8), (0.005, 0.15)),
        ((3.0, 2), (0.005, 0.15)),
        ((1.0, 5), (-0.3, -0.01)),
    ]:
        xa, qa, abc, mn, xb, qb, _, _ = _class_pairs(rng, 10, A, B, overlap_range=rng_ov)
        d = nr.deepest_point(nr.Body.make(xa, qa, abc, mn), nr.Body.make(xb, qb, abc, mn))
        np.testing.assert_allclose(nr.gauge(d.p_body, abc, mn), 1.0, atol=1e-13)  # p_A on A's surface
        s = nr.surface_points(abc, mn, eta, omega)
        RA, RB = nr.rotation_matrix(qa), nr.rotation_matrix(qb)
        for k in range(len(xa)):
            world = s @ RA[k].T + xa[k]
            brute = nr.gauge((world - xb[k]) @ RB[k], abc, mn).min()
            assert d.value[k] <= brute + 1e-13


def test_random_overlapping_pairs_touch_and_overlap():
    """At the returned touching distance the oracle's overlap is zero and min N_B = 1 (root-finder tolerance
    1e-11 on N_B - 1, so |overlap| < 1e-9 m for unit particles); at the returned pose all pairs overlap, by at
    most ~ the approach s (first order: delta = s (u . n) <= s; 1.5 s allows the second-order term)."""
    rng = np.random.default_rng(8)
    for A, B in SUBSET:
        abc, mn = nr.from_aspect(A, B)
        xa, qa, xb, qb, info = nr.random_overlapping_pairs(rng, 40, abc, mn, abc, mn, return_info=True)
        touch = info["t_touch"][:, None] * info["u"]
        t = nr.contact_geometry(xa, qa, abc, mn, touch, qb, abc, mn)
        np.testing.assert_allclose(t["gauge_b_at_pa"], 1.0, atol=1e-10)
        np.testing.assert_allclose(t["overlap"], 0.0, atol=1e-9)
        r = nr.contact_geometry(xa, qa, abc, mn, xb, qb, abc, mn)
        assert r["in_contact"].all() and (r["overlap"] > 0).all()
        assert (r["overlap"] <= 1.5 * info["approach"]).all()
        s_rel = info["approach"] / abc.min()
        assert (s_rel >= 0.005).all() and (s_rel <= 0.15).all()
