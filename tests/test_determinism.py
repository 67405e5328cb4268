# SPDX-License-Identifier: Apache-2.0
"""Determinism and device agreement on a short dense run (a falling, colliding bed of B = 5 superballs)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from sqwarp.model import Material, Model
from sqwarp.scene.packing import box_walls, lattice_pack
from sqwarp.shapes import Superquadric
from sqwarp.solver import Solver
from sqwarp.state import State

N_STEPS = 600


def _cpu_backend() -> bool:
    """Whether Warp can compile CPU kernels here (the GPU machines' staged Warp has no CPU compiler)."""
    try:
        wp.launch(_probe, dim=1, inputs=[wp.zeros(1, dtype=float, device="cpu")], device="cpu")
        return True
    except Exception:
        return False


@wp.kernel
def _probe(a: wp.array(dtype=float)):
    a[0] = 1.0


def _bed(device: str, *, deterministic: bool = False, perturb_every_step: float = 0.0):
    """The dense run; ``perturb_every_step`` scales every coordinate by ``1 +- perturb_every_step`` (random signs,
    fixed seed) after every step."""
    s = Superquadric.from_aspect(1.0, 5.0, 0.01)
    lo, hi = (0.0, 0.0, 0.0), (0.06, 0.06, 0.08)
    x, q = lattice_pack(s, lo, hi, count=100, rng=1, orientation="random", spacing_factor=1.02, jitter=0.5)
    mat = Material(density=2500.0, youngs_modulus=5.0e6, poisson_ratio=0.3, restitution=0.3, wall_restitution=0.3)
    model = Model.from_shapes([s] * len(x), material=mat, device=device, walls=box_walls(lo, hi))
    st = State(len(x), device)
    st.set_from_numpy(x, q, v=np.tile([0.0, 0.0, -0.5], (len(x), 1)))
    solver = Solver(model, 2.0e-5, check_interval=100, deterministic=deterministic)
    if perturb_every_step:
        rng = np.random.default_rng(3)
        for _ in range(N_STEPS):
            solver.simulate(st, 1)
            signs = rng.choice([-1.0, 1.0], size=(len(x), 3))
            st.x.assign((st.x.numpy() * (1.0 + perturb_every_step * signs)).astype(np.float32))
    else:
        solver.simulate(st, N_STEPS)
    return st.x.numpy().astype(np.float64), st.q.numpy(), solver


def test_cpu_runs_are_bitwise_repeatable():
    """Two CPU runs of the same dense run give bit-identical states (Warp's CPU backend is serial, so the
    atomic accumulations happen in the same order)."""
    if not _cpu_backend():
        pytest.skip("no CPU compiler in this Warp build")
    a = _bed("cpu")
    b = _bed("cpu")
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert a[2].diagnostics.narrow_failures == 0


def test_deterministic_variant_is_per_solver(device):
    """The deterministic kernels are variants of their own: a deterministic solver computes the same dynamics
    (on the CPU, where both sum in the same serial order, bit for bit; on CUDA within the float32 round-off growth
    bound of ``test_overflow_rollback_reproduces_large_capacity_run``, 1e-5 m), and a solver created after it is
    not switched to the slow mode: its contact kernel is the ordinary one (the compacted stage's, which the
    deterministic solver does not use, as its list order varies on the GPU)."""
    if device == "cpu" and not _cpu_backend():
        pytest.skip("no CPU compiler in this Warp build")
    a = _bed(device, deterministic=True)
    b = _bed(device)
    assert not a[2].compact
    kb = b[2]._compact_kernels[1] if b[2].compact else b[2]._contact_kernel
    assert a[2]._contact_kernel is not kb
    assert kb.module.options.get("deterministic") != wp.DeterministicMode.RUN_TO_RUN
    assert a[2]._contact_kernel.module.options.get("deterministic") == wp.DeterministicMode.RUN_TO_RUN
    if device == "cpu":
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    else:
        assert np.abs(a[0] - b[0]).max() < 1e-5


def test_cuda_deterministic_mode_repeatable(device):
    """With ``deterministic=True`` two CUDA runs are bit-identical (sorted reductions replace the order-dependent
    float atomics of the pair forces)."""
    if not device.startswith("cuda"):
        pytest.skip("needs --device cuda")
    a = _bed(device, deterministic=True)
    b = _bed(device, deterministic=True)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_cpu_and_cuda_agree(device):
    """CPU and CUDA differ only by float32 round-off (different summation order of the atomics, different
    compilers' contraction of multiply-adds), made in every operation of every step and then amplified by the
    dense, collisional dynamics. The bound is calibrated on the dynamics themselves, with round-off of that kind: a
    CPU run whose positions are perturbed by a relative 1e-7 (one float32 ulp, random signs) after every step
    diverges from the unperturbed one by D; the CUDA run must stay within 10 D of the CPU run. (A single
    perturbation of the initial positions, the first calibration, gives only 7e-8 m here and underestimated it:
    measured on an H100, the CUDA run differs by 1.3e-6 m, and D is 1.2e-6 m.) A real device-dependent bug (a
    wrong sign, a missed contact) gives differences of the order of the motion itself (6 mm in these 600 steps),
    three orders of magnitude above the bound."""
    if not device.startswith("cuda"):
        pytest.skip("needs --device cuda")
    if not _cpu_backend():
        pytest.skip("no CPU compiler in this Warp build (the staged GPU copy): compare on a machine with both")
    ref, _, _ = _bed("cpu")
    pert, _, _ = _bed("cpu", perturb_every_step=1.0e-7)
    dev, _, _ = _bed(device)
    D = np.abs(pert - ref).max()
    diff = np.abs(dev - ref).max()
    assert diff <= 10.0 * D, (diff, D)
    assert wp.get_device(device).is_cuda
