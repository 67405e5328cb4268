# SPDX-License-Identifier: Apache-2.0
"""Table of a same-bed A/B throughput comparison (``gpu_session.sh ab17``): particle-steps/s per shape and code
version, the mean of each version, and the relative difference of the new code's mean against the old one's.

Reads the JSON records ``bench/throughput.py --load-bed ... --tag <version>_r<k>`` wrote (the version is the tag
without its ``_r<k>`` repeat suffix), prints the table and writes it, with every run, to ``--json``.

    python bench/ab_table.py /tmp/out/ab17_runs --json /tmp/out/ab17.json --target 0.03
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import statistics


def version_of(tag: str) -> tuple[str, int]:
    """'new_r2' -> ('new', 2); 'old' -> ('old', 1)."""
    m = re.fullmatch(r"(.*?)(?:_r(\d+))?", tag)
    return m.group(1), int(m.group(2) or 1)


def load(paths: list[str]) -> list[dict]:
    """The tagged throughput records in ``paths`` (files or directories of ``*.json``), oldest file first."""
    files = []
    for p in paths:
        files += sorted(glob.glob(os.path.join(p, "*.json"))) if os.path.isdir(p) else [p]
    recs = []
    for f in sorted(set(files), key=os.path.getmtime):
        with open(f) as fh:
            try:
                r = json.load(fh)
            except json.JSONDecodeError:
                continue
        if isinstance(r, dict) and r.get("tag") and "particle_steps_per_s" in r:
            r["_file"] = os.path.basename(f)
            recs.append(r)
    return recs


def table(recs: list[dict], new: str, old: str, target: float) -> dict:
    cases: dict[tuple[str, int], dict] = {}
    for r in recs:
        ver, rep = version_of(r["tag"])
        c = cases.setdefault((r["case"], int(r["N"])), {"case": r["case"], "N": int(r["N"]), "runs": []})
        src = r.get("sqwarp_source") or {}
        bed = r.get("bed") or {}
        c["runs"].append(
            {
                "version": ver,
                "repeat": rep,
                "tag": r["tag"],
                "particle_steps_per_s": r["particle_steps_per_s"],
                "wall_time_s": r["wall_time_s"],
                "steps": r["steps"],
                "contacts_per_particle": r.get("contacts_per_particle"),
                "pair_list_grows": r.get("pair_list_grows"),
                "rollbacks": r.get("rollbacks"),
                "code_label": src.get("label"),
                "sqwarp_file": src.get("sqwarp_file"),
                "kernels_file": src.get("kernels_file"),
                "modules_digest": src.get("modules_digest"),
                "bed_path": r.get("bed_path"),
                "bed_time": bed.get("time"),
                "device_name": r.get("device_name"),
                "warp_version": r.get("warp_version"),
                "file": r["_file"],
            }
        )
    out = []
    for c in cases.values():
        by = {}
        for run in c["runs"]:
            by.setdefault(run["version"], []).append(run["particle_steps_per_s"])
        c["mean"] = {v: statistics.fmean(x) for v, x in by.items()}
        # spread of the repeats of one version (max - min over the mean): the noise the difference is read against
        c["spread"] = {v: (max(x) - min(x)) / statistics.fmean(x) for v, x in by.items()}
        c["same_bed"] = len({run["bed_path"] for run in c["runs"]}) == 1 and None not in {
            run["bed_path"] for run in c["runs"]
        }
        for v in (new, old):
            runs = [run for run in c["runs"] if run["version"] == v]
            c[f"{v}_code"] = sorted({f"{r['code_label']} {r['modules_digest']} {r['kernels_file']}" for r in runs})
        if new in c["mean"] and old in c["mean"]:
            rel = c["mean"][new] / c["mean"][old] - 1.0
            c["relative_difference_new_vs_old"] = rel
            c["within_target"] = rel >= -target
        out.append(c)
    return {"new": new, "old": old, "target_max_loss": target, "cases": out}


def render(res: dict) -> str:
    new, old = res["new"], res["old"]
    lines = [
        f"{'case':>8s} {'N':>9s}  {'runs (particle-steps/s, in order)':<60s} {'mean ' + new:>12s} {'mean ' + old:>12s}"
        f" {'new/old-1':>10s}  spread new/old",
    ]
    for c in res["cases"]:
        runs = " ".join(f"{r['tag']}={r['particle_steps_per_s']:.4g}" for r in c["runs"])
        mn, mo = c["mean"].get(new), c["mean"].get(old)
        rel = c.get("relative_difference_new_vs_old")
        verdict = "" if rel is None else ("ok" if c["within_target"] else f"LOSS > {res['target_max_loss']:.0%}")
        sp = "/".join(f"{c['spread'].get(v, float('nan')):.1%}" for v in (new, old))
        lines.append(
            f"{c['case']:>8s} {c['N']:>9d}  {runs:<60s} {_g(mn):>12s} {_g(mo):>12s} "
            f"{'-' if rel is None else f'{rel:+.2%}':>10s}  {sp}  {verdict}"
            + ("" if c["same_bed"] else "  (NOT the same bed file)")
        )
    for c in res["cases"]:
        for v in (new, old):
            for code in c.get(f"{v}_code", []):
                lines.append(f"  {c['case']} {v}: {code}")
    return "\n".join(lines)


def _g(v) -> str:
    return "-" if v is None else f"{v:.4g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", help="JSON files or directories of them")
    ap.add_argument("--new", default="new", help="version name of the code under test (tag prefix)")
    ap.add_argument("--old", default="old", help="version name of the reference code (tag prefix)")
    ap.add_argument("--target", type=float, default=0.03, help="largest acceptable loss (fraction)")
    ap.add_argument("--json", default=None, help="write the table and every run here")
    args = ap.parse_args()
    res = table(load(args.paths), args.new, args.old, args.target)
    print(render(res))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
