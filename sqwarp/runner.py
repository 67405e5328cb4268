# SPDX-License-Identifier: Apache-2.0
"""One simulation from a config to a run directory: deposition, gate removal, collapse to rest, series, frames,
checkpoints, metrics and the summary (the Python face of ``sqwarp run``).

Rest criterion: after ``rest.min_time`` the run stops when the kinetic energy (translational + rotational) of
the deposit, the largest connected component of the contact network, falls below ``rest.ke_ratio`` times the
column's initial potential energy. Particles that detached from the front (isolated spheres roll for ever on a
frictional floor without rolling resistance) are not part of the deposit and do not keep the run going. Otherwise
the run ends at ``time.end_time``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sqwarp.config import Config, ConfigError, column_shape, load_config, particle_shapes

SERIES_NAMES = (
    "time",
    "potential_energy",
    "kinetic_energy_translational",
    "kinetic_energy_rotational",
    "dissipated_energy",
    "elastic_energy",
    "wall_work",
    "contact_count",
    "wall_contact_count",
    "coordination_number",
    "mean_normal_force",
    "max_overlap_ratio",
    "newton_failures",
    "newton_fallbacks",
    "deposit_kinetic_energy",
)


class RunAborted(RuntimeError):
    """Raised by the ``abort_after_checkpoints`` testing aid of :func:`run`."""


class RunDirError(ValueError):
    """The output directory exists and is not empty (and neither resume nor overwrite was asked for)."""


@dataclass
class RunResult:
    """What :func:`run` returns: the run directory, the summary dict and the final metrics."""

    out: Path
    summary: dict
    metrics: dict


def default_device() -> str:
    """``cuda:0`` when a CUDA device is present, else ``cpu``."""
    import warp as wp

    wp.config.quiet = True
    wp.init()
    return "cuda:0" if wp.is_cuda_available() else "cpu"


def prepare_out_dir(out: str | Path, *, resume: bool, overwrite: bool) -> Path:
    """Check (and create) the run directory. An existing non-empty directory is an error unless ``resume``
    (continue from its checkpoint) or ``overwrite`` (delete it first)."""
    p = Path(out)
    if p.exists() and any(p.iterdir()):
        if resume:
            if not (p / "checkpoint.h5").exists():
                raise RunDirError(f"--resume: {p} has no checkpoint.h5 to resume from")
            return p
        if not overwrite:
            raise RunDirError(f"output directory {p} exists and is not empty; use --resume or --overwrite")
        shutil.rmtree(p)
    p.mkdir(parents=True, exist_ok=True)
    return p


def _schedule(cfg: Config) -> dict[str, int]:
    dt = cfg.sections["time"]["dt"]
    out = cfg.sections["output"]
    ns = max(1, int(round(out["series_interval"] / dt)))
    ci = cfg.sections["solver"]["check_interval"]
    block = max(d for d in range(1, min(ci, ns) + 1) if ns % d == 0)
    nf = ns * max(1, int(round(out["frame_interval"] / dt / ns)))
    nc = ns * max(1, int(round(out["checkpoint_interval"] / dt / ns)))
    n_end = int(math.ceil(cfg.sections["time"]["end_time"] / dt))
    render = sorted({ns * int(round(t / dt / ns)) for t in out["render_times"]})
    return {"series": ns, "frame": nf, "checkpoint": nc, "block": block, "end": n_end, "render": render}


def _build_collapse(cfg: Config, device: str, x, q, v, w, capacity: int | None = None):
    from sqwarp.scene.column import build_system, material_from_config

    shapes = particle_shapes(cfg) if cfg.particles else [column_shape(cfg)] * len(x)
    return build_system(cfg, shapes, x, q, v, w, device, material=material_from_config(cfg), capacity=capacity)


def _sample(solver, state, model, semi_min: np.ndarray, diag0: tuple[int, int]) -> tuple[dict, np.ndarray, dict]:
    """One /series sample and the current contact pairs (host)."""
    from sqwarp.kernels.integrate import energies
    from sqwarp.metrics import deposit_mask

    e = energies(model, state, solver.deterministic)
    cnt = int(min(solver.pairs.pair_count.numpy()[0], solver.pairs.capacity))
    c = solver.contacts
    status = c.status.numpy()[:cnt]
    touching = status == 1
    pi = solver.pairs.pair_i.numpy()[:cnt][touching]
    pj = solver.pairs.pair_j.numpy()[:cnt][touching]
    fn = c.normal_force.numpy()[:cnt][touching]
    ov = c.overlap.numpy()[:cnt][touching]
    el = float(np.sum(solver.pair_elastic_energy().numpy()[:cnt][touching], dtype=np.float64))
    wall_c = solver.walls.slot_wall.numpy() != 0
    el += float(np.sum(solver.walls.elastic.numpy()[wall_c], dtype=np.float64))
    n = model.particle_count
    K = int(touching.sum())
    pairs = np.stack([pi, pj], axis=1) if K else np.zeros((0, 2), np.int64)
    dep = deposit_mask(n, pairs)
    v = state.v.numpy().astype(np.float64)
    wv = state.w.numpy().astype(np.float64)
    m = model.mass.numpy().astype(np.float64)
    inertia = model.inertia.numpy().astype(np.float64)
    # rotational KE of the deposit: 1/2 w . (R I R^T w) evaluated per particle in the body frame
    from sqwarp.metrics import rotation_matrices

    R = rotation_matrices(state.q.numpy().astype(np.float64))
    wb = np.einsum("nji,nj->ni", R, wv)
    ke_p = 0.5 * m * np.sum(v * v, axis=1) + 0.5 * np.sum(inertia * wb * wb, axis=1)
    d = solver.diagnostics
    sample = {
        "time": state.time,
        "potential_energy": e["potential"],
        "kinetic_energy_translational": e["kinetic_translational"],
        "kinetic_energy_rotational": e["kinetic_rotational"],
        "dissipated_energy": e["dissipated"],
        "elastic_energy": el,
        "wall_work": float(np.sum(solver.walls.work.numpy(), dtype=np.float64)),
        "contact_count": K,
        "wall_contact_count": int(wall_c.sum()),
        "coordination_number": 2.0 * K / max(n, 1),
        "mean_normal_force": float(np.mean(fn)) if K else 0.0,
        "max_overlap_ratio": float(np.max(ov / np.minimum(semi_min[pi], semi_min[pj]))) if K else 0.0,
        "newton_failures": d.narrow_failures - diag0[0],
        "newton_fallbacks": d.narrow_fallbacks - diag0[1],
        "deposit_kinetic_energy": float(np.sum(ke_p[dep])),
    }
    return sample, pairs, {"fn": fn}


def _final_metrics(cfg: Config, model, state, pairs: np.ndarray, E_p0: float, prep_report: dict) -> dict:
    from sqwarp import metrics as M

    x = state.x.numpy().astype(np.float64)
    n = model.particle_count
    out: dict = {"particle_count": n, "deposit_particle_count": int(M.deposit_mask(n, pairs).sum())}
    if cfg.particles:
        return out
    if cfg.sections["run"]["kind"] == "tube":
        # runout radius: the farthest reach of the deposit from the tube axis (support point along the radial
        # direction of each deposit particle)
        Lx, Ly, _ = cfg.sections["domain"]["size"]
        q = state.q.numpy().astype(np.float64)
        semi = model.semi_axes.numpy().astype(np.float64)
        expo = model.exponents.numpy().astype(np.float64)
        dep = M.deposit_mask(n, pairs)
        rel = x[:, :2] - np.array([0.5 * Lx, 0.5 * Ly])
        r = np.linalg.norm(rel, axis=1)
        u = np.zeros_like(x)
        u[:, :2] = rel / np.maximum(r, 1e-300)[:, None]
        ub = np.einsum("nji,nj->ni", M.rotation_matrices(q), u)
        reach = r + M.support_function(ub, semi, expo)
        R0 = 0.5 * cfg.sections["tube"]["diameter"]
        Rf = float(reach[dep].max()) if dep.any() else float("nan")
        out.update({"runout_radius": Rf, "initial_radius": R0, "normalized_runout": (Rf - R0) / R0})
        out["initial_potential_energy"] = E_p0
        return out
    col = cfg.sections["column"]
    out.update(
        M.collapse_metrics(
            x,
            state.q.numpy().astype(np.float64),
            model.semi_axes.numpy().astype(np.float64),
            model.exponents.numpy().astype(np.float64),
            pairs,
            d_eq=cfg.sections["shape"]["d_eq"],
            initial_length=col["length"],
            initial_height=float(prep_report.get("column_top", col["height"])),
            width=cfg.sections["domain"]["size"][1],
            packing_fraction_initial=prep_report.get("packing_fraction"),
        )
    )
    out["initial_potential_energy"] = E_p0
    return out


def run(
    config: str | Path | dict | Config,
    out: str | Path | None = None,
    device: str | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    abort_after_checkpoints: int | None = None,
) -> RunResult:
    """Run one simulation and write its run directory (see ``interfaces.md``: result.h5, summary.json, vtk/,
    checkpoint.h5; rendering is separate, :func:`sqwarp.render.render_run`).

    Args:
        config: a TOML path, TOML text, a dict or a validated :class:`Config`.
        out: run directory; default ``runs/<run.name>``.
        device: Warp device; default ``cuda:0`` when present, else ``cpu``.
        resume: continue from ``out/checkpoint.h5``.
        overwrite: delete an existing ``out`` first.
        progress: show a progress line on stderr.
        abort_after_checkpoints: testing aid: raise :class:`RunAborted` right after this many checkpoints of the
            collapse have been written (as if the process had been killed there).

    Raises:
        ConfigError: invalid configuration (nothing is written).
        RunDirError: ``out`` exists and is not empty.
        SimulationError: the state became non-finite (the last checkpoint is kept).
    """
    cfg = config if isinstance(config, Config) else load_config(config)  # bad input stops here
    outp_req = Path(out) if out is not None else Path("runs") / cfg.sections["run"]["name"]
    if outp_req.exists() and any(outp_req.iterdir()) and not (resume or overwrite):
        raise RunDirError(f"output directory {outp_req} exists and is not empty; use --resume or --overwrite")

    import warp as wp

    import sqwarp
    from sqwarp.io.h5 import ResultWriter, read_checkpoint, write_checkpoint, write_prepared
    from sqwarp.io.vtk import VtkSeries
    from sqwarp.progress import Progress
    from sqwarp.scene.column import GATE, Prepared, deposit

    device = device or default_device()
    wp.config.quiet = True
    wp.init()
    try:
        wp.get_device(device)
    except Exception as exc:  # an unknown device name is bad input too
        raise ConfigError("--device", f"unknown Warp device {device!r}: {exc}") from None
    outp = prepare_out_dir(outp_req, resume=resume, overwrite=overwrite)
    t_wall0 = time.perf_counter()
    bar = Progress(enabled=progress)
    sched = _schedule(cfg)
    dt = cfg.sections["time"]["dt"]
    ck_path = outp / "checkpoint.h5"
    resuming = resume and ck_path.exists()

    # ---- preparation (deposition) or explicit particles
    if resuming:
        arrays, meta = read_checkpoint(ck_path)
        prep_report = meta["prep_report"]
        x = arrays["x"]
        model, state, solver = _build_collapse(
            cfg, device, x, arrays["q"], arrays["v"], arrays["w"], capacity=int(meta["capacity"])
        )
        if "wall_slots" in meta and int(meta["wall_slots"]) != solver.walls.slots:
            solver.walls.set_slots(int(meta["wall_slots"]))  # as many wall-contact slots as the run had grown to
        persistent = solver._persistent_arrays(state)
        names = meta["persistent_names"]
        saved = [arrays.get(name) for name in names]
        if len(names) != len(persistent) or any(
            s is None or s.shape != a.numpy().shape or s.dtype != a.numpy().dtype for a, s in zip(persistent, saved)
        ):
            raise RunDirError(
                f"--resume: {ck_path} was written by another version of sqwarp (its solver arrays do not match this "
                "one's); rerun without --resume, or with --overwrite"
            )
        for a, s in zip(persistent, saved):
            a.assign(s)
        solver._built = True
        solver.diagnostics.narrow_failures = int(meta["narrow_failures"])
        solver.diagnostics.narrow_fallbacks = int(meta["narrow_fallbacks"])
        state.time = float(meta["time"])
        step = int(meta["step"])
        E_p0 = float(meta["E_p0"])
    else:
        if cfg.particles:
            ps = cfg.particles
            x = np.array([p.position for p in ps])
            q = np.array([p.quaternion for p in ps])
            v = np.array([p.velocity for p in ps])
            w = np.array([p.angular_velocity for p in ps])
            prep_report = {"particle_count": len(ps)}
        else:
            prep_path = outp / "prepared.h5"

            def dep_progress(stage, t, t_max, ratio):
                bar.update("deposition", t, t_max, int(t / dt), f"{stage}: KE/PE = {ratio:.1e}")

            src = cfg.sections["column"]["prepared"] if cfg.sections["run"]["kind"] == "column" else ""
            if src:
                # rerun the collapse from a saved prepared column (its shapes must be this config's)
                from sqwarp.io.h5 import read_prepared

                pc = read_prepared(src)
                sh = column_shape(cfg)
                if not np.allclose(pc.semi_axes, [sh.a, sh.b, sh.c]) or not np.allclose(pc.exponents, [sh.m, sh.n]):
                    raise ConfigError("column.prepared", f"{src} holds particles of another shape than [shape]")
                report = json.loads(pc.meta.get("report", "{}")) | {"prepared_from": str(src)}
                prep = Prepared(x=pc.x, q=pc.q, v=pc.v, w=pc.w, report=report)
            else:
                prep = deposit(cfg, device, progress=dep_progress)
            bar.done()
            x, q, v, w = prep.x, prep.q, prep.v, prep.w
            prep_report = prep.report
            sh = column_shape(cfg)
            write_prepared(
                prep_path,
                x,
                q,
                v,
                w,
                np.tile([sh.a, sh.b, sh.c], (len(x), 1)),
                np.tile([sh.m, sh.n], (len(x), 1)),
                {"report": json.dumps(prep_report), "config": cfg.to_toml()},
            )
        model, state, solver = _build_collapse(cfg, device, x, q, v, w)
        step = 0
        state.time = 0.0
        if not cfg.particles:
            col = cfg.sections["column"]
            if cfg.sections["run"]["kind"] == "tube":
                solver.set_wall_velocity(GATE, (0.0, 0.0, cfg.sections["tube"]["lift_speed"]))
            elif col["gate"] == "delete":
                solver.set_wall_active(GATE, False)
            else:
                solver.set_wall_velocity(GATE, (0.0, 0.0, col["gate_speed"]))
        from sqwarp.kernels.integrate import energies

        E_p0 = energies(model, state, solver.deterministic)["potential"]
    solver.check_interval = sched["block"]
    semi = model.semi_axes.numpy()
    semi_min = semi.min(axis=1).astype(np.float64)

    attrs = {
        "sqwarp_version": sqwarp.__version__,
        "warp_version": wp.__version__,
        "device": wp.get_device(device).name,
        "config": cfg.to_toml(),
    }
    writer = ResultWriter(
        outp / "result.h5",
        particles={
            "semi_axes": semi,
            "exponents": model.exponents.numpy(),
            "mass": model.mass.numpy(),
            "inertia": model.inertia.numpy(),
        },
        attrs=attrs,
        series_names=SERIES_NAMES,
        mode="a" if resuming else "w",
    )
    vtk = VtkSeries(outp / "vtk", resume=resuming) if cfg.sections["output"]["vtk"] else None
    if resuming:
        writer.truncate_after(state.time)
        if vtk is not None:
            vtk.truncate_after(state.time)

    from sqwarp import metrics as M

    Lx, _, Lz = cfg.sections["domain"]["size"]
    cell = 2.0 * float(semi_min.min()) * 2.0  # about two particle sizes per velocity-field cell

    def write_frame():
        xs, qs, vs, ws = (a.numpy() for a in (state.x, state.q, state.v, state.w))
        k = writer.frame_count
        writer.append_frame(state.time, xs, qs, vs, ws)
        # long-axis angle histogram of this frame (xz plane, 10-degree bins over [0, 180))
        counts, edges = M.orientation_histogram(M.long_axis_angles(qs.astype(np.float64), semi.astype(np.float64)))
        writer.write_group_arrays(
            "orientation", {f"frame_{k:06d}": counts, "edges_deg": edges}, {f"time_{k:06d}": state.time}
        )
        if step in sched["render"] or k == 0:
            # side-view velocity field (mean speed per x-z cell) at the requested times
            nx = max(4, int(Lx / cell))
            nz = max(4, int(Lz / cell))
            spd, xe, ze = M.velocity_field(
                xs.astype(np.float64), vs.astype(np.float64), bins=(nx, nz), extent=(0.0, Lx, 0.0, Lz)
            )
            writer.write_group_arrays("velocity_field", {f"t_{state.time:.4f}": spd, "x_edges": xe, "z_edges": ze})
        if vtk is not None:
            vtk.write(
                state.time,
                xs,
                qs,
                semi,
                model.exponents.numpy(),
                vs,
                ws,
                meshes=cfg.sections["output"]["vtk_meshes"],
            )

    n_ck = [0]

    def checkpoint():
        names = [f"p{k}" for k in range(len(solver._persistent_arrays(state)))]
        arrays = {nm: a.numpy() for nm, a in zip(names, solver._persistent_arrays(state))}
        arrays.update({"x": state.x.numpy(), "q": state.q.numpy(), "v": state.v.numpy(), "w": state.w.numpy()})
        meta = {
            "time": state.time,
            "step": step,
            "capacity": solver.pairs.capacity,
            "wall_slots": solver.walls.slots,
            "persistent_names": names,
            "narrow_failures": solver.diagnostics.narrow_failures,
            "narrow_fallbacks": solver.diagnostics.narrow_fallbacks,
            "E_p0": E_p0,
            "prep_report": prep_report,
        }
        write_checkpoint(ck_path, arrays, meta)
        n_ck[0] += 1
        if abort_after_checkpoints is not None and n_ck[0] >= abort_after_checkpoints:
            writer.close()
            raise RunAborted(f"aborted after {n_ck[0]} checkpoints at t = {state.time:.6g} s")

    diag0 = (solver.diagnostics.narrow_failures, solver.diagnostics.narrow_fallbacks)
    if not resuming:
        solver.evaluate_contacts(state)
        s, pairs, _ = _sample(solver, state, model, semi_min, diag0)
        writer.append_series(s)
        write_frame()
        checkpoint()
    rest = cfg.sections["rest"]
    stopped = "end_time"
    pairs = np.zeros((0, 2), np.int64)
    t_end = sched["end"] * dt
    step0, t_loop0, t_solver = step, time.perf_counter(), 0.0
    while step < sched["end"]:
        n = min(sched["series"], sched["end"] - step)
        t0 = time.perf_counter()
        solver.simulate(state, n)  # returns after its last host check, i.e. synchronised
        t_solver += time.perf_counter() - t0
        step += n
        state.time = step * dt  # exact multiple of dt (the solver accumulates in floating point)
        diag = (solver.diagnostics.narrow_failures, solver.diagnostics.narrow_fallbacks)
        s, pairs, _ = _sample(solver, state, model, semi_min, diag0)
        diag0 = diag
        writer.append_series(s)
        if step % sched["frame"] == 0 or step in sched["render"]:
            write_frame()
        bar.update(
            "collapse" if not cfg.particles else "run",
            state.time,
            t_end,
            step,
            f"Z = {s['coordination_number']:.2f}",
        )
        if step % sched["checkpoint"] == 0:
            checkpoint()
        if (
            not cfg.particles
            and state.time >= rest["min_time"]
            and s["deposit_kinetic_energy"] < rest["ke_ratio"] * max(E_p0, 1e-300)
        ):
            stopped = "rest"
            break
    bar.done()
    t_loop = time.perf_counter() - t_loop0
    if step % sched["frame"] != 0:
        write_frame()
    checkpoint()
    metrics = _final_metrics(cfg, model, state, pairs, E_p0, prep_report)
    writer.write_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))})
    writer.close()
    summary = {
        "metrics": metrics,
        "stop_reason": stopped,
        "run": {
            "sqwarp_version": sqwarp.__version__,
            "warp_version": wp.__version__,
            "device": wp.get_device(device).name,
            "wall_time_s": time.perf_counter() - t_wall0,
            "collapse_wall_time_s": t_loop,
            # steps/s of the collapse (or run) phase: with output and checks, and of the solver alone
            "collapse_steps_per_s": (step - step0) / t_loop if t_loop > 0 else None,
            "solver_steps_per_s": (step - step0) / t_solver if t_solver > 0 else None,
            "steps": step,
            "simulated_time_s": state.time,
            "particle_count": model.particle_count,
            "narrow_failures": solver.diagnostics.narrow_failures,
            "narrow_fallbacks": solver.diagnostics.narrow_fallbacks,
            "pair_list_rollbacks": solver.diagnostics.rollbacks,
            "resumed": bool(resuming),
        },
        "preparation": prep_report,
        "config": cfg.to_dict(),
    }
    tmp = outp / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=float))
    os.replace(tmp, outp / "summary.json")
    return RunResult(out=outp, summary=summary, metrics=metrics)
