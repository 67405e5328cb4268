# SPDX-License-Identifier: Apache-2.0
"""Is a difference between two runs of one case the code's or the device's? The same prepared column, collapsed on
two devices (or twice on one), compared frame by frame: how far the particles of one run are from the same
particles of the other, over time.

    python bench/divergence.py config RUN_DIR OUT.toml [--deterministic] [--end 0.2] [--every 0.01]
        # a config that collapses RUN_DIR's prepared column (column.prepared = RUN_DIR/prepared.h5) for --end
        # seconds with a frame every --every seconds (the run's own config otherwise)
    python bench/divergence.py compare A_RUN B_RUN [--json OUT.json]
        # per frame time: the largest and the median distance between the same particle in the two runs [m] and
        # in units of d_eq, and the first time the largest one exceeds 1e-6, 1e-3 and 0.1 d_eq

A collapse is chaotic: two runs that differ by one rounding in the first step drift apart exponentially until they
are different realisations. CPU runs are deterministic; CUDA runs are too in the solver's deterministic mode
(``solver.deterministic``), and otherwise differ from run to run by the order of floating-point atomic adds.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path

import numpy as np


def make_config(run_dir: Path, out: Path, deterministic: bool, end: float, every: float) -> None:
    from sqwarp.config import dumps_toml

    summ = json.loads((run_dir / "summary.json").read_text())
    cfg = summ["config"]
    cfg["column"]["prepared"] = str((run_dir / "prepared.h5").resolve())
    cfg["time"]["end_time"] = end
    cfg["rest"]["min_time"] = end
    cfg["output"].update(frame_interval=every, render_times=[], vtk=False, checkpoint_interval=end)
    cfg["solver"]["deterministic"] = deterministic
    cfg["run"]["name"] = f"{cfg['run']['name']}_divergence"
    out.write_text(dumps_toml(cfg))
    print(out)


def compare(a: Path, b: Path) -> dict:
    import h5py

    with h5py.File(a / "result.h5", "r") as fa, h5py.File(b / "result.h5", "r") as fb:
        ta, tb = fa["frames/time"][...], fb["frames/time"][...]
        n = min(len(ta), len(tb))
        assert np.allclose(ta[:n], tb[:n]), "the runs' frames are at different times"
        cfg = tomllib.loads(fa.attrs["config"])
        d_eq = float(cfg["shape"]["d_eq"])
        rows = []
        for k in range(n):
            d = np.linalg.norm(fa["frames/position"][k].astype(np.float64) - fb["frames/position"][k], axis=1)
            rows.append({"time": float(ta[k]), "max_m": float(d.max()), "median_m": float(np.median(d))})
        devices = [str(f.attrs.get("device", "?")) for f in (fa, fb)]
    first = {}
    for frac in (1e-6, 1e-3, 0.1):
        hit = [r["time"] for r in rows if r["max_m"] > frac * d_eq]
        first[f"{frac:g} d_eq"] = hit[0] if hit else None
    return {"a": str(a), "b": str(b), "devices": devices, "d_eq": d_eq, "frames": rows, "first_time_above": first}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("config")
    c.add_argument("run_dir", type=Path)
    c.add_argument("out", type=Path)
    c.add_argument("--deterministic", action="store_true")
    c.add_argument("--end", type=float, default=0.2)
    c.add_argument("--every", type=float, default=0.01)
    m = sub.add_parser("compare")
    m.add_argument("a", type=Path)
    m.add_argument("b", type=Path)
    m.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.cmd == "config":
        make_config(args.run_dir, args.out, args.deterministic, args.end, args.every)
        return 0
    res = compare(args.a, args.b)
    d = res["d_eq"]
    print(f"{res['devices'][0]} ({res['a']}) against {res['devices'][1]} ({res['b']}), d_eq = {d:g} m")
    for r in res["frames"]:
        print(
            f"  t = {r['time']:.3f} s: max {r['max_m']:.3e} m ({r['max_m'] / d:.2e} d_eq), median {r['median_m']:.3e} m"
        )
    print(f"  first frame above: {res['first_time_above']}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
