# SPDX-License-Identifier: Apache-2.0
"""Narrow phase: superquadric-superquadric contact geometry by the deepest-point method (MFiX SuperDEM's
definition, Gao et al. 2022), one thread per candidate pair.

For a pair (A, B):

* ``p_A`` is the point of A's surface deepest inside B: it minimises B's gauge ``N_B`` over ``N_A = 1``;
  ``p_B`` is the point of B's surface deepest inside A. The pair touches when ``N_B(p_A) < 1``.
* normal ``n = normalize(n_A(p_A) - n_B(p_B))`` (from A to B; the two outward normals are anti-parallel at the
  solution, and averaging makes the result exactly antisymmetric under A <-> B);
* overlap ``delta = (p_A - p_B) . n``. MFiX takes ``|p_A - p_B|``; the two agree to first order, and the
  projection is insensitive to where on two nearly flat, nearly parallel faces the points land (an
  indeterminacy of face-face contacts of blocky particles).
* curvature radii ``1/|K|`` of each surface at its own point (the contact law clamps and combines them).

A solve that has not converged after the fallback is flagged and counted as a failure only if its result is a
contact (its forces are applied); for a separated pair it is simply continued from its warm start next step.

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

Precision: the solve runs in float32 (default) or float64 (``make_narrowphase_kernel(..., precision=...)``), from
one source (``superquadric.py`` explains how). The kernel's arrays are float32 either way: in float64 the inputs
of a pair (positions, unit quaternions, renormalised in float64, semi-axes, exponents, equivalent radii, warm
starts) are widened once after the float32 bounding-sphere and box tests, and the outputs rounded once at the
end. The settings (``tol``, ``tol_stall``) are the same for both; only the allowances for the round-off of the
objective (``_RESOLUTION``, about 8 ulp of ``f``) follow the precision.

(No ``from __future__ import annotations``: see ``superquadric.py``.)
"""

from dataclasses import dataclass

import warp as wp
from sqwarp.kernels.broadphase import obb_overlap
from sqwarp.kernels.superquadric import Types, precision_types, shape_funcs

STATUS_NONE = 0
STATUS_CONTACT = 1
FLAG_FALLBACK = 1
FLAG_FAILED = 2
# ``info`` packs the flags (bits 0-1) and the Newton iterations of both solves (bits 2 and up) into one int32
INFO_ITER_SHIFT = 2

# Counters in the ``stats`` array (int32): failures after fallback and fallbacks run.
STAT_FAILURES = 0
STAT_FALLBACKS = 1


@dataclass(frozen=True)
class NarrowphaseSettings:
    """Iteration limits and tolerances of the deepest-point solver."""

    max_iter: int = 30
    """Newton iterations for the direct (warm or centre-line) solve."""
    tol: float = 2.0e-5
    """Convergence: sine of the angle between grad N_B and -grad N_A (float32 floor is about 1e-6)."""
    tol_stall: float = 1.0e-3
    """Accepted when the line search can no longer decrease f (float32 resolution) and the sine is below this
    (0.06 degrees of normal error)."""
    stages: int = 8
    """Homotopy stages of the fallback."""
    stage_iter: int = 12
    """Newton iterations per intermediate homotopy stage (the final stage gets ``max_iter``)."""


# Round-off allowance of one evaluation of the objective f = N_B, relative to |f| (about 8 ulp): the Armijo test
# accepts steps within it, and the stall tests treat decreases below it as no decrease.
_RESOLUTION = {"float32": 1.0e-6, "float64": 2.0e-15}


@dataclass(frozen=True)
class _Helpers:
    tangent_basis: object
    finite3: object
    lerp_shape: object


_HELPERS: dict[str, _Helpers] = {}


def _helpers(T: Types) -> _Helpers:
    """Small device functions of one precision (cached)."""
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

    h = _Helpers(_tangent_basis, _finite3, _lerp_shape)
    _HELPERS[T.name] = h
    return h


def _make_solver(fa, fb):
    """Newton-on-the-surface solver for one pair of function sets (A's and B's exponent classes, one precision)."""
    T = fa.types
    scalar, vec3, vec2, mat33 = T.scalar, T.vec3, T.vec2, T.mat33
    h = _helpers(T)
    _tangent_basis, _finite3 = h.tangent_basis, h.finite3
    RES = _RESOLUTION[T.name]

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


def _make_deepest(spec, general, settings: NarrowphaseSettings):
    T = spec.types
    scalar, vec3, vec2, mat33 = T.scalar, T.vec3, T.vec2, T.mat33
    h = _helpers(T)
    _finite3, _lerp_shape = h.finite3, h.lerp_shape
    solve_spec = _make_solver(spec, spec)
    solve_gen = _make_solver(general, general)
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
        if conv == 0:
            # homotopy from the volume-equivalent spheres, whose deepest point is on the centre line
            fb = 1
            yh = wp.normalize(c) * rA
            k = int(0)
            while k < STAGES:  # a dynamic loop: unrolling would inline the solver once per stage
                # the stage count as a codegen constant: in Warp 1.19, float64(<int closure constant>) inside this loop
                # retyped the constant, and the comparison with STAGES - 1 below failed to compile
                s = scalar(k + 1) / wp.static(scalar(STAGES))
                abcA_k, mnA_k = _lerp_shape(abcA, mnA, rA, s)
                abcB_k, mnB_k = _lerp_shape(abcB, mnB, rB, s)
                nit = STAGE_IT
                if k == STAGES - 1:
                    nit = MAX_IT
                yh, ck, itk, fk = solve_gen(
                    yh, abcA_k, mnA_k, abcB_k, mnB_k, M, t, nit, wp.static(scalar(TOL)), wp.static(scalar(TOL_STALL))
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


_GEOMETRY: dict = {}
_KERNELS: dict = {}


def make_pair_geometry(
    exponents: tuple[float, float] | None, settings: NarrowphaseSettings | None = None, precision: str = "float32"
):
    """Device function ``pair_geometry(p, ...)`` for one exponent class and precision: the contact geometry of
    pair-list slot ``p`` (bounding-sphere and box filters, both deepest-point solves, normal, overlap, curvature
    radii), updating the slot's warm start and the failure/fallback counters. Shared by the narrow-phase kernel
    (which stores every output) and the fused contact kernel (``contact_step.py``, which uses them at once).

    Returns ``(status, normal, overlap, point_a, point_b, radii, info)`` in float32: ``status`` 1 if touching;
    ``overlap`` the overlap if touching, else ``min(delta, 0)``, or 0 for pairs rejected by the filters or by the
    first solve (A's deepest point outside B: B's solve is skipped), whose other outputs are then zero; ``info``
    the packed flags and iterations (see ``INFO_ITER_SHIFT``)."""
    settings = settings or NarrowphaseSettings()
    key = (exponents, settings, precision)
    if key in _GEOMETRY:
        return _GEOMETRY[key]
    T = precision_types(precision)
    spec = shape_funcs(exponents, precision)
    general = shape_funcs(None, precision)
    deepest = _make_deepest(spec, general, settings)
    scalar, vec2, vec3, quat = T.scalar, T.vec2, T.vec3, T.quat
    WIDE = precision != "float32"

    @wp.func
    def pair_geometry(
        p: int,
        pair_i: wp.array(dtype=wp.int32),
        pair_j: wp.array(dtype=wp.int32),
        x: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.quat),
        semi_axes: wp.array(dtype=wp.vec3),
        exponents_: wp.array(dtype=wp.vec2),
        bounding_radius: wp.array(dtype=float),
        equivalent_radius: wp.array(dtype=float),
        warm_a: wp.array(dtype=wp.vec3),
        warm_b: wp.array(dtype=wp.vec3),
        warm_flag: wp.array(dtype=wp.int32),
        stats: wp.array(dtype=wp.int32),
    ):
        i = pair_i[p]
        j = pair_j[p]
        xa = x[i]
        xb = x[j]
        d = xb - xa
        zero3 = wp.vec3(0.0)
        if wp.length(d) >= bounding_radius[i] + bounding_radius[j]:
            return STATUS_NONE, zero3, float(0.0), zero3, zero3, wp.vec2(0.0), int(0)
        qa = q[i]
        qb = q[j]
        abcA = semi_axes[i]
        abcB = semi_axes[j]
        if obb_overlap(xa, qa, abcA, xb, qb, abcB) == 0:
            return STATUS_NONE, zero3, float(0.0), zero3, zero3, wp.vec2(0.0), int(0)
        # the solve's precision: the conversions below are identities in float32, widenings in float64
        qA = quat(qa)
        qB = quat(qb)
        if wp.static(WIDE):
            # a float32 unit quaternion is unit only to ~1e-7, and quat_to_matrix assumes |q| = 1
            qA = wp.normalize(qA)
            qB = wp.normalize(qB)
        XA = vec3(xa)
        XB = vec3(xb)
        D = XB - XA
        sA = vec3(abcA)
        sB = vec3(abcB)
        eA = vec2(exponents_[i])
        eB = vec2(exponents_[j])
        rA = scalar(equivalent_radius[i])
        rB = scalar(equivalent_radius[j])
        RA = wp.quat_to_matrix(qA)
        RB = wp.quat_to_matrix(qB)
        # A's body frame -> B's body frame: z = M y + t
        M = wp.transpose(RB) * RA
        t = -(wp.transpose(RB) * D)
        # warm_flag: bit 0 set if warm_a is a converged solution, bit 1 the same for warm_b
        wf = warm_flag[p]
        ya, ca, ita, fa_, fba = deepest(vec3(warm_a[p]), wf & 1, sA, eA, rA, sB, eB, rB, M, t)
        warm_a[p] = wp.vec3(ya)
        if fa_ >= scalar(1.0):
            # A's deepest point lies outside B: the pair is apart whatever B's solve gives (touching needs
            # N_B(y_A) < 1), so B's solve is skipped (in a dense pack 20-70 % of the filtered pairs are apart, each
            # costing a solve). warm_b keeps its last solution, still a point of B's surface.
            warm_flag[p] = ca | (wf & 2)
            if fba > 0:
                wp.atomic_add(stats, STAT_FALLBACKS, 1)
            inf0 = (FLAG_FALLBACK * fba) | (ita << INFO_ITER_SHIFT)
            return STATUS_NONE, zero3, float(0.0), zero3, zero3, wp.vec2(0.0), inf0
        # B's body frame -> A's body frame
        M2 = wp.transpose(M)
        t2 = wp.transpose(RA) * D
        yb, cb, itb, fb_, fbb = deepest(vec3(warm_b[p]), (wf >> 1) & 1, sB, eB, rB, sA, eA, rA, M2, t2)
        warm_b[p] = wp.vec3(yb)
        conv = ca * cb
        warm_flag[p] = ca | (cb << 1)
        NA, gA, HA = spec.gauge_hess(ya, sA, eA)
        NB, gB, HB = spec.gauge_hess(yb, sB, eB)
        na = RA * wp.normalize(gA)
        nb = RB * wp.normalize(gB)
        n = wp.normalize(na - nb)
        pa = XA + RA * ya
        pb = XB + RB * yb
        delta = wp.dot(pa - pb, n)
        fl = int(0)
        if fba + fbb > 0:
            fl = FLAG_FALLBACK
            wp.atomic_add(stats, STAT_FALLBACKS, 1)
        touching = fa_ < scalar(1.0) and delta > scalar(0.0)
        if conv == 0 and touching:
            # a failure matters only where the result is used as a contact; an unconverged solve of a separated
            # pair is continued from its warm start next step
            fl = fl | FLAG_FAILED
            wp.atomic_add(stats, STAT_FAILURES, 1)
        inf = fl | ((ita + itb) << INFO_ITER_SHIFT)
        ka = wp.abs(spec.mean_curvature(gA, HA))
        kb = wp.abs(spec.mean_curvature(gB, HB))
        tiny = scalar(1.0e-30)
        rr = wp.vec2(float(scalar(1.0) / wp.max(ka, tiny)), float(scalar(1.0) / wp.max(kb, tiny)))
        # outputs: rounded to float32 once (identities in float32)
        st = STATUS_NONE
        ov = float(wp.min(delta, scalar(0.0)))
        if touching:
            st = STATUS_CONTACT
            ov = float(delta)
        return st, wp.vec3(n), ov, wp.vec3(pa), wp.vec3(pb), rr, inf

    _GEOMETRY[key] = pair_geometry
    return pair_geometry


def make_narrowphase_kernel(
    exponents: tuple[float, float] | None, settings: NarrowphaseSettings | None = None, precision: str = "float32"
):
    """Kernel for one exponent class (``None``: mixed exponents read per particle), solving in ``precision``
    (``"float32"`` or ``"float64"``; the arrays are float32 either way), storing every output of
    :func:`make_pair_geometry`'s function. Cached per (class, settings, precision)."""
    settings = settings or NarrowphaseSettings()
    key = (exponents, settings, precision)
    if key in _KERNELS:
        return _KERNELS[key]
    geometry = make_pair_geometry(exponents, settings, precision)

    @wp.kernel(enable_backward=False)
    def narrowphase(
        pair_i: wp.array(dtype=wp.int32),
        pair_j: wp.array(dtype=wp.int32),
        pair_count: wp.array(dtype=wp.int32),
        x: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.quat),
        semi_axes: wp.array(dtype=wp.vec3),
        exponents_: wp.array(dtype=wp.vec2),
        bounding_radius: wp.array(dtype=float),
        equivalent_radius: wp.array(dtype=float),
        warm_a: wp.array(dtype=wp.vec3),
        warm_b: wp.array(dtype=wp.vec3),
        warm_flag: wp.array(dtype=wp.int32),
        # outputs
        status: wp.array(dtype=wp.int32),
        normal: wp.array(dtype=wp.vec3),
        overlap: wp.array(dtype=float),
        point_a: wp.array(dtype=wp.vec3),
        point_b: wp.array(dtype=wp.vec3),
        radii: wp.array(dtype=wp.vec2),
        info: wp.array(dtype=wp.int32),
        stats: wp.array(dtype=wp.int32),
    ):
        p = wp.tid()
        if p >= wp.min(pair_count[0], pair_i.shape[0]):
            return
        st, n, ov, pa, pb, rr, inf = geometry(
            p,
            pair_i,
            pair_j,
            x,
            q,
            semi_axes,
            exponents_,
            bounding_radius,
            equivalent_radius,
            warm_a,
            warm_b,
            warm_flag,
            stats,
        )
        status[p] = st
        overlap[p] = ov
        info[p] = inf
        normal[p] = n
        point_a[p] = pa
        point_b[p] = pb
        radii[p] = rr

    _KERNELS[key] = narrowphase
    return narrowphase


def launch_narrowphase(kernel, model, state, pairs, contacts) -> None:
    """Run the narrow phase over all slots of ``pairs`` (a ``PairList``), writing ``contacts`` (a
    ``ContactData``). No allocation, no host synchronisation."""
    wp.launch(
        kernel,
        dim=pairs.capacity,
        inputs=[
            pairs.pair_i,
            pairs.pair_j,
            pairs.pair_count,
            state.x,
            state.q,
            model.semi_axes,
            model.exponents,
            model.bounding_radius,
            model.equivalent_radius,
            contacts.warm_a,
            contacts.warm_b,
            contacts.warm_flag,
        ],
        outputs=[
            contacts.status,
            contacts.normal,
            contacts.overlap,
            contacts.point_a,
            contacts.point_b,
            contacts.radii,
            contacts.info,
            contacts.stats,
        ],
        device=model.device,
    )
