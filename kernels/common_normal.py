# SPDX-License-Identifier: Apache-2.0
"""Common-normal refinement of the narrow phase (``NarrowphaseSettings.common_normal``,
``Solver(contact_geometry="common_normal")``, off by default), applied by ``narrowphase.py`` to each touching pair
after its deepest-point solves (``deepest_point.py``).

The deepest-point overlap is not a potential of the force it drives (its gradient differs from the normal and from
the lever arms by O(delta / size)), so a frictionless, undamped collision of blocky bodies does net work
(``tests/test_blocky.py``). The refinement takes each touching pair to a stationary direction of the separation
``o(n) = h_A(n) + h_B(-n) - n . (x_B - x_A)`` (h: support functions), starting from A's support point in the
deepest points' normal and going only downhill in o: the overlap is ``o(n)``, the points are the support points of
A in ``n`` and of B in ``-n`` (their normals are exactly +-n), and where converged ``p_A - p_B = o n``. By the
envelope theorem the gradients of o with respect to the relative position and rotations are then the normal and
the lever arms to those points, so with a contact radius fixed per contact
(``Material.curvature_radius_update = "onset"``) the Hertz force is a potential force. Refinements that stop short
of their tolerance (common for blocky bodies with large face-to-face overlaps) keep their last iterate, are
flagged (``FLAG_CN_UNCONVERGED``) and counted (``STAT_CN_UNCONVERGED``).

(No ``from __future__ import annotations``: see ``superquadric.py``.)
"""

import warp as wp
from sqwarp.kernels.deepest_point import RESOLUTION, helpers

# Resolution of the witness points' offset relative to the pair's size: the floor of the common-normal
# refinement's convergence test. In float32 the offset is noise at about 1e-5 (measured on blocky pairs): the
# normal, the gradient direction at A's point, is resolved to ~1e-7 rad, and B's support point moves by that
# times B's radius of curvature, up to ~100 sizes on the nearly flat faces of a blocky body.
POINT_RESOLUTION = {"float32": 1.0e-5, "float64": 1.0e-13}


def make_common_normal(spec, settings):
    """Device function ``common_normal``: the Newton refinement of a touching pair's contact geometry to the common
    normal (module docstring), for the shape functions ``spec`` (``superquadric.shape_funcs``) and the refinement's
    ``settings`` (a ``narrowphase.NarrowphaseSettings``: ``common_normal_iter``, ``common_normal_tol``)."""
    T = spec.types
    scalar, vec3, vec2, mat33 = T.scalar, T.vec3, T.vec2, T.mat33
    h = helpers(T)
    _tangent_basis, _finite3 = h.tangent_basis, h.finite3
    MAX_IT = int(settings.common_normal_iter)
    TOL = float(settings.common_normal_tol)
    FLOOR = POINT_RESOLUTION[T.name]
    RES = RESOLUTION[T.name]

    @wp.func
    def _witness(ya: vec3, abcA: vec3, mnA: vec2, abcB: vec3, mnB: vec2, RA: mat33, RB: mat33, D: vec3):
        """For a point ``ya`` of A's surface (A's body frame): A's outward unit normal there (body ``nuA`` and
        world ``n``), B's support point ``zb`` in direction ``-n`` (B's body frame) and ``r = p_A - p_B`` (world,
        relative to A's centre: no large coordinates)."""
        NA, gA = spec.gauge_grad(ya, abcA, mnA)
        nuA = wp.normalize(gA)
        n = RA * nuA
        zb = spec.support(-(wp.transpose(RB) * n), abcB, mnB)
        r = RA * ya - (D + RB * zb)
        return nuA, n, zb, r

    @wp.func
    def common_normal(
        ya0: vec3, abcA: vec3, mnA: vec2, abcB: vec3, mnB: vec2, rA: scalar, rB: scalar, RA: mat33, RB: mat33, D: vec3
    ):
        """Point ``ya`` of A's surface (A's body frame) whose outward normal ``n`` is anti-parallel to B's at B's
        support point ``zb`` in direction ``-n`` and parallel to ``p_A - p_B``: a stationary direction of the
        separation ``o(n) = h_A(n) + h_B(-n) - n . d`` (whose gradient on the sphere is the tangential offset
        ``r_t`` of ``p_A - p_B``), from the deepest point ``ya0``. Newton on A's surface in A's tangent plane: a
        step ``s`` moves ``p_A`` by ``s``, turns ``n`` by ``S_A s`` (A's shape operator) and so moves ``p_B`` by
        ``-C_B^-1 S_A s`` (``C_B``: B's shape operator), so ``r_t`` changes by ``(I + C_B^-1 S_A - delta S_A) s``;
        the step solves that system multiplied through by ``C_B`` (no inverse of a flat face's vanishing
        curvature), within a trust radius, with backtracking on ``|r_t|``. Converged when ``|r_t|`` is below
        ``tol delta`` plus the precision's floor, or when the overlap is: the first-order change of o that the
        step predicts, ``r_t . S_A s``, is below ``1e-3 tol delta`` (contacts of two nearly flat faces, where the
        witness points are ill-determined, the overlap and normal are not). Returns ``(ya, zb, n, r, converged)``."""
        ya = ya0
        nuA, n, zb, r = _witness(ya, abcA, mnA, abcB, mnB, RA, RB, D)
        amin = wp.min(abcA[0], wp.min(abcA[1], abcA[2]))
        trust = scalar(0.25) * amin
        floor = wp.static(scalar(FLOOR)) * (rA + rB)
        conv = int(0)
        it = int(0)
        done = int(0)
        while done == 0:
            t1, t2 = _tangent_basis(nuA)
            u1 = RA * t1
            u2 = RA * t2
            r1 = wp.dot(r, u1)
            r2 = wp.dot(r, u2)
            rt = wp.sqrt(r1 * r1 + r2 * r2)
            delta = wp.dot(r, n)
            if rt <= wp.static(scalar(TOL)) * wp.abs(delta) + floor:
                conv = 1
                done = 1
            elif it >= MAX_IT:
                done = 1
            else:
                NA, gA, HA = spec.gauge_hess(ya, abcA, mnA)
                NB, gB, HB = spec.gauge_hess(zb, abcB, mnB)
                iA = scalar(1.0) / wp.length(gA)
                iB = scalar(1.0) / wp.length(gB)
                v1 = wp.transpose(RB) * u1
                v2 = wp.transpose(RB) * u2
                # shape operators in the tangent basis (u1, u2) of the common tangent plane [1/m]
                a11 = wp.dot(t1, HA * t1) * iA
                a12 = wp.dot(t1, HA * t2) * iA
                a22 = wp.dot(t2, HA * t2) * iA
                b11 = wp.dot(v1, HB * v1) * iB
                b12 = wp.dot(v1, HB * v2) * iB
                b22 = wp.dot(v2, HB * v2) * iB
                # J = C_B + S_A - delta C_B S_A, rhs = -C_B r_t
                j11 = b11 + a11 - delta * (b11 * a11 + b12 * a12)
                j12 = b12 + a12 - delta * (b11 * a12 + b12 * a22)
                j21 = b12 + a12 - delta * (b12 * a11 + b22 * a12)
                j22 = b22 + a22 - delta * (b12 * a12 + b22 * a22)
                c1 = -(b11 * r1 + b12 * r2)
                c2 = -(b12 * r1 + b22 * r2)
                det = j11 * j22 - j12 * j21
                scale = wp.abs(j11) + wp.abs(j12) + wp.abs(j21) + wp.abs(j22)
                if wp.abs(det) <= scalar(1.0e-12) * scale * scale or not wp.isfinite(det):
                    done = 1  # both surfaces flat here: the witness points are indeterminate
                else:
                    s1 = (j22 * c1 - j12 * c2) / det
                    s2 = (j11 * c2 - j21 * c1) / det
                    # first-order change of o along the step (its gradient r_t times the normal's turn S_A s)
                    do = r1 * (a11 * s1 + a12 * s2) + r2 * (a12 * s1 + a22 * s2)
                    if wp.abs(do) <= wp.static(scalar(1.0e-3 * TOL)) * wp.abs(delta):
                        conv = 1
                        done = 1
                    if do > scalar(0.0):
                        # towards a saddle of o (deep overlaps of blocky bodies): go the other way, downhill
                        s1 = -s1
                        s2 = -s2
                        do = -do
                    sn = wp.sqrt(s1 * s1 + s2 * s2)
                    if sn > trust:
                        s1 = s1 * trust / sn
                        s2 = s2 * trust / sn
                        do = do * trust / sn
                    # round-off of o, a small difference of terms of the bodies' size
                    ores = wp.static(scalar(8.0 * RES)) * (wp.length(RA * ya) + wp.length(D) + wp.length(zb))
                    alpha = scalar(1.0)
                    k = int(0)
                    accepted = int(0)
                    while k < 8 and accepted == 0 and done == 0:
                        yt = ya + (t1 * s1 + t2 * s2) * alpha
                        yt = yt / spec.gauge(yt, abcA, mnA)
                        nut, nt, zbt, rtv = _witness(yt, abcA, mnA, abcB, mnB, RA, RB, D)
                        tr_ = rtv - nt * wp.dot(rtv, nt)
                        # Armijo on o itself (the search never raises the overlap above its start), and the offset
                        # must shrink: a stationary point is sought, not the minimum along a flat face
                        ot = wp.dot(rtv, nt)
                        if (
                            _finite3(rtv) == 1
                            and ot <= delta + scalar(1.0e-4) * alpha * do + ores
                            and wp.length(tr_) < rt
                        ):
                            accepted = 1
                            ya = yt
                            nuA = nut
                            n = nt
                            zb = zbt
                            r = rtv
                        else:
                            alpha = alpha * scalar(0.5)
                        k = k + 1
                    if accepted == 0:
                        done = 1
                    it = it + 1
        return ya, zb, n, r, conv

    return common_normal


def make_common_normal_geometry(spec, settings):
    """Device function ``refine(n, pa, pb, delta, gA, HA, gB, HB, XA, D, sA, sB, eA, eB, rA, rB, RA, RB)``: a
    touching pair's deepest-point geometry (normal ``n``, world points ``pa``/``pb``, overlap ``delta``, the gauges'
    gradients and Hessians at the points in the body frames) replaced by its common-normal geometry
    (:func:`make_common_normal`), from the pair's data (A's centre ``XA``, ``D = XB - XA``, semi-axes, exponents,
    equivalent radii, rotations; the solve's precision). Returns the same eight quantities and whether the
    refinement converged; where it gives no usable result (no overlap along its normal, or non-finite) the
    deepest-point geometry is returned as it was."""
    T = spec.types
    scalar, vec2, vec3, mat33 = T.scalar, T.vec2, T.vec3, T.mat33
    _finite3 = helpers(T).finite3
    common_normal = make_common_normal(spec, settings)

    @wp.func
    def refine(
        n: vec3,
        pa: vec3,
        pb: vec3,
        delta: scalar,
        gA: vec3,
        HA: mat33,
        gB: vec3,
        HB: mat33,
        XA: vec3,
        D: vec3,
        sA: vec3,
        sB: vec3,
        eA: vec2,
        eB: vec2,
        rA: scalar,
        rB: scalar,
        RA: mat33,
        RB: mat33,
    ):
        # start at A's support point in the deepest points' normal: the search then starts at the separation o(n)
        # along that normal and only goes downhill from it
        ys = spec.support(wp.transpose(RA) * n, sA, eA)
        yc, zc, nc, rc, cc = common_normal(ys, sA, eA, sB, eB, rA, rB, RA, RB, D)
        dc = wp.dot(rc, nc)
        if dc > scalar(0.0) and _finite3(rc) == 1:
            # the common-normal geometry: p_A - p_B = delta n (to the tolerance), so the midpoint force's line of
            # action passes through both witness points. An unconverged refinement's last iterate is kept too: its
            # separation is no larger than along the deepest points' normal (the line search only accepts
            # decreases of o and of the offset), and switching geometries between steps would make delta jump.
            n = nc
            pa = XA + RA * yc
            pb = pa - rc
            delta = dc
            # the curvature radii at the new points
            NA, gA, HA = spec.gauge_hess(yc, sA, eA)
            NB, gB, HB = spec.gauge_hess(zc, sB, eB)
        return n, pa, pb, delta, gA, HA, gB, HB, cc

    return refine
