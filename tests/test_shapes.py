# SPDX-License-Identifier: Apache-2.0
"""Tests of ``sqwarp.shapes.Superquadric``: closed-form volume, inertia, sizing and bounding radius against
independent formulas, printed reference values (``docs/references.md``, [D4]), float64 Monte Carlo and
dense surface searches; the (float32, device-code) support point against the surface equation, a dense
search and the dual-norm closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sqwarp.shapes import Superquadric

EPS32 = float(np.finfo(np.float32).eps)


# ------------------------------------------------------------------------------------------------------------
# Independent references (written here from the formulas, not imported from the package)


def beta_fn(x: float, y: float) -> float:
    return math.gamma(x) * math.gamma(y) / math.gamma(x + y)


def dirichlet_mass_props(a: float, b: float, c: float, B: float) -> tuple[float, np.ndarray]:
    """m = n = B (Dirichlet integral, [D4]): V = 8abc G(1+1/B)^3/G(1+3/B), I = abc M2 (..)."""
    g = math.gamma
    V = 8.0 * a * b * c * g(1.0 + 1.0 / B) ** 3 / g(1.0 + 3.0 / B)
    M2 = 8.0 * g(3.0 / B) * g(1.0 / B) ** 2 / (B**3 * g(1.0 + 5.0 / B))
    return V, a * b * c * M2 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])


def nested_mass_props(a: float, b: float, c: float, m: float, n: float) -> tuple[float, np.ndarray]:
    """General (m, n) by slicing: the cross-section at height Z is an m-disk of radius (1 - Z^n)^(1/n) with
    area A_m rho^2 (A_m = 4 G(1+1/m)^2/G(1+2/m)) and second moment J_m rho^4 (J_m = 4/m B(3/m, 1 + 1/m));
    the remaining 1-D integrals int_0^1 Z^k (1 - Z^n)^(j/n) dZ = B((k+1)/n, j/n + 1)/n. A derivation
    independent of the Jaklic form used by the package."""
    g = math.gamma
    Am = 4.0 * g(1.0 + 1.0 / m) ** 2 / g(1.0 + 2.0 / m)
    Jm = 4.0 / m * beta_fn(3.0 / m, 1.0 + 1.0 / m)
    V1 = 2.0 * Am / n * beta_fn(1.0 / n, 2.0 / n + 1.0)
    X2 = 2.0 * Jm / n * beta_fn(1.0 / n, 4.0 / n + 1.0)  # int X^2 over the unit body (= int Y^2)
    Z2 = 2.0 * Am / n * beta_fn(3.0 / n, 2.0 / n + 1.0)  # int Z^2 over the unit body
    s = a * b * c
    return s * V1, s * np.array([b * b * X2 + c * c * Z2, a * a * X2 + c * c * Z2, (a * a + b * b) * X2])


def shape_F(s: Superquadric, p: np.ndarray) -> np.ndarray:
    """Inside-outside function in float64, (K, 3) -> (K,)."""
    X = np.abs(p[..., 0]) / s.a
    Y = np.abs(p[..., 1]) / s.b
    Z = np.abs(p[..., 2]) / s.c
    return (X**s.m + Y**s.m) ** (s.n / s.m) + Z**s.n - 1.0


def surface_points(s: Superquadric, eta: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """First-octant surface points of the signed-power parametrisation, eta, omega in [0, pi/2]:
    x = a cos(eta)^(2/n) cos(omega)^(2/m), y = b cos(eta)^(2/n) sin(omega)^(2/m), z = c sin(eta)^(2/n)."""
    ce = np.abs(np.cos(eta)) ** (2.0 / s.n)
    return np.stack(
        [
            s.a * ce * np.abs(np.cos(omega)) ** (2.0 / s.m),
            s.b * ce * np.abs(np.sin(omega)) ** (2.0 / s.m),
            s.c * np.abs(np.sin(eta)) ** (2.0 / s.n) * np.ones_like(omega),
        ],
        axis=-1,
    )


def surface_max(s: Superquadric, objective, n_eta: int = 400, n_omega: int = 800, levels: int = 20) -> float:
    """Maximum of ``objective(points)`` over the first-octant surface: dense (n_eta x n_omega) parametric
    grid, then zooming refinement (each level a 21 x 21 grid over +-2 cells around the best point, cell / 5),
    so the final cell is (pi/2)/400/5^20 ~ 4e-17 rad. Every value is that of a true surface point, so the
    result is a lower bound on the exact maximum, converged to float64 round-off where the maximiser is
    isolated."""
    eta = np.linspace(0.0, 0.5 * math.pi, n_eta)
    om = np.linspace(0.0, 0.5 * math.pi, n_omega)
    vals = objective(surface_points(s, eta[:, None], om[None, :]))
    i, j = np.unravel_index(np.argmax(vals), vals.shape)
    best = float(vals[i, j])
    e0, w0 = eta[i], om[j]
    he, hw = eta[1] - eta[0], om[1] - om[0]
    for _ in range(levels):
        E = np.clip(e0 + np.linspace(-2.0 * he, 2.0 * he, 21), 0.0, 0.5 * math.pi)
        W = np.clip(w0 + np.linspace(-2.0 * hw, 2.0 * hw, 21), 0.0, 0.5 * math.pi)
        v = objective(surface_points(s, E[:, None], W[None, :]))
        k, l = np.unravel_index(np.argmax(v), v.shape)
        if v[k, l] >= best:
            best, e0, w0 = float(v[k, l]), E[k], W[l]
        he, hw = he / 5.0, hw / 5.0
    return best


def radius2(p: np.ndarray) -> np.ndarray:
    return np.sum(p * p, axis=-1)


# ------------------------------------------------------------------------------------------------------------
# Volume and inertia


@pytest.mark.parametrize("B", [2.0, 2.5, 3.0, 4.0, 5.0, 8.0, 20.0])
@pytest.mark.parametrize("abc", [(1.0, 1.0, 1.0), (1.0, 1.0, 1.0 / 3.0), (1.0, 1.0, 3.0), (0.3, 0.7, 1.9)])
def test_volume_inertia_vs_dirichlet(B: float, abc: tuple[float, float, float]) -> None:
    """Reference: the m = n = B Dirichlet-integral closed forms (docs/references.md, [D4]), a
    different formula from the package's Jaklic Beta-function form. Tolerance 1e-10 relative (far above the
    round-off of either form); both are a handful of float64 Gamma evaluations, round-off ~1e-14."""
    a, b, c = abc
    s = Superquadric(a, b, c, B, B)
    V, I = dirichlet_mass_props(a, b, c, B)
    rho = 2650.0
    assert s.volume == pytest.approx(V, rel=1e-10)
    np.testing.assert_allclose(s.inertia(rho), rho * I, rtol=1e-10)
    assert s.mass(rho) == pytest.approx(rho * V, rel=1e-12)


@pytest.mark.parametrize(
    "shape",
    [
        (1.0, 1.5, 2.0, 6.0, 3.0),
        (1.0, 0.7, 0.4, 3.0, 8.0),
        (0.5, 0.5, 2.0, 2.0, 5.0),
        (2.0, 1.0, 1.0, 10.0, 2.0),
    ],
)
def test_volume_inertia_vs_nested_slicing(shape: tuple[float, ...]) -> None:
    """Reference: the general-(m, n) mass properties derived by slicing into m-disks (``nested_mass_props``),
    independent of the Jaklic form the package uses. Tolerance 1e-10 relative: float64 Gamma round-off
    ~1e-14."""
    s = Superquadric(*shape)
    V, I = nested_mass_props(*shape)
    assert s.volume == pytest.approx(V, rel=1e-10)
    np.testing.assert_allclose(s.inertia(1.0), I, rtol=1e-10)


def test_mixed_case_printed_values() -> None:
    """Reference: the mixed case of [D4] (docs/references.md), a, b, c = 1, 1.5, 2, n1 = n = 3, n2 = m = 6:
    V = 18.64703, I = (30.08964, 23.65382, 16.73314) at unit density. Tolerance: half a unit of the last
    printed digit (5e-6)."""
    s = Superquadric(1.0, 1.5, 2.0, m=6.0, n=3.0)
    assert abs(s.volume - 18.64703) <= 5e-6
    np.testing.assert_allclose(s.inertia(1.0), [30.08964, 23.65382, 16.73314], rtol=0, atol=5e-6)


# unit-superball table of docs/references.md [D4]: B, V/8, I/(m a^2), bounding radius / a; B = inf as B = 1e9 (the
# limit is approached as O(1/B), ~1e-9 there, far below the printed 5e-6).
UNIT_TABLE = [
    (2.0, 0.52360, 0.40000, 1.00000),
    (3.0, 0.71207, 0.49620, 1.20094),
    (4.0, 0.81025, 0.54834, 1.31607),
    (6.0, 0.90096, 0.60000, 1.44225),
    (8.0, 0.93959, 0.62389, 1.50980),
    (10.0, 0.95940, 0.63689, 1.55185),
    (20.0, 0.98881, 0.65774, 1.63947),
    (1e9, 1.0, 2.0 / 3.0, math.sqrt(3.0)),
]


@pytest.mark.parametrize("B,v8,inorm,rb", UNIT_TABLE)
def test_unit_superball_table(B: float, v8: float, inorm: float, rb: float) -> None:
    """Reference: the unit-superball table of [D4] (V/8, I/(m a^2) on every principal axis, bounding
    radius 3^(1/2 - 1/B)). Tolerance: half a unit of the fifth printed decimal (5e-6)."""
    s = Superquadric(1.0, 1.0, 1.0, B, B)
    assert abs(s.volume / 8.0 - v8) <= 5e-6
    rho = 1000.0
    np.testing.assert_allclose(s.inertia(rho) / s.mass(rho), inorm, rtol=0, atol=5e-6)
    assert abs(s.bounding_radius - rb) <= 5e-6


MC_SHAPES = [(A, B) for A in (1.0 / 3.0, 1.0, 3.0) for B in (2.0, 3.0, 5.0, 8.0)]


@pytest.mark.parametrize(
    "shape",
    [Superquadric.from_aspect(A, B, 1.0) for A, B in MC_SHAPES] + [Superquadric(1.0, 1.5, 2.0, 6.0, 3.0)],
    ids=[f"A{A:.3g}-B{B:g}" for A, B in MC_SHAPES] + ["mixed-m6-n3"],
)
def test_volume_inertia_monte_carlo(shape: Superquadric) -> None:
    """Reference: float64 Monte Carlo integration (2e6 uniform samples in the bounding box, fixed seed) of the
    indicator F <= 0 written in the test. Tolerance: 5 standard errors of each estimate, computed from the
    samples (sample std / sqrt(N)), so a correct closed form fails with probability < 1e-6 per quantity."""
    s = shape
    rng = np.random.default_rng(20240875)
    N = 2_000_000
    half = np.array([s.a, s.b, s.c])
    p = (rng.random((N, 3)) * 2.0 - 1.0) * half
    inside = (shape_F(s, p) <= 0.0).astype(np.float64)
    vbox = 8.0 * s.a * s.b * s.c
    x2, y2, z2 = p[:, 0] ** 2, p[:, 1] ** 2, p[:, 2] ** 2
    integrands = [inside, inside * (y2 + z2), inside * (x2 + z2), inside * (x2 + y2)]
    exact = [s.volume, *s.inertia(1.0)]
    for g, ref in zip(integrands, exact, strict=True):
        est = vbox * g.mean()
        se = vbox * g.std(ddof=1) / math.sqrt(N)
        assert abs(est - ref) <= 5.0 * se, (est, ref, se)


# ------------------------------------------------------------------------------------------------------------
# Equivalent-volume sizing


@pytest.mark.parametrize("A", [1.0 / 3.0, 0.5, 1.0, 2.0, 3.0])
@pytest.mark.parametrize("B", [2.0, 3.0, 4.0, 6.0, 8.0])
def test_from_aspect_sizing(A: float, B: float) -> None:
    """Reference: volume-equivalent sizing ([D4]), a = (pi d^3 / (48 A k(B)))^(1/3) with k(B) = G(1+1/B)^3/G(1+3/B),
    V = pi d^3/6, m = rho pi d^3/6, I/(m a^2) = r(B)(1 + A^2), r(B)(1 + A^2), 2 r(B), r = M2/(8k).
    Tolerance 1e-12 relative: all float64 closed forms, round-off ~1e-15 (1e-10 for the inertia ratios, the
    Dirichlet form's M2 being a different Gamma product)."""
    d = 1.7e-3
    rho = 2500.0
    s = Superquadric.from_aspect(A, B, d)
    k = math.gamma(1.0 + 1.0 / B) ** 3 / math.gamma(1.0 + 3.0 / B)
    a = (math.pi * d**3 / (48.0 * A * k)) ** (1.0 / 3.0)
    assert s.a == pytest.approx(a, rel=1e-12)
    assert s.b == s.a
    assert s.c == pytest.approx(A * a, rel=1e-12)
    assert (s.m, s.n) == (B, B)
    assert s.aspect_ratio == pytest.approx(A, rel=1e-12)
    assert s.blockiness == B
    assert s.volume == pytest.approx(math.pi * d**3 / 6.0, rel=1e-12)
    assert s.mass(rho) == pytest.approx(rho * math.pi * d**3 / 6.0, rel=1e-12)
    assert s.equivalent_radius == pytest.approx(0.5 * d, rel=1e-12)
    g = math.gamma
    r = 8.0 * g(3.0 / B) * g(1.0 / B) ** 2 / (B**3 * g(1.0 + 5.0 / B)) / (8.0 * k)
    np.testing.assert_allclose(
        s.inertia(rho) / (s.mass(rho) * s.a**2), [r * (1 + A * A), r * (1 + A * A), 2 * r], rtol=1e-10
    )


def test_blockiness_none_for_mixed_exponents() -> None:
    """Reference: definition (B is only defined for m = n). Exact comparison."""
    assert Superquadric(1.0, 1.0, 1.0, 3.0, 4.0).blockiness is None


# ------------------------------------------------------------------------------------------------------------
# Bounding radius

RB_SHAPES = [Superquadric.from_aspect(A, B, 1.0) for A in (1 / 3, 0.5, 1.0, 2.0, 3.0) for B in (2, 3, 4, 6, 8)] + [
    Superquadric(1.0, 1.5, 2.0, 6.0, 3.0),
    Superquadric(1.0, 0.7, 0.4, 3.0, 8.0),
    Superquadric(0.4, 1.0, 0.9, 2.0, 5.0),
    Superquadric(1.0, 0.8, 1.3, 7.0, 2.0),
]


@pytest.mark.parametrize("s", RB_SHAPES, ids=[f"{s.a:.3g}-{s.b:.3g}-{s.c:.3g}-m{s.m:g}-n{s.n:g}" for s in RB_SHAPES])
def test_bounding_radius_vs_dense_search(s: Superquadric) -> None:
    """Reference: float64 dense search of |x| over the surface (400 x 800 parametric grid per octant plus
    zooming refinement to a ~4e-17 rad cell; see ``surface_max``). The search returns true surface points,
    so it may not exceed the exact radius by more than round-off (1e-14 relative); converged, it may fall
    short only by the O(h^2) grid term at the final cell plus round-off, below 1e-12 relative."""
    R = s.bounding_radius
    Rs = math.sqrt(surface_max(s, radius2))
    assert Rs <= R * (1.0 + 1e-14)
    assert R - Rs <= 1e-12 * R


@pytest.mark.parametrize("A", [1 / 3, 0.5, 1.0, 2.0, 3.0])
@pytest.mark.parametrize("B", [2.0, 3.0, 4.0, 6.0, 8.0])
def test_bounding_radius_closed_form_32(A: float, B: float) -> None:
    """Reference: the bounding radius of [D4]: R = max(a, c) for B = 2, else max(c, (2 a^p + c^p)^((B-2)/(2B))) with
    p = 2B/(B-2); for A = 1, 3^(1/2 - 1/B) a. Tolerance 1e-13 relative: the package evaluates the general
    (m, n) dual-norm form with different float64 arithmetic; powers up to p = 6 amplify round-off to
    ~1e-15."""
    s = Superquadric.from_aspect(A, B, 1.0)
    a, c = s.a, s.c
    if B == 2.0:
        ref = max(a, c)
    else:
        p = 2.0 * B / (B - 2.0)
        ref = max(c, (2.0 * a**p + c**p) ** ((B - 2.0) / (2.0 * B)))
    assert s.bounding_radius == pytest.approx(ref, rel=1e-13)
    if A == 1.0:
        assert s.bounding_radius == pytest.approx(3.0 ** (0.5 - 1.0 / B) * a, rel=1e-13)


def test_bounding_radius_ellipsoid_general_axes() -> None:
    """Reference: an ellipsoid (m = n = 2) reaches max(a, b, c) at an axis tip; and for m = n = 2 with
    exponents just above 2 (2 + 1e-9) the radius is continuous (the dual-norm exponent r -> inf must not
    overflow). Tolerance: exact for the ellipsoid; 1e-6 relative for the near-2 case (the change of R with the
    exponent is O(1e-9 * log) there)."""
    assert Superquadric(0.3, 0.9, 0.5, 2.0, 2.0).bounding_radius == 0.9
    assert Superquadric(0.3, 0.9, 0.5, 2.0 + 1e-9, 2.0 + 1e-9).bounding_radius == pytest.approx(0.9, rel=1e-6)


# ------------------------------------------------------------------------------------------------------------
# Support point (float32 device code)

SUPPORT_SHAPES = [
    Superquadric(1.0, 1.0, 1.0, 2.0, 2.0),
    Superquadric(0.5, 1.0, 2.0, 2.0, 2.0),
    Superquadric.from_aspect(3.0, 8.0, 1.0),
    Superquadric.from_aspect(1.0 / 3.0, 5.0, 1.0),
    Superquadric.from_aspect(1.0, 3.0, 1.0),
    Superquadric(1.0, 1.5, 2.0, 6.0, 3.0),
    Superquadric(1.0, 0.7, 0.4, 3.0, 8.0),
    Superquadric(1.0, 1.0, 1.0, 20.0, 20.0),
]
SUPPORT_IDS = [f"{s.a:.3g}-{s.b:.3g}-{s.c:.3g}-m{s.m:g}-n{s.n:g}" for s in SUPPORT_SHAPES]


def directions(k: int, seed: int = 7) -> np.ndarray:
    """k random unit directions (mixed signs) plus the axes, the diagonal and near-axis directions."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(k, 3))
    extra = np.vstack([np.eye(3), -np.eye(3), [[1, 1, 1], [-1, 1, -1], [1e-4, 1, 0], [1e-7, 1e-7, -1]]])
    u = np.vstack([u, extra])
    return u / np.linalg.norm(u, axis=1)[:, None]


# Float32 error budget of the device support function: input rounding plus ~8 rounded float32 operations
# (products and pow) on each coordinate, i.e. a relative point error <= 10 eps32. F is homogeneous of degree n
# in the point, so |F| <= 10 n eps32; the support value u.x is stationary along the surface, so its relative
# error is the radial one, <= 10 eps32.
SUPPORT_REL = 10.0 * EPS32


@pytest.mark.parametrize("s", SUPPORT_SHAPES, ids=SUPPORT_IDS)
def test_support_on_surface(s: Superquadric) -> None:
    """Reference: the surface equation F = 0 evaluated in float64 at the returned points. Tolerance
    10 n eps32 (~1.2e-6 n): the float32 error budget above, amplified by the degree-n homogeneity of F."""
    u = directions(300)
    p = s.support(u)
    assert p.shape == u.shape and p.dtype == np.float64
    assert np.max(np.abs(shape_F(s, p))) <= 10.0 * s.n * EPS32
    # the support point lies in the octant of u (sign symmetry of the body)
    assert np.all(p * u >= -1e-30)
    one = s.support(u[0] * 3.0)  # single direction, not normalised
    assert one.shape == (3,)
    np.testing.assert_allclose(one, p[0], rtol=0, atol=SUPPORT_REL * s.bounding_radius)


@pytest.mark.parametrize("s", SUPPORT_SHAPES, ids=SUPPORT_IDS)
def test_support_maximises_vs_dense_search(s: Superquadric) -> None:
    """Reference: float64 dense surface search of max u.x (400 x 800 parametric grid of the octant of u plus
    zooming refinement, ``surface_max``), which is a lower bound converged to ~1e-12 relative. Tolerance: the
    float32 budget of the support value, 10 eps32 h (plus 1e-12 h for the search)."""
    u = directions(12, seed=11)
    h_dev = s.support_height(u)
    for k in range(len(u)):
        ua = np.abs(u[k])  # the maximiser lies in the octant of u, so search the first octant with |u|
        h_ref = surface_max(s, lambda p, ua=ua: p @ ua)
        assert abs(h_dev[k] - h_ref) <= (SUPPORT_REL + 1e-12) * h_ref, (u[k], h_dev[k], h_ref)


@pytest.mark.parametrize(
    "s",
    [x for x in SUPPORT_SHAPES if x.m == x.n],
    ids=[i for i, x in zip(SUPPORT_IDS, SUPPORT_SHAPES, strict=True) if x.m == x.n],
)
def test_support_height_dual_norm(s: Superquadric) -> None:
    """Reference: the support function of [D4], h(u) = (|a u_x|^q + |b u_y|^q + |c u_z|^q)^(1/q), q = B/(B - 1), for
    m = n = B, in float64; also h(-n) is the centre height above a plane with upward normal n. Tolerance: the
    float32 budget of the support value, 10 eps32 h."""
    u = directions(500, seed=3)
    q = s.m / (s.m - 1.0)
    h = (np.abs(s.a * u[:, 0]) ** q + np.abs(s.b * u[:, 1]) ** q + np.abs(s.c * u[:, 2]) ** q) ** (1.0 / q)
    np.testing.assert_allclose(s.support_height(u), h, rtol=SUPPORT_REL, atol=0)
    # resting on the plane z = 0 with upward normal +z: centre height is h(-e_z) = c
    assert s.support_height(np.array([0.0, 0.0, -1.0])) == pytest.approx(s.c, rel=SUPPORT_REL)


@pytest.mark.parametrize("abc", [(1.0, 1.0, 1.0), (0.5, 1.0, 2.0), (3.0, 0.2, 0.7)])
def test_support_ellipsoid_closed_form(abc: tuple[float, float, float]) -> None:
    """Reference: for m = n = 2 the support point is (a^2 u_x, b^2 u_y, c^2 u_z) / h with
    h = sqrt((a u_x)^2 + (b u_y)^2 + (c u_z)^2). Tolerance: 10 eps32 max(a, b, c) absolute (float32
    budget)."""
    s = Superquadric(*abc, 2.0, 2.0)
    u = directions(300, seed=5)
    A = np.array(abc)
    h = np.sqrt(np.sum((A * u) ** 2, axis=1))
    ref = A**2 * u / h[:, None]
    np.testing.assert_allclose(s.support(u), ref, rtol=0, atol=SUPPORT_REL * max(abc))


# ------------------------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    "kwargs,name",
    [
        (dict(a=0.0, b=1.0, c=1.0, m=2.0, n=2.0), "a"),
        (dict(a=1.0, b=-1.0, c=1.0, m=2.0, n=2.0), "b"),
        (dict(a=1.0, b=1.0, c=float("nan"), m=2.0, n=2.0), "c"),
        (dict(a=1.0, b=1.0, c=float("inf"), m=2.0, n=2.0), "c"),
        (dict(a=1.0, b=1.0, c=1.0, m=1.9, n=2.0), "m"),
        (dict(a=1.0, b=1.0, c=1.0, m=2.0, n=1.0), "n"),
        (dict(a=1.0, b=1.0, c=1.0, m=float("nan"), n=2.0), "m"),
        (dict(a=1.0, b=1.0, c=1.0, m=2.0, n=float("inf")), "n"),
        (dict(a="x", b=1.0, c=1.0, m=2.0, n=2.0), "a"),
    ],
)
def test_invalid_superquadric(kwargs: dict, name: str) -> None:
    """Reference: the interface contract (README, "Bad input and failures"): out-of-range values raise ValueError
    naming the parameter and the allowed range. Exact message check."""
    with pytest.raises(ValueError, match=rf"^{name} must be a finite number (> 0|>= 2)"):
        Superquadric(**kwargs)


@pytest.mark.parametrize(
    "args,name",
    [
        ((0.0, 2.0, 1.0), "A"),
        ((-1.0, 2.0, 1.0), "A"),
        ((float("nan"), 2.0, 1.0), "A"),
        ((1.0, 1.5, 1.0), "B"),
        ((1.0, float("nan"), 1.0), "B"),
        ((1.0, 2.0, 0.0), "d_eq"),
        ((1.0, 2.0, -1e-3), "d_eq"),
    ],
)
def test_invalid_from_aspect(args: tuple, name: str) -> None:
    """Reference: the interface contract (B < 2, A <= 0, non-positive sizes are rejected with the parameter
    named). Exact message check."""
    with pytest.raises(ValueError, match=rf"^{name} must be a finite number (> 0|>= 2)"):
        Superquadric.from_aspect(*args)


def test_invalid_density_and_direction() -> None:
    """Reference: the interface contract (bad values raise ValueError naming the parameter). Exact check."""
    s = Superquadric(1.0, 1.0, 1.0, 2.0, 2.0)
    with pytest.raises(ValueError, match="density"):
        s.inertia(0.0)
    with pytest.raises(ValueError, match="density"):
        s.mass(float("nan"))
    with pytest.raises(ValueError, match="u must"):
        s.support([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="u must"):
        s.support([1.0, 0.0])


def test_hashable_and_float_fields() -> None:
    """Reference: dataclass(frozen=True) semantics: equal shapes hash equal (model.py caches per shape),
    fields are floats and immutable. Exact checks."""
    s1 = Superquadric(1, 1, 2, 3, 3)
    s2 = Superquadric(1.0, 1.0, 2.0, np.float32(3.0), 3.0)
    assert s1 == s2 and hash(s1) == hash(s2) and len({s1, s2}) == 1
    assert all(type(v) is float for v in (s2.a, s2.b, s2.c, s2.m, s2.n))
    with pytest.raises(AttributeError):
        s1.a = 2.0  # type: ignore[misc]


def test_host_query_device_without_cpu_compiler(monkeypatch):
    """Host-side geometry queries (support points, the overlap check of explicit particles) run Warp kernels. A
    GPU-only Warp (no CPU compiler, as staged on the GPU machines) must send them to the CUDA device instead of
    failing: on such a build `sqwarp run` of an explicit-particle config stopped in config validation. Exact:
    the choice is a rule, checked for every combination of the two backends."""
    import warp as wp

    from sqwarp.geometry import host_query_device

    for cpu, cuda, want in ((True, True, "cpu"), (True, False, "cpu"), (False, True, "cuda:0"), (False, False, "cpu")):
        monkeypatch.setattr(wp, "is_cpu_available", lambda c=cpu: c)
        monkeypatch.setattr(wp, "is_cuda_available", lambda c=cuda: c)
        assert host_query_device() == want, (cpu, cuda)
