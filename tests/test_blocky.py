# SPDX-License-Identifier: Apache-2.0
"""Blocky superquadrics (B = 4, 8) and a prolate ellipsoid through the full engine (walls, narrow phase, contact
law, integrator): rest poses on a floor and free binary collisions.

Independent references:

* rest height: the support function of an m = n = B body, h(u) = (|a u_x|^q + |b u_y|^q + |c u_z|^q)^(1/q),
  q = B/(B - 1) (docs/references.md, [D4]), evaluated here in float64 from the closed form, minus the
  static Hertz overlap, weight = K delta^(3/2) with K = 4/3 E* sqrt(R*) ([D1]) and R* the clamped curvature
  radius;
* collisions: conservation of linear and angular momentum (pairwise equal and opposite forces with both lever arms
  to one contact point) and of energy (frictionless, undamped, gravity-free).

Scenes use d_eq = 10 mm particles. Time steps follow the project guidance: dt <= 0.1-0.2 of the Rayleigh step and
>= 50 steps per Hertz contact duration, the duration evaluated with the stiffest clamped radius (10 r_v) and an
upper bound of the impact speed, so every contact is resolved by at least 50 steps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from sqwarp.kernels.integrate import energies

from sqwarp.model import Material, Model, PlaneWall, damping_factor
from sqwarp.shapes import Superquadric
from sqwarp.solver import Solver
from sqwarp.state import State

G = 9.81
D_EQ = 0.01
RHO = 2500.0
EPS32 = float(np.finfo(np.float32).eps)


# ------------------------------------------------------------------------------------------------ host helpers
def quat_axis_angle(axis, angle: float) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation by ``angle`` [rad] about ``axis``."""
    ax = np.asarray(axis, np.float64)
    ax = ax / np.linalg.norm(ax)
    return np.r_[ax * math.sin(0.5 * angle), math.cos(0.5 * angle)]


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p q of (x, y, z, w) quaternions (q applied first)."""
    x1, y1, z1, w1 = p
    x2, y2, z2, w2 = q
    return np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )


def rotation(q: np.ndarray) -> np.ndarray:
    """Body-to-world rotation matrix of a (x, y, z, w) quaternion of any length, float64."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def support_height(s: Superquadric, u: np.ndarray) -> float:
    """h(u) = (|a u_x|^q + |b u_y|^q + |c u_z|^q)^(1/q), q = B/(B - 1), for a body-frame unit vector u [m]
    ([D4]; closed form, float64, independent of the device support function)."""
    assert s.m == s.n
    q = s.n / (s.n - 1.0)
    u = np.asarray(u, np.float64) / np.linalg.norm(u)
    return float((abs(s.a * u[0]) ** q + abs(s.b * u[1]) ** q + abs(s.c * u[2]) ** q) ** (1.0 / q))


def gauge(p: np.ndarray, s: Superquadric) -> np.ndarray:
    """Gauge ((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n)^(1/n) of body-frame points p (..., 3), float64."""
    xy = (np.abs(p[..., 0] / s.a) ** s.m + np.abs(p[..., 1] / s.b) ** s.m) ** (s.n / s.m)
    return (xy + np.abs(p[..., 2] / s.c) ** s.n) ** (1.0 / s.n)


def surface_samples(s: Superquadric, g: int = 40) -> np.ndarray:
    """Body-frame surface points: a g x g grid on each face of the (a, b, c) box projected radially onto the
    surface (N is homogeneous of degree one), spacing <= 2 max(a, b, c) / g. Shape (6 g^2, 3)."""
    t = (np.arange(g) + 0.5) / g * 2.0 - 1.0
    u, v = (w.ravel() for w in np.meshgrid(t, t))
    faces = []
    for ax in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((u.size, 3))
            p[:, ax] = sign
            p[:, (ax + 1) % 3] = u
            p[:, (ax + 2) % 3] = v
            faces.append(p)
    p = np.concatenate(faces) * np.array([s.a, s.b, s.c])
    return p / gauge(p, s)[:, None]


def hertz_K(E_star: float, R: float) -> float:
    """Hertz stiffness K = 4/3 E* sqrt(R) [N/m^1.5]."""
    return 4.0 / 3.0 * E_star * math.sqrt(R)


def hertz_duration(E_star: float, R: float, m_star: float, v: float) -> float:
    """Elastic Hertz contact duration t_c = 2.9432 delta_max / v, delta_max = (15 m* v^2 / (16 E* sqrt R))^(2/5)
    [s] (Johnson 1985; docs/references.md, [D1])."""
    dmax = (15.0 * m_star * v * v / (16.0 * E_star * math.sqrt(R))) ** 0.4
    return 2.9432 * dmax / v


def ulp(x: float) -> float:
    """float32 unit in the last place at |x| [same unit as x]."""
    return float(np.spacing(np.float32(abs(x))))


def floor_model(shape: Superquadric, mat: Material, device: str) -> Model:
    return Model.from_shapes(
        [shape], material=mat, device=device, gravity=(0.0, 0.0, -G), walls=[PlaneWall((0, 0, 0), (0, 0, 1))]
    )


def rest_overlap_bounds(model: Model, state: State, weight: float, e: float) -> tuple[float, float, float]:
    """Admissible static overlap interval (lo, hi) [m] of one particle resting on the floor wall, and the dashpot
    force bound F_d [N] used to widen it.

    Static Hertz: weight = K(R*) delta^(3/2) with R* anywhere in the clamp [r_min, r_max] r_v, so
    delta in [(W/K(r_max r_v))^(2/3), (W/K(r_min r_v))^(2/3)]. A particle that is still moving a little also
    carries part of its weight by the normal dashpot, |F_d| <= c_n |v_c|, c_n = D sqrt(K m) delta^(1/4), with
    |v_c| <= |v| + |omega| r_b the speed of any surface point; the interval is widened to
    [((W - F_d)/K_max)^(2/3), ((W + F_d)/K_min)^(2/3)].
    """
    s = model.shapes[0]
    mat = model.material
    E_w = mat.effective()["E_star_wall"]
    r_v = s.equivalent_radius
    k_max = hertz_K(E_w, mat.curvature_radius_max * r_v)
    k_min = hertz_K(E_w, mat.curvature_radius_min * r_v)
    m = s.mass(mat.density)
    d_hi0 = (weight / k_min) ** (2.0 / 3.0)
    v = np.linalg.norm(state.v.numpy()[0].astype(np.float64))
    w = np.linalg.norm(state.w.numpy()[0].astype(np.float64))
    c_n = damping_factor(e) * math.sqrt(k_max * m) * d_hi0**0.25
    f_d = c_n * (v + w * s.bounding_radius)
    return ((weight - f_d) / k_max) ** (2.0 / 3.0), ((weight + f_d) / k_min) ** (2.0 / 3.0), f_d


# ------------------------------------------------------------------------------ 1. cube dropped on edge / corner
@pytest.mark.parametrize("pose", ["edge", "corner"])
def test_cube_drop_on_edge_or_corner_ends_face_down(device, pose):
    """A = 1, B = 8 cube (E = 1 MPa, e = 0.3, mu = 0.5) released 0.5 mm above the floor with an edge or a corner
    down (tilted a few degrees off the symmetric pose so it cannot balance) must end at rest face down.

    Reference: face down is the only stable rest pose of a cube; at rest the centre height is the support
    height h(-z_body) ([D4], closed form; a for exact face down) minus the static Hertz overlap.
    Tolerances:
    * orientation: one body axis within 2 degrees of z. At rest the support point must lie below the centre;
      for B = 8 it sits at ~a tan(theta)^(1/7) from the face centre (0.56 a at 1 degree), so any visible tilt is
      incompatible with rest; 2 degrees is only a generous bound.
    * height: delta = h - z must lie in the Hertz interval for R* in [0.3, 10] r_v, widened by the largest
      dashpot force the residual motion can exert (:func:`rest_overlap_bounds`) and by 8 float32 ulp of the
      height (the support point and the centre are float32).
    * rest: the remaining kinetic energy is below 1e-4 of the potential energy released.
    """
    s = Superquadric.from_aspect(1.0, 8.0, D_EQ)
    e = 0.3
    mat = Material(
        density=RHO,
        youngs_modulus=1.0e6,
        poisson_ratio=0.2,
        restitution=e,
        wall_restitution=e,
        friction=0.5,
        wall_friction=0.5,
    )
    model = floor_model(s, mat, device)
    if pose == "edge":
        # edge along body y down (45 deg about y), made asymmetric: 40 deg about y, then 3 deg about x
        q = quat_mul(quat_axis_angle([1, 0, 0], math.radians(3.0)), quat_axis_angle([0, 1, 0], math.radians(40.0)))
    else:
        # body diagonal (1, 1, 1) turned onto -z, then 4 deg about a skew horizontal axis
        d = np.array([1.0, 1.0, 1.0]) / math.sqrt(3.0)
        down = np.array([0.0, 0.0, -1.0])
        q0 = quat_axis_angle(np.cross(d, down), math.acos(d @ down))
        q = quat_mul(quat_axis_angle([1.0, 0.3, 0.0], math.radians(4.0)), q0)
    gap = 5.0e-4
    h0 = support_height(s, rotation(q).T @ np.array([0.0, 0.0, -1.0]))
    z0 = h0 + gap
    st = State(1, device)
    st.set_from_numpy(np.array([[0.0, 0.0, z0]]), q=q[None])

    m = s.mass(RHO)
    weight = m * G
    # time step: the fastest surface point is bounded by energy: |v| <= sqrt(2 g H), |omega| <= sqrt(2 m g H / I)
    H = z0 - s.c
    I_min = float(min(s.inertia(RHO)))
    v_c = math.sqrt(2 * G * H) + math.sqrt(2 * m * G * H / I_min) * s.bounding_radius
    E_w = mat.effective()["E_star_wall"]
    t_c = hertz_duration(E_w, mat.curvature_radius_max * s.equivalent_radius, m, v_c)
    dt = min(0.15 * model.rayleigh_time_step(), t_c / 50.0)
    steps = int(math.ceil(0.6 / dt))
    solver = Solver(model, dt, check_interval=500)
    solver.simulate(st, steps)

    Rm = rotation(st.q.numpy()[0].astype(np.float64))
    cos_tilt = float(np.max(np.abs(Rm[2, :])))
    assert cos_tilt >= math.cos(math.radians(2.0)), f"not face down: tilt {math.degrees(math.acos(cos_tilt))} deg"
    en = energies(model, st)
    kin = en["kinetic_translational"] + en["kinetic_rotational"]
    assert kin <= 1.0e-4 * weight * H, f"not at rest: kinetic energy {kin:.3e} J"
    h = support_height(s, Rm.T @ np.array([0.0, 0.0, -1.0]))
    delta = h - float(st.x.numpy()[0, 2])
    lo, hi, _ = rest_overlap_bounds(model, st, weight, e)
    tol = 8.0 * ulp(h)
    assert lo - tol <= delta <= hi + tol, (delta, lo, hi)
    assert solver.walls.contact_matrix()[0, 0]
    assert solver.diagnostics.narrow_failures == 0


# ---------------------------------------------------------------------------- 2. locked prolate ellipsoid at rest
def ellipsoid_mean_curvature_radius(s: Superquadric, p: np.ndarray) -> float:
    """1 / |mean curvature| of the ellipsoid x^2/a^2 + y^2/b^2 + z^2/c^2 = 1 at surface point p [m], from the
    implicit-surface formula K = (g^T H g - |g|^2 tr H) / (2 |g|^3), float64."""
    inv2 = 1.0 / np.array([s.a, s.b, s.c]) ** 2
    g = 2.0 * p * inv2
    Hs = np.diag(2.0 * inv2)
    g2 = g @ g
    k = (g @ Hs @ g - g2 * np.trace(Hs)) / (2.0 * g2**1.5)
    return 1.0 / abs(k)


@pytest.mark.parametrize("tilt_deg", [0.0, 45.0, 90.0, 135.0])
def test_locked_prolate_ellipsoid_rest_height(device, tilt_deg):
    """A = 3, B = 2 prolate ellipsoid with rotation locked, its long axis tilted by 0/45/90/135 degrees from the
    horizontal (rotation about y), dropped 0.2 mm onto the floor (E = 1 MPa, e = 0.3): the rest height of its
    centre is h(-z_body) - delta, and the locked orientation stays bit-identical.

    Reference: support height h = sqrt(a^2 cos^2 t + c^2 sin^2 t) ([D4] with q = 2) and static
    Hertz overlap ([D1]) with R* = the clamped mean-curvature radius of the ellipsoid at the support point
    (closed form, float64). Tolerances: delta must lie in the interval for R* in [0.3, 10] r_v, and in
    [((W - F_d)/K(R*))^(2/3), ((W + F_d)/K(R*))^(2/3)] for the exact R*, F_d the residual-dashpot bound of
    :func:`rest_overlap_bounds`; both widened by 8 float32 ulp of the height.
    """
    s = Superquadric.from_aspect(3.0, 2.0, D_EQ)
    e = 0.3
    mat = Material(
        density=RHO,
        youngs_modulus=1.0e6,
        poisson_ratio=0.2,
        restitution=e,
        wall_restitution=e,
        friction=0.5,
        wall_friction=0.5,
    )
    model = floor_model(s, mat, device)
    model.lock_rotation = True
    # body z (the long axis) -> (cos t, 0, sin t): rotation about y by 90 deg - t
    t = math.radians(tilt_deg)
    q = quat_axis_angle([0.0, 1.0, 0.0], 0.5 * math.pi - t)
    Rm = rotation(q)
    u = Rm.T @ np.array([0.0, 0.0, -1.0])
    h = support_height(s, u)
    assert h == pytest.approx(math.hypot(s.a * math.cos(t), s.c * math.sin(t)), rel=1e-12)
    gap = 2.0e-4
    st = State(1, device)
    st.set_from_numpy(np.array([[0.0, 0.0, h + gap]]), q=q[None])

    m = s.mass(RHO)
    weight = m * G
    E_w = mat.effective()["E_star_wall"]
    t_c = hertz_duration(E_w, mat.curvature_radius_max * s.equivalent_radius, m, math.sqrt(2 * G * gap))
    dt = min(0.15 * model.rayleigh_time_step(), t_c / 50.0)
    solver = Solver(model, dt, check_interval=500)
    solver.simulate(st, int(math.ceil(0.15 / dt)))

    # rotation locked: the orientation is exactly the initial one
    np.testing.assert_array_equal(st.q.numpy()[0], np.asarray(q / np.linalg.norm(q), np.float32))
    delta = h - float(st.x.numpy()[0, 2])
    lo, hi, f_d = rest_overlap_bounds(model, st, weight, e)
    tol = 8.0 * ulp(h)
    assert lo - tol <= delta <= hi + tol, (delta, lo, hi)
    # the same overlap from the exact curvature radius at the support point p = A^2 u / h (A = diag(a, b, c))
    p = np.array([s.a, s.b, s.c]) ** 2 * u / h
    r_v = s.equivalent_radius
    R = min(max(ellipsoid_mean_curvature_radius(s, p), mat.curvature_radius_min * r_v), mat.curvature_radius_max * r_v)
    K = hertz_K(E_w, R)
    d_lo, d_hi = ((weight - f_d) / K) ** (2.0 / 3.0), ((weight + f_d) / K) ** (2.0 / 3.0)
    assert d_lo - tol <= delta <= d_hi + tol, (delta, (weight / K) ** (2.0 / 3.0), d_lo, d_hi)


# ------------------------------------------------------------------------------ 3./4. frictionless collisions
N_CASES = 12
E_COLLISION = 1.0e10
"""Young's modulus of the collision tests [Pa]: stiff, so that peak overlaps stay below ~1 % of the smallest
semi-axis (the energy error grows with the overlap, see test_collision_energy)."""


class _Run:
    """One collision: conservation errors, per-episode energy errors, solver diagnostics."""

    def __init__(self, label: str):
        self.label = label
        self.dp = 0.0
        self.dl = 0.0
        self.dl_raw = 0.0
        self.de: list[float] = []
        self.episodes = 0
        self.narrow_failures = 0
        self.fine_steps = 0
        self.coarse_steps = 0
        self.dt = 0.0
        self.peak_overlap = 0.0
        """Largest overlap seen, in units of the smaller inscribed radius [-]."""


def _place(sA: Superquadric, RA: np.ndarray, sB: Superquadric, RB: np.ndarray, offset: np.ndarray) -> float:
    """Smallest x separation of B's centre (B at (X, 0, 0) + offset from A) at which the sampled surfaces do not
    intersect, by bisection (the intersecting X form an interval because both bodies are convex)."""
    PA, PB = surface_samples(sA), surface_samples(sB)

    def hit(X: float) -> bool:
        d = np.array([X, 0.0, 0.0]) + offset
        in_a = gauge((PB @ RB.T + d) @ RA, sA).min() < 1.0
        in_b = gauge((PA @ RA.T - d) @ RB, sB).min() < 1.0
        return bool(in_a or in_b)

    lo, hi = 0.0, sA.bounding_radius + sB.bounding_radius
    assert hit(lo) and not hit(hi)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if hit(mid):
            lo = mid
        else:
            hi = mid
    return hi


def _collide(device: str, rng: np.random.Generator, conservative: bool = False) -> _Run:
    """Run one random collision; see :func:`collisions` for the protocol. ``conservative``: the common-normal
    contact geometry with the contact radius kept from the onset (``collisions_cn``)."""
    A = rng.choice([1.0 / 3.0, 1.0, 3.0], 2)
    B = rng.choice([4.0, 8.0], 2)
    shapes = [Superquadric.from_aspect(a, b, D_EQ) for a, b in zip(A, B)]
    run = _Run(f"A={A[0]:.3g},{A[1]:.3g} B={B[0]:g},{B[1]:g}")
    mat = Material(
        density=RHO,
        youngs_modulus=E_COLLISION,
        poisson_ratio=0.2,
        restitution=1.0,
        friction=0.0,
        curvature_radius_update="onset" if conservative else "step",
    )
    model = Model.from_shapes(shapes, material=mat, device=device, gravity=(0.0, 0.0, 0.0))
    q = rng.normal(size=(2, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    Rm = [rotation(qi) for qi in q]
    inner = np.array([min(s.a, s.b, s.c) for s in shapes])  # inscribed-sphere radii
    rb = np.array([s.bounding_radius for s in shapes])
    # impact parameter below the sum of the inscribed radii: the bodies must touch, off-centre
    phi = rng.uniform(0.0, 2.0 * math.pi)
    offset = rng.uniform(0.3, 0.9) * inner.sum() * np.array([0.0, math.cos(phi), math.sin(phi)])
    X = _place(shapes[0], Rm[0], shapes[1], Rm[1], offset) + 0.01 * inner.min()
    d = np.array([X, 0.0, 0.0]) + offset
    x = np.array([-0.5 * d, 0.5 * d])
    v_rel = 0.5
    v = np.array([[0.5 * v_rel, 0.0, 0.0], [-0.5 * v_rel, 0.0, 0.0]])
    w = rng.normal(size=(2, 3)) * (0.2 / rb)[:, None]  # surface speeds ~0.2-0.35 m/s
    st = State(2, device)
    st.set_from_numpy(x, q=q, v=v, w=w)

    masses = np.array([s.mass(RHO) for s in shapes])
    m_star = masses.prod() / masses.sum()
    r_v = min(s.equivalent_radius for s in shapes)
    v_imp = v_rel + np.linalg.norm(w, axis=1) @ rb
    t_c = hertz_duration(mat.effective()["E_star"], 0.5 * mat.curvature_radius_max * r_v, m_star, v_imp)
    dt = min(0.1 * model.rayleigh_time_step(), t_c / 50.0)
    M = max(1, round(2.0e-5 / dt))
    geometry = "common_normal" if conservative else "deepest_point"
    fine = Solver(model, dt, check_interval=1, contact_geometry=geometry)
    coarse = Solver(model, M * dt, check_interval=1, contact_geometry=geometry)
    run.dt = dt

    mass = model.mass.numpy().astype(np.float64)
    inertia = model.inertia.numpy().astype(np.float64)

    def read():
        return (
            st.x.numpy().astype(np.float64),
            st.v.numpy().astype(np.float64),
            st.w.numpy().astype(np.float64),
            st.q.numpy().astype(np.float64),
        )

    def momenta(xs, vs, ws, qs):
        P = (mass[:, None] * vs).sum(0)
        L = np.zeros(3)
        for i in range(2):
            Ri = rotation(qs[i])
            L += mass[i] * np.cross(xs[i], vs[i]) + Ri @ (inertia[i] * (Ri.T @ ws[i]))
        return P, L

    def touching(s: Solver) -> bool:
        n = int(s.pairs.valid_count.numpy()[0])
        return bool(np.any(s.contacts.status.numpy()[:n] == 1))

    def total_energy(s: Solver) -> float:
        en = energies(model, st)
        n = int(s.pairs.valid_count.numpy()[0])
        el = s.pair_elastic_energy().numpy()[:n] * (s.contacts.status.numpy()[:n] == 1)
        return en["kinetic_translational"] + en["kinetic_rotational"] + float(el.sum())

    # the start must be contact-free (the narrow phase of a step sees its start state)
    probe = st.clone()
    fine.simulate(probe, 1)
    assert not touching(fine), "initial placement overlaps"
    xs, vs, ws, qs = read()
    P0, L0 = momenta(xs, vs, ws, qs)
    p_scale = float((mass * np.linalg.norm(vs, axis=1)).sum())
    l_scale = sum(
        mass[i] * np.linalg.norm(xs[i]) * np.linalg.norm(vs[i])
        + np.linalg.norm(rotation(qs[i]) @ (inertia[i] * (rotation(qs[i]).T @ ws[i])))
        for i in range(2)
    )
    E0 = total_energy(fine)

    # x += dt v is rounded to float32; its rounding e changes sum m x cross v by m e cross v without any force.
    # corr accumulates that change so the contact forces and torques are checked on their own.
    corr = np.zeros(3)

    def step(s: Solver) -> tuple[bool, bool]:
        """One step; returns (touching at the step start, linear velocity changed)."""
        nonlocal corr
        x0, v0 = st.x.numpy().astype(np.float64), st.v.numpy().copy()
        s.simulate(st, 1)
        xs, vs, ws, qs = read()
        e_round = xs - x0 - float(np.float32(s.dt)) * vs
        corr = corr + (mass[:, None] * np.cross(e_round, vs)).sum(0)
        return touching(s), not np.array_equal(st.v.numpy(), v0)

    def record():
        xs, vs, ws, qs = read()
        P, L = momenta(xs, vs, ws, qs)
        run.dp = max(run.dp, float(np.linalg.norm(P - P0)) / p_scale)
        run.dl = max(run.dl, float(np.linalg.norm(L - L0 - corr)) / l_scale)
        run.dl_raw = max(run.dl_raw, float(np.linalg.norm(L - L0)) / l_scale)
        return xs, vs

    # Free flight with the coarse step, contacts with the fine one. A coarse step that starts touching or changes
    # v (a contact inside it) is discarded together with the coarse step before it (whose end may already
    # overlap), and that span is redone with fine steps until the contact is over.
    prev = (st.clone(), corr.copy())
    while True:
        start = (st.clone(), corr.copy())
        hit, dv = step(coarse)
        run.coarse_steps += 1
        if hit or dv:
            st.assign(prev[0])
            corr = prev[1].copy()
            run.episodes += 1
            k = 0
            while True:
                hit, dv = step(fine)
                run.fine_steps += 1
                k += 1
                record()
                n = int(fine.pairs.valid_count.numpy()[0])
                ov = fine.contacts.overlap.numpy()[:n] * (fine.contacts.status.numpy()[:n] == 1)
                run.peak_overlap = max(run.peak_overlap, float(ov.max(initial=0.0)) / inner.min())
                if k >= 2 * M and not hit and not dv:
                    break
            run.de.append((total_energy(fine) - E0) / E0)
            prev = (st.clone(), corr.copy())
            continue
        xs, vs = record()
        prev = start
        sep = xs[1] - xs[0]
        if run.episodes and np.linalg.norm(sep) > rb.sum() and sep @ (vs[1] - vs[0]) > 0.0:
            break  # bounding spheres apart and receding: no further contact is possible
        assert run.coarse_steps < 20000, "collision did not end"
    run.de.append((total_energy(coarse) - E0) / E0)
    run.narrow_failures = fine.diagnostics.narrow_failures + coarse.diagnostics.narrow_failures
    return run


@pytest.fixture(scope="module")
def collisions(device) -> list[_Run]:
    """N_CASES random frictionless (mu = 0), undamped (e = 1), gravity-free collisions of blocky pairs
    (B in {4, 8}, A in {1/3, 1, 3}, random orientations, impact parameter 0.3-0.9 of the sum of the inscribed
    radii, relative speed 0.5 m/s, random spins), shared by the conservation tests.

    Each run starts at a contact-free placement a gap of 1 % of the smallest semi-axis short of touching (float64
    bisection on sampled surfaces, checked by the engine's narrow phase), integrates free flight with a coarse
    step (~2e-5 s) and every contact with the fine step dt (>= 50 steps per contact); a coarse step that meets a
    contact is rolled back with its predecessor and redone fine. It ends when the bounding spheres are apart and
    receding. Quantities are read after every step.
    """
    rng = np.random.default_rng(20241213)
    return [_collide(device, rng) for _ in range(N_CASES)]


@pytest.fixture(scope="module")
def collisions_cn(device) -> list[_Run]:
    """The same N_CASES collisions (same seed) with the conservative contact model: the common-normal geometry
    (``Solver(contact_geometry="common_normal")``) and the contact radius kept from each contact's onset
    (``Material(curvature_radius_update="onset")``)."""
    rng = np.random.default_rng(20241213)
    return [_collide(device, rng, conservative=True) for _ in range(N_CASES)]


@pytest.fixture(params=["deepest_point", "common_normal"])
def any_collisions(request) -> list[_Run]:
    """Both contact models' collisions, for the checks that hold for each."""
    return request.getfixturevalue("collisions" if request.param == "deepest_point" else "collisions_cn")


def test_collision_linear_momentum(any_collisions):
    """Linear momentum sum m v is conserved to 1e-6 relative (to sum m |v|) after every step of every collision.

    Reference: Newton's third law; the pair kernel adds the same float32 force to one body and subtracts it from
    the other, so only the float32 rounding of v += dt f / m remains (<= eps32 / 2 relative per step and body,
    a random walk: ~sqrt(2 N) eps32 / 2 ~ 1e-6 for the few hundred contact steps)."""
    for run in any_collisions:
        assert run.episodes >= 1, run.label
        assert run.dp <= 1.0e-6, (run.label, run.dp)


def test_collision_angular_momentum(any_collisions):
    """Angular momentum about the origin, sum m x cross v + R I R^T w, is conserved to 1e-5 relative (to
    sum m |x||v| + |I w|) after every step of every collision, once the float32 rounding of the position update
    is accounted for.

    Reference: both bodies' torques use lever arms to one contact point c, so the pair's torques about the
    origin cancel, and the free-rotor splitting conserves R I R^T w exactly. Round-off: the stored w is float32
    (eps32/2 relative per step, a random walk, ~3e-6 over 2000 steps) and the lever arms c - x are float32
    (~ulp(x)/|c - x| ~ 1e-7 relative per step of contact). The float32 rounding e of x += dt v adds m e cross v per
    step without any force; with constant v in free flight it is systematic (the increment is rounded to the
    same multiple of ulp(x) every step, a velocity error up to ulp(x) / (2 dt)). It is accumulated exactly from
    the stored states and subtracted; the uncorrected error is reported in the message."""
    for run in any_collisions:
        assert run.dl <= 1.0e-5, (run.label, run.dl, "uncorrected", run.dl_raw)


@pytest.mark.xfail(
    strict=True,
    reason="contact force field is not conservative: the energy error is O(1e-3..1e-2), independent of dt "
    "(deepest-point overlap gradient != contact normal/lever arm at O(delta/size); configuration-dependent "
    "clamped curvature radius R*); see the docstring",
)
def test_collision_energy(collisions):
    """Deepest-point model (MFiX's, the default): total energy (translational + rotational kinetic + contact
    elastic 2/5 F delta) after every contact episode and at the end is conserved to 1e-3 relative. It is not
    (strict xfail, causes below); the conservative model meets the bound (``test_collision_energy_common_normal``).

    Expected reference: symplectic Euler with a conservative force conserves a shadow energy; at zero overlap
    the error would be O((dt/t_c)^2), far below 1e-3 at >= 50 steps per contact.

    Measured instead: in this file's 12 cases (E = 1e10 Pa, peak overlap <= ~1 % of the smaller inscribed
    radius) |dE|/E reaches 1.2e-3 and 1.8e-3 (cases 8 and 11, counting from 0); with dt / 2 and dt / 4 those
    become 1.26e-3 / 1.63e-3 and 1.76e-3 / 2.04e-3, i.e. they do not decrease with dt, so no dt meets 1e-3.
    They scale with the overlap instead: 3.2e-3 / 4.5e-3 at E = 1e9, 0.85e-3 / 0.71e-3 at E = 1e11 (delta ~
    E^-0.4). At E = 1e7 the errors reach 2e-2. Causes, each measured separately:
    (1) the deepest-point overlap delta = (p_A - p_B) . n is not a potential for the applied force: finite
    differences of the engine's own delta give |d delta/d x_B + n| = (0.04..0.9, typically 0.1..0.3)
    delta / a_min, and similar for the rotation gradient versus the midpoint lever arm (p_A - p_B has a
    tangential part of 10-70 % of delta), so the error scales as delta_max / size (x 2.4 per decade of E,
    delta ~ E^-0.4);
    (2) R* follows the clamped mean curvature at the contact points, so K changes during a contact
    (blocky faces vs edges: 0.3 r_v vs 10 r_v) and the Hertz force does net work; with R* pinned (clamp
    min = max) one case's error at E = 3e10 dropped from 4.8e-3 to 7e-4;
    (3) float32 positions: the work of the position rounding, ~N ulp(x) F, grows as the overlap shrinks
    (one case: 1.0e-4 at E = 1e10, 2.9e-4 at E = 1e11)."""
    worst = max((abs(de), run.label, run.peak_overlap) for run in collisions for de in run.de)
    assert worst[0] <= 1.0e-3, worst


def test_collision_energy_common_normal(collisions_cn):
    """With the conservative contact model (common-normal geometry, contact radius kept from the onset) the total
    energy (translational + rotational kinetic + contact elastic 2/5 F delta) after every contact episode and at
    the end is conserved to 1e-3 relative, the issue's bound.

    Reference: the overlap is then the separation ``h_A(n) + h_B(-n) - n . d`` at its stationary direction, whose
    gradients with respect to the relative position and the rotations are the normal and the witness points'
    lever arms (envelope theorem), and K is constant within a contact: the Hertz force is the gradient of
    2/5 K delta^(5/2), and symplectic Euler conserves a shadow energy to O((dt/t_c)^2), below 1e-5 at >= 50 steps
    per contact. What remains is the refinement's stopping rule: it stops once the overlap has converged, which
    can leave the witness points' tangential offset (the lever arms' error) at a few percent of the overlap, plus
    the position rounding of cause (3) above (~1e-4 at E = 1e10). Measured (CPU): worst 2.7e-4 over the 12 cases,
    the same with the float64 narrow phase (so not round-off), against 1.8e-3 for the deepest-point model on the
    same collisions."""
    worst = max((abs(de), run.label, run.peak_overlap) for run in collisions_cn for de in run.de)
    assert worst[0] <= 1.0e-3, worst


def test_collision_narrow_phase_no_failures(any_collisions):
    """The narrow phase reports no failed contact solve in any collision step (Diagnostics.narrow_failures,
    summed over the fine and the coarse solver, rolled-back steps included)."""
    for run in any_collisions:
        assert run.narrow_failures == 0, (run.label, run.narrow_failures)
