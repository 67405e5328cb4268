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

The narrow phase is three algorithms, a module each:

* ``deepest_point.py``: the deepest-point solve, Newton's method on A's surface from the pair's warm start or the
  centre-line point, with a homotopy fallback from the volume-equivalent spheres;
* ``common_normal.py``: the optional refinement of a touching pair to the common normal
  (``NarrowphaseSettings.common_normal``, ``Solver(contact_geometry="common_normal")``), an energy-conserving
  contact geometry;
* this module: the assembly of a pair's geometry from them (:func:`make_pair_geometry`): the bounding-sphere and
  box filters, the separating-axis cull of pairs that stay apart, both solves (B's skipped where A's deepest point
  lies outside B), the normal, overlap and curvature radii above, the warm starts and flags, and the narrow-phase
  kernel that stores them (the solver's contact stage, ``contact_step.py``, calls the same device functions).

A solve that has not converged after the fallback is flagged and counted as a failure only if its result is a
contact (its forces are applied); for a separated pair it is simply continued from its warm start next step.

Precision: the solve runs in float32 (default) or float64 (``make_narrowphase_kernel(..., precision=...)``), from
one source (``superquadric.py`` explains how). The kernel's arrays are float32 either way: in float64 the inputs
of a pair (positions, unit quaternions, renormalised in float64, semi-axes, exponents, equivalent radii, warm
starts) are widened once after the float32 bounding-sphere and box tests, and the outputs rounded once at the
end.

(No ``from __future__ import annotations``: see ``superquadric.py``.)
"""

from dataclasses import dataclass

import warp as wp
from sqwarp.kernels.broadphase import obb_overlap
from sqwarp.kernels.bundles import PairContacts, Pairs, Particles, ParticleState, bundle
from sqwarp.kernels.common_normal import make_common_normal_geometry
from sqwarp.kernels.deepest_point import make_deepest
from sqwarp.kernels.superquadric import Types, precision_types, shape_funcs

STATUS_NONE = 0
STATUS_CONTACT = 1
# returned (never stored) by the direct-solve half of the deferred-fallback stage (``make_pair_stages``) for a pair
# whose direct solve failed: nothing was written, the pair is left to the pass with the fallback
STATUS_DEFERRED = -1
# what the prefilter of a pair (``make_pair_stages``) decides
PREFILTER_PENDING = 0  # the pair needs the solves
PREFILTER_FILTERED = 1  # the bounding-sphere or box filter rejects it
PREFILTER_CULLED = 2  # the separating-axis cull proves it apart
FLAG_FALLBACK = 1
FLAG_FAILED = 2
FLAG_CN_UNCONVERGED = 4
FLAG_CULLED = 8  # no solve: the separating-axis cull proved the pair apart (NarrowphaseSettings.separating_axis_cull)
# ``info`` packs the flags (bits 0-3) and the Newton iterations of both solves (bits 4 and up) into one int32
INFO_ITER_SHIFT = 4
# ``warm_flag`` (int8, persistent per slot): bit 0 warm_a is a converged solution, bit 1 warm_b is, bit 2 the pair
# was apart at its last evaluation (the separating-axis cull is tried only then)
WARM_A = 1
WARM_B = 2
WARM_APART = 4
# the cull's margin, relative to rA + rB (equivalent radii): far above the float32 round-off of the separation
# (about 20 operations on lengths of order rA + rB, 1e-6 of it at most), far below any gap that matters
CULL_MARGIN = 1.0e-5

# Counters in the ``stats`` array (int32): failures after fallback, fallbacks run, and common-normal refinements
# that stopped short of their tolerance (their pair keeps the last iterate).
STAT_FAILURES = 0
STAT_FALLBACKS = 1
STAT_CN_UNCONVERGED = 2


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
    common_normal: bool = False
    """Refine each touching pair's geometry from the deepest points to the common normal (see the module
    docstring): an energy-conserving contact geometry, at the cost of a few more Newton iterations per contact."""
    separating_axis_cull: bool = True
    """Skip the solves of a pair that was apart at its last evaluation while a separating axis still proves it
    apart: A's outward normal at its stored deepest point (``WARM_APART`` in ``warm_flag``). A rigorous test (the
    separating-axis theorem, with a round-off margin), so it never drops a contact; the pair's warm start is kept
    until the test fails. In a settled pack most pair-list slots hold pairs that are apart."""
    common_normal_iter: int = 8
    """Newton iterations of the common-normal refinement."""
    common_normal_tol: float = 1.0e-3
    """Convergence of the refinement: tangential offset of the two witness points below this fraction of the
    overlap (plus the precision's resolution of the contact points), or a predicted change of the overlap below
    1e-3 of this fraction of it."""


@wp.func
def oct_encode(v: wp.vec3) -> wp.vec2:
    """Direction of ``v`` (any length, nonzero) as two float32 coordinates: the octahedral map, ``v / |v|_1``
    projected onto the plane z = 0, with the lower half folded over the diagonals. Exact to float32 round-off of
    the direction (about 1e-7 rad); a zero or non-finite ``v`` gives (0, 0), which decodes to +z. Used to store
    warm starts in 8 bytes (``oct_decode``)."""
    s = wp.abs(v[0]) + wp.abs(v[1]) + wp.abs(v[2])
    if not (s > 0.0 and s < 3.0e38):
        return wp.vec2(0.0, 0.0)
    px = v[0] / s
    py = v[1] / s
    if v[2] < 0.0:
        sx = 1.0
        if px < 0.0:
            sx = -1.0
        sy = 1.0
        if py < 0.0:
            sy = -1.0
        ox = (1.0 - wp.abs(py)) * sx
        oy = (1.0 - wp.abs(px)) * sy
        px = ox
        py = oy
    return wp.vec2(px, py)


@wp.func
def oct_decode(e: wp.vec2) -> wp.vec3:
    """Inverse of ``oct_encode``: a vector in the encoded direction with unit 1-norm (not unit length: its
    users project it radially, e.g. onto a superquadric's surface by its degree-one gauge)."""
    x = e[0]
    y = e[1]
    z = 1.0 - wp.abs(x) - wp.abs(y)
    if z < 0.0:
        sx = 1.0
        if x < 0.0:
            sx = -1.0
        sy = 1.0
        if y < 0.0:
            sy = -1.0
        x = (1.0 - wp.abs(e[1])) * sx
        y = (1.0 - wp.abs(e[0])) * sy
    return wp.vec3(x, y, z)


_STAGES: dict = {}
_GEOMETRY: dict = {}
_KERNELS: dict = {}


@wp.func
def _no_contact(status: int, info: int):
    """The outputs of a slot with no contact geometry (see :func:`make_pair_geometry`): ``status``, zero normal,
    overlap, points and radii, and ``info``."""
    zero3 = wp.vec3(0.0)
    return status, zero3, float(0.0), zero3, zero3, wp.vec2(0.0), info


def _make_setup(T: Types):
    """Device functions of a pair's data in the solve's precision ``T``: ``frames(xa, xb, qa, qb, sa, sb, ea, eb,
    ra, rb)`` from the float32 centres, quaternions, semi-axes, exponents and equivalent radii of A and B, and
    ``setup(p, pairs, particles, state)`` of the pair in slot ``p``, both returning ``(XA, XB, D, sA, sB, eA, eB,
    rA, rB, RA, RB, M, t)``: centres, ``D = XB - XA``, semi-axes, exponents, equivalent radii, rotations and the
    frames (A's body frame -> B's: ``z = M y + t``)."""
    scalar, vec2, vec3, quat = T.scalar, T.vec2, T.vec3, T.quat
    WIDE = T.name != "float32"

    @wp.func
    def frames(
        xa: wp.vec3,
        xb: wp.vec3,
        qa: wp.quat,
        qb: wp.quat,
        sa: wp.vec3,
        sb: wp.vec3,
        ea: wp.vec2,
        eb: wp.vec2,
        ra: float,
        rb: float,
    ):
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
        sA = vec3(sa)
        sB = vec3(sb)
        eA = vec2(ea)
        eB = vec2(eb)
        rA = scalar(ra)
        rB = scalar(rb)
        RA = wp.quat_to_matrix(qA)
        RB = wp.quat_to_matrix(qB)
        # A's body frame -> B's body frame: z = M y + t
        M = wp.transpose(RB) * RA
        t = -(wp.transpose(RB) * D)
        return XA, XB, D, sA, sB, eA, eB, rA, rB, RA, RB, M, t

    @wp.func
    def setup(p: int, pairs: Pairs, particles: Particles, state: ParticleState):
        i = pairs.pair_i[p]
        j = pairs.pair_j[p]
        return frames(
            state.x[i],
            state.x[j],
            state.q[i],
            state.q[j],
            particles.semi_axes[i],
            particles.semi_axes[j],
            particles.exponents[i],
            particles.exponents[j],
            particles.equivalent_radius[i],
            particles.equivalent_radius[j],
        )

    return frames, setup


def _make_prefilter(spec, frames, cull: bool):
    """Device function ``prefilter(p, pairs, particles, state, contacts) -> int``: ``PREFILTER_PENDING`` if the
    pair in slot ``p`` needs the solves, ``PREFILTER_FILTERED`` if the bounding-sphere or box filter rejects it,
    ``PREFILTER_CULLED`` if the separating-axis cull (with ``cull``) proves it apart. Reads only; the cull reuses
    the filters' loads (``frames`` of :func:`_make_setup`)."""
    scalar, vec3 = spec.types.scalar, spec.types.vec3
    CULL = bool(cull)

    @wp.func
    def prefilter(p: int, pairs: Pairs, particles: Particles, state: ParticleState, contacts: PairContacts) -> int:
        i = pairs.pair_i[p]
        j = pairs.pair_j[p]
        xa = state.x[i]
        xb = state.x[j]
        if wp.length(xb - xa) >= particles.bounding_radius[i] + particles.bounding_radius[j]:
            return PREFILTER_FILTERED
        qa = state.q[i]
        qb = state.q[j]
        sa = particles.semi_axes[i]
        sb = particles.semi_axes[j]
        if obb_overlap(xa, qa, sa, xb, qb, sb) == 0:
            return PREFILTER_FILTERED
        if wp.static(CULL):
            wf = int(contacts.warm_flag[p])
            if (wf & (WARM_A | WARM_APART)) == (WARM_A | WARM_APART):
                ea = particles.exponents[i]
                eb = particles.exponents[j]
                ra = particles.equivalent_radius[i]
                rb = particles.equivalent_radius[j]
                XA, XB, D, sA, sB, eA, eB, rA, rB, RA, RB, M, t = frames(xa, xb, qa, qb, sa, sb, ea, eb, ra, rb)
                # separating axis n = A's outward normal at its stored deepest point (the direction in which A
                # came closest to B at the last solve). By the separating-axis theorem the convex bodies are
                # apart if o(n) = h_A(n) + h_B(-n) - n . (x_B - x_A) < 0 (h: support functions, exact for any
                # unit n). grad N_A is degree-0 homogeneous, so it is the same at the stored direction as at the
                # surface point in it, and by Euler's relation (y . grad N_A = N_A = 1 there) h_A(n) =
                # 1 / |grad N_A|. The direction is scaled to A's size first so that powers of it stay in range.
                yw = vec3(oct_decode(contacts.warm_a[p])) * rA
                Nw, gw = spec.gauge_grad(yw, sA, eA)
                glen = wp.length(gw)
                nA = gw / glen
                nB = -(M * nA)  # -n in B's body frame
                sep = scalar(1.0) / glen + wp.dot(nB, spec.support(nB, sB, eB)) - wp.dot(RA * nA, D)
                if sep < -wp.static(scalar(CULL_MARGIN)) * (rA + rB):
                    # still apart: no solve; the warm start and its flags are kept for the next step
                    return PREFILTER_CULLED
        return PREFILTER_PENDING

    return prefilter


def _make_point_geometry(spec):
    """Device functions of the geometry the two deepest points define (module docstring), in the solve's
    precision: ``points(ya, yb, XA, XB, sA, sB, eA, eB, RA, RB) -> (n, pa, pb, delta, gA, HA, gB, HB)`` (normal,
    world points, overlap, and the gauges' gradients and Hessians at the points, body frames) and
    ``curvature_radii(gA, HA, gB, HB) -> vec2`` (``1/|K_mean|`` of each surface, float32)."""
    T = spec.types
    scalar, vec2, vec3, mat33 = T.scalar, T.vec2, T.vec3, T.mat33

    @wp.func
    def points(ya: vec3, yb: vec3, XA: vec3, XB: vec3, sA: vec3, sB: vec3, eA: vec2, eB: vec2, RA: mat33, RB: mat33):
        NA, gA, HA = spec.gauge_hess(ya, sA, eA)
        NB, gB, HB = spec.gauge_hess(yb, sB, eB)
        na = RA * wp.normalize(gA)
        nb = RB * wp.normalize(gB)
        n = wp.normalize(na - nb)
        pa = XA + RA * ya
        pb = XB + RB * yb
        delta = wp.dot(pa - pb, n)
        return n, pa, pb, delta, gA, HA, gB, HB

    @wp.func
    def curvature_radii(gA: vec3, HA: mat33, gB: vec3, HB: mat33):
        ka = wp.abs(spec.mean_curvature(gA, HA))
        kb = wp.abs(spec.mean_curvature(gB, HB))
        tiny = scalar(1.0e-30)
        return wp.vec2(float(scalar(1.0) / wp.max(ka, tiny)), float(scalar(1.0) / wp.max(kb, tiny)))

    return points, curvature_radii


def _make_solve(spec, setup, deepest, refine, defer: bool):
    """Device function ``solve(p, pairs, particles, state, contacts)``: both deepest-point solves (``deepest``,
    ``deepest_point.make_deepest``) and the geometry of the pair in slot ``p`` that the prefilter passed, refined to
    the common normal by ``refine`` (``common_normal.make_common_normal_geometry``; None: not refined), with
    :func:`make_pair_geometry`'s outputs. With ``defer`` (``deepest`` built without the fallback) a pair whose
    direct solve fails returns ``STATUS_DEFERRED`` having written nothing, its warm starts included, so that the
    pass that then runs it with the fallback starts from the same data as the one-pass stage does."""
    scalar, vec3 = spec.types.scalar, spec.types.vec3
    DEFER = bool(defer)
    COMMON = refine is not None
    points, curvature_radii = _make_point_geometry(spec)

    @wp.func
    def solve(p: int, pairs: Pairs, particles: Particles, state: ParticleState, contacts: PairContacts):
        XA, XB, D, sA, sB, eA, eB, rA, rB, RA, RB, M, t = setup(p, pairs, particles, state)
        # warm_flag: WARM_A, WARM_B (converged warm starts), WARM_APART (apart at the last evaluation); the warm
        # starts are stored as directions (octahedral, 8 bytes): the solve projects its start radially onto the
        # surface anyway
        wf = int(contacts.warm_flag[p])
        # B's body frame -> A's body frame, formed before A's solve so that RA and D need not stay live
        # through it (registers: bench/cuda_codegen.py)
        M2 = wp.transpose(M)
        t2 = wp.transpose(RA) * D
        ya, ca, ita, fa_, fba = deepest(vec3(oct_decode(contacts.warm_a[p])), wf & 1, sA, eA, rA, sB, eB, rB, M, t)
        if wp.static(DEFER):
            if ca == 0:
                return _no_contact(STATUS_DEFERRED, 0)
        if fa_ >= scalar(1.0):
            # A's deepest point lies outside B: the pair is apart whatever B's solve gives (touching needs
            # N_B(y_A) < 1), so B's solve is skipped (in a dense pack 20-70 % of the filtered pairs are apart, each
            # costing a solve). warm_b keeps its last solution, still a point of B's surface.
            contacts.warm_a[p] = oct_encode(wp.vec3(ya))
            contacts.warm_flag[p] = wp.int8(ca | (wf & WARM_B) | WARM_APART)
            if fba > 0:
                wp.atomic_add(contacts.stats, STAT_FALLBACKS, 1)
            return _no_contact(STATUS_NONE, (FLAG_FALLBACK * fba) | (ita << INFO_ITER_SHIFT))
        wb = vec3(oct_decode(contacts.warm_b[p]))
        yb, cb, itb, fb_, fbb = deepest(wb, (wf >> 1) & 1, sB, eB, rB, sA, eA, rA, M2, t2)
        if wp.static(DEFER):
            if cb == 0:
                return _no_contact(STATUS_DEFERRED, 0)
        # A's warm start is stored only now: a deferred pair must find its slot as it was
        contacts.warm_a[p] = oct_encode(wp.vec3(ya))
        contacts.warm_b[p] = oct_encode(wp.vec3(yb))
        # the pair's data again for the geometry, read after the stores above (which the compiler must assume
        # may alias them), so that it is reloaded rather than kept in registers through both solves (on sm_90
        # 146 instead of 167 registers for the direct-solve kernel; the same values)
        XA, XB, D, sA, sB, eA, eB, rA, rB, RA, RB, M, t = setup(p, pairs, particles, state)
        conv = ca * cb
        n, pa, pb, delta, gA, HA, gB, HB = points(ya, yb, XA, XB, sA, sB, eA, eB, RA, RB)
        fl = int(0)
        if fba + fbb > 0:
            fl = FLAG_FALLBACK
            wp.atomic_add(contacts.stats, STAT_FALLBACKS, 1)
        touching = fa_ < scalar(1.0) and delta > scalar(0.0)
        apart = WARM_APART
        if touching:
            apart = 0
        contacts.warm_flag[p] = wp.int8(ca | (cb << 1) | apart)
        if wp.static(COMMON):
            if touching:
                n, pa, pb, delta, gA, HA, gB, HB, cc = refine(
                    n, pa, pb, delta, gA, HA, gB, HB, XA, D, sA, sB, eA, eB, rA, rB, RA, RB
                )
                if cc == 0:
                    fl = fl | FLAG_CN_UNCONVERGED
                    wp.atomic_add(contacts.stats, STAT_CN_UNCONVERGED, 1)
        if conv == 0 and touching:
            # a failure matters only where the result is used as a contact; an unconverged solve of a separated
            # pair is continued from its warm start next step
            fl = fl | FLAG_FAILED
            wp.atomic_add(contacts.stats, STAT_FAILURES, 1)
        inf = fl | ((ita + itb) << INFO_ITER_SHIFT)
        rr = curvature_radii(gA, HA, gB, HB)
        # outputs: rounded to float32 once (identities in float32)
        st = STATUS_NONE
        ov = float(wp.min(delta, scalar(0.0)))
        if touching:
            st = STATUS_CONTACT
            ov = float(delta)
        return st, wp.vec3(n), ov, wp.vec3(pa), wp.vec3(pb), rr, inf

    return solve


def _make_sphere_geometry(T: Types):
    """Device function ``spheres(p, pairs, particles, state)``: the closed-form geometry of two spheres (see
    :func:`make_pair_geometry`), in the precision ``T``, with its outputs."""
    scalar, vec3 = T.scalar, T.vec3

    @wp.func
    def spheres(p: int, pairs: Pairs, particles: Particles, state: ParticleState):
        i = pairs.pair_i[p]
        j = pairs.pair_j[p]
        xa = state.x[i]
        xb = state.x[j]
        if wp.length(xb - xa) >= particles.bounding_radius[i] + particles.bounding_radius[j]:
            return _no_contact(STATUS_NONE, 0)
        # two spheres: the deepest points lie on the centre line (closed form, in the solve's precision)
        SD = vec3(xb) - vec3(xa)
        dist = wp.length(SD)
        sn = vec3(scalar(0.0), scalar(0.0), scalar(1.0))  # coincident centres: any direction will do
        if dist > scalar(0.0):
            sn = SD / dist
        ra = scalar(particles.semi_axes[i][0])
        rb = scalar(particles.semi_axes[j][0])
        sdelta = ra + rb - dist
        if sdelta <= scalar(0.0):
            return _no_contact(STATUS_NONE, 0)
        spa = vec3(xa) + sn * ra
        spb = vec3(xb) - sn * rb
        srr = wp.vec2(float(ra), float(rb))
        return STATUS_CONTACT, wp.vec3(sn), float(sdelta), wp.vec3(spa), wp.vec3(spb), srr, int(0)

    return spheres


def make_pair_geometry(
    exponents: tuple[float, float] | None,
    settings: NarrowphaseSettings | None = None,
    precision: str = "float32",
    spheres: bool = False,
):
    """Device function ``pair_geometry(p, pairs, particles, state, contacts)`` (the bundles of ``bundles.py``) for
    one exponent class and precision: the contact geometry of pair-list slot ``p`` (bounding-sphere and box
    filters, the separating-axis cull, both deepest-point solves, normal, overlap, curvature radii), updating the
    slot's warm start and the failure/fallback counters in ``contacts``. Shared by the narrow-phase kernel (which
    stores every output) and the fused contact kernel (``contact_step.py``, which uses them at once). It is the
    prefilter (filters and cull) followed by the solve, the two halves that ``make_pair_stages`` returns for the
    compacted contact stage.

    With ``spheres`` (every particle a sphere: ``a = b = c``, ``m = n = 2``; ``Model.all_spheres``) the geometry
    is the closed form the deepest-point method converges to for two spheres: ``n = (x_B - x_A)/|x_B - x_A|``,
    ``p_A = x_A + a_A n``, ``p_B = x_B - a_B n``, ``delta = a_A + a_B - |x_B - x_A|``, radii ``(a_A, a_B)``, no
    iterations; the warm starts are neither read nor written.

    Returns ``(status, normal, overlap, point_a, point_b, radii, info)`` in float32: ``status`` 1 if touching;
    ``overlap`` the overlap if touching, else ``min(delta, 0)``, or 0 for pairs rejected by the filters, culled or
    rejected by the first solve (A's deepest point outside B: B's solve is skipped), whose other outputs are then
    zero; ``info`` the packed flags (``FLAG_CULLED`` for a culled pair) and iterations (see ``INFO_ITER_SHIFT``)."""
    settings = settings or NarrowphaseSettings()
    SPHERES = bool(spheres)
    key = (exponents, settings, precision, SPHERES)
    if key in _GEOMETRY:
        return _GEOMETRY[key]
    T = precision_types(precision)
    spec = shape_funcs(exponents, precision)
    general = shape_funcs(None, precision)
    frames, setup = _make_setup(T)
    refine = make_common_normal_geometry(spec, settings) if settings.common_normal else None
    prefilter = _make_prefilter(spec, frames, settings.separating_axis_cull)
    solve = _make_solve(spec, setup, make_deepest(spec, general, settings), refine, False)
    solve_direct = _make_solve(spec, setup, make_deepest(spec, general, settings, fallback=False), refine, True)
    sphere_geometry = _make_sphere_geometry(T)

    @wp.func
    def pair_geometry(p: int, pairs: Pairs, particles: Particles, state: ParticleState, contacts: PairContacts):
        if wp.static(SPHERES):
            return sphere_geometry(p, pairs, particles, state)
        code = prefilter(p, pairs, particles, state, contacts)
        if code == PREFILTER_FILTERED:
            return _no_contact(STATUS_NONE, 0)
        if code == PREFILTER_CULLED:
            return _no_contact(STATUS_NONE, FLAG_CULLED)
        return solve(p, pairs, particles, state, contacts)

    _GEOMETRY[key] = pair_geometry
    _STAGES[key] = (prefilter, solve, solve_direct)
    return pair_geometry


def make_pair_stages(
    exponents: tuple[float, float] | None,
    settings: NarrowphaseSettings | None = None,
    precision: str = "float32",
):
    """The two halves of :func:`make_pair_geometry`'s function (not for the closed-form spheres), for the compacted
    contact stage (``contact_step.py``), and the second half without the fallback: ``(prefilter, solve,
    solve_direct)``, each taking ``(p, pairs, particles, state, contacts)``.

    * ``prefilter(...) -> int``: ``PREFILTER_PENDING``, ``_FILTERED`` or ``_CULLED``; reads only.
    * ``solve(...)``: the solves and geometry of a pair the prefilter passed, with ``pair_geometry``'s outputs.
      ``pair_geometry`` is exactly ``prefilter``, then ``solve``.
    * ``solve_direct``: ``solve`` with the direct (warm or centre-line) solves only. Where one of them fails it
      returns status ``STATUS_DEFERRED`` and writes nothing (its warm starts included); ``solve`` run afterwards
      on that slot then gives exactly what it gives in one pass. Elsewhere the two agree: the fallback runs only
      where a direct solve failed. The homotopy fallback holds a second solver (general exponents) inline, which
      the GPU compiler allocates registers for in every thread even though few pairs need it (ptxas, sm_90,
      float32: 229-255 registers per thread with it, 142-168 without; ``bench/cuda_codegen.py``)."""
    settings = settings or NarrowphaseSettings()
    make_pair_geometry(exponents, settings, precision, False)
    return _STAGES[(exponents, settings, precision, False)]


def make_narrowphase_kernel(
    exponents: tuple[float, float] | None,
    settings: NarrowphaseSettings | None = None,
    precision: str = "float32",
    spheres: bool = False,
):
    """Kernel for one exponent class (``None``: mixed exponents read per particle), solving in ``precision``
    (``"float32"`` or ``"float64"``; the arrays are float32 either way), storing every output of
    :func:`make_pair_geometry`'s function in ``contacts`` (with ``spheres``, its closed form for all-sphere
    models). Cached per (class, settings, precision, spheres)."""
    settings = settings or NarrowphaseSettings()
    key = (exponents, settings, precision, bool(spheres))
    if key in _KERNELS:
        return _KERNELS[key]
    geometry = make_pair_geometry(exponents, settings, precision, spheres)

    @wp.kernel(enable_backward=False)
    def narrowphase(pairs: Pairs, particles: Particles, state: ParticleState, contacts: PairContacts):
        p = wp.tid()
        if p >= wp.min(pairs.pair_count[0], pairs.pair_i.shape[0]):
            return
        st, n, ov, pa, pb, rr, inf = geometry(p, pairs, particles, state, contacts)
        contacts.status[p] = wp.int8(st)
        contacts.overlap[p] = ov
        contacts.info[p] = inf
        contacts.normal[p] = n
        contacts.point_a[p] = pa
        contacts.point_b[p] = pb
        contacts.radii[p] = rr

    _KERNELS[key] = narrowphase
    return narrowphase


def launch_narrowphase(kernel, model, state, pairs, contacts) -> None:
    """Run the narrow phase over all slots of ``pairs`` (a ``PairList``), writing ``contacts`` (a
    ``ContactData`` with its geometry arrays). No allocation, no host synchronisation."""
    wp.launch(
        kernel,
        dim=pairs.capacity,
        inputs=[
            bundle(Pairs, pairs),
            bundle(Particles, model),
            bundle(ParticleState, state),
            bundle(PairContacts, contacts),
        ],
        device=model.device,
    )
