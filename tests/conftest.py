# SPDX-License-Identifier: Apache-2.0
"""Shared pytest set-up: ``--device`` selects the Warp device every test runs on (``cpu`` by default, so the
suite runs on CI machines without a GPU; ``pytest --device cuda`` runs the same tests on a GPU)."""

from __future__ import annotations

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--device", action="store", default="cpu", help="Warp device for the tests (cpu, cuda, cuda:0)")
    parser.addoption(
        "--warp-debug",
        action="store_true",
        default=False,
        help="compile kernels in Warp's debug mode: every array index is bounds-checked (an out-of-range index "
        "aborts with its file and line on the CPU, where on a GPU it would read or corrupt other memory); slow",
    )


@pytest.fixture(scope="session")
def device(request: pytest.FixtureRequest) -> str:
    import warp as wp

    from sqwarp._warp import quiet_warp

    quiet_warp()  # no banner or module-load lines, on any Warp version
    if request.config.getoption("--warp-debug"):
        wp.config.mode = "debug"
    wp.init()
    name = request.config.getoption("--device")
    if name != "cpu" and not wp.is_cuda_available():
        pytest.skip(f"device {name!r} requested but CUDA is not available")
    return name
