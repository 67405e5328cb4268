# SPDX-License-Identifier: Apache-2.0
"""Command line: ``sqwarp demo | run | render | study | report`` (the last two: sqwarp.study, sqwarp.report).

Exit status: 0 on success, 2 on bad input (invalid config, non-empty output directory, unknown device; with
``--resume``: nothing to resume, a config other than the run's own, ``--overwrite`` too), 1 when the simulation
failed (non-finite state; the last checkpoint is kept), 130 when interrupted (Ctrl-C), 143 when stopped by
SIGTERM (``kill``, ``timeout``, a batch scheduler), which is handled like Ctrl-C. ``--resume`` of a
finished run prints its result and exits 0 without changing anything (``demo --resume`` renders its PNGs only if
it has none).

Ctrl-C during ``run``/``demo``: the run stops at the end of the current block of the collapse (settling chunk of
the deposition), writes a checkpoint of that state and prints the command that resumes it (exactly); a second
Ctrl-C stops at once, keeping the last periodic checkpoint. Only while the particles are generated is there no
checkpoint yet: the message says so, and the run must be started again (``--overwrite``). Exit status 130 either
way (143 for SIGTERM), without a traceback.

Warp's banner, module-load lines and, on a machine without an NVIDIA driver, its "could not find or load the
NVIDIA CUDA driver" line are not shown (:mod:`sqwarp._warp`); ``SQWARP_WARP_VERBOSE=1`` shows them.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from importlib import resources
from pathlib import Path


def demo_config_text() -> str:
    """The embedded demo configuration (``configs/demo.toml``, installed as ``sqwarp.configs``)."""
    return resources.files("sqwarp.configs").joinpath("demo.toml").read_text()


def _parser() -> argparse.ArgumentParser:
    import sqwarp

    p = argparse.ArgumentParser(prog="sqwarp", description="Superquadric DEM in NVIDIA Warp")
    p.add_argument("--version", action="version", version=f"sqwarp {sqwarp.__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="small column collapse (minutes on a 2-core CPU) with every output and PNGs")
    d.add_argument("--out", default="runs/demo", help="run directory (default runs/demo)")
    d.add_argument("--device", default=None, help="Warp device: cpu, cuda, cuda:0 (default cuda:0 if present)")
    d.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    d.add_argument("--resume", action="store_true", help="continue from the run directory's checkpoint")
    d.add_argument("--quiet", action="store_true", help="no progress line")

    r = sub.add_parser("run", help="one simulation from a TOML config")
    r.add_argument("config", help="TOML configuration file")
    r.add_argument("--out", default=None, help="run directory (default runs/<run.name>)")
    r.add_argument("--device", default=None, help="Warp device: cpu, cuda, cuda:0 (default cuda:0 if present)")
    r.add_argument("--resume", action="store_true", help="continue from the run directory's checkpoint")
    r.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    r.add_argument("--quiet", action="store_true", help="no progress line")

    g = sub.add_parser("render", help="velocity-contour snapshots and time-series plots (PNG) of a run")
    g.add_argument("run_dir", help="run directory (with result.h5)")
    g.add_argument("--times", type=float, nargs="*", default=None, help="snapshot times [s] (default: config)")

    st = sub.add_parser("study", help="a set of runs (cases x seeds) from a study TOML, resumable, with a table")
    from sqwarp.study import add_study_arguments

    add_study_arguments(st)

    rp = sub.add_parser("report", help="the reference study's figures and findings table from a study directory")
    from sqwarp.report import add_report_arguments

    add_report_arguments(rp)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``sqwarp`` console script."""
    args = _parser().parse_args(argv)
    from sqwarp._warp import init_warp, quiet_warp

    # Warp's start-up banner and module-load lines are noise on the command line (SQWARP_WARP_VERBOSE=1 keeps them)
    quiet_warp()
    import signal
    import threading

    from sqwarp.config import ConfigError
    from sqwarp.render import RenderError
    from sqwarp.runner import RunDirError, exit_status, raise_on_sigterm

    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        # SIGTERM (kill, timeout, batch schedulers) stops a run or a study the way Ctrl-C does: checkpoint, exit 143
        signal.signal(signal.SIGTERM, raise_on_sigterm)
    try:
        if args.command == "study":
            from sqwarp.study import study_main

            return study_main(args)
        if args.command == "report":
            from sqwarp.report import report_main

            return report_main(args)
        if args.command == "render":
            from sqwarp.render import render_run

            paths = render_run(args.run_dir, times=args.times)
            for pth in paths:
                print(pth)
            return 0
        from sqwarp.runner import run
        from sqwarp.solver import SimulationError

        if args.resume and args.overwrite:
            raise RunDirError(
                "--resume and --overwrite exclude each other: resume continues the run in the "
                "directory, overwrite deletes it"
            )
        if args.command == "demo":
            cfg_src = demo_config_text()
            out = args.out
        else:
            cfg_src = args.config
            out = args.out
        from sqwarp.config import load_config
        from sqwarp.scene.lattice import check_deposition

        cfg = load_config(cfg_src)  # bad input stops here, before Warp starts
        check_deposition(cfg)
        init_warp(args.device)  # before run()'s own wp.init(): no CUDA-driver warning where the CPU runs
        try:
            res = run(
                cfg,
                out=out,
                device=args.device,
                resume=args.resume,
                overwrite=args.overwrite,
                progress=not args.quiet,
            )
        except SimulationError as exc:
            print(f"sqwarp: simulation failed: {exc}", file=sys.stderr)
            return 1
        m = res.metrics
        if "runout_distance" in m:
            print(
                f"L_f = {m['runout_distance']:.4f} m (layers: {m['runout_distance_layers']:.4f} m), "
                f"H_f = {m['deposit_height']:.4f} m, (L_f - L_i)/L_i = {m['normalized_runout']:.3f}, "
                f"H_f/H_i = {m['normalized_height']:.3f}"
            )
        print(
            f"run directory: {res.out}  ({res.summary['run']['wall_time_s']:.1f} s on {res.summary['run']['device']})"
        )
        if res.already_finished:
            print(f"sqwarp: {res.out} is finished already (summary.json); nothing was run or written", file=sys.stderr)
        rendered = res.out / "render"
        if args.command == "demo" and not (res.already_finished and rendered.is_dir() and any(rendered.iterdir())):
            from sqwarp.render import render_run

            for pth in render_run(res.out):
                print(pth)
        return 0
    except (ConfigError, RunDirError, RenderError, FileNotFoundError) as exc:
        print(f"sqwarp: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        if args.command == "study":  # study_main says what its own interrupt means; this is a second one
            raise
        print(_interrupted_message(args, exc), file=sys.stderr)
        return exit_status(exc)


def _rerun_command(args: argparse.Namespace, out: Path, flag: str) -> str:
    """The ``sqwarp run|demo`` command line that resumes (``flag="--resume"``) or restarts (``"--overwrite"``)
    the interrupted run in ``out``."""
    cmd = ["sqwarp", args.command] + ([args.config] if args.command == "run" else [])
    cmd += ["--out", str(out)] + (["--device", args.device] if args.device else []) + [flag]
    return shlex.join(cmd)


def _interrupted_message(args: argparse.Namespace, exc: KeyboardInterrupt) -> str:
    """The one line printed on Ctrl-C: where the run stopped and the command that continues it."""
    from sqwarp.runner import RunInterrupted, checkpoint_position, run_state

    if args.command in ("render", "report"):
        return "\nsqwarp: interrupted"
    if isinstance(exc, RunInterrupted):
        if exc.time is not None:
            where = f"in deposition stage {exc.stage}/3 " if exc.stage is not None else ""
            return (
                f"sqwarp: interrupted {where}at t = {exc.time:.4g} s; checkpoint written; resume with: "
                f"{_rerun_command(args, exc.out, '--resume')}"
            )
        return (
            f"sqwarp: interrupted during {exc.phase}, before the first checkpoint: nothing to resume; the run "
            f"must be started again: {_rerun_command(args, exc.out, '--overwrite')}"
        )
    # a second Ctrl-C, or one outside the deposition and the collapse loop: tell from the run directory
    out = Path(args.out) if args.out else None
    if out is None:
        try:
            from sqwarp.config import load_config

            out = Path("runs") / load_config(args.config).sections["run"]["name"]
        except Exception:
            return "\nsqwarp: interrupted"
    state = run_state(out)
    if state == "partial":
        pos = checkpoint_position(out)
        at = f" ({pos})" if pos else ""
        return (
            f"\nsqwarp: interrupted; the last checkpoint{at} is kept; resume with: "
            f"{_rerun_command(args, out, '--resume')}"
        )
    if state == "finished":
        return f"\nsqwarp: interrupted; the run in {out} is finished; render it with: sqwarp render {out}"
    if state == "incomplete":
        return (
            f"\nsqwarp: interrupted before the first checkpoint: nothing to resume in {out}; the run must be started "
            f"again: {_rerun_command(args, out, '--overwrite')}"
        )
    if state == "missing" and args.command in ("run", "demo"):
        return "\nsqwarp: interrupted before the run wrote anything; run the same command again"
    return "\nsqwarp: interrupted"


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["main", "demo_config_text", "Path"]
