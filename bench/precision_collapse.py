# SPDX-License-Identifier: Apache-2.0
"""Narrow-phase precision on a whole collapse: the same run with the float32 and the float64 narrow phase.

Runs a column config (default: the embedded demo) twice, ``solver.narrowphase_precision = float32`` and
``float64``, same seed, same device, plus a float32 run with the next seed (the spread between realisations),
and reports per run: the energy-balance error
``max_t |E_p + E_k + E_d + E_el - W_wall - (same at t = 0)| / E_p0``, the final runout and deposit height,
narrow-phase failures and fallbacks, and the wall time. A
granular collapse is chaotic, so the two runs' particles part ways after a while; the comparison is of the
statistics the study reports, not of trajectories.

    python bench/precision_collapse.py --device cpu
    python bench/precision_collapse.py --device cuda:0 --config configs/study/short_A1_B2.toml

Writes ``precision_collapse_<device name>_<config name>.json`` under ``--out`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def balance_error(result_h5: str) -> tuple[float, float]:
    """(max |balance - balance(0)| / E_p0, E_p0 [J]) from a run's ``/series``."""
    import h5py

    with h5py.File(result_h5, "r") as f:
        s = {k: f["series"][k][...] for k in f["series"]}
    total = (
        s["potential_energy"]
        + s["kinetic_energy_translational"]
        + s["kinetic_energy_rotational"]
        + s["dissipated_energy"]
        + s["elastic_energy"]
        - s.get("wall_work", 0.0)
    )
    e0 = float(s["potential_energy"][0])
    return float(np.max(np.abs(total - total[0])) / e0), e0


def main() -> None:
    import warp as wp

    from sqwarp.cli import demo_config_text
    from sqwarp.config import load_config
    from sqwarp.runner import run

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--config", default=None, help="config file (default: the embedded demo)")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    args = ap.parse_args()
    from sqwarp._warp import quiet_warp

    quiet_warp()  # no banner or module-load lines, on any Warp version
    wp.init()
    if args.config:
        base = load_config(args.config).to_dict()
    else:
        import tomllib

        base = tomllib.loads(demo_config_text())
    name = base["run"]["name"]
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        # the third run measures the spread between realisations (another seed, float32), the scale against which
        # a difference between the precisions means anything for a chaotic collapse
        runs = (("float32", "float32", 0), ("float64", "float64", 0), ("float32_seed+1", "float32", 1))
        for label, prec, dseed in runs:
            cfg = json.loads(json.dumps(base))
            cfg.setdefault("solver", {})["narrowphase_precision"] = prec
            cfg["run"]["seed"] = int(cfg["run"].get("seed", 0)) + dseed
            cfg.setdefault("output", {})["render_times"] = []
            t0 = time.perf_counter()
            res = run(cfg, out=os.path.join(tmp, label), device=args.device, progress=False)
            wall = time.perf_counter() - t0
            err, e0 = balance_error(str(res.out / "result.h5"))
            m = res.metrics
            rows[label] = {
                "energy_balance_error_rel": err,
                "initial_potential_energy": e0,
                "runout_distance": m.get("runout_distance"),
                "runout_distance_network": m.get("runout_distance_network"),
                "deposit_height": m.get("deposit_height"),
                "stop_reason": res.summary["stop_reason"],
                "simulated_time_s": res.summary["run"]["simulated_time_s"],
                "narrow_failures": res.summary["run"]["narrow_failures"],
                "narrow_fallbacks": res.summary["run"]["narrow_fallbacks"],
                "wall_time_s": wall,
                "solver_steps_per_s": res.summary["run"].get("solver_steps_per_s"),
            }
            r = rows[label]
            print(
                f"{label}: balance error {err:.2e} of E_p0, L_f {r['runout_distance']:.4f} m, "
                f"H_f {r['deposit_height']:.4f} m, failures {r['narrow_failures']}, wall {wall:.0f} s",
                flush=True,
            )
    dev = wp.get_device(args.device)
    out = {
        "benchmark": "narrowphase_precision_collapse",
        "config": name,
        "device": args.device,
        "device_name": dev.name,
        "warp_version": wp.config.version,
        "host": platform.node(),
        "runs": rows,
    }
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"precision_collapse_{dev.name.replace(' ', '_')}_{name}.json")
    with open(path, "w") as fh:
        json.dump(out, fh, indent=2)
    print(path)


if __name__ == "__main__":
    main()
