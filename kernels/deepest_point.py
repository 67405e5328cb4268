# SPDX-License-Identifier: Apache-2.0
"""Deepest-point solve of the narrow phase (``narrowphase.py`` assembles a pair's geometry from two of them): the
point of A's surface deepest inside B, the minimiser of B's gauge ``N_B`` over ``N_A = 1``, in A's body frame.

Each constrained minimisation is solved by Newton's method on the surface of A itself: the surface is a level set
of a degree-one homogeneous gauge, so ``y -> y / N_A(y)`` (A's body frame) is an exact retraction onto it. A step
solves the 2x2 tangent-plane system of the Lagrangian Hessian ``P (Hess f + lambda H_A) P`` with
``lambda = -grad f . g_A / |g_A|^2`` (this is the 4x4 KKT Newton step in (point, multiplier), reduced to the
tangent plane), regularised to be positive definite, capped to a trust radius and globalised by an Armijo
backtracking line search on the objective ``f = N_B`` itself. Converged when the sine of the angle between the
two gradients is below ``tol``.

Start: the better (lower ``N_B``) of the pair's stored solution (warm start, in A's body frame, carried across
pair-list rebuilds) and the centre-line point. Fallback, for new contacts whose first solve fails and for failed
warm starts: a homotopy that morphs both bodies from their volume-equivalent spheres (solved in closed form) to
their real shapes in ``stages`` steps, Newton at each. A pair that still fails is flagged, counted, and uses its
best iterate; outputs are never NaN (a non-finite iterate is replaced by the centre-line point).

Precision: the solve runs in float32 (default) or float64, from one source (``superquadric.py`` explains how;
``narrowphase.py`` widens a pair's inputs and rounds its outputs). The settings (``tol``, ``tol_stall``) are the
same for both; only the allowances for the round-off of the objective (``RESOLUTION``, about 8 ulp of ``f``)
follow the precision.

(No ``from __future__ import annotations``: see ``superquadric.py``.)
"""

from dataclasses import dataclass

import warp as wp
from sqwarp.kernels.superquadric import Types

# Round-off allowance of one evaluation of the objective f = N_B, relative to |f| (about 8 ulp): the Armijo test
# accepts steps within it, and the stall tests treat decreases below it as no decrease.
RESOLUTION = {"float32": 1.0e-6, "float64": 2.0e-15}


@dataclass(frozen=True)
class Helpers:
    """The device functions of :func:`helpers`."""

    tangent_basis: object
    finite3: object
    lerp_shape: object


_HELPERS: dict[str, Helpers] = {}


def helpers(T: Types) -> Helpers:
    """Small device functions of one precision, shared by the narrow phase's modules (cached):
    ``tangent_basis(nu) -> (t1, t2)``, an orthonormal basis of the plane normal to the unit vector ``nu``;
    ``finite3(v) -> int``, 1 where the sum of ``v``'s components is finite (so is each of them);
    ``lerp_shape(abc, mn, r, s) -> (abc_s, mn_s)``, the homotopy's shape at stage ``s`` in [0, 1] from the sphere of
    radius ``r`` (``s = 0``) to ``(abc, mn)`` (``s = 1``)."""
    if T.name in _HELPERS:
        return _HELPERS[T.name]
    scalar, vec2, vec3 = T.scalar, T.vec2, T.vec3

    @wp.func
    def _tangent_basis(nu: vec3):
        e = vec3(scalar(0.0), scalar(0.0), scalar(1.0))
        if wp.abs(nu[2]) > scalar(0.8):
            e = vec3(scalar(1.0), scalar(0.0), scalar(0.0))
        t1 = wp.normalize(wp.cross(nu, e))
        t2 = wp.cross(nu, t1)
        return t1, t2

    @wp.func
    def _finite3(v: vec3) -> int:
        s = v[0] + v[1] + v[2]
        if wp.isfinite(s):
            return 1
        return 0

    @wp.func
    def _lerp_shape(abc: vec3, mn: vec2, r: scalar, s: scalar):
        two = vec2(scalar(2.0), scalar(2.0))
        return vec3(r, r, r) + (abc - vec3(r, r, r)) * s, two + (mn - two) * s

    h = Helpers(_tangent_basis, _finite3, _lerp_shape)
    _HELPERS[T.name] = h
    return h


def make_surface_solver(fa, fb):
    """Newton-on-the-surface solver for one pair of function sets (A's and B's exponent classes, one precision)."""
    T = fa.types
    scalar, vec3, vec2, mat33 = T.scalar, T.vec3, T.vec2, T.mat33
    h = helpers(T)
    _tangent_basis, _finite3 = h.tangent_basis, h.finite3
    RES = RESOLUTION[T.name]

    @wp.func
    def solve(
        y0: vec3,
        abcA: vec3,
        mnA: vec2,
        abcB: vec3,
        mnB: vec2,
        M: mat33,
        t: vec3,
        max_iter: int,
        tol: scalar,
        tol_stall: scalar,
    ):
        """Minimise f(y) = N_B(M y + t) over N_A(y) = 1 (A's body frame). Returns (y, converged, iterations,
        f(y))."""
        Mt = wp.transpose(M)
        y = y0 / fa.gauge(y0, abcA, mnA)
        fy = fb.gauge(M * y + t, abcB, mnB)
        amin = wp.min(abcA[0], wp.min(abcA[1], abcA[2]))
        trust = scalar(0.5) * amin
        conv = int(0)
        it = int(0)
        done = int(0)
        flat = int(0)
        while done == 0:
            NA, gA, HA = fa.gauge_hess(y, abcA, mnA)
            NB, gB, HB = fb.gauge_hess(M * y + t, abcB, mnB)
            gf = Mt * gB
            gA2 = wp.dot(gA, gA)
            nu = gA / wp.sqrt(gA2)
            t1, t2 = _tangent_basis(nu)
            r1 = wp.dot(t1, gf)
            r2 = wp.dot(t2, gf)
            rn = wp.sqrt(r1 * r1 + r2 * r2)
            gfn = wp.length(gf)
            if rn <= tol * gfn and wp.dot(gf, gA) < scalar(0.0):
                conv = 1
                done = 1
            elif it >= max_iter:
                done = 1
            else:
                lam = -wp.dot(gf, gA) / gA2
                L = Mt * HB * M + HA * lam
                h11 = wp.dot(t1, L * t1)
                h12 = wp.dot(t1, L * t2)
                h22 = wp.dot(t2, L * t2)
                # smallest eigenvalue of the 2x2 tangent Hessian; shift it to a positive floor so the step is a
                # descent direction (Levenberg-style), also where the problem is locally non-convex
                tr = h11 + h22
                det = h11 * h22 - h12 * h12
                disc = wp.sqrt(wp.max(scalar(0.25) * tr * tr - det, scalar(0.0)))
                lmin = scalar(0.5) * tr - disc
                floor = scalar(1.0e-3) * (wp.abs(h11) + wp.abs(h22)) + scalar(1.0e-6) * gfn / amin
                mu = scalar(0.0)
                if lmin < floor:
                    mu = floor - lmin
                a11 = h11 + mu
                a22 = h22 + mu
                dd = a11 * a22 - h12 * h12
                s1 = -(a22 * r1 - h12 * r2) / dd
                s2 = -(a11 * r2 - h12 * r1) / dd
                sn = wp.sqrt(s1 * s1 + s2 * s2)
                if sn > trust:
                    s1 = s1 * trust / sn
                    s2 = s2 * trust / sn
                slope = r1 * s1 + r2 * s2
                alpha = scalar(1.0)
                accepted = int(0)
                k = int(0)
                yt = y
                ft = fy
                # Armijo backtracking on f itself; the RES |f| allowance (about 8 eps |f|) absorbs round-off noise
                # in f near the optimum, where the predicted decrease falls below the resolution of f
                while k < 12 and accepted == 0:
                    yt = y + (t1 * s1 + t2 * s2) * alpha
                    yt = yt / fa.gauge(yt, abcA, mnA)
                    ft = fb.gauge(M * yt + t, abcB, mnB)
                    if ft <= fy + scalar(1.0e-4) * alpha * slope + wp.static(scalar(RES)) * wp.abs(fy):
                        accepted = 1
                    else:
                        alpha = alpha * scalar(0.5)
                    k = k + 1
                if accepted == 1 and _finite3(yt) == 1:
                    # stagnation at the resolution of f on a flat objective (face-face contacts of blocky bodies):
                    # two accepted steps in a row that change f by less than RES |f| with the gradients within
                    # 0.6 degrees of alignment are as converged as the precision allows
                    if fy - ft <= wp.static(scalar(RES)) * wp.abs(fy) and rn <= scalar(1.0e-2) * gfn:
                        flat = flat + 1
                    else:
                        flat = 0
                    y = yt
                    fy = ft
                    it = it + 1
                    if flat >= 2 and wp.dot(gf, gA) < scalar(0.0):
                        conv = 1
                        done = 1
                else:
                    # no decrease found: accept a nearly stationary point, or one where the quadratic model's
                    # whole predicted decrease (-slope/2 for the Newton step) is below the resolution of f
                    # (RES |f|): no better point is distinguishable (flat faces of blocky bodies)
                    if wp.dot(gf, gA) < scalar(0.0):
                        if rn <= tol_stall * gfn or scalar(0.5) * wp.abs(slope) <= wp.static(scalar(RES)) * wp.abs(fy):
                            conv = 1
                    done = 1
        return y, conv, it, fy

    return solve


def make_deepest(spec, general, settings, fallback: bool = True):
    """Device function ``deepest``: the direct solve from the better start, then (with ``fallback``) the homotopy
    where it failed. Without ``fallback`` a failed direct solve is returned as such (``converged`` 0, ``fallback``
    0): the caller defers the pair to a pass that runs it with the fallback (``narrowphase.make_pair_stages``).

    Args:
        spec: the shape functions of the pair's exponent class and precision (``superquadric.shape_funcs``).
        general: those of mixed exponents in the same precision (the homotopy's intermediate shapes).
        settings: the ``narrowphase.NarrowphaseSettings`` (``max_iter``, ``tol``, ``tol_stall``, ``stages``,
            ``stage_iter``).
        fallback: include the homotopy fallback.
    """
    T = spec.types
    scalar, vec3, vec2, mat33 = T.scalar, T.vec3, T.vec2, T.mat33
    h = helpers(T)
    _finite3, _lerp_shape = h.finite3, h.lerp_shape
    solve_spec = make_surface_solver(spec, spec)
    solve_gen = make_surface_solver(general, general) if fallback else None
    FALLBACK = bool(fallback)
    MAX_IT = int(settings.max_iter)
    STAGES = int(settings.stages)
    STAGE_IT = int(settings.stage_iter)
    TOL = float(settings.tol)
    TOL_STALL = float(settings.tol_stall)

    @wp.func
    def deepest(
        yw: vec3,
        wflag: int,
        abcA: vec3,
        mnA: vec2,
        rA: scalar,
        abcB: vec3,
        mnB: vec2,
        rB: scalar,
        M: mat33,
        t: vec3,
    ):
        """Deepest point of A in B in A's body frame. Returns (y, converged, iterations, N_B(y), fallback)."""
        c = -(wp.transpose(M) * t)  # B's centre in A's body frame
        if wp.length(c) < scalar(1.0e-6) * rA:
            # coincident centres: any direction (the pair is flagged if it fails)
            c = vec3(scalar(0.0), scalar(0.0), rA)
        y0 = c / spec.gauge(c, abcA, mnA)
        if wflag != 0:
            # warm start if it is deeper than the centre-line point (MFiX keeps the better of the two guesses)
            yw1 = yw / spec.gauge(yw, abcA, mnA)
            if spec.gauge(M * yw1 + t, abcB, mnB) < spec.gauge(M * y0 + t, abcB, mnB):
                y0 = yw1
        y, conv, it, fy = solve_spec(
            y0, abcA, mnA, abcB, mnB, M, t, MAX_IT, wp.static(scalar(TOL)), wp.static(scalar(TOL_STALL))
        )
        fb = int(0)
        if wp.static(FALLBACK):
            if conv == 0:
                # homotopy from the volume-equivalent spheres, whose deepest point is on the centre line
                fb = 1
                yh = wp.normalize(c) * rA
                k = int(0)
                while k < STAGES:  # a dynamic loop: unrolling would inline the solver once per stage
                    # the stage count as a codegen constant: in Warp 1.19, float64(<int closure constant>) inside this
                    # loop retyped the constant, and the comparison with STAGES - 1 below failed to compile
                    s = scalar(k + 1) / wp.static(scalar(STAGES))
                    abcA_k, mnA_k = _lerp_shape(abcA, mnA, rA, s)
                    abcB_k, mnB_k = _lerp_shape(abcB, mnB, rB, s)
                    nit = STAGE_IT
                    if k == STAGES - 1:
                        nit = MAX_IT
                    tol_k = wp.static(scalar(TOL))
                    yh, ck, itk, fk = solve_gen(
                        yh, abcA_k, mnA_k, abcB_k, mnB_k, M, t, nit, tol_k, wp.static(scalar(TOL_STALL))
                    )
                    it = it + itk
                    conv = ck
                    k = k + 1
                fyh = general.gauge(M * yh + t, abcB, mnB)
                if conv == 1 or fyh < fy:
                    y = yh
                    fy = fyh
        if _finite3(y) == 0 or not wp.isfinite(fy):
            y = y0
            fy = spec.gauge(M * y + t, abcB, mnB)
            conv = 0
        return y, conv, it, fy, fb

    return deepest
