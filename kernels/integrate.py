# SPDX-License-Identifier: Apache-2.0
"""Rigid-body time integration of all particles, and the system's energy balance.

Scheme (one step of size ``dt``, forces and torques evaluated once at the start of the step):

* Translation, symplectic Euler: ``v += dt (f / m + g)``, then ``x += dt v`` with the new ``v``.
* Rotation. The state keeps the world-frame angular velocity ``w``; the integrator works with the body-frame
  angular momentum ``L_b``:

  1. ``R = R(q)`` (body to world), ``L_b = I (R^T w)`` (``I`` the principal moments, componentwise).
  2. Kick: ``L_b += dt R^T t`` (``t`` the world torque).
  3. Free-rotor drift over ``dt`` by the symmetric splitting of Dullweber, Leimkuhler & McLachlan (1997,
     J. Chem. Phys. 107, 5840), equivalent to NO_SQUISH: the kinetic energy ``T = sum_k L_k^2 / (2 I_k)`` is
     split into ``T_x + T_y + T_z``, each of which generates a rotation about one body axis ``k`` at the
     constant rate ``theta_k' = L_k / I_k``; the step is the palindrome
     ``R_x(dt/2) R_y(dt/2) R_z(dt) R_y(dt/2) R_x(dt/2)``. Under the sub-flow of axis ``k`` for a time ``h``
     (``theta = h L_k / I_k``):

     - the orientation is right-multiplied by the rotation about body axis ``k`` by ``+theta``
       (``dR/dt = R [omega_b]_x`` with ``omega_b = theta' e_k``), i.e. ``q <- q * quat(e_k, theta)``;
     - ``L_b`` is rotated about ``e_k`` by ``-theta`` (Euler's equation ``dL_b/dt = L_b x omega_b``: seen from
       the body, the fixed world vector ``L_w`` turns opposite to the body).

     Each sub-flow leaves ``L_w = R L_b`` unchanged, so the world angular momentum is conserved exactly (up to
     round-off) without torque, and a torque changes it by exactly ``dt t`` per step. The splitting is
     symplectic, time reversible and second order; its energy error stays bounded at O((|omega| dt)^2)
     without secular drift.
  4. ``q`` is renormalised and ``w = R(q_new) (L_b / I)``.

* ``lock_rotation`` (a per-run switch, specialised at code-generation time): orientations are left unchanged
  and ``w = 0``; torques are discarded.
* The force and torque accumulators ``f`` and ``t`` are cleared at the end of the step (fused "clear forces"),
  ready for the contact and wall kernels of the next step.

Precision: the state is float32, but steps 1-4 are evaluated in float64 inside the kernel and rounded once
when stored. Because the state holds ``w`` rather than ``L``, every step takes ``w`` into the body frame and
back out; in float32 that round trip (and the rounded ``cos`` of the small sub-step angles) changes ``|L|`` by
a small but *biased* amount each step. Measured on one torque-free body over 1e5 steps at
``|omega| dt = 5e-3``: ``|L|`` drifted linearly by +2e-2 with ``wp.quat_rotate``, by +1e-3 with a
scale-invariant float32 rotation, by -2e-5 with float64 frame changes but float32 sub-steps, and stays within
about 1e-5 (an unbiased random walk of the final roundings) with everything in float64. The cost is about 200
float64 operations and 10 float64 sin/cos per particle and step, small next to the contact stage on
data-centre GPUs.

Energies (:func:`compute_energies`) are accumulated in float64 with atomic adds into a 5-vector
``[potential, translational kinetic, rotational kinetic, dissipated, reserved (0)]`` [J].
"""

from __future__ import annotations

import functools

import numpy as np
import warp as wp

ENERGY_NAMES = ("potential", "kinetic_translational", "kinetic_rotational", "dissipated", "reserved")
"""Names of the entries of the energy vector filled by :func:`compute_energies`, in order."""


@wp.func
def to_vec3d(x: wp.vec3) -> wp.vec3d:
    """Widen a float32 vector to float64."""
    return wp.vec3d(wp.float64(x[0]), wp.float64(x[1]), wp.float64(x[2]))


@wp.func
def to_vec3(x: wp.vec3d) -> wp.vec3:
    """Round a float64 vector to float32 (once per component)."""
    return wp.vec3(wp.float32(x[0]), wp.float32(x[1]), wp.float32(x[2]))


@wp.func
def rotate_d(q: wp.quat, x: wp.vec3d, sign: wp.float64) -> wp.vec3d:
    """``R(q) x`` (``sign = 1``) or ``R(q)^T x`` (``sign = -1``) in float64, for a float32 quaternion ``q``
    (x, y, z, w) of any non-zero length.

    Evaluates ``((w^2 - u.u) x + 2 (u.x) u +- 2 w u x x) / |q|^2`` (``u`` the vector part), an exact
    rotation for any scale of ``q`` (``wp.quat_rotate`` assumes ``|q| = 1``). Float64 for the reason given in
    the module docstring.
    """
    u = wp.vec3d(wp.float64(q[0]), wp.float64(q[1]), wp.float64(q[2]))
    s = wp.float64(q[3])
    uu = wp.dot(u, u)
    two = wp.float64(2.0)
    r = (s * s - uu) * x + (two * wp.dot(u, x)) * u + (two * sign * s) * wp.cross(u, x)
    return r / (s * s + uu)


@wp.func
def body_frame(q: wp.quat, x: wp.vec3) -> wp.vec3d:
    """``R(q)^T x`` in float64 (world to body), see :func:`rotate_d`."""
    return rotate_d(q, to_vec3d(x), wp.float64(-1.0))


@wp.func
def rotor_substep(L: wp.vec3d, q: wp.quatd, I: wp.vec3d, k: int, h: wp.float64):
    """Exact flow of the kinetic-energy part ``L_k^2 / (2 I_k)`` over a time ``h`` [s], in float64.

    Args:
        L: Body-frame angular momentum [kg m^2/s].
        q: Body-to-world orientation (x, y, z, w).
        I: Principal moments [kg m^2].
        k: Body axis, 0, 1 or 2.
        h: Sub-step [s].

    Returns:
        ``(L', q')``: ``L`` rotated about body axis ``k`` by ``-theta`` and ``q * quat(e_k, +theta)``, with
        ``theta = h L_k / I_k`` [rad].
    """
    theta = h * L[k] / I[k]
    i = (k + 1) % 3
    j = (k + 2) % 3
    half = wp.float64(0.5)
    two = wp.float64(2.0)
    sh = wp.sin(half * theta)
    ch = wp.cos(half * theta)
    # sin(theta) and 1 - cos(theta) from the half angle, so that c^2 + s^2 = 1 to relative round-off even for
    # the small angles of a step (a rounded cos(theta) near 1 would bias |L|)
    s = two * sh * ch
    vc = two * sh * sh
    Li = L[i]
    Lj = L[j]
    Lr = wp.vec3d(L)
    # rotation by -theta about e_k acts on the cyclic pair (i, j)
    Lr[i] = Li + (s * Lj - vc * Li)
    Lr[j] = Lj - (s * Li + vc * Lj)
    axis = wp.vec3d(wp.float64(0.0))
    axis[k] = sh
    qk = wp.quatd(axis[0], axis[1], axis[2], ch)
    return Lr, q * qk


@functools.cache
def make_integrate_kernel(lock_rotation: bool) -> wp.Kernel:
    """Build the integration kernel for one value of ``lock_rotation`` (fixed at code generation).

    Args:
        lock_rotation: If true, orientations stay fixed, angular velocities are set to zero and torques are
            discarded.

    Returns:
        A kernel launched over the N particles with inputs ``inv_mass`` (N,) float32 [1/kg], ``inertia`` (N,)
        vec3 [kg m^2], ``gravity`` vec3 [m/s^2], ``dt`` float32 [s], and in/out arrays
        ``x``, ``x_res``, ``q``, ``v``, ``w``, ``f``, ``t`` (``f`` and ``t`` are cleared).
    """

    @wp.kernel(module="unique")
    def integrate_kernel(
        inv_mass: wp.array(dtype=wp.float32),
        inertia: wp.array(dtype=wp.vec3),
        gravity: wp.vec3,
        dt: float,
        # outputs
        x: wp.array(dtype=wp.vec3),
        x_res: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.quat),
        v: wp.array(dtype=wp.vec3),
        w: wp.array(dtype=wp.vec3),
        f: wp.array(dtype=wp.vec3),
        t: wp.array(dtype=wp.vec3),
    ):
        tid = wp.tid()
        vn = v[tid] + dt * (f[tid] * inv_mass[tid] + gravity)
        v[tid] = vn
        # compensated (Kahan) position update: the float32 rounding residual of x + dt v is carried to the next
        # step, so motions below the float32 spacing of x per step (slow creep far from the origin) still move
        xo = x[tid]
        y = dt * vn + x_res[tid]
        xn = xo + y
        x_res[tid] = y - (xn - xo)
        x[tid] = xn

        if wp.static(lock_rotation):
            w[tid] = wp.vec3(0.0)
        else:
            qi = q[tid]
            Id = to_vec3d(inertia[tid])
            hd = wp.float64(dt)
            # body-frame angular momentum after the torque kick
            L = wp.cw_mul(Id, body_frame(qi, w[tid])) + hd * body_frame(qi, t[tid])
            qd = wp.quatd(wp.float64(qi[0]), wp.float64(qi[1]), wp.float64(qi[2]), wp.float64(qi[3]))
            hh = wp.float64(0.5) * hd
            L, qd = rotor_substep(L, qd, Id, 0, hh)
            L, qd = rotor_substep(L, qd, Id, 1, hh)
            L, qd = rotor_substep(L, qd, Id, 2, hd)
            L, qd = rotor_substep(L, qd, Id, 1, hh)
            L, qd = rotor_substep(L, qd, Id, 0, hh)
            qd = wp.normalize(qd)
            qn = wp.quat(wp.float32(qd[0]), wp.float32(qd[1]), wp.float32(qd[2]), wp.float32(qd[3]))
            q[tid] = qn
            # w from the stored (rounded) orientation, so that the next step's R(q)^T undoes this R(q); divide
            # by I rather than multiply by the stored 1/I (I * fl(1/I) != 1 would bias the round trip)
            w[tid] = to_vec3(rotate_d(qn, wp.cw_div(L, Id), wp.float64(1.0)))

        f[tid] = wp.vec3(0.0)
        t[tid] = wp.vec3(0.0)

    return integrate_kernel


def integrate_particles(model, state, dt: float, *, lock_rotation: bool | None = None) -> None:
    """Advance ``state`` in place by one step ``dt`` [s] and clear its force and torque accumulators.

    Graph-capturable: launches one kernel, allocates nothing and does not synchronise. ``state.time`` is
    host bookkeeping and is not touched.

    Args:
        model: :class:`sqwarp.model.Model` (uses ``inv_mass``, ``inertia``, ``gravity``
            [m/s^2], ``lock_rotation``).
        state: :class:`sqwarp.state.State` on the model's device; ``x``, ``q``, ``v``, ``w`` are updated,
            ``f`` and ``t`` (world frame, [N] and [N m]) are read and zeroed.
        dt: Time step [s].
        lock_rotation: Overrides ``model.lock_rotation`` when not ``None``.
    """
    lock = model.lock_rotation if lock_rotation is None else bool(lock_rotation)
    n = state.particle_count
    if n == 0:
        return
    wp.launch(
        make_integrate_kernel(lock),
        dim=n,
        inputs=[model.inv_mass, model.inertia, wp.vec3(*model.gravity), float(dt)],
        outputs=[state.x, state.x_res, state.q, state.v, state.w, state.f, state.t],
        device=state.x.device,
    )


def deterministic_options(deterministic: bool) -> dict:
    """Keyword arguments of ``@wp.kernel`` for a kernel whose floating-point atomics must sum in a fixed order:
    its own Warp module compiled in Warp's deterministic mode (scatter, sort, reduce). Per kernel, so a
    deterministic solver leaves every other solver in the process unchanged."""
    if not deterministic:
        return {}
    return {"module": "unique", "module_options": {"deterministic": wp.DeterministicMode.RUN_TO_RUN}}


_ENERGY_KERNELS: dict = {}


def make_energies_kernel(deterministic: bool = False):
    """The energy-sum kernel, in Warp's deterministic mode if asked (cached)."""
    if deterministic in _ENERGY_KERNELS:
        return _ENERGY_KERNELS[deterministic]

    @wp.kernel(**deterministic_options(deterministic))
    def energies_kernel(
        mass: wp.array(dtype=wp.float32),
        inertia: wp.array(dtype=wp.vec3),
        gravity: wp.vec3,
        x: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.quat),
        v: wp.array(dtype=wp.vec3),
        w: wp.array(dtype=wp.vec3),
        dissipated: wp.array(dtype=wp.float64),
        # outputs
        out: wp.array(dtype=wp.float64),
    ):
        """Per-particle contributions to ``out`` (5,) float64 [J], see :func:`compute_energies`."""
        tid = wp.tid()
        m = wp.float64(mass[tid])
        vi = to_vec3d(v[tid])
        # float64 so that the sums over many particles are not limited by float32 round-off
        wb = body_frame(q[tid], w[tid])
        Ii = to_vec3d(inertia[tid])
        gx = wp.dot(to_vec3d(gravity), to_vec3d(x[tid]))
        v2 = wp.dot(vi, vi)
        erot = wp.dot(Ii, wp.cw_mul(wb, wb))
        half = wp.float64(0.5)
        wp.atomic_add(out, 0, -m * gx)
        wp.atomic_add(out, 1, half * m * v2)
        wp.atomic_add(out, 2, half * erot)
        wp.atomic_add(out, 3, dissipated[tid])

    _ENERGY_KERNELS[deterministic] = energies_kernel
    return energies_kernel


energies_kernel = make_energies_kernel(False)


def compute_energies(model, state, out: wp.array, deterministic: bool = False) -> None:
    """Zero ``out`` and accumulate the system's energies into it [J] (no allocation, no sync).

    Entries: ``[0]`` potential ``sum m (-g . x)`` (zero at the origin), ``[1]`` translational kinetic
    ``sum m |v|^2 / 2``, ``[2]`` rotational kinetic ``sum_p sum_k I_k (R^T w)_k^2 / 2``, ``[3]`` total
    dissipated ``sum state.dissipated``, ``[4]`` reserved (left at 0). Names in :data:`ENERGY_NAMES`.

    Args:
        model: :class:`sqwarp.model.Model` (``mass``, ``inertia``, ``gravity``).
        state: :class:`sqwarp.state.State`.
        out: (5,) float64 array on the state's device.
        deterministic: sum in a fixed order (bitwise repeatable on CUDA; see :func:`deterministic_options`).
    """
    out.zero_()
    n = state.particle_count
    if n == 0:
        return
    wp.launch(
        make_energies_kernel(deterministic),
        dim=n,
        inputs=[
            model.mass,
            model.inertia,
            wp.vec3(*model.gravity),
            state.x,
            state.q,
            state.v,
            state.w,
            state.dissipated,
        ],
        outputs=[out],
        device=state.x.device,
    )


def energies(model, state, deterministic: bool = False) -> dict[str, float]:
    """Host helper: allocate, launch :func:`compute_energies`, read back (synchronises; not for the hot loop).

    Returns:
        ``{name: value [J]}`` for the names in :data:`ENERGY_NAMES`, plus ``"mechanical"`` (potential + both
        kinetic) and ``"total"`` (mechanical + dissipated).
    """
    out = wp.zeros(len(ENERGY_NAMES), dtype=wp.float64, device=state.x.device)
    compute_energies(model, state, out, deterministic)
    e = out.numpy().astype(np.float64)
    d = {name: float(val) for name, val in zip(ENERGY_NAMES, e, strict=True)}
    d["mechanical"] = d["potential"] + d["kinetic_translational"] + d["kinetic_rotational"]
    d["total"] = d["mechanical"] + d["dissipated"]
    return d
