# SPDX-License-Identifier: Apache-2.0
"""``sqwarp study``: expansion and up-front validation of study files, the local executor (skip, resume, retry,
kill and restart) and the Dask executor with a worker killed mid-case, on tiny CPU columns.

References: the study file itself (the expanded cases are the product it names, exactly), the run directories
(each table row is its run's summary.json, verbatim), numpy's mean and sample standard deviation (the aggregated
table), and an uninterrupted study (a killed and restarted one must end with the same set of finished runs,
each exactly once, the finished ones untouched).
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_run import TINY

from sqwarp.cli import main
from sqwarp.config import dumps_toml
from sqwarp.study import LocalExecutor, StudyError, load_study, run_study

ROOT = Path(__file__).resolve().parent.parent


def _write_study(tmp: Path, body: str, base: dict | None = None) -> Path:
    """A base config (TINY on the CPU, shortened) and a study file naming it."""
    b = copy.deepcopy(base or TINY)
    b["time"]["end_time"] = 0.15
    b["rest"]["min_time"] = 0.15
    b["output"].update({"render_times": [], "checkpoint_interval": 0.05, "vtk": False})
    (tmp / "base.toml").write_text(dumps_toml(b))
    p = tmp / "study.toml"
    p.write_text('[study]\nname = "tiny"\nbase = "base.toml"\n' + body)
    return p


def test_jin2025_expands_to_the_papers_24_cases():
    """The shipped study file against the paper's case list (Jin, Ye & Sun 2025: A in {1/3, 1/2, 1, 2, 3} at B = 2,
    B in {2, 3, 4, 5} at A = 1, theta in {0, 45, 90, 135} at A3-B2, each short and tall): exactly those 24 cases,
    A1-B2 once although two series name it, every config valid; the tall and short columns differ in column.height
    as the paper's (0.06 and 0.18 m). Seeds: 3, and 5 for the short cases whose verdicts changed between two sets
    of seeds (the A series, B4 and B5, the orientation series); the elongated and flat random columns are inserted at
    random, the others from the lattice."""
    s = load_study(ROOT / "configs/study/jin2025.toml", "/nonexistent/study")
    names = [c.name for c in s.cases]
    want = {f"{h}_A{a}_B2" for h in ("short", "tall") for a in ("0.333", "0.5", "1", "2", "3")}
    want |= {f"{h}_A1_B{b}" for h in ("short", "tall") for b in (3, 4, 5)}
    want |= {f"{h}_A3_B2_theta{t}" for h in ("short", "tall") for t in (0, 45, 90, 135)}
    assert len(names) == len(set(names)) == 24 and set(names) == want
    five = {f"short_A{a}_B2" for a in ("0.333", "0.5", "2", "3")} | {"short_A1_B4", "short_A1_B5"}
    five |= {f"short_A3_B2_theta{t}" for t in (0, 45, 90, 135)}
    assert s.seeds == [1, 2, 3] and {c.name: c.seeds or (1, 2, 3) for c in s.cases} == {
        n: (1, 2, 3, 4, 5) if n in five else (1, 2, 3) for n in names
    }
    assert len(s.tasks()) == 3 * 24 + 2 * len(five)
    random = {f"{h}_A{a}_B2" for h in ("short", "tall") for a in ("0.333", "0.5", "2", "3")}
    random |= {f"{h}_A3_B2_theta{t}" for h in ("short", "tall") for t in (0, 45, 90, 135)}
    assert {c.name for c in s.cases if c.overrides.get("deposition.insertion") == "random"} == random
    by = {c.name: c.overrides for c in s.cases}
    assert by["tall_A0.333_B2"]["column.height"] == 0.18 and by["short_A0.333_B2"]["column.height"] == 0.06
    assert by["tall_A0.333_B2"]["shape.aspect_ratio"] == pytest.approx(1.0 / 3.0, rel=1e-15)
    assert by["short_A3_B2_theta135"]["column.orientation"] == 135.0
    assert by["short_A1_B5"]["column.orientation"] == "random"
    assert not Path("/nonexistent/study").exists()  # loading validates, it writes nothing
    m = load_study(ROOT / "configs/study/man2021.toml", "/nonexistent/study")
    assert [c.name for c in m.cases] == ["man2021_cubes_tube"] and len(m.tasks()) == 3


def test_group_seeds_and_seed_selection(tmp_path):
    """A group's own ``seeds`` replace the study's for its cases (reference: the study file, exactly), bad group
    seeds are refused naming ``group[k].seeds``, and ``run_study(seeds=...)`` (``sqwarp study --seeds``) runs only
    the asked seeds of the asked cases: it reports no failure for the runs it was not asked for, whose rows stay
    pending, and refuses a seed no case has."""
    body = (
        'seeds = [1]\n[[group]]\nname = "a{friction}"\nseeds = [2, 3]\n[group.vary]\n"material.friction" = [0.5]\n'
        '[[group]]\nname = "b{friction}"\n[group.vary]\n"material.friction" = [0.4]\n'
    )
    p = _write_study(tmp_path, body)
    s = load_study(p, tmp_path / "out")
    assert [(t.case, t.seed) for t in s.tasks()] == [("a0.5", 2), ("a0.5", 3), ("b0.4", 1)]
    bad = _write_study(tmp_path, body.replace("seeds = [2, 3]", "seeds = [2, 2]"))
    with pytest.raises(StudyError, match=r"group\[0\]\.seeds"):
        load_study(bad, tmp_path / "out")
    p = _write_study(tmp_path, body)
    with pytest.raises(StudyError, match="--seeds"):
        run_study(p, tmp_path / "out", executor=LocalExecutor("cpu", workers=1), progress=False, seeds=[7])
    res = run_study(p, tmp_path / "out", executor=LocalExecutor("cpu", workers=1), progress=False, seeds=[1])
    assert res.failed == 0
    assert {(r["case"], r["seed"]): r["status"] for r in res.rows} == {
        ("a0.5", 2): "pending",
        ("a0.5", 3): "pending",
        ("b0.4", 1): "done",
    }


def test_lattice_study_changes_only_the_insertion():
    """configs/study/jin2025_lattice.toml, the other side of the preparation experiment, against jin2025.toml: the
    same 16 elongated and flat cases by name (the aspect-ratio series' A != 1 and the orientation series), seeds
    1-3 (1-5 for the short orientation series, as in jin2025), and each run's config equal to jin2025's but
    deposition.insertion (lattice instead of random) and, for the tall A3-B2 columns, the longer first settling
    stage their 2.95 m lattice needs (deposition.max_time 1.2 s). Exact comparison of the expanded configs."""
    lat = load_study(ROOT / "configs/study/jin2025_lattice.toml", "/nonexistent/study")
    main_ = {(t.case, t.seed): t.config for t in load_study(ROOT / "configs/study/jin2025.toml", "/x").tasks()}
    assert len(lat.cases) == 16 and len(lat.tasks()) == 3 * 16 + 2 * 4
    for t in lat.tasks():
        ref = copy.deepcopy(main_[(t.case, t.seed)])
        assert ref["deposition"].pop("insertion") == "random" and t.config["deposition"].pop("insertion") == "lattice"
        if t.case.startswith("tall_A3_B2"):
            assert (t.config["deposition"].pop("max_time"), ref["deposition"].pop("max_time")) == (1.2, 0.6)
        assert t.config == ref, t.case


def test_man2021_dt_changes_only_the_time_step():
    """configs/study/man2021_dt.toml against man2021.toml: the same case and seeds with dt halved (2e-5 -> 1e-5 s)
    and quartered (5e-6 s) and nothing else changed, so a change of the energy-balance error between the same seeds
    is the time step's (R_f changes by realisation too: the column settles differently at another step). Exact
    comparison of TOML values."""
    steps = load_study(ROOT / "configs/study/man2021_dt.toml", "/nonexistent/study")
    base = load_study(ROOT / "configs/study/man2021.toml", "/nonexistent/study")
    ref = {t.seed: t for t in base.tasks()}
    assert [c.name for c in steps.cases] == ["man2021_cubes_tube_dt1e-5", "man2021_cubes_tube_dt5e-6"]
    assert {r.config["time"]["dt"] for r in ref.values()} == {2.0e-5}

    def without_dt_and_name(cfg: dict) -> dict:
        return {
            **{k: v for k, v in cfg.items() if k not in ("time", "run")},
            "time": {k: v for k, v in cfg["time"].items() if k != "dt"},
            "run": {k: v for k, v in cfg["run"].items() if k != "name"},
        }

    dts = {}
    for t in steps.tasks():
        dts.setdefault(t.case, set()).add(t.config["time"]["dt"])
        assert without_dt_and_name(t.config) == without_dt_and_name(ref[t.seed].config)
    assert sorted(t.seed for t in steps.tasks()) == [1, 1, 2, 2, 3, 3] == sorted(2 * list(ref))
    assert dts == {"man2021_cubes_tube_dt1e-5": {1.0e-5}, "man2021_cubes_tube_dt5e-6": {5.0e-6}}


def test_conservative_studies_change_only_the_contact_model():
    """The two conservative-model study files (the blocky Jin et al. cases, the Man et al. cubes) against the
    studies they are compared with: the same cases and seeds' configs except the two keys of the conservative
    model (common-normal geometry, contact radius kept from the onset), so a difference in the results is the
    contact model's. Exact comparison: the configs are the same TOML values, no arithmetic."""
    pairs = [("jin2025_conservative", "jin2025", "_conservative"), ("man2021_conservative", "man2021", "_conservative")]
    for cons_name, base_name, suffix in pairs:
        cons = load_study(ROOT / f"configs/study/{cons_name}.toml", "/nonexistent/study")
        base = load_study(ROOT / f"configs/study/{base_name}.toml", "/nonexistent/study")
        by = {c.name: c for c in base.cases}
        assert cons.cases
        for c in cons.cases:
            ref = by[c.name.removesuffix(suffix)]
            assert c.overrides["solver.contact_geometry"] == "common_normal"
            assert c.overrides["material.curvature_radius_update"] == "onset"
            model_keys = ("solver.contact_geometry", "material.curvature_radius_update")
            assert {k: v for k, v in c.overrides.items() if k not in model_keys} == {
                k: v for k, v in ref.overrides.items() if k not in model_keys
            }


@pytest.mark.parametrize(
    "body, needle",
    [
        ('seeds = [1, 1]\n[[group]]\nname = "x"\n', "study.seeds"),
        ('seeds = [1]\ncolour = 3\n[[group]]\nname = "x"\n', "study.colour"),
        ('seeds = [1]\n[[group]]\nname = "bad"\n[group.set]\n"shape.blockiness" = 1.0\n', "case bad (seed 1)"),
        (
            'seeds = [1]\n[[group]]\nname = "x{frction}"\n[group.vary]\n"material.frction" = [0.1, 0.2]\n',
            "material.frction",
        ),
        ('seeds = [1]\n[[group]]\nname = "x{A}"\n[group.vary]\n"material.friction" = [0.1]\n', "template"),
        (
            'seeds = [1]\n[[group]]\nname = "x"\n[group.set]\n"material.friction" = 0.1\n'
            '[[group]]\nname = "x"\n[group.set]\n"material.friction" = 0.2\n',
            "named twice",
        ),
    ],
)
def test_bad_study_is_rejected_before_anything_is_written(tmp_path, capsys, body, needle):
    """Every malformed study (duplicate seeds, unknown key, an invalid value in one case, a misspelt config key,
    a template field no entry fills, one name for two cases) exits 2 with a message naming the case or key, and
    the study directory is not created (README, "Bad input and failures": nothing is written)."""
    p = _write_study(tmp_path, body)
    with pytest.raises(StudyError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        load_study(p, tmp_path / "out")
    assert main(["study", str(p), "--out", str(tmp_path / "out"), "--device", "cpu", "--quiet"]) == 2
    assert needle.split(" (")[0] in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


STUDY2 = """seeds = [1, 2]
[[group]]
name = "mu{friction}"
[group.vary]
"material.friction" = [0.3, 0.6]
"""


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    """Two cases (friction 0.3, 0.6) x two seeds, two CPU workers."""
    tmp = tmp_path_factory.mktemp("study")
    p = _write_study(tmp, STUDY2)
    res = run_study(p, tmp / "out", executor=LocalExecutor("cpu", workers=2), progress=False)
    return p, res


def test_study_table_is_the_run_directories(tiny_study):
    """Every (case, seed) is a normal run directory and has one row; each row's metrics are its summary.json's,
    verbatim; the aggregated row is numpy's mean and sample standard deviation (ddof = 1) of the seeds, to
    float64 round-off (math.fsum against numpy's pairwise sum: 1e-15 relative)."""
    p, res = tiny_study
    out = res.out
    assert res.failed == 0 and len(res.rows) == 4
    assert sorted((r["case"], r["seed"]) for r in res.rows) == [("mu0.3", 1), ("mu0.3", 2), ("mu0.6", 1), ("mu0.6", 2)]
    doc = json.loads((out / "study.json").read_text())
    assert doc["varying"] == ["material.friction"] and len(doc["rows"]) == 4
    for r in res.rows:
        s = json.loads((out / r["run_dir"] / "summary.json").read_text())
        assert r["status"] == "done" and r["device"] == s["run"]["device"] == "CPU"
        assert r["runout_distance"] == s["metrics"]["runout_distance"]
        assert r["material.friction"] == s["config"]["material"]["friction"]
        assert s["config"]["run"]["seed"] == r["seed"] and s["config"]["run"]["name"] == r["case"]
    for a in res.aggregate:
        vals = np.array([r["runout_distance"] for r in res.rows if r["case"] == a["case"]])
        assert a["n"] == 2
        assert a["runout_distance_mean"] == pytest.approx(vals.mean(), rel=1e-15)
        assert a["runout_distance_std"] == pytest.approx(vals.std(ddof=1), rel=1e-12, abs=1e-18)
    header = (out / "study.csv").read_text().splitlines()[0].split(",")
    assert {"case", "seed", "material.friction", "runout_distance", "stop_reason", "device", "wall_time_s"} <= set(
        header
    )
    assert len((out / "study.csv").read_text().splitlines()) == 5
    assert len((out / "study_mean.csv").read_text().splitlines()) == 3


def test_study_rerun_skips_finished_runs(tiny_study, capsys):
    """Running a finished study again runs nothing: every file of every run directory keeps its bytes and
    modification time (the reference is the directory before the rerun), and the table is the same."""
    p, res = tiny_study
    before = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in (res.out / "runs").rglob("*") if f.is_file()}
    assert main(["study", str(p), "--out", str(res.out), "--device", "cpu", "--workers", "2"]) == 0
    err = capsys.readouterr().err
    assert err.count("(already done)") == 4
    after = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in (res.out / "runs").rglob("*") if f.is_file()}
    assert after == before
    assert json.loads((res.out / "study.json").read_text())["rows"] == json.loads(json.dumps(res.rows, default=float))


def test_slim_copy_is_a_finished_study(tiny_study, tmp_path):
    """A study directory carried between machines as slim runs (bench/study_slim.py: summary.json and a result.h5
    without frames) is a finished study: ``--tables-only`` rebuilds the same rows from it (the reference is the
    original study's table), and running the study there runs nothing."""
    sys.path.insert(0, str(ROOT / "bench"))
    import study_slim

    p, res = tiny_study
    study_slim.main(str(res.out), str(tmp_path / "slim"))
    (tmp_path / "slim" / "study.json").unlink()
    assert main(["study", str(p), "--out", str(tmp_path / "slim"), "--tables-only"]) == 0
    rows = json.loads((tmp_path / "slim" / "study.json").read_text())["rows"]
    assert rows == json.loads(json.dumps(res.rows, default=float))
    assert main(["study", str(p), "--out", str(tmp_path / "slim"), "--device", "cpu", "--quiet"]) == 0
    assert not list((tmp_path / "slim" / "runs").rglob("checkpoint.h5"))


def test_per_gpu_table(tmp_path):
    """bench/per_gpu_table.py on two hand-made passes. Reference: the arithmetic of its docstring, by hand: the
    K = 1 pass's runs took 30 (the first, compiling), 10 and 12 s, so t_1 = 11 s; the K = 3 pass ran 3 runs in a
    15 s makespan, so the gain is 3 x 11 / 15 = 2.2 and the rate 720 runs per hour (float round-off only: rel 1e-12).
    Only finished rows count, and the makespan is read from study_gpu.sh's last "study exit" line."""
    sys.path.insert(0, str(ROOT / "bench"))
    import per_gpu_table

    fields = ["case", "seed", "status", "wall_time_s", "device"]
    for k, rows in (
        (1, [(1, "done", 30.0), (2, "done", 10.0), (3, "done", 12.0)]),
        (3, [(1, "done", 15.0), (2, "done", 14.0), (3, "done", 13.0), (4, "pending", "")]),
    ):
        d = tmp_path / f"k{k}"
        d.mkdir()
        lines = [",".join(fields)] + [f"short_A1_B2,{seed},{st},{w},GPU" for seed, st, w in rows]
        (d / "study.csv").write_text("\n".join(lines) + "\n")
        (d / "study.log").write_text(f"study exit 130 after 99 s\nstudy exit 0 after {45 if k == 1 else 15.0} s\n")
    passes = {str(k): per_gpu_table.pass_record(tmp_path / f"k{k}", tmp_path / f"k{k}" / "study.log") for k in (1, 3)}
    passes["3m"] = passes["3"] | {"makespan_s": 11.0}  # the same runs under MPS, in 11 s: gain 3
    t = per_gpu_table.table(passes)
    assert t["passes"]["3m"]["mps"] and t["passes"]["3m"]["gain_vs_one_at_a_time"] == pytest.approx(3.0, rel=1e-12)
    assert t["t_1_s"] == pytest.approx(11.0, rel=1e-12)
    k3 = t["passes"]["3"]
    assert k3["runs"] == 3 and k3["makespan_s"] == 15.0
    assert k3["gain_vs_one_at_a_time"] == pytest.approx(2.2, rel=1e-12)
    assert k3["runs_per_hour"] == pytest.approx(720.0, rel=1e-12)
    assert t["passes"]["1"]["gain_vs_one_at_a_time"] is None


def test_study_refuses_a_directory_of_another_config(tiny_study, tmp_path, capsys):
    """A study directory whose runs were made with another config (here case mu0.6 asked again with friction 0.5) is
    refused before anything runs (exit 2), naming the case, the seed and the key; the runs are untouched."""
    _, res = tiny_study
    s_other = _write_study(
        tmp_path, STUDY2.replace('name = "mu{friction}"', 'name = "mu0.6"').replace("0.3, 0.6", "0.5")
    )
    assert main(["study", str(s_other), "--out", str(res.out), "--device", "cpu", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "mu0.6 (seed 1)" in err and "material.friction: 0.6 (run) != 0.5 (study)" in err
    assert res.out.joinpath("runs/mu0.6/seed1/summary.json").exists()


def test_failed_case_is_retried_once_then_reported(tmp_path, tiny_study):
    """A case that passes validation but fails at run time (its column.prepared file holds particles of another
    shape, which only the run can see) is tried twice, reported as failed with the error, and does not stop the
    study: the other case finishes and the study exits 1."""
    _, res = tiny_study
    prepared = res.out / "runs/mu0.3/seed1/prepared.h5"
    body = (
        f'seeds = [1]\n[[group]]\nname = "ok"\n[[group]]\nname = "bad"\n[group.set]\n"shape.blockiness" = 3.0\n'
        f'"column.prepared" = "{prepared}"\n'
    )
    p = _write_study(tmp_path, body)
    assert main(["study", str(p), "--out", str(tmp_path / "out"), "--device", "cpu", "--workers", "2", "--quiet"]) == 1
    rows = {r["case"]: r for r in json.loads((tmp_path / "out/study.json").read_text())["rows"]}
    assert rows["ok"]["status"] == "done"
    assert rows["bad"]["status"] == "failed" and rows["bad"]["attempts"] == 2
    assert "another shape" in rows["bad"]["error"]
    log = (tmp_path / "out/logs/bad_seed1.log").read_text()
    assert log.count(" start bad seed 1\n") == 2


def test_local_executor_waits_for_its_running_case_on_ctrl_c(tmp_path, monkeypatch, capsys):
    """Ctrl-C (a real SIGINT to the main thread, as a terminal sends) while one of two slots runs a case and the
    other has already ended (nothing left for it): ``LocalExecutor.map`` says it waits for 1 running case, does
    wait until that case has ended (its outcome reaches ``on_done``) and only then re-raises KeyboardInterrupt.
    The reference is the case itself, a stand-in for ``execute_task`` that returns only when the test releases it,
    after the interrupt. Deterministic: on CPython 3.11 a Ctrl-C that interrupts ``Thread.join`` marks the joined,
    still running thread as ended, and an executor that counted ``Thread.is_alive()`` found no running case here."""
    import sqwarp.study as st

    started, release = threading.Event(), threading.Event()

    def case(task, env=None):
        started.set()
        release.wait(30)
        return {"case": task.case, "seed": task.seed, "status": "done", "released": release.is_set()}

    monkeypatch.setattr(st, "execute_task", case)
    main_thread = threading.main_thread().ident

    def ctrl_c():
        started.wait(30)
        time.sleep(0.3)  # the main thread is in map's wait by now
        signal.pthread_kill(main_thread, signal.SIGINT)
        time.sleep(0.5)  # map must still be waiting; it cannot end before the case does
        release.set()

    task = st.Task(case="c", seed=1, out=str(tmp_path / "run"), config={}, log=str(tmp_path / "c.log"))
    outcomes = []
    st._STOPPING.clear()
    interrupter = threading.Thread(target=ctrl_c, daemon=True)
    interrupter.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            LocalExecutor("cpu", workers=2).map([task], outcomes.append)
    finally:
        release.set()
        interrupter.join(30)
        st._STOPPING.clear()
    assert outcomes == [{"case": "c", "seed": 1, "status": "done", "released": True}]
    assert "stopping: waiting for 1 running case to write a checkpoint" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the caller's Ctrl-C is given back


def _runs_state(out: Path) -> tuple[list[Path], list[Path]]:
    runs = [d for d in (out / "runs").glob("*/seed*") if d.is_dir()] if (out / "runs").exists() else []
    done = [d for d in runs if (d / "summary.json").exists()]
    partial = [d for d in runs if (d / "checkpoint.h5").exists() and not (d / "summary.json").exists()]
    return done, partial


def _workers(pid: int) -> list[int]:
    """The process ids of the study ``pid``'s worker processes (Linux /proc): its children that run
    ``worker_main``, not one just forked that has not yet exec'd (a copy of the study itself)."""
    out = []
    for t in Path(f"/proc/{pid}/task").iterdir():
        for c in (t / "children").read_text().split():
            with contextlib.suppress(OSError):
                if b"worker_main" in Path(f"/proc/{c}/cmdline").read_bytes():
                    out.append(int(c))
    return out


def _stopped(pid: int) -> bool:
    """Whether process ``pid`` exists and is stopped (state T in /proc/pid/stat; Linux)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] in ("T", "t")


def _hold_workers_mid_case(proc: subprocess.Popen, out: Path, timeout: float) -> list[int]:
    """Wait until the study ``proc`` has a finished run and one part-way, then stop (SIGSTOP) its workers and
    return their ids once at least one of them is held with a run still part-way. Stopping them is not enough
    alone: a worker can end (its run finished) between being listed and being stopped, and the next one is not
    listed until it has exec'd; then nothing would be held and the study's Ctrl-C would find no running case.
    Such a try lets the workers go (SIGCONT) and waits again."""
    t_end = time.time() + timeout
    while time.time() < t_end:
        assert proc.poll() is None, "the study ended before it could be interrupted"
        done, partial = _runs_state(out)
        if done and partial:
            workers = _workers(proc.pid)
            for w in workers:
                with contextlib.suppress(ProcessLookupError):  # one that has just ended
                    os.kill(w, signal.SIGSTOP)
            t_stop = time.time() + 2.0  # SIGSTOP is delivered asynchronously
            while not any(_stopped(w) for w in workers) and time.time() < t_stop:
                time.sleep(0.01)
            held = [w for w in workers if _stopped(w)]
            if held and _runs_state(out)[1]:
                return workers
            for w in workers:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(w, signal.SIGCONT)
        time.sleep(0.1)
    pytest.fail("no worker could be held with a finished and a partial run")


@pytest.mark.parametrize(
    "sig",
    [signal.SIGKILL, signal.SIGINT, "twice", "pid-SIGINT", "pid-SIGTERM"],
    ids=["SIGKILL", "SIGINT", "SIGINT-twice", "pid-SIGINT", "pid-SIGTERM"],
)
def test_killed_study_restarts_without_losing_work(tmp_path, sig):
    """The local executor killed (SIGKILL, as a scheduler would) or interrupted (SIGINT to its process group, as
    Ctrl-C in a terminal; once, so the workers finish their block and checkpoint, or twice, so the study stops at
    once and its workers die with it; or SIGINT or SIGTERM to the study's own pid alone, as ``kill`` and
    ``timeout`` send, which the study passes on to its workers) while one run is finished and another part-way: its
    worker processes end with it (no run directory changes afterwards); on one signal the study exits 130 (SIGINT)
    or 143 (SIGTERM), on two it dies by SIGINT (the shell's 130), and records no failure. After a signal to the pid,
    the table lists the part-way run as interrupted and resumable with its checkpoint's time, and its worker log
    ends in one line, not a traceback. The same command again skips the finished run (bytes unchanged), resumes
    the partial one from its checkpoint (its summary says resumed) and ends with every run exactly once in the
    table (the reference: the study's three (case, seed))."""
    body = 'seeds = [1, 2, 3]\n[[group]]\nname = "mu{friction}"\n[group.vary]\n"material.friction" = [0.5]\n'
    p = _write_study(tmp_path, body)
    base = (tmp_path / "base.toml").read_text().replace("end_time = 0.15", "end_time = 0.4")
    (tmp_path / "base.toml").write_text(base.replace("min_time = 0.15", "min_time = 0.4"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sqwarp.cli", "study", str(p), "--out", str(out), "--device", "cpu"]
    err = open(tmp_path / "study.err", "w")  # noqa: SIM115 - closed after the process ends
    proc = subprocess.Popen([*cmd, "--workers", "2", "--quiet"], cwd=ROOT, start_new_session=True, stderr=err)
    if sig == signal.SIGKILL:
        t_end = time.time() + 240
        while time.time() < t_end:
            done, partial = _runs_state(out)
            if done and partial:
                break
            assert proc.poll() is None, "the study ended before it could be killed"
            time.sleep(0.1)
        else:
            pytest.fail("no finished and partial run at the same time")
        os.killpg(proc.pid, sig)
    else:
        # a worker is held (SIGSTOP) mid-case while the Ctrl-C arrives, so the study is sure to find a running
        # case and to wait for it, whatever the scheduling: then either the workers go on (one Ctrl-C: they finish
        # their block and checkpoint) or a second Ctrl-C ends the wait at once (they die with the study)
        workers = _hold_workers_mid_case(proc, out, timeout=240)
        if sig == "pid-SIGTERM":
            os.kill(proc.pid, signal.SIGTERM)
        elif sig == "pid-SIGINT":
            os.kill(proc.pid, signal.SIGINT)
        else:
            os.killpg(proc.pid, signal.SIGINT)
        wait_msg = re.compile(r"stopping: waiting for [12] running cases? to write a checkpoint")
        t_end = time.time() + 30
        while not wait_msg.search((tmp_path / "study.err").read_text()) and time.time() < t_end:
            time.sleep(0.1)
        assert wait_msg.search((tmp_path / "study.err").read_text()), "the study did not say it waits"
        if sig == "twice":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            for w in workers:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(w, signal.SIGCONT)
    rc = proc.wait(timeout=120)
    # one Ctrl-C: the study unwinds and exits 130; a second one ends it by SIGINT at once (a shell reports 130)
    expected = {signal.SIGKILL: -signal.SIGKILL, signal.SIGINT: 130, "twice": -signal.SIGINT}
    assert rc == (expected | {"pid-SIGINT": 130, "pid-SIGTERM": 143})[sig]
    if sig != signal.SIGKILL:
        assert not list((out / "logs").glob("*.failed.json"))
    if str(sig).startswith("pid-"):
        rows = {(x["case"], x["seed"]): x for x in json.loads((out / "study.json").read_text())["rows"]}
        for d in _runs_state(out)[1]:
            row = rows[("mu0.5", int(d.name.removeprefix("seed")))]
            assert row["status"] == "interrupted"
            assert re.fullmatch(r"interrupted at (deposition stage [123]/3, )?t = [0-9.e-]+ s, resumable", row["error"])
            last = (out / "logs" / f"mu0.5_{d.name}.log").read_text().strip().splitlines()[-1]
            assert re.fullmatch(r"interrupted; checkpoint at .*, resumable", last), last
        assert not any("Traceback" in f.read_text() for f in (out / "logs").glob("*.log"))
    err.close()
    time.sleep(1.5)
    snap = {f: (f.stat().st_mtime_ns, f.stat().st_size) for f in (out / "runs").rglob("*") if f.is_file()}
    time.sleep(2.0)
    assert {f: (f.stat().st_mtime_ns, f.stat().st_size) for f in (out / "runs").rglob("*") if f.is_file()} == snap
    done, partial = _runs_state(out)
    finished = {d: (d / "summary.json").read_bytes() for d in done}
    assert partial, "no run was left part-way"
    r = subprocess.run([*cmd, "--workers", "2"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    for d, b in finished.items():
        assert (d / "summary.json").read_bytes() == b
    assert all(json.loads((d / "summary.json").read_text())["run"]["resumed"] is True for d in partial)
    rows = json.loads((out / "study.json").read_text())["rows"]
    assert sorted((x["case"], x["seed"]) for x in rows) == [("mu0.5", 1), ("mu0.5", 2), ("mu0.5", 3)]
    assert all(x["status"] == "done" for x in rows)


def test_dask_local_cluster_with_a_worker_killed(tmp_path):
    """The Dask executor on a LocalCluster of two single-thread worker processes, one of which is killed
    (SIGKILL) while its case is part-way: the scheduler reruns the case on a worker, which resumes it from the run
    directory; the table is complete, with each (case, seed) once, all done, and the killed case resumed."""
    distributed = pytest.importorskip("distributed")
    from sqwarp.study import DaskExecutor

    body = 'seeds = [1, 2, 3]\n[[group]]\nname = "mu{friction}"\n[group.vary]\n"material.friction" = [0.5]\n'
    p = _write_study(tmp_path, body)
    base = (tmp_path / "base.toml").read_text().replace("end_time = 0.15", "end_time = 0.4")
    (tmp_path / "base.toml").write_text(base.replace("min_time = 0.15", "min_time = 0.4"))
    out = tmp_path / "out"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc:
        with distributed.Client(lc) as client:
            pids = client.run(os.getpid)
            killed: list[str] = []

            def killer():
                t_end = time.time() + 240
                while time.time() < t_end and not killed:
                    _, partial = _runs_state(out)
                    proc = client.processing()
                    for addr, keys in proc.items():
                        if (
                            keys
                            and partial
                            and any(f"sqwarp-{d.parent.name}-{d.name}-" in str(k) for k in keys for d in partial)
                        ):
                            os.kill(pids[addr], signal.SIGKILL)
                            killed.append(addr)
                            return
                    time.sleep(0.1)

            import threading

            th = threading.Thread(target=killer, daemon=True)
            th.start()
            res = run_study(p, out, executor=DaskExecutor(client), progress=False)
            th.join(5)
    assert killed, "no worker was killed mid-case"
    assert sorted((x["case"], x["seed"]) for x in res.rows) == [("mu0.5", 1), ("mu0.5", 2), ("mu0.5", 3)]
    assert res.failed == 0
    resumed = [json.loads((out / x["run_dir"] / "summary.json").read_text())["run"]["resumed"] for x in res.rows]
    assert any(resumed)
