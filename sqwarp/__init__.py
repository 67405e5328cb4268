# SPDX-License-Identifier: Apache-2.0
"""sqwarp: superquadric discrete element method in NVIDIA Warp.

``import sqwarp`` stays light: Warp is imported by the modules that need it, h5py and PyVista only by the I/O and
rendering code.
"""

from __future__ import annotations

__version__ = "0.1.0"

from sqwarp.shapes import Superquadric  # noqa: E402

__all__ = ["Superquadric", "__version__"]
