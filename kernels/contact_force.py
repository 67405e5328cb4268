# SPDX-License-Identifier: Apache-2.0
"""Hertz-Mindlin contact law with restitution-mapped damping and Coulomb friction with tangential history, and
the particle-particle force kernel that applies it to every touching pair (atomic adds on both bodies).

Law (Hertz-Mindlin, LIGGGHTS/Tsuji form; docs/references.md), for overlap delta > 0 and effective radius R*,
reduced mass m*, effective moduli E*, G*:

* normal elastic ``F_e = K delta^(3/2)``, ``K = 4/3 E* sqrt(R*)``;
* normal damping ``F_d = -c_n v_n`` with ``c_n = D sqrt(K m*) delta^(1/4)``, ``D = sqrt(5) |beta|``,
  ``beta = ln e / sqrt(ln^2 e + pi^2)``; ``v_n`` is the normal relative velocity (negative approaching);
* optional tension clamp: ``F_n = max(F_e + F_d, 0)``;
* tangential spring ``k_t = 8 G* sqrt(R* delta)`` on the history displacement ``xi`` (world frame), which is
  first rotated into the current tangent plane keeping its length, then incremented by ``v_t dt``;
  tangential damping ``c_t = D sqrt(2/3) sqrt(k_t m*)`` (= 2 sqrt(5/6) |beta| sqrt(k_t m*));
* Coulomb cap ``|F_t| <= mu F_n``: when the spring force ``-k_t xi`` exceeds it the contact slides: the spring
  is shortened to carry exactly ``mu F_n`` and the dashpot is dropped (LIGGGHTS' rule; keeping the dashpot in
  the reset spring would reverse the spring at the start of a fast sliding impact, when the dashpot dominates);
  otherwise spring plus dashpot are capped at ``mu F_n``.

Energy bookkeeping: each call returns the energy dissipated during the step, the normal damping work
``-F_d v_n dt`` (the damping force actually applied, after the clamp) plus the tangential work not stored in the
spring, ``-F_t . v_t dt - (E_s,new - E_s,old)`` with ``E_s = k_t |xi|^2 / 2``. It also returns the elastic energy
stored in the contact, ``2/5 F_e delta + E_s``.

Rolling resistance (optional, ``material.rolling_friction``, off by default as in the reference study): a
constant directional torque ``mu_r R* F_n`` against the relative rotation (``rolling_torque``). Without it an
isolated sphere on a frictional floor rolls for ever, which is why the run-to-rest criterion looks at the
deposit only.

Contact radius: each body's curvature radius ``1/|K_mean|`` at its own contact point is clamped to
``[r_min, r_max] x r_v`` (r_v its volume-equivalent radius; MFiX's [0.3, 10] by default), and
``R* = R_A R_B / (R_A + R_B)``, every step (MFiX) or, with ``law.radius_at_onset``
(``Material.curvature_radius_update = "onset"``), once at a contact's first touching step, kept in the slot's
``hist_rs`` until the contact ends (a constant stiffness per contact: the Hertz force is then a potential force).
"""

from __future__ import annotations

import warp as wp
from sqwarp.kernels.bundles import PairContacts, Pairs, Particles, ParticleState, bundle
from sqwarp.kernels.integrate import deterministic_options
from sqwarp.kernels.narrowphase import STATUS_CONTACT


@wp.struct
class ContactLaw:
    """Constants of one contact family (particle-particle or particle-wall)."""

    E_star: float
    """Effective Young's modulus E* [Pa]."""
    G_star: float
    """Effective shear modulus G* [Pa]."""
    damping: float
    """sqrt(5) |beta(e)| [-]."""
    friction: float
    """Coulomb coefficient mu [-]."""
    r_min: float
    """Lower clamp of a curvature radius, in units of the volume-equivalent radius [-]."""
    r_max: float
    """Upper clamp of a curvature radius, in units of the volume-equivalent radius [-]."""
    clamp_tension: int
    """1: the normal force is clamped at zero."""
    rolling: float
    """Rolling-resistance coefficient mu_r [-] (0: off)."""
    radius_at_onset: int
    """1: R* is evaluated at a contact's first touching step and kept (``hist_rs``) until it ends; 0: every step."""


@wp.func
def clamp_radius(r: float, r_eq: float, law: ContactLaw) -> float:
    """Curvature radius [m] clamped to [r_min, r_max] times the volume-equivalent radius."""
    return wp.clamp(r, law.r_min * r_eq, law.r_max * r_eq)


@wp.func
def rolling_torque(w_rel: wp.vec3, fn: float, r_star: float, inertia_scale: float, dt: float, law: ContactLaw):
    """Constant directional rolling resistance (EPSD "type A"): a torque of magnitude ``mu_r R* F_n`` opposing the
    relative angular velocity ``w_rel`` [rad/s] of the body it acts on, limited so that in one step it can at most
    stop the relative rotation (``inertia_scale`` [kg m^2] / dt x |w_rel|), which keeps it from chattering at rest.
    Returns (torque [N m], dissipated energy over the step [J])."""
    wn = wp.length(w_rel)
    if law.rolling <= 0.0 or wn <= 0.0 or fn <= 0.0:
        return wp.vec3(0.0), 0.0
    m = wp.min(law.rolling * r_star * fn, inertia_scale * wn / dt)
    return -w_rel * (m / wn), m * wn * dt


@wp.func
def hertz_stiffness(r_star: float, law: ContactLaw) -> float:
    """Hertz normal stiffness ``K = 4/3 E* sqrt(R*)`` [N/m^1.5] (elastic force ``K delta^1.5``)."""
    return 4.0 / 3.0 * law.E_star * wp.sqrt(r_star)


@wp.func
def pair_radius(r_a: float, r_eq_a: float, r_b: float, r_eq_b: float, law: ContactLaw) -> float:
    """Effective radius ``R* = R_A R_B / (R_A + R_B)`` [m] of the two clamped curvature radii."""
    ra = clamp_radius(r_a, r_eq_a, law)
    rb = clamp_radius(r_b, r_eq_b, law)
    return ra * rb / (ra + rb)


@wp.func
def contact_radius(r_star: float, rs_old: float, law: ContactLaw) -> float:
    """The R* [m] a touching contact uses this step: ``r_star`` (from the current curvature), or with
    ``law.radius_at_onset`` the value stored at the contact's first touching step (``rs_old`` > 0; 0 for a new
    contact)."""
    if law.radius_at_onset != 0 and rs_old > 0.0:
        return rs_old
    return r_star


@wp.func
def hertz_mindlin(
    delta: float,
    vn: float,
    vt: wp.vec3,
    n: wp.vec3,
    xi_old: wp.vec3,
    es_old: float,
    r_star: float,
    m_star: float,
    dt: float,
    law: ContactLaw,
):
    """One step of the contact law (see the module docstring).

    Args:
        delta: overlap [m], > 0.
        vn: normal relative velocity of the body the force acts on, along ``n`` [m/s] (< 0 approaching).
        vt: tangential relative velocity [m/s] (perpendicular to ``n``).
        n: unit normal, pointing towards the body the force acts on.
        xi_old: tangential history displacement from the previous step [m].
        es_old: spring energy stored at the previous step [J].
        r_star: effective radius [m]. m_star: reduced mass [kg]. dt: time step [s].

    Returns:
        (F_n [N] >= 0 unless tension is allowed, F_t [N] vec3, xi_new [m], es_new [J], dissipated [J],
        elastic energy [J]).
    """
    sd = wp.sqrt(delta)
    K = hertz_stiffness(r_star, law)
    fe = K * delta * sd
    cn = law.damping * wp.sqrt(K * m_star) * wp.sqrt(sd)
    fn = fe - cn * vn
    if law.clamp_tension != 0:
        fn = wp.max(fn, 0.0)
    fd = fn - fe  # damping force actually applied
    # tangential history: rotate into the current tangent plane, keep its length
    xi = xi_old - n * wp.dot(xi_old, n)
    lo = wp.length(xi_old)
    lp = wp.length(xi)
    if lp > 0.0:
        xi = xi * (lo / lp)
    xi = xi + vt * dt
    kt = 8.0 * law.G_star * wp.sqrt(r_star * delta)
    ct = law.damping * wp.sqrt(2.0 / 3.0) * wp.sqrt(kt * m_star)
    fc = law.friction * wp.max(fn, 0.0)
    fs = -(xi * kt)
    fsn = wp.length(fs)
    ft = fs - vt * ct
    if fsn > fc:
        # sliding: the spring is shortened to carry the Coulomb force alone (LIGGGHTS' rule); the dashpot is
        # dropped so the force never exceeds mu F_n and never points along the slip
        xi = xi * (fc / fsn)
        ft = fs * (fc / fsn)
    else:
        ftn = wp.length(ft)
        if ftn > fc:
            ft = ft * (fc / ftn)
    es = 0.5 * kt * wp.dot(xi, xi)
    diss = -fd * vn * dt - wp.dot(ft, vt) * dt - (es - es_old)
    elastic = 0.4 * fe * delta + es
    return fn, ft, xi, es, diss, elastic


@wp.func
def pair_contact_force(
    i: int,
    j: int,
    n: wp.vec3,
    delta: float,
    c: wp.vec3,
    rr: wp.vec2,
    particles: Particles,
    state: ParticleState,
    law: ContactLaw,
    dt: float,
    xi_old: wp.vec3,
    es_old: float,
    rs_old: float,
):
    """Contact law of one touching pair (i, j): normal ``n`` from i to j, overlap ``delta`` [m] > 0, contact point
    ``c`` [m] (world), curvature radii ``rr`` of i and j [m] (unclamped), tangential history ``xi_old`` [m], its
    energy ``es_old`` [J] and the stored contact radius ``rs_old`` [m] (0 for a new contact; see
    :func:`contact_radius`). Adds the forces and torques on both bodies and the dissipated energy (half to each)
    to ``state``'s accumulators with atomics. Returns (F_n [N], xi_new [m], es_new [J], elastic energy [J]: Hertz
    2/5 F_e delta plus es_new, R* used [m])."""
    ra = c - state.x[i]
    rb = c - state.x[j]
    vrel = (state.v[j] + wp.cross(state.w[j], rb)) - (state.v[i] + wp.cross(state.w[i], ra))
    vn = wp.dot(vrel, n)
    vt = vrel - n * vn
    r_eq = particles.equivalent_radius
    r_star = contact_radius(pair_radius(rr[0], r_eq[i], rr[1], r_eq[j], law), rs_old, law)
    mi = particles.mass[i]
    mj = particles.mass[j]
    m_star = mi * mj / (mi + mj)
    fn, ft, xi, es, diss, el = hertz_mindlin(delta, vn, vt, n, xi_old, es_old, r_star, m_star, dt, law)
    fb = n * fn + ft  # force on B
    wp.atomic_add(state.f, j, fb)
    wp.atomic_sub(state.f, i, fb)
    # rolling resistance on the relative rotation (reduced moment of inertia ~ m* r_v^2 sets the step limit)
    ri = r_eq[i]
    mr, dr = rolling_torque(state.w[j] - state.w[i], fn, r_star, 0.4 * m_star * ri * ri, dt, law)
    wp.atomic_add(state.t, j, wp.cross(rb, fb) + mr)
    wp.atomic_sub(state.t, i, wp.cross(ra, fb) + mr)
    half = wp.float64(0.5) * wp.float64(diss + dr)
    wp.atomic_add(state.dissipated, i, half)
    wp.atomic_add(state.dissipated, j, half)
    return fn, xi, es, el, r_star


@wp.func
def slot_contact_law(
    p: int,
    status: int,
    n: wp.vec3,
    delta: float,
    c: wp.vec3,
    rr: wp.vec2,
    pairs: Pairs,
    particles: Particles,
    state: ParticleState,
    contacts: PairContacts,
    law: ContactLaw,
    dt: float,
):
    """The contact-law stage of pair-list slot ``p`` given its geometry (shared by the two-kernel path and the
    fused kernel): a touching pair (``status`` 1) gets :func:`pair_contact_force` and stores its new tangential
    history, contact radius, normal force and elastic energy in ``contacts``; any other slot has them
    cleared."""
    # hist_rs is read and written only where R* is kept from the onset (a uniform branch: the default rule
    # costs no memory traffic for it)
    if status != STATUS_CONTACT:
        contacts.hist_xi[p] = wp.vec3(0.0)
        contacts.hist_es[p] = 0.0
        if law.radius_at_onset != 0:
            contacts.hist_rs[p] = 0.0
        contacts.normal_force[p] = 0.0
        contacts.elastic[p] = 0.0
        return
    rs_old = float(0.0)
    if law.radius_at_onset != 0:
        rs_old = contacts.hist_rs[p]
    fn, xi, es, el, rs = pair_contact_force(
        pairs.pair_i[p],
        pairs.pair_j[p],
        n,
        delta,
        c,
        rr,
        particles,
        state,
        law,
        dt,
        contacts.hist_xi[p],
        contacts.hist_es[p],
        rs_old,
    )
    contacts.hist_xi[p] = xi
    contacts.hist_es[p] = es
    if law.radius_at_onset != 0:
        contacts.hist_rs[p] = rs
    contacts.normal_force[p] = fn
    contacts.elastic[p] = el


_PAIR_FORCE_KERNELS: dict = {}


def make_pair_forces_kernel(deterministic: bool = False):
    """The pair-force kernel of the two-kernel path, in Warp's deterministic mode if asked (cached): the contact
    law of every slot from the geometry the narrow-phase kernel stored in ``contacts``."""
    if deterministic in _PAIR_FORCE_KERNELS:
        return _PAIR_FORCE_KERNELS[deterministic]

    @wp.kernel(enable_backward=False, **deterministic_options(deterministic))
    def pair_forces(
        pairs: Pairs, particles: Particles, state: ParticleState, contacts: PairContacts, law: ContactLaw, dt: float
    ):
        p = wp.tid()
        if p >= wp.min(pairs.pair_count[0], pairs.pair_i.shape[0]):
            return
        c = 0.5 * (contacts.point_a[p] + contacts.point_b[p])
        slot_contact_law(
            p,
            int(contacts.status[p]),
            contacts.normal[p],
            contacts.overlap[p],
            c,
            contacts.radii[p],
            pairs,
            particles,
            state,
            contacts,
            law,
            dt,
        )

    _PAIR_FORCE_KERNELS[deterministic] = pair_forces
    return pair_forces


pair_forces = make_pair_forces_kernel(False)


def make_contact_law(
    E_star: float,
    G_star: float,
    damping: float,
    friction: float,
    r_min: float,
    r_max: float,
    clamp_tension: bool,
    rolling: float = 0.0,
    radius_at_onset: bool = False,
) -> ContactLaw:
    """Fill a :class:`ContactLaw` struct (host)."""
    law = ContactLaw()
    law.E_star = float(E_star)
    law.G_star = float(G_star)
    law.damping = float(damping)
    law.friction = float(friction)
    law.r_min = float(r_min)
    law.r_max = float(r_max)
    law.clamp_tension = 1 if clamp_tension else 0
    law.rolling = float(rolling)
    law.radius_at_onset = 1 if radius_at_onset else 0
    return law


def launch_pair_forces(model, state, pairs, contacts, law: ContactLaw, dt: float, deterministic: bool = False) -> None:
    """Apply the contact law to every touching pair, adding forces and torques to ``state.f``/``state.t``."""
    wp.launch(
        make_pair_forces_kernel(deterministic),
        dim=pairs.capacity,
        inputs=[
            bundle(Pairs, pairs),
            bundle(Particles, model),
            bundle(ParticleState, state),
            bundle(PairContacts, contacts),
            law,
            float(dt),
        ],
        device=model.device,
    )
