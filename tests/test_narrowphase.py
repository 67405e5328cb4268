# SPDX-License-Identifier: Apache-2.0
"""Narrow phase (deepest-point Newton with warm start and homotopy fallback) against an independent float64
oracle (``narrowphase_reference.py``: dense surface sampling, a pattern search and a polish by quadratic fits
to objective values; no analytic derivatives and no Lagrange system) on random overlapping pose pairs of every
shape class of the study, with the solve in float32 (default) and, on a subset, in float64.

The oracle is evaluated on the inputs as the kernel sees them (positions, unit quaternions and semi-axes rounded
to float32, as ``State`` and ``Model`` store them), so the errors measured are the narrow phase's own."""

from __future__ import annotations

import functools
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp
from narrowphase_reference import (
    Body,
    contact_geometry,
    gauge,
    gauge_grad,
    random_overlapping_pairs,
    rotation_matrix,
    separation,
    support_value,
    surface_points,
)
from sqwarp.kernels.narrowphase import (
    FLAG_CN_UNCONVERGED,
    FLAG_CULLED,
    FLAG_FALLBACK,
    STAT_CN_UNCONVERGED,
    NarrowphaseSettings,
    launch_narrowphase,
    make_narrowphase_kernel,
    oct_decode,
    oct_encode,
)
from sqwarp.kernels.superquadric import PRECISIONS

from sqwarp.contact_data import ContactData
from sqwarp.model import Model
from sqwarp.shapes import Superquadric
from sqwarp.state import State

CLASSES = [(A, B) for A in (1.0 / 3.0, 1.0, 3.0) for B in (2.0, 3.0, 5.0, 8.0)]
# the float64 solve on the ellipsoid, a superball and the prolate ellipsoid (each class compiles its own kernel)
CLASSES_F64 = [(1.0, 2.0), (1.0, 5.0), (3.0, 2.0)]
PAIRS_PER_CLASS = 1000


def _class_id(A: float, B: float) -> str:
    return f"A{A:.3g}-B{B:g}"


CASES = [pytest.param(A, B, "float32", id=f"{_class_id(A, B)}-float32") for A, B in CLASSES] + [
    pytest.param(A, B, "float64", id=f"{_class_id(A, B)}-float64") for A, B in CLASSES_F64
]


def r32(v) -> np.ndarray:
    """``v`` rounded to float32, as float64."""
    return np.asarray(v, np.float64).astype(np.float32).astype(np.float64)


def as_stored(xa, qa, xb, qb, *abc):
    """The inputs rounded as the kernel sees them (float32 positions, normalised float32 quaternions, float32
    semi-axes ``abc``), in float64: what the oracle must be evaluated on to measure the narrow phase's own
    error."""

    def q32(q):
        q = np.asarray(q, np.float64)
        return r32(q / np.linalg.norm(q, axis=-1, keepdims=True))

    return (r32(xa), q32(qa), r32(xb), q32(qb), *(r32(v) for v in abc))


def setup_pairs(shape_a: Superquadric, shape_b: Superquadric, xa, qa, xb, qb, device):
    """Model, state and pair list of K pairs (A_k, B_k) = (particle k, particle K + k)."""
    K = len(xa)
    model = Model.from_shapes([shape_a] * K + [shape_b] * K, device=device)
    st = State(2 * K, device)
    st.set_from_numpy(np.concatenate([xa, xb]), np.concatenate([qa, qb]))
    pairs = SimpleNamespace(
        pair_i=wp.array(np.arange(K, dtype=np.int32), device=device),
        pair_j=wp.array(np.arange(K, 2 * K, dtype=np.int32), device=device),
        pair_count=wp.array([K], dtype=wp.int32, device=device),
        capacity=K,
    )
    return model, st, pairs


def _run(
    shape_a: Superquadric,
    shape_b: Superquadric,
    xa,
    qa,
    xb,
    qb,
    device,
    contacts=None,
    exps=None,
    precision="float32",
    settings=None,
    spheres=False,
):
    model, st, pairs = setup_pairs(shape_a, shape_b, xa, qa, xb, qb, device)
    c = contacts or ContactData(len(xa), device)
    kernel = make_narrowphase_kernel(model.exponent_class if exps is None else exps, settings, precision, spheres)
    launch_narrowphase(kernel, model, st, pairs, c)
    return c


@functools.cache
def oracle_case(A: float, B: float, K: int = PAIRS_PER_CLASS):
    """The random pairs of one class (seeded by the class) and the oracle's geometry on them, cold and after a
    small rigid motion of B (shared by the float32 and float64 tests): ``(shape, (xa, qa, xb, qb), ref, xb2,
    ref2)`` with the poses as stored in float32."""
    rng = np.random.default_rng(int(100 * A + B))
    s = Superquadric.from_aspect(A, B, 1.0)
    abc, mn = np.array([s.a, s.b, s.c]), np.array([s.m, s.n])
    xa, qa, xb, qb = random_overlapping_pairs(rng, K, abc, mn, abc, mn)
    amin = min(s.a, s.b, s.c)
    xb2 = xb + rng.normal(scale=2e-3 * amin, size=xb.shape)
    xa, qa, xb, qb, abc = as_stored(xa, qa, xb, qb, abc)
    xb2 = r32(xb2)
    ref = contact_geometry(xa, qa, abc, mn, xb, qb, abc, mn)
    ref2 = contact_geometry(xa, qa, abc, mn, xb2, qb, abc, mn)
    return s, (xa, qa, xb, qb), ref, xb2, ref2


def normal_angle_deg(n: np.ndarray, n_ref: np.ndarray) -> np.ndarray:
    """Angle [deg] between the rows of ``n`` and ``n_ref`` (atan2 of |cross| and dot: accurate for small angles,
    where arccos of the dot loses half the digits)."""
    n = np.asarray(n, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(n, n_ref), axis=1), np.sum(n * n_ref, axis=1)))


# Tolerances per precision: overlap within rel of the oracle's overlap or abs of the smallest semi-axis, normal
# within deg degrees. float32: the bounds (1 %, 1e-3 a, 1 degree), far outside float32 round-off (~1e-6 a
# on the overlap). float64: 100x tighter; at the default stopping tolerance (tol = 2e-5 on the sine of the
# gradients' angle), which bounds its worst case rather than round-off, the float64 solve's worst on the three
# classes is 6e-7 a, 8e-6 relative and 6e-4 degrees, cold and warm (bench/precision.py): 12-16x inside.
TOLERANCES = {"float32": (1e-2, 1e-3, 1.0), "float64": (1e-4, 1e-5, 1e-2)}


def _errors(c: ContactData, ref: dict, amin: float, precision: str = "float32"):
    rel, ab, _deg = TOLERANCES[precision]
    ov = c.overlap.numpy().astype(np.float64)
    d_ov = np.abs(ov - ref["overlap"])
    ok_ov = (d_ov < rel * np.abs(ref["overlap"])) | (d_ov < ab * amin)
    ang = normal_angle_deg(c.normal.numpy(), ref["normal"])
    return ok_ov, ang, d_ov


@pytest.mark.parametrize("A,B,precision", CASES)
def test_narrowphase_against_oracle(device, A, B, precision):
    """1,000 random overlapping pose pairs (overlap 0.5-15 % of the smallest semi-axis, random orientations) per
    class A in {1/3, 1, 3} x B in {2, 3, 5, 8} (float64: A1-B2, A1-B5, A3-B2), against the float64 oracle
    (converged to ~1e-9, evaluated on the float32-rounded inputs). float32: overlap within 1 % of the oracle's
    or 1e-3 of the smallest semi-axis, normal within 1 degree; float64: 1e-4, 1e-5 a and 0.01 degree
    (``TOLERANCES``: the stopping tolerance, not the round-off, bounds the float64 error). No failure after the
    fallback (the issue's < 1e-4 of pairs is < 0.1 pair per class). Run twice: cold (centre-line start and
    homotopy) and warm (the stored solution of a slightly moved pose: the same check after a small rigid
    motion)."""
    s, (xa, qa, xb, qb), ref, xb2, ref2 = oracle_case(A, B)
    amin = min(s.a, s.b, s.c)
    max_deg = TOLERANCES[precision][2]
    assert np.all(ref["in_contact"])
    c = _run(s, s, xa, qa, xb, qb, device, precision=precision)
    ok_ov, ang, d_ov = _errors(c, ref, amin, precision)
    stats = c.stats.numpy()
    assert stats[0] == 0, f"{stats[0]} failures after fallback"
    assert ok_ov.all(), f"overlap errors: worst {d_ov.max():.3e} (n bad {np.sum(~ok_ov)})"
    assert ang.max() < max_deg, f"normal error {ang.max():.3g} deg"
    assert np.all(c.status.numpy() == 1)

    # warm start: move B by a small rigid motion (as between two steps), reuse the stored points
    keep = ref2["in_contact"]
    c2 = _run(s, s, xa, qa, xb2, qb, device, contacts=c, precision=precision)
    ok2, ang2, _ = _errors(c2, ref2, amin, precision)
    assert c2.stats.numpy()[0] == 0
    assert ok2[keep].all() and ang2[keep].max() < max_deg
    # a warm start needs few iterations (quadratic convergence from a nearby point)
    it = c2.iterations_numpy()[keep]
    assert np.mean(it) < 6.0


def test_float64_tight_tolerance(device):
    """The float64 solve is float64 throughout: with a tight stopping tolerance (tol = 1e-10) it approaches the
    oracle (A1-B5, the pairs above) to the rounding of its float32 outputs. Measured (bench/precision.py, CPU):
    overlap error 1.2e-9 a_min median, 3.1e-8 worst, normal 2.7e-6 degrees worst; the float32 solve with the same
    settings stalls at 7.8e-8 a_min median, 4.4e-7 worst and 1.8e-5 degrees, as would a float64 solve with a
    float32 intermediate. Bounds: 1e-8 a_min median, 1.5e-7 worst, 1e-5 degrees, between the two."""
    s, (xa, qa, xb, qb), ref, _, _ = oracle_case(1.0, 5.0)
    amin = min(s.a, s.b, s.c)
    settings = NarrowphaseSettings(tol=1.0e-10, tol_stall=1.0e-7)
    c = _run(s, s, xa, qa, xb, qb, device, precision="float64", settings=settings)
    d_ov = np.abs(c.overlap.numpy() - ref["overlap"]) / amin
    ang = normal_angle_deg(c.normal.numpy(), ref["normal"])
    assert c.stats.numpy()[0] == 0
    assert np.median(d_ov) < 1e-8 and d_ov.max() < 1.5e-7, f"overlap error {np.median(d_ov):.3g}, {d_ov.max():.3g}"
    assert ang.max() < 1e-5, f"normal error {ang.max():.3g} deg"


def test_support_value_matches_sampling():
    """The reference's closed-form support function (dual norm) is the maximum of d . p over the surface: it
    bounds dense surface samples from above and exceeds their maximum only by the sampling gap, for each shape
    class (4e5 samples of the signed-power parametrisation, whose spacing on a face of a B = 8 body is a few
    percent of its size: the gap is second order in it, < 1e-3 of the size)."""
    rng = np.random.default_rng(5)
    eta, om = np.meshgrid(np.linspace(-np.pi / 2, np.pi / 2, 401), np.linspace(-np.pi, np.pi, 1000))
    for A, B in CLASSES:
        sq = Superquadric.from_aspect(A, B, 1.0)
        abc, mn = np.array([sq.a, sq.b, sq.c]), np.array([sq.m, sq.n])
        pts = surface_points(abc, mn, eta.ravel(), om.ravel())
        d = rng.normal(size=(20, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        h = support_value(d, abc, mn)
        h_s = (pts @ d.T).max(axis=0)
        assert np.all(h >= h_s - 1e-12) and np.all(h - h_s < 1e-3 * abc.max()), (A, B, (h - h_s).max())


COMMON_NORMAL = NarrowphaseSettings(common_normal=True)


def _ring(n: np.ndarray, rho: float, k: int = 16) -> np.ndarray:
    """``k`` unit directions at angle ``rho`` [rad] around each row of ``n`` ``(K, 3)`` -> ``(K, k, 3)``."""
    e = np.where(np.abs(n[:, 2:3]) > 0.8, [[1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    t1 = np.cross(n, e)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    a = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False)
    d = np.cos(rho) * n[:, None, :] + np.sin(rho) * (
        np.cos(a)[None, :, None] * t1[:, None, :] + np.sin(a)[None, :, None] * t2[:, None, :]
    )
    return d / np.linalg.norm(d, axis=2, keepdims=True)


def _common_normal_case(device, A, B):
    """The refinement's output on the oracle's pairs of one class, and float64 quantities to check it by."""
    s, (xa, qa, xb, qb), ref_dp, _, _ = oracle_case(A, B)
    abc, mn = r32([s.a, s.b, s.c]), np.array([s.m, s.n])
    pA, pB = Body.make(xa, qa, abc, mn), Body.make(xb, qb, abc, mn)
    c = _run(s, s, xa, qa, xb, qb, device, settings=COMMON_NORMAL)
    n = c.normal.numpy().astype(np.float64)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return SimpleNamespace(
        abc=abc,
        mn=mn,
        A=pA,
        B=pB,
        c=c,
        n=n,
        ov=c.overlap.numpy().astype(np.float64),
        o_n=separation(pA, pB, n[:, None, :])[:, 0],
        o_dp=separation(pA, pB, ref_dp["normal"][:, None, :])[:, 0],
        amin=float(abc.min()),
        size=2.0 * s.equivalent_radius,
    )


@pytest.mark.parametrize("A,B", CLASSES, ids=[_class_id(A, B) for A, B in CLASSES])
def test_common_normal_against_reference(device, A, B):
    """The common-normal refinement (``NarrowphaseSettings.common_normal``) on the oracle's 1,000 pairs per class,
    checked in float64 numpy, independently of the Newton code, against what it guarantees for every shape:

    * its overlap is the separation ``o(n) = h_A(n) + h_B(-n) - n . d`` at its normal
      (``narrowphase_reference.separation``, closed-form support functions), within the issue's overlap bounds
      (1 % or 1e-3 a_min);
    * its points are the support points in +-n: on the surfaces (gauge 1 to 1e-4) with outward normals within
      0.5 degree of +-n (float32 normals are good to ~1e-5 rad);
    * it only goes downhill from the deepest points: o(n) does not exceed o at the float64 oracle's deepest-point
      normal by more than the float32 resolution of o (1e-5 of the size: o is a difference of terms of the
      size, rounded to ~1e-7 each, plus the normal's rounding);
    * no failure (it never makes the deepest-point solve fail)."""
    k = _common_normal_case(device, A, B)
    assert k.c.stats.numpy()[0] == 0
    assert np.all(k.c.status.numpy() == 1)
    d_ov = np.abs(k.ov - k.o_n)
    ok = (d_ov < 1e-2 * np.abs(k.o_n)) | (d_ov < 1e-3 * k.amin)
    assert ok.all(), f"overlap vs o(n): worst {d_ov.max():.3e} (n bad {np.sum(~ok)})"
    for body, p, sign in ((k.A, k.c.point_a.numpy(), 1.0), (k.B, k.c.point_b.numpy(), -1.0)):
        R = rotation_matrix(body.q)
        y = np.einsum("kji,kj->ki", R, p.astype(np.float64) - body.x)
        assert np.abs(gauge(y, k.abc, k.mn) - 1.0).max() < 1e-4
        g = np.einsum("kij,kj->ki", R, gauge_grad(y, k.abc, k.mn))
        assert normal_angle_deg(g / np.linalg.norm(g, axis=1, keepdims=True), sign * k.n).max() < 0.5
    assert np.all(k.o_n <= k.o_dp + 1e-5 * k.size), np.max(k.o_n - k.o_dp) / k.size


_ROUND = [(A, B) for A, B in CLASSES if B <= 3.0]
_BLOCKY = [(A, B) for A, B in CLASSES if B > 3.0]


@pytest.mark.parametrize(
    "A,B",
    [pytest.param(A, B, id=_class_id(A, B)) for A, B in _ROUND]
    + [
        pytest.param(
            A,
            B,
            id=_class_id(A, B),
            marks=pytest.mark.xfail(
                strict=True,
                reason="blocky bodies (B >= 5): in 3-15 % of these pairs (overlaps up to 15 % of a_min, many "
                "face-to-face) the refinement stops short of the common normal, o up to ~1 % above its nearby "
                "minimum; see the docstring",
            ),
        )
        for A, B in _BLOCKY
    ],
)
def test_common_normal_is_stationary(device, A, B):
    """The refinement finds the common normal: o is minimal at n (o on rings of directions 1e-2 and 1e-3 rad
    around n is nowhere lower than at n by more than ring radius x (1 % of the overlap + 3e-5 of the size), the
    first-order change of o that a gradient of that size, the tangential offset of the witness points at the
    refinement's tolerance and float32 floor, would permit), and fewer than 1 % of the refinements stop short of
    their tolerance (those, flagged, are left out of the ring test). (The witness points themselves are less well
    determined than n and o: where o is flat in the point, two faces of low curvature, the refinement stops once
    the overlap is converged, and the points' offset
    can stay at ~10 % of the overlap for B = 3.)

    Met for the ellipsoids and B = 3 (every pair). Not for B = 5 and 8 (strict xfail): near the face normal of a
    nearly flat face o has a near-kink (h ~ |angle|^(B/(B-1))), the support point sweeps the face and the Newton
    model of the offset is poor; measured (CPU), 3-15 % of the pairs stop short (the line search finds no
    decrease of both o and the offset), with o up to 1.2 % (1.4e-3 a_min) above the minimum within 0.03 rad.
    The overlap stays consistent and never rises above the deepest points' (previous test), and in the blocky
    collisions of test_blocky.py (overlaps below 1 %) the model conserves energy to 3e-4."""
    k = _common_normal_case(device, A, B)
    short = (k.c.flags_numpy() & FLAG_CN_UNCONVERGED) != 0
    assert short.sum() == k.c.stats.numpy()[STAT_CN_UNCONVERGED] and short.mean() < 0.01, short.sum()
    allow = 1e-2 * k.ov + 3e-5 * k.size
    for rho in (1e-2, 1e-3):
        o_ring = separation(k.A, k.B, _ring(k.n, rho)).min(axis=1)
        bad = (o_ring < k.o_n - rho * allow) & ~short
        assert not bad.any(), f"not a local minimum at {rho} rad ({bad.sum()} pairs)"


def test_common_normal_sphere_limit(device):
    """Spheres: the common normal is the centre line, so the refinement keeps the deepest points' exact result
    (overlap r_a + r_b - |d|, normal d / |d|, to 1e-6 relative to the radius as in the float32 sphere test)."""
    rng = np.random.default_rng(8)
    K = 300
    ra, rb = 1.0, 0.6
    u = rng.normal(size=(K, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    xb = u * ((ra + rb) - rng.uniform(1e-3, 0.3, K))[:, None]
    q = rng.normal(size=(2 * K, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    sa, sb = Superquadric(ra, ra, ra, 2, 2), Superquadric(rb, rb, rb, 2, 2)
    c = _run(sa, sb, np.zeros((K, 3)), q[:K], xb, q[K:], device, settings=COMMON_NORMAL)
    d32 = r32(xb)
    dist = np.linalg.norm(d32, axis=1)
    assert np.abs(c.overlap.numpy() - (ra + float(np.float32(rb)) - dist)).max() < 1e-6 * ra
    assert np.abs(c.normal.numpy() - d32 / dist[:, None]).max() < 1e-6


@pytest.mark.parametrize("spheres", [False, True], ids=["iterative", "closed_form"])
@pytest.mark.parametrize("precision", PRECISIONS)
def test_sphere_limit_exact(device, precision, spheres):
    """Sphere pairs (A = 1, B = 2, different radii): overlap r_a + r_b - |d|, normal d/|d| and points r_a d/|d|,
    d - r_b d/|d| exactly, evaluated in float64 on the stored float32 inputs, both by the deepest-point solve (exact
    for spheres: the centre-line start is already the solution) and by the closed-form sphere geometry that
    all-sphere models use (``spheres``, which must also report radii (r_a, r_b) and no iterations). float32: to
    1e-6 relative to the radius (round-off of values of order 1 is 6e-8 per operation); float64: to 1e-7, the
    rounding of the outputs to float32 (half an ulp at 1 is 6e-8)."""
    tol = {"float32": 1e-6, "float64": 1e-7}[precision]
    rng = np.random.default_rng(7)
    K = 500
    ra, rb = 1.0, 0.6
    u = rng.normal(size=(K, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dist = (ra + rb) - rng.uniform(1e-3, 0.3, K)
    q = rng.normal(size=(2 * K, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    xb = u * dist[:, None]
    c = _run(
        Superquadric(ra, ra, ra, 2, 2),
        Superquadric(rb, rb, rb, 2, 2),
        np.zeros((K, 3)),
        q[:K],
        xb,
        q[K:],
        device,
        exps=(2.0, 2.0),
        precision=precision,
        spheres=spheres,
    )
    d32 = xb.astype(np.float32).astype(np.float64)  # B's centre as stored (A's is 0)
    dist32 = np.linalg.norm(d32, axis=1)
    u32 = d32 / dist32[:, None]
    rb32 = float(np.float32(rb))
    assert np.abs(c.overlap.numpy() - (ra + rb32 - dist32)).max() < tol * ra
    assert np.abs(c.normal.numpy() - u32).max() < tol
    pa = c.point_a.numpy()
    assert np.abs(pa - u32 * ra).max() < tol * ra
    assert np.abs(c.point_b.numpy() - (d32 - u32 * rb32)).max() < tol * ra
    assert np.all(c.status.numpy() == 1)
    assert np.all((c.flags_numpy() & FLAG_FALLBACK) == 0)
    if spheres:
        np.testing.assert_allclose(c.radii.numpy(), np.tile([ra, rb32], (K, 1)), rtol=0, atol=0)
        assert np.all(c.iterations_numpy() == 0)


@pytest.mark.parametrize("precision", PRECISIONS)
def test_mixed_exponent_class(device, precision):
    """Mixed shapes in one model use the run-time (general) exponent class: an A = 3, B = 2 ellipsoid against an
    A = 1, B = 5 superball, against the same float64 oracle and tolerances as above."""
    rng = np.random.default_rng(11)
    sa = Superquadric.from_aspect(3.0, 2.0, 1.0)
    sb = Superquadric.from_aspect(1.0, 5.0, 1.0)
    abca, mna = np.array([sa.a, sa.b, sa.c]), np.array([sa.m, sa.n])
    abcb, mnb = np.array([sb.a, sb.b, sb.c]), np.array([sb.m, sb.n])
    xa, qa, xb, qb = random_overlapping_pairs(rng, 300, abca, mna, abcb, mnb)
    xa, qa, xb, qb, abca, abcb = as_stored(xa, qa, xb, qb, abca, abcb)
    ref = contact_geometry(xa, qa, abca, mna, xb, qb, abcb, mnb)
    c = _run(sa, sb, xa, qa, xb, qb, device, precision=precision)
    ok_ov, ang, d_ov = _errors(c, ref, min(sa.a, sb.a, sa.c, sb.c), precision)
    assert c.stats.numpy()[0] == 0
    assert ok_ov.all() and ang.max() < TOLERANCES[precision][2]


@pytest.mark.parametrize("precision", PRECISIONS)
def test_never_nan_on_degenerate_input(device, precision):
    """Coincident centres and exactly face-to-face blocky pairs are degenerate for the Newton solve (no
    centre-line direction, a flat objective); outputs must stay finite and failures be counted, never NaN."""
    s = Superquadric.from_aspect(1.0, 8.0, 1.0)
    K = 4
    q = np.tile([0.0, 0.0, 0.0, 1.0], (K, 1))
    xa = np.zeros((K, 3))
    xb = np.array([[0.0, 0.0, 0.0], [2 * s.a * 0.95, 0, 0], [0, 2 * s.a * 0.99, 0], [0, 0, 1e-6]])
    c = _run(s, s, xa, q, xb, q, device, precision=precision)
    for name in ("overlap", "normal", "point_a", "point_b", "radii"):
        assert np.all(np.isfinite(c.__getattribute__(name).numpy())), name


@wp.kernel
def _oct_roundtrip(v: wp.array(dtype=wp.vec3), enc: wp.array(dtype=wp.vec2), out: wp.array(dtype=wp.vec3)):
    k = wp.tid()
    e = oct_encode(v[k])
    enc[k] = e
    out[k] = oct_decode(e)


def test_octahedral_warm_start_encoding(device):
    """Reference: the float64 unit direction of each input. The warm starts are stored as directions
    (``oct_encode``, two float32), decoded by ``oct_decode``. The decoded vector must have unit 1-norm and point
    in the input's direction to float32 round-off: each of encode and decode rounds a few times at unit scale
    (|components| <= 1, ulp 1.2e-7), about 4 roundings, so each component errs by <= 2.4e-7, the error vector by
    <= 4.2e-7, and, the 2-norm of a unit-1-norm vector being >= 1/sqrt(3), the angle by <= 7.2e-7 rad (bound
    1e-6). Cases: random directions, the axes and octant edges (both signs; the fold at z < 0), directions just
    below the equator, a scale of 1e-30 and 1e30, and the zero vector, which must encode to (0, 0) and decode to +z.
    Encoded values must lie in [-1, 1]^2."""
    rng = np.random.default_rng(5)
    r = rng.normal(size=(2000, 3))
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1]], float)
    signs = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], float)
    edges = (axes[:, None, :] * signs[None, :, :]).reshape(-1, 3)
    equator = np.column_stack([rng.normal(size=(200, 2)), -1e-6 * np.ones(200)])
    scaled = np.concatenate([r[:50] * 1e-30, r[50:100] * 1e30])
    v = np.concatenate([r, edges, equator, scaled, np.zeros((1, 3))])
    va = wp.array(v.astype(np.float32), dtype=wp.vec3, device=device)
    enc = wp.zeros(len(v), dtype=wp.vec2, device=device)
    out = wp.zeros(len(v), dtype=wp.vec3, device=device)
    wp.launch(_oct_roundtrip, dim=len(v), inputs=[va], outputs=[enc, out], device=device)
    e, d = enc.numpy().astype(np.float64), out.numpy().astype(np.float64)
    assert np.all(np.abs(e) <= 1.0)
    np.testing.assert_array_equal(e[-1], [0.0, 0.0])
    np.testing.assert_array_equal(d[-1], [0.0, 0.0, 1.0])
    v32 = v[:-1].astype(np.float32).astype(np.float64)
    d = d[:-1]
    np.testing.assert_allclose(np.abs(d).sum(axis=1), 1.0, atol=4e-7)
    u = v32 / np.linalg.norm(v32, axis=1, keepdims=True)
    ang = np.arctan2(np.linalg.norm(np.cross(u, d), axis=1), np.einsum("ij,ij->i", u, d))
    assert ang.max() < 1e-6, ang.max()


def oct_decode_np(e: np.ndarray) -> np.ndarray:
    """float64 numpy inverse of the octahedral map (the kernel's ``oct_decode``, written out independently)."""
    e = np.asarray(e, np.float64)
    x, y = e[:, 0], e[:, 1]
    z = 1.0 - np.abs(x) - np.abs(y)
    sx, sy = np.where(x < 0, -1.0, 1.0), np.where(y < 0, -1.0, 1.0)
    neg = z < 0
    return np.column_stack([np.where(neg, (1 - np.abs(y)) * sx, x), np.where(neg, (1 - np.abs(x)) * sy, y), z])


# spheres are left out: their bounding sphere is the body, so no apart pair ever reaches a solve
CULL_CLASSES = [(1.0, 5.0), (3.0, 2.0), (1.0 / 3.0, 2.0)]


@pytest.mark.parametrize("A,B", CULL_CLASSES, ids=[_class_id(A, B) for A, B in CULL_CLASSES])
def test_separating_axis_cull(device, A, B):
    """The separating-axis cull (``NarrowphaseSettings.separating_axis_cull``) skips the solves of a pair that
    was apart at its last evaluation while A's normal at its stored deepest point still separates the bodies.
    Scenario: the 1,000 overlapping pairs of the class (a superball, a prolate and an oblate ellipsoid), each B
    first pushed out along the centre line to 1.02-1.4 times its distance, then brought in over 8 evaluations to
    0.97 of it (strides of up to 6 % of the distance, far more than a DEM step, so many pairs go from apart to
    touching under a stale axis).
    References: (1) the same evaluations without the cull: the status of every pair must be identical at every
    evaluation (the cull never drops a contact nor invents one), and the touching pairs' overlaps must agree to
    twice the oracle tolerance (each solve is within it of the truth; the two differ only by their warm starts);
    (2) the separating-axis theorem in float64: for every culled pair the separation along the axis it used
    (A's normal at the stored direction, decoded and evaluated in numpy with the closed-form support function)
    must be negative. The cull must also act: it must skip at least a quarter of the evaluations of apart pairs
    after the first (in a settled pack about 45 % of all pairs; bench/NOTES.md)."""
    s, (xa, qa, xb, qb), _, _, _ = oracle_case(A, B)
    K = len(xa)
    amin = min(s.a, s.b, s.c)
    abc, mn = np.array([s.a, s.b, s.c]), np.array([s.m, s.n])
    rel, ab, _deg = TOLERANCES["float32"]
    rng = np.random.default_rng(17)
    f0, f1, S = rng.uniform(1.02, 1.4, K), 0.97, 8
    on, off = NarrowphaseSettings(), NarrowphaseSettings(separating_axis_cull=False)
    assert on.separating_axis_cull
    c_on, c_off = ContactData(K, device), ContactData(K, device)
    RA, RB = rotation_matrix(qa), rotation_matrix(qb)
    culled_total = apart_total = 0
    for k in range(S):
        xbk = r32(xa + (xb - xa) * (f0 + (f1 - f0) * k / (S - 1))[:, None])
        warm_before = c_on.warm_a.numpy().copy()
        _run(s, s, xa, qa, xbk, qb, device, contacts=c_on, settings=on)
        _run(s, s, xa, qa, xbk, qb, device, contacts=c_off, settings=off)
        st_on, st_off = c_on.status.numpy(), c_off.status.numpy()
        np.testing.assert_array_equal(st_on, st_off, err_msg=f"evaluation {k}")
        touching = st_on == 1
        ov_on, ov_off = c_on.overlap.numpy()[touching], c_off.overlap.numpy()[touching]
        d = np.abs(ov_on - ov_off)
        assert np.all((d < 2 * rel * np.abs(ov_off)) | (d < 2 * ab * amin)), f"evaluation {k}: {d.max():.3e}"
        culled = (c_on.flags_numpy() & FLAG_CULLED) != 0
        assert not np.any(culled & touching)
        if k == 0:
            assert not culled.any()  # no pair has a stored solution yet
        else:
            apart_total += int(np.sum(~touching))
            culled_total += int(culled.sum())
        if culled.any():
            # the axis the kernel used: A's outward normal at the stored direction (kept by the culled step)
            np.testing.assert_array_equal(c_on.warm_a.numpy()[culled], warm_before[culled])
            y = oct_decode_np(warm_before[culled]) * s.a
            y = y / gauge(y, abc, mn)[:, None]
            nb = gauge_grad(y, abc, mn)
            n = np.einsum("kij,kj->ki", RA[culled], nb / np.linalg.norm(nb, axis=1, keepdims=True))
            hA = support_value(np.einsum("kji,kj->ki", RA[culled], n), abc, mn)
            hB = support_value(np.einsum("kji,kj->ki", RB[culled], -n), abc, mn)
            o = hA + hB - np.einsum("ki,ki->k", n, xbk[culled] - xa[culled])
            assert o.max() < 0.0, f"evaluation {k}: a culled pair is not separated along its axis ({o.max():.3e})"
    assert culled_total >= 0.25 * apart_total > 0, (culled_total, apart_total)
