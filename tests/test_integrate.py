# SPDX-License-Identifier: Apache-2.0
"""Tests of the rigid-body integrator and the energy reduction (``sqwarp.kernels.integrate``).

References: the exact discrete solution of symplectic Euler under constant acceleration, the conservation laws
of the free rigid body (energy, world angular momentum), the closed-form (Jacobi elliptic) period of the
Dzhanibekov flip, a float64 RK4 integration of the rigid-body equations, and a float64 numpy evaluation of the
energies. Tolerances come from float32 round-off (unit round-off ``U32 = 2^-24``) or from the second order of
the rotation splitting, as stated in each test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp
from sqwarp.kernels.integrate import ENERGY_NAMES, compute_energies, energies, integrate_particles

from sqwarp.model import Model
from sqwarp.shapes import Superquadric
from sqwarp.state import State

U32 = 2.0**-24
"""Unit round-off of float32 (half an ulp at 1)."""
U64 = 2.0**-53
"""Unit round-off of float64."""


# ---------------------------------------------------------------------------------------------- helpers
def make_model(device: str, mass, inertia, gravity=(0.0, 0.0, 0.0), lock_rotation: bool = False) -> Model:
    """A :class:`Model` built directly from per-particle masses (N,) [kg] and principal inertias (N, 3)
    [kg m^2]; the geometry arrays are placeholders (the integrator does not read them)."""
    mass = np.asarray(mass, np.float64).reshape(-1)
    inertia = np.asarray(inertia, np.float64).reshape(-1, 3)
    n = len(mass)

    def arr(a, dt):
        return wp.array(np.asarray(a, np.float32), dtype=dt, device=device)

    return Model(
        particle_count=n,
        device=device,
        shapes=[],
        semi_axes=arr(np.ones((n, 3)), wp.vec3),
        exponents=arr(np.full((n, 2), 2.0), wp.vec2),
        bounding_radius=arr(np.ones(n), wp.float32),
        equivalent_radius=arr(np.ones(n), wp.float32),
        mass=arr(mass, wp.float32),
        inv_mass=arr(1.0 / mass, wp.float32),
        inertia=arr(inertia, wp.vec3),
        inv_inertia=arr(1.0 / inertia, wp.vec3),
        gravity=tuple(float(g) for g in gravity),
        lock_rotation=lock_rotation,
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) in (x, y, z, w) order (normalised first),
    float64."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions in (x, y, z, w) order (``R(a b) = R(a) R(b)``)."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + np.cross(av, bv)
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    return np.concatenate([v, w], -1)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def read(state: State) -> dict[str, np.ndarray]:
    """Float64 copies of the state arrays."""
    return {k: getattr(state, k).numpy().astype(np.float64) for k in ("x", "q", "v", "w", "f", "t")}


def body_omega(q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Body-frame angular velocity ``R^T w`` (..., 3)."""
    return np.einsum("...ji,...j->...i", quat_to_matrix(q), w)


def world_momentum(q: np.ndarray, w: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """World angular momentum ``R I R^T w`` (..., 3) [kg m^2/s]."""
    R = quat_to_matrix(q)
    return np.einsum("...ij,...j->...i", R, inertia * body_omega(q, w))


def dzhanibekov_half_period(inertia: np.ndarray, omega_body: np.ndarray) -> float:
    """Time between successive sign changes of the intermediate-axis component of the body angular velocity
    of a torque-free body, closed form [s].

    With ``I1 < I2 < I3`` and ``L^2 > 2 E I2`` (Landau & Lifshitz, Mechanics, section 37) ``omega_2`` is
    proportional to ``sn(lambda t, k)`` with ``lambda^2 = (I3 - I2)(L^2 - 2 E I1) / (I1 I2 I3)`` and
    ``k^2 = (I2 - I1)(2 E I3 - L^2) / ((I3 - I2)(L^2 - 2 E I1))``; for ``L^2 < 2 E I2`` swap indices 1 and 3.
    ``sn`` changes sign every ``2 K(k)``; ``K`` by the arithmetic-geometric mean.
    """
    I1, I2, I3 = (float(v) for v in inertia)
    assert I1 < I2 < I3
    Lb = inertia * omega_body
    L2 = float(Lb @ Lb)
    E2 = float(Lb @ omega_body)  # 2 E
    if L2 > E2 * I2:
        lam2 = (I3 - I2) * (L2 - E2 * I1) / (I1 * I2 * I3)
        k2 = (I2 - I1) * (E2 * I3 - L2) / ((I3 - I2) * (L2 - E2 * I1))
    else:
        lam2 = (I2 - I1) * (E2 * I3 - L2) / (I1 * I2 * I3)
        k2 = (I3 - I2) * (L2 - E2 * I1) / ((I2 - I1) * (E2 * I3 - L2))
    a, b = 1.0, math.sqrt(1.0 - k2)
    while abs(a - b) > 1e-15 * a:
        a, b = 0.5 * (a + b), math.sqrt(a * b)
    K = math.pi / (2.0 * a)
    return 2.0 * K / math.sqrt(lam2)


def rk4_rigid_body(q0: np.ndarray, w0: np.ndarray, inertia: np.ndarray, t_end: float, h: float):
    """Float64 RK4 reference of the torque-free rigid body in the world frame: ``L_w`` constant,
    ``w = R I^-1 R^T L_w``, ``dq/dt = (w, 0) q / 2`` (body-to-world quaternion). Returns ``(q, w)`` at
    ``t_end``."""
    L = world_momentum(q0, w0, inertia)

    def omega(q):
        R = quat_to_matrix(q)
        return R @ ((R.T @ L) / inertia)

    def rhs(q):
        return 0.5 * quat_mul(np.append(omega(q), 0.0), q)

    q = np.asarray(q0, np.float64).copy()
    n = int(round(t_end / h))
    for _ in range(n):
        k1 = rhs(q)
        k2 = rhs(q + 0.5 * h * k1)
        k3 = rhs(q + 0.5 * h * k2)
        k4 = rhs(q + h * k3)
        q = q + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        q /= np.linalg.norm(q)
    return q, omega(q)


# ---------------------------------------------------------------------------------------------- tests
def test_free_fall_matches_exact_discrete_solution(device):
    """Symplectic Euler under constant g has the exact discrete solution ``v_k = v0 + k dt g``,
    ``x_k = x0 + k dt v0 + dt^2 g k (k + 1) / 2`` (reference in float64 from the same float32 inputs).

    Tolerance from float32 round-off: each step rounds ``dt g`` and ``v + dt g`` (at most
    ``U32 (|v| + dt |g|)`` per component) and ``dt v`` and ``x + dt v`` (``U32 (|x| + dt |v|)``). Summed over
    K steps, with the velocity errors integrated by ``x``: ``|dv_K| <= K U32 (v_max + dt g_max)`` and
    ``|dx_K| <= K U32 (x_max + dt v_max) + dt U32 (v_max + dt g_max) K (K + 1) / 2``. ``dt = 2^-10`` is exact.
    """
    rng = np.random.default_rng(1)
    n, K, dt = 16, 2000, 2.0**-10
    g = np.array([0.3, -0.5, -9.81], np.float32).astype(np.float64)
    model = make_model(device, rng.uniform(0.5, 2.0, n), rng.uniform(0.1, 1.0, (n, 3)), gravity=g)
    state = State(n, device=device)
    x0 = rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32).astype(np.float64)
    v0 = rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32).astype(np.float64)
    state.set_from_numpy(x0, v=v0)
    for _ in range(K):
        integrate_particles(model, state, dt)
    s = read(state)
    x_ref = x0 + K * dt * v0 + dt * dt * g * K * (K + 1) / 2.0
    v_ref = v0 + K * dt * g
    x_max = max(np.abs(x0).max(), np.abs(x_ref).max())
    v_max = max(np.abs(v0).max(), np.abs(v_ref).max())
    g_max = np.abs(g).max()
    tol_v = K * U32 * (v_max + dt * g_max)
    tol_x = K * U32 * (x_max + dt * v_max) + dt * U32 * (v_max + dt * g_max) * K * (K + 1) / 2.0
    assert np.abs(s["v"] - v_ref).max() <= tol_v
    assert np.abs(s["x"] - x_ref).max() <= tol_x
    # f and t were zero throughout and are cleared
    assert not s["f"].any() and not s["t"].any()


def test_constant_force_and_torque_kick(device):
    """A constant force gives ``v_K = v0 + K dt (f / m + g)``; a constant world torque changes the world
    angular momentum by exactly ``K dt tau``, because every sub-flow of the rotor splitting leaves
    ``L_w = R L_b`` unchanged (reference: this identity; for the sphere, whose free rotation keeps ``w``
    constant, also ``w_K = w0 + K dt tau / I``). Two bodies: an isotropic one and an asymmetric one (1, 2, 3).

    Tolerances from float32 round-off: velocity ``K U32 (v_max + dt a_max)`` (as in the free-fall test, with
    ``a = f/m + g``). Angular momentum: the update is float64, but each step stores ``w`` and ``q`` rounded,
    which changes ``L_w`` by at most about ``U32 |L| I_max / I_min`` (from ``w``) plus
    ``2 U32 |L| I_max / I_min`` (from ``q``); so ``|dL_w| <= 4 K U32 L_max I_max / I_min`` (worst case, errors
    adding linearly). The accumulators must read zero after the steps.
    """
    K, dt = 500, 1.0e-3
    mass = np.array([2.0, 3.0])
    inertia = np.array([[0.8, 0.8, 0.8], [1.0, 2.0, 3.0]]) * 1e-2
    g = np.array([0.0, 0.0, -9.81], np.float32).astype(np.float64)
    model = make_model(device, mass, inertia, gravity=g)
    inertia = inertia.astype(np.float32).astype(np.float64)
    mass32 = mass.astype(np.float32).astype(np.float64)
    state = State(2, device=device)
    rng = np.random.default_rng(2)
    q0 = random_quats(rng, 2)
    w0 = np.array([[1.0, -2.0, 0.5], [0.3, 0.2, -0.4]])
    v0 = np.array([[0.1, 0.2, 0.3], [-0.5, 0.0, 1.0]])
    state.set_from_numpy(np.zeros((2, 3)), q=q0, v=v0, w=w0)
    s0 = read(state)
    L0 = world_momentum(s0["q"], s0["w"], inertia)
    force = np.array([[1.0, -2.0, 3.0], [0.5, 0.5, -0.25]], np.float32)
    torque = np.array([[0.01, 0.02, -0.03], [-0.02, 0.01, 0.005]], np.float32)
    f_arr = wp.array(force, dtype=wp.vec3, device=device)
    t_arr = wp.array(torque, dtype=wp.vec3, device=device)
    for _ in range(K):
        wp.copy(state.f, f_arr)
        wp.copy(state.t, t_arr)
        integrate_particles(model, state, dt)
    s = read(state)
    assert not s["f"].any() and not s["t"].any()
    acc = force.astype(np.float64) / mass32[:, None] + g
    v_ref = s0["v"] + K * dt * acc
    v_max = max(np.abs(s0["v"]).max(), np.abs(v_ref).max())
    assert np.abs(s["v"] - v_ref).max() <= K * U32 * (v_max + dt * np.abs(acc).max())

    L_ref = L0 + K * dt * torque.astype(np.float64)
    L = world_momentum(s["q"], s["w"], inertia)
    L_max = max(np.linalg.norm(L0, axis=1).max(), np.linalg.norm(L_ref, axis=1).max())
    ratio = inertia.max(axis=1) / inertia.min(axis=1)
    tol = 4 * K * U32 * L_max * ratio
    err = np.linalg.norm(L - L_ref, axis=1)
    assert np.all(err <= tol), (err, tol)
    # the sphere's angular velocity itself is linear in time
    w_ref = s0["w"][0] + K * dt * torque[0].astype(np.float64) / inertia[0, 0]
    assert np.linalg.norm(s["w"][0] - w_ref) <= tol[0] / inertia[0, 0]


def test_rotation_matches_rk4_and_is_second_order(device):
    """Orientation and angular velocity of a torque-free asymmetric body after 2 s, against a float64 RK4
    integration of ``dq/dt = (w, 0) q / 2``, ``w = R I^-1 R^T L_w`` at a step of 2.5e-4 s (its error,
    O((|w| h)^4) ~ 1e-13, is negligible). This fixes the signs of the splitting (a wrong sign in either the
    ``q`` or the ``L_b`` sub-flow gives an O(1) error). The splitting is second order, so halving dt must
    divide the error by 4: accepted ratio 3.5..4.5 (the O(dt^4) remainder at |w| dt <= 0.07 shifts it by well
    under a per cent; the float32 storage round-off, ~1e-7 per step and ~1e-6 after 80 steps, against errors
    of ~1e-4 and ~3e-5, by a few per cent). Absolute level: ``C (|w| dt)^2 |w| t`` with C of order one (taken
    as 1).
    """
    inertia = np.array([1.0, 2.0, 3.0]) * 1e-3
    model = make_model(device, [1.0], inertia[None])
    rng = np.random.default_rng(3)
    q0 = random_quats(rng, 1)
    wb0 = np.array([1.0, 0.6, -0.8])  # body frame, well away from any principal axis
    w0 = quat_to_matrix(q0[0]) @ wb0
    t_end = 2.0
    errs = []
    q_ref = w_ref = None
    for dt in (0.05, 0.025):
        state = State(1, device=device)
        state.set_from_numpy(np.zeros((1, 3)), q=q0, w=w0[None])
        s0 = read(state)
        for _ in range(int(round(t_end / dt))):
            integrate_particles(model, state, dt)
        s = read(state)
        if q_ref is None:
            q_ref, w_ref = rk4_rigid_body(s0["q"][0], s0["w"][0], inertia.astype(np.float32), t_end, 2.5e-4)
        # rotation angle of q_ref^-1 q, via atan2 (acos of the dot product loses small angles to round-off)
        q_rel = quat_mul(q_ref * np.array([-1.0, -1.0, -1.0, 1.0]), s["q"][0] / np.linalg.norm(s["q"][0]))
        angle = 2.0 * math.atan2(np.linalg.norm(q_rel[:3]), abs(q_rel[3]))
        errs.append(max(angle, np.linalg.norm(s["w"][0] - w_ref) / np.linalg.norm(w_ref)))
    w_norm = float(np.linalg.norm(wb0))
    assert errs[0] <= (w_norm * 0.05) ** 2 * w_norm * t_end
    assert 3.5 <= errs[0] / errs[1] <= 4.5, errs


@pytest.mark.slow
def test_torque_free_dzhanibekov(device):
    """Torque-free asymmetric body (I = (1, 2, 3) x 1e-6 kg m^2) spun mostly about the intermediate axis,
    1e5 steps at |w| dt = 5e-3.

    References: conservation of the energy and of the world angular momentum (vector and norm), and the
    closed-form Jacobi-elliptic half-period of the intermediate-axis flip (Landau & Lifshitz section 37).
    Tolerances: the splitting conserves ``L_w`` exactly and the energy up to a bounded O((|w| dt)^2) = 2.5e-5
    oscillation; float32 storage adds an unbiased rounding walk of about ``sqrt(1e5) * few U32 ~ 1e-5``; the
    required 1e-4 covers both. The flip period of the discrete flow is that of a modified Hamiltonian
    ``H + O(dt^2)``, so its relative error is ``C (|w| dt)^2`` amplified near the separatrix by
    ``1 / (delta ln(1/delta))`` with ``delta = |L^2 - 2 E I2| / L^2`` the relative distance to it (the period
    grows like ``ln(1/delta)``); with C of order one (taken as 1) and delta ~ 4e-3 that is ~1e-3.
    """
    inertia = np.array([1.0, 2.0, 3.0]) * 1e-6
    model = make_model(device, [1.0e-3], inertia[None])
    inertia = inertia.astype(np.float32).astype(np.float64)
    rng = np.random.default_rng(4)
    q0 = random_quats(rng, 1)
    wb0 = 10.0 * np.array([0.05, 1.0, 0.08])
    dt = 5.0e-4
    K, every = 100_000, 10
    state = State(1, device=device)
    state.set_from_numpy(np.zeros((1, 3)), q=q0, w=(quat_to_matrix(q0[0]) @ wb0)[None])
    s0 = read(state)
    wb0 = body_omega(s0["q"][0], s0["w"][0])

    qs = np.empty((K // every, 4))
    ws = np.empty((K // every, 3))
    graph = None
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as cap:
            for _ in range(every):
                integrate_particles(model, state, dt)
        graph = cap.graph
    for i in range(K // every):
        if graph is not None:
            wp.capture_launch(graph)
        else:
            for _ in range(every):
                integrate_particles(model, state, dt)
        qs[i] = state.q.numpy()[0]
        ws[i] = state.w.numpy()[0]

    L0 = world_momentum(s0["q"][0], s0["w"][0], inertia)
    E0 = 0.5 * np.sum(inertia * wb0**2)
    L = world_momentum(qs, ws, inertia)
    wb = body_omega(qs, ws)
    E = 0.5 * np.sum(inertia * wb**2, axis=1)
    dE = np.abs(E / E0 - 1).max()
    dLn = np.abs(np.linalg.norm(L, axis=1) / np.linalg.norm(L0) - 1).max()
    dLv = (np.linalg.norm(L - L0, axis=1) / np.linalg.norm(L0)).max()
    assert dE <= 1e-4, dE
    assert dLn <= 1e-4, dLn
    assert dLv <= 1e-4, dLv

    # sign changes of the intermediate-axis component, located by linear interpolation between samples
    y = wb[:, 1]
    t = (np.arange(len(y)) + 1) * every * dt
    idx = np.nonzero(np.sign(y[1:]) != np.sign(y[:-1]))[0]
    assert len(idx) >= 2, "no intermediate-axis flip"
    tz = t[idx] - y[idx] * (t[idx + 1] - t[idx]) / (y[idx + 1] - y[idx])
    half_num = (tz[-1] - tz[0]) / (len(tz) - 1)
    half_ref = dzhanibekov_half_period(inertia, wb0)
    Lb = inertia * wb0
    delta = abs(Lb @ Lb - 2 * E0 * inertia[1]) / (Lb @ Lb)
    h = np.linalg.norm(wb0) * dt
    tol = h**2 / (delta * math.log(1.0 / delta))
    assert abs(half_num / half_ref - 1) <= tol, (half_num, half_ref, tol)


def test_quaternion_stays_normalised(device):
    """|q| after many steps with random inertias, fast spins (|w| dt up to 0.1) and random torques every
    step. Reference: unit length. The quaternion is renormalised in float64 and rounded once per component,
    so ``||q| - 1| <= sum_i |q_i| U32 |q_i| = U32`` to first order, independent of the number of steps;
    accepted ``2 U32``.
    """
    rng = np.random.default_rng(5)
    n, K, dt = 64, 500, 1.0e-3
    inertia = rng.uniform(0.2, 3.0, (n, 3)) * 1e-4
    model = make_model(device, rng.uniform(0.5, 2.0, n), inertia)
    state = State(n, device=device)
    state.set_from_numpy(np.zeros((n, 3)), q=random_quats(rng, n), w=rng.uniform(-100.0, 100.0, (n, 3)) / 1.7)
    torques = [wp.array(rng.normal(size=(n, 3)) * 1e-3, dtype=wp.vec3, device=device) for _ in range(4)]
    worst = 0.0
    for k in range(K):
        wp.copy(state.t, torques[k % 4])
        integrate_particles(model, state, dt)
        if k % 50 == 49:
            qn = np.linalg.norm(state.q.numpy().astype(np.float64), axis=1)
            worst = max(worst, np.abs(qn - 1.0).max())
    assert worst <= 2 * U32, worst


def test_lock_rotation(device):
    """``lock_rotation`` (from the model, and as the launcher override) keeps ``q`` bit-identical and sets
    ``w = 0`` even with an initial spin and applied torques, while the translation follows the exact discrete
    free-fall solution (round-off bound as in the free-fall test). Built with ``Model.from_shapes`` (an
    ellipsoid and a superquadric). Reference: the definition of the switch; and the override
    ``lock_rotation=False`` on a locked model must rotate.
    """
    shapes = [Superquadric(0.01, 0.02, 0.03, 2.0, 2.0), Superquadric(0.02, 0.015, 0.01, 4.0, 3.0)]
    model = Model.from_shapes(shapes, device=device, gravity=(0.0, 0.0, -9.81))
    model.lock_rotation = True
    n, K, dt = 2, 200, 2.0**-12
    rng = np.random.default_rng(6)
    g = np.array(model.gravity, np.float32).astype(np.float64)
    for override in (None, True):
        lock_model = model if override is None else make_model(device, [1.0, 1.0], [[1, 2, 3], [2, 2, 1]])
        lock_model.gravity = model.gravity
        state = State(n, device=device)
        q0 = random_quats(rng, n)
        state.set_from_numpy(rng.uniform(-1, 1, (n, 3)), q=q0, v=rng.uniform(-1, 1, (n, 3)), w=[[5, 0, 1], [0, 2, 3]])
        s0 = read(state)
        q_bits = state.q.numpy().copy()
        for _ in range(K):
            state.t.assign(np.full((n, 3), 0.1, np.float32))
            integrate_particles(lock_model, state, dt, lock_rotation=override)
        s = read(state)
        assert np.array_equal(state.q.numpy(), q_bits)
        assert not s["w"].any() and not s["t"].any()
        x_ref = s0["x"] + K * dt * s0["v"] + dt * dt * g * K * (K + 1) / 2.0
        v_ref = s0["v"] + K * dt * g
        x_max = max(np.abs(s0["x"]).max(), np.abs(x_ref).max())
        v_max = max(np.abs(s0["v"]).max(), np.abs(v_ref).max())
        tol_x = K * U32 * (x_max + dt * v_max) + dt * U32 * (v_max + dt * 9.81) * K * (K + 1) / 2.0
        assert np.abs(s["x"] - x_ref).max() <= tol_x
    # the override also unlocks a locked model
    state = State(n, device=device)
    state.set_from_numpy(np.zeros((n, 3)), w=[[5, 0, 1], [0, 2, 3]])
    integrate_particles(model, state, dt, lock_rotation=False)
    assert np.abs(state.q.numpy()[:, :3]).max() > 0 and np.abs(state.w.numpy()).max() > 0


def test_compute_energies_against_numpy(device):
    """``compute_energies`` on random states of 200 particles against a float64 numpy evaluation from the same
    float32 arrays. Both evaluate every term in float64; only the summation order differs (atomic adds), so
    the difference is bounded by ``N U64 sum |terms|`` per entry (standard bound for recursive summation).
    Also: ``out`` is zeroed (the second of two calls is checked, a missing zeroing would double it), entry 4
    is 0, and ``energies`` returns the same numbers (same bound) with the derived totals.
    """
    rng = np.random.default_rng(7)
    n = 200
    mass = rng.uniform(0.1, 2.0, n)
    inertia = rng.uniform(0.1, 1.0, (n, 3)) * 1e-3
    g = (0.5, -1.0, -9.81)
    model = make_model(device, mass, inertia, gravity=g)
    state = State(n, device=device)
    state.set_from_numpy(
        rng.uniform(-2, 2, (n, 3)),
        q=random_quats(rng, n),
        v=rng.normal(size=(n, 3)),
        w=rng.normal(size=(n, 3)) * 10,
    )
    diss = rng.uniform(0.0, 1e-3, n)
    state.dissipated.assign(diss)
    out = wp.zeros(5, dtype=wp.float64, device=device)
    compute_energies(model, state, out)
    compute_energies(model, state, out)
    e = out.numpy()

    s = read(state)
    m = model.mass.numpy().astype(np.float64)
    I = model.inertia.numpy().astype(np.float64)
    g64 = np.array(g, np.float32).astype(np.float64)
    wb = body_omega(s["q"], s["w"])
    terms = [
        -m * (s["x"] @ g64),
        0.5 * m * np.sum(s["v"] ** 2, axis=1),
        0.5 * np.sum(I * wb**2, axis=1),
        state.dissipated.numpy(),
    ]
    d = energies(model, state)
    tols = [n * U64 * np.abs(tk).sum() for tk in terms]
    for k, tk in enumerate(terms):
        assert abs(e[k] - tk.sum()) <= tols[k], (k, e[k], tk.sum())
        # the order of the atomic adds can differ between launches on a GPU, hence not bit equality
        assert abs(d[ENERGY_NAMES[k]] - tk.sum()) <= tols[k]
    assert e[4] == 0.0 and d["reserved"] == 0.0
    assert d["mechanical"] == d["potential"] + d["kinetic_translational"] + d["kinetic_rotational"]
    assert d["total"] == d["mechanical"] + d["dissipated"]


def test_graph_capture_matches_eager(device):
    """On CUDA the launchers are captured in a graph (no allocation or synchronisation inside them); replaying
    the graph must give bit-identical results to eager launches (same kernels, same inputs). Skipped on CPU.
    """
    if not wp.get_device(device).is_cuda:
        pytest.skip("graph capture needs a CUDA device")
    rng = np.random.default_rng(8)
    n = 32
    model = make_model(device, rng.uniform(0.5, 2, n), rng.uniform(0.1, 1, (n, 3)), gravity=(0, 0, -9.81))
    a = State(n, device=device)
    a.set_from_numpy(
        rng.normal(size=(n, 3)), q=random_quats(rng, n), v=rng.normal(size=(n, 3)), w=rng.normal(size=(n, 3))
    )
    b = a.clone()
    out_a = wp.zeros(5, dtype=wp.float64, device=device)
    out_b = wp.zeros(5, dtype=wp.float64, device=device)
    integrate_particles(model, b, 1e-3)  # compile before capture
    compute_energies(model, b, out_b)
    b.assign(a)
    with wp.ScopedCapture(device=device) as cap:
        for _ in range(5):
            integrate_particles(model, a, 1e-3)
        compute_energies(model, a, out_a)
    wp.capture_launch(cap.graph)
    for _ in range(5):
        integrate_particles(model, b, 1e-3)
    compute_energies(model, b, out_b)
    for name in ("x", "q", "v", "w"):
        assert np.array_equal(getattr(a, name).numpy(), getattr(b, name).numpy())
    assert np.allclose(out_a.numpy(), out_b.numpy(), rtol=1e-12, atol=0)
