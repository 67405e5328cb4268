# SPDX-License-Identifier: Apache-2.0
"""The contact kernels' argument bundles (``kernels/bundles.py``) against their owners: every field of a bundle is
its owner's attribute of the same name, the array itself (no copy), for every layout the solver allocates
(fused and two-kernel contact data, the onset-radius rule, no walls), and a bundle filled after an owner
reallocates holds the new arrays. Reference: identity of the arrays (exact, no tolerance)."""

from __future__ import annotations

import numpy as np
import warp as wp
from sqwarp.kernels.bundles import PairContacts, Pairs, Particles, ParticleState, Walls, bundle
from sqwarp.kernels.walls import WallArrays

from sqwarp.contact_data import ContactData
from sqwarp.model import Model
from sqwarp.pairlist import PairList
from sqwarp.scene.packing import box_walls
from sqwarp.shapes import Superquadric
from sqwarp.state import State


def _same_fields(inst, cls, owner) -> None:
    for name in cls.vars:
        value, held = getattr(owner, name), getattr(inst, name)
        if isinstance(value, wp.array):
            assert held is value, name
        else:
            assert held == value, name


def test_bundles_hold_the_owners_arrays(device):
    """Each bundle type filled from its owner holds exactly the owner's arrays, for the contact data with and
    without geometry and ``hist_rs``, for walls and no walls, and again after a reallocation (``grow``,
    ``set_onset_radius``, ``set_slots``), so a launcher filling a bundle at each launch never reads a stale
    array."""
    shapes = [Superquadric.from_aspect(2.0, 3.0, 0.01)] * 4
    model = Model.from_shapes(shapes, device=device)
    state = State(len(shapes), device)
    pairs = PairList(len(shapes), 16, 1.0e-3, device)
    for cls, owner in ((Particles, model), (ParticleState, state), (Pairs, pairs)):
        _same_fields(bundle(cls, owner), cls, owner)
    for geometry in (True, False):
        for onset in (False, True):
            data = ContactData(16, device, geometry=geometry, onset_radius=onset)
            _same_fields(bundle(PairContacts, data), PairContacts, data)
            data.grow(24)
            _same_fields(bundle(PairContacts, data), PairContacts, data)
            data.set_onset_radius(not onset)
            _same_fields(bundle(PairContacts, data), PairContacts, data)
    for walls in ([], box_walls((0.0, 0.0, 0.0), (0.1, 0.1, 0.1))):
        wa = WallArrays(walls, len(shapes), device)
        _same_fields(bundle(Walls, wa), Walls, wa)
        if walls:
            wa.set_onset_radius(True)
            wa.set_slots(wa.slots + 1)
            inst = bundle(Walls, wa)
            _same_fields(inst, Walls, wa)
            assert inst.slots == wa.slots and np.all(wa.slot_wall.numpy() == 0)
