# SPDX-License-Identifier: Apache-2.0
"""Run-time events handled by the solver (README, "Bad input and failures"): pair-list overflow is rolled back, grown
and rerun without losing a contact; a non-finite state stops the run with the last good state restored;
narrow-phase failures are counted."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from sqwarp.model import Material, Model
from sqwarp.scene.packing import box_walls, lattice_pack
from sqwarp.shapes import Superquadric
from sqwarp.solver import SimulationError, Solver
from sqwarp.state import State


def _pack(device: str, spacing: float = 1.02):
    s = Superquadric.from_aspect(1.0, 3.0, 0.01)
    lo, hi = (0.0, 0.0, 0.0), (0.05 * spacing, 0.05 * spacing, 0.08 * spacing)
    x, q = lattice_pack(s, lo, hi, count=80, rng=2, orientation="random", spacing_factor=spacing, jitter=0.5)
    mat = Material(density=2500.0, youngs_modulus=5.0e6, poisson_ratio=0.3, restitution=0.3, wall_restitution=0.3)
    model = Model.from_shapes([s] * len(x), material=mat, device=device, walls=box_walls(lo, hi))
    st = State(len(x), device)
    st.set_from_numpy(x, q, v=np.tile([0.0, 0.0, -0.5], (len(x), 1)))
    return model, st


def test_overflow_rollback_reproduces_large_capacity_run(device):
    """A sparse lattice (no pair at the start) falls and compacts, so a pair list of capacity 4 overflows in the
    middle of a block; the solver rolls the block back, grows the list and reruns it, so the result equals a run
    that never overflowed. Reference: the same run with a capacity large enough from the start; equal bit for bit
    on the CPU (same operations in the same order once every pair is present), and to float32 round-off growth
    elsewhere."""
    model, st = _pack(device, spacing=1.6)
    # long blocks, so that the list outgrows its 25 % headroom within a block while the pack compacts
    small = Solver(model, 2.0e-5, capacity=4, check_interval=1000)
    small.simulate(st, 3000)
    model2, st2 = _pack(device, spacing=1.6)
    big = Solver(model2, 2.0e-5, capacity=4000, check_interval=1000)
    big.simulate(st2, 3000)
    assert small.diagnostics.rollbacks >= 1 and small.diagnostics.pair_list_grows >= 1
    assert big.diagnostics.rollbacks == 0
    a, b = st.x.numpy(), st2.x.numpy()
    if device == "cpu":
        assert np.array_equal(a, b)
    else:
        assert np.abs(a - b).max() < 1e-5


def test_onset_radius_history_allocated_carried_and_released(device):
    """The onset rule's kept contact radii (``hist_rs``, allocated only under that rule) go through every
    pair-list event: the overflowing run of the test above under ``curvature_radius_update = "onset"`` rolls back,
    grows and reruns, and must equal the run with a large capacity (bit for bit on the CPU, float32 round-off
    growth elsewhere, as above), with kept radii actually stored. Switching the rule off releases the array (4
    bytes per pair-list slot and per wall-contact slot, by the solver's own memory report) and the run goes on."""
    from dataclasses import replace

    runs = []
    for cap in (4, 4000):
        model, st = _pack(device, spacing=1.6)
        model.material = replace(model.material, curvature_radius_update="onset")
        solver = Solver(model, 2.0e-5, capacity=cap, check_interval=1000)
        solver.simulate(st, 3000)
        runs.append((model, st, solver))
    (model, st, small), (_, st2, big) = runs
    assert small.diagnostics.rollbacks >= 1 and big.diagnostics.rollbacks == 0
    a, b = st.x.numpy(), st2.x.numpy()
    if device == "cpu":
        assert np.array_equal(a, b)
    else:
        assert np.abs(a - b).max() < 1e-5
    assert small.contacts.hist_rs.shape[0] == small.pairs.capacity
    assert np.count_nonzero(small.contacts.hist_rs.numpy()) > 0
    assert small.walls.hist_rs.shape[0] == model.particle_count * small.walls.slots
    before = small.memory_report(st)
    model.material = replace(model.material, curvature_radius_update="step")
    small.update_material()
    after = small.memory_report(st)
    assert small.contacts.hist_rs.shape[0] == 0 and small.walls.hist_rs.shape[0] == 0
    assert before["contacts"] - after["contacts"] == 4 * small.pairs.capacity
    assert before["walls"] - after["walls"] == 4 * model.particle_count * small.walls.slots
    small.simulate(st, 200)
    assert np.isfinite(st.x.numpy()).all()


def test_nan_state_stops_and_restores(device):
    """A non-finite particle state (here a NaN velocity injected between blocks) stops the run with
    SimulationError naming the step range, and the state is restored to the start of the failing block
    (finite, equal to what it was before the call)."""
    model, st = _pack(device)
    solver = Solver(model, 2.0e-5, check_interval=20)
    solver.simulate(st, 40)
    v = st.v.numpy()
    v[3] = np.nan
    st.v.assign(v)
    x_before = st.x.numpy().copy()
    with pytest.raises(SimulationError, match="non-finite"):
        solver.simulate(st, 40)
    assert np.array_equal(st.x.numpy(), x_before)
    assert np.isnan(st.v.numpy()[3]).all()  # restored to the (already bad) block start, nothing hidden


def test_closed_form_spheres_selected_and_equal(device):
    """All-sphere models use the closed-form sphere geometry (``Model.all_spheres``; any other shape, an
    ellipsoid or a sphere-sized blocky body, keeps the deepest-point iterations), and it gives the same collision
    as the iterations. Reference: the iterative solve, exact for spheres to float32 round-off
    (``test_narrowphase.py::test_sphere_limit_exact``); an oblique collision of two unequal, spinning spheres
    (normal and tangential forces, about 200 contact steps of a non-chaotic two-body problem) must end with the
    same velocities and spins (as surface speeds: times the larger radius) to 1e-5 of the impact speed (a
    relative force difference of ~1e-7 per step, summed over the contact)."""
    big, small = Superquadric(0.01, 0.01, 0.01, 2, 2), Superquadric(0.006, 0.006, 0.006, 2, 2)
    mat = Material(density=2500.0, youngs_modulus=5.0e6, poisson_ratio=0.3, restitution=0.5, friction=0.4)
    assert Model.from_shapes([big, small], material=mat, device=device).all_spheres
    assert not Model.from_shapes([big, Superquadric.from_aspect(2.0, 2.0, 0.01)], device=device).all_spheres
    assert not Model.from_shapes([Superquadric.from_aspect(1.0, 5.0, 0.01)] * 2, device=device).all_spheres
    out = {}
    for closed in (True, False):
        model = Model.from_shapes([big, small], material=mat, device=device, gravity=(0.0, 0.0, 0.0))
        st = State(2, device)
        x = np.array([[0.0, 0.0, 0.0], [0.017, 0.005, 0.0]])  # 1.7 mm gap, centres offset 5 mm: oblique
        q = np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
        v = np.array([[0.3, 0.0, 0.0], [-0.3, 0.0, 0.0]])
        w = np.array([[0.0, 0.0, 20.0], [0.0, 5.0, 0.0]])
        st.set_from_numpy(x, q, v=v, w=w)
        solver = Solver(model, 1.0e-5, check_interval=100, closed_form_spheres=closed)
        assert solver.closed_form_spheres == closed
        solver.simulate(st, 1000)  # contact from about 3 to 5 ms (Hertz duration ~2 ms), apart at 10 ms
        assert int((solver.contacts.status.numpy() == 1).sum()) == 0  # apart again
        out[closed] = (st.v.numpy().astype(np.float64), st.w.numpy().astype(np.float64) * 0.01)
    assert np.abs(out[True][0] - np.array([[0.3, 0, 0], [-0.3, 0, 0]])).max() > 0.05  # they did collide
    for a, b in zip(out[True], out[False]):
        assert np.abs(a - b).max() < 1e-5 * 0.6


def test_separating_axis_cull_same_collision(device):
    """The narrow phase's separating-axis cull (on by default) against the same run without it (the unoptimised
    reference): an oblique collision of two spinning prolate ellipsoids (A = 3), apart for about 350 steps of
    approach (culled once they pass the bounding-sphere and box filters and their first solve), in contact for
    about 150, then apart again. The cull never changes whether a pair touches (``test_narrowphase.py``), only
    the warm starts of the contact's first solves, which converge to the solver's tolerance (2e-5 on the sine of
    the normal's error) either way: the final velocities and spins (as surface speeds, times the long semi-axis)
    must agree to 1e-4 of the impact speed (5 x that tolerance: a normal error of 2e-5 rad per step moves the
    impulse by 2e-5 of itself, and the errors of separate steps do not add coherently). The cull must have acted
    during the approach (``FLAG_CULLED`` in ``contact_geometry``)."""
    from sqwarp.kernels.narrowphase import FLAG_CULLED, NarrowphaseSettings

    shape = Superquadric.from_aspect(3.0, 2.0, 0.01)
    mat = Material(density=2500.0, youngs_modulus=5.0e6, poisson_ratio=0.3, restitution=0.5, friction=0.4)
    out, culled = {}, {}
    for cull in (True, False):
        model = Model.from_shapes([shape, shape], material=mat, device=device, gravity=(0.0, 0.0, 0.0))
        st = State(2, device)
        gap = 2.0 * shape.a + 0.0015  # side by side (long axes along z), 1.5 mm apart along x, 4 mm offset in y
        x = np.array([[0.0, 0.0, 0.0], [gap, 0.004, 0.0]])
        tilt = np.array([0.0, np.sin(0.15), 0.0, np.cos(0.15)])  # B tilted 17 degrees about y
        q = np.array([[0.0, 0.0, 0.0, 1.0], tilt])
        v = np.array([[0.3, 0.0, 0.0], [-0.3, 0.0, 0.0]])
        w = np.array([[0.0, 0.0, 10.0], [0.0, 5.0, 0.0]])
        st.set_from_numpy(x, q, v=v, w=w)
        solver = Solver(model, 1.0e-5, check_interval=50, settings=NarrowphaseSettings(separating_axis_cull=cull))
        solver.simulate(st, 100)  # approaching, apart
        assert int((solver.contacts.status.numpy() == 1).sum()) == 0
        culled[cull] = int(((solver.contact_geometry(st).flags_numpy() & FLAG_CULLED) != 0).sum())
        solver.simulate(st, 900)  # contact from about 1.3 ms, apart again by 10 ms
        assert int((solver.contacts.status.numpy() == 1).sum()) == 0
        out[cull] = (st.v.numpy().astype(np.float64), st.w.numpy().astype(np.float64) * shape.c)
    assert culled[True] == 1 and culled[False] == 0
    assert np.abs(out[True][0] - v).max() > 0.05  # they did collide
    for a, b in zip(out[True], out[False]):
        assert np.abs(a - b).max() < 1e-4 * 0.6


def test_bad_time_step_rejected():
    """The solver refuses a non-positive or non-finite time step with a clear message."""
    model, _ = _pack("cpu")
    for dt in (0.0, -1e-5, float("nan")):
        with pytest.raises(ValueError, match="dt must be a positive finite"):
            Solver(model, dt)


def test_narrow_failures_are_counted(device):
    """Narrow-phase failures are counted per step in Diagnostics and in the contacts' counters (never NaN). With
    the solver's iteration limits cut to zero every new contact must go through the fallback, and with the
    fallback also limited to one stage and zero iterations most contacts fail: all of them are counted and the
    state stays finite."""
    from sqwarp.kernels.narrowphase import NarrowphaseSettings

    model, st = _pack(device)
    settings = NarrowphaseSettings(max_iter=0, stages=1, stage_iter=0)
    solver = Solver(model, 2.0e-5, check_interval=50, settings=settings)
    solver.simulate(st, 300)
    assert solver.diagnostics.narrow_failures > 0
    assert solver.diagnostics.narrow_fallbacks >= solver.diagnostics.narrow_failures
    assert np.isfinite(st.x.numpy()).all()


def test_fused_contact_kernel_equals_two_kernel_path(device):
    """The solver's default fused contact kernel (narrow phase and contact law in one thread) against the
    two-kernel path that stores the full geometry in between (the unoptimised reference): both call the same
    device functions, so a falling, compacting B = 3 pack (contacts forming, sliding, warm starts and tangential
    history carried across rebuilds) ends in the same state: bit for bit on the CPU (same operations, same order);
    on CUDA the float atomics sum in run-dependent order, so within the growth of float32 round-off over 1,500
    steps (1e-5 m here, 1e-3 of a particle size). ``contact_geometry`` returns the full narrow-phase output
    without changing the run."""
    model, st = _pack(device)
    fused = Solver(model, 2.0e-5, check_interval=100)
    fused.simulate(st, 1000)
    geo = fused.contact_geometry(st)
    fused.simulate(st, 500)
    model2, st2 = _pack(device)
    two = Solver(model2, 2.0e-5, check_interval=100, fused=False)
    two.simulate(st2, 1500)
    assert fused.contacts.normal.shape[0] == 0 and two.contacts.normal.shape[0] == two.pairs.capacity
    n = int(fused.pairs.pair_count.numpy()[0])
    assert np.count_nonzero(fused.contacts.status.numpy()[:n] == 1) >= 10  # contacts exist at the end
    assert geo.normal.shape[0] == fused.pairs.capacity and np.isfinite(geo.normal.numpy()).all()
    for name in ("x", "q", "v", "w"):
        a, b = getattr(st, name).numpy(), getattr(st2, name).numpy()
        if device == "cpu":
            assert np.array_equal(a, b), name
        elif name == "x":
            assert np.abs(a - b).max() < 1e-5


@pytest.mark.parametrize(
    "bed,precision,steps", [("elongated", "float32", 1500), ("blocky", "float32", 1500), ("elongated", "float64", 1000)]
)
def test_compacted_contact_stage_equals_fused(device, bed, precision, steps):
    """The compacted contact stage (the default: a prefilter of every slot listing the pairs that need the solves,
    then the solves and contact law of the listed pairs) against the single fused kernel (``compact=False``, the
    unoptimised reference): both call the same device functions (``make_pair_stages`` are the two halves of the
    fused kernel's ``pair_geometry``), and on one thread the list is in slot order, so the forces are summed in the
    same order. A falling, compacting bed of 120 prolate ellipsoids (A = 3, box filter, many pairs culled) or of
    B = 3 superballs, 1,500 steps with rebuilds and growth of the list (and the ellipsoids with the float64 solve,
    1,000 steps, into the first contacts): the states and the persistent per-pair
    arrays must be equal bit for bit on the CPU; on CUDA the float atomics sum in run-dependent order, so the
    positions within the growth of float32 round-off over 1,500 steps (1e-5 m, 1e-3 of a particle size, as
    ``test_fused_contact_kernel_equals_two_kernel_path``). The stage is not used where it cannot help or be
    repeatable: the closed-form spheres and deterministic mode."""
    from sqwarp.kernels.narrowphase import FLAG_CULLED

    out = {}
    for compact in (True, False):
        model, st = _elongated_bed(device) if bed == "elongated" else _pack(device)
        solver = Solver(model, 2.0e-5, check_interval=100, compact=compact, precision=precision)
        assert solver.compact == compact
        solver.simulate(st, steps)
        n = int(solver.pairs.pair_count.numpy()[0])
        flags = solver.contact_geometry(st).flags_numpy()[:n]
        out[compact] = (st, solver, n, int(np.count_nonzero(flags & FLAG_CULLED)))
    (st1, s1, n1, culled), (st2, s2, n2, _) = out[True], out[False]
    assert n1 == n2 and np.count_nonzero(s1.contacts.status.numpy()[:n1] == 1) >= (10 if steps > 1000 else 1)
    if bed == "elongated":
        assert culled > 0  # the prefilter had pairs to cull
    for name in ("x", "q", "v", "w"):
        a, b = getattr(st1, name).numpy(), getattr(st2, name).numpy()
        if device == "cpu":
            assert np.array_equal(a, b), name
        elif name == "x":
            assert np.abs(a - b).max() < 1e-5
    if device == "cpu":
        for name in ("status", "overlap", "warm_a", "warm_b", "warm_flag", "hist_xi", "hist_es", "normal_force"):
            assert np.array_equal(getattr(s1.contacts, name).numpy(), getattr(s2.contacts, name).numpy()), name
    spheres = Model.from_shapes([Superquadric(0.01, 0.01, 0.01, 2, 2)] * 2, device=device)
    assert not Solver(spheres, 1.0e-5).compact
    assert not Solver(model, 1.0e-5, deterministic=True).compact
    assert not Solver(model, 1.0e-5, fused=False).compact


@pytest.mark.parametrize("bed", ["elongated", "blocky"])
def test_deferred_fallback_equals_inline_fallback(device, bed):
    """The compacted stage's deferred fallback (the listed pairs solved without the homotopy, those whose direct
    solve failed run afterwards in a pass with it) against the same stage with the fallback inline and against
    the single fused kernel (the unoptimised reference), one contact evaluation from the same state. The bed is
    run 1,500 steps with the default settings, then evaluated cold (warm-start flags cleared, as for new pairs:
    centre-line starts, no cull) with ``max_iter`` cut to 3, so that many direct solves fail and go to the
    fallback (at least 5 deferred pairs and 5 not deferred are required). Per slot the deferred pass runs the very
    function the inline stage runs, from the same slot data (the direct pass writes nothing for a pair it
    defers): status, overlap, warm starts and flags, tangential history, normal force, elastic energy and the
    failure and fallback counters must be equal bit for bit. On CUDA each kernel is compiled on its own, and with
    floating-point contraction the compiler may fuse a multiply-add in one kernel and not in another: a
    difference of round-off, which a blocky body's curvature amplifies (measured on an H100: overlaps 5e-5 and
    normal forces 5e-4 apart, the latter through the curvature radius at the deepest point), so this evaluation's
    kernels are compiled there without contraction (module option ``fuse_fp``), and the same function from the
    same data gives the same bits. The per-particle sums of forces and torques differ only in the
    order of their terms (a deferred pair's are added last; on CUDA the atomics' order varies anyway): for k
    terms of float32 the two orders differ by at most 2 k u sum |term| (u = 2^-24), each force term bounded by
    (1 + mu) |F_n| and each torque term by that times the body's bounding radius (the terms themselves are
    equal, as the per-slot arrays are)."""
    from dataclasses import replace

    model, st = _elongated_bed(device) if bed == "elongated" else _pack(device)
    solver = Solver(model, 2.0e-5, check_interval=100)
    assert solver.compact and solver.defer_fallback
    solver.simulate(st, 1500)
    settings = replace(solver.settings, max_iter=3)
    names = ("status", "overlap", "warm_a", "warm_b", "warm_flag", "hist_xi", "hist_es", "normal_force", "elastic")
    c = solver.contacts
    saved = {k: getattr(c, k).numpy().copy() for k in names + ("stats",)}
    saved["warm_flag"][:] = 0
    runs = {}
    fuse: dict = {}  # modules compiled without contraction here, and their option before the first change
    try:
        for variant, compact, defer in (("deferred", True, True), ("inline", True, False), ("fused", False, False)):
            for k, a in saved.items():
                getattr(c, k).assign(a)
            for a in (st.f, st.t, st.dissipated):
                a.zero_()
            solver.set_narrowphase_settings(settings, compact=compact, defer_fallback=defer)
            if device != "cpu":
                kernels = [k for k in (solver._compact_kernels or ()) + (solver._contact_kernel,) if k is not None]
                for kern in kernels:
                    fuse.setdefault(kern.module, kern.module.options["fuse_fp"])
                    wp.set_module_options({"fuse_fp": False}, kern.module)
            solver._pair_contacts(st, solver.dt)
            deferred = listed = 0
            if compact:
                listed = int(solver._active_count.numpy()[0])
                deferred = int(np.count_nonzero(solver.pairs.scratch.numpy()[:listed] < 0))
            arrays = {k: getattr(c, k).numpy().copy() for k in names + ("stats",)}
            runs[variant] = (arrays, st.f.numpy(), st.t.numpy(), (deferred, listed))
    finally:
        # other tests in this process compile these modules as the solver does
        for module, option in fuse.items():
            wp.set_module_options({"fuse_fp": option}, module)
    n = int(solver.pairs.pair_count.numpy()[0])
    ref, f_ref, t_ref, _ = runs["fused"]
    (deferred, listed), (inline_deferred, _) = runs["deferred"][3], runs["inline"][3]
    assert deferred >= 5 and listed - deferred >= 5 and inline_deferred == 0, (deferred, listed)
    assert ref["stats"][1] > saved["stats"][1]  # fallbacks ran
    for variant in ("deferred", "inline"):
        arrs, f, t, _ = runs[variant]
        for k in names:
            assert np.array_equal(arrs[k][:n], ref[k][:n]), (variant, k)
        assert np.array_equal(arrs["stats"], ref["stats"]), variant
        # the bound on reordered float32 sums, per particle
        touching = ref["status"][:n] == 1
        i, j = solver.pairs.pair_i.numpy()[:n][touching], solver.pairs.pair_j.numpy()[:n][touching]
        term = (1.0 + model.material.friction) * np.abs(ref["normal_force"][:n][touching]).astype(np.float64)
        k_terms = np.bincount(i, minlength=model.particle_count) + np.bincount(j, minlength=model.particle_count)
        sum_terms = np.bincount(i, term, model.particle_count) + np.bincount(j, term, model.particle_count)
        bound_f = 2.0 * k_terms * 2.0**-24 * sum_terms + 1e-30
        bound_t = bound_f * model.bounding_radius.numpy()
        assert np.all(np.abs(f - f_ref).max(axis=1) <= bound_f), variant
        assert np.all(np.abs(t - t_ref).max(axis=1) <= bound_t), variant


def test_contact_stage_launch_options_validated(device):
    """Bad launch options of the compacted stage stop at once with the option named (README, "Bad input and failures"),
    from the constructor and from ``set_narrowphase_settings``, and leave the solver's options as they were; valid
    ones are kept, ``"keep"`` keeps the register cap and None clears it. The default, ``"auto"``, is the measured
    cap ``ACTIVE_MAX_REGISTERS`` for one exponent class with float32 solves and None otherwise."""
    from sqwarp.kernels.contact_step import ACTIVE_MAX_REGISTERS

    model, _ = _pack(device)
    with pytest.raises(ValueError, match="contact_block_dim"):
        Solver(model, 1e-5, contact_block_dim=100)
    for bad in (300, "fast", 128.0):
        with pytest.raises(ValueError, match="contact_max_registers"):
            Solver(model, 1e-5, contact_max_registers=bad)
    assert model.exponent_class is not None
    assert Solver(model, 1e-5).contact_max_registers == ACTIVE_MAX_REGISTERS == 128
    assert Solver(model, 1e-5, precision="float64").contact_max_registers is None
    solver = Solver(model, 1e-5, contact_block_dim=64, contact_max_registers=128)
    assert (solver.contact_block_dim, solver.contact_max_registers) == (64, 128)
    with pytest.raises(ValueError, match="contact_block_dim"):
        solver.set_narrowphase_settings(solver.settings, contact_block_dim=0)
    assert (solver.contact_block_dim, solver.contact_max_registers) == (64, 128)
    solver.set_narrowphase_settings(solver.settings, contact_block_dim=256)
    assert (solver.contact_block_dim, solver.contact_max_registers) == (256, 128)
    solver.set_narrowphase_settings(solver.settings, contact_max_registers=None)
    assert solver.contact_max_registers is None and solver.compact and solver._compact_kernels[2] is not None
    solver.set_narrowphase_settings(solver.settings, contact_max_registers="auto")
    assert solver.contact_max_registers == ACTIVE_MAX_REGISTERS


def _elongated_bed(device: str, x=None, q=None, v=None, w=None):
    s = Superquadric.from_aspect(3.0, 2.0, 0.01)
    lo, hi = (0.0, 0.0, 0.0), (0.11, 0.11, 0.12)
    if x is None:
        x, q = lattice_pack(s, lo, hi, count=120, rng=4, orientation="random", spacing_factor=1.02, jitter=0.5)
        v = np.tile([0.0, 0.0, -1.0], (len(x), 1))
    mat = Material(density=2500.0, youngs_modulus=5.0e6, poisson_ratio=0.3, restitution=0.3, wall_restitution=0.3)
    model = Model.from_shapes([s] * len(x), material=mat, device=device, walls=box_walls(lo, hi))
    st = State(len(x), device)
    st.set_from_numpy(x, q, v, w)
    return model, st


def test_box_pair_filter_same_contacts_as_sphere_filter(device):
    """The box-filtered pair list drops only pairs whose inflated bounding boxes are apart, which cannot touch,
    so from the same state a step gives the same forces as with the sphere filter. Reference: the sphere-filter
    solver on a copy of a compacting bed of A = 3 ellipsoids (many sphere-only pairs). On the CPU equal bit for
    bit (the box list is a subsequence of the sphere list in the same row-major order, and the dropped pairs add
    nothing); on CUDA within float32 round-off of the atomic sums (1e-6 of the largest velocity). ``auto`` picks
    the box filter for this shape and the sphere filter for spheres and B = 5 cubes."""
    model, st = _elongated_bed(device)
    Solver(model, 2.0e-5, check_interval=50, pair_filter="sphere").simulate(st, 3000)  # a compacted bed
    arrs = [a.numpy() for a in (st.x, st.q, st.v, st.w)]
    m1, s1 = _elongated_bed(device, *arrs)
    m2, s2 = _elongated_bed(device, *arrs)
    box = Solver(m1, 2.0e-5, check_interval=50)
    sph = Solver(m2, 2.0e-5, check_interval=50, pair_filter="sphere")
    assert box.pair_filter == "box"
    box.simulate(s1, 1)
    sph.simulate(s2, 1)
    n_box = int(box.pairs.pair_count.numpy()[0])
    n_sph = int(sph.pairs.pair_count.numpy()[0])
    touching = int((sph.contacts.status.numpy()[:n_sph] == 1).sum())
    assert touching > 30 and n_box < 0.8 * n_sph, (touching, n_box, n_sph)
    assert int((box.contacts.status.numpy()[:n_box] == 1).sum()) == touching
    for a, b in ((s1.v, s2.v), (s1.w, s2.w), (s1.x, s2.x)):
        a, b = a.numpy(), b.numpy()
        if device == "cpu":
            assert np.array_equal(a, b)
        else:
            assert np.abs(a - b).max() <= 1e-6 * np.abs(b).max()
    for A, B, want in ((1.0, 2.0, "sphere"), (1.0, 5.0, "sphere"), (3.0, 2.0, "box"), (1.0 / 3.0, 2.0, "sphere")):
        s = Superquadric.from_aspect(A, B, 0.01)
        m = Model.from_shapes([s], device=device)
        assert Solver(m, 1.0e-5).pair_filter == want, (A, B)
    with pytest.raises(ValueError, match="pair_filter"):
        Solver(m, 1.0e-5, pair_filter="obb")


def test_preemptive_grow_keeps_last_evaluation(device):
    """A list that grows between blocks (pair count past 95 % of its capacity) is rebuilt by the host after the
    block's last step; the outputs of that step's evaluation (status, normal force, elastic energy) must still
    describe the same contacts afterwards, since output samples and the rest criterion read them. (Before this was
    handled, a grow left them zero: no contact at all in that sample.) Reference: the same run with a capacity
    that never grows, bit for bit on the CPU (same operations in the same order); on CUDA the touching-pair count
    within 5 % (atomic order lets the two runs drift apart)."""
    model, st = _pack(device, spacing=1.6)
    model2, st2 = _pack(device, spacing=1.6)
    small = Solver(model, 2.0e-5, capacity=64, check_interval=50)
    big = Solver(model2, 2.0e-5, capacity=4000, check_interval=50)
    compared = 0
    for _ in range(60):
        grows = small.diagnostics.pair_list_grows
        rollbacks = small.diagnostics.rollbacks
        small.simulate(st, 50)
        big.simulate(st2, 50)
        if small.diagnostics.pair_list_grows == grows or small.diagnostics.rollbacks != rollbacks:
            continue
        got, ref = {}, {}
        for sol, out in ((small, got), (big, ref)):
            cnt = min(int(sol.pairs.pair_count.numpy()[0]), sol.pairs.capacity)
            on = sol.contacts.status.numpy()[:cnt] == 1
            ij = zip(sol.pairs.pair_i.numpy()[:cnt][on].tolist(), sol.pairs.pair_j.numpy()[:cnt][on].tolist())
            fn = sol.contacts.normal_force.numpy()[:cnt][on]
            el = sol.pair_elastic_energy().numpy()[:cnt][on]
            out.update({k: (a, b) for k, a, b in zip(ij, fn, el, strict=True)})
        assert len(ref) > 0
        if device == "cpu":
            assert got == ref
        else:
            assert abs(len(got) - len(ref)) <= 0.05 * len(ref)
        compared += 1
    assert compared >= 1, compared


def test_fast_growth_then_shrink_reproduces_fixed_capacity_run(device, monkeypatch):
    """Growths in quick succession use the fast headroom (1.5 x the count), and once the list has not grown for
    the fast window it shrinks back to 1.15 x its count + 16; neither changes the dynamics. Here three growths
    are forced between blocks (as a compacting pack would cause); the window (300 steps) and the shrink threshold
    (1.0) are scaled down to this 80-particle pack (tuning, not physics). Reference: the same run with a fixed
    large capacity (no growth, no shrink), bit for bit on the CPU (the touching pairs keep their row-major order
    in any list), within float32 round-off growth elsewhere (as the overflow-rollback test)."""
    import sqwarp.solver as S

    monkeypatch.setattr(S, "PAIR_FAST_STEPS", 300)
    monkeypatch.setattr(S, "PAIR_SHRINK_AT", 1.0)  # at ~60 pairs the + 16 slots would dominate the threshold
    model, st = _pack(device, spacing=1.6)
    model2, st2 = _pack(device, spacing=1.6)
    small = Solver(model, 2.0e-5, capacity=64, check_interval=50)
    big = Solver(model2, 2.0e-5, capacity=4000, check_interval=50)
    small.simulate(st, 2000)
    big.simulate(st2, 2000)
    caps = [small.pairs.capacity]
    for _ in range(3):
        small._grow()
        small.rebuild_pairs(st, outputs=True)
        caps.append(small.pairs.capacity)
    count = int(small.pairs.pair_count.numpy()[0])
    assert caps[-1] >= int(S.PAIR_HEADROOM_FAST * count) + 16  # the later growths used the fast headroom
    small.simulate(st, 1000)
    big.simulate(st2, 1000)
    assert small.diagnostics.pair_list_shrinks >= 1, small.diagnostics
    count = int(small.pairs.pair_count.numpy()[0])
    assert small.pairs.capacity <= int(S.PAIR_HEADROOM * count) + 16 + 0.1 * count, (small.pairs.capacity, count)
    a, b = st.x.numpy(), st2.x.numpy()
    if device == "cpu":
        assert np.array_equal(a, b)
    else:
        assert np.abs(a - b).max() < 1e-5
