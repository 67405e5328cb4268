# SPDX-License-Identifier: Apache-2.0
"""The preparation experiment: the same cases prepared two ways, side by side (docs/reproduction.md,
"Preparation").

    python bench/preparation_table.py A_DIR B_DIR [--json OUT.json] [--md OUT.md]

A_DIR and B_DIR are study directories of the same cases (e.g. results/jin2025, random insertion, and
results/jin2025_lattice, the lattice). For every case of B_DIR also in A_DIR and each side: the protocol
(``deposition.insertion``), the height the generated particles started from over H_i (the insertion report's
``top``; for runs without one, the lattice's top from the config, ``sqwarp.scene.lattice.lattice_region``), the
packing fraction of the generated particles and of the prepared column (``packing_fraction_initial``),
(L_f - L_i)/L_i and H_f/H_i, as mean +- sample standard deviation over the seeds, with n; and for each of the last
three whether the two sides differ beyond their combined spread sqrt(s_a^2 + s_b^2) (the rule of sqwarp report).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path


def _runs(study_dir: Path) -> dict[str, list[dict]]:
    rows = json.loads((study_dir / "study.json").read_text())["rows"]
    out: dict[str, list[dict]] = {}
    for r in rows:
        if r.get("status") != "done":
            continue
        s = json.loads((study_dir / r["run_dir"] / "summary.json").read_text())
        out.setdefault(r["case"], []).append(s)
    return out


def _start(summary: dict) -> tuple[float, float]:
    """(top of the generated particles [m], their packing fraction over the footprint up to it)."""
    ins = summary["preparation"].get("insertion")
    if ins and "top" in ins:
        return float(ins["top"]), float(ins["packing_fraction"])
    from sqwarp.config import column_shape, load_config
    from sqwarp.scene.lattice import lattice_region

    cfg = load_config(summary["config"])
    shape = column_shape(cfg)
    _, hi, n = lattice_region(cfg, shape)
    col = cfg.sections["column"]
    footprint = col["length"] * cfg.sections["domain"]["size"][1]
    return float(hi[2]), n * shape.volume / (footprint * hi[2])


def _stat(values: list[float]) -> dict:
    v = [x for x in values if isinstance(x, (int, float)) and math.isfinite(x)]
    return {
        "mean": statistics.fmean(v) if v else math.nan,
        "std": statistics.stdev(v) if len(v) > 1 else None,
        "n": len(v),
    }


def side(summaries: list[dict]) -> dict:
    H = [s["config"]["column"]["height"] for s in summaries]
    starts = [_start(s) for s in summaries]
    return {
        "insertion": sorted({s["config"].get("deposition", {}).get("insertion", "lattice") for s in summaries}),
        "start_over_H": _stat([t / h for (t, _), h in zip(starts, H)]),
        "generated_packing": _stat([p for _, p in starts]),
        "column_packing": _stat([s["metrics"]["packing_fraction_initial"] for s in summaries]),
        "normalized_runout": _stat([s["metrics"]["normalized_runout"] for s in summaries]),
        "normalized_height": _stat([s["metrics"]["normalized_height"] for s in summaries]),
    }


def differs(a: dict, b: dict) -> str:
    """ "beyond" when |a - b| > sqrt(sa^2 + sb^2), else "within" ("n/a" without a spread)."""
    if a["std"] is None or b["std"] is None:
        return "n/a"
    return "beyond" if abs(a["mean"] - b["mean"]) > math.hypot(a["std"], b["std"]) else "within"


def table(a_dir: Path, b_dir: Path) -> list[dict]:
    A, B = _runs(a_dir), _runs(b_dir)
    out = []
    for case in B:
        if case not in A:
            continue
        sa, sb = side(A[case]), side(B[case])
        keys = ("column_packing", "normalized_runout", "normalized_height")
        out.append({"case": case, "a": sa, "b": sb, "difference": {k: differs(sa[k], sb[k]) for k in keys}})
    return out


def _f(s: dict, digits: int = 3) -> str:
    if s["n"] == 0:
        return "n/a"
    sd = f" ± {s['std']:.2g}" if s["std"] is not None else ""
    return f"{s['mean']:.{digits}g}{sd}"


def markdown(rows: list[dict], a_name: str, b_name: str) -> str:
    head = (
        "| case | protocol | n | start / H_i | generated packing | column packing | (L_f - L_i)/L_i | H_f/H_i |\n"
        "|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        for tag, name in (("b", b_name), ("a", a_name)):
            s = r[tag]
            lines.append(
                f"| {r['case'] if tag == 'b' else ''} | {', '.join(s['insertion'])} ({name}) | "
                f"{s['normalized_runout']['n']} | {_f(s['start_over_H'], 2)} | {_f(s['generated_packing'], 2)} | "
                f"{_f(s['column_packing'])} | {_f(s['normalized_runout'])} | {_f(s['normalized_height'])} |"
            )
        d = r["difference"]
        lines.append(
            f"| | difference | | | | {d['column_packing']} | {d['normalized_runout']} | {d['normalized_height']} |"
        )
    return head + "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a_dir", type=Path)
    ap.add_argument("b_dir", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--md", type=Path, default=None)
    args = ap.parse_args()
    rows = table(args.a_dir, args.b_dir)
    md = markdown(rows, args.a_dir.name, args.b_dir.name)
    print(md)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if args.md:
        args.md.write_text(md)


if __name__ == "__main__":
    main()
