# SPDX-License-Identifier: Apache-2.0
"""Warp start-up without noise, on every supported Warp version (``warp-lang`` 1.19 and 1.20, pyproject.toml).

- :func:`quiet_warp` (called when ``sqwarp.kernels`` is imported, so library use is as quiet as the command line;
  :func:`warp_messages` turns the messages back on) silences Warp's start-up banner ("Warp 1.x initialized: ...")
  and its per-module load lines ("Module ... load on device 'cpu' took ...") while keeping its warnings and
  errors. Warp 1.19 and 1.20 both filter their messages by ``wp.config.log_level`` (``wp.LOG_INFO`` by default);
  older Warp versions had the boolean ``wp.config.quiet`` instead, which 1.19 and 1.20 no longer read (assigning
  it there is silently ignored). The helper sets whichever the installed Warp has. ``SQWARP_WARP_VERBOSE=1``
  leaves Warp's settings as they are (its banner and load lines are shown), and so does a choice made with
  :func:`warp_messages`.
- :func:`init_warp` (the command line's start-up) is ``quiet_warp(); wp.init()``, and on a machine without an
  NVIDIA driver it also drops the one line Warp's native library prints when it cannot load the CUDA driver
  ("Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU execution will not be available.").
  That line does not go through ``log_level``: ``wp_init`` (the native ``Runtime`` set-up inside ``wp.init()``,
  warp/_src/context.py) writes it with ``fprintf(stderr, ...)`` while it looks for ``libcuda.so.1``, and neither
  ``log_level`` nor the native error switch (``wp_set_error_output_enabled``, which guards only the native
  *error* messages; checked on Warp 1.20.1) nor any environment variable or ``wp.config`` option turns it off.
  So, only where that line is noise (see :func:`init_warp`), file descriptor 2 is pointed at ``/dev/null`` for
  the duration of ``wp.init()`` and restored right after. That is process-wide (every thread's stderr), so it
  is done by the command line only, never by library code such as :func:`sqwarp.runner.run`.
- :func:`host_query_device` picks the device of host-side geometry queries (here, as it imports nothing of
  sqwarp, so that ``sqwarp.shapes`` and ``sqwarp.geometry`` share it without importing each other).
"""

from __future__ import annotations

import os
import sys

# the message switches live with the device code (sqwarp.kernels imports them, and the kernels import no host
# module); the command line and the library use them from here
from sqwarp.kernels._messages import VERBOSE_ENV, quiet_warp, warp_messages, warp_verbose  # noqa: E402


def nvidia_driver_present() -> bool:
    """Whether this machine has an NVIDIA driver Warp could load: ``/proc/driver/nvidia`` exists (Linux kernel
    module) or the CUDA driver library ``libcuda.so.1`` (else whatever ``ctypes.util.find_library("cuda")`` names)
    can be loaded. Loading it is harmless: Warp loads the same library in ``wp.init()``."""
    if os.path.exists("/proc/driver/nvidia"):
        return True
    import ctypes
    import ctypes.util

    names = ["libcuda.so.1"]
    found = ctypes.util.find_library("cuda")
    if found:
        names.append(found)
    for name in names:
        try:
            ctypes.CDLL(name)
        except OSError:
            continue
        return True
    return False


def _init_without_stderr(wp) -> None:
    """``wp.init()`` with file descriptor 2 on /dev/null, restored afterwards (also when it raises: its error is
    in the exception, printed later on the restored stderr)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 2)
        finally:
            os.close(null)
        wp.init()
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


def init_warp(device: str | None = None) -> None:
    """:func:`quiet_warp` and ``wp.init()`` for the command line (a no-op once Warp is initialised).

    The native "could not find or load the NVIDIA CUDA driver" line is dropped (module docstring) on Linux when
    the CPU is what will run: ``device`` is ``"cpu"``, or ``device`` is None (the default device: the CPU when
    there is no CUDA device) and :func:`nvidia_driver_present` finds no driver. It is kept when a CUDA device is
    asked for (it explains why that device is unknown) and when ``SQWARP_WARP_VERBOSE`` is set.
    """
    import warp as wp

    quiet_warp()
    if warp_verbose() or not sys.platform.startswith("linux"):
        wp.init()
        return
    wants_cpu = device == "cpu" or (device is None and not nvidia_driver_present())
    if wants_cpu:
        _init_without_stderr(wp)
    else:
        wp.init()


__all__ = ["VERBOSE_ENV", "init_warp", "nvidia_driver_present", "quiet_warp", "warp_messages", "warp_verbose"]


def host_query_device() -> str:
    """The Warp device for host-side geometry queries (support points, overlap checks of explicit particles):
    ``"cpu"`` when Warp can compile CPU kernels, else ``"cuda:0"`` if present, else ``"cpu"`` (which then fails
    with Warp's own error). Also available as ``sqwarp.geometry.host_query_device``."""
    import warp as wp

    if wp.is_cpu_available() or not wp.is_cuda_available():
        return "cpu"
    return "cuda:0"
