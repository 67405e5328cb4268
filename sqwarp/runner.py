# SPDX-License-Identifier: Apache-2.0
"""One simulation from a config to a run directory: deposition, gate removal, collapse to rest, series, frames,
checkpoints, metrics and the summary (the Python face of ``sqwarp run``).

Rest criterion: after ``rest.min_time`` the run stops when the kinetic energy (translational + rotational) of
the deposit, the largest connected component of the contact network, falls below ``rest.ke_ratio`` times the
column's initial potential energy. Particles that detached from the front (isolated spheres roll for ever on a
frictional floor without rolling resistance) are not part of the deposit and do not keep the run going. Otherwise
the run ends at ``time.end_time``.

Resume (``resume=True``, ``sqwarp run --resume``) is exact: a run directory is in one of the states of
:func:`run_state`; a finished run (``summary.json``) is returned as it is, untouched; a partial run (a checkpoint, no
summary) continues from its last checkpoint and ends bitwise in the state of the uninterrupted run (CPU, or CUDA in
deterministic mode); a missing or empty directory, or one without a checkpoint, is an error, and so is a config that
differs from the run's own (:class:`ConfigMismatchError`, raised before anything is written).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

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
    "front",
)


class RunAborted(RuntimeError):
    """Raised by the ``abort_after_checkpoints`` testing aid of :func:`run`."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (what ``kill``, ``timeout`` and batch schedulers send) turned into an exception by
    :func:`raise_on_sigterm`, so a run or a study stops the way it does on Ctrl-C."""


def raise_on_sigterm(signum: int, frame: Any) -> None:
    """SIGTERM handler: raise :class:`Terminated` (``sqwarp run``, ``sqwarp study`` and its workers install it;
    inside the deposition and the collapse loop :class:`_DeferredInterrupt` takes over)."""
    raise Terminated


def exit_status(exc: BaseException) -> int:
    """The exit status of a process stopped by ``exc``: 143 (128 + SIGTERM) for a SIGTERM, else 130 (128 +
    SIGINT), as a shell reports a process killed by that signal."""
    import signal

    sig = exc.signum if isinstance(exc, RunInterrupted) else (signal.SIGTERM if isinstance(exc, Terminated) else None)
    return 128 + int(sig or signal.SIGINT)


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) or SIGTERM stopped :func:`run` (a :class:`KeyboardInterrupt`, so code that catches that
    still does).

    Attributes:
        out: the run directory.
        phase: ``"deposition"`` or ``"collapse"``: where the run stopped.
        time: the simulated time of the checkpoint written at the end of the last completed block or settling
            chunk [s] (resumable, exactly; in deposition, the time of the running settling stage); None: stopped
            before the first checkpoint (while the particles were generated: nothing to resume, the run must be
            started again, with ``overwrite``).
        stage: the deposition stage (1-3) the checkpoint is in (None in the collapse).
        signum: the signal that stopped the run (``signal.SIGINT`` or ``signal.SIGTERM``).
    """

    def __init__(
        self,
        out: str | Path,
        phase: str,
        time: float | None = None,
        stage: int | None = None,
        signum: int | None = None,
    ) -> None:
        import signal

        self.out, self.phase, self.time, self.stage = Path(out), phase, time, stage
        self.signum = int(signum if signum is not None else signal.SIGINT)
        if time is None:
            super().__init__(f"interrupted during {phase}, before the first checkpoint ({self.out})")
        elif stage is not None:
            super().__init__(
                f"interrupted in deposition stage {stage}/3 at t = {time:.6g} s; checkpoint written ({self.out})"
            )
        else:
            super().__init__(f"interrupted at t = {time:.6g} s; checkpoint written ({self.out})")


class _DeferredInterrupt:
    """Context of the deposition and the collapse loop of :func:`run`: a first Ctrl-C (SIGINT) or SIGTERM only
    sets ``requested`` (and ``signum``), and the run writes a checkpoint at the end of the current block (settling
    chunk in deposition) and raises :class:`RunInterrupted`, so the checkpoint holds a consistent state; a second
    one raises :class:`KeyboardInterrupt` (:class:`Terminated` for SIGTERM) at once (the previous checkpoint stays).
    Active only in the main thread, for SIGINT where it has Python's default handler and for SIGTERM where it has
    the default action or :func:`raise_on_sigterm` (the handlers are restored on exit); elsewhere ``requested``
    stays False and the signals behave as they did before."""

    def __init__(self) -> None:
        self.requested = False
        self.signum: int | None = None
        self._prev: dict[int, Any] = {}

    def __enter__(self) -> _DeferredInterrupt:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                self._prev[signal.SIGINT] = signal.signal(signal.SIGINT, self._handle)
            if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, raise_on_sigterm):
                self._prev[signal.SIGTERM] = signal.signal(signal.SIGTERM, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        import signal
        import sys

        if self.requested:
            self.__exit__()
            self.signum = signum
            raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt
        self.requested, self.signum = True, signum
        what = "SIGTERM" if signum == signal.SIGTERM else "interrupt"
        sys.stderr.write(
            f"\nsqwarp: {what}: stopping at the end of the current block to write a checkpoint "
            "(Ctrl-C again to stop at once)\n"
        )
        sys.stderr.flush()

    def __exit__(self, *exc) -> None:
        import signal

        for sig, prev in self._prev.items():
            signal.signal(sig, prev)
        self._prev = {}


class RunDirError(ValueError):
    """The run directory cannot be used as asked: it exists and is not empty (and neither resume nor overwrite was
    asked for), there is nothing to resume in it, or resume and overwrite were both asked for."""


class ConfigMismatchError(RunDirError):
    """``--resume`` with a config that differs from the run's own (compared resolved, defaults filled in).

    Attributes:
        source: the file the run's own config was read from (checkpoint.h5, summary.json or result.h5).
        differences: ``(dotted key, run's value, given value)`` for every key that differs (None: not set).
    """

    def __init__(self, source: Path, differences: list[tuple[str, Any, Any]]) -> None:
        self.source = Path(source)
        self.differences = list(differences)
        diff = "; ".join(f"{k}: {_fmt_value(a)} (run) != {_fmt_value(b)} (given)" for k, a, b in self.differences)
        super().__init__(f"--resume: the config differs from the run's own ({self.source}) in {diff}")


@dataclass
class RunResult:
    """What :func:`run` returns: the run directory, the summary dict and the final metrics.
    ``already_finished``: the run directory was finished already (resume of a finished run; nothing was run or
    written, ``summary`` is the existing ``summary.json``)."""

    out: Path
    summary: dict
    metrics: dict
    already_finished: bool = False


def default_device() -> str:
    """``cuda:0`` when a CUDA device is present, else ``cpu``."""
    import warp as wp

    from sqwarp._warp import quiet_warp

    quiet_warp()
    wp.init()
    return "cuda:0" if wp.is_cuda_available() else "cpu"


#: The states of a run directory (:func:`run_state`).
RUN_STATES = ("missing", "finished", "partial", "incomplete")


def run_state(out: str | Path) -> str:
    """The state of a run directory, one of :data:`RUN_STATES`:

    - ``"missing"``: no such directory, or an empty one (nothing to resume);
    - ``"finished"``: it has ``summary.json`` (written atomically as the very last step of a run);
    - ``"partial"``: it has ``checkpoint.h5`` but no summary (killed or failed during deposition or the collapse;
      resumable);
    - ``"incomplete"``: anything else that is not empty (e.g. killed while the particles were generated, before
      the first checkpoint; not resumable).
    """
    p = Path(out)
    if not p.exists() or (p.is_dir() and not any(p.iterdir())):
        return "missing"
    if (p / "summary.json").is_file():
        return "finished"
    if (p / "checkpoint.h5").is_file():
        return "partial"
    return "incomplete"


def checkpoint_position(out: str | Path) -> str | None:
    """Where a partial run's checkpoint stands, e.g. ``"t = 0.25 s"`` (collapse) or ``"deposition stage 2/3,
    t = 0.1 s"`` (the stage's own time); None when the run directory has no readable checkpoint."""
    ck = Path(out) / "checkpoint.h5"
    if not ck.is_file():
        return None
    try:
        from sqwarp.io.h5 import read_checkpoint_meta

        meta = read_checkpoint_meta(ck)
        if meta.get("phase") == "deposition":
            t = float(meta["time"]) - float(meta.get("stage_t0", 0.0))
            return f"deposition stage {int(meta['stage']) + 1}/3, t = {t:.4g} s"
        return f"t = {float(meta['time']):.4g} s"
    except Exception:
        return None


_RESUME = "--resume (resume=True from Python)"
_OVERWRITE = "--overwrite (overwrite=True from Python)"


def _check_out_dir(p: Path, *, resume: bool, overwrite: bool) -> str:
    """Raise :class:`RunDirError` if ``p`` cannot be used as asked; return its :func:`run_state`. The messages name
    the command line's flags and :func:`run`'s arguments, so they read right from either."""
    if resume and overwrite:
        raise RunDirError(
            f"{_RESUME} and {_OVERWRITE} exclude each other: resume continues the run in the directory, "
            "overwrite deletes it"
        )
    state = run_state(p)
    if resume:
        if state == "missing":
            what = "is empty" if p.exists() else "does not exist"
            raise RunDirError(f"resume: nothing to resume: {p} {what}; run without {_RESUME} to start the run")
        if state == "incomplete":
            raise RunDirError(
                f"resume: {p} has no checkpoint.h5 to resume from (the run stopped before its first checkpoint, "
                f"e.g. while its particles were generated); rerun with {_OVERWRITE}"
            )
    elif state != "missing" and not overwrite:
        raise RunDirError(
            f"output directory {p} exists and is not empty; continue it with {_RESUME}, replace it with "
            f"{_OVERWRITE}, or choose another output directory"
        )
    return state


def prepare_out_dir(out: str | Path, *, resume: bool, overwrite: bool) -> Path:
    """Check (and create) the run directory. An existing non-empty directory is an error unless ``resume``
    (continue from its checkpoint) or ``overwrite`` (delete it first); ``resume`` needs a directory with a
    checkpoint (:func:`run_state` ``"partial"`` or ``"finished"``); ``resume`` with ``overwrite`` is an error.

    Raises:
        RunDirError: as above.
    """
    p = Path(out)
    state = _check_out_dir(p, resume=resume, overwrite=overwrite)
    if resume:
        return p
    if state != "missing":
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    p.mkdir(parents=True, exist_ok=True)
    return p


# ---------------------------------------------------------------------------------------- the run's own config
def _fmt_value(v: Any) -> str:
    if v is None:
        return "(not set)"
    return json.dumps(v) if isinstance(v, str) else repr(v)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts (and lists of dicts, e.g. ``particles``) as ``{dotted key: value}``; tuples as lists."""
    if isinstance(d, Mapping):
        items = [(str(k), v) for k, v in d.items()]
    elif isinstance(d, (list, tuple)) and d and all(isinstance(v, Mapping) for v in d):
        items = [(str(i), v) for i, v in enumerate(d)]
    else:
        return {prefix: list(d) if isinstance(d, tuple) else d}
    out: dict[str, Any] = {}
    for k, v in items:
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else k))
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, bool) or isinstance(b, bool):  # True == 1 in Python, not in a config
        return type(a) is type(b) and a == b
    return a == b


def config_differences(a: Config | Mapping[str, Any], b: Config | Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
    """The keys in which two resolved configs differ.

    Args:
        a, b: a :class:`Config` (compared as ``Config.to_dict()``, defaults filled in) or a resolved config dict
            as ``Config.to_dict()`` or :func:`stored_config` gives (a raw, partial dict is not resolved here:
            pass ``load_config(d)`` for that).

    Returns:
        ``[(dotted key, value in a, value in b), ...]`` in the order of ``a``'s keys (then ``b``'s extra ones);
        None stands for a key that is not set on that side. Explicit particles appear as ``particles.<i>.<key>``;
        numbers compare by value (1 == 1.0), NaN equals NaN. Empty when the configs are the same.
    """
    fa = _flatten(a.to_dict() if isinstance(a, Config) else a)
    fb = _flatten(b.to_dict() if isinstance(b, Config) else b)
    keys = dict.fromkeys([*fa, *fb])
    return [(k, fa.get(k), fb.get(k)) for k in keys if not _same(fa.get(k), fb.get(k))]


def _stored_config_source(out: Path) -> tuple[dict | None, Path | None]:
    """The run's own resolved config and the file it came from (see :func:`stored_config`)."""
    from sqwarp.io.h5 import open_result, read_checkpoint_meta

    ck, sj, rh = out / "checkpoint.h5", out / "summary.json", out / "result.h5"
    if ck.is_file():
        try:
            meta = read_checkpoint_meta(ck)
        except (OSError, ValueError) as exc:  # written atomically, so not by sqwarp (or damaged since)
            raise RunDirError(f"{ck} cannot be read as a checkpoint: {exc}") from None
        if meta.get("config"):
            return tomllib.loads(meta["config"]), ck
    if sj.is_file():
        s = json.loads(sj.read_text())
        if isinstance(s.get("config"), dict):
            return s["config"], sj
    if rh.is_file():
        try:
            with open_result(rh) as f:
                text = f.attrs.get("config")
        except OSError:  # unreadable (e.g. killed while it was created): no config to tell
            return None, None
        if text:
            return tomllib.loads(text.decode() if isinstance(text, bytes) else str(text)), rh
    return None, None


def _resolved(d: dict) -> dict:
    """A stored config resolved again by this version's schema, so that a key added since (with its default)
    does not count as a difference; as stored where it no longer validates (a key removed since, a prepared
    file moved away), so that the difference shows."""
    try:
        return load_config(d).to_dict()
    except ConfigError:
        return d


def stored_config(out: str | Path) -> dict | None:
    """The resolved config of the run in directory ``out`` (a dict as ``Config.to_dict()`` gives), or None when it
    has none. Read from the checkpoint meta (``"config"``, resolved TOML), else from ``summary.json["config"]``
    (a finished run), else from the ``config`` attribute of ``result.h5`` (checkpoints of older versions); keys
    this version added take their defaults.

    Raises:
        RunDirError: ``out/checkpoint.h5`` exists but cannot be read as a checkpoint.
    """
    own = _stored_config_source(Path(out))[0]
    return None if own is None else _resolved(own)


def _check_resume(cfg: Config, out: Path, *, resume: bool, overwrite: bool) -> RunResult | None:
    """Before anything is written: refuse a directory that cannot be used as asked (:class:`RunDirError`) and, on
    resume, a config that differs from the run's own (:class:`ConfigMismatchError`). Returns the existing result
    of a finished run that is resumed (left untouched), else None."""
    state = _check_out_dir(out, resume=resume, overwrite=overwrite)
    if not resume:
        return None
    own, source = _stored_config_source(out)
    if own is not None:
        diffs = config_differences(_resolved(own), cfg)
        if diffs:
            raise ConfigMismatchError(source, diffs)
    if state != "finished":
        return None
    summary = json.loads((out / "summary.json").read_text())
    return RunResult(out=out, summary=summary, metrics=summary.get("metrics", {}), already_finished=True)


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
    from sqwarp.quat import rotation_matrices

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


def _current_walls(solver) -> list:
    """The model's walls with their current positions and on/off state (the control's device arrays, which moving
    walls and the gate removal change), for :func:`sqwarp.io.vtk.wall_surfaces`."""
    from dataclasses import replace

    walls = solver.model.walls
    if not walls:
        return []
    pts, act = solver.control.point.numpy(), solver.control.active.numpy()
    return [replace(w, point=tuple(map(float, p)), active=bool(a)) for w, p, a in zip(walls, pts, act)]


def _final_metrics(cfg: Config, model, state, pairs: np.ndarray, E_p0: float, prep_report: dict) -> dict:
    from sqwarp import metrics as M

    x = state.x.numpy().astype(np.float64)
    n = model.particle_count
    out: dict = {"particle_count": n, "deposit_particle_count": int(M.deposit_mask(n, pairs).sum())}
    if cfg.particles:
        return out
    if cfg.sections["run"]["kind"] == "tube":
        # runout radius: the farthest reach of the deposit from the tube axis
        Lx, Ly, _ = cfg.sections["domain"]["size"]
        Rf = M.runout_radius(
            x,
            state.q.numpy().astype(np.float64),
            model.semi_axes.numpy().astype(np.float64),
            model.exponents.numpy().astype(np.float64),
            M.deposit_mask(n, pairs),
            (0.5 * Lx, 0.5 * Ly),
        )
        R0 = 0.5 * cfg.sections["tube"]["diameter"]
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
            domain_length=cfg.sections["domain"]["size"][0],
        )
    )
    out["initial_potential_energy"] = E_p0
    return out


def energy_metrics(series: Mapping[str, Sequence[float]], E_p0: float, stop_time: float) -> dict[str, float]:
    """Energy characteristics of a run from its /series samples (see ``docs/metrics.md``).

    Args:
        series: ``{name: samples}`` with at least ``time`` [s] and the energies [J] ``potential_energy``,
            ``kinetic_energy_translational``, ``kinetic_energy_rotational``, ``dissipated_energy``,
            ``elastic_energy``, ``wall_work``; the first sample is t = 0.
        E_p0: the initial potential energy of the column [J] (the normalisation; NaN ratios if not positive).
        stop_time: the simulated time at which the run stopped [s].

    Returns:
        ``energy_balance_error`` (max |E(t) - E(0)| / E_p0, E = E_p + E_k,t + E_k,r + E_d + E_el - W_wall),
        ``final_potential_ratio``, ``peak_kinetic_translational_ratio``, ``peak_kinetic_time`` [s],
        ``dissipated_ratio`` (dimensionless, by E_p0) and ``collapse_duration`` [s] (= ``stop_time``).
    """
    s = {k: np.asarray(v, dtype=np.float64) for k, v in series.items()}
    total = (
        s["potential_energy"]
        + s["kinetic_energy_translational"]
        + s["kinetic_energy_rotational"]
        + s["dissipated_energy"]
        + s["elastic_energy"]
        - s["wall_work"]
    )
    scale = float(E_p0) if E_p0 > 0 else float("nan")
    i_peak = int(np.argmax(s["kinetic_energy_translational"]))
    return {
        "energy_balance_error": float(np.max(np.abs(total - total[0]))) / scale,
        "final_potential_ratio": float(s["potential_energy"][-1]) / scale,
        "peak_kinetic_translational_ratio": float(s["kinetic_energy_translational"][i_peak]) / scale,
        "peak_kinetic_time": float(s["time"][i_peak]),
        "dissipated_ratio": float(s["dissipated_energy"][-1]) / scale,
        "collapse_duration": float(stop_time),
    }


class _SeriesLog:
    """The /series samples of the run in memory, as they are appended to result.h5 (on resume, the samples up to
    the checkpoint are read back from the file first), for :func:`energy_metrics`."""

    def __init__(self, writer, resumed: bool) -> None:
        self.writer = writer
        g = writer.file["series"]
        self.values: dict[str, list] = {k: g[k][...].tolist() if resumed else [] for k in SERIES_NAMES}

    def append(self, sample: Mapping[str, Any]) -> None:
        self.writer.append_series(sample)
        for k in SERIES_NAMES:
            self.values[k].append(sample[k])


def run_state_arrays(state, solver) -> dict[str, np.ndarray]:
    """The arrays of a checkpoint that a resume restores, by name: ``state/<name>`` (:meth:`State.state_dict`),
    ``control/<name>`` (:meth:`Control.state_dict`) and ``contacts/<name>`` (:meth:`Contacts.state_dict`)."""
    out = {f"state/{k}": a for k, a in state.state_dict().items()}
    out.update({f"control/{k}": a for k, a in solver.control.state_dict().items()})
    out.update({f"contacts/{k}": a for k, a in solver.contact_set.state_dict().items()})
    return out


def _checkpoint_arrays(state, solver) -> dict[str, np.ndarray]:
    """A checkpoint's arrays: :func:`run_state_arrays` and the particle state as ``x``, ``q``, ``v``, ``w``."""
    arrays = run_state_arrays(state, solver)
    arrays.update({"x": state.x.numpy(), "q": state.q.numpy(), "v": state.v.numpy(), "w": state.w.numpy()})
    return arrays


def _restore(ck_path: Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], state, solver) -> None:
    """Load a checkpoint's arrays, time and narrow-phase counters into a system rebuilt for it.

    Raises:
        RunDirError: the arrays do not match this version's (a checkpoint of another layout).
    """
    try:
        load_run_state(arrays, state, solver)
    except ValueError:
        raise RunDirError(_OTHER_VERSION.format(ck_path)) from None
    solver.diagnostics.narrow_failures = int(meta["narrow_failures"])
    solver.diagnostics.narrow_fallbacks = int(meta["narrow_fallbacks"])
    state.time = float(meta["time"])


def load_run_state(arrays: Mapping[str, np.ndarray], state, solver) -> None:
    """Restore :func:`run_state_arrays`' arrays into ``state`` and the solver's control and contacts.

    Raises:
        ValueError: a name is missing or an array does not match (a checkpoint of another layout).
    """

    def group(prefix: str) -> dict[str, np.ndarray]:
        return {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}

    state.load_state_dict(group("state/"))
    solver.control.load_state_dict(group("control/"))
    solver.contact_set.load_state_dict(group("contacts/"))


def _restore_checkpoint(cfg: Config, device: str, ck_path: Path, arrays: Mapping[str, np.ndarray], meta: dict):
    """The collapse system as of the checkpoint (read: ``arrays``, ``meta``): ``(model, state, solver, step,
    meta, pairs)``, ``pairs`` the touching particle pairs of the checkpoint's sample (None for checkpoints of
    older versions)."""
    if "capacity" not in meta or not {"x", "q", "v", "w"} <= set(arrays):
        raise RunDirError(_OTHER_VERSION.format(ck_path))
    model, state, solver = _build_collapse(
        cfg, device, arrays["x"], arrays["q"], arrays["v"], arrays["w"], capacity=int(meta["capacity"])
    )
    _restore(ck_path, arrays, meta, state, solver)
    pairs = arrays.get("sample_pairs")
    return model, state, solver, int(meta["step"]), meta, pairs


_OTHER_VERSION = (
    "--resume: {} was written by another version of sqwarp (its solver arrays do not match this one's); rerun "
    "without --resume, or with --overwrite"
)


def _deposition_resume(ck_path: Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]):
    """The :class:`~sqwarp.scene.column.DepositionResume` of a deposition checkpoint (:func:`_deposition_hook`)."""
    from sqwarp.scene.column import DepositionProgress, DepositionResume

    if not {"x", "q", "v", "w"} <= set(arrays):
        raise RunDirError(_OTHER_VERSION.format(ck_path))
    return DepositionResume(
        # a checkpoint of a version before the insertion report holds none: its deposition started from a lattice
        progress=DepositionProgress(
            **(
                {"insertion": {"method": "lattice"}}
                | {f.name: meta[f.name] for f in fields(DepositionProgress) if f.name in meta}
            )
        ),
        x=arrays["x"],
        q=arrays["q"],
        v=arrays["v"],
        w=arrays["w"],
        capacity=int(meta["capacity"]),
        restore=lambda state, solver: _restore(ck_path, arrays, meta, state, solver),
    )


def _deposition_hook(cfg: Config, outp: Path, sigint, t_wall0: float, wall_before: float, abort_after):
    """``deposit``'s hook: checkpoint.h5 (phase "deposition") at the start of each settling stage, every
    ``output.checkpoint_interval`` of a stage's simulated time and on Ctrl-C (then :class:`RunInterrupted`), so
    a run killed in deposition resumes from its last settling chunk there, exactly."""
    from sqwarp.io.h5 import write_checkpoint
    from sqwarp.scene.column import DepositionProgress

    interval, dt = cfg.sections["output"]["checkpoint_interval"], cfg.sections["time"]["dt"]
    last = {"time": -math.inf, "count": 0}

    def hook(point) -> None:
        state, solver = point.state, point.solver
        due = point.stage_start or state.time - last["time"] >= interval - 0.5 * dt or sigint.requested
        if due:
            meta = {
                "phase": "deposition",
                "time": state.time,
                **{f.name: getattr(point, f.name) for f in fields(DepositionProgress)},
                "capacity": solver.pairs.capacity,
                "narrow_failures": solver.diagnostics.narrow_failures,
                "narrow_fallbacks": solver.diagnostics.narrow_fallbacks,
                "config": cfg.to_toml(),  # the run's own resolved config: a resume must give the same
                "wall_time_s": wall_before + (time.perf_counter() - t_wall0),  # over all sessions, to here
            }
            write_checkpoint(outp / "checkpoint.h5", _checkpoint_arrays(state, solver), meta)
            last["time"] = state.time
            last["count"] += 1
            if abort_after is not None and last["count"] >= abort_after:
                raise RunAborted(f"aborted after {last['count']} deposition checkpoints at t = {state.time:.6g} s")
        if sigint.requested:
            raise RunInterrupted(outp, "deposition", state.time - point.stage_t0, point.stage + 1, sigint.signum)

    return hook


def _initial_particles(
    cfg: Config,
    device: str,
    outp: Path,
    bar,
    dt: float,
    *,
    t_wall0: float,
    resume_from: tuple[Path, Mapping[str, np.ndarray], Mapping[str, Any]] | None = None,
    abort_after: int | None = None,
):
    """The particles the collapse (or run) starts from, ``(x, q, v, w, prep_report)``: the explicit particles,
    a saved prepared column (``column.prepared``) or a deposition (written to ``prepared.h5``), fresh or
    continued from a deposition checkpoint ``resume_from`` (``(path, arrays, meta)``)."""
    from sqwarp.io.h5 import read_prepared, write_prepared
    from sqwarp.scene.column import STAGE_NAMES, Prepared, deposit

    if cfg.particles:
        ps = cfg.particles
        x = np.array([p.position for p in ps])
        q = np.array([p.quaternion for p in ps])
        v = np.array([p.velocity for p in ps])
        w = np.array([p.angular_velocity for p in ps])
        return x, q, v, w, {"particle_count": len(ps)}

    from sqwarp.progress import estimate_stop_time

    dep = cfg.sections["deposition"]
    seen: list[str] = []
    hist: tuple[list, list] = ([], [])

    def dep_progress(stage, t, t_max, ratio):
        k = STAGE_NAMES.index(stage) + 1
        if stage not in seen:  # a new stage: announce it once, restart its ETA samples
            seen.append(stage)
            resumed = " (resumed from its checkpoint)" if resume_from is not None and len(seen) == 1 else ""
            bar.phase(f"[deposition {k}/{len(STAGE_NAMES)}] {DEPOSITION_STAGES[stage]}{resumed}")
            hist[0].clear()
            hist[1].clear()
        hist[0].append(t)
        hist[1].append(ratio)
        t_stop = estimate_stop_time(t, t_max, hist[0], hist[1], dep["ke_ratio"], dep["min_time"])
        label = f"deposition {k}/{len(STAGE_NAMES)}"
        bar.update(label, t, t_max, int(round(t / dt)), f"KE/PE = {ratio:.1e}", t_stop=t_stop)

    src = cfg.sections["column"]["prepared"] if cfg.sections["run"]["kind"] == "column" else ""
    sh = column_shape(cfg)
    if src:
        # rerun the collapse from a saved prepared column (its shapes must be this config's)
        pc = read_prepared(src)
        if not np.allclose(pc.semi_axes, [sh.a, sh.b, sh.c]) or not np.allclose(pc.exponents, [sh.m, sh.n]):
            raise ConfigError("column.prepared", f"{src} holds particles of another shape than [shape]")
        report = json.loads(pc.meta.get("report", "{}")) | {"prepared_from": str(src)}
        prep = Prepared(x=pc.x, q=pc.q, v=pc.v, w=pc.w, report=report)
        bar.phase(f"[deposition] none: the prepared column of {src} ({len(pc.x)} particles)")
    else:
        resume = _deposition_resume(*resume_from) if resume_from is not None else None
        wall_before = float(resume_from[2]["wall_time_s"]) if resume_from is not None else 0.0
        with _DeferredInterrupt() as sigint:
            hook = _deposition_hook(cfg, outp, sigint, t_wall0, wall_before, abort_after)
            try:
                prep = deposit(cfg, device, progress=dep_progress, hook=hook, resume=resume)
            except KeyboardInterrupt:
                bar.done()
                raise
    bar.done()
    n = len(prep.x)
    write_prepared(
        outp / "prepared.h5",
        prep.x,
        prep.q,
        prep.v,
        prep.w,
        np.tile([sh.a, sh.b, sh.c], (n, 1)),
        np.tile([sh.m, sh.n], (n, 1)),
        {"report": json.dumps(prep.report), "config": cfg.to_toml()},
    )
    return prep.x, prep.q, prep.v, prep.w, prep.report


#: Announcements of the deposition stages (the stage names of :func:`sqwarp.scene.column.deposit`).
DEPOSITION_STAGES = {
    "settle (locked, frictionless)": "frictionless settling, rotations locked",
    "settle after trim (locked, frictionless)": "trimmed to the target height; frictionless settling, rotations locked",
    "settle (free, frictional)": "rotations free, friction on: settling to equilibrium",
}


def _gate_message(cfg: Config) -> str | None:
    """The announcement of :func:`_remove_gate` (None: explicit particles, nothing to remove)."""
    if cfg.particles:
        return None
    if cfg.sections["run"]["kind"] == "tube":
        return f"[tube] lifted at {cfg.sections['tube']['lift_speed']:g} m/s from t = 0 s"
    if cfg.sections["column"]["gate"] == "delete":
        return "[gate] removed at t = 0 s"
    return f"[gate] lifted at {cfg.sections['column']['gate_speed']:g} m/s from t = 0 s"


def _remove_gate(cfg: Config, solver) -> None:
    """Start the collapse: lift the tube, delete the gate or lift it (explicit particles: nothing to remove)."""
    from sqwarp.scene.column import GATE

    if cfg.particles:
        return
    if cfg.sections["run"]["kind"] == "tube":
        solver.set_wall_velocity(GATE, (0.0, 0.0, cfg.sections["tube"]["lift_speed"]))
    elif cfg.sections["column"]["gate"] == "delete":
        solver.set_wall_active(GATE, False)
    else:
        solver.set_wall_velocity(GATE, (0.0, 0.0, cfg.sections["column"]["gate_speed"]))


def _write_summary(outp: Path, summary: dict) -> None:
    """summary.json, atomically (the very last step of a run: its presence marks the run finished)."""
    tmp = outp / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=float))
    os.replace(tmp, outp / "summary.json")


@dataclass
class _Prepared:
    """The system a run's loop starts from: fresh (deposited or explicit particles, gate removed) or as of the
    checkpoint."""

    model: Any
    state: Any
    solver: Any
    step: int
    E_p0: float
    """Potential energy at the start of the collapse [J]."""
    prep_report: dict
    wall_before: float
    """Wall time of the earlier sessions of a resumed run, to its checkpoint [s]."""
    stopped: str | None
    """The stop reason of a final checkpoint (nothing left to simulate), else None."""
    pairs: np.ndarray | None
    """The touching pairs of the checkpoint's sample (resume), else None."""
    resumed: bool
    """Continued from a checkpoint of the collapse."""
    deposition_resumed: bool = False
    """The deposition was continued from one of its checkpoints (the collapse then started afresh)."""


def _prepare(
    cfg: Config, device: str, outp: Path, bar, resume: bool, t_wall0: float, abort_deposition: int | None
) -> _Prepared:
    """Preparation: the state of the checkpoint (``resume``, of the collapse), or the initial particles (a
    deposition, fresh or continued from a deposition checkpoint) with the gate removed."""
    from sqwarp.io.h5 import read_checkpoint

    ck_path = outp / "checkpoint.h5"
    dep_from = None
    if resume and ck_path.exists():
        arrays, meta = read_checkpoint(ck_path)
        if meta.get("phase") == "deposition":
            dep_from = (ck_path, arrays, meta)
        else:
            model, state, solver, step, meta, pairs = _restore_checkpoint(cfg, device, ck_path, arrays, meta)
            wall_before = float(meta.get("wall_time_s", 0.0))
            E_p0, report, stopped = float(meta["E_p0"]), meta["prep_report"], meta.get("stop_reason")
            p = _Prepared(model, state, solver, step, E_p0, report, wall_before, stopped, pairs, True)
            p.solver.check_interval = _schedule(cfg)["block"]
            return p
    try:
        x, q, v, w, prep_report = _initial_particles(
            cfg,
            device,
            outp,
            bar,
            cfg.sections["time"]["dt"],
            t_wall0=t_wall0,
            resume_from=dep_from,
            abort_after=abort_deposition,
        )
    except RunInterrupted:
        raise
    except KeyboardInterrupt as exc:  # a second Ctrl-C, or one before the first deposition checkpoint
        import signal

        bar.done()
        sig = signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT
        raise RunInterrupted(outp, "deposition", signum=sig) from None
    model, state, solver = _build_collapse(cfg, device, x, q, v, w)
    state.time = 0.0
    _remove_gate(cfg, solver)
    if _gate_message(cfg):
        bar.phase(_gate_message(cfg))
    from sqwarp.kernels.integrate import energies

    E_p0 = energies(model, state, solver.deterministic)["potential"]
    wall_before = float(dep_from[2]["wall_time_s"]) if dep_from is not None else 0.0
    p = _Prepared(model, state, solver, 0, E_p0, prep_report, wall_before, None, None, False)
    p.deposition_resumed = dep_from is not None
    p.solver.check_interval = _schedule(cfg)["block"]
    return p


class _Recorder:
    """The run's outputs: result.h5 (frames, series, metrics), the VTK frames and checkpoint.h5.

    ``sample`` appends a series sample and keeps its touching pairs (and their normal forces) for the frames and
    checkpoints that follow; ``frame`` and ``checkpoint`` write the current state."""

    def __init__(self, cfg: Config, outp: Path, device: str, p: _Prepared, t_wall0: float, abort_after) -> None:
        import warp as wp

        import sqwarp
        from sqwarp.io.h5 import ResultWriter
        from sqwarp.io.vtk import VtkSeries

        self.cfg, self.outp, self.p, self.t_wall0, self.abort_after = cfg, outp, p, t_wall0, abort_after
        self.sched = _schedule(cfg)
        self.semi = p.model.semi_axes.numpy()
        self.semi_min = self.semi.min(axis=1).astype(np.float64)
        self.expo = p.model.exponents.numpy().astype(np.float64)
        attrs = {
            "sqwarp_version": sqwarp.__version__,
            "warp_version": wp.__version__,
            "device": wp.get_device(device).name,
            "config": cfg.to_toml(),
        }
        particles = {"semi_axes": self.semi, "exponents": p.model.exponents.numpy()}
        particles.update({"mass": p.model.mass.numpy(), "inertia": p.model.inertia.numpy()})
        mode = "a" if p.resumed else "w"
        self.writer = ResultWriter(
            outp / "result.h5", particles=particles, attrs=attrs, series_names=SERIES_NAMES, mode=mode
        )
        box = ((0.0, 0.0, 0.0), tuple(cfg.sections["domain"]["size"]))
        self.vtk = VtkSeries(outp / "vtk", resume=p.resumed, box=box) if cfg.sections["output"]["vtk"] else None
        if p.resumed:
            self.writer.truncate_after(p.state.time)
            if self.vtk is not None:
                self.vtk.truncate_after(p.state.time)
        self.series = _SeriesLog(self.writer, resumed=p.resumed)
        d = p.solver.diagnostics
        self.diag0 = (d.narrow_failures, d.narrow_fallbacks)
        self.pairs = p.pairs
        self.extra: dict | None = None  # the last sample's contact data ({"fn": normal forces}), for VTK
        self.checkpoints = 0

    def sample(self, append: bool = True) -> dict:
        """A /series sample of the current state (appended with ``append``); its touching pairs are kept."""
        p = self.p
        s, self.pairs, self.extra = _sample(p.solver, p.state, p.model, self.semi_min, self.diag0)
        s["front"] = self._front()
        if append:
            d = p.solver.diagnostics
            self.diag0 = (d.narrow_failures, d.narrow_fallbacks)
            self.series.append(s)
        return s

    def _front(self) -> float:
        """The front of a column's flow [m]: where all particles' front-view profile changes from two layers to one
        (:func:`sqwarp.metrics.runout_layers`, no deposit mask: detached particles lying in one layer do not count);
        NaN for tube and explicit-particle runs, or while no bin holds two layers."""
        if self.cfg.particles or self.cfg.sections["run"]["kind"] != "column":
            return float("nan")
        from sqwarp import metrics as M

        state = self.p.state
        ext = M.axis_extents(state.q.numpy().astype(np.float64), self.semi.astype(np.float64), self.expo)
        return M.runout_layers(state.x.numpy().astype(np.float64), ext, None, self.cfg.sections["shape"]["d_eq"])

    def contacts(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The last sample's touching pairs and normal forces [N] (None before any sample of this session)."""
        return (self.pairs, self.extra["fn"]) if self.extra is not None else None

    def frame(self) -> None:
        """result.h5 frame, orientation histogram, velocity field (at render times and the first frame), VTK
        frame (with the walls, the particle loads and, with ``output.vtk_contacts``, the contact network)."""
        from sqwarp import metrics as M

        state, writer = self.p.state, self.writer
        xs, qs, vs, ws = (a.numpy() for a in (state.x, state.q, state.v, state.w))
        k = writer.frame_count
        writer.append_frame(state.time, xs, qs, vs, ws)
        # long-axis angle histogram of this frame (xz plane, 10-degree bins over [0, 180))
        counts, edges = M.orientation_histogram(M.long_axis_angles(qs.astype(np.float64), self.semi.astype(np.float64)))
        writer.write_group_arrays(
            "orientation", {f"frame_{k:06d}": counts, "edges_deg": edges}, {f"time_{k:06d}": state.time}
        )
        if self.p.step in self.sched["render"] or k == 0:
            self._velocity_field(xs, vs)
        if self.vtk is not None:
            self._vtk_frame(xs, qs, vs, ws)

    def _velocity_field(self, xs: np.ndarray, vs: np.ndarray) -> None:
        """Side-view velocity field (mean speed per x-z cell, about two particle sizes per cell)."""
        from sqwarp import metrics as M

        Lx, _, Lz = self.cfg.sections["domain"]["size"]
        cell = 2.0 * float(self.semi_min.min()) * 2.0
        nx, nz = max(4, int(Lx / cell)), max(4, int(Lz / cell))
        spd, xe, ze = M.velocity_field(
            xs.astype(np.float64), vs.astype(np.float64), bins=(nx, nz), extent=(0.0, Lx, 0.0, Lz)
        )
        t = self.p.state.time
        self.writer.write_group_arrays("velocity_field", {f"t_{t:.4f}": spd, "x_edges": xe, "z_edges": ze})

    def _vtk_frame(self, xs, qs, vs, ws) -> None:
        out_cfg = self.cfg.sections["output"]
        p = self.p
        force, torque = p.solver.particle_loads(p.state)
        self.vtk.write(
            p.state.time,
            xs,
            qs,
            self.semi,
            p.model.exponents.numpy(),
            vs,
            ws,
            meshes=out_cfg["vtk_meshes"],
            force=force,
            torque=torque,
            walls=_current_walls(p.solver),
            contacts=self.contacts() if out_cfg["vtk_contacts"] else None,
        )

    def checkpoint(self, stopped: str | None = None) -> None:
        """checkpoint.h5 of the current state, with the last sample's touching pairs (the deposit of the final
        metrics); ``stopped``: the stop reason, in the final checkpoint (a resume from it only writes the metrics
        and the summary)."""
        from sqwarp.io.h5 import write_checkpoint

        p = self.p
        state, solver = p.state, p.solver
        arrays = _checkpoint_arrays(state, solver)
        arrays["sample_pairs"] = self.pairs
        meta = {
            "phase": "collapse",
            "time": state.time,
            "step": p.step,
            "capacity": solver.pairs.capacity,
            "wall_slots": solver.walls.slots,
            "narrow_failures": solver.diagnostics.narrow_failures,
            "narrow_fallbacks": solver.diagnostics.narrow_fallbacks,
            "E_p0": p.E_p0,
            "prep_report": p.prep_report,
            "config": self.cfg.to_toml(),  # the run's own resolved config: a resume must give the same
            "wall_time_s": p.wall_before + (time.perf_counter() - self.t_wall0),  # over all sessions, to here
            "stop_reason": stopped,
        }
        write_checkpoint(self.outp / "checkpoint.h5", arrays, meta)
        self.checkpoints += 1
        if self.abort_after is not None and self.checkpoints >= self.abort_after:
            self.writer.close()
            raise RunAborted(f"aborted after {self.checkpoints} checkpoints at t = {state.time:.6g} s")


def _announce(cfg: Config, p: _Prepared, bar, t_end: float) -> None:
    """The progress line's phase of the loop (nothing when the checkpoint was the final one)."""
    if p.stopped is not None:
        return
    rest = cfg.sections["rest"]
    if cfg.particles:
        what = f"[run] {p.model.particle_count} particles to t = {t_end:g} s"
    else:
        what = (
            f"[collapse] {p.model.particle_count} particles, to rest (deposit kinetic energy < "
            f"{rest['ke_ratio']:g} E_p0 after t = {rest['min_time']:g} s) or t = {t_end:g} s"
        )
    bar.phase(what + (f"; resumed from the checkpoint at t = {p.state.time:.4f} s" if p.resumed else ""))


def _loop(cfg: Config, p: _Prepared, rec: _Recorder, bar) -> float:
    """The collapse (or run): blocks of one series interval, each sampled, with frames and checkpoints on their
    schedule, to rest or the end time; sets ``p.stopped``. Returns the solver's share of the wall time [s]."""
    from sqwarp.progress import estimate_stop_time

    sched, dt, rest = rec.sched, cfg.sections["time"]["dt"], cfg.sections["rest"]
    t_end = sched["end"] * dt
    ke_rest = rest["ke_ratio"] * max(p.E_p0, 1e-300)  # the rest criterion's threshold [J]
    state, t_solver = p.state, 0.0
    with _DeferredInterrupt() as sigint:
        while p.stopped is None and p.step < sched["end"]:
            n = min(sched["series"], sched["end"] - p.step)
            t0 = time.perf_counter()
            p.solver.simulate(state, n)  # returns after its last host check, i.e. synchronised
            t_solver += time.perf_counter() - t0
            p.step += n
            state.time = p.step * dt  # exact multiple of dt (the solver accumulates in floating point)
            s = rec.sample()
            if p.step % sched["frame"] == 0 or p.step in sched["render"]:
                rec.frame()
            t_stop = None  # expected stop: rest, extrapolated from the deposit's kinetic energy (progress.py)
            if not cfg.particles:
                ke = rec.series.values["deposit_kinetic_energy"]
                t_stop = estimate_stop_time(state.time, t_end, rec.series.values["time"], ke, ke_rest, rest["min_time"])
            label = "collapse" if not cfg.particles else "run"
            bar.update(label, state.time, t_end, p.step, f"Z = {s['coordination_number']:.2f}", t_stop=t_stop)
            if not cfg.particles and state.time >= rest["min_time"] and s["deposit_kinetic_energy"] < ke_rest:
                p.stopped = "rest"
                break  # before the periodic checkpoint: a checkpoint at rest is the final one, marked so
            if p.step % sched["checkpoint"] == 0:
                rec.checkpoint()
            if sigint.requested:  # Ctrl-C: the state at the end of this block, checkpointed, resumes exactly
                if p.step % sched["checkpoint"] != 0:
                    rec.checkpoint()
                rec.writer.close()
                bar.done()
                raise RunInterrupted(rec.outp, "collapse", state.time, signum=sigint.signum)
    p.stopped = p.stopped or "end_time"
    return t_solver


def _summary(cfg: Config, device: str, p: _Prepared, metrics: dict, timing: dict) -> dict:
    """summary.json's content; ``timing``: ``wall_session``, ``t_loop``, ``t_solver`` [s] and ``step0``."""
    import warp as wp

    import sqwarp

    d, t_loop, t_solver = p.solver.diagnostics, timing["t_loop"], timing["t_solver"]
    steps = p.step - timing["step0"]
    return {
        "metrics": metrics,
        "stop_reason": p.stopped,
        "run": {
            "sqwarp_version": sqwarp.__version__,
            "warp_version": wp.__version__,
            "device": wp.get_device(device).name,
            # over all sessions of a resumed run (each to the checkpoint the next resumed from), and this one's
            "wall_time_s": p.wall_before + timing["wall_session"],
            "session_wall_time_s": timing["wall_session"],
            "collapse_wall_time_s": t_loop,
            # steps/s of the collapse (or run) phase: with output and checks, and of the solver alone
            "collapse_steps_per_s": steps / t_loop if t_loop > 0 else None,
            "solver_steps_per_s": steps / t_solver if t_solver > 0 else None,
            "steps": p.step,
            "simulated_time_s": p.state.time,
            "particle_count": p.model.particle_count,
            "narrow_failures": d.narrow_failures,
            "narrow_fallbacks": d.narrow_fallbacks,
            "pair_list_rollbacks": d.rollbacks,
            "resumed": bool(p.resumed or p.deposition_resumed),
        },
        "preparation": p.prep_report,
        "config": cfg.to_dict(),
    }


def _finish(cfg: Config, p: _Prepared, rec: _Recorder) -> dict:
    """The final frame (once) and checkpoint, and the metrics (written to result.h5, which is closed)."""
    if rec.pairs is None:  # resumed at the end from an older checkpoint without its sample's pairs: evaluate them
        p.solver.evaluate_contacts(p.state)
        rec.sample(append=False)
    frame_times = rec.writer.file["frames/time"]
    if not frame_times.shape[0] or frame_times[-1] < p.state.time:  # the final state's frame, once
        rec.frame()
    rec.checkpoint(p.stopped)
    metrics = _final_metrics(cfg, p.model, p.state, rec.pairs, p.E_p0, p.prep_report)
    metrics.update(energy_metrics(rec.series.values, p.E_p0, p.state.time))
    if cfg.sections["run"]["kind"] == "column" and not cfg.particles:
        from sqwarp.metrics import front_end_time

        v = rec.series.values
        metrics["front_end_time"] = front_end_time(v["time"], v["front"], cfg.sections["shape"]["d_eq"])
    rec.writer.write_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))})
    rec.writer.close()
    return metrics


def run(
    config: str | Path | dict | Config,
    out: str | Path | None = None,
    device: str | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    abort_after_checkpoints: int | None = None,
    abort_after_deposition_checkpoints: int | None = None,
) -> RunResult:
    """Run one simulation and write its run directory (see README, "The run directory": result.h5, summary.json, vtk/,
    checkpoint.h5; rendering is separate, :func:`sqwarp.render.render_run`).

    Args:
        config: a TOML path, TOML text, a dict or a validated :class:`Config`.
        out: run directory; default ``runs/<run.name>``.
        device: Warp device; default ``cuda:0`` when present, else ``cpu``.
        resume: continue the run in ``out`` from its ``checkpoint.h5`` (a partial run); a finished run (with
            ``summary.json``) is left untouched and its existing result returned (``already_finished``). The
            config must be the run's own (compared resolved, :func:`config_differences`).
        overwrite: delete an existing ``out`` first (not together with ``resume``).
        progress: show a progress line on stderr.
        abort_after_checkpoints: testing aid: raise :class:`RunAborted` right after this many checkpoints of the
            collapse have been written (as if the process had been killed there).
        abort_after_deposition_checkpoints: the same for the checkpoints of the deposition.

    Raises:
        ConfigError: invalid configuration (nothing is written).
        RunDirError: ``out`` exists and is not empty (without resume or overwrite); resume of a missing, empty
            or checkpoint-less directory; resume together with overwrite (nothing is written).
        ConfigMismatchError: resume with a config that differs from the run's own (nothing is written).
        SimulationError: the state became non-finite (the last checkpoint is kept).
    """
    from sqwarp.scene.lattice import check_deposition

    cfg = config if isinstance(config, Config) else load_config(config)  # bad input stops here
    check_deposition(cfg)
    outp_req = Path(out) if out is not None else Path("runs") / cfg.sections["run"]["name"]
    finished = _check_resume(cfg, outp_req, resume=resume, overwrite=overwrite)
    if finished is not None:
        return finished

    import warp as wp

    from sqwarp._warp import quiet_warp
    from sqwarp.progress import Progress

    device = device or default_device()
    quiet_warp()
    wp.init()
    try:
        wp.get_device(device)
    except Exception as exc:  # an unknown device name is bad input too
        raise ConfigError("--device", f"unknown Warp device {device!r}: {exc}") from None
    outp = prepare_out_dir(outp_req, resume=resume, overwrite=overwrite)
    t_wall0 = time.perf_counter()
    bar = Progress(enabled=progress)
    p = _prepare(cfg, device, outp, bar, resume, t_wall0, abort_after_deposition_checkpoints)
    rec = _Recorder(cfg, outp, device, p, t_wall0, abort_after_checkpoints)
    if not p.resumed:
        p.solver.evaluate_contacts(p.state)
        rec.sample()
        rec.frame()
        rec.checkpoint()
    _announce(cfg, p, bar, rec.sched["end"] * cfg.sections["time"]["dt"])
    step0, t_loop0 = p.step, time.perf_counter()
    t_solver = _loop(cfg, p, rec, bar)
    bar.done()
    t_loop = time.perf_counter() - t_loop0
    metrics = _finish(cfg, p, rec)
    timing = {"wall_session": time.perf_counter() - t_wall0, "t_loop": t_loop, "t_solver": t_solver, "step0": step0}
    summary = _summary(cfg, device, p, metrics, timing)
    _write_summary(outp, summary)
    return RunResult(out=outp, summary=summary, metrics=metrics)
