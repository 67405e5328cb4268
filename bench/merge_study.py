# SPDX-License-Identifier: Apache-2.0
"""Gather a study's finished runs from several (slim) study directories into one, e.g. the runs of several GPU
sessions into ``results/NAME``, then rewrite its tables from the runs it holds.

    python bench/merge_study.py STUDY.toml DEST SRC [SRC ...]

For every (case, seed) of the study file, the first SRC (in the order given) whose run directory holds a finished
run with its ``result.h5`` gives the run (``summary.json`` and ``result.h5``, copied as they are: slim ones stay
slim); where none has a ``result.h5``, the first with a ``summary.json`` gives that alone. A run whose stored config
is not the study's case config is refused (``sqwarp study --tables-only`` checks it, naming the keys). DEST gets
the study file (``study.toml``), ``runs/<case>/seed<k>/`` and the tables; the report is ``sqwarp report DEST``.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path


def main(study_file: str, dest: str, sources: list[str]) -> int:
    from sqwarp.study import load_study, run_study

    study = load_study(study_file, dest)
    d = Path(dest)
    picked: dict[str, int] = {}
    missing = []
    for t in study.tasks():
        rel = Path("runs") / t.case / f"seed{t.seed}"
        cands = [Path(s) / rel for s in sources if (Path(s) / rel / "summary.json").is_file()]
        full = [c for c in cands if (c / "result.h5").is_file()]
        src = (full or cands or [None])[0]
        if src is None:
            missing.append(f"{t.case} seed {t.seed}")
            continue
        out = d / rel
        if out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True)
        for f in ("summary.json", "result.h5"):
            if (src / f).is_file():
                shutil.copy2(src / f, out / f)
        root = str(src.parent.parent.parent)
        picked[root] = picked.get(root, 0) + 1
    (d / "study.toml").write_text(Path(study_file).read_text())
    res = run_study(study_file, d, tables_only=True)
    for root, n in picked.items():
        print(f"{n} runs from {root}")
    done = sum(r["status"] == "done" for r in res.rows)
    print(f"{done}/{len(res.rows)} runs in {d}; missing: {', '.join(missing) or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], sys.argv[3:]))
