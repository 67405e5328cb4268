# SPDX-License-Identifier: Apache-2.0
"""``--resume`` is exact: a finished run is left untouched, a changed config is refused before anything is written,
there must be something to resume, ``--resume --overwrite`` is refused, and a partial run continues to the result
of the uninterrupted run; plus the energy metrics of the summary. Python API and CLI, tiny column on the CPU."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_run import _tiny

from sqwarp.cli import main
from sqwarp.config import dumps_toml, load_config
from sqwarp.io.h5 import read_checkpoint, read_checkpoint_meta, write_checkpoint
from sqwarp.runner import (
    ConfigMismatchError,
    RunAborted,
    RunDirError,
    config_differences,
    run,
    run_state,
    stored_config,
)

ENERGY_KEYS = (
    "energy_balance_error",
    "final_potential_ratio",
    "peak_kinetic_translational_ratio",
    "peak_kinetic_time",
    "dissipated_ratio",
    "collapse_duration",
)


@pytest.fixture(scope="module")
def finished(tmp_path_factory, device):
    """One uninterrupted tiny run, shared (read-only) by the tests."""
    return run(_tiny(device), out=tmp_path_factory.mktemp("resume") / "finished", device=device, progress=False)


@pytest.fixture(scope="module")
def partial(tmp_path_factory, device) -> Path:
    """A tiny run killed after its second checkpoint (t = 0.05 s); tests that resume it work on a copy."""
    out = tmp_path_factory.mktemp("resume") / "partial"
    with pytest.raises(RunAborted):
        run(_tiny(device), out=out, device=device, progress=False, abort_after_checkpoints=2)
    return out


def _snapshot(d: Path) -> dict[str, tuple[int, bytes]]:
    """Every file under ``d``: relative path -> (mtime [ns], contents)."""
    return {str(p.relative_to(d)): (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(d.rglob("*")) if p.is_file()}


def _cli(cfg: dict, out: Path, tmp_path: Path, device: str, *extra: str) -> int:
    path = tmp_path / "config.toml"
    path.write_text(dumps_toml(cfg))
    return main(["run", str(path), "--out", str(out), "--device", device, "--quiet", "--resume", *extra])


def test_resume_finished_run_is_untouched(finished, tmp_path, device, capsys):
    """Reference: the finished run directory before the resume (every file's mtime and bytes, and summary.json).
    Resuming it, through the API and then the CLI, returns the existing summary and metrics and writes nothing:
    exact, since nothing may be written at all (a rewrite would change an mtime, a different result the bytes)."""
    out = finished.out
    before = _snapshot(out)
    assert run_state(out) == "finished"
    res = run(_tiny(device), out=out, device=device, progress=False, resume=True)
    summary = json.loads((out / "summary.json").read_text())
    assert res.already_finished and res.out == out
    assert res.summary == summary and res.metrics == summary["metrics"]
    assert _cli(_tiny(device), out, tmp_path, device) == 0
    printed = capsys.readouterr()
    assert "L_f = " in printed.out and f"run directory: {out}" in printed.out
    assert "finished already" in printed.err
    assert _snapshot(out) == before


def test_resume_refuses_changed_config(finished, partial, tmp_path, device, capsys):
    """Reference: the run's own resolved config (stored in the checkpoint meta) against the given one with
    material.friction 0.5 -> 0.3 and time.end_time 0.3 -> 0.35. Resume of the finished and of the partial run is
    refused (API: ConfigMismatchError listing exactly those two keys with both values; CLI: exit 2, the message on
    stderr), and no file changes (mtimes and bytes compared: exact). An unchanged config has no differences."""
    changed = _tiny(device)
    changed["material"]["friction"] = 0.3
    changed["time"]["end_time"] = 0.35
    expected = {("material.friction", 0.5, 0.3), ("time.end_time", 0.3, 0.35)}
    assert config_differences(load_config(_tiny(device)), load_config(_tiny(device))) == []
    assert set(config_differences(load_config(_tiny(device)), load_config(changed))) == expected
    for out in (finished.out, partial):
        before = _snapshot(out)
        with pytest.raises(ConfigMismatchError) as err:
            run(changed, out=out, device=device, progress=False, resume=True)
        assert set(err.value.differences) == expected and err.value.source == out / "checkpoint.h5"
        msg = str(err.value)
        assert f"({out / 'checkpoint.h5'})" in msg and "material.friction: 0.5 (run) != 0.3 (given)" in msg
        assert "time.end_time: 0.3 (run) != 0.35 (given)" in msg
        assert _cli(changed, out, tmp_path, device) == 2
        assert "material.friction: 0.5 (run) != 0.3 (given)" in capsys.readouterr().err
        assert _snapshot(out) == before


def test_stored_config_sources(finished, partial, tmp_path, device):
    """Reference: ``load_config(TINY).to_dict()``, the resolved config the runs were started with. stored_config
    reads it back equal (exact: TOML and JSON round-trip floats by repr) from the checkpoint meta, from
    summary.json for a finished run whose checkpoint has no "config" and from result.h5's ``config`` attribute
    for such an older checkpoint of a partial run."""
    want = load_config(_tiny(device)).to_dict()
    for out, fallback in ((finished.out, "summary"), (partial, "result")):
        assert stored_config(out) == want
        old = tmp_path / fallback
        shutil.copytree(out, old)
        arrays, meta = read_checkpoint(old / "checkpoint.h5")
        del meta["config"]  # as a checkpoint of an earlier version
        write_checkpoint(old / "checkpoint.h5", arrays, meta)
        assert stored_config(old) == want
    assert stored_config(tmp_path / "nowhere") is None


def test_key_added_since_is_no_difference(finished, tmp_path, device):
    """A run made before a config key existed (its stored config lacks ``output.vtk_contacts``) resumes: the
    stored config is resolved by this version's schema, the new key takes its default, and the run is equal to
    the given config (reference: ``load_config(TINY)``, exact dict equality); a key changed by the user still
    differs."""
    old = tmp_path / "old"
    shutil.copytree(finished.out, old)
    arrays, meta = read_checkpoint(old / "checkpoint.h5")
    cfg = load_config(_tiny(device)).to_dict()
    del cfg["output"]["vtk_contacts"]
    meta["config"] = dumps_toml(cfg)
    write_checkpoint(old / "checkpoint.h5", arrays, meta)
    assert stored_config(old) == load_config(_tiny(device)).to_dict()
    assert run(_tiny(device), out=old, device=device, progress=False, resume=True).already_finished
    changed = _tiny(device)
    changed["material"]["friction"] = 0.25
    with pytest.raises(ConfigMismatchError, match="material.friction"):
        run(changed, out=old, device=device, progress=False, resume=True)


def test_resume_needs_something_to_resume(tmp_path, device):
    """Reference: the directory states. --resume on a missing or empty directory (API: RunDirError "nothing to
    resume"; CLI: exit 2) creates nothing; on a non-empty directory without checkpoint.h5 (killed during
    deposition) the error names checkpoint.h5 and the directory is left as it was (exact comparisons)."""
    missing, empty, incomplete = tmp_path / "missing", tmp_path / "empty", tmp_path / "incomplete"
    empty.mkdir()
    incomplete.mkdir()
    (incomplete / "prepared.h5.tmp").write_bytes(b"half a deposition")
    assert [run_state(d) for d in (missing, empty, incomplete)] == ["missing", "missing", "incomplete"]
    for d, match in ((missing, "nothing to resume"), (empty, "nothing to resume"), (incomplete, "checkpoint.h5")):
        before = _snapshot(d) if d.exists() else None
        with pytest.raises(RunDirError, match=match):
            run(_tiny(device), out=d, device=device, progress=False, resume=True)
        assert _cli(_tiny(device), d, tmp_path, device) == 2
        assert (_snapshot(d) if d.exists() else None) == before


def test_existing_run_directory_from_python_names_the_arguments(finished, tmp_path, device):
    """Reference: the README's order of use (the demo command writes runs/demo, then the Python example runs).
    From Python, a finished run directory given again without resume or overwrite is refused naming the
    arguments run() takes (``resume=True``, ``overwrite=True``), not only the command line's flags; and the
    README's Python example writes a directory of its own, not the one its first command has just written."""
    import re
    from pathlib import Path

    with pytest.raises(RunDirError) as ei:
        run(_tiny(device), out=finished.out, device=device, progress=False)
    assert "resume=True" in str(ei.value) and "overwrite=True" in str(ei.value) and "--resume" in str(ei.value)
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    demo_out = re.search(r"sqwarp demo --out (\S+)", readme).group(1)
    py_outs = re.findall(r'sqwarp\.run\([^)]*out="([^"]+)"', readme)
    assert py_outs and demo_out not in py_outs, (demo_out, py_outs)


def test_resume_with_overwrite_refused(finished, tmp_path, device):
    """Reference: the finished run directory before (mtimes and bytes of every file). --resume with --overwrite
    is refused by the API (RunDirError) and the CLI (exit 2) before anything happens: overwrite would otherwise
    delete the run, so the directory being unchanged (exact comparison) shows that nothing happened."""
    out = finished.out
    before = _snapshot(out)
    with pytest.raises(RunDirError, match="exclude each other"):
        run(_tiny(device), out=out, device=device, progress=False, resume=True, overwrite=True)
    assert _cli(_tiny(device), out, tmp_path, device, "--overwrite") == 2
    assert _snapshot(out) == before


def test_resume_partial_run_continues(finished, partial, tmp_path, device):
    """Reference: the uninterrupted run. Two copies of the partial run (killed after its checkpoint at t = 0.05 s),
    resumed through the API and the CLI, end with the same final frame, the same /series (every sample) and the
    same metrics, energy metrics included, as the uninterrupted run: bitwise, since CPU runs are deterministic,
    the checkpoint holds every persistent array and the series up to the checkpoint are read back from result.h5
    exactly. The summary's wall time is the first session's (to its checkpoint) plus the resumed one's."""
    api, cli = tmp_path / "api", tmp_path / "cli"
    shutil.copytree(partial, api)
    shutil.copytree(partial, cli)
    wall_first = read_checkpoint_meta(partial / "checkpoint.h5")["wall_time_s"]
    res = run(_tiny(device), out=api, device=device, progress=False, resume=True)
    assert _cli(_tiny(device), cli, tmp_path, device) == 0
    with h5py.File(finished.out / "result.h5", "r") as a:
        ref = {k: a["series"][k][...] for k in a["series"]}
        ref_frame = {k: a["frames"][k][-1] for k in ("position", "quaternion", "velocity", "angular_velocity")}
    for out in (api, cli):
        summary = json.loads((out / "summary.json").read_text())
        assert summary["run"]["resumed"] is True and not res.already_finished
        assert summary["metrics"] == finished.metrics
        run_info = summary["run"]
        assert run_info["wall_time_s"] == pytest.approx(wall_first + run_info["session_wall_time_s"], rel=1e-12)
        with h5py.File(out / "result.h5", "r") as b:
            assert sorted(b["series"]) == sorted(ref)
            for k, v in ref.items():
                assert np.array_equal(b["series"][k][...], v), k
            for k, v in ref_frame.items():
                assert np.array_equal(b["frames"][k][-1], v), k
    assert res.metrics == finished.metrics


def _datasets(path: Path) -> dict[str, np.ndarray]:
    """Every dataset of an HDF5 file: path -> values."""
    out: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.update({name: obj[...]}) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_resume_in_deposition_continues_exactly(finished, tmp_path, device):
    """Reference: the uninterrupted run. Runs killed in each of the three settling stages of the deposition
    (after a periodic deposition checkpoint in stage 1 at t = 0.05 s, in stage 2 at t = 0.15 s, and at the
    checkpoint that starts stage 3) resume from that checkpoint and end with every dataset of prepared.h5 and
    result.h5, the metrics and each stage's simulated time, kinetic/potential ratio, convergence and failure
    count equal to the uninterrupted run's: bitwise (NaN = NaN in the empty cells of the velocity fields), since
    CPU runs are deterministic and the deposition checkpoint holds the state, the contact arrays and the stage's
    start time and counters. Before the resume the directory is "partial" and the checkpoint says where it is."""
    ref_prep, ref_res = _datasets(finished.out / "prepared.h5"), _datasets(finished.out / "result.h5")
    ref_stages = finished.summary["preparation"]["stages"]
    seen = set()
    for k in (2, 9, 10):
        out = tmp_path / f"k{k}"
        with pytest.raises(RunAborted, match="deposition checkpoints"):
            run(_tiny(device), out=out, device=device, progress=False, abort_after_deposition_checkpoints=k)
        meta = read_checkpoint_meta(out / "checkpoint.h5")
        assert meta["phase"] == "deposition" and run_state(out) == "partial"
        seen.add(meta["stage"])
        res = run(_tiny(device), out=out, device=device, progress=False, resume=True)
        assert res.summary["run"]["resumed"] is True
        assert res.metrics == finished.metrics
        for ref, got in ((ref_prep, _datasets(out / "prepared.h5")), (ref_res, _datasets(out / "result.h5"))):
            assert sorted(got) == sorted(ref)
            for name, v in ref.items():
                assert np.array_equal(got[name], v, equal_nan=True), (k, name)
        stages = res.summary["preparation"]["stages"]
        for a, b in zip(stages, ref_stages, strict=True):
            assert {key: a[key] for key in a if key != "wall_time_s"} == {
                key: b[key] for key in b if key != "wall_time_s"
            }
    assert seen == {0, 1, 2}  # one checkpoint in each stage


def test_resume_after_final_checkpoint(finished, tmp_path, device):
    """Reference: the uninterrupted run. A run killed after its last checkpoint but before summary.json (a copy
    of the finished run without it: the final checkpoint, marked with its stop reason; and the same without the
    mark, as the periodic checkpoint at the end step is) resumes without simulating further: the same stop
    reason, metrics (the deposit from the contact pairs stored in the checkpoint), frames (no duplicate of the
    final one) and series as the uninterrupted run, compared exactly (nothing is recomputed but from the same
    stored values)."""
    for marked in (True, False):
        out = tmp_path / f"marked_{marked}"
        shutil.copytree(finished.out, out)
        (out / "summary.json").unlink()
        if not marked:
            arrays, meta = read_checkpoint(out / "checkpoint.h5")
            meta["stop_reason"] = None
            write_checkpoint(out / "checkpoint.h5", arrays, meta)
        assert run_state(out) == "partial"
        res = run(_tiny(device), out=out, device=device, progress=False, resume=True)
        assert res.summary["stop_reason"] == finished.summary["stop_reason"]
        assert res.summary["run"]["steps"] == finished.summary["run"]["steps"]
        assert res.metrics == finished.metrics
        with h5py.File(finished.out / "result.h5", "r") as a, h5py.File(out / "result.h5", "r") as b:
            assert np.array_equal(a["frames/time"][...], b["frames/time"][...])
            assert np.array_equal(a["series/time"][...], b["series/time"][...])


def test_energy_metrics(finished):
    """Reference: the energy metrics recomputed with numpy from result.h5's /series and E_p0 (the metric
    initial_potential_energy). Equal up to float round-off (rtol 1e-12; in practice bitwise): the runner computes
    them from the very samples it wrote (float64 in memory and in the file) with the same formula, so only the
    order of the floating-point operations could differ. Also: summary.json, the RunResult and result.h5's
    /metrics hold the same values, and the values are physical (energy closes within 1 %, the column fell)."""
    m = json.loads((finished.out / "summary.json").read_text())["metrics"]
    with h5py.File(finished.out / "result.h5", "r") as f:
        s = {k: f["series"][k][...] for k in f["series"]}
        stored = {k: f["metrics"].attrs[k] for k in ENERGY_KEYS}
    E_p0 = m["initial_potential_energy"]
    assert E_p0 == pytest.approx(s["potential_energy"][0], rel=1e-12)
    E = (
        s["potential_energy"]
        + s["kinetic_energy_translational"]
        + s["kinetic_energy_rotational"]
        + s["dissipated_energy"]
        + s["elastic_energy"]
        - s["wall_work"]
    )
    i = int(np.argmax(s["kinetic_energy_translational"]))
    want = {
        "energy_balance_error": np.max(np.abs(E - E[0])) / E_p0,
        "final_potential_ratio": s["potential_energy"][-1] / E_p0,
        "peak_kinetic_translational_ratio": s["kinetic_energy_translational"][i] / E_p0,
        "peak_kinetic_time": s["time"][i],
        "dissipated_ratio": s["dissipated_energy"][-1] / E_p0,
        "collapse_duration": s["time"][-1],
    }
    for k, v in want.items():
        assert m[k] == pytest.approx(v, rel=1e-12, abs=0.0), k
        assert finished.metrics[k] == m[k] == stored[k], k
    assert m["collapse_duration"] == finished.summary["run"]["simulated_time_s"]
    assert 0 < m["energy_balance_error"] < 1e-2 and 0 < m["final_potential_ratio"] < 1
    assert 0 < m["peak_kinetic_time"] < m["collapse_duration"] and m["dissipated_ratio"] > 0.05
