# SPDX-License-Identifier: Apache-2.0
"""Superquadric geometry as pure ``@wp.func`` device code (body frame).

Surface (MFiX / Jin et al. form), semi-axes ``abc = (a, b, c)`` [m], exponents ``mn = (m, n)``:

    F(x) = ((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n - 1 = S(x) - 1

The solvers work with the *gauge* (Minkowski functional) ``N(x) = S(x)^(1/n)`` instead of ``F``: it has the
same level set ``N = 1`` (the surface), is positively homogeneous of degree one (so ``x / N(x)`` projects any
point radially onto the surface, exactly), and its gradient is of order ``1/a`` for every exponent, whereas
``grad F`` grows like ``n / a`` and ``F`` itself like ``r^n``. Mean curvature is a property of the level set,
so it is the same whichever implicit function is used.

Every function takes ``(p, abc, mn)`` so that call sites do not depend on specialisation. ``shape_funcs``
returns the set for one exponent class: the general one reads ``mn`` at run time; specialised ones
(``m == n``, integer exponents, the ellipsoid ``m == n == 2``) are fixed at code-generation time through the
closure constants and ignore ``mn``.

Precision: every function exists in float32 (the default; the arrays of the simulation are float32) and in
float64 (``precision="float64"``), generated from one source. The factories bind the scalar, vector and matrix
types of the precision as closure constants and every literal is written ``scalar(...)``: Warp's Python float
literals are float32 and mixing float32 with float64 is a type error. In float32 the constructors are identities,
so the float32 code computes exactly what a plain-literal version does.

(No ``from __future__ import annotations`` here: Warp resolves the argument annotations of a ``wp.func`` against
its globals and closure variables, and with postponed evaluation a closure type used only in annotations is not
a closure variable.)
"""

from dataclasses import dataclass
from typing import Any

import warp as wp

# Smallest value of the power sums; keeps 1/u and u^(k<0) finite at the axis points of the surface.
_TINY = 1.0e-30

PRECISIONS = ("float32", "float64")
"""Precisions the device code is generated in."""


@dataclass(frozen=True)
class Types:
    """The Warp scalar, vector, matrix and quaternion types of one precision (closure constants of the generated
    device code)."""

    name: str
    scalar: Any
    vec2: Any
    vec3: Any
    mat33: Any
    quat: Any


_TYPES = {
    "float32": Types("float32", wp.float32, wp.vec2, wp.vec3, wp.mat33, wp.quat),
    "float64": Types("float64", wp.float64, wp.vec2d, wp.vec3d, wp.mat33d, wp.quatd),
}


def precision_types(precision: str) -> Types:
    """The :class:`Types` of ``precision`` (``"float32"`` or ``"float64"``); ``ValueError`` otherwise."""
    if precision not in _TYPES:
        raise ValueError(f"precision must be one of {', '.join(map(repr, PRECISIONS))}, got {precision!r}")
    return _TYPES[precision]


def _make_mean_curvature(T: Types):
    scalar, vec3, mat33 = T.scalar, T.vec3, T.mat33

    @wp.func
    def mean_curvature(g: vec3, H: mat33) -> scalar:
        """Mean curvature of the level set through a point, from gradient ``g`` and Hessian ``H`` of any implicit
        function that increases outward: ``K = (g^T H g - |g|^2 tr H) / (2 |g|^3)`` [1/m]. Negative for a convex
        surface (a sphere of radius r gives ``-1/r``); the contact law uses ``|K|``."""
        g2 = wp.dot(g, g)
        gn = wp.sqrt(g2)
        tr = H[0, 0] + H[1, 1] + H[2, 2]
        return (wp.dot(g, H * g) - g2 * tr) / (scalar(2.0) * g2 * gn + scalar(1.0e-30))

    return mean_curvature


_MEAN_CURVATURE = {p: _make_mean_curvature(_TYPES[p]) for p in PRECISIONS}

mean_curvature = _MEAN_CURVATURE["float32"]
"""``mean_curvature(g: vec3, H: mat33) -> float`` in float32 (its docstring says what it computes);
``shape_funcs(..., precision).mean_curvature`` is the one of any precision."""


def _make_pow(p: float | None, T: Types):
    """``x -> x^p`` for ``x >= 0``: repeated products for small integer ``p`` (fixed at codegen), ``wp.pow``
    otherwise. ``p is None`` means the exponent is the run-time second argument."""
    scalar = T.scalar
    if p is None:

        @wp.func
        def powr(x: scalar, e: scalar) -> scalar:
            return wp.pow(x, e)

        return powr
    k = int(round(p))
    if abs(p - k) < 1e-12 and 0 <= k <= 12:
        if k == 0:

            @wp.func
            def pow0(x: scalar, e: scalar) -> scalar:
                return scalar(1.0)

            return pow0

        @wp.func
        def powi(x: scalar, e: scalar) -> scalar:
            r = x
            for _i in range(wp.static(k - 1)):
                r = r * x
            return r

        return powi
    pc = float(p)

    @wp.func
    def powc(x: scalar, e: scalar) -> scalar:
        return wp.pow(x, wp.static(scalar(pc)))

    return powc


def _make_root(n: float | None, T: Types):
    """``S -> S^(1/n)``: sqrt for n = 2, sqrt(sqrt) for n = 4, ``wp.pow`` otherwise."""
    scalar = T.scalar
    if n is not None and abs(n - 2.0) < 1e-12:

        @wp.func
        def root2(s: scalar, n_: scalar) -> scalar:
            return wp.sqrt(s)

        return root2
    if n is not None and abs(n - 4.0) < 1e-12:

        @wp.func
        def root4(s: scalar, n_: scalar) -> scalar:
            return wp.sqrt(wp.sqrt(s))

        return root4
    if n is None:

        @wp.func
        def rootr(s: scalar, n_: scalar) -> scalar:
            return wp.pow(s, scalar(1.0) / n_)

        return rootr
    inv = 1.0 / float(n)

    @wp.func
    def rootc(s: scalar, n_: scalar) -> scalar:
        return wp.pow(s, wp.static(scalar(inv)))

    return rootc


@dataclass(frozen=True)
class ShapeFuncs:
    """Device functions for one exponent class and precision. ``key`` names the class (for logs and
    benchmarks); ``types`` holds the precision's Warp types, in which every function takes and returns its
    values."""

    key: str
    shape_F: Any
    gauge: Any
    gauge_grad: Any
    gauge_hess: Any
    support: Any
    mean_curvature: Any
    types: Types


_CACHE: dict[tuple, ShapeFuncs] = {}


def shape_funcs(exponents: tuple[float, float] | None = None, precision: str = "float32") -> ShapeFuncs:
    """Return the device functions for superquadrics with exponents ``(m, n)`` fixed at codegen time, or, with
    ``None``, for exponents read per particle at run time, in ``precision`` (``"float32"``, the default, or
    ``"float64"``). Results are cached, so kernels built from the same class share one set of functions (one
    compile)."""
    T = precision_types(precision)
    key = None if exponents is None else (float(exponents[0]), float(exponents[1]))
    if (key, precision) in _CACHE:
        return _CACHE[key, precision]
    if key is None:
        funcs = _build(None, None, equal=False, name="general", types=T)
    else:
        m, n = key
        if m < 2.0 or n < 2.0:
            raise ValueError(f"superquadric exponents must be >= 2, got m={m}, n={n}")
        eq = abs(m - n) < 1e-12
        name = f"m{m:g}_n{n:g}"
        funcs = _build(m, n, equal=eq, name=name, types=T)
    _CACHE[key, precision] = funcs
    return funcs


def _build(m: float | None, n: float | None, equal: bool, name: str, types: Types) -> ShapeFuncs:
    # Powers needed: X^m, X^(m-1), X^(m-2) (and the same for n), the root S^(1/n), and for the support
    # function the dual exponents m' = m/(m-1), n' = n/(n-1).
    scalar, vec2, vec3, mat33 = types.scalar, types.vec2, types.vec3, types.mat33
    pm2 = _make_pow(None if m is None else m - 2.0, types)
    pn2 = _make_pow(None if n is None else n - 2.0, types)
    root = _make_root(n, types)
    mq = None if m is None else m / (m - 1.0)
    nq = None if n is None else n / (n - 1.0)
    pmq1 = _make_pow(None if mq is None else mq - 1.0, types)
    pnq1 = _make_pow(None if nq is None else nq - 1.0, types)
    pmq = _make_pow(mq, types)
    pnq = _make_pow(nq, types)
    ellipsoid = equal and m is not None and abs(m - 2.0) < 1e-12
    general = m is None
    EQUAL = bool(equal)
    ELLIPSOID = bool(ellipsoid)
    GENERAL = bool(general)

    @wp.func
    def _powsum(p: vec3, abc: vec3, mn: vec2):
        # X, Y, Z, their (m-2)/(n-2) powers, u = X^m + Y^m, w = u^(n/m), S = w + Z^n
        X = wp.abs(p[0]) / abc[0]
        Y = wp.abs(p[1]) / abc[1]
        Z = wp.abs(p[2]) / abc[2]
        me = mn[0]
        ne = mn[1]
        if wp.static(GENERAL):
            # run-time class: m == n is not known, use the nested form throughout
            Xm2 = pm2(X, me - scalar(2.0))
            Ym2 = pm2(Y, me - scalar(2.0))
            Zn2 = pn2(Z, ne - scalar(2.0))
            u = wp.max(Xm2 * X * X + Ym2 * Y * Y, scalar(_TINY))
            w = wp.pow(u, ne / me)
        else:
            Xm2 = pm2(X, me)
            Ym2 = pm2(Y, me)
            Zn2 = pn2(Z, ne)
            u = wp.max(Xm2 * X * X + Ym2 * Y * Y, scalar(_TINY))
            if wp.static(EQUAL):
                w = u
            else:
                w = wp.pow(u, wp.static(scalar(1.0 if n is None or m is None else n / m)))
        S = wp.max(w + Zn2 * Z * Z, scalar(_TINY))
        return X, Y, Z, Xm2, Ym2, Zn2, u, w, S

    @wp.func
    def shape_F(p: vec3, abc: vec3, mn: vec2) -> scalar:
        """Inside-outside function F = S - 1 (negative inside, zero on the surface)."""
        X, Y, Z, Xm2, Ym2, Zn2, u, w, S = _powsum(p, abc, mn)
        return S - scalar(1.0)

    @wp.func
    def gauge(p: vec3, abc: vec3, mn: vec2) -> scalar:
        """Gauge N = S^(1/n): N < 1 inside, N = 1 on the surface, N(t p) = t N(p) for t > 0."""
        if wp.static(ELLIPSOID):
            q = wp.cw_div(p, abc)
            return wp.length(q)
        X, Y, Z, Xm2, Ym2, Zn2, u, w, S = _powsum(p, abc, mn)
        return root(S, mn[1])

    @wp.func
    def _grad_S(p: vec3, abc: vec3, mn: vec2):
        X, Y, Z, Xm2, Ym2, Zn2, u, w, S = _powsum(p, abc, mn)
        me = mn[0]
        ne = mn[1]
        if wp.static(not GENERAL):
            me = wp.static(scalar(0.0 if m is None else m))
            ne = wp.static(scalar(0.0 if n is None else n))
        sx = wp.sign(p[0])
        sy = wp.sign(p[1])
        sz = wp.sign(p[2])
        wu = w / u  # u^(n/m - 1)
        gx = ne * wu * Xm2 * X * sx / abc[0]
        gy = ne * wu * Ym2 * Y * sy / abc[1]
        gz = ne * Zn2 * Z * sz / abc[2]
        return vec3(gx, gy, gz), X, Y, Z, Xm2, Ym2, Zn2, u, w, S, me, ne

    @wp.func
    def gauge_grad(p: vec3, abc: vec3, mn: vec2):
        """Gauge N and its gradient (body frame) [1/m]."""
        if wp.static(ELLIPSOID):
            q = wp.cw_div(p, abc)
            Nn = wp.max(wp.length(q), scalar(_TINY))
            g = wp.cw_div(q, abc) / Nn
            return Nn, g
        gS, X, Y, Z, Xm2, Ym2, Zn2, u, w, S, me, ne = _grad_S(p, abc, mn)
        Nn = root(S, mn[1])
        return Nn, gS * (Nn / (ne * S))

    @wp.func
    def gauge_hess(p: vec3, abc: vec3, mn: vec2):
        """Gauge N, gradient [1/m] and Hessian [1/m^2] (body frame)."""
        if wp.static(ELLIPSOID):
            q = wp.cw_div(p, abc)
            Nn = wp.max(wp.length(q), scalar(_TINY))
            g = wp.cw_div(q, abc) / Nn
            z0 = scalar(0.0)
            D = mat33(
                scalar(1.0) / (abc[0] * abc[0]),
                z0,
                z0,
                z0,
                scalar(1.0) / (abc[1] * abc[1]),
                z0,
                z0,
                z0,
                scalar(1.0) / (abc[2] * abc[2]),
            )
            Hh = (D - wp.outer(g, g)) / Nn
            return Nn, g, Hh
        gS, X, Y, Z, Xm2, Ym2, Zn2, u, w, S, me, ne = _grad_S(p, abc, mn)
        wu = w / u
        # Hessian of S: d2S/dx2 = n/a^2 [(n-m) u^(n/m-2) X^(2m-2) + (m-1) u^(n/m-1) X^(m-2)], cross xy term
        # n (n-m) u^(n/m-2) X^(m-1) Y^(m-1) sx sy / (a b), d2S/dz2 = n (n-1) Z^(n-2) / c^2.
        # X^(m-1) / u (<= 1/X) first: wu / u = u^(n/m-2) overflows float32 near the c axis when n < m (u is
        # clamped at _TINY: 1e45 for n/m = 1/2), and inf * 0 gave a NaN Hessian on the axis.
        xu = (Xm2 * X) / u
        yu = (Ym2 * Y) / u
        hxx = ne * ((ne - me) * wu * xu * (Xm2 * X) + (me - scalar(1.0)) * wu * Xm2) / (abc[0] * abc[0])
        hyy = ne * ((ne - me) * wu * yu * (Ym2 * Y) + (me - scalar(1.0)) * wu * Ym2) / (abc[1] * abc[1])
        hzz = ne * (ne - scalar(1.0)) * Zn2 / (abc[2] * abc[2])
        hxy = scalar(0.0)
        if wp.static(not EQUAL):
            hxy = ne * (ne - me) * wu * xu * (Ym2 * Y) * wp.sign(p[0]) * wp.sign(p[1]) / (abc[0] * abc[1])
        z0 = scalar(0.0)
        HS = mat33(hxx, hxy, z0, hxy, hyy, z0, z0, z0, hzz)
        Nn = root(S, mn[1])
        # N = S^(1/n): grad N = N/(n S) grad S;  H_N = N/(n S) [H_S + (1/n - 1) grad S grad S^T / S]
        f = Nn / (ne * S)
        g = gS * f
        Hh = (HS + wp.outer(gS, gS) * ((scalar(1.0) / ne - scalar(1.0)) / S)) * f
        return Nn, g, Hh

    @wp.func
    def support(d: vec3, abc: vec3, mn: vec2) -> vec3:
        """Surface point maximising d . x (body frame, |d| = 1) [m]: the gradient of the dual gauge
        h(d) = ((|a d_x|^m' + |b d_y|^m')^(n'/m') + |c d_z|^n')^(1/n'), m' = m/(m-1), n' = n/(n-1)."""
        if wp.static(ELLIPSOID):
            e = wp.cw_mul(abc, d)
            h = wp.max(wp.length(e), scalar(_TINY))
            return wp.cw_mul(abc, e) / h
        P = wp.abs(abc[0] * d[0])
        Q = wp.abs(abc[1] * d[1])
        R = wp.abs(abc[2] * d[2])
        me = mn[0]
        ne = mn[1]
        mq_ = me / (me - scalar(1.0))
        nq_ = ne / (ne - scalar(1.0))
        Pq1 = pmq1(P, mq_ - scalar(1.0))
        Qq1 = pmq1(Q, mq_ - scalar(1.0))
        Rq1 = pnq1(R, nq_ - scalar(1.0))
        v = wp.max(pmq(P, mq_) + pmq(Q, mq_), scalar(_TINY))
        if wp.static(GENERAL):
            vv = wp.pow(v, nq_ / mq_)
        elif wp.static(EQUAL):
            vv = v
        else:
            vv = wp.pow(v, wp.static(scalar(1.0 if mq is None or nq is None else nq / mq)))
        T = wp.max(vv + pnq(R, nq_), scalar(_TINY))
        # h = T^(1/n'); dh/dd_x = T^(1/n' - 1) v^(n'/m' - 1) P^(m'-1) a sign(d_x)
        if wp.static(GENERAL):
            hT = wp.pow(T, scalar(1.0) / nq_ - scalar(1.0))
        else:
            hT = wp.pow(T, wp.static(scalar(0.0 if nq is None else 1.0 / nq - 1.0)))
        vr = vv / v
        x = hT * vr * Pq1 * abc[0] * wp.sign(d[0])
        y = hT * vr * Qq1 * abc[1] * wp.sign(d[1])
        z = hT * Rq1 * abc[2] * wp.sign(d[2])
        return vec3(x, y, z)

    return ShapeFuncs(
        key=name,
        shape_F=shape_F,
        gauge=gauge,
        gauge_grad=gauge_grad,
        gauge_hess=gauge_hess,
        support=support,
        mean_curvature=_MEAN_CURVATURE[types.name],
        types=types,
    )


def exponent_class(exponents) -> tuple[float, float] | None:
    """The specialisation key for a set of per-particle exponents (an (N, 2) array-like): their common
    ``(m, n)`` when all particles share it, else ``None`` (the run-time general class)."""
    import numpy as np

    e = np.asarray(exponents, dtype=np.float64).reshape(-1, 2)
    if len(e) == 0:
        return None
    if np.all(e == e[0]):
        return (float(e[0, 0]), float(e[0, 1]))
    return None


__all__ = [
    "PRECISIONS",
    "ShapeFuncs",
    "Types",
    "shape_funcs",
    "mean_curvature",
    "precision_types",
    "exponent_class",
]


# ------------------------------------------------------------------------------------------------------------
# Host query: support points through the device ``support`` function (so host code never re-implements it).

_SUPPORT_KERNEL: dict[str, Any] = {}


def _support_points_kernel():
    """The kernel behind :func:`support_points`, built on first use (``import sqwarp.kernels.superquadric``
    creates no kernels). It uses the run-time general exponent class, so one compile serves every shape."""
    if "k" not in _SUPPORT_KERNEL:
        support_general = shape_funcs(None).support

        @wp.kernel(enable_backward=False)
        def support_points_kernel(
            dirs: wp.array(dtype=wp.vec3),
            abc: wp.vec3,
            mn: wp.vec2,
            # outputs
            points: wp.array(dtype=wp.vec3),
        ):
            i = wp.tid()
            points[i] = support_general(dirs[i], abc, mn)

        _SUPPORT_KERNEL["k"] = support_points_kernel
    return _SUPPORT_KERNEL["k"]


def support_points(dirs: Any, abc: tuple[float, float, float], mn: tuple[float, float], device: str) -> Any:
    """Support points of one superquadric for many body-frame directions, evaluated by the device ``support``
    function of the general exponent class (float32).

    Args:
        dirs: Unit directions in the body frame, array-like of shape (K, 3) (normalised by the caller).
        abc: Semi-axes (a, b, c) [m].
        mn: Exponents (m, n).
        device: Warp device to run on (:meth:`sqwarp.shapes.Superquadric.support` passes
            ``sqwarp.geometry.host_query_device()``, the CPU where Warp can compile for it: a host-side query).

    Returns:
        ``numpy.ndarray`` of shape (K, 3), float64 (values carry float32 precision): the surface points [m]
        maximising ``d . x``, body frame.
    """
    import numpy as np

    d = np.ascontiguousarray(np.asarray(dirs, dtype=np.float32).reshape(-1, 3))
    k = len(d)
    if k == 0:
        return np.zeros((0, 3), np.float64)
    kernel = _support_points_kernel()
    d_wp = wp.array(d, dtype=wp.vec3, device=device)
    out = wp.empty(k, dtype=wp.vec3, device=device)
    wp.launch(
        kernel,
        dim=k,
        inputs=[d_wp, wp.vec3(*(float(v) for v in abc)), wp.vec2(*(float(v) for v in mn))],
        outputs=[out],
        device=device,
    )
    return out.numpy().astype(np.float64)
