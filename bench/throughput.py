# SPDX-License-Identifier: Apache-2.0
"""Throughput benchmark: particle-steps/s of a dense, settled superquadric pack in a box.

For each shape and particle count: build a lattice of particles (Jin et al. material: d_eq 3.17 mm,
rho 2500, E 1 MPa, e 0.5, mu 0.5, dt 1e-5 s) in a box about as wide as it is deep, let it settle for
``--settle-steps`` steps, then time ``--steps`` further steps (synchronised, after a warm-up block; graph-captured
blocks on CUDA). Writes one JSON per case to ``--out`` and prints a table.

    python bench/throughput.py --device cpu --n 1000 --shapes A1-B2 A1-B5
    python bench/throughput.py --device cuda --n 10000 100000 1000000 --shapes A1-B2 A1-B5 A3-B2

Same-bed comparisons across code versions (``gpu_session.sh ab17``): ``--save-bed`` writes the settled bed (every
array a checkpoint holds: ``Solver.persistent_arrays``, i.e. the particle state, the wall control and the whole
contact state, pair list with its reference positions, per-pair tangential history and warm starts, wall slots,
plus the pair-list capacity and the simulated time) to an ``.npz``; ``--load-bed`` builds the same model and a
solver with that capacity, restores those arrays and times from there, so each code version continues from the
identical bed and contact history (nothing rebuilt or zeroed). The script uses only the host API that commit
02cbc78 (before the argument bundles) and the current code share, so it runs with either package on the import
path; ``--tag`` names the run (JSON name and record), ``--code-label`` records which code it is, and every record
names the sqwarp files imported and a digest of their sources (``sqwarp_source``).

    python bench/throughput.py --device cuda --n 1000000 --shapes A3-B2 --settle-steps 15000 --steps 0 \
        --save-bed beds/A3-B2_N1000000.npz
    PYTHONPATH=runs/old_code:$PYTHONPATH python bench/throughput.py --device cuda \
        --load-bed beds/A3-B2_N1000000.npz --tag old_r1 --code-label 02cbc78
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
import math
import os
import platform
import re
import sys
import time

import numpy as np
import warp as wp
from sqwarp.kernels.contact_step import ACTIVE_BLOCK_DIM
from sqwarp.kernels.narrowphase import FLAG_CULLED

LAYERS = 12


def parse_shape(tag: str) -> tuple[float, float]:
    """'A1-B2' -> (A, B); 'A0.333-B2' accepted."""
    m = re.fullmatch(r"A([0-9.]+)-B([0-9.]+)", tag)
    if not m:
        raise SystemExit(f"bad shape tag {tag!r}; expected like A1-B2")
    return float(m.group(1)), float(m.group(2))


def build_case(
    A: float,
    B: float,
    n: int,
    device: str,
    *,
    d_eq: float = 3.17e-3,
    seed: int = 0,
    snapshot: str = "device",
    precision: str = "float32",
    fused: bool = True,
    deterministic: bool = False,
    pair_filter: str = "auto",
    skin_factor: float = 0.2,
    conservative: bool = False,
    iterative_spheres: bool = False,
    cull: bool = True,
    compact: bool = True,
    capacity: int | None = None,
    pack: bool = True,
):
    """A model, state and solver for ``n`` particles on a lattice in a box (floor + 4 side walls); with
    ``conservative`` the common-normal contact geometry and the contact radius kept from each contact's onset;
    with ``iterative_spheres`` spheres (A1-B2) go through the deepest-point iterations, not the closed form;
    ``cull`` is the narrow phase's separating-axis cull (``NarrowphaseSettings.separating_axis_cull``), ``compact``
    the compacted contact stage (``Solver(compact=...)``); ``capacity`` the pair list's (None: sized by the solver);
    without ``pack`` the state is left unset (the box is the same; :func:`load_bed` fills the state)."""
    from sqwarp.kernels.narrowphase import NarrowphaseSettings

    from sqwarp.model import Material, Model
    from sqwarp.scene.packing import box_walls, lattice_pack
    from sqwarp.shapes import Superquadric
    from sqwarp.solver import Solver
    from sqwarp.state import State

    shape = Superquadric.from_aspect(A, B, d_eq)
    from sqwarp.scene.packing import lattice_capacity

    sf, jit = 1.05, 0.8
    # a wide, shallow bed (about LAYERS lattice layers): it settles after a short fall, so the timed steps see
    # a dense, fully coordinated pack at any N without a long settling run
    side = max(2, int(math.ceil(math.sqrt(n / LAYERS))))
    pitch = 2.0 * shape.bounding_radius * sf
    L = (side + 1) * pitch
    H = L
    while True:  # grow the height until the jittered lattice holds n sites
        nx, ny, nz = lattice_capacity(shape.bounding_radius, (0, 0, 0), (L, L, H), spacing_factor=sf, jitter=jit)
        if nx * ny * nz >= n:
            break
        H += pitch
    lo, hi = (0.0, 0.0, 0.0), (L, L, H)
    if pack:
        rng = np.random.default_rng(seed)
        # jitter breaks the lattice symmetry (an unjittered stack of spheres settles into vertical chains)
        x, q = lattice_pack(shape, lo, hi, count=n, rng=rng, orientation="random", spacing_factor=sf, jitter=jit)
    mat = Material(
        density=2500.0,
        youngs_modulus=1.0e6,
        poisson_ratio=0.2,
        restitution=0.5,
        friction=0.5,
        curvature_radius_update="onset" if conservative else "step",
    )
    model = Model.from_shapes([shape] * n, material=mat, device=device, walls=box_walls(lo, hi))
    state = State(n, device)
    if pack:
        state.set_from_numpy(x, q)
    solver = Solver(
        model,
        1.0e-5,
        capacity=capacity,
        check_interval=100,
        snapshot=snapshot,
        precision=precision,
        fused=fused,
        deterministic=deterministic,
        pair_filter=pair_filter,
        skin=skin_factor * shape.bounding_radius,
        contact_geometry="common_normal" if conservative else "deepest_point",
        closed_form_spheres=not iterative_spheres,
        settings=NarrowphaseSettings(separating_axis_cull=cull),
        compact=compact,
    )
    return model, state, solver


def run_case(
    tag: str,
    n: int,
    device: str,
    steps: int,
    settle_steps: int,
    snapshot: str = "device",
    precision: str = "float32",
    fused: bool = True,
    deterministic: bool = False,
    profile_steps: int = 0,
    pair_filter: str = "auto",
    skin_factor: float = 0.2,
    conservative: bool = False,
    iterative_spheres: bool = False,
    cull: bool = True,
    compact: bool = True,
    compare: tuple[str, ...] = (),
    save_bed: str | None = None,
    load_bed: str | None = None,
    lean: bool = False,
) -> list[dict]:
    """Build, settle and time one case; returns its result, then those of the ``compare`` variants (``VARIANTS``)
    timed one after the other on the same settled bed (``same_bed_as``: the first result).

    ``save_bed``: write the settled bed there (:func:`save_bed_file`) before the timing; ``load_bed``: instead of
    building and settling, continue from that bed (its shape, N, skin, pair filter, contact geometry and contact
    path replace the arguments'); ``steps`` 0: no timing (nothing returned), e.g. to only save a bed; ``lean``:
    no diagnostics after the timing (iterations, cull share, memory parts)."""
    bed = None
    if load_bed:
        bed_arrays, bed = read_bed_file(load_bed)
        tag, n = bed["case"], int(bed["N"])
        skin_factor, pair_filter = float(bed["skin_factor"]), bed["pair_filter"]
        conservative, fused = bool(bed["conservative"]), bool(bed["fused"])
    A, B = parse_shape(tag)
    dev = wp.get_device(device)
    gc.collect()
    wp.synchronize_device(device)
    mem0 = int(wp.get_mempool_used_mem_current(dev)) if dev.is_cuda and wp.is_mempool_enabled(dev) else None
    t0 = time.perf_counter()
    model, state, solver = build_case(
        A,
        B,
        n,
        device,
        snapshot=snapshot,
        precision=precision,
        fused=fused,
        deterministic=deterministic,
        pair_filter=pair_filter,
        skin_factor=skin_factor,
        conservative=conservative,
        iterative_spheres=iterative_spheres,
        cull=cull,
        compact=compact,
        capacity=int(bed["capacity"]) if bed else None,
        pack=bed is None,
    )
    if bed:
        restore_bed(bed_arrays, bed, model, state, solver)
        del bed_arrays
        settle_steps, t_settle = int(bed["settle_steps"]), None
        t_load = time.perf_counter() - t0
    else:
        t0 = time.perf_counter()
        solver.simulate(state, settle_steps)  # settling (includes compilation and the first graph capture)
        wp.synchronize_device(device)
        t_settle, t_load = time.perf_counter() - t0, None
    if save_bed:
        save_bed_file(
            save_bed,
            state,
            solver,
            case=tag,
            N=n,
            settle_steps=settle_steps,
            skin_factor=skin_factor,
            pair_filter=pair_filter,
            conservative=conservative,
            fused=fused,
            snapshot=snapshot,
        )
    if steps <= 0:
        return []
    r = time_steps(tag, model, state, solver, steps, mem0, profile_steps, lean)
    r.update(settle_steps=settle_steps, settle_wall_time_s=t_settle, snapshot=snapshot, skin_factor=skin_factor)
    if bed:
        r.update(bed=bed, bed_path=os.path.abspath(load_bed), bed_load_wall_time_s=t_load)
    out = [r]
    first = {k: v for k, v in r.items() if k != "profile"}
    for name in compare:
        from dataclasses import replace

        v = {**_DEFAULT_STAGE, **VARIANTS[name]}
        solver.set_narrowphase_settings(
            replace(solver.settings, separating_axis_cull=v["cull"]),
            compact=v["compact"],
            defer_fallback=v["defer"],
            contact_block_dim=v["block_dim"],
            contact_max_registers=v["max_registers"],
        )
        r2 = time_steps(tag, model, state, solver, steps, None, profile_steps, lean)
        r2.update(settle_steps=settle_steps, snapshot=snapshot, skin_factor=skin_factor, same_bed_as=first)
        r2["variant"] = name
        r2["device_memory_bytes_per_particle"] = r["device_memory_bytes_per_particle"]
        out.append(r2)
    return out


BED_FORMAT = 1
"""Version of the ``.npz`` bed layout written by :func:`save_bed_file`."""


def save_bed_file(path: str, state, solver, **meta) -> None:
    """Write a settled bed: every array a checkpoint holds (``Solver.persistent_arrays``: ``state/...``,
    ``control/...``, ``contacts/...``, copied to the host), and under ``meta`` (a JSON string) the case, the
    pair-list capacity (the restore needs the same), the simulated time, the box and ``meta``. Uncompressed
    (about 0.6 GB at N = 1e6), written to ``path.tmp`` and renamed, so a bed cut short is never found."""
    wp.synchronize_device(solver.device)
    arrays = {k: a.numpy().copy() for k, a in solver.persistent_arrays(state).items()}
    walls = solver.model.walls
    info = {
        "format": BED_FORMAT,
        **meta,
        "capacity": int(solver.pairs.capacity),
        "time": float(state.time),
        "wall_points": [list(map(float, w.point)) for w in walls],
        "saved_by": code_record(),
        "saved_with_warp": wp.__version__,
        "saved_on": wp.get_device(solver.device).name,
    }
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez(tmp, meta=np.array(json.dumps(info)), **arrays)
    os.replace(tmp, path)
    print(f"bed saved: {path} ({os.path.getsize(path) / 1e6:.1f} MB, {len(arrays)} arrays)", flush=True)


def read_bed_file(path: str) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and the metadata of a bed written by :func:`save_bed_file`."""
    with np.load(path, allow_pickle=False) as z:
        info = json.loads(str(z["meta"]))
        arrays = {k: z[k] for k in z.files if k != "meta"}
    if info.get("format") != BED_FORMAT:
        raise SystemExit(f"{path}: bed format {info.get('format')!r}, expected {BED_FORMAT}")
    return arrays, info


def restore_bed(arrays: dict[str, np.ndarray], info: dict, model, state, solver) -> None:
    """Put a bed's arrays into a freshly built case (same shape, N and capacity), as a checkpoint resume does."""
    pts = [list(map(float, w.point)) for w in model.walls]
    if not np.allclose(pts, info["wall_points"], rtol=1e-6, atol=1e-9):
        raise SystemExit("the bed's box differs from the one built here")

    def group(prefix: str) -> dict[str, np.ndarray]:
        return {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}

    state.load_state_dict(group("state/"))
    solver.control.load_state_dict(group("control/"))
    solver.contact_set.load_state_dict(group("contacts/"))
    state.time = float(info["time"])
    wp.synchronize_device(solver.device)


_CODE_LABEL = [None]


def code_record() -> dict:
    """Which sqwarp source is running: the files of the package and of its kernels, a digest of every sqwarp module
    loaded so far (name and source), and ``--code-label``."""
    import sqwarp.kernels.contact_step as cs

    import sqwarp

    h = hashlib.sha256()
    mods = {}
    for name in sorted(m for m in sys.modules if m == "sqwarp" or m.startswith("sqwarp.")):
        f = getattr(sys.modules[name], "__file__", None)
        if f and os.path.isfile(f):
            with open(f, "rb") as fh:
                data = fh.read()
            h.update(name.encode() + b"\0" + hashlib.sha256(data).digest())
            mods[name] = hashlib.sha256(data).hexdigest()[:12]
    return {
        "label": _CODE_LABEL[0],
        "sqwarp_file": os.path.abspath(sqwarp.__file__),
        "kernels_file": os.path.abspath(cs.__file__),
        "modules_digest": h.hexdigest()[:16],
        "module_sha256": mods,
    }


# --compare variants of the contact stage, each what it changes from the default: the separating-axis cull, the
# compacted stage, its deferred fallback, the CUDA block size and register cap of its solve kernels ("nocap": the
# compiler's register choice, the default of sessions 8-9; "nodefer": fallback inline, 256-thread blocks, no cap,
# session 7's stage but for the reload of the pair's data after the solves; "neither": the fused kernel without
# the cull, session 6's stage)
_DEFAULT_STAGE = {"cull": True, "compact": True, "defer": True, "block_dim": ACTIVE_BLOCK_DIM, "max_registers": "auto"}
VARIANTS = {
    "default": {},
    "nocull": {"cull": False},
    "nocompact": {"compact": False},
    "neither": {"cull": False, "compact": False},
    "nodefer": {"defer": False, "block_dim": 256, "max_registers": None},
    "nocap": {"max_registers": None},
    "b256": {"block_dim": 256},
    "b64": {"block_dim": 64},
    "r128": {"max_registers": 128},
    "r96": {"max_registers": 96},
}


def time_steps(
    tag: str, model, state, solver, steps: int, mem0: int | None, profile_steps: int, lean: bool = False
) -> dict:
    """Time ``steps`` steps of a built (and settled) case after a warm-up block; the result fields that describe
    the timed steps (``mem0``: the mempool's use before the case was built, or None; ``lean``: without the
    diagnostics after the timing, iterations per contact, culled share and memory by part)."""
    n = model.particle_count
    device = solver.device
    dev = wp.get_device(device)
    solver.simulate(state, solver.check_interval)  # warm-up block
    wp.synchronize_device(device)
    st0 = solver.contacts.stats.numpy().copy()
    rb0 = int(solver.pairs.rebuild_count.numpy()[0])
    grows0, rollbacks0 = solver.diagnostics.pair_list_grows, solver.diagnostics.rollbacks
    t0 = time.perf_counter()
    solver.simulate(state, steps)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t0
    status = solver.contacts.status.numpy()
    count = int(min(solver.pairs.pair_count.numpy()[0], solver.pairs.capacity))
    contact = status[:count] == 1
    # device memory held by this case: the mempool's current use after the timed steps minus its use before the
    # case was built (everything is pre-allocated, so this is the steady footprint; the pool's high-water mark is
    # process-wide and would include earlier cases and the baseline). Taken before the diagnostic geometry below,
    # which allocates 94 B per list slot for its output (counted in session 10's GPU figures by mistake)
    mem = None
    if mem0 is not None:
        wp.synchronize_device(device)
        mem = int(wp.get_mempool_used_mem_current(dev)) - mem0
    # iterations per pair from the full narrow-phase output (the fused kernel does not store them); evaluated
    # after the timing and without changing the run
    if lean:
        iters = flags = None
    else:
        geo = solver.contact_geometry(state)
        iters, flags = geo.iterations_numpy()[:count], geo.flags_numpy()[:count]
        del geo
    st1 = solver.contacts.stats.numpy()
    solves = max(1, int(contact.sum()) * steps)
    parts = None if lean else solver.memory_report(state)
    prof = profile(solver, state, profile_steps) if profile_steps and dev.is_cuda else None
    return {
        "case": tag,
        "device": str(device),
        "device_name": dev.name,
        "warp_version": wp.__version__,
        "precision": "float32",
        "narrowphase_precision": solver.precision,
        "N": n,
        "steps": steps,
        "wall_time_s": wall,
        "steps_per_s": steps / wall,
        "particle_steps_per_s": n * steps / wall,
        "contacts_per_particle": 2.0 * float(contact.sum()) / n,
        "candidate_pairs_per_particle": count / n,
        "mean_newton_iterations_per_contact": (
            None if iters is None else float(iters[contact].mean()) if contact.any() else 0.0
        ),
        "fallback_rate": float(st1[1] - st0[1]) / solves,
        "failure_rate": float(st1[0] - st0[0]) / solves,
        "pair_list_rebuilds": int(solver.pairs.rebuild_count.numpy()[0]) - rb0,
        # host-side list growths and block reruns in the timed steps (each re-captures the block's graph)
        "pair_list_grows": solver.diagnostics.pair_list_grows - grows0,
        "rollbacks": solver.diagnostics.rollbacks - rollbacks0,
        "device_memory_bytes_per_particle": (mem / n) if mem else None,
        "array_bytes_per_particle_by_part": {k: v / n for k, v in parts.items()} if parts else None,
        "graph_capture": bool(solver.use_graph),
        "contact_path": "fused" if solver.fused else "two-kernel",
        "deterministic": solver.deterministic,
        "pair_filter": solver.pair_filter,
        "contact_geometry": solver.geometry_mode,
        "closed_form_spheres": solver.closed_form_spheres,
        "curvature_radius_update": model.material.curvature_radius_update,
        "common_normal_unconverged_rate": float(st1[2] - st0[2]) / solves,
        "separating_axis_cull": solver.settings.separating_axis_cull,
        "compacted_contact_stage": solver.compact,
        "deferred_fallback": solver.compact and solver.defer_fallback,
        "contact_block_dim": solver.contact_block_dim if solver.compact else None,
        "contact_max_registers": solver.contact_max_registers if solver.compact else None,
        # share of the stored pairs the cull proved apart without a solve, in one evaluation after the timing
        "culled_fraction_of_pairs": (
            None if flags is None else float(np.mean((flags & FLAG_CULLED) != 0)) if count else 0.0
        ),
        "pair_list_capacity_per_particle": solver.pairs.capacity / n,
        "profile": prof,
        "host": platform.node(),
        "sqwarp_source": code_record(),
    }


def profile(solver, state, steps: int) -> dict:
    """GPU time per step of each kernel, memcpy and memset over ``steps`` uncaptured steps (Warp's activity
    timing: CUDA events around each launch; a graph replay would be one opaque activity). Returns
    ``{"steps", "gpu_us_per_step", "activities": {name: {"us_per_step", "launches_per_step", "fraction"}}}``,
    most expensive first. The steps advance ``state`` (taken after the timed steps, so the figures are not
    affected); uncaptured steps also pay host launch costs that the graph removes, so ``gpu_us_per_step`` sums GPU
    activity only and is comparable with the captured step's wall time."""
    use_graph = solver.use_graph
    solver.use_graph = False
    wp.synchronize_device(solver.device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN | wp.TIMING_MEMCPY | wp.TIMING_MEMSET)
    try:
        solver.simulate(state, steps)
    finally:
        results = wp.timing_end()
        solver.use_graph = use_graph
    agg: dict[str, list[float]] = {}
    for r in results:
        a = agg.setdefault(r.name, [0.0, 0])
        a[0] += r.elapsed
        a[1] += 1
    total_ms = sum(a[0] for a in agg.values())
    acts = {
        name: {
            "us_per_step": 1e3 * ms / steps,
            "launches_per_step": cnt / steps,
            "fraction": ms / total_ms if total_ms else 0.0,
        }
        for name, (ms, cnt) in sorted(agg.items(), key=lambda kv: -kv[1][0])
    }
    return {"steps": steps, "gpu_us_per_step": 1e3 * total_ms / steps, "activities": acts}


def time_example_dem(path: str | None, device: str, frames: int = 60) -> dict:
    """Particle-steps/s of Warp's own ``example_dem.py`` (65,536 spheres, linear contact, graph-captured
    64-substep frames) on ``device``, timed after warm-up with synchronisation: the baseline beside every figure.
    ``path`` is the example file (the GPU staging drops Warp's examples, so it is carried separately)."""
    import importlib.util

    if path is None:
        import warp.examples.core.example_dem as mod
    else:
        spec = importlib.util.spec_from_file_location("example_dem", path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    with wp.ScopedDevice(device):
        ex = mod.Example(stage_path=None)
        from sqwarp._warp import quiet_warp

        quiet_warp()  # no banner or module-load lines, on any Warp version
        for _ in range(5):
            ex.step()
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        for _ in range(frames):
            ex.step()
        wp.synchronize_device(device)
        wall = time.perf_counter() - t0
    n = len(ex.x)
    steps = frames * ex.sim_substeps
    return {
        "case": "warp example_dem",
        "device_name": wp.get_device(device).name,
        "warp_version": wp.__version__,
        "N": n,
        "steps": steps,
        "wall_time_s": wall,
        "particle_steps_per_s": n * steps / wall,
    }


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda:0" if wp.is_cuda_available() else "cpu")
    ap.add_argument("--n", type=int, nargs="+", default=[1000])
    ap.add_argument("--shapes", nargs="+", default=["A1-B2", "A1-B5"])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--settle-steps", type=int, default=6000)
    ap.add_argument("--snapshot", choices=("device", "host"), default="device", help="rollback copies' location")
    ap.add_argument("--deterministic", action="store_true", help="bitwise repeatable GPU mode (its cost)")
    ap.add_argument("--two-kernel", action="store_true", help="narrow phase and contact law as two kernels")
    ap.add_argument("--precision", choices=("float32", "float64"), default="float32", help="narrow-phase solve")
    ap.add_argument("--skin-factor", type=float, default=0.2, help="pair-list skin / bounding radius")
    ap.add_argument("--pair-filter", choices=("auto", "sphere", "box"), default="auto", help="pair-list filter")
    ap.add_argument(
        "--conservative",
        action="store_true",
        help="common-normal contact geometry with the contact radius kept from the onset (its cost)",
    )
    ap.add_argument(
        "--iterative-spheres",
        action="store_true",
        help="spheres through the deepest-point iterations instead of the closed form (its gain)",
    )
    ap.add_argument("--no-cull", action="store_true", help="without the narrow phase's separating-axis cull (its gain)")
    ap.add_argument("--no-compact", action="store_true", help="the fused contact kernel without compaction")
    ap.add_argument(
        "--compare",
        nargs="+",
        default=[],
        choices=sorted(VARIANTS),
        help="also time these variants on the same settled bed, one after the other (JSON *_samebed_<variant>)",
    )
    ap.add_argument(
        "--profile", type=int, default=0, metavar="STEPS", help="also time each kernel over STEPS uncaptured steps"
    )
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument(
        "--save-bed",
        metavar="PATH",
        help="after settling, write the bed (state, walls, contact state) to this .npz; {case} and {n} are "
        "replaced by the shape and N (needed when there are several cases); --steps 0: only save it",
    )
    ap.add_argument(
        "--load-bed",
        nargs="+",
        metavar="PATH",
        help="no building or settling: continue from these beds (each its own case: shape, N, skin, pair filter "
        "and contact path from the bed; --n and --shapes ignored)",
    )
    ap.add_argument("--tag", default="", help="name of this run, in the JSON file name and record (e.g. new_r1)")
    ap.add_argument("--code-label", default=None, help="which code this is (e.g. a commit), recorded in the JSON")
    ap.add_argument("--lean", action="store_true", help="no diagnostics after the timing (iterations, memory parts)")
    ap.add_argument(
        "--baseline",
        nargs="?",
        const="",
        default=None,
        help="also time Warp's example_dem.py (optionally the path of the file)",
    )
    args = ap.parse_args()
    if args.tag and not re.fullmatch(r"[A-Za-z0-9_.-]+", args.tag):
        ap.error("--tag: letters, digits, '_', '-', '.' only")
    cases = [(n, tag) for n in args.n for tag in args.shapes]
    if args.load_bed:
        cases = [(None, None)] * len(args.load_bed)
        if args.save_bed:
            ap.error("--save-bed with --load-bed")
    elif args.save_bed and len(cases) > 1 and not ("{case}" in args.save_bed and "{n}" in args.save_bed):
        ap.error("--save-bed for several cases needs {case} and {n} in the path")
    _CODE_LABEL[0] = args.code_label
    from sqwarp._warp import quiet_warp

    quiet_warp()  # no banner or module-load lines, on any Warp version
    wp.init()
    os.makedirs(args.out, exist_ok=True)
    rows = []
    base = None
    if args.baseline is not None:
        base = time_example_dem(args.baseline or None, args.device)
        print(
            f"{base['device_name']:>24s} example_dem N={base['N']}  {base['particle_steps_per_s']:.3e} particle-steps/s"
        )
        with open(os.path.join(args.out, f"example_dem_{base['device_name'].replace(' ', '_')}.json"), "w") as fh:
            json.dump(base, fh, indent=2)
    for k_case, (n, tag) in enumerate(cases):
        results = run_case(
            tag,
            n,
            args.device,
            args.steps,
            args.settle_steps,
            args.snapshot,
            args.precision,
            not args.two_kernel,
            args.deterministic,
            args.profile,
            args.pair_filter,
            args.skin_factor,
            args.conservative,
            args.iterative_spheres,
            cull=not args.no_cull,
            compact=not args.no_compact,
            compare=tuple(args.compare),
            save_bed=args.save_bed.format(case=tag, n=n) if args.save_bed else None,
            load_bed=args.load_bed[k_case] if args.load_bed else None,
            lean=args.lean,
        )
        suffix = ("_hostsnap" if args.snapshot == "host" else "") + ("_np64" if args.precision == "float64" else "")
        suffix += "" if args.pair_filter == "auto" else f"_{args.pair_filter}"
        suffix += "" if args.skin_factor == 0.2 else f"_skin{args.skin_factor:g}"
        suffix += ("_twokernel" if args.two_kernel else "") + ("_deterministic" if args.deterministic else "")
        suffix += ("_conservative" if args.conservative else "") + ("_iterative" if args.iterative_spheres else "")
        if results:
            tag, n = results[0]["case"], results[0]["N"]
            suffix += "_bed" if args.load_bed else ""
            suffix += f"_{args.tag}" if args.tag else ""
        for k, r in enumerate(results):
            r["tag"] = args.tag or None
            if base is not None:
                r["example_dem_particle_steps_per_s"] = base["particle_steps_per_s"]
                r["ratio_to_example_dem"] = r["particle_steps_per_s"] / base["particle_steps_per_s"]
            rows.append(r)
            tail = suffix + ("" if r["separating_axis_cull"] else "_nocull")
            tail += "" if r["compacted_contact_stage"] or not r["separating_axis_cull"] else "_nocompact"
            tail += f"_samebed_{r['variant']}" if k else ""
            name = f"throughput_{r['device_name'].replace(' ', '_')}_{tag}_N{n}{tail}.json"
            with open(os.path.join(args.out, name), "w") as fh:
                json.dump(r, fh, indent=2)
            print(
                f"{r['device_name']:>24s} {tag:>8s} N={n:>8d}  {r['particle_steps_per_s']:.3e} particle-steps/s  "
                f"{r['steps_per_s']:.1f} steps/s  Z={r['contacts_per_particle']:.2f}  "
                f"iters={_fmt(r['mean_newton_iterations_per_contact'], '.2f')}  fail={r['failure_rate']:.1e}  "
                f"cull={'on' if r['separating_axis_cull'] else 'off'} "
                f"({_fmt(r['culled_fraction_of_pairs'], '.0%')} culled)  "
                f"compact={'on' if r['compacted_contact_stage'] else 'off'}"
                + (f"  same bed: {r['variant']}" if k else "")
                + (f"  [{args.tag}]" if args.tag else ""),
                flush=True,
            )
            if r["profile"]:
                pr = r["profile"]
                print(f"    profile over {pr['steps']} uncaptured steps: {pr['gpu_us_per_step']:.1f} us GPU/step")
                for name, a in list(pr["activities"].items())[:12]:
                    per, frac = a["launches_per_step"], a["fraction"]
                    print(f"    {a['us_per_step']:8.2f} us {per:6.2f}/step {frac:6.1%}  {name}")


if __name__ == "__main__":
    main()
