# SPDX-License-Identifier: Apache-2.0
"""The CUDA build of the solver's kernels, checked without a GPU: Warp compiles CUDA modules with NVRTC, which
needs no driver, so a CPU-only machine (CI) can still catch code that the CPU back end accepts and CUDA does
not."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from sqwarp.model import Material, Model
from sqwarp.scene.packing import box_walls, lattice_pack
from sqwarp.shapes import Superquadric
from sqwarp.solver import Solver
from sqwarp.state import State

# H100 and H200
ARCH = 90


def _nvrtc_available() -> bool:
    try:
        from warp._src.context import runtime

        return bool(runtime.core.wp_is_cuda_enabled())
    except Exception:  # noqa: BLE001 - any failure to query means: no CUDA compiler in this Warp build
        return False


def _solver_configurations(device: str):
    """Small models and solvers covering the kernel variants a run can launch: the three exponent classes of the
    study (ellipsoids, B = 5 superballs, mixed exponents read at run time), the closed-form spheres, the float64
    narrow phase, deterministic mode, the two-kernel path, the common-normal geometry, and the compacted stage
    with its fallback inline."""
    mat = Material(density=2500.0, youngs_modulus=5.0e6, poisson_ratio=0.3, restitution=0.3, wall_restitution=0.3)
    lo, hi = (0.0, 0.0, 0.0), (0.06, 0.06, 0.06)
    ell = Superquadric.from_aspect(3.0, 2.0, 0.01)
    cube = Superquadric.from_aspect(1.0, 5.0, 0.01)
    sphere = Superquadric(0.005, 0.005, 0.005, 2, 2)
    cases = [
        ([ell] * 8, {}),
        ([cube] * 8, {}),
        ([ell, cube] * 4, {}),
        ([sphere] * 8, {}),
        ([ell] * 8, {"precision": "float64"}),
        ([cube] * 8, {"deterministic": True}),
        ([cube] * 8, {"fused": False}),
        ([cube] * 8, {"contact_geometry": "common_normal"}),
        ([ell] * 8, {"defer_fallback": False}),
    ]
    for shapes, kw in cases:
        x, q = lattice_pack(shapes[0], lo, hi, count=len(shapes), rng=1, orientation="random", spacing_factor=1.05)
        model = Model.from_shapes(shapes[: len(x)], material=mat, device=device, walls=box_walls(lo, hi))
        st = State(len(x), device)
        st.set_from_numpy(x, q, v=np.zeros((len(x), 3)))
        yield model, st, Solver(model, 1.0e-5, check_interval=5, **kw)


def test_kernels_compile_for_cuda(device):
    """Every Warp module of sqwarp in use after one short block of each main solver configuration
    (``_solver_configurations``) compiles for sm_90 (H100/H200) with NVRTC. Reference: the CUDA compiler itself,
    no numeric tolerance. Skipped on a CUDA device (there each test compiles its kernels for the device it runs
    on) and where this Warp build has no CUDA compiler. The kernels' register and spill figures are reported by
    ``bench/cuda_codegen.py``; this test asserts only that the build succeeds."""
    if device != "cpu":
        pytest.skip("on a CUDA device every test compiles its kernels for it")
    if not _nvrtc_available():
        pytest.skip("this Warp build has no CUDA compiler (NVRTC)")
    for _model, st, solver in _solver_configurations(device):
        solver.simulate(st, 5)
    from warp._src.context import user_modules

    compiled = []
    for name, module in list(user_modules.items()):
        if not (name.startswith("sqwarp") or "__locals__" in name):
            continue
        if not any(not k.is_generic or k.overloads for k in module.kernels.values()):
            continue  # device functions only (superquadric.py): compiled into the kernels that call them
        # the default kernel cache: a module already built for this architecture is not compiled again
        paths = wp.compile_aot_module(module, arch=ARCH)
        assert paths, name
        compiled.append(name)
    assert any("contact_active" in n for n in compiled) and "sqwarp.kernels.walls" in compiled, compiled


def test_prebuilt_cuda_modules_are_where_the_cuda_runtime_looks(device, tmp_path):
    """``bench/prebuild_cuda.py`` packs, for each module a CPU run loads, the sm_90 cubin and metadata under the
    names Warp's CUDA loader looks up in the kernel cache: ``<module identifier>/<output name>``, where the
    identifier carries the hash of the module at its default block size (what a CUDA launch without a block size
    loads) and the output name comes from Warp's own ``Module._get_compile_output_name`` for sm_90 (a cubin where
    NVRTC supports the architecture). Reference: Warp's cache naming; exact file names, no tolerance. Skipped on
    a CUDA device and where this Warp build has no CUDA compiler (as above)."""
    if device != "cpu":
        pytest.skip("the pack is built on a CPU machine")
    if not _nvrtc_available():
        pytest.skip("this Warp build has no CUDA compiler (NVRTC)")
    import importlib.util
    import pathlib
    import tarfile

    from warp._src.context import user_modules

    path = pathlib.Path(__file__).resolve().parents[1] / "bench" / "prebuild_cuda.py"
    spec = importlib.util.spec_from_file_location("prebuild_cuda", path)
    prebuild = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prebuild)

    dirs: set[str] = set()
    restore = prebuild.record_cuda_builds(ARCH, dirs)
    try:
        model, st, solver = next(iter(_solver_configurations(device)))
        solver.simulate(st, 5)
    finally:
        restore()
    out = tmp_path / "kcache.tar.xz"
    count = prebuild.pack(sorted(dirs), ARCH, str(out))
    with tarfile.open(out) as tar:
        names = set(tar.getnames())
    assert count == len(names) > 0
    # modules this run launched: the wall forces' (a shared module) and the compacted stage's three kernels
    # (a module each)
    modules = [user_modules["sqwarp.kernels.walls"]] + [k.module for k in solver._compact_kernels]
    for module in modules:
        ident = module.get_module_identifier(None)
        binary = module._get_compile_output_name(None, output_arch=ARCH)
        assert binary.endswith(f".sm{ARCH}.cubin"), binary
        assert f"{ident}/{binary}" in names, (module.name, sorted(names))
        assert f"{ident}/{module._get_meta_name()}" in names, (module.name, sorted(names))
