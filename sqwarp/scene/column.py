# SPDX-License-Identifier: Apache-2.0
"""The granular column of Jin et al.: walls and gate, deposition (the paper's three-stage sample preparation)
and gate removal.

Deposition (``deposit``), as the paper does it:

1. generate non-overlapping particles left of the gate, ``fill_factor`` x as many as a random close packing
   (phi = 0.62) of the target column holds, with random or prescribed long-axis orientation (rotation about y
   from the +x axis): on a lattice of bounding spheres (``deposition.insertion = "lattice"``; for elongated and
   flat particles it stands metres taller than the box), or by random sequential insertion with the exact
   overlap test into the column's footprint (``"random"``, :mod:`sqwarp.scene.insertion`; a packing fraction of
   about 0.18-0.22, so the column starts 3-4 column heights above the floor);
2. lock rotation, set particle and wall friction to 0, settle to equilibrium;
3. trim: delete particles whose top is above the target height ``column.height``; settle again (still locked,
   frictionless);
4. unlock rotation, set friction to its run value, settle to equilibrium.

"Equilibrium": the kinetic energy (translational + rotational) over the potential energy above the floor is
below ``deposition.ke_ratio`` after at least ``deposition.min_time``, or the stage reached
``deposition.max_time`` (reported as ``converged = False``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from sqwarp.config import SCHEMA, Config, column_shape
from sqwarp.model import Material, Model, PlaneWall
from sqwarp.scene.lattice import lattice_region, lattice_spacing

GATE = 5
"""Index of the gate in the wall list of a column scene."""
WALL_NAMES = ("floor", "x_lo", "x_hi", "y_lo", "y_hi", "gate")


def material_from_config(cfg: Config) -> Material:
    """The :class:`Material` of a run: every key of the config's ``[material]`` section (``SCHEMA["material"]``,
    the one list of them) is a :class:`Material` field of the same name and meaning."""
    m = cfg.sections["material"]
    return Material(**{k: m[k] for k in SCHEMA["material"]})


def tube_walls(cfg: Config) -> list[PlaneWall]:
    """Floor, the box's side walls (far from the tube) and the tube (a cylinder wall, index GATE) centred in the
    domain with its lower end on the floor."""
    from sqwarp.model import CylinderWall

    Lx, Ly, _ = cfg.sections["domain"]["size"]
    walls = column_walls(cfg)[:GATE]
    walls.append(CylinderWall((0.5 * Lx, 0.5 * Ly, 0.0), 0.5 * cfg.sections["tube"]["diameter"], name="tube"))
    return walls


def scene_walls(cfg: Config) -> list[PlaneWall]:
    """The walls of a run: column (the gate is wall ``GATE``), tube (the tube is wall ``GATE``), or, for explicit
    particles, the closed box of ``domain.size``."""
    kind = cfg.sections["run"]["kind"]
    if kind == "tube":
        return tube_walls(cfg)
    if kind == "particles":
        from sqwarp.scene.packing import box_walls

        return box_walls((0.0, 0.0, 0.0), cfg.sections["domain"]["size"], top=True)
    return column_walls(cfg)


def column_walls(cfg: Config) -> list[PlaneWall]:
    """Floor, the four side walls of the box and the gate at x = L_i (normal -x, facing the column). The gate's
    lower edge is at its point's height, so a lifted gate (moving up) stops touching particles below it."""
    Lx, Ly, _ = cfg.sections["domain"]["size"]
    Li = cfg.sections["column"]["length"]
    return [
        PlaneWall(point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), name="floor"),
        PlaneWall(point=(0.0, 0.0, 0.0), normal=(1.0, 0.0, 0.0), name="x_lo"),
        PlaneWall(point=(Lx, 0.0, 0.0), normal=(-1.0, 0.0, 0.0), name="x_hi"),
        PlaneWall(point=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0), name="y_lo"),
        PlaneWall(point=(0.0, Ly, 0.0), normal=(0.0, -1.0, 0.0), name="y_hi"),
        PlaneWall(point=(Li, 0.0, 0.0), normal=(-1.0, 0.0, 0.0), edge_dir=(0.0, 0.0, 1.0), edge_min=0.0, name="gate"),
    ]


@dataclass
class Prepared:
    """A deposited column: particle state (host arrays, float64) and the preparation report."""

    x: np.ndarray
    q: np.ndarray
    v: np.ndarray
    w: np.ndarray
    report: dict = field(default_factory=dict)


STAGE_NAMES = (
    "settle (locked, frictionless)",
    "settle after trim (locked, frictionless)",
    "settle (free, frictional)",
)
"""The three settling stages of :func:`deposit`, in order (the ``stage`` names of its progress and report)."""


@dataclass
class DepositionProgress:
    """Where a deposition stands: what a deposition checkpoint holds besides the state and contact arrays (JSON
    values)."""

    stage: int
    """Index of the running stage in :data:`STAGE_NAMES` (0, 1, 2)."""
    stage_t0: float
    """Simulated time at the start of the stage [s] (``state.time`` then)."""
    stage_f0: int
    """Narrow-phase failures counted before the stage began (the stage reports its own)."""
    stage_wall_s: float
    """Wall time of the stage so far, earlier sessions of a resumed deposition included [s]."""
    stages: list[dict]
    """Reports of the finished stages."""
    n0: int
    """Particles generated (before the trim)."""
    insertion: dict
    """How they were generated: ``method`` (``"lattice"`` or ``"random"``), ``top`` [m] (the highest particle
    top), ``packing_fraction`` (over the footprint up to ``top``), and for a random insertion its counters
    (:class:`~sqwarp.scene.insertion.Insertion`)."""


@dataclass
class DepositionPoint(DepositionProgress):
    """A deposition's progress and the system running it. :func:`deposit` passes one to its ``hook`` at the start
    of each stage and after every settling chunk that does not end the stage; a deposition resumed from its
    progress (:class:`DepositionResume`) ends bitwise in the state of the uninterrupted one (CPU, or CUDA in
    deterministic mode)."""

    stage_start: bool
    """True at the start of a stage (nothing of it simulated yet in this session)."""
    model: Model
    state: object
    solver: object


@dataclass
class DepositionResume:
    """A deposition to continue from a saved :class:`DepositionProgress`: the progress, the particle state (host
    arrays), the pair-list capacity, and ``restore(state, solver)``, which loads the saved state, time, contact
    arrays and counters into the rebuilt system (the caller's checkpoint format)."""

    progress: DepositionProgress
    x: np.ndarray
    q: np.ndarray
    v: np.ndarray
    w: np.ndarray
    capacity: int
    restore: Callable[[object, object], None]


def _settle(point: DepositionPoint, cfg: Config, progress: Callable | None, hook: Callable | None, chunk: int) -> dict:
    """Run the point's stage to equilibrium (module docstring) in chunks of ``chunk`` steps; ``hook(point)``
    after every chunk that does not end the stage. Returns the stage's report."""
    from sqwarp.kernels.integrate import energies

    solver, state = point.solver, point.state
    dep = cfg.sections["deposition"]
    dt = solver.dt
    stage = STAGE_NAMES[point.stage]
    t_start = time.perf_counter() - point.stage_wall_s  # wall time of earlier sessions counts for the stage
    converged = False
    while True:
        solver.simulate(state, chunk)
        e = energies(solver.model, state, solver.deterministic)
        ke = e["kinetic_translational"] + e["kinetic_rotational"]
        pe = max(e["potential"], 1e-300)
        ratio = ke / pe
        elapsed = state.time - point.stage_t0
        if progress is not None:
            progress(stage, elapsed, dep["max_time"], ratio)
        if elapsed >= dep["min_time"] and ratio < dep["ke_ratio"]:
            converged = True
            break
        if elapsed >= dep["max_time"] - 0.5 * dt:
            break
        if hook is not None:
            point.stage_wall_s = time.perf_counter() - t_start
            point.stage_start = False
            hook(point)
    return {
        "stage": stage,
        "time": state.time - point.stage_t0,
        "ke_ratio": ratio,
        "converged": converged,
        "wall_time_s": time.perf_counter() - t_start,
        "narrow_failures": solver.diagnostics.narrow_failures - point.stage_f0,
    }


def _next_stage(point: DepositionPoint, model: Model, state, solver) -> None:
    """Move ``point`` to the start of its next stage, run by the given system."""
    point.stage += 1
    point.stage_t0 = state.time
    point.stage_f0 = solver.diagnostics.narrow_failures
    point.stage_wall_s = 0.0
    point.stage_start = True
    point.model, point.state, point.solver = model, state, solver


def build_system(
    cfg: Config, shapes, x, q, v, w, device: str, *, material: Material, lock: bool = False, capacity: int | None = None
):
    """Model (the run's walls), state and solver for the given particles (host arrays, float64 accepted)."""
    from sqwarp.solver import Solver
    from sqwarp.state import State

    model = Model.from_shapes(
        shapes,
        material=material,
        device=device,
        gravity=cfg.sections["domain"]["gravity"],
        walls=scene_walls(cfg),
    )
    model.lock_rotation = lock
    state = State(len(shapes), device)
    state.set_from_numpy(x, q, v, w)
    sol = cfg.sections["solver"]
    solver = Solver(
        model,
        cfg.sections["time"]["dt"],
        skin=sol["skin_factor"] * model.max_bounding_radius,
        check_interval=sol["check_interval"],
        deterministic=sol["deterministic"],
        capacity=capacity,
        precision=sol["narrowphase_precision"],
        pair_filter=sol["pair_filter"],
        contact_geometry=sol["contact_geometry"],
    )
    return model, state, solver


def deposit(
    cfg: Config,
    device: str,
    progress: Callable | None = None,
    hook: Callable[[DepositionPoint], None] | None = None,
    resume: DepositionResume | None = None,
) -> Prepared:
    """Prepare the column (module docstring). Returns the settled state and a report with the stage times,
    final kinetic/potential ratios, the particle count, packing fraction and long-axis orientation histogram.

    Args:
        progress: ``progress(stage, t, t_max, ke_ratio)`` after every settling chunk (``stage`` one of
            :data:`STAGE_NAMES`, ``t`` the stage's simulated time [s]).
        hook: ``hook(point)`` at the start of each stage and after every chunk that does not end its stage
            (:class:`DepositionPoint`: e.g. to write a checkpoint; it may raise to stop the deposition there).
        resume: continue a deposition from a saved point instead of generating the particles.
    """
    shape = column_shape(cfg)
    run_mat = material_from_config(cfg)
    frictionless = replace(run_mat, friction=0.0, wall_friction=0.0)
    chunk = max(1, int(round(0.01 / cfg.sections["time"]["dt"])))
    if resume is None:
        x, q, insertion = _generate(cfg, shape, device)
        zeros = np.zeros_like(x)
        model, state, solver = build_system(
            cfg, [shape] * len(x), x, q, zeros, zeros, device, material=frictionless, lock=True
        )
        point = DepositionPoint(
            0, state.time, solver.diagnostics.narrow_failures, 0.0, [], len(x), insertion, True, model, state, solver
        )
    else:
        r = resume
        # stages 0 and 1 run frictionless with rotations locked, stage 2 with the run's material, unlocked
        material, lock = (frictionless, True) if r.progress.stage < 2 else (run_mat, False)
        model, state, solver = build_system(
            cfg, [shape] * len(r.x), r.x, r.q, r.v, r.w, device, material=material, lock=lock, capacity=r.capacity
        )
        r.restore(state, solver)
        point = DepositionPoint(**vars(r.progress), stage_start=False, model=model, state=state, solver=solver)
        point.stages = list(point.stages)
    if point.stage == 0:
        if hook is not None and point.stage_start:
            hook(point)
        point.stages.append(_settle(point, cfg, progress, hook, chunk))
        x, q = _trim(cfg, shape, point.state)
        zeros = np.zeros_like(x)
        _next_stage(
            point, *build_system(cfg, [shape] * len(x), x, q, zeros, zeros, device, material=frictionless, lock=True)
        )
    if point.stage == 1:
        if hook is not None and point.stage_start:
            hook(point)
        point.stages.append(_settle(point, cfg, progress, hook, chunk))
        # unlock rotation, friction to its run value
        model, state, solver = point.model, point.state, point.solver
        model.material = run_mat
        model.lock_rotation = False
        solver.update_material()
        _next_stage(point, model, state, solver)
    if hook is not None and point.stage_start:
        hook(point)
    point.stages.append(_settle(point, cfg, progress, hook, chunk))
    return _prepared(cfg, shape, point)


def _trim(cfg: Config, shape, state) -> tuple[np.ndarray, np.ndarray]:
    """Step 3's trim: the positions and quaternions (host, float64) of the particles whose top is at or below the
    target height (``column.height``, or ``tube.height``)."""
    from sqwarp.metrics import axis_extents

    tube = cfg.sections["run"]["kind"] == "tube"
    height = cfg.sections["tube"]["height"] if tube else cfg.sections["column"]["height"]
    x = state.x.numpy().astype(np.float64)
    q = state.q.numpy().astype(np.float64)
    semi = np.tile([shape.a, shape.b, shape.c], (len(x), 1))
    expo = np.tile([shape.m, shape.n], (len(x), 1))
    keep = x[:, 2] + axis_extents(q, semi, expo)[:, 2] <= height
    if not keep.any():
        raise RuntimeError("no particle left below the target height after the first settling stage")
    return x[keep], q[keep]


def _prepared(cfg: Config, shape, point: DepositionPoint) -> Prepared:
    """The settled column of a finished deposition: host state (float64) and the report of :func:`deposit`."""
    from sqwarp.metrics import axis_extents, long_axis_angles, orientation_histogram

    state = point.state
    x, q, v, w = (a.numpy().astype(np.float64) for a in (state.x, state.q, state.v, state.w))
    n = len(x)
    semi = np.tile([shape.a, shape.b, shape.c], (n, 1))
    expo = np.tile([shape.m, shape.n], (n, 1))
    H_c = float(np.max(x[:, 2] + axis_extents(q, semi, expo)[:, 2]))
    footprint = _footprint(cfg)
    counts, edges = orientation_histogram(long_axis_angles(q, semi))
    report = {
        "insertion": point.insertion,
        "particles_generated": point.n0,
        "particle_count": n,
        "column_top": H_c,
        "packing_fraction": n * shape.volume / (footprint * H_c),
        "orientation_histogram_deg": {"counts": counts.tolist(), "edges": edges.tolist()},
        "stages": point.stages,
        "narrow_failures": int(sum(st["narrow_failures"] for st in point.stages)),
    }
    return Prepared(x=x, q=q, v=v, w=w, report=report)


def _footprint(cfg: Config) -> float:
    """Area [m^2] of the column's (or the tube's) cross-section."""
    if cfg.sections["run"]["kind"] == "tube":
        return math.pi * (0.5 * cfg.sections["tube"]["diameter"]) ** 2
    return cfg.sections["column"]["length"] * cfg.sections["domain"]["size"][1]


def _generate(cfg: Config, shape, device: str) -> tuple[np.ndarray, np.ndarray, dict]:
    """Step 1 of the module docstring: the generated particles' positions and quaternions (host, float64) and the
    insertion report (:attr:`DepositionProgress.insertion`)."""
    from sqwarp.metrics import axis_extents
    from sqwarp.scene.packing import lattice_pack

    Lx, Ly, _ = cfg.sections["domain"]["size"]
    rng = np.random.default_rng(cfg.sections["run"]["seed"])
    tube = cfg.sections["run"]["kind"] == "tube"
    orient = "random" if tube else cfg.sections["column"]["orientation"]
    lo, hi, n_target = lattice_region(cfg, shape)
    if cfg.sections["deposition"]["insertion"] == "random":
        from sqwarp.scene.insertion import random_insertion
        from sqwarp.scene.lattice import generated_top, insertion_region

        ins = random_insertion(
            shape, n_target, insertion_region(cfg, shape), rng=rng, orientation=orient, device=device
        )
        if ins.report["top"] > generated_top(cfg):  # the bound check_deposition checked max_time against
            raise RuntimeError(
                f"the random insertion reached {ins.report['top']:.3g} m, above the {generated_top(cfg):.3g} m "
                "that deposition.max_time was checked against"
            )
        return ins.x, ins.q, ins.report
    x, q = lattice_pack(shape, lo, hi, rng=rng, orientation=orient, spacing_factor=lattice_spacing(cfg), jitter=0.3)
    if tube:
        # keep the lattice sites whose bounding sphere lies inside the tube
        Rt = 0.5 * cfg.sections["tube"]["diameter"]
        r = np.hypot(x[:, 0] - 0.5 * Lx, x[:, 1] - 0.5 * Ly)
        inside = r + shape.bounding_radius <= Rt
        x, q = x[inside], q[inside]
    x, q = x[:n_target], q[:n_target]
    n = len(x)
    top = float(
        np.max(
            x[:, 2]
            + axis_extents(q, np.tile([shape.a, shape.b, shape.c], (n, 1)), np.tile([shape.m, shape.n], (n, 1)))[:, 2]
        )
    )
    report = {
        "method": "lattice",
        "count": n,
        "top": top,
        "packing_fraction": n * shape.volume / (_footprint(cfg) * top),
    }
    return x, q, report
