# SPDX-License-Identifier: Apache-2.0
"""Rolling resistance (optional constant directional torque, material.rolling_friction)."""

from __future__ import annotations

import numpy as np
import pytest

from sqwarp.model import Material, Model, PlaneWall
from sqwarp.shapes import Superquadric
from sqwarp.solver import Solver
from sqwarp.state import State


def _roll(device, mu_r: float, t_end: float):
    R = 0.005
    mat = Material(
        density=2500.0, youngs_modulus=1.0e7, poisson_ratio=0.3, restitution=0.5, wall_restitution=0.5,
        friction=0.5, wall_friction=0.5, rolling_friction=mu_r,
    )  # fmt: skip
    s = Superquadric(R, R, R, 2.0, 2.0)
    model = Model.from_shapes([s], material=mat, device=device, walls=[PlaneWall(point=(0, 0, 0), normal=(0, 0, 1))])
    st = State(1, device)
    # resting on the floor at its static overlap, rolling without slip at 0.5 m/s along +x
    m = s.mass(2500.0)
    K = 4.0 / 3.0 * mat.effective()["E_star_wall"] * np.sqrt(R)
    d0 = (m * 9.81 / K) ** (2.0 / 3.0)
    v0 = 0.5
    st.set_from_numpy(np.array([[0.0, 0.0, R - d0]]), v=np.array([[v0, 0, 0]]), w=np.array([[0, v0 / R, 0]]))
    dt = 1.0e-5  # ~200 steps per period of the resting contact's normal oscillation
    solver = Solver(model, dt, check_interval=1000)
    solver.simulate(st, int(round(t_end / dt)))
    return st.v.numpy()[0, 0], v0


def test_rolling_resistance_deceleration(device):
    """A rolling sphere with rolling resistance mu_r decelerates uniformly at (5/7) mu_r g (rigid-body closed
    form: m dv/dt = -F, I dw/dt = F R - mu_r R m g, v = w R, I = 2/5 m R^2). After 0.1 s the speed matches to
    2 % of the speed lost (the contact's compliance and the start-up transient of the tangential spring)."""
    mu_r, t = 0.05, 0.1
    v, v0 = _roll(device, mu_r, t)
    expected = v0 - 5.0 / 7.0 * mu_r * 9.81 * t
    assert v == pytest.approx(expected, abs=0.02 * (v0 - expected))


def test_no_rolling_resistance_rolls_on(device):
    """Without rolling resistance (the default, as in the reference study) the rolling sphere keeps its speed:
    rolling without slip does no work (loss < 1e-3 relative over 0.1 s)."""
    v, v0 = _roll(device, 0.0, 0.1)
    assert v == pytest.approx(v0, rel=1e-3)
