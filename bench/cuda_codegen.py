# SPDX-License-Identifier: Apache-2.0
"""CUDA resource report of the contact-stage kernels, without a GPU: registers, spills and stack per thread.

Builds the compacted contact stage's kernels (``make_compacted_contact_kernels``) for the exponent classes of the
study (ellipsoids m = n = 2, B = 5 superballs, mixed exponents read at run time) and for variants of the stage
(deferred or inline fallback, register caps), compiles them ahead of time for one GPU architecture with Warp's
NVRTC (``wp.compile_aot_module``: needs no driver), and reads each kernel's resources from ``ptxas -v`` (a CUDA
toolkit's ptxas on PATH) or, without one, its register count from the compiled cubin. Prints a table and writes
``cuda_codegen_sm<arch>.json`` to ``--out``.

Why: the contact kernel is 70-80 % of a settled 1e6 bed's GPU time, and with 255 registers per thread a
256-thread block fits once in an SM's 64 K registers (8 of 64 warps resident) to hide memory and arithmetic
latency. These figures come from the compiler, not from a run: occupancy follows from them, speed does not, so
every launch variant is also in ``bench/throughput.py --compare`` to be timed on a GPU.

    python bench/cuda_codegen.py --arch 90 --out bench/results

The PTX of Warp's NVRTC (CUDA 13.4 in warp-lang 1.19: PTX ISA 9.4) can be newer than a toolkit's ptxas accepts
(13.0: ISA 9.0); ``--ptx-version`` lowers the ``.version`` line for ptxas (the kernels use no instruction newer
than ISA 8; ptxas rejects the file otherwise, so a wrong lowering cannot go unnoticed).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import tempfile

import warp as wp

# (label, exponent class, narrow-phase precision, make_compacted_contact_kernels keyword arguments)
CONFIGS = [
    ("ellipsoid", (2.0, 2.0), "float32", {}),
    ("ellipsoid", (2.0, 2.0), "float32", {"defer_fallback": False}),
    ("ellipsoid", (2.0, 2.0), "float32", {"max_registers": 128}),
    ("ellipsoid", (2.0, 2.0), "float32", {"max_registers": 96}),
    ("B5", (5.0, 5.0), "float32", {}),
    ("B5", (5.0, 5.0), "float32", {"defer_fallback": False}),
    ("B5", (5.0, 5.0), "float32", {"max_registers": 128}),
    ("mixed", None, "float32", {}),
    ("mixed", None, "float32", {"defer_fallback": False}),
    ("ellipsoid", (2.0, 2.0), "float64", {}),
    ("ellipsoid", (2.0, 2.0), "float64", {"defer_fallback": False}),
]

_ENTRY = re.compile(r"Compiling entry function '(\w+)'")
_FRAME = re.compile(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads")
_USED = re.compile(r"Used (\d+) registers")


def ptxas_report(ptx_path: str, arch: int, ptx_version: str | None) -> dict[str, dict]:
    """``ptxas -v`` of one PTX file: {entry name: {registers, stack_bytes, spill_store_bytes, spill_load_bytes}}."""
    src = open(ptx_path, "rb").read().replace(b"\x00", b"")  # NVRTC's PTX ends with a NUL
    if ptx_version:
        src = re.sub(rb"^\.version \d+\.\d+", b".version " + ptx_version.encode(), src, count=1, flags=re.M)
    with tempfile.NamedTemporaryFile(suffix=".ptx", delete=False) as fh:
        fh.write(src)
    try:
        r = subprocess.run(
            ["ptxas", "-v", f"-arch=sm_{arch}", "-o", os.devnull, fh.name], capture_output=True, text=True
        )
    finally:
        os.unlink(fh.name)
    if r.returncode != 0:
        raise RuntimeError(f"ptxas failed on {ptx_path}:\n{r.stderr[-2000:]}")
    out: dict[str, dict] = {}
    cur, frame = None, (0, 0, 0)
    for line in r.stderr.splitlines():
        m = _ENTRY.search(line)
        if m:
            cur = m.group(1)
            continue
        m = _FRAME.search(line)
        if m and cur:
            frame = tuple(int(v) for v in m.groups())
            continue
        m = _USED.search(line)
        if m and cur:
            out[cur] = {
                "registers": int(m.group(1)),
                "stack_bytes": frame[0],
                "spill_store_bytes": frame[1],
                "spill_load_bytes": frame[2],
            }
            cur, frame = None, (0, 0, 0)
    return out


def cubin_registers(cubin_path: str) -> dict[str, dict]:
    """Register counts from a cubin's ELF section headers: the ``.text.<entry>`` section's ``sh_info`` holds the
    count in its top byte (the CUDA ELF convention). Spills are not recorded there."""
    data = open(cubin_path, "rb").read()
    shoff = struct.unpack_from("<Q", data, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    headers = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + k * shentsize) for k in range(shnum)]
    strtab = headers[shstrndx]
    names = data[strtab[4] : strtab[4] + strtab[5]]
    out = {}
    for h in headers:
        name = names[h[0] : names.index(b"\x00", h[0])].decode()
        if name.startswith(".text."):
            out[name[len(".text.") :]] = {"registers": h[7] >> 24}
    return out


def occupancy_warps(registers: int, block_dim: int, regs_per_sm: int = 65536, max_warps: int = 64) -> int:
    """Resident warps per SM allowed by the register file (sm_80/sm_90: 64 K registers, allocated per warp in
    units of 256, at most 64 warps), ignoring the other limits (no shared memory here)."""
    per_warp = ((max(registers, 1) * 32 + 255) // 256) * 256
    warps_per_block = (block_dim + 31) // 32
    blocks = regs_per_sm // (per_warp * warps_per_block)
    return min(max_warps, blocks * warps_per_block)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", type=int, default=90, help="GPU architecture (90: H100/H200)")
    ap.add_argument("--out", default="bench/results", help="directory for the JSON")
    ap.add_argument("--ptx-version", default="9.0", help="PTX .version for ptxas ('' keeps NVRTC's)")
    args = ap.parse_args()
    from sqwarp._warp import quiet_warp

    quiet_warp()  # no banner or module-load lines, on any Warp version
    wp.init()
    from sqwarp.kernels.contact_step import ACTIVE_BLOCK_DIM, make_compacted_contact_kernels
    from sqwarp.kernels.narrowphase import NarrowphaseSettings

    use_ptxas = shutil.which("ptxas") is not None
    built = []
    for label, cls, precision, kw in CONFIGS:
        classify, active, fallback = make_compacted_contact_kernels(cls, NarrowphaseSettings(), precision, **kw)
        block = kw.get("block_dim", ACTIVE_BLOCK_DIM)
        built.append((label, cls, precision, kw, {"classify": classify, "active": active, "fallback": fallback}, block))
    modules = {}
    for *_, kernels, _ in built:
        for k in kernels.values():
            if k is not None:
                modules[k.module.name] = k.module
    stats: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, module in modules.items():
            d = os.path.join(tmp, re.sub(r"\W", "_", name))
            for path in wp.compile_aot_module(module, arch=args.arch, module_dir=d, use_ptx=use_ptxas):
                path = str(path)
                if use_ptxas:
                    stats.update(ptxas_report(path, args.arch, args.ptx_version or None))
                else:
                    stats.update(cubin_registers(path))
    rows = []
    print(f"sm_{args.arch}, Warp {wp.__version__}, {'ptxas -v' if use_ptxas else 'cubin (registers only)'}")
    print(f"{'class':>10} {'prec':>8} {'variant':>22} {'kernel':>9} {'regs':>5} {'spill st/ld B':>14} {'warps/SM':>9}")
    for label, cls, precision, kw, kernels, block in built:
        variant = ",".join(f"{k}={v}" for k, v in kw.items()) or "default"
        for role, k in kernels.items():
            if k is None:
                continue
            s = stats[f"{k.get_mangled_name()}_cuda_kernel_forward"]
            bd = 256 if role == "classify" else block
            row = {
                "class": label,
                "exponents": cls,
                "narrowphase_precision": precision,
                "variant": variant,
                "kernel": role,
                "block_dim": bd,
                **s,
                "resident_warps_per_sm": occupancy_warps(s["registers"], bd),
            }
            rows.append(row)
            spill = f"{s.get('spill_store_bytes', '-')}/{s.get('spill_load_bytes', '-')}"
            print(
                f"{label:>10} {precision:>8} {variant:>22} {role:>9} {s['registers']:>5} {spill:>14}"
                f" {row['resident_warps_per_sm']:>9}"
            )
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"cuda_codegen_sm{args.arch}.json")
    with open(path, "w") as fh:
        json.dump(
            {
                "arch": f"sm_{args.arch}",
                "warp_version": wp.__version__,
                "source": "ptxas -v" if use_ptxas else "cubin section headers",
                "ptxas": subprocess.run(["ptxas", "--version"], capture_output=True, text=True).stdout.strip()
                if use_ptxas
                else None,
                "kernels": rows,
            },
            fh,
            indent=1,
        )
    print("wrote", path)


if __name__ == "__main__":
    sys.exit(main())
