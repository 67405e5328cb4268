# SPDX-License-Identifier: Apache-2.0
"""Do the findings' verdicts stand when seeds are added? Each comparison of ``sqwarp report``'s findings, judged on
subsets of the seeds (docs/reproduction.md, "Seeds").

    python bench/verdict_seeds.py STUDY_DIR [--sets 1,2,3 3,4,5] [--json OUT.json]

For every comparison of the five findings (the kinetic-peak window checks left out) whose two cases both have
more seeds than the largest set: its verdict over all their seeds, and over each seed set given. A verdict that
is the same over every set stands; one that changes rests on the realisations. The rule is sqwarp report's: with
3 seeds on each side, two cases of the same mean are told apart 16 % of the time (|d| > sqrt(s_a^2 + s_b^2) is a
Student t of 4 degrees of freedom beyond sqrt(3)), with 5 seeds on each side 6 %.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path


def verdicts(study, seeds: set[int] | None) -> dict[str, tuple[str, int, int]]:
    """label -> (verdict, n_a, n_b) of every comparison, the rows limited to ``seeds`` (None: all)."""
    from sqwarp import report as R

    s = copy.copy(study)
    s.cases = {}
    for name, c in study.cases.items():
        cc = copy.copy(c)
        cc.rows = [r for r in c.rows if seeds is None or int(r.get("seed", -1)) in seeds]
        s.cases[name] = cc
    out = {}
    for f in R.evaluate_findings(s):
        for c in f.comparisons:
            if "peak KE" not in c.label:
                out[f"{f.number}: {c.label}"] = (c.verdict, c.a.n, c.b.n)
    return out


def main() -> None:
    from sqwarp import report as R

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study_dir", type=Path)
    ap.add_argument("--sets", nargs="+", default=["1,2,3", "3,4,5"])
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    study = R.read_study_dir(args.study_dir)
    R.complete_metrics(study)
    sets = [set(map(int, s.split(","))) for s in args.sets]
    full = verdicts(study, None)
    subs = [verdicts(study, s) for s in sets]
    rows = []
    for label, (v, na, nb) in full.items():
        if min(na, nb) <= max(len(s) for s in sets):
            continue  # a case of this comparison has no more seeds than a set
        per = [sub.get(label, ("missing", 0, 0))[0] for sub in subs]
        stands = all(p == v for p in per)
        rows.append({"comparison": label, "all": v, "n": [na, nb], "sets": dict(zip(args.sets, per)), "stands": stands})
    print("| comparison | all seeds (n) | " + " | ".join(f"seeds {s}" for s in args.sets) + " | stands |")
    print("|---|---|" + "---|" * len(args.sets) + "---|")
    for r in rows:
        sets_txt = " | ".join(r["sets"].values())
        n = f"({r['n'][0]}, {r['n'][1]})"
        print(f"| {r['comparison']} | {r['all']} {n} | {sets_txt} | {'yes' if r['stands'] else 'no'} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
