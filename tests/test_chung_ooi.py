# SPDX-License-Identifier: Apache-2.0
"""Chung & Ooi (2011) DEM benchmarks 1-7 run through the full superquadric path (narrow phase, contact law,
walls, integrator) with A = 1, B = 2 particles, i.e. spheres described as superquadrics.

References: Chung & Ooi (2011) tests 1-7 (docs/references.md): the Hertz closed forms [D1], the restitution
table [D2] and the rigid-body impulse limits [D3] computed for them. Time steps are t_c / 200 or finer, so the
sampled peak overlap and force are within (pi dt / t_c)^2 / 2 < 2e-4 of the continuous peak, and contact
durations found by linear interpolation of the zero crossings are accurate to O(dt^2 / t_c^2). The symplectic
Euler integrator conserves the Hertz energy to O(dt / t_c) per impact, about 0.5 %, which is why the elastic
tests use 1 % tolerances.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sqwarp.model import Material, Model, PlaneWall
from sqwarp.shapes import Superquadric
from sqwarp.solver import Solver
from sqwarp.state import State


def hertz_peak(E_star: float, R_star: float, m_star: float, v: float) -> tuple[float, float, float]:
    """delta_max, F_max, t_c of an elastic Hertz impact at approach speed v (Johnson 1985; [D1])."""
    K = 4.0 / 3.0 * E_star * math.sqrt(R_star)
    dmax = (15.0 * m_star * v * v / (16.0 * E_star * math.sqrt(R_star))) ** 0.4
    return dmax, K * dmax**1.5, 2.9432 * dmax / v


def _sphere_wall_model(R, mat, device, walls=None):
    s = Superquadric(R, R, R, 2.0, 2.0)
    wl = walls if walls is not None else [PlaneWall(point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))]
    return Model.from_shapes([s], material=mat, device=device, gravity=(0.0, 0.0, 0.0), walls=wl)


def _track(solver: Solver, state: State, steps: int, source: str):
    """Run step by step; return per-step overlap and normal force of the one contact (pair 0 or wall 0)."""
    ov = np.zeros(steps)
    fn = np.zeros(steps)
    for k in range(steps):
        solver.simulate(state, 1)
        if source == "pair":
            ov[k] = max(float(solver.contacts.overlap.numpy()[0]), 0.0) * (solver.contacts.status.numpy()[0] == 1)
            fn[k] = solver.contacts.normal_force.numpy()[0]
        else:
            x = state.x.numpy()[0]
            R = solver.model.shapes[0].c
            ov[k] = max(R - x[2], 0.0)
            fn[k] = solver.walls.per_wall(solver.walls.normal_force)[0, 0]
    return ov, fn


def _duration(ov: np.ndarray, dt: float) -> float:
    """Contact duration from the first to the last positive overlap, with linearly interpolated ends."""
    idx = np.nonzero(ov > 0)[0]
    a, b = idx[0], idx[-1]
    # before a and after b the (signed) overlap would be negative; interpolate with the slope of the curve
    t0 = a - ov[a] / max(ov[a + 1] - ov[a], 1e-300)
    t1 = b + ov[b] / max(ov[b - 1] - ov[b], 1e-300)
    return (t1 - t0) * dt


def test_co1_two_spheres_elastic(device):
    """CO-1: glass spheres R = 0.01 m at +-10 m/s, e = 1 (Chung & Ooi 2011, test 1; [D1]: delta_max 274.1 um,
    F_max 10.70 kN, t_c 40.34 us). Peak overlap, peak force and duration within 1 % (see module docstring);
    the rebound speed equals the approach speed within 1 % (e = 1, energy drift O(dt/t_c))."""
    R = 0.01
    mat = Material(density=2800.0, youngs_modulus=4.8e10, poisson_ratio=0.2, restitution=1.0, friction=0.0)
    s = Superquadric(R, R, R, 2.0, 2.0)
    model = Model.from_shapes([s, s], material=mat, device=device, gravity=(0.0, 0.0, 0.0))
    m = s.mass(2800.0)
    E_star = mat.effective()["E_star"]
    dmax, fmax, tc = hertz_peak(E_star, R / 2, m / 2, 20.0)
    assert dmax == pytest.approx(274.1e-6, rel=2e-3) and tc == pytest.approx(40.34e-6, rel=2e-3)
    dt = tc / 400
    gap = 2.0e-6
    st = State(2, device)
    st.set_from_numpy(np.array([[-R - gap / 2, 0, 0], [R + gap / 2, 0, 0]]), v=np.array([[10.0, 0, 0], [-10.0, 0, 0]]))
    solver = Solver(model, dt, skin=0.2 * R)
    steps = int(1.3 * tc / dt) + 20
    ov, fn = _track(solver, st, steps, "pair")
    assert ov.max() == pytest.approx(dmax, rel=1e-2)
    assert fn.max() == pytest.approx(fmax, rel=1e-2)
    assert _duration(ov, dt) == pytest.approx(tc, rel=1e-2)
    v = st.v.numpy()
    assert -v[0, 0] == pytest.approx(10.0, rel=1e-2) and v[1, 0] == pytest.approx(10.0, rel=1e-2)


def test_co2_sphere_rigid_wall_elastic(device):
    """CO-2: Al alloy sphere (nu 0.30) R = 0.1 m at 0.2 m/s on a rigid plane (Chung & Ooi test 2; [D1]: 49.72 um,
    11.37 kN, 731.6 us), e = 1. Peak overlap, peak force, duration within 1 %."""
    R = 0.1
    mat = Material(
        density=2699.0,
        youngs_modulus=7.0e10,
        poisson_ratio=0.3,
        restitution=1.0,
        wall_restitution=1.0,
        friction=0.0,
        wall_friction=0.0,
        wall_youngs_modulus=math.inf,
    )
    model = _sphere_wall_model(R, mat, device)
    m = model.shapes[0].mass(2699.0)
    dmax, fmax, tc = hertz_peak(mat.effective()["E_star_wall"], R, m, 0.2)
    assert dmax == pytest.approx(49.72e-6, rel=2e-3) and fmax == pytest.approx(11370, rel=2e-3)
    dt = tc / 400
    st = State(1, device)
    st.set_from_numpy(np.array([[0, 0, R + 1e-7]]), v=np.array([[0, 0, -0.2]]))
    solver = Solver(model, dt, skin=0.05 * R)
    ov, fn = _track(solver, st, int(1.3 * tc / dt) + 10, "wall")
    assert ov.max() == pytest.approx(dmax, rel=1e-2)
    assert fn.max() == pytest.approx(fmax, rel=1e-2)
    assert _duration(ov, dt) == pytest.approx(tc, rel=1e-2)
    assert st.v.numpy()[0, 2] == pytest.approx(0.2, rel=1e-2)


# e_in -> realised e_out, tension allowed and force clamped >= 0 (RK4 reference, docs/references.md [D2])
RESTITUTION_TABLE = [
    (0.2, 0.2000, 0.3249),
    (0.5, 0.5000, 0.5503),
    (0.8, 0.8000, 0.8081),
    (0.9, 0.9000, 0.9020),
]


@pytest.mark.parametrize("clamp", [True, False], ids=["clamped", "tension"])
def test_co3_restitution(device, clamp):
    """CO-3: Al oxide sphere R = 2.5 mm at 3.9 m/s on a rigid plane, e_in in {0.2, 0.5, 0.8, 0.9}. Realised
    restitution within 5e-3 of the RK4 table [D2] of docs/references.md (clamped column when the tension clamp is
    on, e_in when tension is allowed); the 5e-3 covers the O(dt/t_c) = 0.25 % energy error of the integrator at
    dt = t_c/400."""
    R = 0.0025
    for e_in, e_tension, e_clamped in RESTITUTION_TABLE:
        mat = Material(
            density=4000.0,
            youngs_modulus=3.8e11,
            poisson_ratio=0.23,
            restitution=e_in,
            wall_restitution=e_in,
            friction=0.0,
            wall_friction=0.0,
            wall_youngs_modulus=math.inf,
            clamp_tension=clamp,
        )
        model = _sphere_wall_model(R, mat, device)
        m = model.shapes[0].mass(4000.0)
        _, _, tc = hertz_peak(mat.effective()["E_star_wall"], R, m, 3.9)
        dt = tc / 400
        st = State(1, device)
        st.set_from_numpy(np.array([[0, 0, R + 1e-8]]), v=np.array([[0, 0, -3.9]]))
        solver = Solver(model, dt, skin=0.05 * R, check_interval=100)
        solver.simulate(st, int(2.0 * tc / dt))
        e_out = st.v.numpy()[0, 2] / 3.9
        expected = e_clamped if clamp else e_tension
        assert e_out == pytest.approx(expected, abs=5e-3), (e_in, e_out, expected)


def _oblique_rigid(theta_deg: float, V: float, mu: float, e: float, R: float):
    """Rigid-body impulse solution (Maw, Barber & Fawcett 1976; [D3]): v_t', omega', rebound angle (deg)."""
    th = math.radians(theta_deg)
    vt, vn = V * math.sin(th), V * math.cos(th)
    if math.tan(th) < 3.5 * mu * (1 + e):
        vt2 = 5.0 / 7.0 * vt
        w = vt2 / R
    else:
        vt2 = vt - mu * (1 + e) * vn
        w = 2.5 * mu * (1 + e) * vn / R
    return vt2, w, math.degrees(math.atan((vt2 - w * R) / (e * vn)))


def test_co4_oblique_impact(device):
    """CO-4: Al oxide sphere R = 2.5 mm, |V| = 3.9 m/s, mu = 0.092, e = 0.98 on a wall of the same material,
    incidence 40-80 deg. Tangential restitution e_t, rebound spin and contact-patch rebound angle within 2 % of
    the rigid-body gross-sliding solution ([D3]; within 1-2 % expected for theta >= 40 deg: Mindlin
    compliance makes the contact stick briefly near the end, which the rigid limit ignores). The rigid formulas
    use the realised normal restitution of the run (0.9801 with the default tension clamp, [D2])."""
    R = 0.0025
    V, mu, e = 3.9, 0.092, 0.98
    mat = Material(
        density=4000.0,
        youngs_modulus=3.8e11,
        poisson_ratio=0.23,
        restitution=e,
        wall_restitution=e,
        friction=mu,
        wall_friction=mu,
    )
    for theta in (40.0, 50.0, 60.0, 70.0, 80.0):
        model = _sphere_wall_model(R, mat, device)
        m = model.shapes[0].mass(4000.0)
        th = math.radians(theta)
        vn, vt = V * math.cos(th), V * math.sin(th)
        _, _, tc = hertz_peak(mat.effective()["E_star_wall"], R, m, vn)
        dt = tc / 400
        st = State(1, device)
        st.set_from_numpy(np.array([[0, 0, R + 1e-8]]), v=np.array([[vt, 0, -vn]]))
        solver = Solver(model, dt, skin=0.05 * R, check_interval=100)
        solver.simulate(st, int(1.5 * tc / dt))
        v = st.v.numpy()[0]
        w = st.w.numpy()[0]
        e_n = v[2] / vn
        vt2_ref, w_ref, ang_ref = _oblique_rigid(theta, V, mu, e_n, R)
        # forward rolling along +x on a floor is a positive spin about +y (bottom point: v_x - omega_y R)
        w_num = w[1]
        ang = math.degrees(math.atan((v[0] - w_num * R) / (e_n * vn)))
        assert e_n == pytest.approx(0.9801, abs=2e-3)
        assert v[0] / vt == pytest.approx(vt2_ref / vt, rel=2e-2), theta
        assert w_num == pytest.approx(w_ref, rel=2e-2), theta
        assert ang == pytest.approx(ang_ref, rel=2e-2), theta


def test_co5_gross_sliding_spin(device):
    """CO-5: sphere on a plane at constant v_n = 5 m/s and large v_t (x = v_t/(mu v_n) in {10, 20}), e = 1,
    mu = 0.3, steel on a rigid wall. In gross sliding (rigid-body impulse theory, [D3])
    R omega'/(mu V_n) = -(5/2)(1 + e) = -5 and V'_s/(mu V'_n) = x - 3.5 (1 + e)/e = x - 7, within 1 %.
    The radius is 5 mm instead of Kratos' 1e-5 m so the float32 positions resolve the overlap."""
    R = 0.005
    mu, vn = 0.3, 5.0
    mat = Material(
        density=7850.0,
        youngs_modulus=2.08e11,
        poisson_ratio=0.3,
        restitution=1.0,
        wall_restitution=1.0,
        friction=mu,
        wall_friction=mu,
        wall_youngs_modulus=math.inf,
    )
    for x_in in (10.0, 20.0):
        model = _sphere_wall_model(R, mat, device)
        m = model.shapes[0].mass(7850.0)
        _, _, tc = hertz_peak(mat.effective()["E_star_wall"], R, m, vn)
        dt = tc / 400
        st = State(1, device)
        vt = x_in * mu * vn
        st.set_from_numpy(np.array([[0, 0, R + 1e-8]]), v=np.array([[vt, 0, -vn]]))
        solver = Solver(model, dt, skin=0.1 * R + 2 * vt * tc, check_interval=100)
        solver.simulate(st, int(1.5 * tc / dt))
        v = st.v.numpy()[0]
        w = st.w.numpy()[0]
        # spin in the forward-rolling sense (+y for motion along +x); Chung & Ooi plot it with the opposite
        # sign, hence their -5
        spin = R * w[1] / (mu * vn)
        assert spin == pytest.approx(5.0, rel=1e-2)
        recoil = (v[0] - w[1] * R) / (mu * v[2])
        assert recoil == pytest.approx(x_in - 7.0, rel=1e-2)


def test_co6_spinning_sphere_sliding(device):
    """CO-6: Al alloy sphere R = 0.1 m, v_n = 0.2 m/s, mu = 0.4, e = 0.5, with a spin that makes the contact
    slide throughout (tan theta_i = V_s/V_n in {3, 6, 10}, above 3.5 mu (1 + e) = 2.1). Rigid-body reference
    ([D3]): beta = -V'_s/V_s = x - 1 with x = 3.5 mu (1 + e) V_n / V_s, within 1 %, using the
    run's realised normal restitution e (0.550 with the default tension clamp). The clamp matters here: with
    tension allowed the normal impulse includes an attractive tail that Coulomb friction (capped by the
    compressive force) does not see, so the impulse ratio is not mu."""
    R = 0.1
    mu, vn, e = 0.4, 0.2, 0.5
    mat = Material(
        density=2700.0,
        youngs_modulus=7.0e10,
        poisson_ratio=0.33,
        restitution=e,
        wall_restitution=e,
        friction=mu,
        wall_friction=mu,
        wall_youngs_modulus=math.inf,
    )
    for tan_i in (3.0, 6.0, 10.0):
        model = _sphere_wall_model(R, mat, device)
        m = model.shapes[0].mass(2700.0)
        _, _, tc = hertz_peak(mat.effective()["E_star_wall"], R, m, vn)
        dt = tc / 400
        vs = tan_i * vn  # contact-point slip speed, here from spin alone (no translation along x)
        st = State(1, device)
        # spin about -y: the bottom point (-R z) moves at omega x (-R z) = +vs along x
        st.set_from_numpy(np.array([[0, 0, R + 1e-8]]), v=np.array([[0.0, 0, -vn]]), w=np.array([[0, -vs / R, 0]]))
        solver = Solver(model, dt, skin=0.05 * R, check_interval=100)
        solver.simulate(st, int(1.5 * tc / dt))
        v = st.v.numpy()[0]
        w = st.w.numpy()[0]
        vs_out = v[0] + (np.cross(w, [0, 0, -R]))[0]
        e_n = v[2] / vn
        assert e_n == pytest.approx(0.5503, abs=2e-3)
        beta = -vs_out / vs
        x = 3.5 * mu * (1 + e_n) * vn / vs
        assert beta == pytest.approx(x - 1.0, rel=1e-2), tan_i


def test_co7_counter_spin_no_slip(device):
    """CO-7: two identical Al alloy spheres R = 0.1 m at +-0.2 m/s with equal and opposite spins, so the contact
    points move together: no tangential relative motion, so no friction force and omega' = omega_0, V'_t = 0
    (Chung & Ooi test 7; Kratos' benchmark 7 identity line). Tolerance: float32 round-off of omega, 1e-5
    relative (no physical tolerance: the tangential force is identically zero up to round-off)."""
    R = 0.1
    mat = Material(density=2700.0, youngs_modulus=7.0e10, poisson_ratio=0.33, restitution=0.5, friction=0.4)
    s = Superquadric(R, R, R, 2.0, 2.0)
    model = Model.from_shapes([s, s], material=mat, device=device, gravity=(0.0, 0.0, 0.0))
    _, _, tc = hertz_peak(mat.effective()["E_star"], R / 2, s.mass(2700.0) / 2, 0.4)
    dt = tc / 200
    for w0 in (0.175, 5.0, 21.0):
        st = State(2, device)
        st.set_from_numpy(
            np.array([[-R - 1e-7, 0, 0], [R + 1e-7, 0, 0]]),
            v=np.array([[0.2, 0, 0], [-0.2, 0, 0]]),
            w=np.array([[0, 0, w0], [0, 0, -w0]]),
        )
        solver = Solver(model, dt, skin=0.05 * R, check_interval=100)
        solver.simulate(st, int(1.5 * tc / dt))
        w = st.w.numpy()
        v = st.v.numpy()
        assert w[0, 2] == pytest.approx(w0, rel=1e-5) and w[1, 2] == pytest.approx(-w0, rel=1e-5)
        assert abs(v[0, 1]) < 1e-5 * 0.2 and abs(v[1, 1]) < 1e-5 * 0.2
