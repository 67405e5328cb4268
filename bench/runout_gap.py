# SPDX-License-Identifier: Apache-2.0
"""How much of a deposit's runout is its definition: the runout of each run's last frame with the deposit taken
as the contact network (the reported metric) and as a pile with gaps up to ``g`` still counted as one.

The reported ``runout_radius`` (tubes) and ``runout_distance_network`` (columns) are the farthest reach of the
largest connected component of the contact network at rest (:func:`sqwarp.metrics.deposit_mask`): particles
resting side by side without touching split it. A photograph of the deposit shows the pile those gaps do not
break. Here the deposit is the largest component of :func:`sqwarp.metrics.proximity_pairs` at gaps ``g`` (in
units of d_eq), and the runout is measured on it the same way (:func:`sqwarp.metrics.runout_radius` about the
tube axis, the domain's centre; :func:`sqwarp.metrics.runout_network` from the left wall for columns).
``g = 0`` links every touching pair and, for non-spherical shapes, possibly a few pairs a little apart (the
test is necessary, not sufficient; see ``proximity_pairs``), so its runout is at least the reported one, up to
the float32 rounding of the frames' positions.

    python bench/runout_gap.py STUDY_DIR [STUDY_DIR ...] [--gaps 0 0.05 0.1 0.25 0.5] [--out PREFIX]
        [--keep EARLIER.json]

Prints a table per case (mean ± std over seeds); PREFIX.json and PREFIX.md with --out. Only runs with
``result.h5`` frames count (not the slim copies under ``results/``); ``--keep`` takes the per-seed records of an
earlier PREFIX.json (same gaps) for the runs whose frames are not at hand, so a new seed joins the earlier ones.
Needs h5py.
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

import h5py
import numpy as np

from sqwarp.metrics import axis_extents, deposit_mask, proximity_pairs, runout_network, runout_radius

GAPS = (0.0, 0.05, 0.1, 0.25, 0.5)  #: default gaps [d_eq]


def run_gaps(run_dir: Path, gaps: tuple[float, ...]) -> dict | None:
    """Runout of the run's last frame at each gap; None without frames or a summary."""
    path = run_dir / "result.h5"
    if not path.exists() or not (run_dir / "summary.json").exists():
        return None
    summary = json.loads((run_dir / "summary.json").read_text())
    m = summary["metrics"]
    with h5py.File(path, "r") as f:
        if "frames" not in f or f["frames/position"].shape[0] < 1:
            return None
        cfg = tomllib.loads(f.attrs["config"])
        semi, expo = f["particles/semi_axes"][...], f["particles/exponents"][...]
        x = f["frames/position"][-1].astype(np.float64)
        q = f["frames/quaternion"][-1].astype(np.float64)
        t_last = float(f["frames/time"][-1])
    kind = cfg["run"].get("kind", "column")
    d_eq = cfg["shape"]["d_eq"]
    n = x.shape[0]
    Lx, Ly, _ = cfg["domain"]["size"]
    if kind == "tube":
        reported = m["runout_radius"]

        def runout(dep: np.ndarray) -> float:
            return runout_radius(x, q, semi, expo, dep, (0.5 * Lx, 0.5 * Ly))
    else:
        reported = m["runout_distance_network"]
        ext = axis_extents(q, semi, expo)

        def runout(dep: np.ndarray) -> float:
            return runout_network(x, ext, dep)

    out = {"kind": kind, "reported": reported, "frame_time": t_last, "particle_count": n, "gaps": {}}
    for g in gaps:
        dep = deposit_mask(n, proximity_pairs(x, q, semi, expo, g * d_eq))
        out["gaps"][f"{g:g}"] = {"runout": runout(dep) if dep.any() else float("nan"), "deposit": int(dep.sum())}
    out["deposit_reported"] = m.get("deposit_particle_count")
    return out


def _stat(values: list[float], counts: list[int]) -> tuple[dict, str]:
    """Mean and standard deviation over seeds (0 for one seed), and the table cell with the count range."""
    v = np.asarray(values, dtype=np.float64)
    st = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0}
    return st, f"{st['mean']:.4f} ± {st['std']:.4f} ({min(counts)}-{max(counts)})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("studies", type=Path, nargs="*")
    ap.add_argument("--gaps", type=float, nargs="+", default=list(GAPS), help="gaps in units of d_eq")
    ap.add_argument("--out", type=Path, default=None, help="write PREFIX.json and PREFIX.md")
    ap.add_argument("--keep", type=Path, default=None, help="an earlier PREFIX.json: its runs not measured now")
    a = ap.parse_args(argv)
    gaps = tuple(a.gaps)
    runs: dict[str, dict[str, dict]] = {}
    if a.keep is not None:
        prev = json.loads(a.keep.read_text())
        if tuple(prev["gaps_d_eq"]) != gaps:
            ap.error(f"--keep {a.keep} has gaps {prev['gaps_d_eq']}, not {list(gaps)}")
        runs = {case: dict(c["seeds"]) for case, c in prev["cases"].items()}
    for study in a.studies:
        for rd in sorted(study.glob("runs/*/seed*")):
            r = run_gaps(rd, gaps)
            if r is not None:
                runs.setdefault(rd.parent.name, {})[rd.name] = r
    runs = {case: dict(sorted(seeds.items())) for case, seeds in runs.items()}
    head = "| case | seeds | reported [m] (deposit) | " + " | ".join(f"g = {g:g} d_eq [m] (deposit)" for g in gaps)
    lines = [head + " |", "|---|---|---|" + "---|" * len(gaps)]
    cases = {}
    for case, seeds in runs.items():
        agg, cell = {}, {}
        agg["reported"], cell["reported"] = _stat(
            [s["reported"] for s in seeds.values()], [s["deposit_reported"] for s in seeds.values()]
        )
        for g in gaps:
            key = f"{g:g}"
            agg[key], cell[key] = _stat(
                [s["gaps"][key]["runout"] for s in seeds.values()], [s["gaps"][key]["deposit"] for s in seeds.values()]
            )
        cases[case] = {"seeds": seeds, "mean": agg}
        lines.append(f"| {case} | {len(seeds)} | " + " | ".join(cell.values()) + " |")
    table = "\n".join(lines)
    print(table)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.with_suffix(".json").write_text(json.dumps({"gaps_d_eq": gaps, "cases": cases}, indent=1) + "\n")
        doc = (
            "# Runout against the deposit's definition (`bench/runout_gap.py`)\n\n"
            "Reported: the farthest reach of the contact network's largest component at rest (R_f about the tube "
            "axis, L_f from the left wall). g: the same reach of the largest component of the proximity graph "
            "(`sqwarp.metrics.proximity_pairs`: particles no more than g apart along each of seven separating axes, "
            "the line of centres and both particles' body axes), on each run's last frame, g in units of the "
            "case's d_eq. Mean ± standard deviation over seeds; in brackets the deposit's particle count (range "
            "over seeds). Frames store float32 positions, so a pair touching by less than about 1e-8 m can drop "
            "out at g = 0.\n\n" + table + "\n"
        )
        a.out.with_suffix(".md").write_text(doc)
        print(f"wrote {a.out.with_suffix('.json')} and {a.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
