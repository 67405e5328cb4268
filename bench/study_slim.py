# SPDX-License-Identifier: Apache-2.0
"""Copy a study directory without its bulk: tables, logs, each run's summary.json and a result.h5 holding only
the series, orientation histograms, velocity fields and metrics (no frames, no per-particle constants), which is
all ``sqwarp report`` reads. For carrying a study back from a GPU machine (transfers are limited to 64 MiB).

    python bench/study_slim.py STUDY_DIR DEST              # what sqwarp report needs (tables, logs, slim result.h5)
    python bench/study_slim.py STUDY_DIR DEST --results    # what results/ keeps: tables, findings, figures, summaries
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import h5py

KEEP_GROUPS = ("series", "orientation", "velocity_field", "metrics")


def slim_result(src: Path, dst: Path) -> None:
    """result.h5 -> its KEEP_GROUPS and root attributes (gzip-compressed)."""
    with h5py.File(src, "r") as f, h5py.File(dst, "w") as g:
        for k, v in f.attrs.items():
            g.attrs[k] = v
        for name in KEEP_GROUPS:
            if name not in f:
                continue
            gs = g.require_group(name)
            for k, v in f[name].attrs.items():
                gs.attrs[k] = v
            for k, ds in f[name].items():
                a = ds[...]
                kw = {"compression": "gzip", "compression_opts": 6} if a.ndim and a.nbytes > 1024 else {}
                gs.create_dataset(k, data=a, **kw)
                for ak, av in ds.attrs.items():
                    gs[k].attrs[ak] = av


def main(src: str, dst: str, results: bool = False) -> int:
    s, d = Path(src), Path(dst)
    d.mkdir(parents=True, exist_ok=True)
    for f in ("study.csv", "study_mean.csv", "study.json", "study.toml", "findings.md", "findings.json"):
        if (s / f).exists():
            shutil.copy2(s / f, d / f)
    if results:
        if (s / "report").exists():
            shutil.copytree(s / "report", d / "report", dirs_exist_ok=True)
        for summ in sorted(s.glob("runs/*/seed*/summary.json")):
            od = d / summ.parent.relative_to(s)
            od.mkdir(parents=True, exist_ok=True)
            shutil.copy2(summ, od / "summary.json")
        print(f"tables, findings, figures and summaries copied from {s} to {d}")
        return 0
    if (s / "logs").exists():
        shutil.copytree(s / "logs", d / "logs", dirs_exist_ok=True)
    n = 0
    for summ in sorted(s.glob("runs/*/seed*/summary.json")):
        rd = summ.parent
        od = d / rd.relative_to(s)
        od.mkdir(parents=True, exist_ok=True)
        shutil.copy2(summ, od / "summary.json")
        if (rd / "result.h5").exists():
            slim_result(rd / "result.h5", od / "result.h5")
        n += 1
    print(f"{n} finished runs copied (slim) from {s} to {d}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], results="--results" in sys.argv[3:]))
