# SPDX-License-Identifier: Apache-2.0
"""Warp kernels and ``@wp.func`` device code of sqwarp, one module per stage of a step, each with its launcher.
Installed as ``sqwarp.kernels``."""

# Library users see Warp's warnings and errors, not its start-up banner and module-load lines (the CLI does the
# same); sqwarp.warp_messages(True) or SQWARP_WARP_VERBOSE=1 brings them back. Every device code path of sqwarp
# imports this package first.
from sqwarp.kernels._messages import quiet_warp as _quiet_warp  # noqa: E402

_quiet_warp()
