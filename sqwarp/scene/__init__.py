# SPDX-License-Identifier: Apache-2.0
"""Host-side scene set-up: initial particle packings and container walls (NumPy only, no Warp at import)."""

from __future__ import annotations

from sqwarp.scene.packing import (
    box_walls,
    check_no_overlap,
    lattice_capacity,
    lattice_pack,
    overlapping_pairs,
    random_quaternions,
    tilt_quaternion,
)

__all__ = [
    "box_walls",
    "check_no_overlap",
    "lattice_capacity",
    "lattice_pack",
    "overlapping_pairs",
    "random_quaternions",
    "tilt_quaternion",
]
