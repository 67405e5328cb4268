# SPDX-License-Identifier: Apache-2.0
"""``sqwarp study STUDY.toml --out DIR``: many runs (cases x seeds) from one study file, resumable, with a table.

A study file names a base config and its cases::

    [study]
    name = "jin2025"
    base = "short_A1_B2.toml"        # relative to the study file
    seeds = [1, 2, 3]                # each case runs once per seed (run.seed)

    [set]                            # overrides of every case (dotted config keys)
    "output.render_times" = [0.1, 0.25, 0.5, 1.0]

    [[group]]                        # one group of cases: the product of its `vary` lists
    name = "{size}_A{A}_B{B}"        # case-name template (optional; default: the varying values joined by _)
    seeds = [1, 2, 3, 4, 5]          # optional: this group's cases run these seeds instead of the study's
    [group.set]
    "column.orientation" = "random"
    [group.vary]
    size = [{name = "short", "column.height" = 0.06}, {name = "tall", "column.height" = 0.18}]
    "shape.aspect_ratio" = [0.5, 1.0, 2.0]

A ``vary`` entry whose values are scalars varies one dotted key; one whose values are tables varies several keys
together (a bundle; its ``name`` fills the template field of the entry's name). Template fields: the bundle
names, ``A`` (shape.aspect_ratio), ``B`` (shape.blockiness), ``theta`` (column.orientation), ``H``
(column.height) and the last part of any varied key. Cases of different groups with the same name must have the
same overrides (the study's A1-B2 column belongs to the aspect-ratio and the blockiness series) and run once.

Every case and seed is validated before anything runs (:class:`StudyError` names the case and the key; the CLI
exits 2 and writes nothing). Each is a normal run directory ``DIR/runs/<case>/seed<k>``: a finished one is
skipped, a partial one resumes from its checkpoint, one that fails is retried once (resumed where it has a
checkpoint, else from scratch) and then reported, and the study goes on. A run directory whose config differs from
the study's is refused up front. Killing the study and starting it again loses no finished work. Logs of the
runs are in ``DIR/logs``; the tables ``DIR/study.csv`` (one row per case and seed), ``DIR/study_mean.csv`` (mean
and standard deviation over seeds) and ``DIR/study.json`` (both) are rewritten from the run directories at the
end, so they never hold a run twice.

Executors: :class:`LocalExecutor` (worker slots on this host: one per visible GPU, ``per_gpu`` sharing a GPU, or
CPU workers) and :class:`DaskExecutor` (an existing Dask distributed cluster; one case per task, ``{"GPU": 1}``
resources where the workers declare them). Both run each case in a fresh Python process (:func:`execute_task`),
so a crash, a kill or a CUDA error takes down one case, not the study.
"""

from __future__ import annotations

import argparse
import copy
import csv
import itertools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqwarp.config import ConfigError, load_config

# short template names of the keys a study usually varies
ALIASES = {
    "shape.aspect_ratio": "A",
    "shape.blockiness": "B",
    "column.orientation": "theta",
    "column.height": "H",
}
STUDY_KEYS = {"name", "base", "seeds"}
GROUP_KEYS = {"name", "set", "vary", "seeds"}


class StudyError(ValueError):
    """A study file or its study directory is invalid; the message names the case and the key."""


# set when the study is interrupted (Ctrl-C): a run that ends then is neither retried nor recorded as failed
_STOPPING = threading.Event()


# ------------------------------------------------------------------------------------------------ the study file
@dataclass(frozen=True)
class Case:
    """One case of a study: its name and the dotted-key overrides of the base config."""

    name: str
    overrides: Mapping[str, Any]
    group: str
    seeds: tuple[int, ...] | None = None  # the group's own seeds (None: the study's)


@dataclass(frozen=True)
class Task:
    """One run of a study (a case and a seed): what a worker needs, JSON-serialisable through :meth:`to_dict`."""

    case: str
    seed: int
    out: str  # run directory (absolute)
    config: Mapping[str, Any]  # the raw config dict (base + overrides + run.name + run.seed)
    log: str  # log file of the run's worker processes (absolute)
    device: str = ""  # Warp device inside the worker ("" = its default)

    def to_dict(self) -> dict[str, Any]:
        return {
            "case": self.case,
            "seed": self.seed,
            "out": self.out,
            "config": self.config,
            "log": self.log,
            "device": self.device,
        }

    @property
    def label(self) -> str:
        return f"{self.case} seed {self.seed}"


@dataclass
class Study:
    """An expanded study: its name, base config (raw dict), cases and seeds, and the directory it writes."""

    name: str
    base: dict[str, Any]
    cases: list[Case]
    seeds: list[int]
    out: Path
    source: str = ""
    varying: list[str] = field(default_factory=list)

    def tasks(self, device: str = "") -> list[Task]:
        """Every (case, seed) run, in study order."""
        out = []
        for c in self.cases:
            for s in c.seeds or self.seeds:
                cfg = apply_overrides(self.base, {**c.overrides, "run.name": c.name, "run.seed": s})
                out.append(
                    Task(
                        case=c.name,
                        seed=s,
                        out=str((self.out / "runs" / c.name / f"seed{s}").resolve()),
                        config=cfg,
                        log=str((self.out / "logs" / f"{c.name}_seed{s}.log").resolve()),
                        device=device,
                    )
                )
        return out


def apply_overrides(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of the raw config ``base`` with each dotted key of ``overrides`` set (``"shape.blockiness"``)."""
    d = copy.deepcopy(dict(base))
    for key, value in overrides.items():
        *head, last = key.split(".")
        cur = d
        for h in head:
            nxt = cur.setdefault(h, {})
            if not isinstance(nxt, dict):
                raise StudyError(f"override {key!r}: {h!r} is not a table of the config")
            cur = nxt
        cur[last] = copy.deepcopy(value)
    return d


def _fmt(v: Any) -> str:
    """A value as it appears in a case name: 3.0 -> "3", 0.3333 -> "0.333", "random" -> "random"."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (int, float)):
        return f"{float(v):.3g}".rstrip(".")
    return str(v)


def _check_dotted(where: str, key: Any) -> str:
    if not isinstance(key, str) or "." not in key:
        raise StudyError(f"{where}: {key!r} is not a dotted config key (section.key)")
    return key


def _seed_list(where: str, seeds: Any) -> tuple[int, ...]:
    """``seeds`` checked: a non-empty list of distinct non-negative integers (StudyError naming ``where``)."""
    if not isinstance(seeds, list) or not seeds or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds):
        raise StudyError(f"{where}: expected a non-empty list of integers, got {seeds!r}")
    if len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise StudyError(f"{where}: {seeds!r} must be distinct non-negative integers")
    return tuple(seeds)


def _group_cases(k: int, g: Mapping[str, Any], common: Mapping[str, Any]) -> list[Case]:
    """The cases of ``[[group]]`` number ``k``: the product of its ``vary`` entries, on top of ``set``."""
    where = f"group[{k}]"
    if not isinstance(g, Mapping):
        raise StudyError(f"{where}: expected a table")
    for key in g:
        if key not in GROUP_KEYS:
            raise StudyError(f"{where}.{key}: unknown key; allowed: {', '.join(sorted(GROUP_KEYS))}")
    seeds = _seed_list(f"{where}.seeds", g["seeds"]) if "seeds" in g else None
    fixed = dict(common)
    for key, v in dict(g.get("set", {})).items():
        fixed[_check_dotted(f"{where}.set", key)] = v
    axes: list[list[tuple[dict[str, Any], dict[str, str]]]] = []  # per vary entry: (overrides, name fields)
    for entry, values in dict(g.get("vary", {})).items():
        if not isinstance(values, list) or not values:
            raise StudyError(f"{where}.vary.{entry}: expected a non-empty list of values")
        opts = []
        for j, v in enumerate(values):
            if isinstance(v, Mapping):
                bundle = {kk: vv for kk, vv in v.items() if kk != "name"}
                for kk in bundle:
                    _check_dotted(f"{where}.vary.{entry}[{j}]", kk)
                label = str(v.get("name", j))
                opts.append((bundle, {entry: label}))
            else:
                _check_dotted(f"{where}.vary", entry)
                fields = {entry.split(".")[-1]: _fmt(v)}
                if entry in ALIASES:
                    fields[ALIASES[entry]] = _fmt(v)
                opts.append(({entry: v}, fields))
        axes.append(opts)
    template = g.get("name")
    if template is not None and not isinstance(template, str):
        raise StudyError(f"{where}.name: expected a template string")
    label = template or f"group{k}"
    cases = []
    for combo in itertools.product(*axes) if axes else [()]:
        ov = dict(fixed)
        fields: dict[str, str] = {}
        for o, f in combo:
            ov.update(o)
            fields.update(f)
        for key, alias in ALIASES.items():  # fixed overrides can fill the template too
            if key in ov and alias not in fields:
                fields[alias] = _fmt(ov[key])
        if template:
            try:
                name = template.format(**fields)
            except (KeyError, IndexError, ValueError) as exc:
                raise StudyError(
                    f"{where}.name: template {template!r} has a field no vary entry gives: {exc}"
                ) from None
        else:
            name = "_".join(_fmt(f[next(iter(f))]) for _, f in combo) or label
        if not name or "/" in name or name.startswith("."):
            raise StudyError(f"{where}: case name {name!r} cannot name a directory")
        cases.append(Case(name=name, overrides=ov, group=label, seeds=seeds))
    return cases


def _read_toml(p: Path, missing: str) -> dict[str, Any]:
    """The parsed TOML file ``p``; StudyError (``missing: p``, or naming the TOML error) otherwise."""
    if not p.is_file():
        raise StudyError(f"{missing}: {p}")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{p}: not valid TOML: {exc}") from None


def load_study(path: str | os.PathLike, out: str | os.PathLike) -> Study:
    """Read a study file, expand its cases and validate every (case, seed) config.

    Raises:
        StudyError: the study file is malformed, two cases share a name with different overrides, or a case's
            config is invalid (the message names the case, the seed and the config key).
    """
    p = Path(path)
    raw = _read_toml(p, "no such study file")
    for key in raw:
        if key not in ("study", "set", "group"):
            raise StudyError(f"{path}: unknown section {key!r}; allowed: study, set, group")
    st = raw.get("study")
    if not isinstance(st, Mapping):
        raise StudyError(f"{path}: a [study] table is required")
    for key in st:
        if key not in STUDY_KEYS:
            raise StudyError(f"study.{key}: unknown key; allowed: {', '.join(sorted(STUDY_KEYS))}")
    seeds = list(_seed_list("study.seeds", st.get("seeds", [0])))
    base: dict[str, Any] = {}
    if "base" in st:
        base = _read_toml((p.parent / str(st["base"])).resolve(), "study.base: no such config file")
    common = {_check_dotted("set", k): v for k, v in dict(raw.get("set", {})).items()}
    groups = raw.get("group", [{}])
    if not isinstance(groups, list):
        raise StudyError("group: expected [[group]] tables")
    cases: dict[str, Case] = {}
    for k, g in enumerate(groups):
        for c in _group_cases(k, g, common):
            if c.name in cases and (dict(cases[c.name].overrides), cases[c.name].seeds) != (dict(c.overrides), c.seeds):
                raise StudyError(
                    f"case {c.name}: named twice with different overrides or seeds ({c.group}, {cases[c.name].group})"
                )
            cases.setdefault(c.name, c)
    study = Study(
        name=str(st.get("name", p.stem)),
        base=base,
        cases=list(cases.values()),
        seeds=list(seeds),
        out=Path(out),
        source=p.read_text(),
        varying=_varied(cases.values()),
    )
    from sqwarp.scene.lattice import check_deposition

    for t in study.tasks():
        try:
            check_deposition(load_config(t.config))
        except ConfigError as exc:
            raise StudyError(f"case {t.case} (seed {t.seed}): {exc}") from None
    return study


def _varied(cases: Iterable[Case]) -> list[str]:
    """The dotted keys whose value is not the same in every case (the columns that tell the cases apart)."""
    cs = list(cases)
    keys = dict.fromkeys(k for c in cs for k in c.overrides)
    return [k for k in keys if len({repr(c.overrides.get(k)) for c in cs}) > 1]


def check_study_dir(study: Study) -> None:
    """Refuse (StudyError) a study directory whose run directories hold another config than the study's: the
    message names the case, the seed and every key that differs. Nothing is written."""
    from sqwarp.runner import config_differences, run_state, stored_config

    bad = []
    for t in study.tasks():
        if run_state(t.out) in ("finished", "partial"):
            own = stored_config(t.out)
            if own is None:
                continue
            diff = config_differences(own, load_config(t.config))
            if diff:
                keys = ", ".join(f"{k}: {a!r} (run) != {b!r} (study)" for k, a, b in diff[:6])
                bad.append(f"case {t.case} (seed {t.seed}) in {t.out}: the run's config differs in {keys}")
    if bad:
        raise StudyError(
            "the study directory holds runs of another config; use another --out or delete them:\n  " + "\n  ".join(bad)
        )


# ---------------------------------------------------------------------------------------------- one run (task)
def _child_dies_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """preexec_fn: the worker process is killed when the thread that started it dies (Linux), so killing a study
    (or a Dask worker) leaves no orphan writing into a run directory."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


# the worker processes running now (their own process groups: a signal reaches them only through the study)
_LIVE: set[subprocess.Popen] = set()
_LIVE_LOCK = threading.Lock()


def forward_signal(signum: int) -> int:
    """Send ``signum`` to every running worker process of this study; returns how many got it."""
    with _LIVE_LOCK:
        procs = list(_LIVE)
    for proc in procs:
        try:
            proc.send_signal(signum)
        except (ProcessLookupError, OSError):
            pass
    return len(procs)


def _die_by_signal(signum: int, frame: Any) -> None:  # pragma: no cover - ends the process
    """Handler of a second SIGINT or SIGTERM while the study waits for its workers: pass it on (the workers stop at
    once, keeping their last checkpoint) and end the process by that signal."""
    forward_signal(signum)
    sys.stderr.flush()
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def _run_worker(task: Task, *, resume: bool, env: Mapping[str, str] | None, log) -> tuple[int, str]:
    """One attempt: run the task in a fresh Python process; returns (exit status, last lines of its output)."""
    spec = Path(task.log).with_suffix(".task.json")
    spec.write_text(json.dumps(task.to_dict() | {"resume": resume}))
    cmd = [sys.executable, "-c", "import sys, sqwarp.study as s; sys.exit(s.worker_main(sys.argv[1]))", str(spec)]
    full_env = dict(os.environ)
    full_env.update(env or {})
    full_env.setdefault("PYTHONUNBUFFERED", "1")
    log.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} {'resume' if resume else 'start'} {task.label}\n")
    log.flush()
    pre = _child_dies_with_parent if sys.platform.startswith("linux") else None
    # its own session: a Ctrl-C at the terminal (or timeout's signal to the study's process group) reaches the
    # study alone, which passes it on once (forward_signal), so a worker never sees one Ctrl-C as two
    proc = subprocess.Popen(
        cmd, stdout=log, stderr=subprocess.STDOUT, env=full_env, preexec_fn=pre, start_new_session=True
    )
    with _LIVE_LOCK:
        _LIVE.add(proc)
    try:
        rc = proc.wait()
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    finally:
        with _LIVE_LOCK:
            _LIVE.discard(proc)
    log.flush()
    return rc, _tail(task.log)


def _tail(path: str, n: int = 6) -> str:
    try:
        lines = Path(path).read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(ln for ln in lines[-n:] if ln.strip())


def execute_task(task: Mapping[str, Any] | Task, env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Bring one run of a study to its end, from whatever its run directory holds: skip a finished run, resume a
    partial one, start a missing one (an incomplete one, killed before its first checkpoint, is started afresh);
    a failed attempt is retried once. Safe to call again on the same task (a Dask task rerun after its worker
    died): the run directory is the state.

    Returns:
        ``{"case", "seed", "status": "done" | "skipped" | "failed", "attempts", "error", "wall_s", "host"}``.
    """
    from sqwarp.runner import run_state

    t = Task(**task) if isinstance(task, Mapping) else task
    Path(t.log).parent.mkdir(parents=True, exist_ok=True)
    failed_path = Path(t.log).with_suffix(".failed.json")
    t0 = time.perf_counter()
    attempts, error = 0, ""
    with open(t.log, "a") as log:
        for attempt in range(2):
            state = run_state(t.out)
            if state == "finished":
                break
            if state == "incomplete":  # killed before its first checkpoint: nothing to keep
                shutil.rmtree(t.out)
            attempts += 1
            rc, tail = _run_worker(t, resume=state == "partial", env=env, log=log)
            if rc == 0 and run_state(t.out) == "finished":
                break
            if _STOPPING.is_set():
                return {
                    "case": t.case,
                    "seed": t.seed,
                    "status": "interrupted",
                    "attempts": attempts,
                    "error": "",
                    "wall_s": time.perf_counter() - t0,
                    "host": os.uname().nodename,
                }
            error = f"attempt {attempt + 1} exited {rc}: {tail}"
            log.write(f"--- failed: {error}\n")
            log.flush()
    ok = run_state(t.out) == "finished"
    if ok:
        failed_path.unlink(missing_ok=True)
    else:
        failed_path.write_text(json.dumps({"attempts": attempts, "error": error}))
    return {
        "case": t.case,
        "seed": t.seed,
        "status": ("done" if attempts else "skipped") if ok else "failed",
        "attempts": attempts,
        "error": "" if ok else error,
        "wall_s": time.perf_counter() - t0,
        "host": os.uname().nodename,
    }


def worker_main(spec_path: str) -> int:
    """Entry of a worker process: run one task (JSON file written by :func:`_run_worker`). Exit 0 on success."""
    from sqwarp._warp import init_warp
    from sqwarp.runner import exit_status, raise_on_sigterm, run

    signal.signal(signal.SIGTERM, raise_on_sigterm)  # the study passes SIGTERM on: checkpoint and stop, as Ctrl-C
    spec = json.loads(Path(spec_path).read_text())
    print(f"worker pid {os.getpid()}: {spec['case']} seed {spec['seed']} -> {spec['out']}", flush=True)
    try:
        init_warp(spec["device"] or None)  # quiet, and no CUDA-driver warning in the logs of CPU workers
        res = run(spec["config"], out=spec["out"], device=spec["device"] or None, resume=spec["resume"], progress=False)
    except KeyboardInterrupt as exc:  # the study passed on a Ctrl-C or SIGTERM: one line, not a traceback
        from sqwarp.runner import checkpoint_position

        at = checkpoint_position(spec["out"])
        print(f"interrupted; {f'checkpoint at {at}, resumable' if at else 'no checkpoint yet'}", flush=True)
        return exit_status(exc)
    except Exception as exc:  # reported to the study through the exit status and the log
        import traceback

        traceback.print_exc()
        print(f"worker error: {type(exc).__name__}: {exc}", flush=True)
        return 1
    m = res.metrics
    print(f"finished: {res.summary['stop_reason']} {json.dumps({k: m[k] for k in list(m)[:6]}, default=float)}")
    return 0


# ----------------------------------------------------------------------------------------------------- executors
def visible_gpus() -> list[str]:
    """The GPUs a local study may use, as CUDA_VISIBLE_DEVICES entries: that variable's list where it is set,
    else every CUDA device Warp finds (asked in a subprocess, so this process holds no CUDA context)."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g.strip() for g in env.split(",") if g.strip() and g.strip() != "-1"]
    code = "from sqwarp._warp import init_warp; import warp as wp; init_warp(None); print(wp.get_cuda_device_count())"
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        n = int(r.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, ValueError, IndexError, OSError):
        n = 0
    return [str(k) for k in range(n)]


class LocalExecutor:
    """Worker slots on this host. Each slot runs one task at a time in a fresh process.

    Args:
        device: ``"cuda"`` (one slot per visible GPU, times ``per_gpu``), ``"cpu"`` (``workers`` slots, default
            the number of cores: Warp's CPU backend runs a kernel on one thread), or ``None`` (GPUs if any).
        per_gpu: slots sharing one GPU (a short column does not fill an H100).
        workers: number of CPU slots.
    """

    def __init__(self, device: str | None = None, per_gpu: int = 1, workers: int | None = None) -> None:
        gpus = visible_gpus() if device in (None, "cuda") or (device or "").startswith("cuda") else []
        if device and device.startswith("cuda") and not gpus:
            raise StudyError(f"--device {device}: no CUDA device is visible")
        if gpus:
            self.slots = [
                ({"CUDA_VISIBLE_DEVICES": g}, "cuda:0", f"GPU {g}") for g in gpus for _ in range(max(1, per_gpu))
            ]
        else:
            n = workers or max(1, os.cpu_count() or 1)
            self.slots = [({"CUDA_VISIBLE_DEVICES": ""}, "cpu", "CPU") for _ in range(n)]
        self.description = f"{len(self.slots)} local workers ({', '.join(sorted({s[2] for s in self.slots}))})"

    def map(self, tasks: Sequence[Task], on_done: Callable[[dict[str, Any]], None]) -> None:
        """Run every task; ``on_done(outcome)`` is called (in a worker thread, serialised) as each ends."""
        todo = list(tasks)
        lock = threading.Lock()
        # which slots are still in their loop, kept here rather than asked of Thread.is_alive(): on CPython 3.11 a
        # Ctrl-C that interrupts Thread.join() marks the joined thread as ended while it still runs (the bpo-45274
        # clean-up releases the running thread's state lock), so the study would count no running case and not
        # wait for its checkpoint
        live = [True] * len(self.slots)
        all_ended = threading.Event()

        def slot_loop(k: int, env: Mapping[str, str], dev: str) -> None:
            try:
                while True:
                    with lock:
                        if not todo or _STOPPING.is_set():
                            return
                        t = todo.pop(0)
                    outcome = execute_task(Task(**(t.to_dict() | {"device": t.device or dev})), env=env)
                    with lock:
                        on_done(outcome)
            finally:
                with lock:
                    live[k] = False
                    if not any(live):
                        all_ended.set()

        threads = [
            threading.Thread(target=slot_loop, args=(k, env, dev), daemon=True)
            for k, (env, dev, _) in enumerate(self.slots)
        ]
        for th in threads:
            th.start()
        try:
            while not all_ended.wait(0.5):  # wake up for KeyboardInterrupt
                pass
        except KeyboardInterrupt:
            # the workers got the same SIGINT: each finishes its block and writes a checkpoint; wait for that, however
            # long (a CPU settling chunk can take minutes). A second Ctrl-C (which the workers also get: they stop
            # at once) ends the wait; each run then resumes from its last checkpoint
            _STOPPING.set()
            from sqwarp.runner import Terminated

            signum = signal.SIGTERM if isinstance(sys.exc_info()[1], Terminated) else signal.SIGINT
            # the workers run in their own sessions: pass the signal on, and each finishes its block and writes a
            # checkpoint; wait for that, however long (a CPU settling chunk can take minutes)
            forward_signal(signum)
            running = sum(live)
            previous = {}
            if running and threading.current_thread() is threading.main_thread():
                # a second Ctrl-C or SIGTERM is passed on too (the workers stop at once, keeping their last
                # checkpoint) and ends the study at once, the way an unhandled one does (killed by that signal; a
                # shell reports 130 or 143), rather than as an exception that unwinds through the study's cleanup;
                # the next run rewrites the tables
                previous = {sig: signal.signal(sig, _die_by_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
            if running:
                what = "SIGTERM; " if signum == signal.SIGTERM else ""
                sys.stderr.write(
                    f"\nstudy: {what}stopping: waiting for {running} running case{'s' if running > 1 else ''} to "
                    "write a checkpoint (Ctrl-C again to stop at once)\n"
                )
                sys.stderr.flush()
            while not all_ended.wait(0.5):  # a second signal ends the process in _die_by_signal
                pass
            for sig, prev in previous.items():
                signal.signal(sig, prev)  # a caller from Python gets its own handlers back
            raise


class DaskExecutor:
    """An existing Dask distributed cluster (``pip install -e ".[cluster]"``): one task per case, with
    ``resources={"GPU": 1}`` when the cluster's workers declare a GPU resource (then a worker runs one case per
    GPU). The run directories must be on a file system the workers share. A case whose worker dies is rerun by
    the scheduler on another worker, where :func:`execute_task` resumes it from its run directory."""

    def __init__(self, address: str | Any) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise StudyError('--dask needs the distributed package: pip install -e ".[cluster]"') from None
        self.client = address if hasattr(address, "submit") else Client(address)
        workers = self.client.scheduler_info().get("workers", {})
        self.gpu = any("GPU" in (w.get("resources") or {}) for w in workers.values())
        self.description = f"Dask cluster {self.client.scheduler.address} ({len(workers)} workers)"

    def map(self, tasks: Sequence[Task], on_done: Callable[[dict[str, Any]], None]) -> None:
        from distributed import as_completed

        kw = {"resources": {"GPU": 1}} if self.gpu else {}
        futs = [
            self.client.submit(
                execute_task, t.to_dict(), key=f"sqwarp-{t.case}-seed{t.seed}-{id(self)}", pure=False, **kw
            )
            for t in tasks
        ]
        for fut in as_completed(futs):
            try:
                on_done(fut.result())
            except Exception as exc:  # the task itself raised (e.g. the worker died too often)
                k = futs.index(fut)
                on_done(
                    {
                        "case": tasks[k].case,
                        "seed": tasks[k].seed,
                        "status": "failed",
                        "attempts": 0,
                        "error": f"{type(exc).__name__}: {exc}",
                        "wall_s": 0.0,
                        "host": "",
                    }
                )


# -------------------------------------------------------------------------------------------------------- tables
CONFIG_FIELDS = {
    "kind": ("run", "kind"),
    "aspect_ratio": ("shape", "aspect_ratio"),
    "blockiness": ("shape", "blockiness"),
    "orientation": ("column", "orientation"),
    "column_height": ("column", "height"),
}


def _row(study: Study, t: Task) -> dict[str, Any]:
    """The table row of one run, from its run directory (summary.json) and its failure record."""
    cfg = load_config(t.config).sections
    row: dict[str, Any] = {"case": t.case, "seed": t.seed, "run_dir": str(Path(t.out).relative_to(study.out.resolve()))}
    for name, (sec, key) in CONFIG_FIELDS.items():
        row[name] = cfg[sec][key]
    if cfg["run"]["kind"] == "tube":
        row["column_height"] = cfg["tube"]["height"]
    for k in study.varying:
        sec, key = k.split(".", 1)
        row[k] = cfg.get(sec, {}).get(key)
    summ = Path(t.out) / "summary.json"
    failed = Path(t.log).with_suffix(".failed.json")
    if summ.exists():
        s = json.loads(summ.read_text())
        row["status"] = "done"
        row.update({k: v for k, v in s["metrics"].items() if isinstance(v, (int, float, str)) or v is None})
        r = s["run"]
        row.update(
            stop_reason=s["stop_reason"],
            narrow_failures=r.get("narrow_failures"),
            narrow_fallbacks=r.get("narrow_fallbacks"),
            device=r.get("device"),
            wall_time_s=r.get("wall_time_s"),
            error="",
        )
    info = json.loads(failed.read_text()) if failed.exists() else {}
    if not summ.exists():
        from sqwarp.runner import checkpoint_position, run_state

        if run_state(t.out) == "partial" and not info:
            at = checkpoint_position(t.out)
            row.update(status="interrupted", error=f"interrupted at {at}, resumable" if at else "resumable")
        else:
            row.update(status="failed" if info else "pending", error=info.get("error", "not run"))
    row["attempts"] = info.get("attempts")
    return row


def aggregate(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Mean and sample standard deviation (ddof = 1; None for one seed) over the seeds of each case, of every
    numeric column of the done rows."""
    skip = {"seed", "attempts", "narrow_fallbacks", *CONFIG_FIELDS}
    out = []
    for case in dict.fromkeys(r["case"] for r in rows):
        rs = [r for r in rows if r["case"] == case]
        done = [r for r in rs if r.get("status") == "done"]
        a: dict[str, Any] = {"case": case, "n": len(done), "n_failed": sum(r.get("status") == "failed" for r in rs)}
        a.update({k: rs[0].get(k) for k in CONFIG_FIELDS})
        keys = [k for k in dict.fromkeys(k for r in done for k in r) if k not in skip]
        for k in keys:
            vals = [r.get(k) for r in done]
            if not vals or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
                continue
            n = len(vals)
            mean = math.fsum(vals) / n
            a[f"{k}_mean"] = mean
            a[f"{k}_std"] = math.sqrt(math.fsum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else None
        if done:
            a["narrow_failures_total"] = sum(int(r.get("narrow_failures") or 0) for r in done)
            a["devices"] = ", ".join(sorted({str(r.get("device")) for r in done}))
        out.append(a)
    return out


def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    tmp = path.with_suffix(f".csv.{os.getpid()}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    os.replace(tmp, path)


def write_tables(study: Study) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Rewrite ``study.csv``, ``study_mean.csv`` and ``study.json`` from the run directories; returns (rows,
    aggregate)."""
    rows = [_row(study, t) for t in study.tasks()]
    agg = aggregate(rows)
    study.out.mkdir(parents=True, exist_ok=True)
    _write_csv(study.out / "study.csv", rows)
    _write_csv(study.out / "study_mean.csv", agg)
    doc = {"study": study.name, "varying": study.varying, "seeds": study.seeds, "rows": rows, "aggregate": agg}
    tmp = study.out / f"study.json.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(doc, indent=1, default=float))
    os.replace(tmp, study.out / "study.json")
    return rows, agg


# ---------------------------------------------------------------------------------------------------- the study
def _order(tasks: Sequence[Task]) -> list[Task]:
    """Seed by seed, and within a seed the longest run first (a tall column before a short one, blocky before
    round): a study stopped part-way then has every case of its first seeds, and the last slot to finish does not
    start the longest run last."""
    seeds = sorted({t.seed for t in tasks})

    def key(t: Task) -> tuple[int, float]:
        c = load_config(t.config).sections
        h = c["tube"]["height"] if c["run"]["kind"] == "tube" else c["column"]["height"]
        return seeds.index(t.seed), -h * c["column"]["length"] * (1.0 + 0.2 * (c["shape"]["blockiness"] - 2.0))

    return sorted(tasks, key=key)


class _Reporter:
    """One line per finished run and an overall progress line with an ETA, on stderr."""

    def __init__(self, total: int, enabled: bool, stream=None) -> None:
        self.total, self.enabled = total, enabled
        self.stream = stream or sys.stderr
        self.done = self.failed = self.skipped = 0
        self.t0 = time.perf_counter()

    def __call__(self, outcome: Mapping[str, Any], row: Mapping[str, Any]) -> None:
        st = outcome["status"]
        self.done += 1
        self.failed += st == "failed"
        self.skipped += st == "skipped"
        if not self.enabled:
            return
        if st == "interrupted":
            return
        if st == "failed":
            msg = f"FAILED after {outcome['attempts']} attempts: {outcome['error'].splitlines()[0][:200]}"
        else:
            tube = "runout_radius" in row
            lf, hf = row.get("runout_radius" if tube else "runout_distance"), row.get("deposit_height")
            res = f"{'R_f' if tube else 'L_f'} = {lf:.4f} m" if isinstance(lf, float) else ""
            res += f"  H_f = {hf:.4f} m" if isinstance(hf, float) else ""
            wall = f"{row.get('wall_time_s') or 0.0:.1f} s"
            msg = f"{'(already done) ' if st == 'skipped' else ''}{row.get('device')}  {wall}  {res}"
        self.stream.write(f"[{self.done}/{self.total}] {outcome['case']} seed {outcome['seed']}: {msg}\n")
        ran = self.done - self.skipped
        el = time.perf_counter() - self.t0
        left = self.total - self.done
        eta = f"ETA {el / ran * left:,.0f} s" if ran and left else ("done" if not left else "ETA ?")
        frac = self.done / max(self.total, 1)
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        self.stream.write(f"[study] [{bar}] {self.done}/{self.total}, {self.failed} failed, {el:,.0f} s, {eta}\n")
        self.stream.flush()


@dataclass
class StudyResult:
    """What :func:`run_study` returns: the table rows, the aggregated rows and the count of the runs asked for
    (``only``, ``seeds``) that did not finish."""

    out: Path
    rows: list[dict[str, Any]]
    aggregate: list[dict[str, Any]]
    failed: int


def _lock(out: Path):
    """An exclusive lock on the study directory (two studies writing one directory would corrupt its runs)."""
    import fcntl

    f = open(out / ".study.lock", "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise StudyError(f"{out} is in use by another sqwarp study") from None
    return f


def run_study(
    study_file: str | os.PathLike,
    out: str | os.PathLike,
    *,
    executor: LocalExecutor | DaskExecutor | None = None,
    progress: bool = True,
    only: Iterable[str] | None = None,
    seeds: Iterable[int] | None = None,
    tables_only: bool = False,
) -> StudyResult:
    """Run (or continue) a study: validate everything, then run every unfinished case and seed, then write the
    tables. ``only``: case names to run, ``seeds``: seeds to run (the others keep their state and rows);
    ``tables_only``: run nothing, only rewrite the tables from the run directories as they are (e.g. after copying
    in runs made elsewhere). Raises StudyError on bad input before anything is written."""
    study = load_study(study_file, out)
    check_study_dir(study)
    names = set(only) if only is not None else None
    if names is not None and (unknown := names - {c.name for c in study.cases}):
        raise StudyError(f"--only: no such case: {', '.join(sorted(unknown))}")
    wanted = set(seeds) if seeds is not None else None
    if wanted is not None and (unknown := wanted - {t.seed for t in study.tasks()}):
        raise StudyError(f"--seeds: no case of the study has seed {', '.join(map(str, sorted(unknown)))}")
    if tables_only:  # no run, no lock: the tables are a function of the run directories
        rows, agg = write_tables(study)
        return StudyResult(out=study.out, rows=rows, aggregate=agg, failed=sum(r["status"] != "done" for r in rows))
    executor = executor or LocalExecutor()
    study.out.mkdir(parents=True, exist_ok=True)
    lock = _lock(study.out)
    try:
        (study.out / "study.toml").write_text(study.source)
        tasks = [
            t for t in study.tasks() if (names is None or t.case in names) and (wanted is None or t.seed in wanted)
        ]
        rep = _Reporter(len(tasks), progress)
        if progress:
            sys.stderr.write(
                f"study {study.name}: {len(study.cases)} cases, {len(study.tasks())} runs; "
                f"{len(tasks)} to run on {executor.description} -> {study.out}\n"
            )
        by_key = {(t.case, t.seed): t for t in tasks}
        _STOPPING.clear()
        try:
            executor.map(_order(tasks), lambda o: rep(o, _row(study, by_key[(o["case"], o["seed"])])))
        except KeyboardInterrupt:
            _STOPPING.set()  # the worker processes got the same signal; what finished is in the tables
            write_tables(study)
            raise
        rows, agg = write_tables(study)
    finally:
        lock.close()
    asked = {(t.case, t.seed) for t in tasks}  # --only / --seeds: the runs not asked for do not count
    failed = sum(r["status"] != "done" for r in rows if (r["case"], r["seed"]) in asked)
    return StudyResult(out=study.out, rows=rows, aggregate=agg, failed=failed)


# ---------------------------------------------------------------------------------------------------------- CLI
def add_study_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``sqwarp study``."""
    p.add_argument("study_file", help="study TOML (base config, cases, seeds)")
    p.add_argument("--out", required=True, help="study directory (runs/, logs/, study.csv, study.json)")
    ex = p.add_mutually_exclusive_group()
    ex.add_argument("--local", action="store_true", help="worker pool on this host (default)")
    ex.add_argument("--dask", metavar="ADDRESS", default=None, help="submit to a Dask distributed scheduler")
    p.add_argument("--device", default=None, help="local workers: cuda (one per visible GPU) or cpu")
    p.add_argument("--per-gpu", type=int, default=1, help="local workers sharing one GPU (default 1)")
    p.add_argument("--workers", type=int, default=None, help="local CPU workers (default: the number of cores)")
    p.add_argument("--only", nargs="+", default=None, help="run only these cases")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="run only these seeds")
    p.add_argument(
        "--tables-only", action="store_true", help="run nothing: rewrite the tables from the run directories"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def study_main(args: argparse.Namespace) -> int:
    """Entry of ``sqwarp study``: 0 when every run finished, 1 when some failed, 2 on bad input."""
    try:
        if args.per_gpu < 1 or (args.workers is not None and args.workers < 1):
            raise StudyError("--per-gpu and --workers must be at least 1")
        if args.tables_only:
            res = run_study(args.study_file, args.out, tables_only=True)
        else:
            ex = DaskExecutor(args.dask) if args.dask else LocalExecutor(args.device, args.per_gpu, args.workers)
            res = run_study(
                args.study_file, args.out, executor=ex, progress=not args.quiet, only=args.only, seeds=args.seeds
            )
    except StudyError as exc:
        print(f"sqwarp: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        from sqwarp.runner import exit_status

        print(f"\nsqwarp: study interrupted; run the same command again to continue ({args.out})", file=sys.stderr)
        return exit_status(exc)
    done = sum(r["status"] == "done" for r in res.rows)
    failed = sum(r["status"] == "failed" for r in res.rows)
    print(f"{done}/{len(res.rows)} runs done, {failed} failed: {res.out / 'study.csv'}, {res.out / 'study.json'}")
    return 0 if res.failed == 0 or args.tables_only else 1


__all__ = [
    "Case",
    "DaskExecutor",
    "LocalExecutor",
    "Study",
    "StudyError",
    "StudyResult",
    "Task",
    "aggregate",
    "apply_overrides",
    "execute_task",
    "load_study",
    "run_study",
    "study_main",
    "worker_main",
    "write_tables",
]
