# SPDX-License-Identifier: Apache-2.0
"""Where a column's deposition starts, sized from the config alone (NumPy, no Warp at import, so ``sqwarp study``
can check every case before anything runs): the particle count, the region the lattice fills or the random
insertion starts from (``deposition.insertion``), and the time the generated column's top takes to fall to the
target height (:func:`check_deposition`)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from sqwarp.config import Config, ConfigError, column_shape

if TYPE_CHECKING:
    from sqwarp.shapes import Superquadric

PHI_RCP = 0.62
"""Packing fraction used to size the generated lattice (about random close packing)."""
RANDOM_PACKING_START = 0.35
"""Packing fraction of the region a random insertion starts from (above what random sequential addition reaches
for any of the study's shapes, 0.18-0.22: the region grows until the particles fit)."""
RANDOM_PACKING_MIN = 0.15
"""Lowest packing fraction assumed for a random insertion when bounding its top up front (:func:`landing_time`);
random sequential addition of the study's shapes stops growing its region at 0.18-0.22, and a run whose
insertion ends above the bound stops with an error before it settles."""
TUBE_SPACING = 1.03
"""Lattice spacing / bounding diameter of a tube run's lattice (a column's is ``column.spacing_factor``)."""


def lattice_spacing(cfg: Config) -> float:
    """Lattice spacing / bounding diameter of the run's lattice: ``column.spacing_factor`` for a column,
    :data:`TUBE_SPACING` for a tube."""
    return TUBE_SPACING if cfg.sections["run"]["kind"] == "tube" else cfg.sections["column"]["spacing_factor"]


def lattice_region(cfg: Config, shape: Superquadric) -> tuple[tuple, tuple, int]:
    """The box ``(lo, hi)`` [m] that the deposition's lattice (step 1 of :mod:`sqwarp.scene.column`) fills and
    the number of particles it keeps (``n_target``): enough layers for ``fill_factor`` x the particles a random
    close packing (phi ~ 0.62) of the target column holds, bounding spheres apart. ``hi[2]`` may lie far above the
    box (it has no lid): the particles fall together as one block."""
    from sqwarp.scene.packing import lattice_capacity

    Lx, Ly, _ = cfg.sections["domain"]["size"]
    tube = cfg.sections["run"]["kind"] == "tube"
    if tube:
        t = cfg.sections["tube"]
        Rt = 0.5 * t["diameter"]
        height, fill = t["height"], t["fill_factor"]
        lo = (0.5 * Lx - Rt, 0.5 * Ly - Rt, 0.0)
        hi = (0.5 * Lx + Rt, 0.5 * Ly + Rt, height)
    else:
        col = cfg.sections["column"]
        height, fill = col["height"], col["fill_factor"]
        lo, hi = (0.0, 0.0, 0.0), (col["length"], Ly, height)
    spacing = lattice_spacing(cfg)
    footprint = math.pi * Rt**2 if tube else (hi[0] - lo[0]) * (hi[1] - lo[1])
    n_target = int(math.ceil(fill * PHI_RCP * footprint * height / shape.volume))
    nx, ny, _ = lattice_capacity(
        shape.bounding_radius, lo, (hi[0], hi[1], lo[2] + 1.0), spacing_factor=spacing, jitter=0.3
    )
    per_layer = nx * ny
    if tube:
        per_layer = max(1, int(per_layer * math.pi / 4.0))
    layers = int(math.ceil(n_target / max(per_layer, 1))) + 1
    top = (layers + 1) * 2.0 * shape.bounding_radius * spacing
    return lo, (hi[0], hi[1], top), n_target


def insertion_region(cfg: Config, shape: Superquadric, packing: float = RANDOM_PACKING_START):
    """The :class:`~sqwarp.scene.insertion.InsertionRegion` a random insertion of the run's ``n_target`` particles
    (:func:`lattice_region`) starts from: the column's footprint (or the tube's disc) up to the height at which
    they fill it at ``packing``."""
    from sqwarp.scene.insertion import InsertionRegion, insertion_height

    Lx, Ly, _ = cfg.sections["domain"]["size"]
    _, _, n_target = lattice_region(cfg, shape)
    if cfg.sections["run"]["kind"] == "tube":
        Rt = 0.5 * cfg.sections["tube"]["diameter"]
        h = insertion_height(n_target, shape, math.pi * Rt**2, packing)
        lo, hi = (0.5 * Lx - Rt, 0.5 * Ly - Rt, 0.0), (0.5 * Lx + Rt, 0.5 * Ly + Rt, h)
        return InsertionRegion(lo, hi, radius=Rt, centre=(0.5 * Lx, 0.5 * Ly))
    L = cfg.sections["column"]["length"]
    return InsertionRegion((0.0, 0.0, 0.0), (L, Ly, insertion_height(n_target, shape, L * Ly, packing)))


def generated_top(cfg: Config) -> float:
    """Height [m] of the region the deposition's particles are generated in, at most: the lattice region's top
    (:func:`lattice_region`), or for a random insertion the height at which the particles fill the column's
    footprint at :data:`RANDOM_PACKING_MIN`."""
    shape = column_shape(cfg)
    if cfg.sections["deposition"]["insertion"] == "random":
        return insertion_region(cfg, shape, RANDOM_PACKING_MIN).hi[2]
    return lattice_region(cfg, shape)[1][2]


def landing_time(cfg: Config) -> float:
    """Free-fall time [s] from the top of the deposition's generated particles down to the target height,
    sqrt(2 (z_top - H) / |g|) (``z_top``: :func:`generated_top`, for a lattice the top of the region it fills, at
    or a few lattice spacings above its highest particle; ``H``: ``column.height`` or ``tube.height``). Before then
    the highest particle is still above H whatever the collisions do (they only slow it), so a first settling stage
    that ends earlier trims particles that are still falling and the column ends up lower than H. Tall columns of
    particles whose bounding sphere is much larger than the particle (elongated, flat) start from lattices metres
    tall: A3-B2 at H = 0.18 m needs 0.75 s."""
    top = generated_top(cfg)
    tube = cfg.sections["run"]["kind"] == "tube"
    height = cfg.sections["tube" if tube else "column"]["height"]
    g = math.sqrt(sum(c * c for c in cfg.sections["domain"]["gravity"]))
    return math.sqrt(2.0 * max(top - height, 0.0) / g) if g > 0.0 else math.inf


def check_deposition(cfg: Config) -> None:
    """Raise :class:`~sqwarp.config.ConfigError` naming ``deposition.max_time`` when the first settling stage of a
    column or tube run would end before the top of the lattice can have fallen to the target height
    (:func:`landing_time`); a run that starts from ``column.prepared`` or has explicit particles is not checked.
    Called before anything runs (``sqwarp run``, ``sqwarp study``)."""
    kind = cfg.sections["run"]["kind"]
    if kind not in ("column", "tube") or (kind == "column" and cfg.sections["column"]["prepared"]):
        return
    dep = cfg.sections["deposition"]
    need = landing_time(cfg)
    if dep["max_time"] < need:
        what = (
            "the generated lattice stands {:.3g} m tall (bounding spheres apart)"
            if dep["insertion"] == "lattice"
            else "the randomly inserted column may stand {:.3g} m tall"
        ).format(generated_top(cfg))
        raise ConfigError(
            "deposition.max_time",
            f"{dep['max_time']:g} s is too short for this column: {what}, its top needs {need:.3g} s to fall to "
            "the target height, and the first settling stage would trim particles still falling; use a longer "
            "time (the shipped tall A3-B2 columns use the fall plus 0.45 s)",
        )
