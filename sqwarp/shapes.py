# SPDX-License-Identifier: Apache-2.0
"""Superquadric particle shapes: host-side geometry and mass properties (float64, closed forms).

Surface (MFiX / Jin et al. form), body frame, semi-axes ``a, b, c`` [m] and exponents ``m, n``:

    F(x) = ((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n - 1

``F < 0`` inside. In the Podlozhnyuk/LIGGGHTS notation ``n2 = m`` and ``n1 = n``; in Jaklic's notation
``eps1 = 2/n`` and ``eps2 = 2/m``. The project's particles have ``a = b``, ``c = A a`` and ``m = n = B``
(:meth:`Superquadric.from_aspect`).

Volume, inertia, equivalent radius and bounding radius are closed forms evaluated in float64 with
``math.lgamma``. The support point is the one geometric query that also exists as device code; it is
evaluated by launching that ``@wp.func`` on the Warp CPU device (project rule: host code does not duplicate
device code), so it has float32 precision. ``import sqwarp.shapes`` does not import Warp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def _beta(x: float, y: float) -> float:
    """Euler Beta function B(x, y) for x, y > 0, through ``lgamma`` (no overflow for large exponents)."""
    return math.exp(math.lgamma(x) + math.lgamma(y) - math.lgamma(x + y))


def _check_positive(name: str, value: object) -> float:
    """``value`` as a finite float > 0, else ValueError naming the parameter."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def _check_exponent(name: str, value: object) -> float:
    """``value`` as a finite float >= 2 (convex, C1 superquadrics), else ValueError naming the parameter."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number >= 2, got {value!r}") from None
    if not math.isfinite(v) or v < 2.0:
        raise ValueError(f"{name} must be a finite number >= 2, got {value!r}")
    return v


def _dual_pair_max(alpha: float, beta: float, p: float) -> float:
    """``max(alpha s^2 + beta t^2)`` over ``s^p + t^p = 1``, ``s, t >= 0``, for ``alpha, beta >= 0``,
    ``p >= 2``.

    With ``S = s^2``, ``T = t^2`` the constraint is the unit sphere of the ``l_(p/2)`` norm and the objective
    is linear, so the maximum is the dual norm ``(alpha^r + beta^r)^(1/r)``, ``r = p / (p - 2)`` (Hoelder;
    the maximiser has ``S, T >= 0`` because ``alpha, beta >= 0``). ``p = 2`` gives ``r = inf``, i.e.
    ``max(alpha, beta)``.
    Evaluated as ``M (x^r + y^r)^(1/r)`` with ``M = max(alpha, beta)`` and ``x, y <= 1`` so large ``r``
    (``p`` near 2) cannot overflow.
    """
    big = max(alpha, beta)
    if big <= 0.0:
        return 0.0
    if p - 2.0 <= 0.0:
        return big
    r = p / (p - 2.0)
    small = min(alpha, beta) / big
    return big * (1.0 + small**r) ** (1.0 / r)


@dataclass(frozen=True)
class Superquadric:
    """A superquadric shape ``((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n <= 1`` in its body (principal) frame.

    Frozen and hashable, so identical shapes can share cached data. Fields are stored as Python floats.

    Attributes:
        a: Semi-axis along body x [m], finite and > 0.
        b: Semi-axis along body y [m], finite and > 0.
        c: Semi-axis along body z [m], finite and > 0.
        m: Exponent of the x-y cross-section ("n2"), finite and >= 2.
        n: Exponent of the profile along z ("n1"), finite and >= 2.

    Raises:
        ValueError: a parameter is out of range; the message names it and the allowed range.
    """

    a: float
    b: float
    c: float
    m: float
    n: float

    def __post_init__(self) -> None:
        # object.__setattr__: the dataclass is frozen; coercing to float keeps hashing/equality uniform for
        # ints and numpy scalars.
        for name in ("a", "b", "c"):
            object.__setattr__(self, name, _check_positive(name, getattr(self, name)))
        for name in ("m", "n"):
            object.__setattr__(self, name, _check_exponent(name, getattr(self, name)))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_aspect(cls, A: float, B: float, d_eq: float) -> Superquadric:
        """The project's shape family: ``a = b``, ``c = A a``, ``m = n = B``, sized to the volume of a sphere
        of diameter ``d_eq``.

        Args:
            A: Aspect ratio ``c / a`` [-], finite and > 0 (< 1 oblate, > 1 prolate).
            B: Blockiness ``m = n`` [-], finite and >= 2 (2: ellipsoid, large: box-like).
            d_eq: Volume-equivalent sphere diameter [m], finite and > 0.

        Returns:
            The shape, with ``volume == pi d_eq^3 / 6`` to round-off.

        Raises:
            ValueError: a parameter is out of range (the message names ``A``, ``B`` or ``d_eq``).
        """
        A = _check_positive("A", A)
        B = _check_exponent("B", B)
        d_eq = _check_positive("d_eq", d_eq)
        # volume scales as a^3 at fixed (A, B): size the unit-a shape's volume to the sphere's
        v_unit = cls(1.0, 1.0, A, B, B).volume
        a = (math.pi * d_eq**3 / 6.0 / v_unit) ** (1.0 / 3.0)
        return cls(a, a, A * a, B, B)

    # ------------------------------------------------------------------ mass properties
    @property
    def volume(self) -> float:
        """Volume [m^3], closed form (Jaklic, Leonardis & Solina 2000, ch. 2):
        ``V = 2 a b c e1 e2 B(e1/2 + 1, e1) B(e2/2, e2/2)`` with ``e1 = 2/n``, ``e2 = 2/m``, ``B`` the Beta
        function."""
        e1 = 2.0 / self.n
        e2 = 2.0 / self.m
        return 2.0 * self.a * self.b * self.c * e1 * e2 * _beta(0.5 * e1 + 1.0, e1) * _beta(0.5 * e2, 0.5 * e2)

    def mass(self, density: float) -> float:
        """Mass ``density * volume`` [kg].

        Args:
            density: Material density [kg/m^3], finite and > 0.

        Raises:
            ValueError: ``density`` is not finite and > 0.
        """
        return _check_positive("density", density) * self.volume

    def inertia(self, density: float) -> np.ndarray:
        """Principal moments of inertia about the centre, body axes, closed form (Jaklic et al. 2000, ch. 2):

        ``I_xx = rho/2 abc e1 e2 [b^2 B(3e2/2, e2/2) B(e1/2, 2e1 + 1)
        + 4 c^2 B(e2/2, e2/2 + 1) B(3e1/2, e1 + 1)]``,
        ``I_yy`` the same with ``a^2`` for ``b^2``, ``I_zz = rho/2 abc e1 e2 (a^2 + b^2) B(3e2/2, e2/2)
        B(e1/2, 2e1 + 1)``, ``e1 = 2/n``, ``e2 = 2/m``.

        Args:
            density: Material density [kg/m^3], finite and > 0.

        Returns:
            ``numpy.ndarray`` of shape (3,), float64: (I_xx, I_yy, I_zz) [kg m^2].

        Raises:
            ValueError: ``density`` is not finite and > 0.
        """
        rho = _check_positive("density", density)
        e1 = 2.0 / self.n
        e2 = 2.0 / self.m
        pre = 0.5 * rho * self.a * self.b * self.c * e1 * e2
        # in-plane second moment (x or y) and axial (z) terms
        t_xy = _beta(1.5 * e2, 0.5 * e2) * _beta(0.5 * e1, 2.0 * e1 + 1.0)
        t_z = 4.0 * _beta(0.5 * e2, 0.5 * e2 + 1.0) * _beta(1.5 * e1, e1 + 1.0)
        a2, b2, c2 = self.a**2, self.b**2, self.c**2
        return np.array(
            [pre * (b2 * t_xy + c2 * t_z), pre * (a2 * t_xy + c2 * t_z), pre * (a2 + b2) * t_xy], np.float64
        )

    # ------------------------------------------------------------------ sizes
    @property
    def equivalent_radius(self) -> float:
        """Radius of the sphere with the same volume, ``(3 V / (4 pi))^(1/3)`` [m]."""
        return (3.0 * self.volume / (4.0 * math.pi)) ** (1.0 / 3.0)

    @property
    def bounding_radius(self) -> float:
        """Exact bounding-sphere radius about the centre, ``max |x|`` over the surface [m].

        Method (closed form, any ``m, n >= 2``). In scaled coordinates ``X = |x|/a`` etc. write
        ``rho = (X^m + Y^m)^(1/m)``, so the surface is ``rho^n + Z^n = 1``. At fixed ``rho``, the largest
        ``a^2 X^2 + b^2 Y^2`` is ``rho^2 G`` with ``G = max(a^2 s^2 + b^2 t^2 : s^m + t^m = 1)``; hence
        ``R^2 = max(G rho^2 + c^2 Z^2 : rho^n + Z^n = 1)``. Both are the same 2-D problem: a linear function
        of ``(s^2, t^2)`` on the unit sphere of the ``l_(p/2)`` norm, whose maximum is the dual norm
        ``(alpha^r + beta^r)^(1/r)``, ``r = p/(p - 2)`` (``max(alpha, beta)`` for ``p = 2``). So

        ``G = (a^(2 r_m) + b^(2 r_m))^(1/r_m)``, ``R^2 = (G^(r_n) + c^(2 r_n))^(1/r_n)``,
        ``r_m = m/(m - 2)``, ``r_n = n/(n - 2)``.

        For ``a = b`` and ``m = n = B > 2`` this is ``(2 a^p + c^p)^(1/p)``, ``p = 2B/(B - 2)`` (verification
        data 3.2; ``3^(1/2 - 1/B) a`` for ``A = 1``), and ``max(a, b, c)`` for ``m = n = 2``.
        """
        g = _dual_pair_max(self.a**2, self.b**2, self.m)
        return math.sqrt(_dual_pair_max(g, self.c**2, self.n))

    @property
    def aspect_ratio(self) -> float:
        """Aspect ratio ``c / a`` [-]: the ``A`` of :meth:`from_aspect` (also ``c / a`` when ``a != b``)."""
        return self.c / self.a

    @property
    def blockiness(self) -> float | None:
        """Blockiness ``B = m = n`` [-] (the ``B`` of :meth:`from_aspect`), or ``None`` when ``m != n``."""
        return self.m if self.m == self.n else None

    # ------------------------------------------------------------------ support function
    def support(self, u: np.ndarray | list | tuple) -> np.ndarray:
        """Support point: the surface point ``x`` maximising ``u . x``, body frame [m].

        Evaluated by the device function ``sqwarp.kernels.superquadric.shape_funcs(None).support`` launched on
        the Warp CPU device (the gradient of the dual gauge), so results carry float32 precision (relative
        ~1e-6). Warp is imported on first call.

        Args:
            u: Body-frame direction(s), array-like of shape (3,) or (K, 3); normalised here, need not be unit.

        Returns:
            ``numpy.ndarray`` float64 of shape (3,) or (K, 3), matching ``u``.

        Raises:
            ValueError: ``u`` has the wrong shape, a non-finite entry or a zero row.
        """
        d = np.asarray(u, dtype=np.float64)
        single = d.shape == (3,)
        if not single and (d.ndim != 2 or d.shape[1] != 3):
            raise ValueError(f"u must have shape (3,) or (K, 3), got {d.shape}")
        d = d.reshape(-1, 3)
        if not np.all(np.isfinite(d)):
            raise ValueError("u must be finite")
        norm = np.linalg.norm(d, axis=1)
        if np.any(norm == 0.0):
            raise ValueError("u must have nonzero rows (a direction)")
        from sqwarp._warp import host_query_device
        from sqwarp.kernels.superquadric import support_points

        pts = support_points(d / norm[:, None], (self.a, self.b, self.c), (self.m, self.n), host_query_device())
        return pts[0] if single else pts

    def support_height(self, u: np.ndarray | list | tuple) -> np.ndarray | float:
        """Support function ``h(u) = max over the body of u_hat . x = support(u) . u_hat`` [m].

        Geometric meaning: ``h(u)`` is the distance from the centre to the tangent plane with outward normal
        ``u_hat``. A particle resting (zero overlap) on a plane whose upward normal is ``n`` touches it with
        the point ``support(-n)``, so its centre is at height ``support_height(-n)`` above the plane. Float32
        precision (see :meth:`support`).

        Args:
            u: Body-frame direction(s), shape (3,) or (K, 3); normalised here.

        Returns:
            A float for a single direction, else ``numpy.ndarray`` of shape (K,), float64.
        """
        d = np.asarray(u, dtype=np.float64)
        pts = self.support(d)
        if d.shape == (3,):
            return float(pts @ (d / np.linalg.norm(d)))
        d = d / np.linalg.norm(d, axis=1)[:, None]
        return np.einsum("ij,ij->i", pts, d)


__all__ = ["Superquadric"]
