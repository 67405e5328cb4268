# SPDX-License-Identifier: Apache-2.0
"""Particle-particle contact stage: the narrow phase and the contact law of a pair in one thread.

The two-kernel path (``narrowphase.py`` then ``contact_force.pair_forces``) stores every pair's normal, both
contact points, curvature radii and iteration counts, and reads them back in the next launch. The step itself
needs them only in registers, so the solver runs them fused instead: one launch per step less, about 44 bytes
per pair-list slot less memory (normal, both points, curvature radii, packed flags; the elastic energy is stored
instead of the radii), and less memory traffic. Two forms:

* ``make_contact_kernel``: one fused kernel over every slot (``Solver(compact=False)``, the closed-form spheres
  and deterministic mode);
* ``make_compacted_contact_kernels`` (the solver's default): the same work in two launches, a cheap prefilter of
  every slot that lists the pairs needing the solves, then the solves and contact law of the listed pairs, so
  that the solves run in warps of pairs that need them.

All paths call the same device functions (``make_pair_geometry`` or its two halves ``make_pair_stages``, and
``slot_contact_law``), so they give the same forces; the full geometry stays available on demand
(``Solver.contact_geometry``) and for the tests.

Per slot the stage writes ``status``, ``overlap``, ``normal_force``, ``elastic`` (the contact's elastic energy,
for the energy ledger) and the persistent warm starts and tangential history.
"""

import warp as wp
from sqwarp.kernels.contact_force import ContactLaw, slot_contact_law
from sqwarp.kernels.integrate import deterministic_options
from sqwarp.kernels.narrowphase import (
    PREFILTER_PENDING,
    STATUS_NONE,
    NarrowphaseSettings,
    make_pair_geometry,
    make_pair_stages,
)

_KERNELS: dict = {}


_SLOT_STEPS: dict = {}


def _make_slot_step(geometry):
    """Device function ``slot_step(p, <the fused kernel's arguments>)``: the geometry of pair-list slot ``p`` by
    ``geometry`` (``make_pair_geometry``'s function, or the ``solve`` half of ``make_pair_stages`` for a slot the
    prefilter passed), its status and overlap stored, then the contact law. What the fused kernel does for every
    slot and the compacted stage's active kernel for each listed one (cached per geometry function)."""
    if id(geometry) in _SLOT_STEPS:
        return _SLOT_STEPS[id(geometry)][1]

    @wp.func
    def slot_step(
        p: int,
        pair_i: wp.array(dtype=wp.int32),
        pair_j: wp.array(dtype=wp.int32),
        pair_count: wp.array(dtype=wp.int32),
        x: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.quat),
        v: wp.array(dtype=wp.vec3),
        w: wp.array(dtype=wp.vec3),
        semi_axes: wp.array(dtype=wp.vec3),
        exponents_: wp.array(dtype=wp.vec2),
        bounding_radius: wp.array(dtype=float),
        equivalent_radius: wp.array(dtype=float),
        mass: wp.array(dtype=float),
        law: ContactLaw,
        dt: float,
        warm_a: wp.array(dtype=wp.vec2),
        warm_b: wp.array(dtype=wp.vec2),
        warm_flag: wp.array(dtype=wp.int8),
        hist_xi: wp.array(dtype=wp.vec3),
        hist_es: wp.array(dtype=float),
        hist_rs: wp.array(dtype=float),
        # outputs
        status: wp.array(dtype=wp.int8),
        overlap: wp.array(dtype=float),
        normal_force: wp.array(dtype=float),
        elastic: wp.array(dtype=float),
        f: wp.array(dtype=wp.vec3),
        torque: wp.array(dtype=wp.vec3),
        dissipated: wp.array(dtype=wp.float64),
        stats: wp.array(dtype=wp.int32),
    ):
        st, n, ov, pa, pb, rr, inf = geometry(
            p,
            pair_i,
            pair_j,
            x,
            q,
            semi_axes,
            exponents_,
            bounding_radius,
            equivalent_radius,
            warm_a,
            warm_b,
            warm_flag,
            stats,
        )
        status[p] = wp.int8(st)
        overlap[p] = ov
        slot_contact_law(
            p,
            st,
            n,
            ov,
            0.5 * (pa + pb),
            rr,
            pair_i,
            pair_j,
            x,
            v,
            w,
            mass,
            equivalent_radius,
            law,
            dt,
            hist_xi,
            hist_es,
            hist_rs,
            f,
            torque,
            dissipated,
            normal_force,
            elastic,
        )

    # the geometry function is kept with its slot step, so its id is not reused while the cache holds it
    _SLOT_STEPS[id(geometry)] = (geometry, slot_step)
    return slot_step


def make_contact_kernel(
    exponents: tuple[float, float] | None,
    settings: NarrowphaseSettings | None = None,
    precision: str = "float32",
    deterministic: bool = False,
    spheres: bool = False,
):
    """Fused narrow-phase + contact-law kernel for one exponent class and narrow-phase precision, in Warp's
    deterministic mode if asked, with the closed-form sphere geometry for all-sphere models if ``spheres``
    (``make_pair_geometry``; cached)."""
    settings = settings or NarrowphaseSettings()
    key = (exponents, settings, precision, deterministic, bool(spheres))
    if key in _KERNELS:
        return _KERNELS[key]
    slot_step = _make_slot_step(make_pair_geometry(exponents, settings, precision, spheres))

    @wp.kernel(enable_backward=False, **deterministic_options(deterministic))
    def contact_step(
        pair_i: wp.array(dtype=wp.int32),
        pair_j: wp.array(dtype=wp.int32),
        pair_count: wp.array(dtype=wp.int32),
        x: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.quat),
        v: wp.array(dtype=wp.vec3),
        w: wp.array(dtype=wp.vec3),
        semi_axes: wp.array(dtype=wp.vec3),
        exponents_: wp.array(dtype=wp.vec2),
        bounding_radius: wp.array(dtype=float),
        equivalent_radius: wp.array(dtype=float),
        mass: wp.array(dtype=float),
        law: ContactLaw,
        dt: float,
        warm_a: wp.array(dtype=wp.vec2),
        warm_b: wp.array(dtype=wp.vec2),
        warm_flag: wp.array(dtype=wp.int8),
        hist_xi: wp.array(dtype=wp.vec3),
        hist_es: wp.array(dtype=float),
        hist_rs: wp.array(dtype=float),
        # outputs
        status: wp.array(dtype=wp.int8),
        overlap: wp.array(dtype=float),
        normal_force: wp.array(dtype=float),
        elastic: wp.array(dtype=float),
        f: wp.array(dtype=wp.vec3),
        torque: wp.array(dtype=wp.vec3),
        dissipated: wp.array(dtype=wp.float64),
        stats: wp.array(dtype=wp.int32),
    ):
        p = wp.tid()
        if p >= wp.min(pair_count[0], pair_i.shape[0]):
            return
        slot_step(
            p,
            pair_i,
            pair_j,
            pair_count,
            x,
            q,
            v,
            w,
            semi_axes,
            exponents_,
            bounding_radius,
            equivalent_radius,
            mass,
            law,
            dt,
            warm_a,
            warm_b,
            warm_flag,
            hist_xi,
            hist_es,
            hist_rs,
            status,
            overlap,
            normal_force,
            elastic,
            f,
            torque,
            dissipated,
            stats,
        )

    _KERNELS[key] = contact_step
    return contact_step


_COMPACTED: dict = {}


def make_compacted_contact_kernels(
    exponents: tuple[float, float] | None,
    settings: NarrowphaseSettings | None = None,
    precision: str = "float32",
):
    """The fused stage split in two launches for the GPU (``launch_compacted_contact_step``; cached):
    ``classify`` runs the cheap prefilter of every slot (bounding-sphere and box filters, separating-axis cull;
    ``make_pair_stages``), settles the slots it rejects (status 0, history cleared, as the fused kernel does) and
    appends the others to a list of active slots; ``active`` runs the solves and the contact law of the listed
    slots only. In the fused kernel a warp of 32 slots takes as long as its slowest slot, and nearly every warp
    holds a touching pair (two solves and the contact law) among slots that were rejected or culled at once; here
    the solves run in warps of active slots only. On one thread (CPU) the list is in slot order, so the forces
    are summed in the fused kernel's order: the results are bitwise equal. On the GPU the list order depends on
    the atomic appends, so it is not used in deterministic mode (``Solver``)."""
    settings = settings or NarrowphaseSettings()
    key = (exponents, settings, precision)
    if key in _COMPACTED:
        return _COMPACTED[key]
    prefilter, solve = make_pair_stages(exponents, settings, precision)
    slot_step = _make_slot_step(solve)

    @wp.kernel(enable_backward=False)
    def contact_classify(
        pair_i: wp.array(dtype=wp.int32),
        pair_j: wp.array(dtype=wp.int32),
        pair_count: wp.array(dtype=wp.int32),
        x: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.quat),
        v: wp.array(dtype=wp.vec3),
        w: wp.array(dtype=wp.vec3),
        semi_axes: wp.array(dtype=wp.vec3),
        exponents_: wp.array(dtype=wp.vec2),
        bounding_radius: wp.array(dtype=float),
        equivalent_radius: wp.array(dtype=float),
        mass: wp.array(dtype=float),
        law: ContactLaw,
        dt: float,
        warm_a: wp.array(dtype=wp.vec2),
        warm_flag: wp.array(dtype=wp.int8),
        hist_xi: wp.array(dtype=wp.vec3),
        hist_es: wp.array(dtype=float),
        hist_rs: wp.array(dtype=float),
        # outputs
        status: wp.array(dtype=wp.int8),
        overlap: wp.array(dtype=float),
        normal_force: wp.array(dtype=float),
        elastic: wp.array(dtype=float),
        f: wp.array(dtype=wp.vec3),
        torque: wp.array(dtype=wp.vec3),
        dissipated: wp.array(dtype=wp.float64),
        active: wp.array(dtype=wp.int32),
        active_count: wp.array(dtype=wp.int32),
    ):
        p = wp.tid()
        if p >= wp.min(pair_count[0], pair_i.shape[0]):
            return
        code = prefilter(
            p, pair_i, pair_j, x, q, semi_axes, exponents_, bounding_radius, equivalent_radius, warm_a, warm_flag
        )
        if code == PREFILTER_PENDING:
            active[wp.atomic_add(active_count, 0, 1)] = p
            return
        zero3 = wp.vec3(0.0)
        status[p] = wp.int8(STATUS_NONE)
        overlap[p] = 0.0
        # a rejected slot: the contact law only clears its history and outputs (no force)
        slot_contact_law(
            p,
            STATUS_NONE,
            zero3,
            0.0,
            zero3,
            wp.vec2(0.0),
            pair_i,
            pair_j,
            x,
            v,
            w,
            mass,
            equivalent_radius,
            law,
            dt,
            hist_xi,
            hist_es,
            hist_rs,
            f,
            torque,
            dissipated,
            normal_force,
            elastic,
        )

    @wp.kernel(enable_backward=False)
    def contact_active(
        active: wp.array(dtype=wp.int32),
        active_count: wp.array(dtype=wp.int32),
        pair_i: wp.array(dtype=wp.int32),
        pair_j: wp.array(dtype=wp.int32),
        pair_count: wp.array(dtype=wp.int32),
        x: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.quat),
        v: wp.array(dtype=wp.vec3),
        w: wp.array(dtype=wp.vec3),
        semi_axes: wp.array(dtype=wp.vec3),
        exponents_: wp.array(dtype=wp.vec2),
        bounding_radius: wp.array(dtype=float),
        equivalent_radius: wp.array(dtype=float),
        mass: wp.array(dtype=float),
        law: ContactLaw,
        dt: float,
        warm_a: wp.array(dtype=wp.vec2),
        warm_b: wp.array(dtype=wp.vec2),
        warm_flag: wp.array(dtype=wp.int8),
        hist_xi: wp.array(dtype=wp.vec3),
        hist_es: wp.array(dtype=float),
        hist_rs: wp.array(dtype=float),
        # outputs
        status: wp.array(dtype=wp.int8),
        overlap: wp.array(dtype=float),
        normal_force: wp.array(dtype=float),
        elastic: wp.array(dtype=float),
        f: wp.array(dtype=wp.vec3),
        torque: wp.array(dtype=wp.vec3),
        dissipated: wp.array(dtype=wp.float64),
        stats: wp.array(dtype=wp.int32),
    ):
        k = wp.tid()
        if k >= active_count[0]:
            return
        slot_step(
            active[k],
            pair_i,
            pair_j,
            pair_count,
            x,
            q,
            v,
            w,
            semi_axes,
            exponents_,
            bounding_radius,
            equivalent_radius,
            mass,
            law,
            dt,
            warm_a,
            warm_b,
            warm_flag,
            hist_xi,
            hist_es,
            hist_rs,
            status,
            overlap,
            normal_force,
            elastic,
            f,
            torque,
            dissipated,
            stats,
        )

    _COMPACTED[key] = (contact_classify, contact_active)
    return contact_classify, contact_active


def launch_compacted_contact_step(
    kernels, model, state, pairs, contacts, law: ContactLaw, dt: float, active_count: wp.array
) -> None:
    """The compacted contact stage (``make_compacted_contact_kernels``): the active-slot list lives in
    ``pairs.scratch`` (free after the step's rebuild, if any, has carried its data over), its length in
    ``active_count`` (int32, (1,), zeroed here). No allocation, no host synchronisation (capturable)."""
    classify, active_kernel = kernels
    active = pairs.scratch
    active_count.zero_()
    wp.launch(
        classify,
        dim=pairs.capacity,
        inputs=[
            pairs.pair_i,
            pairs.pair_j,
            pairs.pair_count,
            state.x,
            state.q,
            state.v,
            state.w,
            model.semi_axes,
            model.exponents,
            model.bounding_radius,
            model.equivalent_radius,
            model.mass,
            law,
            float(dt),
            contacts.warm_a,
            contacts.warm_flag,
            contacts.hist_xi,
            contacts.hist_es,
            contacts.hist_rs,
        ],
        outputs=[
            contacts.status,
            contacts.overlap,
            contacts.normal_force,
            contacts.elastic,
            state.f,
            state.t,
            state.dissipated,
            active,
            active_count,
        ],
        device=model.device,
    )
    inputs, outputs = _slot_arrays(model, state, pairs, contacts, law, dt)
    wp.launch(
        active_kernel, dim=pairs.capacity, inputs=[active, active_count] + inputs, outputs=outputs, device=model.device
    )


def _slot_arrays(model, state, pairs, contacts, law: ContactLaw, dt: float) -> tuple[list, list]:
    """The (inputs, outputs) of ``slot_step``, in its order: what the fused kernel and the active kernel take."""
    inputs = [
        pairs.pair_i,
        pairs.pair_j,
        pairs.pair_count,
        state.x,
        state.q,
        state.v,
        state.w,
        model.semi_axes,
        model.exponents,
        model.bounding_radius,
        model.equivalent_radius,
        model.mass,
        law,
        float(dt),
        contacts.warm_a,
        contacts.warm_b,
        contacts.warm_flag,
        contacts.hist_xi,
        contacts.hist_es,
        contacts.hist_rs,
    ]
    outputs = [
        contacts.status,
        contacts.overlap,
        contacts.normal_force,
        contacts.elastic,
        state.f,
        state.t,
        state.dissipated,
        contacts.stats,
    ]
    return inputs, outputs


def launch_contact_step(kernel, model, state, pairs, contacts, law: ContactLaw, dt: float) -> None:
    """Narrow phase and contact law of every slot of ``pairs`` in one launch, adding forces and torques to
    ``state.f``/``state.t``. No allocation, no host synchronisation (capturable)."""
    inputs, outputs = _slot_arrays(model, state, pairs, contacts, law, dt)
    wp.launch(kernel, dim=pairs.capacity, inputs=inputs, outputs=outputs, device=model.device)
