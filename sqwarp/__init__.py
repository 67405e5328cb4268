# SPDX-License-Identifier: Apache-2.0
"""sqwarp: superquadric discrete element method in NVIDIA Warp.

``import sqwarp`` stays light: Warp is imported by the modules that need it, h5py and PyVista only by the I/O and
rendering code.
"""

from __future__ import annotations

__version__ = "0.1.0"

from sqwarp.config import ConfigError, load_config  # noqa: E402
from sqwarp.shapes import Superquadric  # noqa: E402


def warp_messages(on: bool = True) -> None:
    """Show (``on=True``) or hide Warp's start-up banner and module-load lines, which sqwarp hides by default
    (``SQWARP_WARP_VERBOSE=1`` shows them for a whole process); see :func:`sqwarp._warp.warp_messages`."""
    from sqwarp._warp import warp_messages as _messages

    _messages(on)


def run(config, out=None, device=None, **kwargs):
    """Run one simulation from a config (path, TOML text, dict or Config) into a run directory; see
    :func:`sqwarp.runner.run` for the arguments and the returned :class:`~sqwarp.runner.RunResult`."""
    from sqwarp.runner import run as _run

    return _run(config, out=out, device=device, **kwargs)


__all__ = ["ConfigError", "Superquadric", "__version__", "load_config", "run", "warp_messages"]
