# SPDX-License-Identifier: Apache-2.0
"""Device superquadric geometry (``kernels/superquadric.py``) against independent float64 numpy references.

Every exponent class the solvers specialise on is tested twice: through its specialised functions
(``shape_funcs((m, n))``) and through the run-time general class (``shape_funcs(None)``) fed the same
``(m, n)``. One kernel per class evaluates every device function on an array of points (and one direction per
point), so the file compiles nine small modules in all.

References (all float64 numpy, written here from the surface equation, not from the device code):

* gauge ``N = S^(1/n)`` and ``F = S - 1`` straight from ``S = ((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n``;
* analytic gradient and Hessian of ``N`` (chain rule through ``G = grad S / n``), cross-checked against
  central differences of the numpy gauge / numpy gradient;
* mean curvature from the first and second fundamental forms of the signed-power parametrisation
  ``r(eta, omega) = (a C_n(eta) C_m(omega), b C_n(eta) S_m(omega), c S_n(eta))``, and closed forms (sphere,
  ellipsoid, flat cube face);
* support points checked by their defining properties (on the surface, normal parallel to ``d``, maximal
  ``d . x`` over dense surface samples) and by the ellipsoid closed form.

Tolerances. Device code is float32 (``EPS32 = 2^-23``); the numpy references are exact to ~1e-15 at the very
same float32 inputs. Each device quantity is a product/sum of powers ``X^e`` with ``X = |x_i| / a_i``; a power
amplifies a relative error of ``X`` by ``e``, so the relative round-off of a product of such factors is
bounded by ``EPS32`` times the sum of the exponents plus the number of roundings, which for these functions is
below ``k = m + n + 4``. We allow ``C_ROUND = 4`` times that (the bound is a sum of first-order terms, each
taken at face value). Quantities computed with cancellation (Hessian entries, mean curvature) are measured
against the *magnitude of the terms* that cancel (``Hs``, evaluated in float64), which is the conditioning of
the evaluation; finite-difference references carry their own error estimate (difference between steps h and
2h, plus float64 rounding ``eps64 |f| / h``).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import warp as wp
from sqwarp.kernels.superquadric import mean_curvature, shape_funcs

EPS32 = float(np.finfo(np.float32).eps)
EPS64 = float(np.finfo(np.float64).eps)
C_ROUND = 4.0
# Nudge for exact zeros in the float64 gradient/Hessian reference (avoids 0 * inf at the axes): the Hessian is
# continuous across the coordinate planes for exponents >= 2, and the nudge moves entries by at most
# (1e-30)^(e-2) <= 1e-15 of their scale (e = 2.5 the worst case here).
_NUDGE = 1.0e-30

EXPONENTS = [
    (2.0, 2.0),
    (3.0, 3.0),
    (4.0, 4.0),
    (5.0, 5.0),
    (8.0, 8.0),
    (2.5, 2.5),
    (3.0, 6.0),
    (6.0, 3.0),
]
# a = b with aspect ratio A = c / a in {1/3, 1, 3}, and a != b != c at millimetre (DEM) scale [m].
SEMI_AXES = [
    (0.9, 0.9, 0.3),
    (0.45, 0.45, 0.45),
    (0.4, 0.4, 1.2),
    (0.6e-3, 1.0e-3, 1.7e-3),
]
SPHERE_SET = 1  # index of the A = 1 set: a sphere of radius 0.45 m for (m, n) = (2, 2)
VARIANTS = ("specialised", "general")
CASES = [(e, v) for e in EXPONENTS for v in VARIANTS]
CASE_IDS = [f"m{e[0]:g}_n{e[1]:g}-{v}" for e, v in CASES]

# point groups of a dataset
RANDOM, PLANE, AXIS, NEAR, SURFACE = range(5)


def _k(mn) -> float:
    """Exponent-weighted operation count bounding the relative float32 round-off (see module docstring)."""
    return float(mn[0] + mn[1] + 4.0)


def _rtol(mn) -> float:
    return C_ROUND * _k(mn) * EPS32


# ---------------------------------------------------------------------------------------------------------
# float64 numpy references (rows of p [m], abc [m], mn)
# ---------------------------------------------------------------------------------------------------------


def np_gauge(p, abc, mn):
    """float64 gauge N and power sum S, straight from the surface equation."""
    X = np.abs(p) / abc
    m, n = mn[:, 0], mn[:, 1]
    S = (X[:, 0] ** m + X[:, 1] ** m) ** (n / m) + X[:, 2] ** n
    return S ** (1.0 / n), S


def _np_parts(p, abc, mn):
    X = np.maximum(np.abs(p) / abc, _NUDGE)
    sg = np.sign(p)
    m, n = mn[:, 0], mn[:, 1]
    u = X[:, 0] ** m + X[:, 1] ** m
    S = u ** (n / m) + X[:, 2] ** n
    # G = grad S / n
    G = np.stack(
        [
            u ** (n / m - 1.0) * X[:, 0] ** (m - 1.0) * sg[:, 0] / abc[:, 0],
            u ** (n / m - 1.0) * X[:, 1] ** (m - 1.0) * sg[:, 1] / abc[:, 1],
            X[:, 2] ** (n - 1.0) * sg[:, 2] / abc[:, 2],
        ],
        axis=1,
    )
    return X, sg, m, n, u, S, G


def np_grad(p, abc, mn):
    """float64 analytic gradient of N: dN/dx_i = S^(1/n - 1) G_i, G = grad S / n."""
    X, sg, m, n, u, S, G = _np_parts(p, abc, mn)
    return (S ** (1.0 / n - 1.0))[:, None] * G


def np_hess(p, abc, mn):
    """float64 analytic Hessian of N and the entry-wise magnitude of the terms that cancel in it.

    H = S^(1/n-1) [dG/dx + (1 - n) G G^T / S], with (k = n/m)
    dGx/dx = [(k-1) m u^(k-2) X^(2m-2) + (m-1) u^(k-1) X^(m-2)] / a^2,
    dGx/dy = (k-1) m u^(k-2) X^(m-1) Y^(m-1) sx sy / (a b),  dGz/dz = (n-1) Z^(n-2) / c^2.
    """
    X, sg, m, n, u, S, G = _np_parts(p, abc, mn)
    k = n / m
    M = len(p)
    dG = np.zeros((M, 3, 3))
    dGa = np.zeros((M, 3, 3))
    for i in range(2):
        t1 = (k - 1.0) * m * u ** (k - 2.0) * X[:, i] ** (2.0 * m - 2.0) / abc[:, i] ** 2
        t2 = (m - 1.0) * u ** (k - 1.0) * X[:, i] ** (m - 2.0) / abc[:, i] ** 2
        dG[:, i, i] = t1 + t2
        dGa[:, i, i] = np.abs(t1) + np.abs(t2)
    t = (k - 1.0) * m * u ** (k - 2.0) * (X[:, 0] * X[:, 1]) ** (m - 1.0) * sg[:, 0] * sg[:, 1]
    t = t / (abc[:, 0] * abc[:, 1])
    dG[:, 0, 1] = dG[:, 1, 0] = t
    dGa[:, 0, 1] = dGa[:, 1, 0] = np.abs(t)
    dG[:, 2, 2] = dGa[:, 2, 2] = (n - 1.0) * X[:, 2] ** (n - 2.0) / abc[:, 2] ** 2
    GG = G[:, :, None] * G[:, None, :]
    pre = (S ** (1.0 / n - 1.0))[:, None, None]
    H = pre * (dG + ((1.0 - n) / S)[:, None, None] * GG)
    Hs = pre * (dGa + ((n - 1.0) / S)[:, None, None] * np.abs(GG))
    return H, Hs


def np_curvature_implicit(g, H):
    """float64 mean curvature of a level set, (g^T H g - |g|^2 tr H) / (2 |g|^3)."""
    g2 = np.einsum("ni,ni->n", g, g)
    gHg = np.einsum("ni,nij,nj->n", g, H, g)
    return (gHg - g2 * np.trace(H, axis1=1, axis2=2)) / (2.0 * g2**1.5)


def _fd_steps(p, rel=1.0e-4):
    """Central-difference steps: relative to |x_i| (the distance to the plane where the power-law exponents
    become singular), or to |p| where x_i = 0."""
    ap = np.abs(p)
    return rel * np.where(ap > 0.0, ap, np.linalg.norm(p, axis=1, keepdims=True))


def _central(f, p, h):
    """Stacked along the last axis, column j = (f(p + h_j e_j) - f(p - h_j e_j)) / (2 h_j); f maps (M, 3) to
    (M,) or (M, 3)."""
    cols = []
    for j in range(3):
        e = np.zeros_like(p)
        e[:, j] = h[:, j]
        diff = f(p + e) - f(p - e)
        step = 2.0 * h[:, j]
        cols.append(diff / (step[:, None] if diff.ndim == 2 else step))
    return np.stack(cols, axis=-1)


def fd_grad(p, abc, mn):
    """Central-difference gradient of the numpy gauge and an error estimate (|D(h) - D(2h)| + rounding)."""
    h = _fd_steps(p)
    f = lambda q: np_gauge(q, abc, mn)[0]  # noqa: E731
    d1 = _central(f, p, h)
    d2 = _central(f, p, 2.0 * h)
    err = np.abs(d1 - d2) + 8.0 * EPS64 * f(p)[:, None] / h
    return d1, err


def fd_hess(p, abc, mn):
    """Central differences of the numpy analytic gradient (H[:, i, j] = dg_i/dx_j) and their error
    estimate."""
    h = _fd_steps(p)
    f = lambda q: np_grad(q, abc, mn)  # noqa: E731
    d1 = _central(f, p, h)
    d2 = _central(f, p, 2.0 * h)
    gmax = np.abs(f(p)).max(axis=1)
    err = np.abs(d1 - d2) + 8.0 * EPS64 * gmax[:, None, None] / h[:, None, :]
    return d1, err


def _signed_pow(t, e):
    """(C, C', C'') and (S, S', S'') for C = sgn(cos t)|cos t|^e, S = sgn(sin t)|sin t|^e."""
    c, s = np.cos(t), np.sin(t)
    ac, as_ = np.abs(c), np.abs(s)
    C = np.sign(c) * ac**e
    C1 = -e * ac ** (e - 1.0) * s
    C2 = e * np.sign(c) * ((e - 1.0) * ac ** (e - 2.0) * s * s - ac**e)
    S = np.sign(s) * as_**e
    S1 = e * as_ ** (e - 1.0) * c
    S2 = e * np.sign(s) * ((e - 1.0) * as_ ** (e - 2.0) * c * c - as_**e)
    return (C, C1, C2), (S, S1, S2)


def param_surface(eta, omega, signs, abc, mn):
    """Surface point and float64 mean curvature from the signed-power parametrisation
    r = (a Cn(eta) Cm(omega), b Cn(eta) Sm(omega), c Sn(eta)), eps_n = 2/n, eps_m = 2/m, reflected by
    ``signs``: K = (L G - 2 M F + N E) / (2 (E G - F^2)) with the outward unit normal (negative for a convex
    surface)."""
    m, n = mn[:, 0], mn[:, 1]
    (A, A1, A2), (B, B1, B2) = _signed_pow(eta, 2.0 / n)
    (C, C1, C2), (D, D1, D2) = _signed_pow(omega, 2.0 / m)
    a, b, c = abc[:, 0], abc[:, 1], abc[:, 2]
    z = np.zeros_like(eta)

    def vec(x, y, w):
        return np.stack([x, y, w], axis=1) * signs

    r = vec(a * A * C, b * A * D, c * B)
    re = vec(a * A1 * C, b * A1 * D, c * B1)
    ro = vec(a * A * C1, b * A * D1, z)
    ree = vec(a * A2 * C, b * A2 * D, c * B2)
    reo = vec(a * A1 * C1, b * A1 * D1, z)
    roo = vec(a * A * C2, b * A * D2, z)
    nrm = np.cross(re, ro)
    nrm *= np.sign(np.einsum("ni,ni->n", nrm, r))[:, None]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)

    def dot(u, v):
        return np.einsum("ni,ni->n", u, v)

    E, F, G = dot(re, re), dot(re, ro), dot(ro, ro)
    L, M, N = dot(ree, nrm), dot(reo, nrm), dot(roo, nrm)
    K = (L * G - 2.0 * M * F + N * E) / (2.0 * (E * G - F * F))
    return r, K


def ellipsoid_curvature(p, abc):
    """Closed-form mean curvature of the ellipsoid through p: (|p|^2 - a^2 - b^2 - c^2) / (2 (abc)^2 h^3),
    h = |p / abc^2| (negative for convex; -1/r for a sphere)."""
    h = np.linalg.norm(p / abc**2, axis=1)
    return (np.sum(p * p, axis=1) - np.sum(abc * abc, axis=1)) / (2.0 * np.prod(abc, axis=1) ** 2 * h**3)


def _fibonacci_sphere(n):
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


@functools.cache
def _surface_samples(abc, mn):
    """Dense float64 surface samples: Fibonacci directions scaled by abc, projected radially (x / N(x))."""
    q = _fibonacci_sphere(40000) * np.asarray(abc)
    rows = len(q)
    N, _ = np_gauge(q, np.tile(abc, (rows, 1)), np.tile(mn, (rows, 1)))
    return q / N[:, None]


# ---------------------------------------------------------------------------------------------------------
# datasets
# ---------------------------------------------------------------------------------------------------------


def _unit(v):
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _box_points(rng, mn, count, lo=0.1):
    """Random points in [-1.6, 1.6]^3 (units of the semi-axes) with gauge >= lo (away from the centre)."""
    out = []
    while sum(len(o) for o in out) < count:
        r = rng.uniform(-1.6, 1.6, (4 * count, 3))
        N, _ = np_gauge(r, np.ones_like(r), np.tile(mn, (len(r), 1)))
        out.append(r[N >= lo])
    return np.concatenate(out)[:count]


@functools.cache
def _dataset(mn):
    """Points (float32-representable, as float64), directions, per-row semi-axes and exponents, group tags,
    and for the SURFACE group the float64 parametric point and curvature."""
    rng = np.random.default_rng(int(100 * mn[0] + mn[1]))
    mn_a = np.asarray(mn)
    P, D, ABC, GRP, SET, KPAR = [], [], [], [], [], []
    for iset, abc in enumerate(SEMI_AXES):
        abc32 = np.asarray(abc, np.float32).astype(np.float64)
        rel, dirs, grp = [], [], []

        def add(r, d, code, rel=rel, dirs=dirs, grp=grp):
            rel.append(r)
            dirs.append(_unit(d))
            grp.append(np.full(len(r), code))

        # random points and directions
        add(_box_points(rng, mn_a, 48), rng.normal(size=(48, 3)), RANDOM)
        # on a coordinate plane (one coordinate exactly 0); directions in a coordinate plane
        r = _box_points(rng, mn_a, 18)
        d = rng.normal(size=(18, 3))
        for i in range(18):
            r[i, i % 3] = 0.0
            d[i, (i + 1) % 3] = 0.0
        add(r, d, PLANE)
        # on the axes: the six tips, and off-surface axis points; axis directions
        e = np.concatenate([np.eye(3), -np.eye(3)])
        add(np.concatenate([e, e * rng.uniform(0.3, 1.7, (6, 1))]), np.concatenate([e, e[::-1]]), AXIS)
        # near a plane (offsets 1e-2, 1e-3, 1e-4 of the semi-axis), near an axis; directions near an axis
        r = _box_points(rng, mn_a, 24)
        delta = np.array([1e-2, 1e-3, 1e-4])
        sgn = rng.choice([-1.0, 1.0], size=(24, 2))
        for i in range(18):
            r[i, i % 3] = sgn[i, 0] * delta[(i // 3) % 3]
        pairs = [(1e-4, 1e-4), (1e-3, 1e-4), (1e-2, 1e-3)]
        for idx in range(6):
            j, (d1, d2) = idx % 3, pairs[(idx // 3 + idx) % 3]
            r[18 + idx, (j + 1) % 3] = sgn[18 + idx, 0] * d1
            r[18 + idx, (j + 2) % 3] = sgn[18 + idx, 1] * d2
        d = rng.normal(size=(24, 3))
        for i in range(24):
            d[i, i % 3] = 1.0e3 * np.sign(d[i, i % 3])
        add(r, d, NEAR)
        rows = sum(len(x) for x in rel)
        p = np.concatenate(rel) * abc32
        # on the surface, from the parametrisation; |sin eta|^(2/n) and |sin omega|^(2/m) uniform in
        # [0.05, 0.95] so that flat faces and rounded edges are both sampled
        ns = 48
        v = rng.uniform(0.05, 0.95, ns)
        w = rng.uniform(0.05, 0.95, ns)
        eta = np.arcsin(v ** (mn[1] / 2.0))
        omega = np.arcsin(w ** (mn[0] / 2.0))
        signs = rng.choice([-1.0, 1.0], size=(ns, 3))
        ps, kpar = param_surface(eta, omega, signs, np.tile(abc32, (ns, 1)), np.tile(mn_a, (ns, 1)))
        P += [p, ps]
        D += [np.concatenate(dirs), _unit(rng.normal(size=(ns, 3)))]
        GRP += [np.concatenate(grp), np.full(ns, SURFACE)]
        KPAR += [np.full(rows, np.nan), kpar]
        ABC.append(np.tile(abc32, (rows + ns, 1)))
        SET.append(np.full(rows + ns, iset))
    p64 = np.concatenate(P)
    ds = {
        "p64": p64,
        "p": p64.astype(np.float32).astype(np.float64),
        "d": np.concatenate(D).astype(np.float32).astype(np.float64),
        "abc": np.concatenate(ABC),
        "grp": np.concatenate(GRP),
        "set": np.concatenate(SET),
        "kpar": np.concatenate(KPAR),
    }
    ds["mn"] = np.tile(mn_a, (len(p64), 1))
    return ds


# ---------------------------------------------------------------------------------------------------------
# device evaluation: one kernel per exponent class
# ---------------------------------------------------------------------------------------------------------


@functools.cache
def _eval_kernel(key):
    sf = shape_funcs(key)

    @wp.kernel(enable_backward=False, module="unique")
    def eval_all(
        p: wp.array(dtype=wp.vec3),
        d: wp.array(dtype=wp.vec3),
        abc: wp.array(dtype=wp.vec3),
        mn: wp.array(dtype=wp.vec2),
        # outputs
        N: wp.array(dtype=float),
        F: wp.array(dtype=float),
        Ng: wp.array(dtype=float),
        g: wp.array(dtype=wp.vec3),
        Nh: wp.array(dtype=float),
        gh: wp.array(dtype=wp.vec3),
        H: wp.array(dtype=wp.mat33),
        K: wp.array(dtype=float),
        s: wp.array(dtype=wp.vec3),
    ):
        i = wp.tid()
        N[i] = sf.gauge(p[i], abc[i], mn[i])
        F[i] = sf.shape_F(p[i], abc[i], mn[i])
        n1, g1 = sf.gauge_grad(p[i], abc[i], mn[i])
        Ng[i] = n1
        g[i] = g1
        n2, g2, h2 = sf.gauge_hess(p[i], abc[i], mn[i])
        Nh[i] = n2
        gh[i] = g2
        H[i] = h2
        K[i] = mean_curvature(g2, h2)
        s[i] = sf.support(d[i], abc[i], mn[i])

    return eval_all


def _run(device, key, p, d, abc, mn):
    """Evaluate every device function at rows of (p, d, abc, mn); returns float64 numpy arrays."""
    rows = len(p)

    def arr(x, dt):
        return wp.array(np.ascontiguousarray(x, dtype=np.float32), dtype=dt, device=device)

    inputs = [arr(p, wp.vec3), arr(d, wp.vec3), arr(abc, wp.vec3), arr(mn, wp.vec2)]
    names = {"N": float, "F": float, "Ng": float, "g": wp.vec3, "Nh": float, "gh": wp.vec3}
    names.update({"H": wp.mat33, "K": float, "s": wp.vec3})
    outs = {k: wp.zeros(rows, dtype=t, device=device) for k, t in names.items()}
    wp.launch(_eval_kernel(key), dim=rows, inputs=inputs, outputs=list(outs.values()), device=device)
    return {k: v.numpy().astype(np.float64) for k, v in outs.items()}


_RESULTS: dict = {}


def _key(mn, variant):
    return tuple(mn) if variant == "specialised" else None


@pytest.fixture
def case(device, request):
    """(dataset, device results) for one (exponents, variant); results are cached per device."""
    mn, variant = request.param
    ds = _dataset(mn)
    ck = (device, mn, variant)
    if ck not in _RESULTS:
        _RESULTS[ck] = _run(device, _key(mn, variant), ds["p"], ds["d"], ds["abc"], ds["mn"])
    return mn, variant, ds, _RESULTS[ck]


def _check(name, err, tol):
    """All err <= tol (and finite), with the worst row in the message."""
    err = np.asarray(err, np.float64)
    tol = np.broadcast_to(np.asarray(tol, np.float64), err.shape)
    bad = ~np.isfinite(err) | (err > tol)
    if bad.any():
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(bad, np.where(tol > 0, err / tol, np.inf), 0.0)
        ratio = np.where(np.isfinite(err), ratio, np.inf)
        i = np.unravel_index(int(np.argmax(ratio)), err.shape)
        raise AssertionError(
            f"{name}: {int(bad.sum())} of {err.size} out of tolerance; worst at {i}: err={err[i]:.3e} "
            f"tol={tol[i]:.3e} (err/tol={ratio[i]:.3g})"
        )


def _hess_tol(mn, Hs):
    """Entry-wise Hessian bound: C_ROUND k EPS32 times the magnitude of the terms making up each entry, with a
    floor at the float32 resolution of the whole matrix (EPS32 max Hs): an entry below it cannot change any
    float32 product H v, and its own relative accuracy is lost to subnormals (e.g. X^7 Y^7 for X, Y ~ 1e-4)
    and to the 1e-30 nudge the float64 reference uses at exact zeros (perturbs entries by <= 1e-15 max Hs)."""
    return C_ROUND * _k(mn) * EPS32 * (Hs + EPS32 * Hs.max(axis=(-2, -1), keepdims=True))


def _curv_tol(mn, Hs, g, K):
    """Bound on |dK| for K = (g^T H g - |g|^2 tr H) / (2 |g|^3), given entry-wise Hessian errors
    |dH_ij| <= eps Hs_ij and relative gradient errors <= eps (eps = C_ROUND k EPS32): the numerator moves by
    <= eps (|g|^T Hs |g| + |g|^2 tr Hs) through H and by twice that through g (it is quadratic in g;
    |H| <= Hs), the normalisation |g|^3 adds 3 eps |K|. Hence
    eps [3 (|g|^T Hs |g| + |g|^2 tr Hs) / (2 |g|^3) + 3 |K|]. A worst case: it counts the cancelling radial
    term g g^T of H in full, although the formula projects it out."""
    ag = np.abs(g)
    g2 = np.einsum("ni,ni->n", g, g)
    num = np.einsum("ni,nij,nj->n", ag, Hs, ag) + g2 * np.trace(Hs, axis1=1, axis2=2)
    return _rtol(mn) * (1.5 * num / g2**1.5 + 3.0 * np.abs(K))


parametrize_cases = pytest.mark.parametrize("case", CASES, ids=CASE_IDS, indirect=True)


# ---------------------------------------------------------------------------------------------------------
# tests
# ---------------------------------------------------------------------------------------------------------


@parametrize_cases
def test_gauge_and_shape_F(case):
    """gauge N and shape_F against float64 numpy N = S^(1/n) and S - 1 at random, on-plane, on-axis,
    near-plane/axis and surface points. S is a sum of positive powers (no cancellation), so its relative
    float32 error is below C_ROUND k EPS32 and N's is smaller by 1/n; F = S - 1 is compared in absolute terms
    against that bound times S plus the rounding of the subtraction itself (<= EPS32 |F|). The three device
    routes to N (gauge, gauge_grad, gauge_hess) must agree to the same bound."""
    mn, _, ds, r = case
    N, S = np_gauge(ds["p"], ds["abc"], ds["mn"])
    tol = _rtol(mn)
    _check("N", np.abs(r["N"] - N), tol * N)
    _check("N (gauge_grad)", np.abs(r["Ng"] - N), tol * N)
    _check("N (gauge_hess)", np.abs(r["Nh"] - N), tol * N)
    _check("F", np.abs(r["F"] - (S - 1.0)), tol * S + EPS32 * np.abs(S - 1.0))
    on = (ds["grp"] == SURFACE) | ((ds["grp"] == AXIS) & np.isclose(np.linalg.norm(ds["p"] / ds["abc"], axis=1), 1))
    _check("N on the surface", np.abs(r["N"][on] - 1.0), tol)


@parametrize_cases
def test_gradient(case):
    """gauge_grad and gauge_hess gradients against the float64 analytic gradient of N (chain rule, derived in
    numpy), which is itself checked against a float64 central difference of the numpy gauge. Each gradient
    component is a product of positive powers (no cancellation): relative error <= C_ROUND k EPS32 in norm;
    the finite-difference reference adds its own estimate |D(h) - D(2h)| + rounding."""
    mn, _, ds, r = case
    p, abc, mnr = ds["p"], ds["abc"], ds["mn"]
    g = np_grad(p, abc, mnr)
    gfd, gfd_err = fd_grad(p, abc, mnr)
    gn = np.linalg.norm(g, axis=1)
    _check("numpy analytic vs FD", np.abs(g - gfd), gfd_err + 1e-12 * gn[:, None])
    tol = _rtol(mn) * gn
    _check("grad (gauge_grad)", np.linalg.norm(r["g"] - g, axis=1), tol)
    _check("grad (gauge_hess)", np.linalg.norm(r["gh"] - g, axis=1), tol)
    _check("grad vs FD", np.abs(r["g"] - gfd), tol[:, None] + gfd_err)


@parametrize_cases
def test_hessian(case):
    """gauge_hess Hessian against float64 central differences of the numpy analytic gradient at every point
    off the coordinate planes (steps relative to |x_i|, so they never straddle the planes where the powers are
    singular), and against the float64 analytic Hessian everywhere, on-plane and on-axis points included (the
    analytic one is validated against the differences first). Hessian entries involve cancellation
    (H_S + (1/n - 1) grad S grad S^T / S), so each entry's error is bounded by C_ROUND k EPS32 times the
    magnitude of the terms that make it up (Hs); the FD reference adds its own error estimate."""
    mn, _, ds, r = case
    p, abc, mnr = ds["p"], ds["abc"], ds["mn"]
    H, Hs = np_hess(p, abc, mnr)
    off = np.all(p != 0.0, axis=1)
    Hfd, Hfd_err = fd_hess(p[off], abc[off], mnr[off])
    _check(
        "numpy analytic vs FD",
        np.abs(H[off] - Hfd),
        Hfd_err + 1e-12 * Hs[off].max(axis=(1, 2))[:, None, None],
    )
    tol = _hess_tol(mn, Hs)
    _check("H vs FD (off planes)", np.abs(r["H"][off] - Hfd), tol[off] + Hfd_err)
    _check("H vs analytic (all points)", np.abs(r["H"] - H), tol)
    _check("H symmetric", np.abs(r["H"] - np.swapaxes(r["H"], 1, 2)), tol)


@parametrize_cases
def test_homogeneity(case, device):
    """Positive homogeneity of the gauge, an exact property: N(t p) = t N(p), grad N(t p) = grad N(p) (degree
    0), H(t p) = H(p) / t and K(t p) = K(p) / t (level set N = t is the surface scaled by t), for t in
    {0.25, 0.6, 3, 20}. Both sides are float32 device values (each within the reference bound), so the
    tolerance is twice the single-evaluation bound; t p is rounded to float32, a relative change <= EPS32/2
    that the bound covers."""
    mn, variant, ds, r = case
    sel = ds["grp"] != SURFACE
    p, d, abc, mnr = ds["p"][sel], ds["d"][sel], ds["abc"][sel], ds["mn"][sel]
    ts = np.array([0.25, 0.6, 3.0, 20.0])
    reps = len(ts)
    tcol = np.repeat(ts, len(p))
    rt = _run(
        device,
        _key(mn, variant),
        np.tile(p, (reps, 1)) * tcol[:, None],
        np.tile(d, (reps, 1)),
        np.tile(abc, (reps, 1)),
        np.tile(mnr, (reps, 1)),
    )

    def rep(x):
        return np.concatenate([x[sel]] * reps)

    N0, g0, H0, K0 = rep(r["N"]), rep(r["g"]), rep(r["H"]), rep(r["K"])
    _, Hs = np_hess(p, abc, mnr)
    Hs = np.concatenate([Hs] * reps)
    tol = 2.0 * _rtol(mn)
    _check("N(tp) = t N(p)", np.abs(rt["N"] - tcol * N0), tol * tcol * N0)
    _check("g(tp) = g(p)", np.linalg.norm(rt["g"] - g0, axis=1), tol * np.linalg.norm(g0, axis=1))
    _check("t H(tp) = H(p)", np.abs(tcol[:, None, None] * rt["H"] - H0), 2.0 * _hess_tol(mn, Hs))
    _check("t K(tp) = K(p)", np.abs(tcol * rt["K"] - K0), 2.0 * _curv_tol(mn, Hs, g0, K0))


@parametrize_cases
def test_mean_curvature_parametric(case):
    """mean_curvature(gauge_hess) at surface points against the float64 mean curvature of the signed-power
    parametrisation (first and second fundamental forms), an independent construction; that reference is
    itself checked against the implicit float64 formula from the numpy gradient/Hessian and, for ellipsoids,
    against the closed form. Tolerance: the Hessian-entry bound propagated through K (_curv_tol)."""
    mn, _, ds, r = case
    on = ds["grp"] == SURFACE
    p64, abc, mnr, kpar = ds["p64"][on], ds["abc"][on], ds["mn"][on], ds["kpar"][on]
    N, _ = np_gauge(p64, abc, mnr)
    np.testing.assert_allclose(N, 1.0, rtol=0, atol=1e-12)
    g = np_grad(p64, abc, mnr)
    H, Hs = np_hess(p64, abc, mnr)
    kimp = np_curvature_implicit(g, H)
    scale = Hs.max(axis=(1, 2)) / np.linalg.norm(g, axis=1)
    _check("parametric vs implicit (float64)", np.abs(kpar - kimp), 1e-9 * scale)
    if mn == (2.0, 2.0):
        _check("parametric vs ellipsoid closed form", np.abs(kpar - ellipsoid_curvature(p64, abc)), 1e-9 * scale)
    _check("K vs parametric", np.abs(r["K"][on] - kpar), _curv_tol(mn, Hs, g, kpar))
    assert np.all(r["K"][on] <= _curv_tol(mn, Hs, g, kpar)), "K must be <= 0 on a convex surface"


@parametrize_cases
def test_mean_curvature_axis_tips(case):
    """Mean curvature at the six axis tips. Ellipsoid (m = n = 2): closed form at the tip of axis i with the
    other semi-axes j, k: principal curvatures s_i / s_j^2 and s_i / s_k^2, K = -(s_i/s_j^2 + s_i/s_k^2) / 2
    (at the c tip: -(c/a^2 + c/b^2) / 2). Exponents > 2: the surface is locally z = c (1 - O(r^n)/n) (resp.
    O(r^m) across the equator), so both principal curvatures vanish, K = 0. Tolerance: _curv_tol with the
    float64 term magnitudes at the tip."""
    mn, _, ds, r = case
    tip = (ds["grp"] == AXIS) & np.isclose(np.linalg.norm(ds["p"] / ds["abc"], axis=1), 1.0)
    p, abc, mnr = ds["p"][tip], ds["abc"][tip], ds["mn"][tip]
    i = np.argmax(np.abs(p), axis=1)
    if mn == (2.0, 2.0):
        si = abc[np.arange(len(i)), i]
        sj = abc[np.arange(len(i)), (i + 1) % 3]
        sk = abc[np.arange(len(i)), (i + 2) % 3]
        kref = -0.5 * (si / sj**2 + si / sk**2)
    else:
        kref = np.zeros(len(p))
    g = np_grad(p, abc, mnr)
    _, Hs = np_hess(p, abc, mnr)
    _check("K at axis tips", np.abs(r["K"][tip] - kref), _curv_tol(mn, Hs, g, kref))


@pytest.mark.parametrize("variant", VARIANTS)
def test_mean_curvature_sphere(device, variant):
    """Sphere of radius 0.45 m (m = n = 2, a = b = c): every level set is a sphere, so K = -1/|p| exactly at
    any point. About 20 float32 operations, each <= 1/2 ulp, with a cancellation of at most a factor 4 (in H_N
    and in g^T H g - |g|^2 tr H): relative error <= 64 EPS32."""
    ds = _dataset((2.0, 2.0))
    key = (device, (2.0, 2.0), variant)
    if key not in _RESULTS:
        _RESULTS[key] = _run(device, _key((2.0, 2.0), variant), ds["p"], ds["d"], ds["abc"], ds["mn"])
    r = _RESULTS[key]
    sph = ds["set"] == SPHERE_SET
    rad = np.linalg.norm(ds["p"][sph], axis=1)
    _check("sphere K", np.abs(r["K"][sph] + 1.0 / rad), 64.0 * EPS32 / rad)


@pytest.mark.parametrize("variant", VARIANTS)
def test_mean_curvature_cube_face(device, variant):
    """m = n = 8 'cube' of half-width L = 0.45 m: on the flat part of a face (|y|, |z| <= 0.2 L on the x face,
    and the same on the other five faces) the surface is the graph x = L (1 - Y^8 - Z^8)^(1/8), slope <= 2e-5,
    so |K| <= (|x_yy| + |x_zz|) / 2 ~ 7 (Y^6 + Z^6) / (2 L) <= 4.5e-4 / L; asserted |K| L <= 5e-4 plus the
    float32 bound. At the face centres (Y = Z = 0) K is 0 to round-off."""
    mn = (8.0, 8.0)
    L = np.float32(0.45).astype(np.float64)
    rng = np.random.default_rng(8)
    q = np.concatenate([np.zeros((6, 2)), rng.uniform(-0.2, 0.2, (60, 2))]) * L
    face = np.tile(np.arange(6), 11)
    p = np.zeros((len(q), 3))
    for row, f in enumerate(face):
        ax = f % 3
        p[row, ax] = L * (1.0 if f < 3 else -1.0)
        p[row, (ax + 1) % 3], p[row, (ax + 2) % 3] = q[row]
    abc = np.full_like(p, L)
    mnr = np.tile(mn, (len(p), 1))
    N, _ = np_gauge(p, abc, mnr)
    p = (p / N[:, None]).astype(np.float32).astype(np.float64)
    r = _run(device, _key(mn, variant), p, _unit(p), abc, mnr)
    g = np_grad(p, abc, mnr)
    _, Hs = np_hess(p, abc, mnr)
    tol = _curv_tol(mn, Hs, g, np.zeros(len(p)))
    _check("|K| on flat cube faces", np.abs(r["K"]) * L, 5e-4 + tol * L)
    _check("K at face centres", np.abs(r["K"][:6]), tol[:6])


@parametrize_cases
def test_support(case):
    """support(d), checked by what defines it: (1) N(s) = 1 (float64 gauge); the computed components carry
    relative errors <= C_ROUND k EPS32 and sum_i g_i s_i = N = 1 with g_i s_i >= 0, so |N(s) - 1| is below the
    same bound (rounding of d only moves s along the surface); (2) the outward normal at s is parallel to d:
    an error ds turns the normal by ||H(s)|| |ds| / |g(s)|, so angle <= bound (1 + ||H|| |s| / |g|);
    (3) d . s >= d . x for 40000 float64 surface samples, minus the bound times |s|; (4) ellipsoids: the
    closed form s = (a^2 d_x, b^2 d_y, c^2 d_z) / |(a d_x, b d_y, c d_z)|, relative error <= bound."""
    mn, _, ds, r = case
    s, d, abc, mnr = r["s"], ds["d"], ds["abc"], ds["mn"]
    tol = _rtol(mn)
    N, _ = np_gauge(s, abc, mnr)
    _check("N(support) = 1", np.abs(N - 1.0), tol)
    g = np_grad(s, abc, mnr)
    H, _ = np_hess(s, abc, mnr)
    ang = np.arctan2(np.linalg.norm(np.cross(g, d), axis=1), np.einsum("ni,ni->n", g, d))
    kappa = np.linalg.norm(H, ord=2, axis=(1, 2)) * np.linalg.norm(s, axis=1) / np.linalg.norm(g, axis=1)
    _check("angle(grad N(s), d)", ang, tol * (1.0 + kappa))
    sn = np.linalg.norm(s, axis=1)
    ds_ = np.einsum("ni,ni->n", d, s)
    for iset in range(len(SEMI_AXES)):
        rows = ds["set"] == iset
        x = _surface_samples(tuple(abc[rows][0]), mn)
        best = (d[rows] @ x.T).max(axis=1)
        _check(f"d.s >= max d.x (set {iset})", np.maximum(best - ds_[rows], 0.0), tol * sn[rows])
    if mn == (2.0, 2.0):
        e = abc * d
        sref = abc * e / np.linalg.norm(e, axis=1, keepdims=True)
        _check(
            "ellipsoid support closed form",
            np.linalg.norm(s - sref, axis=1),
            tol * np.linalg.norm(sref, axis=1),
        )


@pytest.mark.parametrize("mn", EXPONENTS, ids=[f"m{e[0]:g}_n{e[1]:g}" for e in EXPONENTS])
def test_specialised_matches_general(device, mn):
    """The specialised class (codegen-time exponents, repeated products, sqrt roots, ellipsoid shortcut) and
    the run-time general class (wp.pow throughout) evaluate the same functions: they must agree to the sum of
    their float32 bounds, i.e. twice the single-evaluation bound of each quantity."""
    ds = _dataset(mn)
    res = {}
    for variant in VARIANTS:
        key = (device, mn, variant)
        if key not in _RESULTS:
            _RESULTS[key] = _run(device, _key(mn, variant), ds["p"], ds["d"], ds["abc"], ds["mn"])
        res[variant] = _RESULTS[key]
    a, b = res["specialised"], res["general"]
    p, abc, mnr = ds["p"], ds["abc"], ds["mn"]
    N, S = np_gauge(p, abc, mnr)
    g = np_grad(p, abc, mnr)
    H, Hs = np_hess(p, abc, mnr)
    kimp = np_curvature_implicit(g, H)
    tol = 2.0 * _rtol(mn)
    _check("N", np.abs(a["N"] - b["N"]), tol * N)
    _check("F", np.abs(a["F"] - b["F"]), tol * S + 2.0 * EPS32 * np.abs(S - 1.0))
    _check("grad", np.linalg.norm(a["g"] - b["g"], axis=1), tol * np.linalg.norm(g, axis=1))
    _check("H", np.abs(a["H"] - b["H"]), 2.0 * _hess_tol(mn, Hs))
    _check("K", np.abs(a["K"] - b["K"]), 2.0 * _curv_tol(mn, Hs, g, kimp))
    _check("support", np.linalg.norm(a["s"] - b["s"], axis=1), tol * np.linalg.norm(a["s"], axis=1))
