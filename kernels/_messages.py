# SPDX-License-Identifier: Apache-2.0
"""Warp's own messages: its start-up banner and module-load lines hidden (warnings and errors kept), on every
supported Warp version, unless ``SQWARP_WARP_VERBOSE`` or :func:`warp_messages` asks for them. Imported by
``sqwarp.kernels`` on import (so library use is as quiet as the command line) and re-exported by
:mod:`sqwarp._warp`, which explains the Warp versions' switches."""

from __future__ import annotations

import os

VERBOSE_ENV = "SQWARP_WARP_VERBOSE"
"""Environment variable: set (non-empty, not "0") to keep Warp's banner, module-load lines and driver warning."""


_CHOSEN: list[bool] = []  # what warp_messages() was last asked for (empty: nothing asked)


def warp_verbose() -> bool:
    """True when ``SQWARP_WARP_VERBOSE`` asks for Warp's own output, or :func:`warp_messages` turned it on."""
    return os.environ.get(VERBOSE_ENV, "") not in ("", "0") or (bool(_CHOSEN) and _CHOSEN[-1])


def quiet_warp() -> None:
    """Silence Warp's banner and module-load lines (warnings and errors stay), on the installed Warp version.

    Call it before ``wp.init()`` for the banner; the load lines are filtered whenever a module loads. Does nothing
    when ``SQWARP_WARP_VERBOSE`` is set (:func:`warp_verbose`).
    """
    if warp_verbose() or _CHOSEN:  # the user's choice stands
        return
    import warp as wp

    if hasattr(wp.config, "log_level"):  # Warp 1.19, 1.20: messages below the level are suppressed
        wp.config.log_level = max(int(wp.config.log_level), int(getattr(wp, "LOG_WARNING", 30)))
    else:  # older Warp
        wp.config.quiet = True


def warp_messages(on: bool = True) -> None:
    """Show (``on``) or hide Warp's start-up banner and module-load lines from now on. sqwarp hides them (its
    kernels package calls :func:`quiet_warp` on import, as the command line does); this brings them back for a
    session, as ``SQWARP_WARP_VERBOSE=1`` does for a process. The banner is printed by ``wp.init()``, so turn the
    messages on before the first kernel runs to see it."""
    import warp as wp

    _CHOSEN.append(bool(on))
    if hasattr(wp.config, "log_level"):
        wp.config.log_level = int(getattr(wp, "LOG_INFO", 20)) if on else int(getattr(wp, "LOG_WARNING", 30))
    else:  # older Warp
        wp.config.quiet = not on
