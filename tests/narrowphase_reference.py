# SPDX-License-Identifier: Apache-2.0
"""Independent float64 numpy reference ("oracle") for superquadric-superquadric contact geometry.

Deepest-point definition (body frame of a particle with semi-axes ``(a, b, c)`` [m] and exponents ``(m, n)``):

    S(x) = ((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n,    gauge N(x) = S(x)^(1/n)   (N = 1 on the surface)

For particles A and B, ``p_A`` is the point of A's surface that minimises ``N_B`` (the point of A deepest
inside B), ``p_B`` the point of B's surface that minimises ``N_A``. The pair is in contact iff
``N_B(p_A) < 1``. With ``n_A``, ``n_B`` the outward unit normals at ``p_A``, ``p_B``, the contact normal is
``n = normalize(n_A - n_B)`` (from A towards B) and the overlap is ``delta = (p_A - p_B) . n`` [m].

The Warp narrow phase solves the stationarity (Lagrange) conditions of this problem by Newton iterations. This
module deliberately does *not*: it finds the minimiser by

1. dense sampling of A's surface: a ``g x g`` grid on each face of the unit cube, scaled by ``(a, b, c)`` and
   projected radially onto the surface, ``y -> y / N_A(y)`` (exact, since N is positively homogeneous of
   degree one). Unlike the signed-power (eta, omega) parametrisation (``surface_points``), whose samples crowd
   at the edges and leave the faces nearly empty for large exponents (for n = 8, |z| = c/2 already at
   eta = 0.06 rad), this grid covers faces, edges and corners of every class with spacing <= 2 max(a,b,c)/g;
2. a pattern (compass) search around the best sample: a 5 x 5 grid of offsets ``h (i t1 + j t2)``,
   ``i, j in -2..2``, in the tangent plane of A at the current point, each projected radially onto the
   surface (a parametrisation-free search on the surface itself). The best node becomes the new centre;
   the step halves when it is interior (|i|, |j| <= 1) and doubles (capped) when it is on the rim, so the
   search both walks and zooms. Moves need a decrease beyond round-off; the search stops when the whole
   stencil is within round-off of its centre (h ~ sqrt(eps) of the size for a quadratic objective);
3. a polish by model-based descent: the gradient (fourth-order central differences, +-h and +-2h,
   ``h = 3e-5 max(a,b,c)``) and Hessian (second order) of the objective in the same tangent coordinates are
   estimated from a 13-point stencil of *values*, and the model's minimiser is tried with a short line
   search, repeated until the step is below round-off. Comparisons of values alone resolve the minimiser
   only to ~sqrt(eps) ~ 1e-8 (the objective is quadratic there) and the compass search can stall in the
   narrow curved valleys of blocky particles (an edge lying along a face); the model resolves the point to
   ~eps/h ~ 1e-11 relative (truncation O(h^4) is smaller) and walks along such valleys.

The minimum over a convex body of the convex function N_B is unique when B's centre lies outside A, but
N_B restricted to A's *surface* can also have local minima on A's far side; these have much larger values
than the near-side minimum, so the global sampling stage selects the right basin.

Accuracy (float64, measured on ~30,000 random pairs of the 12 classes aspect {1/3, 1, 3} x blockiness
{2, 3, 5, 8}, also mixed, rescaled, deeply overlapping and separated): deepest points agree with a 2.5x denser
global grid to ~3e-10 of the particle size, normals to ~2e-11, overlaps to ~5e-12, and the independent
stationarity condition (n_A antiparallel to grad N_B at p_A) holds to ~1e-9 rad (typically 1e-11).
Degenerate contacts are resolved only as far as values allow: on flat face-to-face contacts of blocky
particles the objective is almost constant over the face, so the point is ill-determined there, but the
overlap and normal are not (their errors are of order (position error / a)^(m-1)). Cost: ~0.2 ms per deepest
point on one CPU core (about 5 s for ``contact_geometry`` on 12 x 1000 pairs and 17 s for generating them
with ``random_overlapping_pairs``, on 2 shared cores).

Arrays are batched over K pairs: positions ``(K, 3)``, quaternions ``(K, 4)`` in (x, y, z, w) order,
body-to-world; ``abc`` ``(K, 3)`` or ``(3,)``, ``mn`` ``(K, 2)`` or ``(2,)``; everything float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Floor of the power sums: keeps u^(k<0) finite at axis points, where the factor multiplying it is zero.
_TINY = 1.0e-300
# Default number of samples per cube face edge for the global stage (6 g^2 samples); see module docstring.
DEFAULT_GRID = 16
# Pattern-search stop step and polish stencil spacing, in units of max(a, b, c).
_H_MIN = 1.0e-9
_H_FIT = 3.0e-5
# Pairs per chunk of the global sampling stage (bounds memory at ~chunk * 6 g^2 doubles per array).
_GLOBAL_CHUNK_POINTS = 65536
_BATCH_CHUNK = 2048

_EPS = np.finfo(np.float64).eps
# Round-off of one objective evaluation S_B, in units of eps |S_B| per unit of B's larger exponent: the
# coordinates in B's frame carry a few ulp of the transform and the power sum amplifies their relative error
# by the exponent (measured spread of re-evaluations at one point: 5 eps for n = 2, 60 eps for n = 8).
_NOISE_PER_EXPONENT = 8.0


# ------------------------------------------------------------------------------------------------------------
# Elementary powers, chosen per batch: repeated products / square roots where the exponent is a small integer
# (or a power of two for roots) uniform over the batch, np.power otherwise. Exponents of one shape class are
# uniform, so tests hit the fast paths.


def _uniform(e: np.ndarray) -> float | None:
    e = np.asarray(e, dtype=np.float64)
    e0 = float(e.flat[0])
    return e0 if np.all(e == e0) else None


def _ipow(x: np.ndarray, k: int) -> np.ndarray:
    if k == 0:
        return np.ones_like(x)
    result = None
    base = x
    while k:
        if k & 1:
            result = base if result is None else result * base
        k >>= 1
        if k:
            base = base * base
    return result


def _pow(x: np.ndarray, e: np.ndarray | float) -> np.ndarray:
    """``x^e`` for ``x >= 0``."""
    e0 = _uniform(e)
    if e0 is not None:
        k = round(e0)
        if k == e0 and 0 <= k <= 16:
            return _ipow(x, k)
        if e0 == 0.5:
            return np.sqrt(x)
        return np.power(x, e0)
    return np.power(x, e)


def _root(s: np.ndarray, n: np.ndarray | float) -> np.ndarray:
    """``s^(1/n)`` for ``s >= 0``."""
    n0 = _uniform(n)
    if n0 is not None:
        k = round(n0)
        if k == n0 and k >= 1 and (k & (k - 1)) == 0:
            r = s
            while k > 1:
                r = np.sqrt(r)
                k >>= 1
            return r
        if n0 == 3.0:
            return np.cbrt(s)
        return np.power(s, 1.0 / n0)
    return np.power(s, 1.0 / n)


class _Shape:
    """Gauge of one or a batch of superquadrics, component-wise. ``a, b, c, m, n`` broadcast against the point
    component arrays (e.g. ``(K, 1)`` against ``(K, P)``)."""

    def __init__(self, a, b, c, m, n):
        self.a, self.b, self.c = a, b, c
        self.m, self.n = m, n
        self.equal = bool(np.all(m == n))
        self.ratio = n / m  # exponent of the (x, y) power sum

    def S(self, x, y, z):
        X, Y, Z = np.abs(x) / self.a, np.abs(y) / self.b, np.abs(z) / self.c
        if self.equal:
            return _pow(X, self.n) + _pow(Y, self.n) + _pow(Z, self.n)
        return _pow(_pow(X, self.m) + _pow(Y, self.m), self.ratio) + _pow(Z, self.n)

    def N(self, x, y, z):
        return _root(self.S(x, y, z), self.n)

    def grad(self, x, y, z):
        """Analytic gradient of N: ``grad N = (N / S) (u^(n/m-1) X^(m-1) sgn(x)/a, ..., Z^(n-1) sgn(z)/c)``,
        ``u = X^m + Y^m`` (from ``grad N = N/(n S) grad S``)."""
        X, Y, Z = np.abs(x) / self.a, np.abs(y) / self.b, np.abs(z) / self.c
        if self.equal:
            Xm1, Ym1, Zn1 = _pow(X, self.n - 1.0), _pow(Y, self.n - 1.0), _pow(Z, self.n - 1.0)
            S = Xm1 * X + Ym1 * Y + Zn1 * Z
            fxy = 1.0
        else:
            Xm1, Ym1, Zn1 = _pow(X, self.m - 1.0), _pow(Y, self.m - 1.0), _pow(Z, self.n - 1.0)
            u = np.maximum(Xm1 * X + Ym1 * Y, _TINY)
            fxy = _pow(u, self.ratio - 1.0)
            S = fxy * u + Zn1 * Z
        S = np.maximum(S, _TINY)
        w = _root(S, self.n) / S
        gx = w * fxy * Xm1 * np.sign(x) / self.a
        gy = w * fxy * Ym1 * np.sign(y) / self.b
        gz = w * Zn1 * np.sign(z) / self.c
        return gx, gy, gz


def _shape_for_points(p: np.ndarray, abc, mn) -> _Shape:
    lead = p.shape[:-1]
    abc = np.broadcast_to(np.asarray(abc, dtype=np.float64), lead + (3,))
    mn = np.broadcast_to(np.asarray(mn, dtype=np.float64), lead + (2,))
    return _Shape(abc[..., 0], abc[..., 1], abc[..., 2], mn[..., 0], mn[..., 1])


# ------------------------------------------------------------------------------------------------------------
# Public geometry helpers


def gauge(p_body: np.ndarray, abc: np.ndarray, mn: np.ndarray) -> np.ndarray:
    """Gauge ``N(p) = S(p)^(1/n)`` of a superquadric (< 1 inside, 1 on the surface, degree-1 homogeneous).

    Args:
        p_body: points in the body frame [m], shape ``(..., 3)``, float64.
        abc: semi-axes ``(a, b, c)`` [m], shape broadcastable to ``(..., 3)``.
        mn: exponents ``(m, n)``, shape broadcastable to ``(..., 2)``.

    Returns:
        ``N`` [-], shape ``(...)``, float64.
    """
    p = np.asarray(p_body, dtype=np.float64)
    return _shape_for_points(p, abc, mn).N(p[..., 0], p[..., 1], p[..., 2])


def gauge_grad(p_body: np.ndarray, abc: np.ndarray, mn: np.ndarray) -> np.ndarray:
    """Analytic gradient of the gauge in the body frame [1/m], shape ``(..., 3)``, float64 (arguments as for
    ``gauge``). On the surface it is the outward normal scaled by ``1 / (p . normal)`` (Euler's relation
    ``p . grad N = N``)."""
    p = np.asarray(p_body, dtype=np.float64)
    g = _shape_for_points(p, abc, mn).grad(p[..., 0], p[..., 1], p[..., 2])
    return np.stack(g, axis=-1)


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """Body-to-world rotation matrices of quaternions ``q = (x, y, z, w)`` (normalised here), shape
    ``(..., 4)`` -> ``(..., 3, 3)``, float64."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[..., 0, 1] = 2.0 * (x * y - z * w)
    R[..., 0, 2] = 2.0 * (x * z + y * w)
    R[..., 1, 0] = 2.0 * (x * y + z * w)
    R[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[..., 1, 2] = 2.0 * (y * z - x * w)
    R[..., 2, 0] = 2.0 * (x * z - y * w)
    R[..., 2, 1] = 2.0 * (y * z + x * w)
    R[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R


def surface_points(abc: np.ndarray, mn: np.ndarray, eta: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Signed-power parametrisation of the surface (body frame) [m], shape ``broadcast(eta, omega) + (3,)``.

    ``x = a sp(cos eta, 2/n) sp(cos omega, 2/m)``, ``y = b sp(cos eta, 2/n) sp(sin omega, 2/m)``,
    ``z = c sp(sin eta, 2/n)`` with ``sp(t, e) = sgn(t) |t|^e``; ``eta`` in [-pi/2, pi/2], ``omega`` in
    [-pi, pi). ``abc`` ``(..., 3)`` and ``mn`` ``(..., 2)`` broadcast against ``eta`` and ``omega``.
    """
    abc = np.asarray(abc, dtype=np.float64)
    mn = np.asarray(mn, dtype=np.float64)
    eta = np.asarray(eta, dtype=np.float64)
    omega = np.asarray(omega, dtype=np.float64)
    m, n = mn[..., 0], mn[..., 1]

    def sp(t, e):
        return np.sign(t) * np.abs(t) ** e

    ce = sp(np.cos(eta), 2.0 / n)
    x = abc[..., 0] * ce * sp(np.cos(omega), 2.0 / m)
    y = abc[..., 1] * ce * sp(np.sin(omega), 2.0 / m)
    z = abc[..., 2] * sp(np.sin(eta), 2.0 / n) * np.ones_like(ce)
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def random_quaternions(rng: np.random.Generator, K: int) -> np.ndarray:
    """``K`` uniformly distributed unit quaternions (Shoemake's method), (x, y, z, w), shape ``(K, 4)``."""
    u1, u2, u3 = rng.random((3, K))
    s1, s2 = np.sqrt(1.0 - u1), np.sqrt(u1)
    return np.stack(
        [
            s1 * np.sin(2 * np.pi * u2),
            s1 * np.cos(2 * np.pi * u2),
            s2 * np.sin(2 * np.pi * u3),
            s2 * np.cos(2 * np.pi * u3),
        ],
        axis=-1,
    )


def from_aspect(aspect: float, blockiness: float, d_eq: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Semi-axes and exponents of the superquadric ``a = b``, ``c = aspect * a``, ``m = n = blockiness``
    whose volume equals that of a sphere of diameter ``d_eq`` [m]: ``a = (pi d^3 / (48 A k(B)))^(1/3)`` with
    ``k(B) = Gamma(1 + 1/B)^3 / Gamma(1 + 3/B)`` (volume ``8 a b c k(B)``).

    Returns:
        ``abc`` ``(3,)`` [m] and ``mn`` ``(2,)``, float64.
    """
    k = math.gamma(1.0 + 1.0 / blockiness) ** 3 / math.gamma(1.0 + 3.0 / blockiness)
    a = (math.pi * d_eq**3 / (48.0 * aspect * k)) ** (1.0 / 3.0)
    return np.array([a, a, aspect * a]), np.array([float(blockiness), float(blockiness)])


# ------------------------------------------------------------------------------------------------------------
# Deepest point


@dataclass(frozen=True)
class Body:
    """A batch of K posed superquadrics: centres ``x`` ``(K, 3)`` [m], quaternions ``q`` ``(K, 4)``
    (x, y, z, w, body-to-world), semi-axes ``abc`` ``(K, 3)`` [m], exponents ``mn`` ``(K, 2)``; float64."""

    x: np.ndarray
    q: np.ndarray
    abc: np.ndarray
    mn: np.ndarray

    @staticmethod
    def make(x, q, abc, mn, K: int | None = None) -> Body:
        """Broadcast and convert the arguments to a ``Body`` of float64 ``(K, .)`` arrays (``K`` defaults to
        the largest leading dimension)."""
        args = [np.atleast_2d(np.asarray(v, dtype=np.float64)) for v in (x, q, abc, mn)]
        K = max(v.shape[0] for v in args) if K is None else K
        return Body(*(np.ascontiguousarray(np.broadcast_to(v, (K, v.shape[1]))) for v in args))

    def take(self, sl) -> Body:
        return Body(self.x[sl], self.q[sl], self.abc[sl], self.mn[sl])


_CUBE_CACHE: dict[int, np.ndarray] = {}


def _cube_grid(g: int) -> np.ndarray:
    """Cell centres of a ``g x g`` grid on each face of the cube [-1, 1]^3, shape ``(6 g^2, 3)``."""
    if g not in _CUBE_CACHE:
        s = (np.arange(g) + 0.5) * (2.0 / g) - 1.0
        u, v = (arr.ravel() for arr in np.meshgrid(s, s, indexing="ij"))
        one = np.ones_like(u)
        faces = []
        for axis in range(3):
            for sign in (-1.0, 1.0):
                f = np.empty((u.size, 3))
                f[:, axis] = sign * one
                f[:, (axis + 1) % 3] = u
                f[:, (axis + 2) % 3] = v
                faces.append(f)
        _CUBE_CACHE[g] = np.concatenate(faces)
    return _CUBE_CACHE[g]


class _Problem:
    """min over A's surface of S_B, A's body frame. Holds the batch's shapes and the A-to-B-body transform."""

    def __init__(self, A: Body, B: Body):
        col = np.s_[:, None]
        self.sA = _Shape(A.abc[:, 0][col], A.abc[:, 1][col], A.abc[:, 2][col], A.mn[:, 0][col], A.mn[:, 1][col])
        self.sB = _Shape(B.abc[:, 0][col], B.abc[:, 1][col], B.abc[:, 2][col], B.mn[:, 0][col], B.mn[:, 1][col])
        RA, RB = rotation_matrix(A.q), rotation_matrix(B.q)
        self.RA = RA
        M = np.einsum("kji,kjl->kil", RB, RA)  # R_B^T R_A
        o = np.einsum("kji,kj->ki", RB, A.x - B.x)  # R_B^T (x_A - x_B)
        self.M = [[M[:, i, j][col] for j in range(3)] for i in range(3)]
        self.o = [o[:, i][col] for i in range(3)]
        self.L = A.abc.max(axis=1)
        self.noise = _NOISE_PER_EXPONENT * _EPS * B.mn.max(axis=1)

    def project(self, x, y, z):
        """Radial projection onto A's surface (exact: N_A is degree-1 homogeneous)."""
        N = self.sA.N(x, y, z)
        return x / N, y / N, z / N

    def objective(self, x, y, z):
        M, o = self.M, self.o
        zx = M[0][0] * x + M[0][1] * y + M[0][2] * z + o[0]
        zy = M[1][0] * x + M[1][1] * y + M[1][2] * z + o[1]
        zz = M[2][0] * x + M[2][1] * y + M[2][2] * z + o[2]
        return self.sB.S(zx, zy, zz)

    def take(self, idx) -> _Problem:
        new = object.__new__(_Problem)
        sa, sb = self.sA, self.sB
        new.sA = _Shape(sa.a[idx], sa.b[idx], sa.c[idx], sa.m[idx], sa.n[idx])
        new.sB = _Shape(sb.a[idx], sb.b[idx], sb.c[idx], sb.m[idx], sb.n[idx])
        new.RA = self.RA[idx]
        new.M = [[self.M[i][j][idx] for j in range(3)] for i in range(3)]
        new.o = [self.o[i][idx] for i in range(3)]
        new.L = self.L[idx]
        new.noise = self.noise[idx]
        return new


def _tangent_frame(prob: _Problem, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangent vectors of A's surface at body-frame points ``p`` ``(K, 3)``."""
    g = np.stack(prob.sA.grad(p[:, 0:1], p[:, 1:2], p[:, 2:3]), axis=-1)[:, 0, :]
    nrm = g / np.linalg.norm(g, axis=1, keepdims=True)
    # Helper axis least aligned with the normal, so the cross product is well conditioned.
    e = np.zeros_like(nrm)
    e[np.arange(len(nrm)), np.argmin(np.abs(nrm), axis=1)] = 1.0
    t1 = np.cross(nrm, e)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(nrm, t1)
    return t1, t2


def _evaluate_offsets(prob, p, t1, t2, h, oi, oj):
    """Project ``p + h (oi t1 + oj t2)`` onto A's surface and evaluate the objective; returns points
    ``(3 arrays (K, P))`` and values ``(K, P)``."""
    hi = h[:, None] * oi[None, :]
    hj = h[:, None] * oj[None, :]
    x = p[:, 0:1] + hi * t1[:, 0:1] + hj * t2[:, 0:1]
    y = p[:, 1:2] + hi * t1[:, 1:2] + hj * t2[:, 1:2]
    z = p[:, 2:3] + hi * t1[:, 2:3] + hj * t2[:, 2:3]
    x, y, z = prob.project(x, y, z)
    return (x, y, z), prob.objective(x, y, z)


_PI, _PJ = (arr.ravel().astype(np.float64) for arr in np.meshgrid(np.arange(-2, 3), np.arange(-2, 3), indexing="ij"))
_PINTERIOR = (np.abs(_PI) <= 1) & (np.abs(_PJ) <= 1)
# Polish stencil: centre, (+-1, 0), (+-2, 0), (0, +-1), (0, +-2), then the diagonals (1, 1), (1, -1),
# (-1, 1), (-1, -1).
_QI = np.array([0, 1, -1, 2, -2, 0, 0, 0, 0, 1, 1, -1, -1], dtype=np.float64)
_QJ = np.array([0, 0, 0, 0, 0, 1, -1, 2, -2, 1, -1, 1, -1], dtype=np.float64)
# Line-search fractions of the polish step.
_LS = np.array([1.0, 0.5, 0.25, 0.125])


def _global_stage(prob: _Problem, grid: int) -> tuple[np.ndarray, np.ndarray]:
    U = _cube_grid(grid)
    K = len(prob.L)
    chunk = max(1, _GLOBAL_CHUNK_POINTS // len(U))
    p = np.empty((K, 3))
    f = np.empty(K)
    for s in range(0, K, chunk):
        sl = np.s_[s : s + chunk]
        sub = prob.take(sl)
        x, y, z = sub.project(sub.sA.a * U[None, :, 0], sub.sA.b * U[None, :, 1], sub.sA.c * U[None, :, 2])
        val = sub.objective(x, y, z)
        k = np.argmin(val, axis=1)
        r = np.arange(len(k))
        p[sl] = np.stack([x[r, k], y[r, k], z[r, k]], axis=1)
        f[sl] = val[r, k]
    return p, f


def _pattern_search(prob, p, f, h, max_rounds):
    """Compass search on the surface (see module docstring); vectorised, finished pairs drop out.

    Moves need a decrease beyond round-off (``8 max(m_B, n_B) eps |f|``), so the search does not random-walk
    on noise; a pair is finished when its whole stencil is within round-off of the centre (the resolution
    limit of value comparisons: h ~ sqrt(eps) of the size where the objective is quadratic, larger where it
    is flat) or when ``h`` falls below ``1e-9 max(a, b, c)``."""
    h_min = _H_MIN * prob.L
    h_max = 4.0 * h
    active = np.arange(len(p))
    for _ in range(max_rounds):
        if active.size == 0:
            break
        sub = prob.take(active)
        pa, fa = p[active], f[active]
        t1, t2 = _tangent_frame(sub, pa)
        (x, y, z), val = _evaluate_offsets(sub, pa, t1, t2, h[active], _PI, _PJ)
        k = np.argmin(val, axis=1)
        r = np.arange(len(k))
        noise = sub.noise * np.abs(fa)
        better = val[r, k] < fa - noise
        p[active[better]] = np.stack([x[r, k], y[r, k], z[r, k]], axis=1)[better]
        f[active[better]] = val[r, k][better]
        interior = _PINTERIOR[k] | ~better
        ha = h[active]
        ha = np.where(interior, 0.5 * ha, np.minimum(2.0 * ha, h_max[active]))
        h[active] = ha
        flat = ~better & (val.max(axis=1) - val.min(axis=1) <= 2.0 * noise)
        active = active[~flat & (ha >= h_min[active])]
    return p, f, h


def _polish(prob, p, f, max_steps):
    """Model-based descent from a stencil of objective *values* in tangent coordinates (see module docstring).

    Gradient by fourth-order central differences (+-h, +-2h on each tangent axis; truncation O(h^4)),
    Hessian by second-order ones (it only scales the step, so its O(h^2) error slows, but does not bias, the
    converged point). The quadratic model's minimiser (steepest descent where the model is not convex) is
    tried at step fractions 1, 1/2, 1/4, 1/8 and the best is kept if it lowers the objective; short steps
    are kept within round-off of the objective, since below sqrt(eps) values alone cannot rank points.
    This also finishes narrow curved valleys (edges of blocky particles lying along a face) in which the
    compass search can stall far from the minimiser."""
    hf_all = _H_FIT * prob.L
    active = np.arange(len(p))
    for _ in range(max_steps):
        if active.size == 0:
            break
        sub = prob.take(active)
        pa, fa, hf = p[active], f[active], hf_all[active]
        t1, t2 = _tangent_frame(sub, pa)
        _, v = _evaluate_offsets(sub, pa, t1, t2, hf, _QI, _QJ)
        f0 = v[:, 0]
        sp1, sm1, sp2, sm2, tp1, tm1, tp2, tm2 = (v[:, i] for i in range(1, 9))
        gs = (8.0 * (sp1 - sm1) - (sp2 - sm2)) / (12.0 * hf)
        gt = (8.0 * (tp1 - tm1) - (tp2 - tm2)) / (12.0 * hf)
        hss = (sp1 - 2.0 * f0 + sm1) / hf**2
        htt = (tp1 - 2.0 * f0 + tm1) / hf**2
        hst = (v[:, 9] - v[:, 10] - v[:, 11] + v[:, 12]) / (4.0 * hf**2)
        det = hss * htt - hst * hst
        convex = (hss > 0.0) & (det > 0.0)
        det = np.where(convex, det, 1.0)
        ds = np.where(convex, -(htt * gs - hst * gt) / det, -gs)
        dt = np.where(convex, -(hss * gt - hst * gs) / det, -gt)
        length = np.hypot(ds, dt)
        # Steepest-descent fallback: a step of 4 stencil spacings; any step: at most 0.1 max(a, b, c).
        cap = np.where(convex, 0.1 * sub.L, 4.0 * hf)
        scale = np.where(convex, np.minimum(1.0, cap / np.maximum(length, _TINY)), cap / np.maximum(length, _TINY))
        ds, dt, length = ds * scale, dt * scale, length * scale
        (x, y, z), fn = _evaluate_offsets(sub, pa, ds[:, None] * t1, dt[:, None] * t2, np.ones(len(pa)), _LS, _LS)
        # Long steps: the best fraction, if it lowers the objective beyond round-off. Short steps (the model's
        # final ones): the full step, if it is within round-off of the objective -- there values cannot rank
        # the fractions.
        short = length <= 4.0 * hf
        # The reference is the larger of the stored value and the fresh centre value (the stored one is the
        # minimum of many noisy evaluations, so biased low), plus the round-off measured on the stencil: the
        # fourth differences along the axes are pure noise for a smooth objective (h^4 f'''' is far smaller).
        d4 = np.abs(sp2 - 4.0 * sp1 + 6.0 * f0 - 4.0 * sm1 + sm2) + np.abs(tp2 - 4.0 * tp1 + 6.0 * f0 - 4.0 * tm1 + tm2)
        tol = 2.0 * sub.noise * np.abs(fa) + d4
        full_ok = short & (fn[:, 0] <= np.maximum(fa, f0) + tol)
        k = np.where(full_ok, 0, np.argmin(fn, axis=1))
        r = np.arange(len(k))
        fk = fn[r, k]
        accept = full_ok | (fk < fa - sub.noise * np.abs(fa))
        idx = active[accept]
        p[idx] = np.stack([x[r, k], y[r, k], z[r, k]], axis=1)[accept]
        f[idx] = fk[accept]
        # Finished: no acceptable step, or the accepted step is below the stencil's round-off resolution.
        go_on = accept & (length * _LS[k] > 1.0e-7 * hf)
        active = active[go_on]
    return p, f


@dataclass(frozen=True)
class DeepestPoint:
    """Result of ``deepest_point``: ``p`` world point of A's surface [m] ``(K, 3)``, ``p_body`` the same in
    A's body frame ``(K, 3)``, ``value`` = N_B(p) [-] ``(K,)``, ``normal`` A's outward unit normal at p
    (world) ``(K, 3)``; float64."""

    p: np.ndarray
    p_body: np.ndarray
    value: np.ndarray
    normal: np.ndarray


def deepest_point(
    A: Body, B: Body, grid: int = DEFAULT_GRID, max_rounds: int = 80, polish_steps: int = 12
) -> DeepestPoint:
    """Point of A's surface deepest inside B (minimiser of the gauge N_B over A's surface), batched.

    Args:
        A: K posed particles whose surface is searched.
        B: K posed particles whose gauge is minimised.
        grid: samples per cube-face edge in the global stage (``6 grid^2`` samples).
        max_rounds: cap on pattern-search rounds (convergence normally takes 20-30).
        polish_steps: cap on model-based polish steps (normally 2-4 are taken).

    Returns:
        ``DeepestPoint`` with float64 arrays over the batch.
    """
    K = len(A.x)
    p_body = np.empty((K, 3))
    value = np.empty(K)
    normal = np.empty((K, 3))
    for s in range(0, K, _BATCH_CHUNK):
        sl = np.s_[s : s + _BATCH_CHUNK]
        prob = _Problem(A.take(sl), B.take(sl))
        p, f = _global_stage(prob, grid)
        h = 2.0 * prob.L / grid  # sample spacing bound on the surface (radial projection contracts)
        p, f, h = _pattern_search(prob, p, f, h, max_rounds)
        p, f = _polish(prob, p, f, polish_steps)
        p_body[sl] = p
        value[sl] = _root(f, prob.sB.n[:, 0])
        g = np.stack(prob.sA.grad(p[:, 0:1], p[:, 1:2], p[:, 2:3]), axis=-1)[:, 0, :]
        nb = g / np.linalg.norm(g, axis=1, keepdims=True)
        normal[sl] = np.einsum("kij,kj->ki", prob.RA, nb)
    RA = rotation_matrix(A.q)
    p_world = np.einsum("kij,kj->ki", RA, p_body) + A.x
    return DeepestPoint(p_world, p_body, value, normal)


def contact_geometry(
    xa: np.ndarray,
    qa: np.ndarray,
    abc_a: np.ndarray,
    mn_a: np.ndarray,
    xb: np.ndarray,
    qb: np.ndarray,
    abc_b: np.ndarray,
    mn_b: np.ndarray,
    grid: int = DEFAULT_GRID,
) -> dict[str, np.ndarray]:
    """Deepest-point contact geometry of K superquadric pairs (see module docstring).

    Args:
        xa, xb: centres [m], ``(K, 3)``.
        qa, qb: unit quaternions (x, y, z, w), body-to-world, ``(K, 4)``.
        abc_a, abc_b: semi-axes [m], ``(K, 3)`` or ``(3,)``.
        mn_a, mn_b: exponents (m, n), ``(K, 2)`` or ``(2,)``.
        grid: global-sampling grid per cube-face edge.

    Returns:
        dict of float64 arrays: ``p_a``, ``p_b`` ``(K, 3)`` deepest points [m]; ``n_a``, ``n_b`` ``(K, 3)``
        outward unit normals there; ``normal`` ``(K, 3)`` = normalize(n_a - n_b), from A to B; ``overlap``
        ``(K,)`` = (p_a - p_b) . normal [m], > 0 when overlapping; ``in_contact`` ``(K,)`` bool,
        N_B(p_a) < 1; ``gauge_b_at_pa``, ``gauge_a_at_pb`` ``(K,)`` the minimised gauges.
    """
    K = max(np.atleast_2d(v).shape[0] for v in (xa, qa, abc_a, mn_a, xb, qb, abc_b, mn_b))
    A = Body.make(xa, qa, abc_a, mn_a, K)
    B = Body.make(xb, qb, abc_b, mn_b, K)
    da = deepest_point(A, B, grid=grid)
    db = deepest_point(B, A, grid=grid)
    nrm = da.normal - db.normal
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    overlap = np.einsum("ki,ki->k", da.p - db.p, nrm)
    return {
        "p_a": da.p,
        "p_b": db.p,
        "n_a": da.normal,
        "n_b": db.normal,
        "normal": nrm,
        "overlap": overlap,
        "in_contact": da.value < 1.0,
        "gauge_b_at_pa": da.value,
        "gauge_a_at_pb": db.value,
    }


# ------------------------------------------------------------------------------------------------------------
# Random overlapping configurations


def random_overlapping_pairs(
    rng: np.random.Generator,
    K: int,
    abc_a: np.ndarray,
    mn_a: np.ndarray,
    abc_b: np.ndarray,
    mn_b: np.ndarray,
    overlap_range: tuple[float, float] = (0.005, 0.15),
    return_info: bool = False,
    tol: float = 1.0e-11,
    max_iter: int = 60,
    grid: int = DEFAULT_GRID,
):
    """Random overlapping pairs: uniform random orientations of A (at the origin) and B, a uniform random
    direction ``u`` of B's centre, and the touching distance ``t_touch`` along ``u`` (where the oracle's
    minimum of N_B over A's surface equals 1) found by a bracketing root finder (Illinois regula falsi, i.e.
    bisection with secant steps; bracket from B's centre on A's surface, where min N_B = 0, to the bounding
    spheres apart). B is then placed at ``(t_touch - s) u``, ``s = target * min semi-axis of both`` with
    ``target`` uniform in ``overlap_range``.

    ``s`` is the approach along ``u``, not the overlap: tests must compare against the overlap the oracle
    measures for the returned pose (``contact_geometry(...)["overlap"]``), which is ``~ s (u . normal)``.

    Args:
        rng: numpy random generator.
        K: number of pairs.
        abc_a, abc_b: semi-axes [m], ``(3,)`` or ``(K, 3)``.
        mn_a, mn_b: exponents, ``(2,)`` or ``(K, 2)``.
        overlap_range: range of ``target`` (approach in units of the smallest semi-axis).
        return_info: also return a dict with ``u`` ``(K, 3)``, ``t_touch`` ``(K,)`` [m] and ``approach`` ``s``
            ``(K,)`` [m].
        tol: relative tolerance of ``t_touch`` (and absolute on N_B - 1).
        max_iter: root-finder iteration cap.
        grid: global-sampling grid of the oracle.

    Returns:
        ``xa (K, 3)``, ``qa (K, 4)``, ``xb (K, 3)``, ``qb (K, 4)`` float64 (and the info dict if asked).
    """
    abc_a = np.ascontiguousarray(np.broadcast_to(np.asarray(abc_a, dtype=np.float64), (K, 3)))
    abc_b = np.ascontiguousarray(np.broadcast_to(np.asarray(abc_b, dtype=np.float64), (K, 3)))
    mn_a = np.ascontiguousarray(np.broadcast_to(np.asarray(mn_a, dtype=np.float64), (K, 2)))
    mn_b = np.ascontiguousarray(np.broadcast_to(np.asarray(mn_b, dtype=np.float64), (K, 2)))
    qa = random_quaternions(rng, K)
    qb = random_quaternions(rng, K)
    u = rng.normal(size=(K, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    xa = np.zeros((K, 3))

    def residual(idx, t):
        A = Body(xa[idx], qa[idx], abc_a[idx], mn_a[idx])
        B = Body(t[:, None] * u[idx], qb[idx], abc_b[idx], mn_b[idx])
        return deepest_point(A, B, grid=grid).value - 1.0

    all_idx = np.arange(K)
    # Lower end: B's centre on A's surface, t = 1 / N_A(u) (N_A is degree-1 homogeneous); A's surface then
    # passes through B's centre, so min N_B = 0 there, exactly. Beyond it B's centre is outside A and min N_B
    # increases monotonically with t. Upper end: the bounding spheres (radius |abc|) are apart.
    u_body = np.einsum("kji,kj->ki", rotation_matrix(qa), u)
    t_lo = 1.0 / gauge(u_body, abc_a, mn_a)
    f_lo = np.full(K, -1.0)
    t_hi = np.linalg.norm(abc_a, axis=1) + np.linalg.norm(abc_b, axis=1)
    f_hi = residual(all_idx, t_hi)
    if (f_hi <= 0.0).any():
        raise RuntimeError("could not bracket the touching distance")
    t = t_hi.copy()
    side = np.zeros(K, dtype=np.int8)  # which end the last iterate replaced (Illinois bookkeeping)
    active = all_idx
    for _ in range(max_iter):
        if active.size == 0:
            break
        ta = (t_lo[active] * f_hi[active] - t_hi[active] * f_lo[active]) / (f_hi[active] - f_lo[active])
        ta = np.clip(ta, t_lo[active], t_hi[active])
        fa = residual(active, ta)
        t[active] = ta
        hi = fa > 0.0
        ih, il = active[hi], active[~hi]
        t_hi[ih], f_hi[ih] = ta[hi], fa[hi]
        f_lo[ih[side[ih] == 1]] *= 0.5  # Illinois: halve the stale end's residual after repeated sides
        side[ih] = 1
        t_lo[il], f_lo[il] = ta[~hi], fa[~hi]
        f_hi[il[side[il] == -1]] *= 0.5
        side[il] = -1
        done = (np.abs(fa) <= tol) | (t_hi[active] - t_lo[active] <= tol * ta)
        active = active[~done]
    s = rng.uniform(*overlap_range, size=K) * np.minimum(abc_a.min(axis=1), abc_b.min(axis=1))
    xb = (t - s)[:, None] * u
    if return_info:
        return xa, qa, xb, qb, {"u": u, "t_touch": t, "approach": s}
    return xa, qa, xb, qb


# ------------------------------------------------------------------------------------------------------------
# Common normal (minimum separation over directions)


def support_value(d_body: np.ndarray, abc: np.ndarray, mn: np.ndarray) -> np.ndarray:
    """Support function ``h(d) = max_{p in body} d . p`` [m] of a superquadric for body-frame directions ``d``
    ``(..., 3)`` (any length: h is degree-1 homogeneous), by the closed form of the dual norm (Hoelder's
    inequality, applied to the inner (x, y) power sum and then to the outer one):
    ``h(d) = ((|a d_x|^m' + |b d_y|^m')^(n'/m') + |c d_z|^n')^(1/n')``, ``m' = m/(m-1)``, ``n' = n/(n-1)``.
    ``abc`` ``(..., 3)``, ``mn`` ``(..., 2)``; float64. (``test_support_value_matches_sampling`` checks it
    against the maximum over dense surface samples.)"""
    d = np.asarray(d_body, dtype=np.float64)
    abc = np.broadcast_to(np.asarray(abc, dtype=np.float64), d.shape)
    mn = np.broadcast_to(np.asarray(mn, dtype=np.float64), d.shape[:-1] + (2,))
    mq = mn[..., 0] / (mn[..., 0] - 1.0)
    nq = mn[..., 1] / (mn[..., 1] - 1.0)
    P, Q, R = (np.abs(abc[..., k] * d[..., k]) for k in range(3))
    v = P**mq + Q**mq
    return (v ** (nq / mq) + R**nq) ** (1.0 / nq)


def separation(A: Body, B: Body, n: np.ndarray) -> np.ndarray:
    """Separation of K pairs along directions ``n`` ``(K, P, 3)`` (world, unit) [m], ``(K, P)``:
    ``o(n) = h_A(n) + h_B(-n) - n . (x_B - x_A)``, the overlap of the two bodies' projections on ``n`` (negative:
    a gap). By the separating-axis theorem a pair overlaps iff o > 0 for every n; the minimum over n is the
    penetration depth, and every stationary point of o is a common normal: there ``p_A - p_B = o(n) n`` for the
    support points ``p_A`` of A in ``n`` and ``p_B`` of B in ``-n`` (the gradient of o is ``p_A - p_B``)."""
    RA, RB = rotation_matrix(A.q), rotation_matrix(B.q)
    na = np.einsum("kji,kpj->kpi", RA, n)  # R_A^T n
    nb = np.einsum("kji,kpj->kpi", RB, -n)
    d = B.x - A.x
    return (
        support_value(na, A.abc[:, None, :], A.mn[:, None, :])
        + support_value(nb, B.abc[:, None, :], B.mn[:, None, :])
        - np.einsum("kpi,ki->kp", n, d)
    )
