# SPDX-License-Identifier: Apache-2.0
"""The committed studies rebuild from the repository alone: ``sqwarp report results/NAME --out TMP`` draws every
figure, short and tall panels, and writes the committed findings.

Reference: the committed ``findings.json`` of each study (exact equality of the parsed JSON: the findings are a
function of the runs' summaries and slim ``result.h5``, computed with ``math.fsum`` means, so nothing may differ),
the study files (every (case, seed) is a finished row of the committed tables), and the report's own list of what it
skipped (nothing, for these studies)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_report import FIGURES

from sqwarp.report import report
from sqwarp.study import load_study, run_study

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", ["jin2025", "jin2025_lattice"])
def test_committed_study_rebuilds_from_the_repository(name, tmp_path):
    """The report of a committed study into a temporary directory: no run is missing its result file, no figure is
    skipped (the jin2025 set, with short and tall panels; jin2025_lattice has no A = 1 or B series, so only the
    figures its cases give), and its findings equal the committed ones; the tables hold every (case, seed) of the
    study file as a finished run."""
    d = ROOT / "results" / name
    study = load_study(ROOT / "configs" / "study" / f"{name}.toml", d)
    rows = json.loads((d / "study.json").read_text())["rows"]
    assert sorted((r["case"], r["seed"]) for r in rows) == sorted((t.case, t.seed) for t in study.tasks())
    assert all(r["status"] == "done" for r in rows)
    res = report(d, out=tmp_path)
    assert res.warnings == [], res.warnings
    names = {p.name for p in res.paths}
    if name == "jin2025":
        assert res.skipped == [] and set(FIGURES) <= names, (res.skipped, set(FIGURES) - names)
    else:
        assert {"fig5_velocity_contours_tall.png", "fig11_velocity_orientation_tall.png"} <= names
    assert json.loads((tmp_path / "findings.json").read_text()) == json.loads((d / "findings.json").read_text())
    assert (tmp_path / "findings.md").read_text() == (d / "findings.md").read_text()


def test_committed_tables_are_the_run_directories(tmp_path):
    """``sqwarp study --tables-only`` on a copy of results/jin2025's run directories rewrites study.csv exactly as
    committed: the tables are a function of the runs, and the committed ones are not edited by hand."""
    import shutil

    src = ROOT / "results" / "jin2025"
    dst = tmp_path / "jin2025"
    shutil.copytree(src / "runs", dst / "runs", ignore=shutil.ignore_patterns("result.h5"))
    run_study(ROOT / "configs" / "study" / "jin2025.toml", dst, tables_only=True)
    assert (dst / "study.csv").read_text() == (src / "study.csv").read_text()
