# SPDX-License-Identifier: Apache-2.0
"""A quiet, honest command line: no Warp start-up noise on the CPU, Ctrl-C that checkpoints and says how to resume,
configs without a [run] table refused, phases announced once, and an ETA to the stop condition (pure functions).
The CLI runs of the tiny column are subprocesses (a real SIGINT, Warp's own stderr), on the CPU."""

from __future__ import annotations

import copy
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from io import StringIO
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_run import TINY

from sqwarp.cli import main
from sqwarp.config import ConfigError, dumps_toml, load_config
from sqwarp.progress import Progress, estimate_stop_time, eta_seconds, format_eta


# ------------------------------------------------------------------------------------------------- ETA (pure)
def test_estimate_stop_time_extrapolates_exponential_decay():
    """Reference: for samples of an exact exponential v(t) = v0 exp(-k t), the log-linear fit is that exponential
    itself, so the predicted stop time is the closed form t* = ln(v0 / threshold) / k; exact up to the rounding
    of a few logs and sums (checked to 1e-12 relative). The other branches are fixed rules of the docstring:
    before min_time and without a threshold -> t_end; latest sample below the threshold -> now; no decay, too
    few samples, or a decay that ends after t_end -> t_end; never earlier than now."""
    v0, k, thr = 2.0, 12.0, 1e-4
    ts = [0.30 + 0.005 * i for i in range(10)]
    vs = [v0 * math.exp(-k * t) for t in ts]
    want = math.log(v0 / thr) / k
    got = estimate_stop_time(ts[-1], 5.0, ts, vs, thr, min_time=0.3)
    assert got == pytest.approx(want, rel=1e-12)
    assert estimate_stop_time(ts[-1], 5.0, ts, vs, thr, min_time=0.4) == 5.0  # before min_time: end_time
    assert estimate_stop_time(ts[-1], 5.0, ts, vs, None) == 5.0  # no rest criterion
    assert estimate_stop_time(ts[-1], 0.5, ts, vs, thr) == 0.5  # decay reaches the threshold after end_time
    assert estimate_stop_time(ts[-1], 5.0, ts, vs, vs[-1] * 1.0001) == ts[-1]  # below the threshold already
    assert estimate_stop_time(ts[-1], 5.0, ts, vs[::-1], thr) == 5.0  # rising: no decay to extrapolate
    assert estimate_stop_time(ts[1], 5.0, ts[:2], vs[:2], thr) == 5.0  # fewer than 3 samples
    assert estimate_stop_time(5.0, 5.0, ts, vs, thr) == 5.0  # at the end
    # a noisy tail whose fit would hit the threshold in the past is clamped to now
    assert estimate_stop_time(1.0, 5.0, [0.1, 0.2, 0.3], [1.0, 1e-2, 1e-3], 1e-2) == 1.0


def test_eta_seconds_and_progress_lines():
    """Reference: the ETA is the remaining simulated time over the measured simulated-time rate, here
    (0.9 - 0.3) s / ((0.3 - 0.1) s / 4 s wall) = 12 s, exact in binary up to one rounding (checked to 1e-12);
    None (shown ``--``) before any rate exists. The progress stream is compared as text: each phase message is
    written once, on its own line, and ends the status line before it (exact string checks)."""
    assert eta_seconds(0.3, 0.9, 0.1, 4.0) == pytest.approx(12.0, rel=1e-12)
    assert eta_seconds(0.1, 0.9, 0.1, 4.0) is None and eta_seconds(0.3, 0.9, 0.1, 0.0) is None
    assert eta_seconds(0.95, 0.9, 0.1, 4.0) == 0.0
    assert [format_eta(x) for x in (None, math.inf, 12.4, 600.0, 7200.0)] == ["--", "--", "12 s", "10 min", "2.0 h"]
    buf = StringIO()
    bar = Progress(stream=buf, min_interval=0.0)
    bar.phase("[gate] removed at t = 0 s")
    bar.update("collapse", 0.1, 1.0, 10)
    time.sleep(0.002)  # some wall time for a rate
    bar.update("collapse", 0.2, 1.0, 20, t_stop=0.5)
    bar.phase("[collapse] done")
    bar.done()
    text = buf.getvalue()
    lines = re.split(r"[\r\n]", text)
    assert lines.count("[gate] removed at t = 0 s") == 1 and lines.count("[collapse] done") == 1
    assert text.startswith("[gate] removed at t = 0 s\n\r[collapse] [")
    assert "ETA -- " in text and "(est. stop at t = 0.500 s)" in text
    assert text.endswith("\n[collapse] done\n")
    silent = StringIO()
    Progress(enabled=False, stream=silent).phase("x")
    assert silent.getvalue() == ""


# -------------------------------------------------------------------------------------------- [run] required
@pytest.mark.parametrize(
    "text",
    ["", "# only a comment\n", "[time]\ndt = 1.0e-5\n", '[study]\nname = "s"\nbase = "base.toml"\n'],
    ids=["empty", "comment", "no-run-table", "study-file"],
)
def test_config_without_run_table_rejected(tmp_path, capsys, text):
    """Reference: the rule "a run config has a [run] table". load_config of the file, of its text and of its
    parsed dict raises ConfigError with key ``run``; ``sqwarp run`` exits 2 naming ``run`` and creates no run
    directory (exact: key equality, exit status, path existence). The shipped configs and the tests' dict configs
    keep validating (tests/test_config.py::test_all_shipped_configs_validate and the suites that use them)."""
    import tomllib

    p = tmp_path / "c.toml"
    p.write_text(text)
    for src in (p, str(p), text + "\n", tomllib.loads(text)):
        with pytest.raises(ConfigError) as ei:
            load_config(src)
        assert ei.value.key == "run", str(ei.value)
    out = tmp_path / "out"
    assert main(["run", str(p), "--out", str(out), "--device", "cpu", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "config key 'run'" in err and "[run]" in err
    assert not out.exists()
    assert load_config("[run]\n").sections["run"]["kind"] == "column"  # [run] alone: every key defaults


# ---------------------------------------------------------------------------------------- the CLI, end to end
def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k != "SQWARP_WARP_VERBOSE"}
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _lines(text: str) -> list[str]:
    """Output lines, the progress line's ``\\r`` rewrites as lines of their own."""
    return [ln for ln in re.split(r"[\r\n]", text) if ln.strip()]


def test_warp_start_up_is_silent_on_cpu():
    """Reference: Warp's own output in a fresh process. With the helper, ``wp.init()`` on the CPU writes nothing
    at all to stdout or stderr (exact: empty strings); with SQWARP_WARP_VERBOSE=1 Warp's banner comes back, and on
    a machine without an NVIDIA driver its CUDA-driver warning too (so the silence is the helper's doing)."""
    from sqwarp._warp import nvidia_driver_present

    code = "from sqwarp._warp import init_warp; init_warp('cpu'); import warp as wp; wp.get_device('cpu')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=120)
    assert r.returncode == 0 and (r.stdout, r.stderr) == ("", ""), (r.stdout, r.stderr)
    v = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=_env() | {"SQWARP_WARP_VERBOSE": "1"},
        timeout=120,
    )
    assert v.returncode == 0 and "initialized" in v.stdout
    if not nvidia_driver_present():
        assert "Warp CUDA warning" in v.stderr


def test_library_use_is_quiet_and_can_be_made_verbose():
    """From Python (no CLI, no init_warp): the README's first lines, a support-point query (a kernel launch on the
    CPU, Warp initialised and a module built on first use), print none of Warp's banner or module-load lines;
    ``sqwarp.warp_messages(True)`` before the first kernel brings the banner and the load line back. Reference:
    Warp's own output in a fresh process, where "Warp <version> initialized" and "Module ..." are its info lines
    (the native CUDA-driver warning of a machine without a driver is not one of them: it is dropped from the
    output compared)."""
    code = (
        "import sqwarp\n{pre}from sqwarp.shapes import Superquadric\n"
        "print(Superquadric.from_aspect(3.0, 2.0, 3.17e-3).support([0, 0, -1]))\n"
    )

    def lines(pre: str) -> list[str]:
        r = subprocess.run(
            [sys.executable, "-c", code.format(pre=pre)], capture_output=True, text=True, env=_env(), timeout=300
        )
        assert r.returncode == 0, r.stderr[-2000:]
        out = _lines(r.stdout + "\n" + r.stderr)
        return [ln for ln in out if "CUDA driver" not in ln]

    quiet = lines("")
    assert len(quiet) == 1 and quiet[0].startswith("["), quiet  # the support point alone
    loud = lines("sqwarp.warp_messages(True)\n")
    assert any(ln.startswith("Warp ") and "initialized" in ln for ln in loud), loud
    assert any(ln.startswith("Module ") for ln in loud), loud


class _Cli:
    """``sqwarp`` in a subprocess whose stderr is read as it comes (the progress line has no newlines)."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sqwarp.cli", *args],
            cwd=cwd,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            # the default SIGINT disposition, as a terminal's foreground job has: a pytest started in the
            # background (``&`` in a non-interactive shell) passes SIGINT on ignored, and Python then never
            # installs its KeyboardInterrupt handler, so the interrupt these tests send would be lost
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        self._err: list[bytes] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        fd = self.proc.stderr.fileno()
        while chunk := os.read(fd, 65536):
            self._err.append(chunk)

    @property
    def err(self) -> str:
        return b"".join(self._err).decode(errors="replace")

    def interrupt_when(self, marker: str, timeout: float = 120.0, sig: int = signal.SIGINT) -> None:
        t_end = time.time() + timeout
        while marker not in self.err:
            assert self.proc.poll() is None, f"ended before {marker!r}:\n{self.err[-2000:]}"
            assert time.time() < t_end, f"no {marker!r} in {timeout} s"
            time.sleep(0.01)
        self.proc.send_signal(sig)

    def wait(self) -> tuple[int, str, str]:
        out = self.proc.stdout.read().decode()
        rc = self.proc.wait(timeout=120)
        self._reader.join(10)
        return rc, out, self.err


def _short_tiny() -> dict:
    """TINY with a 0.1 s collapse (no VTK, no velocity snapshots): the runs below stay a few seconds each."""
    cfg = copy.deepcopy(TINY)
    cfg["time"]["end_time"] = 0.1
    cfg["rest"]["min_time"] = 0.1
    cfg["output"].update({"vtk": False, "render_times": [], "checkpoint_interval": 0.05})
    return cfg


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_ctrl_c_in_collapse_checkpoints_and_resumes_bitwise(tmp_path, sig):
    """SIGINT (Ctrl-C) or SIGTERM (``kill``, ``timeout``, a batch scheduler) to ``sqwarp run`` once the collapse
    loop reports progress: exit 130 (SIGINT) or 143 (SIGTERM), one line with the checkpoint's
    time and the resume command, no traceback, no line starting with "Warp", each phase announced exactly once;
    then the printed ``--resume`` completes, its summary says resumed, and every /series and /frames dataset of
    result.h5 equals, bitwise, that of the same config run uninterrupted. Reference: that uninterrupted run (in
    this process); the comparison is exact because CPU runs are deterministic and the interrupt checkpoint holds
    the complete state at the end of a block (the resume is exact from any block end, not only from the periodic
    checkpoints: this one is usually not at a multiple of checkpoint_interval)."""
    from sqwarp.io.h5 import read_checkpoint_meta
    from sqwarp.runner import DEPOSITION_STAGES, run

    cfg = _short_tiny()
    path = tmp_path / "tiny.toml"
    path.write_text(dumps_toml(cfg))
    out = tmp_path / "cut"
    cli = _Cli(["run", str(path), "--out", str(out), "--device", "cpu"], cwd=tmp_path)
    cli.interrupt_when("[collapse] [", sig=sig)  # the status line of the collapse loop: the handler is on
    rc, stdout, err = cli.wait()
    lines = _lines(stdout + "\n" + err)
    assert rc == 128 + sig, err[-3000:]
    assert "Traceback" not in err
    assert not [ln for ln in lines if ln.startswith("Warp")], lines
    msg = [ln for ln in lines if ln.startswith("sqwarp: interrupted")]
    assert len(msg) == 1, lines
    t_ck = float(read_checkpoint_meta(out / "checkpoint.h5")["time"])
    assert 0.0 < t_ck < 0.1
    resume = f"sqwarp run {path} --out {out} --device cpu --resume"
    assert msg[0] == f"sqwarp: interrupted at t = {t_ck:.4g} s; checkpoint written; resume with: {resume}"
    stages = [f"[deposition {k}/3] {v}" for k, v in enumerate(DEPOSITION_STAGES.values(), 1)]
    for announced in [*stages, "[gate] removed at t = 0 s"]:
        assert lines.count(announced) == 1, (announced, lines)
    assert len([ln for ln in lines if ln.startswith("[collapse] ") and not ln.startswith("[collapse] [")]) == 1

    assert main(resume.split()[1:] + ["--quiet"]) == 0
    ref = run(cfg, out=tmp_path / "ref", device="cpu", progress=False)
    import json

    assert json.loads((out / "summary.json").read_text())["run"]["resumed"] is True
    with h5py.File(out / "result.h5", "r") as a, h5py.File(ref.out / "result.h5", "r") as b:
        for group in ("series", "frames"):
            assert sorted(a[group]) == sorted(b[group])
            for name in b[group]:
                assert np.array_equal(a[group][name][...], b[group][name][...]), f"{group}/{name}"
        assert a["series/time"][-1] == pytest.approx(0.1)


def test_ctrl_c_in_deposition_checkpoints_and_resumes_bitwise(tmp_path):
    """SIGINT while the second deposition stage runs: exit 130, no traceback, one line naming the stage and its
    time with the resume command, and a deposition checkpoint at that time; the printed ``--resume`` announces
    the stage it continues, completes, and every dataset of prepared.h5 and of result.h5's /series and /frames
    equals, bitwise, that of the same config run uninterrupted. Reference: that uninterrupted run (in this
    process); exact because CPU runs are deterministic and the checkpoint holds the state at the end of a
    settling chunk with the stage's start time and counters."""
    import json

    from sqwarp.io.h5 import read_checkpoint_meta
    from sqwarp.runner import DEPOSITION_STAGES, run, run_state

    cfg = _short_tiny()
    path = tmp_path / "tiny.toml"
    path.write_text(dumps_toml(cfg))
    out = tmp_path / "dep"
    cli = _Cli(["run", str(path), "--out", str(out), "--device", "cpu"], cwd=tmp_path)
    cli.interrupt_when("[deposition 2/3] [")
    rc, stdout, err = cli.wait()
    lines = _lines(stdout + "\n" + err)
    assert rc == 130 and "Traceback" not in err, err[-3000:]
    meta = read_checkpoint_meta(out / "checkpoint.h5")
    assert meta["phase"] == "deposition" and meta["stage"] == 1 and run_state(out) == "partial"
    t = float(meta["time"]) - float(meta["stage_t0"])
    resume = f"sqwarp run {path} --out {out} --device cpu --resume"
    msg = [ln for ln in lines if ln.startswith("sqwarp: interrupted")]
    assert msg == [
        f"sqwarp: interrupted in deposition stage 2/3 at t = {t:.4g} s; checkpoint written; resume with: {resume}"
    ]

    cli = _Cli(resume.split()[1:], cwd=tmp_path)
    rc, stdout, err = cli.wait()
    assert rc == 0, err[-3000:]
    lines = _lines(stdout + "\n" + err)
    second = list(DEPOSITION_STAGES.values())[1]
    assert lines.count(f"[deposition 2/3] {second} (resumed from its checkpoint)") == 1, lines
    assert not [ln for ln in lines if ln.startswith("[deposition 1/3]")], lines
    assert json.loads((out / "summary.json").read_text())["run"]["resumed"] is True
    ref = run(cfg, out=tmp_path / "ref", device="cpu", progress=False)
    with h5py.File(out / "prepared.h5", "r") as a, h5py.File(ref.out / "prepared.h5", "r") as b:
        assert sorted(a) == sorted(b)
        for name in b:
            assert np.array_equal(a[name][...], b[name][...]), name
    with h5py.File(out / "result.h5", "r") as a, h5py.File(ref.out / "result.h5", "r") as b:
        for group in ("series", "frames"):
            assert sorted(a[group]) == sorted(b[group])
            for name in b[group]:
                assert np.array_equal(a[group][name][...], b[group][name][...]), f"{group}/{name}"


def test_interrupt_before_the_first_checkpoint_says_restart(tmp_path):
    """Ctrl-C while the particles are generated (before the first deposition checkpoint): the one line says so
    and gives the command that starts the run again (``--overwrite``); exact string equality. Reference: the
    run-directory state "incomplete" of sqwarp.runner.run_state (nothing to resume)."""
    import argparse

    from sqwarp.cli import _interrupted_message
    from sqwarp.runner import RunInterrupted

    path, out = tmp_path / "tiny.toml", tmp_path / "dep"
    args = argparse.Namespace(command="run", config=str(path), out=str(out), device="cpu")
    assert _interrupted_message(args, RunInterrupted(out, "deposition")) == (
        "sqwarp: interrupted during deposition, before the first checkpoint: nothing to resume; the run must be "
        f"started again: sqwarp run {path} --out {out} --device cpu --overwrite"
    )


def test_sigterm_during_report_is_one_line(tmp_path):
    """SIGTERM to ``sqwarp report`` while it draws (its first figure written): exit status 143, one line saying it
    was interrupted, no traceback (the committed study of results/ as input; its directory is left untouched)."""
    root = Path(__file__).resolve().parent.parent
    out = tmp_path / "report"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sqwarp.cli", "report", str(root / "results" / "jin2025"), "--out", str(out)],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    t_end = time.time() + 120
    while not (out.is_dir() and any(out.glob("*.png"))):
        assert proc.poll() is None and time.time() < t_end, "the report ended before it could be stopped"
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    err = err.decode()
    assert proc.returncode == 143, err[-2000:]
    assert "Traceback" not in err and "sqwarp: interrupted" in err
