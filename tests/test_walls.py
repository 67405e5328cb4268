# SPDX-License-Identifier: Apache-2.0
"""Plane and cylinder walls: analytic support-point contact against Hertz closed forms, the gate's lower edge,
wall motion and removal."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sqwarp.model import CylinderWall, Material, Model, PlaneWall
from sqwarp.shapes import Superquadric
from sqwarp.solver import Solver
from sqwarp.state import State


def _hertz(E_star: float, R_star: float, m: float, v: float) -> tuple[float, float]:
    dmax = (15.0 * m * v * v / (16.0 * E_star * math.sqrt(R_star))) ** 0.4
    return dmax, 2.9432 * dmax / v


MAT = Material(
    density=2500.0, youngs_modulus=1.0e8, poisson_ratio=0.3, restitution=1.0, wall_restitution=1.0,
    friction=0.0, wall_friction=0.0, wall_youngs_modulus=math.inf,
)  # fmt: skip


def test_sphere_in_cylinder_hertz(device):
    """A sphere (r = 5 mm) moving radially outward inside a rigid cylinder (R_c = 20 mm), no gravity: a Hertz
    impact with the concave effective radius R* = 1/(1/r - 1/R_c) (Johnson): peak overlap and contact duration
    within 1 % (sampled peak and interpolated duration at dt = t_c/400, as in the Chung & Ooi tests)."""
    r, Rc, v = 0.005, 0.02, 0.3
    s = Superquadric(r, r, r, 2.0, 2.0)
    model = Model.from_shapes(
        [s], material=MAT, device=device, gravity=(0, 0, 0), walls=[CylinderWall((0.0, 0.0, -1.0), Rc)]
    )
    m = s.mass(2500.0)
    R_star = 1.0 / (1.0 / r - 1.0 / Rc)
    dmax, tc = _hertz(MAT.effective()["E_star_wall"], R_star, m, v)
    dt = tc / 400
    st = State(1, device)
    st.set_from_numpy(np.array([[Rc - r - 1e-7, 0.0, 0.0]]), v=np.array([[v, 0.0, 0.0]]))
    solver = Solver(model, dt, skin=0.2 * r)
    ov = []
    for _ in range(int(1.4 * tc / dt)):
        solver.simulate(st, 1)
        ov.append(max(np.linalg.norm(st.x.numpy()[0, :2]) + r - Rc, 0.0))
    ov = np.array(ov)
    assert ov.max() == pytest.approx(dmax, rel=1e-2)
    idx = np.nonzero(ov > 0)[0]
    t0 = idx[0] - ov[idx[0]] / (ov[idx[0] + 1] - ov[idx[0]])
    t1 = idx[-1] + ov[idx[-1]] / (ov[idx[-1] - 1] - ov[idx[-1]])
    assert (t1 - t0) * dt == pytest.approx(tc, rel=1e-2)
    assert st.v.numpy()[0, 0] == pytest.approx(-v, rel=1e-2)


def test_blocky_particle_in_cylinder_support_point(device):
    """A B = 8 cube pressed into a cylinder wall at 45 degrees to the radial direction: the contact is at its
    corner, which the fixed-point iteration of the radial support point finds. Reference: the cube's corner
    reach along +x from the closed-form support function (host); the kernel must report the contact and push the
    cube radially inward with no tangential component (the corner's normal is radial by symmetry)."""
    a, Rc = 0.004, 0.02
    s = Superquadric(a, a, a, 8.0, 8.0)
    q = np.array([0.0, 0.0, math.sin(math.pi / 8), math.cos(math.pi / 8)])  # 45 deg about z
    model = Model.from_shapes(
        [s], material=MAT, device=device, gravity=(0, 0, 0), walls=[CylinderWall((0.0, 0.0, -1.0), Rc)]
    )
    st = State(1, device)
    # reach of the cube turned 45 deg about z along world +x: its support along the body xy diagonal
    reach = s.support_height(np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0))  # body diagonal of the xy face
    x0 = Rc - float(reach) + 2.0e-5  # 20 um past the wall
    st.set_from_numpy(np.array([[x0, 0.0, 0.0]]), q=q[None, :])
    solver = Solver(model, 1.0e-6, skin=0.2 * a)
    solver.simulate(st, 1)
    assert solver.walls.contact_matrix()[0, 0]
    v = st.v.numpy()[0]
    assert v[0] < 0.0 and abs(v[1]) < 1e-6 * abs(v[0])  # pushed radially inward, no tangential kick


def test_gate_edge_and_removal(device):
    """A particle resting against the gate (plane x = L, normal -x) is pushed while the gate is active and below
    the gate's lower edge it is not; a deleted gate exerts nothing."""
    r = 0.004
    s = Superquadric(r, r, r, 2.0, 2.0)
    gate = PlaneWall(point=(0.05, 0, 0.0), normal=(-1, 0, 0), edge_dir=(0, 0, 1), edge_min=0.0, name="gate")
    model = Model.from_shapes([s, s], material=MAT, device=device, gravity=(0, 0, 0), walls=[gate])
    st = State(2, device)
    # particle 0 overlaps the gate above its edge (z > 0), particle 1 below it (z < 0)
    st.set_from_numpy(np.array([[0.05 - r + 1e-5, 0.0, 0.02], [0.05 - r + 1e-5, 0.02, -0.02]]))
    solver = Solver(model, 1.0e-6, skin=0.2 * r)
    solver.simulate(st, 1)
    c = solver.walls.contact_matrix()[:, 0]
    assert c[0] and not c[1]
    solver.set_wall_active(0, False)
    v_before = st.v.numpy().copy()
    solver.simulate(st, 1)
    assert np.array_equal(st.v.numpy(), v_before)


def test_wall_moves_at_prescribed_velocity(device):
    """A wall with a prescribed velocity advances by v t. The position is accumulated in float32 once per step,
    so after N steps the relative error is at most N eps_32 (each addition rounds by at most half an ulp of a
    value no larger than the final one): 1000 x 1.2e-7 = 1.2e-4."""
    s = Superquadric(0.004, 0.004, 0.004, 2.0, 2.0)
    w = PlaneWall(point=(0.0, 0.0, 0.0), normal=(0, 0, 1), velocity=(0.0, 0.0, 0.0))
    model = Model.from_shapes([s], material=MAT, device=device, gravity=(0, 0, 0), walls=[w])
    st = State(1, device)
    st.set_from_numpy(np.array([[0.0, 0.0, 0.5]]))
    solver = Solver(model, 1.0e-4, check_interval=100)
    solver.set_wall_velocity(0, (0.0, 0.0, 0.25))
    solver.simulate(st, 1000)
    z = solver.walls.point.numpy()[0, 2]
    assert z == pytest.approx(0.25 * 0.1, rel=1000 * float(np.finfo(np.float32).eps))


def _box_drop(device, walls, positions, slots, steps):
    """Friction-on superballs (B = 2.5, so the wall law runs on curvature) dropped into ``walls``; returns the
    state arrays and the solver after ``steps`` steps."""
    s = Superquadric(0.004, 0.004, 0.004, 2.5, 2.5)
    mat = Material(density=2500.0, youngs_modulus=1.0e6, poisson_ratio=0.3, restitution=0.5, friction=0.5)
    model = Model.from_shapes([s] * len(positions), material=mat, device=device, walls=walls)
    st = State(len(positions), device)
    st.set_from_numpy(np.asarray(positions, np.float64))
    # on a GPU, the deterministic pair-force sums make the runs comparable bit for bit there too
    solver = Solver(model, 2.0e-5, check_interval=100, wall_slots=slots, deterministic=device != "cpu")
    solver.simulate(st, steps)
    arrays = {nm: getattr(st, nm).numpy() for nm in ("x", "q", "v", "w")}
    return arrays, solver


def test_wall_slots_equal_one_entry_per_wall(device):
    """Wall contacts in per-particle slots (a contact takes a free slot when it starts, frees it when it ends)
    against one entry per (particle, wall), ``wall_slots = W``, where no slot can run short. Scene: nine
    friction-on superballs in a 3 x 3 box a little narrower than they are, four more dropped into the hollows
    above them, which push the bottom corner ones into the floor and two side walls at once. The slots change
    only where a contact's history is stored, not any arithmetic or its order, so the states are bitwise equal
    (on a GPU with the deterministic pair-force sums), both with 3 slots (the default) and starting from 1 slot,
    where each block in which a particle touched more walls than slots is rerun with one slot more
    (``wall_slot_grows``). The per-wall view of the slots (``contact_matrix``) must agree with each wall's
    contact test done on the host: the centre's distance to the plane below the support height along the wall
    normal (the semi-axis a), up to how far the centre moved in the last step plus the float32 round-off of the
    positions."""
    from sqwarp.scene.packing import box_walls

    d = 0.008 * 0.999  # a box a little narrower than three superballs
    walls = box_walls((0.0, 0.0, 0.0), (3 * d, 3 * d, 1.0))
    pos = [((i + 0.5) * d, (j + 0.5) * d, 0.0041) for i in range(3) for j in range(3)]
    pos += [((i + 1.0) * d, (j + 1.0) * d, 0.0041 + 0.75 * d) for i in range(2) for j in range(2)]
    ref, s_ref = _box_drop(device, walls, pos, len(walls), 3000)
    assert s_ref.walls.slots == len(walls) and s_ref.diagnostics.wall_slot_grows == 0
    touching = s_ref.walls.contact_matrix()
    assert touching.sum(axis=1).max() == 3  # the corner particles: floor and two side walls
    for slots in (None, 1):
        got, solver = _box_drop(device, walls, pos, slots, 3000)
        assert solver.walls.slots == 3
        assert (solver.diagnostics.wall_slot_grows == 2) == (slots == 1)
        assert np.array_equal(solver.walls.contact_matrix(), touching)
        for nm in ref:
            assert np.array_equal(got[nm], ref[nm]), nm
    # host contact test: a superball's support height along a body axis is its semi-axis a; the flags are of the
    # last step's start, so the positions may have moved by |v| dt since, besides their float32 round-off
    x = ref["x"].astype(np.float64)
    gap = np.stack([x[:, 2], x[:, 0], 3 * d - x[:, 0], x[:, 1], 3 * d - x[:, 1]], axis=1)
    eps = 2.0e-5 * float(np.abs(ref["v"]).max()) + 4.0 * float(np.spacing(np.float32(3 * d)))
    sure_in, sure_out = gap < 0.004 - eps, gap > 0.004 + eps
    assert not (touching & sure_out).any() and (touching | ~sure_in).all()


def test_wall_slots_grow_past_three(device):
    """A sphere in the end of a channel narrower than itself touches four walls at once (floor, both sides, end
    wall): the default three slots run short in the first block, which is rerun with four, so the state equals
    that of one entry per wall (bitwise, reasoning as in ``test_wall_slots_equal_one_entry_per_wall``)
    and the slot table holds the four contacts. ``set_slots`` refuses fewer slots than contacts in use."""
    from sqwarp.scene.packing import box_walls

    walls = box_walls((0.0, 0.0, 0.0), (0.05, 0.0079, 1.0))  # 7.9 mm wide for an 8 mm superball
    pos = [(0.00398, 0.00395, 0.00398)]  # pressed into all four at once
    ref, _ = _box_drop(device, walls, pos, len(walls), 400)
    got, solver = _box_drop(device, walls, pos, None, 400)
    assert solver.diagnostics.wall_slot_grows == 1 and solver.walls.slots == 4
    assert solver.walls.contact_matrix()[0].tolist() == [True, True, False, True, True]
    for nm in ref:
        assert np.array_equal(got[nm], ref[nm]), nm
    with pytest.raises(ValueError, match="cannot fit"):
        solver.walls.set_slots(3)
