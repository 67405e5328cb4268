# SPDX-License-Identifier: Apache-2.0
"""Particle-particle contact stage: the narrow phase and the contact law of a pair in one thread.

The two-kernel path (``narrowphase.py`` then ``contact_force.pair_forces``) stores every pair's normal, both
contact points, curvature radii and iteration counts, and reads them back in the next launch. The step itself
needs them only in registers, so the solver runs them fused instead: one launch per step less, about 44 bytes
per pair-list slot less memory (normal, both points, curvature radii, packed flags; the elastic energy is stored
instead of the radii), and less memory traffic. Two forms:

* ``make_contact_kernel``: one fused kernel over every slot (``Solver(compact=False)``, the closed-form spheres
  and deterministic mode);
* ``make_compacted_contact_kernels`` (the solver's default): the same work in three launches, a cheap prefilter
  of every slot that lists the pairs needing the solves, then the direct solves and contact law of the listed
  pairs, so that the solves run in warps of pairs that need them, then the homotopy fallback for the few listed
  pairs whose direct solve failed (deferred there, so that the main solve kernel needs far fewer registers).

All paths call the same device functions (``make_pair_geometry`` or its two halves ``make_pair_stages``, and
``slot_contact_law``), so they give the same forces; the full geometry stays available on demand
(``Solver.contact_geometry``) and for the tests.

Per slot the stage writes ``status``, ``overlap``, ``normal_force``, ``elastic`` (the contact's elastic energy,
for the energy ledger) and the persistent warm starts and tangential history.
"""

import warp as wp
from sqwarp.kernels.bundles import PairContacts, Pairs, Particles, ParticleState, bundle
from sqwarp.kernels.contact_force import ContactLaw, slot_contact_law
from sqwarp.kernels.integrate import deterministic_options
from sqwarp.kernels.narrowphase import (
    PREFILTER_PENDING,
    STATUS_DEFERRED,
    STATUS_NONE,
    NarrowphaseSettings,
    make_pair_geometry,
    make_pair_stages,
)

_KERNELS: dict = {}


_SLOT_STEPS: dict = {}


def _make_slot_step(geometry):
    """Device function ``slot_step(p, pairs, particles, state, contacts, law, dt) -> int``: the geometry of
    pair-list slot ``p`` by ``geometry`` (``make_pair_geometry``'s function, or the ``solve`` or ``solve_direct``
    half of ``make_pair_stages`` for a slot the prefilter passed), its status and overlap stored, then the contact
    law; returns 1, or 0 without writing anything where ``solve_direct`` deferred the slot. What the fused kernel
    does for every slot and the compacted stage's active kernel for each listed one (cached per geometry
    function)."""
    if id(geometry) in _SLOT_STEPS:
        return _SLOT_STEPS[id(geometry)][1]

    @wp.func
    def slot_step(
        p: int,
        pairs: Pairs,
        particles: Particles,
        state: ParticleState,
        contacts: PairContacts,
        law: ContactLaw,
        dt: float,
    ):
        st, n, ov, pa, pb, rr, inf = geometry(p, pairs, particles, state, contacts)
        if st == STATUS_DEFERRED:
            # the direct solve failed (``solve_direct``): nothing is written, the fallback pass runs the slot
            return 0
        contacts.status[p] = wp.int8(st)
        contacts.overlap[p] = ov
        slot_contact_law(p, st, n, ov, 0.5 * (pa + pb), rr, pairs, particles, state, contacts, law, dt)
        return 1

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
        pairs: Pairs, particles: Particles, state: ParticleState, contacts: PairContacts, law: ContactLaw, dt: float
    ):
        p = wp.tid()
        if p >= wp.min(pairs.pair_count[0], pairs.pair_i.shape[0]):
            return
        slot_step(p, pairs, particles, state, contacts, law, dt)

    _KERNELS[key] = contact_step
    return contact_step


_COMPACTED: dict = {}
_ACTIVE: dict = {}

# The active kernels' launch options on CUDA. In float32 the direct-solve kernel needs 142-146 registers per thread
# for one exponent class (168 for mixed exponents; ptxas, sm_90; bench/cuda_codegen.py), so a 256-thread block
# fits once in an SM's 64 K registers (8 warps) and a 128-thread block three times (12 warps): more warps to hide
# the latency of the gathers and of the Newton iterations' dependent arithmetic. No shared memory or barriers, so
# nothing else depends on the block size.
ACTIVE_BLOCK_DIM = 128

# Register cap of those kernels where they are specialised for one exponent class in float32 (``Solver``'s
# ``contact_max_registers="auto"``): 128 registers give 16 resident warps per SM against the compiler's 142-146
# (12 warps), at the cost of 40-76 B of spills per thread (ptxas, sm_90, bench/results/cuda_codegen_sm90.json).
# On an H100 (settled 1e6 beds, same bed back to back; bench/NOTES.md, "GPU": the register cap) the cap cut the
# direct-solve kernel from 1,560 to 1,207 us per step for A3-B2 and from 1,829 to 1,258 us for A1-B5 (1.10x and
# 1.23x per step). Mixed exponents (168 uncapped) and the float64 narrow phase (232) would spill more under it
# and are not measured, so they keep the compiler's choice.
ACTIVE_MAX_REGISTERS = 128


def _make_active_kernel(slot_step, mode: str, block_dim: int, max_registers: int | None):
    """Kernel over the compacted stage's list of active slots (cached). ``mode``: ``"all"`` runs ``slot_step``
    (the solves with the fallback) on every listed slot; ``"direct"`` runs ``slot_step`` built on
    ``solve_direct`` and marks each slot it defers as ``-1 - p`` in the list; ``"fallback"`` runs ``slot_step``
    (with the fallback) on the marked slots only. ``block_dim`` and ``max_registers`` (CUDA ``__maxnreg__``; None:
    the compiler's choice) are compile options of the kernel's own module, so tuning them recompiles only it."""
    key = (id(slot_step), mode, int(block_dim), max_registers)
    if key in _ACTIVE:
        return _ACTIVE[key][1]
    DIRECT = mode == "direct"
    FALLBACK = mode == "fallback"
    opts = {"module": "unique", "module_options": {"block_dim": int(block_dim)}}
    if max_registers is not None:
        opts["cuda_max_registers"] = int(max_registers)

    @wp.kernel(enable_backward=False, **opts)
    def contact_active(
        active: wp.array(dtype=wp.int32),
        active_count: wp.array(dtype=wp.int32),
        pairs: Pairs,
        particles: Particles,
        state: ParticleState,
        contacts: PairContacts,
        law: ContactLaw,
        dt: float,
    ):
        k = wp.tid()
        if k >= active_count[0]:
            return
        p = active[k]
        if wp.static(FALLBACK):
            if p >= 0:
                return
            p = -1 - p
        done = slot_step(p, pairs, particles, state, contacts, law, dt)
        if wp.static(DIRECT):
            if done == 0:
                active[k] = -1 - p

    # the slot step is kept with its kernel, so its id is not reused while the cache holds it
    _ACTIVE[key] = (slot_step, contact_active)
    return contact_active


def make_compacted_contact_kernels(
    exponents: tuple[float, float] | None,
    settings: NarrowphaseSettings | None = None,
    precision: str = "float32",
    defer_fallback: bool = True,
    block_dim: int = ACTIVE_BLOCK_DIM,
    max_registers: int | None = None,
):
    """The fused stage split into launches for the GPU (``launch_compacted_contact_step``; cached). Returns
    ``(classify, active, fallback)``:

    * ``classify`` runs the cheap prefilter of every slot (bounding-sphere and box filters, separating-axis cull;
      ``make_pair_stages``), settles the slots it rejects (status 0, history cleared, as the fused kernel does)
      and appends the others to a list of active slots;
    * ``active`` runs the solves and the contact law of the listed slots only. With ``defer_fallback`` (the
      default) it runs the direct solves only (``solve_direct``) and marks the slots whose direct solve failed;
    * ``fallback`` (None without ``defer_fallback``) then runs those, with the homotopy fallback.

    In the fused kernel a warp of 32 slots takes as long as its slowest slot, and nearly every warp holds a
    touching pair (two solves and the contact law) among slots that were rejected or culled at once; here the
    solves run in warps of active slots only, and without the fallback's second solver inline the active kernel
    needs about 60-70 % of the registers (``make_pair_stages``). On one thread (CPU) the list is in slot
    order, so without deferred slots the forces are summed in the fused kernel's order and the results are
    bitwise equal; a deferred slot's forces are added after the others'. On the GPU the list order depends on
    the atomic appends, so the stage is not used in deterministic mode (``Solver``). ``block_dim`` and
    ``max_registers``: CUDA launch options of the two active kernels (``_make_active_kernel``)."""
    settings = settings or NarrowphaseSettings()
    key = (exponents, settings, precision, bool(defer_fallback), int(block_dim), max_registers)
    if key in _COMPACTED:
        return _COMPACTED[key]
    prefilter, solve, solve_direct = make_pair_stages(exponents, settings, precision)
    classify = _make_classify_kernel(prefilter)
    if defer_fallback:
        active = _make_active_kernel(_make_slot_step(solve_direct), "direct", block_dim, max_registers)
        fallback = _make_active_kernel(_make_slot_step(solve), "fallback", block_dim, max_registers)
    else:
        active = _make_active_kernel(_make_slot_step(solve), "all", block_dim, max_registers)
        fallback = None
    _COMPACTED[key] = (classify, active, fallback)
    return _COMPACTED[key]


_CLASSIFY: dict = {}


def _make_classify_kernel(prefilter):
    """The compacted stage's prefilter kernel (``make_compacted_contact_kernels``; cached per prefilter)."""
    if id(prefilter) in _CLASSIFY:
        return _CLASSIFY[id(prefilter)][1]

    @wp.kernel(enable_backward=False)
    def contact_classify(
        pairs: Pairs,
        particles: Particles,
        state: ParticleState,
        contacts: PairContacts,
        law: ContactLaw,
        dt: float,
        # outputs
        active: wp.array(dtype=wp.int32),
        active_count: wp.array(dtype=wp.int32),
    ):
        p = wp.tid()
        if p >= wp.min(pairs.pair_count[0], pairs.pair_i.shape[0]):
            return
        code = prefilter(p, pairs, particles, state, contacts)
        if code == PREFILTER_PENDING:
            active[wp.atomic_add(active_count, 0, 1)] = p
            return
        zero3 = wp.vec3(0.0)
        contacts.status[p] = wp.int8(STATUS_NONE)
        contacts.overlap[p] = 0.0
        # a rejected slot: the contact law only clears its history and outputs (no force)
        slot_contact_law(p, STATUS_NONE, zero3, 0.0, zero3, wp.vec2(0.0), pairs, particles, state, contacts, law, dt)

    _CLASSIFY[id(prefilter)] = (prefilter, contact_classify)
    return contact_classify


def launch_compacted_contact_step(
    kernels, model, state, pairs, contacts, law: ContactLaw, dt: float, active_count: wp.array
) -> None:
    """The compacted contact stage (``make_compacted_contact_kernels``): the active-slot list lives in
    ``pairs.scratch`` (free after the step's rebuild, if any, has carried its data over), its length in
    ``active_count`` (int32, (1,), zeroed here). The active kernels run over the whole capacity and return at once
    past the list's length (read on the device). No allocation, no host synchronisation (capturable)."""
    classify, active_kernel, fallback_kernel = kernels
    active = pairs.scratch
    active_count.zero_()
    args = _bundles(model, state, pairs, contacts, law, dt)
    wp.launch(classify, dim=pairs.capacity, inputs=args, outputs=[active, active_count], device=model.device)
    for kernel in (active_kernel, fallback_kernel):
        if kernel is not None:
            wp.launch(kernel, dim=pairs.capacity, inputs=[active, active_count] + args, device=model.device)


def _bundles(model, state, pairs, contacts, law: ContactLaw, dt: float) -> list:
    """The arguments ``(pairs, particles, state, contacts, law, dt)`` of ``slot_step`` and of every kernel of the
    stage, the bundles filled from the owners' current arrays (``bundles.py``)."""
    return [
        bundle(Pairs, pairs),
        bundle(Particles, model),
        bundle(ParticleState, state),
        bundle(PairContacts, contacts),
        law,
        float(dt),
    ]


def launch_contact_step(kernel, model, state, pairs, contacts, law: ContactLaw, dt: float) -> None:
    """Narrow phase and contact law of every slot of ``pairs`` in one launch, adding forces and torques to
    ``state.f``/``state.t``. No allocation, no host synchronisation (capturable)."""
    wp.launch(kernel, dim=pairs.capacity, inputs=_bundles(model, state, pairs, contacts, law, dt), device=model.device)
