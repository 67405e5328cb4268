# SPDX-License-Identifier: Apache-2.0
"""Ownership of the run state: :class:`~sqwarp.contacts.Contacts` (pair list, contact data and history, wall
slots) and :class:`~sqwarp.control.Control` (wall motion, gate state) own their arrays and are passed to
``Solver.simulate``; with :class:`~sqwarp.state.State` they save and restore by name (``state_dict`` /
``load_state_dict``), which resumes a run exactly (bitwise on the CPU)."""

from __future__ import annotations

import numpy as np
import pytest

from sqwarp.model import Material, Model
from sqwarp.scene.packing import box_walls, lattice_pack
from sqwarp.shapes import Superquadric
from sqwarp.solver import Solver
from sqwarp.state import State

DT = 2.0e-5


def _system(device: str):
    s = Superquadric.from_aspect(1.0, 3.0, 0.01)
    lo, hi = (0.0, 0.0, 0.0), (0.05, 0.05, 0.08)
    x, q = lattice_pack(s, lo, hi, count=40, rng=4, orientation="random", spacing_factor=1.05, jitter=0.5)
    mat = Material(youngs_modulus=5.0e6, poisson_ratio=0.3, restitution=0.3, wall_restitution=0.3)
    model = Model.from_shapes([s] * len(x), material=mat, device=device, walls=box_walls(lo, hi))
    st = State(len(x), device)
    st.set_from_numpy(x, q, v=np.tile([0.0, 0.0, -0.5], (len(x), 1)))
    return model, st


def _same(a: State, b: State, device: str) -> None:
    for k in ("x", "q", "v", "w"):
        if device == "cpu":
            np.testing.assert_array_equal(getattr(a, k).numpy(), getattr(b, k).numpy(), err_msg=k)
        else:
            np.testing.assert_allclose(getattr(a, k).numpy(), getattr(b, k).numpy(), atol=1e-4, err_msg=k)


def test_state_dict_names():
    model, st = _system("cpu")
    sv = Solver(model, DT, check_interval=50)
    sv.simulate(st, 50)
    assert set(st.state_dict()) == set(State.ARRAYS)
    assert set(sv.control.state_dict()) == {"wall_point", "wall_velocity", "wall_active"}
    names = set(sv.contact_set.state_dict())
    assert {"pairs/pair_i", "pairs/pair_count", "data/hist_xi", "walls/slot_wall", "walls/work"} <= names
    assert all(n.split("/")[0] in ("pairs", "data", "walls") for n in names)
    assert set(sv.persistent_arrays(st)) == (
        {f"state/{k}" for k in State.ARRAYS}
        | {f"control/{k}" for k in sv.control.state_dict()}
        | {f"contacts/{k}" for k in names}
    )


def test_state_dicts_resume_exactly(device):
    """Save state, control and contacts by name after 300 steps, go on 300; a fresh solver loading them runs the
    same 300 steps to the same state (bitwise on the CPU), also with the side wall moving."""
    model, st = _system(device)
    sv = Solver(model, DT, check_interval=50)
    sv.simulate(st, 300)
    sv.control.set_wall_velocity(1, (0.05, 0.0, 0.0))
    saved = (st.state_dict(), sv.control.state_dict(), sv.contact_set.state_dict(), sv.pairs.capacity)
    sv.simulate(st, 300)
    model2, st2 = _system(device)
    sv2 = Solver(model2, DT, check_interval=50, capacity=saved[3])
    st2.load_state_dict(saved[0])
    sv2.control.load_state_dict(saved[1])
    sv2.contact_set.load_state_dict(saved[2])
    assert model2.walls[1].velocity == pytest.approx((0.05, 0.0, 0.0))  # the host-side mirror follows
    sv2.simulate(st2, 300)
    _same(st, st2, device)


def test_load_state_dict_refuses_mismatch():
    model, st = _system("cpu")
    sv = Solver(model, DT, check_interval=50)
    sv.simulate(st, 50)
    d = sv.contact_set.state_dict()
    d["walls/slot_wall"] = d["walls/slot_wall"].astype(np.int32)
    with pytest.raises(ValueError, match="walls/slot_wall"):
        sv.contact_set.load_state_dict(d)
    with pytest.raises(ValueError, match="missing"):
        st.load_state_dict({"x": st.x.numpy()})


def test_one_solver_steps_two_systems_with_their_own_contacts_and_control(device):
    """One solver steps two states, each with its own Contacts and Control passed to ``simulate`` (the second
    with the floor switched off, as a gate is removed), in alternating blocks: each ends as the same system
    stepped alone by a solver of its own (bitwise on the CPU). The contact histories and the wall motion belong
    to the objects, not to the solver."""
    model, st_a = _system(device)
    _, st_b = _system(device)
    sv = Solver(model, DT, check_interval=50, capacity=4000)
    ctl_a, con_a = sv.control, sv.contact_set
    ctl_b, con_b = sv.new_control(), sv.new_contacts()
    ctl_b.set_wall_active(0, False)
    assert model.walls[0].active  # the new control has its own host-side mirror
    for _ in range(4):
        sv.simulate(st_a, 100, control=ctl_a, contacts=con_a)
        sv.simulate(st_b, 100, control=ctl_b, contacts=con_b)
    refs = []
    for moving in (False, True):
        m, st = _system(device)
        ref = Solver(m, DT, check_interval=50, capacity=4000)
        if moving:
            ref.set_wall_active(0, False)
        ref.simulate(st, 400)
        refs.append(st)
    _same(st_a, refs[0], device)
    _same(st_b, refs[1], device)
    assert not np.array_equal(st_a.x.numpy(), st_b.x.numpy())
