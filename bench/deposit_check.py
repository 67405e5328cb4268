# SPDX-License-Identifier: Apache-2.0
"""Two checks on the column runs of a study, from each run's first and last frame (``result.h5``):

1. **H_i measured like H_f.** ``initial_height`` (the reported H_i) is the highest particle top of the prepared
   column, the paper's nominal column height; H_f is the lowest top across the width at the left wall
   (:func:`sqwarp.metrics.deposit_height`). Here the H_f statistic is also applied to the column at the start of
   the collapse (frame 0, t = 0), ``H_i,wall``, and the deposit height is given as ``H_f / H_i,wall`` and as the
   drop ``H_i,wall - H_f`` [mm]. A shape whose column top is rougher at the wall starts lower by this measure.
2. **Bulk packing fraction** before and after: the volume of the particles whose centre lies in an interior box
   over the box's volume (a particle's volume is ``m / density``). The boxes keep at least 1.5 d_eq clear of
   every wall, the gate, the free surface and the toe: initial x in [0.01, 0.05] m, final x in
   [0.005, 0.035] m, y in [0.008, 0.052] m, z from 0.008 m to 0.01 m below the (initial, final) height.
   Counting by centre is unbiased for a box much larger than a particle: the particles cut by the box faces
   whose centre is outside balance those whose centre is inside.

    python bench/deposit_check.py STUDY_DIR [--out PREFIX] [--keep EARLIER.json]   # a table; PREFIX.json, .md

Only runs with ``result.h5`` frames count (not the slim copies under ``results/``); ``--keep`` takes the per-seed
records of an earlier PREFIX.json for the runs whose frames are not at hand, so a new seed joins the earlier ones.
Needs h5py.
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

import h5py
import numpy as np

from sqwarp.metrics import axis_extents, deposit_height, packing_fraction

#: Box margins [m]: clear of the side walls (y), the floor and the free surface (z)
Y_BOX = (0.008, 0.052)
Z_FLOOR = 0.008
Z_TOP_MARGIN = 0.01


def box_packing(
    x: np.ndarray, vol: np.ndarray, xr: tuple[float, float], yr: tuple[float, float], zr: tuple[float, float]
) -> float:
    """Volume of the particles whose centre lies in the box over the box volume (dimensionless)."""
    inside = ((x[:, 0] > xr[0]) & (x[:, 0] < xr[1]) & (x[:, 1] > yr[0]) & (x[:, 1] < yr[1]) & (x[:, 2] > zr[0])) & (
        x[:, 2] < zr[1]
    )
    return packing_fraction(float(vol[inside].sum()), (xr[1] - xr[0]) * (yr[1] - yr[0]) * (zr[1] - zr[0]))


def check_run(run_dir: Path) -> dict | None:
    """The two checks for one run directory; None without frames."""
    path = run_dir / "result.h5"
    if not path.exists() or not (run_dir / "summary.json").exists():
        return None
    m = json.loads((run_dir / "summary.json").read_text())["metrics"]
    with h5py.File(path, "r") as f:
        if "frames" not in f or f["frames/position"].shape[0] < 2:
            return None
        cfg = tomllib.loads(f.attrs["config"])
        if cfg["run"].get("kind", "column") != "column":
            return None
        semi, expo = f["particles/semi_axes"][...], f["particles/exponents"][...]
        vol = f["particles/mass"][...] / cfg["material"]["density"]
        x0, q0 = f["frames/position"][0].astype(np.float64), f["frames/quaternion"][0].astype(np.float64)
        x1, q1 = f["frames/position"][-1].astype(np.float64), f["frames/quaternion"][-1].astype(np.float64)
    d_eq, width = cfg["shape"]["d_eq"], cfg["domain"]["size"][1]
    # frame 0 is the whole column; the last frame's deposit mask needs the contact pairs, which frames do not
    # hold: detached particles lie far from the left wall, so the wall statistic does not see them
    h0 = deposit_height(x0, axis_extents(q0, semi, expo), None, d_eq=d_eq, width=width)
    h1 = deposit_height(x1, axis_extents(q1, semi, expo), None, d_eq=d_eq, width=width)
    phi0 = box_packing(x0, vol, (0.01, 0.05), Y_BOX, (Z_FLOOR, m["initial_height"] - Z_TOP_MARGIN))
    phi1 = box_packing(x1, vol, (0.005, 0.035), Y_BOX, (Z_FLOOR, m["deposit_height"] - Z_TOP_MARGIN))
    return {
        "initial_height": m["initial_height"],
        "initial_height_wall": h0,
        "deposit_height": m["deposit_height"],
        "deposit_height_check": h1,
        "normalized_height": m["normalized_height"],
        "normalized_height_wall": m["deposit_height"] / h0,
        "initial_height_wall_mm": 1e3 * h0,
        "height_drop_mm": 1e3 * (h0 - m["deposit_height"]),
        "packing_interior_initial": phi0,
        "packing_interior_final": phi1,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="write PREFIX.json and PREFIX.md")
    ap.add_argument("--keep", type=Path, default=None, help="an earlier PREFIX.json: its runs not measured now")
    a = ap.parse_args(argv)
    runs: dict[str, dict[str, dict]] = {}
    if a.keep is not None:
        runs = {case: dict(c["seeds"]) for case, c in json.loads(a.keep.read_text()).items()}
    for rd in sorted(a.study.glob("runs/*/seed*")):
        r = check_run(rd)
        if r is not None:
            runs.setdefault(rd.parent.name, {})[rd.name] = r
    runs = {case: dict(sorted(seeds.items())) for case, seeds in sorted(runs.items())}
    keys = ("normalized_height", "initial_height_wall_mm", "normalized_height_wall", "height_drop_mm")
    keys += ("packing_interior_initial", "packing_interior_final")
    lines = [
        "| case | seeds | H_f/H_i | H_i,wall [mm] | H_f/H_i,wall | H_i,wall - H_f [mm] | packing, column interior"
        " | packing, deposit interior |",
        "|---|---|---|---|---|---|---|---|",
    ]
    cases = {}
    for case, seeds in runs.items():
        agg = {}
        for k in keys:
            v = np.array([s[k] for s in seeds.values()])
            agg[k] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0}
        cases[case] = {"seeds": seeds, "mean": agg}
        cells = [f"{agg[k]['mean']:.3f} ± {agg[k]['std']:.3f}" for k in keys]
        for i, k in ((1, "initial_height_wall_mm"), (3, "height_drop_mm")):
            cells[i] = f"{agg[k]['mean']:.1f} ± {agg[k]['std']:.1f}"
        lines.append(f"| {case} | {len(seeds)} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.with_suffix(".json").write_text(json.dumps(cases, indent=1) + "\n")
        doc = (
            "# Deposit checks (`bench/deposit_check.py`)\n\n"
            "H_i is the prepared column's highest particle top (the paper's nominal height); H_i,wall is the H_f "
            "statistic (lowest top across the width at the left wall) applied to the column at t = 0. Packing: "
            "particle volume with centres in an interior box over the box volume (the script's docstring gives "
            "the boxes). Mean ± standard deviation over seeds.\n\n" + table + "\n"
        )
        a.out.with_suffix(".md").write_text(doc)
        print(f"wrote {a.out.with_suffix('.json')} and {a.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
