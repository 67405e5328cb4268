# SPDX-License-Identifier: Apache-2.0
"""Narrow-phase precision: the float32 solve against the float64 solve, both against the float64 oracle.

For each of the 12 shape classes of the study (A in {1/3, 1, 3} x B in {2, 3, 5, 8}) and ``--pairs`` random
overlapping pose pairs (the generator and oracle of ``tests/narrowphase_reference.py``, seeded per class as in
``tests/test_narrowphase.py``; overlap 0.5-15 % of the smallest semi-axis a_min), the narrow-phase kernel runs
cold (centre-line start, homotopy fallback) with the default settings in each precision. The oracle is
evaluated on the inputs as the kernel sees them (float32 positions, quaternions and semi-axes), so the errors
are the solve's own. Reported per class and precision: median and max overlap error relative to the oracle's
overlap and to a_min, median and max normal error [deg], failure and fallback rates (per pair), mean Newton
iterations per pair (both solves), and the time per launch (``--repeats`` launches after a warm-up, cold: the
warm starts cleared before each launch; warm: the previous launch's solution as the start).
``--tight`` adds a float64 run with a tight stopping tolerance (what float64 can reach; float32 cannot).

    python bench/precision.py --device cpu --pairs 1000
    python bench/precision.py --device cuda:0 --pairs 1000 --tight

Writes ``bench/results/precision_<device name>.json`` (or under ``--out``) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import warp as wp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

from narrowphase_reference import contact_geometry, random_overlapping_pairs  # noqa: E402
from sqwarp.kernels.narrowphase import (  # noqa: E402
    STAT_FAILURES,
    STAT_FALLBACKS,
    NarrowphaseSettings,
    launch_narrowphase,
    make_narrowphase_kernel,
)
from test_narrowphase import CLASSES, as_stored, normal_angle_deg, setup_pairs  # noqa: E402

from sqwarp.contact_data import ContactData  # noqa: E402
from sqwarp.shapes import Superquadric  # noqa: E402

TIGHT = NarrowphaseSettings(tol=1.0e-10, tol_stall=1.0e-7)
"""Settings of the ``--tight`` float64 run."""


def class_tag(A: float, B: float) -> str:
    return f"A{A:.3g}-B{B:g}"


def make_case(A: float, B: float, pairs: int):
    """Random overlapping pairs of one class (as stored in float32) and the oracle's geometry on them."""
    rng = np.random.default_rng(int(100 * A + B))
    s = Superquadric.from_aspect(A, B, 1.0)
    abc, mn = np.array([s.a, s.b, s.c]), np.array([s.m, s.n])
    xa, qa, xb, qb = random_overlapping_pairs(rng, pairs, abc, mn, abc, mn)
    xa, qa, xb, qb, abc = as_stored(xa, qa, xb, qb, abc)
    ref = contact_geometry(xa, qa, abc, mn, xb, qb, abc, mn)
    return s, (xa, qa, xb, qb), ref


def _time_launches(kernel, model, st, pairs, c, device, repeats: int, cold: bool) -> float:
    """Mean seconds per launch over ``repeats`` synchronised launches (cold: warm starts cleared first)."""
    total = 0.0
    for _ in range(repeats):
        if cold:
            c.warm_flag.zero_()
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        launch_narrowphase(kernel, model, st, pairs, c)
        wp.synchronize_device(device)
        total += time.perf_counter() - t0
    return total / repeats


def measure(s, poses, ref, precision: str, settings: NarrowphaseSettings, device: str, repeats: int) -> dict:
    xa, qa, xb, qb = poses
    K = len(xa)
    amin = min(s.a, s.b, s.c)
    model, st, pairs = setup_pairs(s, s, xa, qa, xb, qb, device)
    kernel = make_narrowphase_kernel(model.exponent_class, settings, precision)
    c = ContactData(K, device)
    launch_narrowphase(kernel, model, st, pairs, c)  # the measured (cold) solve; compiles on first use
    wp.synchronize_device(device)
    ov = c.overlap.numpy().astype(np.float64)
    err = np.abs(ov - ref["overlap"])
    rel_ov = err / np.abs(ref["overlap"])
    rel_a = err / amin
    ang = normal_angle_deg(c.normal.numpy(), ref["normal"])
    stats = c.stats_numpy()
    iters = c.iterations_numpy()
    missed = int(np.sum((c.status.numpy() != 1) & ref["in_contact"]))
    _time_launches(kernel, model, st, pairs, c, device, 2, cold=True)  # warm-up
    t_cold = _time_launches(kernel, model, st, pairs, c, device, repeats, cold=True)
    t_warm = _time_launches(kernel, model, st, pairs, c, device, repeats, cold=False)
    return {
        "precision": precision,
        "tol": settings.tol,
        "tol_stall": settings.tol_stall,
        "overlap_err_rel_overlap_median": float(np.median(rel_ov)),
        "overlap_err_rel_overlap_max": float(rel_ov.max()),
        "overlap_err_rel_amin_median": float(np.median(rel_a)),
        "overlap_err_rel_amin_max": float(rel_a.max()),
        "normal_err_deg_median": float(np.median(ang)),
        "normal_err_deg_max": float(ang.max()),
        "failure_rate": float(stats[STAT_FAILURES]) / K,
        "fallback_rate": float(stats[STAT_FALLBACKS]) / K,
        "missed_contacts": missed,
        "mean_iterations": float(np.mean(iters)),
        "time_per_launch_cold_s": t_cold,
        "time_per_launch_warm_s": t_warm,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="Warp device (cpu, cuda, cuda:0)")
    ap.add_argument("--pairs", type=int, default=1000, help="random overlapping pairs per shape class")
    ap.add_argument("--repeats", type=int, default=20, help="timed launches per precision (after a warm-up)")
    ap.add_argument("--classes", nargs="+", default=None, help="subset of classes, e.g. A1-B2 A3-B5")
    ap.add_argument("--tight", action="store_true", help="add a float64 run with tol 1e-10")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    args = ap.parse_args()

    from sqwarp._warp import quiet_warp

    quiet_warp()  # no banner or module-load lines, on any Warp version
    wp.init()
    dev = wp.get_device(args.device)
    variants = [("float32", NarrowphaseSettings()), ("float64", NarrowphaseSettings())]
    if args.tight:
        variants.append(("float64", TIGHT))
    classes = [(A, B) for A, B in CLASSES if args.classes is None or class_tag(A, B) in args.classes]
    rows = []
    for A, B in classes:
        t0 = time.perf_counter()
        s, poses, ref = make_case(A, B, args.pairs)
        t_ref = time.perf_counter() - t0
        res = [measure(s, poses, ref, p, st, args.device, args.repeats) for p, st in variants]
        rows.append(
            {
                "class": class_tag(A, B),
                "aspect_ratio": A,
                "blockiness": B,
                "a_min": min(s.a, s.b, s.c),
                "oracle_overlap_median": float(np.median(ref["overlap"])),
                "oracle_time_s": t_ref,
                "results": res,
            }
        )
        print(f"{class_tag(A, B)}: done ({t_ref:.1f} s for pairs and oracle)", file=sys.stderr, flush=True)

    out = {
        "benchmark": "narrowphase_precision",
        "device": args.device,
        "device_name": dev.name,
        "warp_version": wp.config.version,
        "pairs_per_class": args.pairs,
        "repeats": args.repeats,
        "host": platform.node(),
        "reference": "float64 oracle (tests/narrowphase_reference.py) on the float32-rounded inputs",
        "settings_default": NarrowphaseSettings().__dict__,
        "settings_tight": TIGHT.__dict__ if args.tight else None,
        "classes": rows,
    }
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"precision_{dev.name.replace(' ', '_')}.json")
    with open(path, "w") as fh:
        json.dump(out, fh, indent=2)

    hdr = (
        f"{'class':>9s} {'precision':>13s} | {'ov/ov med':>9s} {'max':>8s} | {'ov/a med':>9s} {'max':>8s} | "
        f"{'n deg med':>9s} {'max':>8s} | {'fail':>6s} {'fallbk':>6s} {'iter':>5s} | {'cold ms':>8s} {'warm ms':>8s}"
    )
    print(f"narrow-phase precision on {dev.name} ({args.device}), {args.pairs} pairs per class")
    print(hdr)
    print("-" * len(hdr))
    for row in rows:
        for r in row["results"]:
            label = r["precision"] if r["tol"] == NarrowphaseSettings().tol else f"{r['precision']}*"
            print(
                f"{row['class']:>9s} {label:>13s} | {r['overlap_err_rel_overlap_median']:9.2e} "
                f"{r['overlap_err_rel_overlap_max']:8.1e} | {r['overlap_err_rel_amin_median']:9.2e} "
                f"{r['overlap_err_rel_amin_max']:8.1e} | {r['normal_err_deg_median']:9.2e} "
                f"{r['normal_err_deg_max']:8.1e} | {r['failure_rate']:6.4f} {r['fallback_rate']:6.4f} "
                f"{r['mean_iterations']:5.2f} | {1e3 * r['time_per_launch_cold_s']:8.2f} "
                f"{1e3 * r['time_per_launch_warm_s']:8.2f}"
            )
    if args.tight:
        print(f"* float64 with tol = {TIGHT.tol:g}, tol_stall = {TIGHT.tol_stall:g}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
