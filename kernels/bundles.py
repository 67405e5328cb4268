# SPDX-License-Identifier: Apache-2.0
"""The contact kernels' arguments as ``@wp.struct`` bundles, one per host object that owns the arrays: a kernel
takes ``(pairs, particles, state, contacts, law, dt)`` or ``(particles, state, walls, law, dt)`` and reads
``state.x[i]``, ``contacts.warm_a[p]``, so its signature says what it works on, and a per-slot, per-particle or
per-wall array is added in one place: a field here with the name of the owner's attribute (:func:`bundle`
fills every field by that name), read where it is used.

Each field has the name, dtype and shape of its owner's array (documented there): the bundle holds the owner's
arrays themselves (no copy), and a kernel writes through it where it always wrote (the accumulators of
:class:`ParticleState`, the outputs and persistent arrays of :class:`PairContacts` and :class:`Walls`). A struct
instance holds the arrays' addresses at the time it is filled, and a CUDA graph the ones of its capture, so the
launchers fill a new one at every launch from the owner's current arrays (:func:`bundle`): an owner that
reallocates (a pair-list growth, new wall slots, the onset-radius rule switched) is never read through a stale
bundle. Filling one costs about what passing its arrays one by one did (a few microseconds per field, host side
only; a captured graph replays without it).
"""

from __future__ import annotations

import warp as wp


@wp.struct
class Particles:
    """Per-particle constants (the :class:`~sqwarp.model.Model`'s arrays), shape (N,), read only."""

    semi_axes: wp.array(dtype=wp.vec3)
    """Semi-axes (a, b, c) [m]."""
    exponents: wp.array(dtype=wp.vec2)
    """Exponents (m, n) [-]."""
    bounding_radius: wp.array(dtype=float)
    """Bounding-sphere radius about the centre [m]."""
    equivalent_radius: wp.array(dtype=float)
    """Volume-equivalent sphere radius [m]."""
    mass: wp.array(dtype=float)
    """Mass [kg]."""


@wp.struct
class ParticleState:
    """Kinematic state and accumulators of N particles (the :class:`~sqwarp.state.State`'s arrays), shape (N,).
    The contact kernels read ``x``, ``q``, ``v``, ``w`` and add to ``f``, ``t`` and ``dissipated``."""

    x: wp.array(dtype=wp.vec3)
    """Centre of mass [m]."""
    q: wp.array(dtype=wp.quat)
    """Orientation, body-to-world unit quaternion (x, y, z, w)."""
    v: wp.array(dtype=wp.vec3)
    """Linear velocity [m/s]."""
    w: wp.array(dtype=wp.vec3)
    """Angular velocity, world frame [rad/s]."""
    f: wp.array(dtype=wp.vec3)
    """Force accumulator [N]."""
    t: wp.array(dtype=wp.vec3)
    """Torque accumulator about the centre, world frame [N m]."""
    dissipated: wp.array(dtype=wp.float64)
    """Energy dissipated per particle since the start [J]."""


@wp.struct
class Pairs:
    """The candidate pairs of the pair list (:class:`~sqwarp.pairlist.PairList`), read only: slot ``p`` holds the
    pair (``pair_i[p]``, ``pair_j[p]``), ``i < j``, for ``p < min(pair_count[0], capacity)``."""

    pair_i: wp.array(dtype=wp.int32)
    """First particle of each slot, int32, shape (capacity,)."""
    pair_j: wp.array(dtype=wp.int32)
    """Second particle of each slot, int32, shape (capacity,)."""
    pair_count: wp.array(dtype=wp.int32)
    """Pairs found by the last build (may exceed the capacity), int32, shape (1,)."""


@wp.struct
class PairContacts:
    """Per-slot contact arrays of the pair list (:class:`~sqwarp.contact_data.ContactData`, which documents
    their contents), shape (capacity,): the outputs of the last evaluation, the persistent warm starts and
    tangential history, and the counters. The geometry arrays (``normal`` to ``info``) and ``hist_rs`` may be
    empty; the kernels index them only where they exist (the two-kernel path; the onset-radius rule)."""

    status: wp.array(dtype=wp.int8)
    overlap: wp.array(dtype=float)
    normal_force: wp.array(dtype=float)
    elastic: wp.array(dtype=float)
    normal: wp.array(dtype=wp.vec3)
    point_a: wp.array(dtype=wp.vec3)
    point_b: wp.array(dtype=wp.vec3)
    radii: wp.array(dtype=wp.vec2)
    info: wp.array(dtype=wp.int32)
    warm_a: wp.array(dtype=wp.vec2)
    warm_b: wp.array(dtype=wp.vec2)
    warm_flag: wp.array(dtype=wp.int8)
    hist_xi: wp.array(dtype=wp.vec3)
    hist_es: wp.array(dtype=float)
    hist_rs: wp.array(dtype=float)
    stats: wp.array(dtype=wp.int32)
    """Counters (``STAT_*`` of ``narrowphase.py``), int32, shape (4,)."""


@wp.struct
class Walls:
    """W walls and each particle's wall-contact slots (``WallArrays`` of ``walls.py``, which documents them):
    the walls' geometry and motion, shape (W,) (``point`` zero-length without walls), and ``slots`` slots per
    particle, shape (N * slots,), that the wall kernel reads and writes."""

    point: wp.array(dtype=wp.vec3)
    normal: wp.array(dtype=wp.vec3)
    velocity: wp.array(dtype=wp.vec3)
    edge_dir: wp.array(dtype=wp.vec3)
    edge_min: wp.array(dtype=float)
    active: wp.array(dtype=wp.int32)
    kind: wp.array(dtype=wp.int32)
    radius: wp.array(dtype=float)
    slots: int
    slot_wall: wp.array(dtype=wp.int8)
    hist_xi: wp.array(dtype=wp.vec3)
    hist_es: wp.array(dtype=float)
    hist_rs: wp.array(dtype=float)
    normal_force: wp.array(dtype=float)
    elastic: wp.array(dtype=float)
    work: wp.array(dtype=wp.float64)
    overflow: wp.array(dtype=wp.int32)


def bundle(cls, owner):
    """A new instance of the struct ``cls`` (one of this module's) holding ``owner``'s attributes of the same
    names as its fields: the arrays themselves, scalars by value. Fill one at each launch (module docstring)."""
    inst = cls()
    for name in cls.vars:
        setattr(inst, name, getattr(owner, name))
    return inst
