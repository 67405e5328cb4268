# SPDX-License-Identifier: Apache-2.0
"""Warp kernels and ``@wp.func`` device code of sqwarp, one module per stage of a step, each with its launcher.
Installed as ``sqwarp.kernels``."""
