# SPDX-License-Identifier: Apache-2.0
"""What ``sqwarp study --per-gpu K`` gives: the same case's seeds run once per K, each pass in its own study
directory (``bench/per_gpu.sh``), compared by throughput.

For each pass: the makespan (wall time of the whole ``sqwarp study`` call, from the line ``study exit RC after N s``
that ``bench/study_gpu.sh`` writes to its log), each run's wall time (``study.csv``), and runs per hour. The K = 1
pass's first run also compiles the kernels, so the single-run time ``t_1`` is the mean over its later runs; the
gain of a pass at K is ``n t_1 / makespan`` (n runs; 1 = no better than one at a time, K = perfect sharing).

    python bench/per_gpu_table.py runs/gpu_k1:LOG1 runs/gpu_k3:LOG3 [--json OUT.json]
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import statistics
from pathlib import Path


def makespan(log: Path) -> float | None:
    """Seconds of the study call, from ``study exit RC after N s`` in its log (None if absent)."""
    text = log.read_text(errors="replace") if log.is_file() else ""
    found = re.findall(r"study exit -?\d+ after ([0-9.]+) s", text)
    return float(found[-1]) if found else None


def pass_record(study_dir: Path, log: Path) -> dict:
    """One pass (its K is the caller's): the cases, the finished runs' wall times [s] in seed order, the devices
    and the makespan [s]."""
    rows = list(csv.DictReader(open(study_dir / "study.csv"))) if (study_dir / "study.csv").is_file() else []
    done = sorted((r for r in rows if r.get("status") == "done"), key=lambda r: int(r["seed"]))
    return {
        "study_dir": str(study_dir),
        "cases": sorted({r["case"] for r in done}),
        "runs": len(done),
        "wall_s": [float(r["wall_time_s"]) for r in done],
        "device": sorted({r["device"] for r in done}),
        "makespan_s": makespan(log),
    }


def table(passes: dict[str, dict]) -> dict:
    """Per pass (``K``, or ``Km`` for K under CUDA MPS): runs, makespan, runs per hour and the gain against one run
    at a time (module docstring)."""
    k1 = passes.get("1")
    t1 = statistics.fmean(k1["wall_s"][1:]) if k1 and len(k1["wall_s"]) > 1 else None
    out = {"t_1_s": t1, "passes": {}}
    for k, p in passes.items():
        ms = p["makespan_s"]
        rate = 3600.0 * p["runs"] / ms if ms else None
        gain = p["runs"] * t1 / ms if (t1 and ms and k != "1") else None
        out["passes"][k] = p | {"mps": k.endswith("m"), "runs_per_hour": rate, "gain_vs_one_at_a_time": gain}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "passes", nargs="+", help="K=STUDY_DIR:LOG for each pass (K, or Km under MPS), e.g. 1=runs/gpu_k1:/tmp/k1.log"
    )
    ap.add_argument("--json", default="", help="write the table here")
    a = ap.parse_args()
    passes = {}
    for spec in a.passes:
        k, rest = spec.split("=", 1)
        d, log = rest.split(":", 1)
        passes[k] = pass_record(Path(d), Path(log))
    t = table(passes)
    for k, p in t["passes"].items():
        print(
            f"K = {k}: {p['runs']} runs of {', '.join(p['cases']) or '-'} on {', '.join(p['device']) or '-'}, "
            f"makespan {p['makespan_s']} s, run wall times {[round(w, 1) for w in p['wall_s']]} s, "
            f"gain {p['gain_vs_one_at_a_time']}"
        )
    print(f"t_1 (K = 1, runs after the first) = {t['t_1_s']} s")
    if a.json:
        Path(a.json).write_text(json.dumps(t, indent=2))


if __name__ == "__main__":
    main()
