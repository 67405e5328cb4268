# SPDX-License-Identifier: Apache-2.0
"""Initial packings for deposition (``sqwarp.scene``) and a 1,000-particle settling run checked against the
conservation of energy.

References: float64 brute-force geometry for the packings (all-pairs distances, the rotation matrix of each
quaternion written out independently of the package), and the work-energy theorem for the settling run.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from sqwarp.model import Material, Model
from sqwarp.scene import (
    box_walls,
    check_no_overlap,
    lattice_capacity,
    lattice_pack,
    overlapping_pairs,
    random_quaternions,
)
from sqwarp.shapes import Superquadric
from sqwarp.solver import Solver
from sqwarp.state import State


def _rotation_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 4) unit quaternions (x, y, z, w), body to world (textbook form)."""
    x, y, z, w = (q[:, k] for k in range(4))
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def _min_pair_distance(x: np.ndarray) -> float:
    """Smallest centre distance over all pairs, float64 brute force."""
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    d[np.diag_indices(len(x))] = np.inf
    return float(d.min())


def test_packing():
    """lattice_pack output against float64 brute force: all-pairs centre distances >= 2 r_b (disjoint
    bounding spheres, hence disjoint particles), every bounding sphere inside the region, the requested count,
    bottom-up fill order, and a tilt ``theta`` putting the long axis (body z) at (cos theta, 0, sin theta).
    Tolerances are float64 round-off (1e-12 relative) except for the statistical uniformity check, whose bound
    is the 0.1 % Kolmogorov-Smirnov critical value 1.95 / sqrt(N)."""
    s = Superquadric.from_aspect(2.0, 5.0, 0.01)  # prolate, so the long axis is body z
    rb = s.bounding_radius
    lo = np.array([0.0, -0.02, 0.01])
    hi = np.array([0.09, 0.05, 0.2])
    tol = 1e-12 * rb
    nx, ny, nz = lattice_capacity(rb, lo, hi, spacing_factor=1.03)
    cap = nx * ny * nz
    # the site count follows from the spacing alone: n = floor((L - 2 r_b) / s) + 1 per axis
    sp = 1.03 * 2 * rb
    assert (nx, ny, nz) == tuple(int((hi[k] - lo[k] - 2 * rb) // sp) + 1 for k in range(3))

    for orientation, jitter in [("random", 0.0), (None, 0.0), (30.0, 1.0), (0.0, 0.5), (90.0, 0.0)]:
        for count in (None, 37, cap):
            pos, q = lattice_pack(
                s,
                lo,
                hi,
                count,
                rng=np.random.default_rng(1),
                orientation=orientation,
                spacing_factor=1.03,
                jitter=jitter,
            )
            n = cap if count is None else count
            assert pos.shape == (n, 3) and q.shape == (n, 4)
            assert pos.dtype == np.float64 and q.dtype == np.float64
            assert _min_pair_distance(pos) >= 2 * rb - tol
            assert check_no_overlap(pos, q, s)
            assert np.all(pos - rb >= lo - tol) and np.all(pos + rb <= hi + tol)
            assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
            if jitter == 0.0:
                # bottom-up, row by row: z never decreases along the list, and within a layer y never does
                assert np.all(np.diff(pos[:, 2]) >= -tol)
                same = np.abs(np.diff(pos[:, 2])) < tol
                assert np.all(np.diff(pos[:, 1])[same] >= -tol)
                assert np.isclose(pos[:, 2].min(), lo[2] + rb, rtol=0, atol=tol)
            axis = _rotation_matrices(q)[:, :, 2]
            if orientation is None:
                assert np.allclose(q, [0, 0, 0, 1])
            elif not isinstance(orientation, str):
                t = math.radians(orientation)
                assert np.allclose(axis, [math.cos(t), 0.0, math.sin(t)], atol=1e-12)

    # a small orientation jitter stays within its bound around the tilted axis
    _, q = lattice_pack(s, lo, hi, rng=2, orientation=60.0, orientation_jitter_deg=5.0, spacing_factor=1.03)
    axis = _rotation_matrices(q)[:, :, 2]
    ref = np.array([math.cos(math.radians(60.0)), 0.0, math.sin(math.radians(60.0))])
    ang = np.degrees(np.arccos(np.clip(axis @ ref, -1.0, 1.0)))
    assert ang.max() <= 5.0 + 1e-9 and ang.max() > 1.0

    # uniform rotations: the image of body z is uniform on the sphere, so its z component is uniform on
    # [-1, 1] (Archimedes)
    nq = 4000
    z = np.sort(_rotation_matrices(random_quaternions(nq, np.random.default_rng(3)))[:, 2, 2])
    ks = np.max(np.abs(np.arange(1, nq + 1) / nq - (z + 1.0) / 2.0))
    assert ks < 1.95 / math.sqrt(nq)

    # overlap detection agrees with brute force on a perturbed set
    pos, q = lattice_pack(s, lo, hi, rng=4, spacing_factor=1.03)
    pos[7] = pos[8] + 0.3 * rb
    pos[20] = pos[3] + np.array([0.0, 1.9 * rb, 0.0])
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    ref_pairs = np.argwhere(np.triu(d < 2 * rb, 1))
    assert np.array_equal(overlapping_pairs(pos, rb), ref_pairs) and len(ref_pairs) >= 2
    assert not check_no_overlap(pos, q, s)

    with pytest.raises(ValueError, match=f"holds only {cap} particles"):
        lattice_pack(s, lo, hi, cap + 1, rng=0, spacing_factor=1.03)
    with pytest.raises(ValueError, match="empty"):
        lattice_pack(s, hi, lo, 1, rng=0)
    with pytest.raises(ValueError, match="holds no particle"):
        lattice_pack(s, lo, lo + 1.5 * rb, 1, rng=0)
    with pytest.raises(ValueError, match="orientation"):
        lattice_pack(s, lo, hi, 1, rng=0, orientation="upright")

    walls = box_walls(lo, hi, top=True)
    assert [w.name for w in walls] == ["floor", "x_lo", "x_hi", "y_lo", "y_hi", "top"]
    centre = 0.5 * (lo + hi)
    for w in walls:
        # inward normals: the box centre is on the +normal side, at half the box size from the wall
        dist = float(np.dot(centre - np.asarray(w.point), np.asarray(w.normal)))
        half = 0.5 * float(np.abs(np.dot(hi - lo, np.asarray(w.normal))))
        assert dist == pytest.approx(half, rel=1e-12)
    assert len(box_walls(lo, hi)) == 5


# ------------------------------------------------------------------------------------------------ settling
D_EQ = 0.01
"""Volume-equivalent diameter [m]."""
STEPS_PER_CONTACT = 40
"""Time steps per shortest Hertz contact at the largest impact speed."""
V_IMPACT = 0.8
"""Impact speed that sets the time step [m/s]: above the largest particle speed of the run (measured 0.71).
A pair's approach speed can exceed it, but t_c ~ v^(-1/5), so even twice this speed leaves 35 steps."""


def _contact_time_min(shape: Superquadric, mat: Material) -> float:
    """Shortest Hertz contact duration t_c = 2.9432 delta_max / v at ``V_IMPACT`` [s] (docs/references.md, [D1]):
    the stiffest contact has the largest clamped radius (``curvature_radius_max`` r_v, flat faces); the
    particle-particle pair (R* = r_max r_v / 2, m* = m / 2, E*) is shorter than the wall pair (R* = r_max r_v,
    m* = m, E*_wall = E* for a wall of the particle material)."""
    eff = mat.effective()
    m = shape.mass(mat.density)
    r = mat.curvature_radius_max * shape.equivalent_radius
    tcs = []
    for e_star, r_star, m_star in ((eff["E_star"], 0.5 * r, 0.5 * m), (eff["E_star_wall"], r, m)):
        dmax = (15.0 * m_star * V_IMPACT**2 / (16.0 * e_star * math.sqrt(r_star))) ** 0.4
        tcs.append(2.9432 * dmax / V_IMPACT)
    return min(tcs)


def _energy_terms(solver: Solver, model: Model, state: State) -> dict[str, float]:
    """Energies [J]: potential relative to z = 0, kinetic, dissipated, and the elastic energy stored in the
    touching pairs (status 1, slots below the pair count) and wall contacts."""
    from sqwarp.kernels.integrate import energies

    e = energies(model, state)
    pc = int(solver.pairs.pair_count.numpy()[0])
    touching = solver.contacts.status.numpy()[:pc] == 1
    e["elastic_pairs"] = float(np.sum(solver.pair_elastic_energy().numpy()[:pc][touching].astype(np.float64)))
    e["elastic_walls"] = float(np.sum(solver.walls.elastic.numpy().astype(np.float64)))
    e["kinetic"] = e["kinetic_translational"] + e["kinetic_rotational"]
    e["balance"] = e["total"] + e["elastic_pairs"] + e["elastic_walls"]
    e["contacts"] = int(np.count_nonzero(touching))
    return e


@pytest.mark.slow
def test_settling_energy_balance(device):
    """1,000 superquadrics (A = 1, B = 5, d_eq = 10 mm) on a compact random-orientation lattice settle under
    gravity in an open box (floor z = 0 and four side walls), E = 5 MPa, e = 0.3, mu = 0.5.

    Reference: conservation of energy (work-energy theorem). With the potential ``U = sum m g z`` relative to
    z = 0, ``U_0 = U + K_trans + K_rot + D + W_el`` at all times, where D is the energy dissipated by contact
    damping and friction (accumulated by the contact law independently of the integrator) and W_el the elastic
    energy stored in the touching pairs and wall contacts. The closure is checked at the end to 1 % of U_0 and
    to ``dt / t_c,min`` = 1/40 of the released energy ``U_0 - U``: symplectic Euler's energy error is
    O(dt / t_c) per impact (module docstring of test_chung_ooi), and every joule released passes through the
    contacts, none of which lasts fewer than 40 steps (``t_c,min`` at an impact speed above the run's largest
    particle speed). Measured, the residual is first order in dt, as this argument says (2.9 %, 1.4 % and
    0.7 % of the released energy at t_c,min / 19, / 38 and / 76), i.e. truncation error rather than a leak in
    the bookkeeping. The run ends at rest, defined as K / U_0 < 1e-4 (an rms speed of about 1 cm/s here) at
    two consecutive checks ~23 ms apart, which must happen within 0.9 s of simulated time. No narrow-phase
    solve may fail.
    """
    shape = Superquadric.from_aspect(1.0, 5.0, D_EQ)
    n_side = 10
    spacing_factor = 1.02
    rb = shape.bounding_radius
    width = n_side * spacing_factor * 2.0 * rb
    lo, hi = (0.0, 0.0, 0.0), (width, width, 1.0)
    pos, quat = lattice_pack(
        shape,
        lo,
        hi,
        1000,
        rng=np.random.default_rng(2024),
        orientation="random",
        spacing_factor=spacing_factor,
    )
    mat = Material(
        density=2500.0,
        youngs_modulus=5.0e6,
        poisson_ratio=0.3,
        restitution=0.3,
        wall_restitution=0.3,
        friction=0.5,
        wall_friction=0.5,
    )
    model = Model.from_shapes([shape] * len(pos), material=mat, device=device, walls=box_walls(lo, hi))
    tc = _contact_time_min(shape, mat)
    dt = min(0.15 * model.rayleigh_time_step(), tc / STEPS_PER_CONTACT)
    state = State(model.particle_count, device)
    state.set_from_numpy(pos, quat)
    solver = Solver(model, dt, check_interval=50)
    u0 = _energy_terms(solver, model, state)["potential"]
    assert u0 > 0.0

    chunk = max(1, round(0.023 / dt))
    max_steps = round(0.9 / dt)
    quiet = 0
    t0 = time.perf_counter()
    while solver.diagnostics.steps < max_steps and quiet < 2:
        solver.simulate(state, chunk)
        e = _energy_terms(solver, model, state)
        quiet = quiet + 1 if e["kinetic"] < 1e-4 * u0 else 0
    wall_time = time.perf_counter() - t0
    steps = solver.diagnostics.steps
    residual = e["balance"] - u0
    released = u0 - e["potential"]
    x = state.x.numpy()
    print(
        f"\nsettling: dt = {dt:.3e} s ({dt / model.rayleigh_time_step():.3f} dt_R, t_c,min / {tc / dt:.1f}), "
        f"{steps} steps ({state.time:.3f} s), {wall_time:.1f} s wall "
        f"({1e3 * wall_time / steps:.2f} ms/step), "
        f"K/U0 = {e['kinetic'] / u0:.2e}, residual/U0 = {residual / u0:.2e}, "
        f"residual/released = {residual / released:.2e}, contacts {e['contacts']}, "
        f"fallbacks {solver.diagnostics.narrow_fallbacks}, failures {solver.diagnostics.narrow_failures}"
    )
    assert quiet >= 2, f"not at rest after {steps} steps: K/U0 = {e['kinetic'] / u0:.3e}"
    assert solver.diagnostics.narrow_failures == 0
    # nothing escaped the box (bounding spheres may touch the walls by the contact overlap)
    assert np.all(x[:, :2] > 0.0) and np.all(x[:, :2] < width) and np.all(x[:, 2] > 0.0)
    assert abs(residual) < 0.01 * u0
    assert abs(residual) < released * dt / tc
