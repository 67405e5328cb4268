# SPDX-License-Identifier: Apache-2.0
"""``sqwarp report``: figures, summary table and findings of a study directory (no simulation).

Every study here is synthetic: its study.json rows, summary.json files and result.h5 files (in the layout of
``sqwarp/runner.py``: /series, /orientation, /velocity_field, no /frames) are written by the helpers below from
closed-form trends chosen so the expected verdicts are known. Seeds get metric offsets of exactly -d, 0, +d, so a
case's sample standard deviation over three seeds is exactly d (ddof = 1: (d^2 + 0 + d^2) / 2 = d^2) and every
spread of the findings rule is known in closed form.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from sqwarp import report as R

THETAS = (0.0, 45.0, 90.0, 135.0)
SHAPES = [(1 / 3, 2.0), (0.5, 2.0), (1.0, 2.0), (2.0, 2.0), (3.0, 2.0), (1.0, 3.0), (1.0, 4.0), (1.0, 5.0)]
#: orientation-series runouts built to satisfy findings 3 and 4 (short: 135 largest, tall: 90 largest)
THETA_RUNOUT = {
    "short": {0.0: 0.9, 45.0: 1.3, 90.0: 1.35, 135.0: 1.45},
    "tall": {0.0: 1.4, 45.0: 1.9, 90.0: 2.1, 135.0: 2.0},
}
PEAK_TIME = 0.12  # [s] translational KE peak of every synthetic run (inside the 0.05-0.2 s window)


def holds_model(h: str, A: float, B: float, theta: float | None) -> tuple[float, float]:
    """(normalised runout, normalised height) built so that all five findings hold with margins >> spread:
    runout 2.1 - 0.5 |ln A| - 0.2 (B - 2) peaks at A = 1 and falls with B, the height mirrors it; tall columns
    run out 1.5 x further and stand 0.8 x as high."""
    if theta is not None:
        return THETA_RUNOUT[h][theta], 0.8
    r = 2.1 - 0.5 * abs(math.log(A)) - 0.2 * (B - 2.0)
    z = 0.75 + 0.1 * abs(math.log(A)) + 0.06 * (B - 2.0)
    return (1.5 * r, 0.8 * z) if h == "tall" else (r, z)


def case_name(h: str, A: float, B: float, theta: float | None) -> str:
    a = "0.333" if math.isclose(A, 1 / 3) else f"{A:g}"
    return f"{h}_A{a}_B{B:g}" + (f"_theta{theta:g}" if theta is not None else "")


def all_cases() -> list[tuple[str, float, float, float | None]]:
    out = [(h, A, B, None) for h in ("short", "tall") for A, B in SHAPES]
    return out + [(h, 3.0, 2.0, th) for h in ("short", "tall") for th in THETAS]


def _smooth(x: np.ndarray) -> np.ndarray:
    s = np.clip(x, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _series(T: float, e0: float, fpr: float, kp: float) -> dict[str, np.ndarray]:
    """Energies that decay to rest: E_p from E_p0 to fpr E_p0, a Gaussian KE_t peak at PEAK_TIME of height kp E_p0,
    the dissipated energy rising to (1 - fpr) E_p0."""
    t = np.arange(0.0, T + 1e-9, 0.005)
    pe = e0 * (1.0 - (1.0 - fpr) * _smooth(t / 0.4))
    ke = e0 * kp * np.exp(-(((t - PEAK_TIME) / 0.05) ** 2))
    z = 6.0 - 20.0 * kp * np.exp(-(((t - PEAK_TIME) / 0.1) ** 2))
    return {
        "time": t,
        "potential_energy": pe,
        "kinetic_energy_translational": ke,
        "kinetic_energy_rotational": 0.1 * ke,
        "dissipated_energy": e0 * (1.0 - fpr) * _smooth(t / 0.45),
        "elastic_energy": np.zeros_like(t),
        "wall_work": np.zeros_like(t),
        "contact_count": (z * 500).astype(np.int64),
        "coordination_number": z,
        "mean_normal_force": 0.01 + 0.005 * np.exp(-t / 0.2),
        "max_overlap_ratio": np.full_like(t, 0.01),
        "newton_failures": np.zeros(t.size, np.int64),
        "deposit_kinetic_energy": ke,
    }


def _velocity_field(t: float, runout: float, height: float) -> np.ndarray:
    """Mean speed (nz, nx) on the runner's 50 x 20 grid of the 0.5 x 0.2 m box: a deposit growing from the 0.06 m
    column to its runout, NaN outside."""
    xc, zc = np.meshgrid(np.linspace(0.005, 0.495, 50), np.linspace(0.005, 0.195, 20))
    L = 0.06 * (1.0 + runout * min(t / 0.4, 1.0))
    top = height * (1.0 - 0.7 * xc / L)
    return np.where((xc < L) & (zc < top), 0.5 * np.exp(-t / 0.3) * (0.2 + xc / L), np.nan)


def write_result(path: Path, h: str, theta: float | None, runout: float, seed: int, T: float = 0.6) -> None:
    """A result.h5 without /frames, as carried back from a GPU machine."""
    import h5py

    e0 = 0.08
    H = 0.06 if h == "short" else 0.18
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        f.attrs["config"] = "[run]\nname = 'synthetic'\n"
        for k, v in _series(T, e0, 0.9 - 0.15 * runout, 0.05 + 0.02 * runout).items():
            f.create_dataset(f"series/{k}", data=v)
        g = f.create_group("orientation")
        g["edges_deg"] = np.linspace(0.0, 180.0, 19)
        for k, t in enumerate(np.arange(0.0, T + 1e-9, 0.05)):
            mu = 90.0 if theta is None else theta
            spread = 60.0 if theta is None else 10.0 + 40.0 * t
            ang = (rng.normal(mu, spread, 2000)) % 180.0
            g[f"frame_{k:06d}"] = np.histogram(ang, bins=18, range=(0.0, 180.0))[0]
            g.attrs[f"time_{k:06d}"] = float(t)
        v = f.create_group("velocity_field")
        v["x_edges"], v["z_edges"] = np.linspace(0.0, 0.5, 51), np.linspace(0.0, 0.2, 21)
        for t in (0.0, 0.1, 0.25, 0.5):
            v[f"t_{t:.4f}"] = _velocity_field(t, runout, H)


def make_study(
    root: Path,
    model=holds_model,
    cases=None,
    seeds=(1, 2, 3),
    noise: float = 0.02,
    h5: bool = True,
    failed: tuple[str, ...] = (),
) -> Path:
    """Write a study directory: one row per case and seed (seed k gets offset (k - mean seed) x noise on the
    runout and height), an aggregate per case, summary.json and (with ``h5``) result.h5 per done run. Cases in
    ``failed`` get one more seed whose run failed (no metrics, no run files)."""
    rows, agg = [], []
    mid = 0.5 * (min(seeds) + max(seeds))
    for h, A, B, th in cases or all_cases():
        name = case_name(h, A, B, th)
        r0, z0 = model(h, A, B, th)
        base = {"case": name, "kind": "column", "aspect_ratio": A, "blockiness": B}
        base |= {"orientation": "random" if th is None else th, "column_height": 0.06 if h == "short" else 0.18}
        done = []
        for s in seeds:
            d = (s - mid) * noise
            m = {"normalized_runout": r0 + d, "normalized_height": z0 + d, "runout_distance": 0.06 * (2 + r0 + d)}
            m |= {"deposit_height": 0.05, "initial_potential_energy": 0.08, "energy_balance_error": 0.01}
            m |= {"peak_kinetic_time": PEAK_TIME, "collapse_duration": (3.1 if th == 0.0 else 0.7) + d}
            run_dir = f"runs/{name}/seed{s}"
            row = base | m | {"seed": s, "run_dir": run_dir, "status": "done", "narrow_failures": 0}
            rows.append(row | {"device": "synthetic", "wall_time_s": 10.0 + s, "attempts": 1, "error": None})
            done.append(m)
            (root / run_dir).mkdir(parents=True)
            (root / run_dir / "summary.json").write_text(json.dumps({"metrics": m, "stop_reason": "rest"}))
            if h5:
                write_result(root / run_dir / "result.h5", h, th, r0, s)
        if name in failed:
            rows.append(base | {"seed": max(seeds) + 1, "run_dir": f"runs/{name}/seed{max(seeds) + 1}"})
            rows[-1] |= {"status": "failed", "error": "synthetic failure", "normalized_runout": None}
        a = base | {"n": len(done)}
        for k in done[0]:
            v = [m[k] for m in done]
            a |= {f"{k}_mean": float(np.mean(v)), f"{k}_std": float(np.std(v, ddof=1)) if len(v) > 1 else None}
        agg.append(a)
    data = {"study": "synthetic", "varying": ["shape.aspect_ratio"], "rows": rows, "aggregate": agg}
    (root / "study.json").write_text(json.dumps(data))
    return root


FIGURES = [
    "fig4_shape.png",
    "fig5_velocity_contours.png",
    "fig5_velocity_contours_tall.png",
    "fig6_energies.png",
    "fig7_energy_characteristics.png",
    "fig8_coordination.png",
    "fig9_mean_normal_force.png",
    "fig10_orientation.png",
    "fig11_velocity_orientation.png",
    "fig11_velocity_orientation_tall.png",
    "fig12_orientation_polar.png",
    "fig12_orientation_polar_tall.png",
    "fig13_energies.png",
    "fig13_kinetic_tail.png",
]
"""Every figure of a study with short and tall columns of the shape and orientation series."""


@pytest.fixture(scope="module")
def full_report(tmp_path_factory: pytest.TempPathFactory) -> R.ReportResult:
    root = make_study(tmp_path_factory.mktemp("study"))
    return R.report(root)


def test_every_figure_written(full_report: R.ReportResult) -> None:
    """Reference: the figure list of docs/report.md. A full synthetic study (both heights, shape and orientation
    series, three seeds) must give every figure, each a real image: PNG > 8 kB and pixel values not constant (a
    blank canvas has zero standard deviation), plus the summary table and the findings files."""
    import matplotlib.image as mpimg

    names = {p.name for p in full_report.paths}
    assert set(FIGURES) <= names, set(FIGURES) - names
    for n in FIGURES:
        p = full_report.out / n
        assert p.stat().st_size > 8000, n
        assert float(np.std(mpimg.imread(p))) > 0.01, n
    assert full_report.skipped == []
    table = (full_report.out / "summary_table.md").read_text()
    assert "short_A1_B2" in table and "2.1 ± 0.02 (n=3)" in table
    assert (full_report.study_dir / "findings.md").is_file()
    js = json.loads((full_report.study_dir / "findings.json").read_text())
    assert [f["number"] for f in js] == [1, 2, 3, 4, 5]


def test_findings_hold_when_built_to_hold(full_report: R.ReportResult) -> None:
    """Reference: holds_model, whose every claimed difference is >= 0.05 while the spread is exactly
    sqrt(2) x 0.02 = 0.028 (the peak-time window compares the exact 0.12 s with a zero spread), so every finding
    holds; the energy ratios completed from /series equal the closed form of _series (final E_p ratio
    0.9 - 0.15 x 2.1 for A1-B2 short, kinetic peak at the 0.12 s sample)."""
    assert [f.verdict for f in full_report.findings] == ["holds"] * 5
    f1 = full_report.findings[0]
    assert len(f1.comparisons) == 16 and not f1.missing
    c = f1.comparisons[0]
    assert c.spread == pytest.approx(math.sqrt(2) * 0.02, rel=1e-9)
    assert "weakens" in f1.note
    f3 = full_report.findings[2]
    assert any("collapse_duration" in c.label for c in f3.comparisons)
    study = R.read_study_dir(full_report.study_dir)
    R.complete_metrics(study)
    assert study.cases["short_A1_B2"].stat("final_potential_ratio").mean == pytest.approx(0.9 - 0.15 * 2.1, abs=1e-12)
    assert study.cases["short_A1_B2"].stat("peak_kinetic_time").mean == pytest.approx(PEAK_TIME, abs=1e-12)


def test_compare_rule_exact() -> None:
    """Reference: the findings rule in docs/report.md, on hand-made means: with stds 0.1 and 0.1 the spread is
    sqrt(0.02) = 0.1414, so a difference of 0.2 holds, 0.1 is within, -0.2 does not hold; one seed on a side
    decides by sign and is marked "(1 seed)"; parts combine as documented."""
    s = R.Stat
    assert R.compare(s(1.0, 0.1, 3), s(0.8, 0.1, 3)) == ("holds", pytest.approx(math.sqrt(0.02)))
    assert R.compare(s(1.0, 0.1, 3), s(0.9, 0.1, 3))[0] == "within the spread"
    assert R.compare(s(0.8, 0.1, 3), s(1.0, 0.1, 3))[0] == "does not hold"
    assert R.compare(s(0.8, None, 1), s(0.7, 0.1, 3)) == ("holds (1 seed)", None)
    assert R.compare(s(0.19, 0.02, 3), s.constant(0.2))[0] == "within the spread"
    assert R.combine(["holds", "within the spread"]) == "within the spread"
    assert R.combine(["holds", "does not hold", "within the spread"]) == "does not hold"
    assert R.combine(["holds (1 seed)", "holds"]) == "holds (1 seed)"
    assert R.combine([]) == "not tested"


def _b_cases() -> list[tuple[str, float, float, None]]:
    return [(h, 1.0, B, None) for h in ("short", "tall") for B in (2.0, 3.0, 4.0, 5.0)]


def test_finding_reversed_does_not_hold(tmp_path: Path) -> None:
    """Reference: a B series built reversed (runout rising by 0.2 per step of B, height falling by 0.03) against
    a spread of 0.028: every part of finding 2 fails by more than the spread, so it does not hold; findings
    without their cases are "not tested". Only study.json is read (no result files needed)."""

    def reversed_b(h, A, B, th):
        return 1.5 + 0.2 * (B - 2), 0.9 - 0.03 * (B - 2)

    study = R.read_study_dir(make_study(tmp_path, reversed_b, _b_cases(), h5=False))
    f = R.evaluate_findings(study)
    assert f[1].verdict == "does not hold"
    assert {c.verdict for c in f[1].comparisons} == {"does not hold"}
    assert f[2].verdict == "not tested" and f[3].verdict == "not tested"


def test_finding_within_spread(tmp_path: Path) -> None:
    """Reference: B steps of 0.01 in runout and height with seed offsets of 0.05 (spread sqrt(2) x 0.05 = 0.071):
    the trend has the claimed sign but every difference is below the spread, so finding 2 is within the spread."""

    def weak_b(h, A, B, th):
        return 2.0 - 0.01 * (B - 2), 0.8 + 0.01 * (B - 2)

    study = R.read_study_dir(make_study(tmp_path, weak_b, _b_cases(), noise=0.05, h5=False))
    assert R.evaluate_findings(study)[1].verdict == "within the spread"


def test_partial_verdict_counts_its_comparisons(tmp_path: Path) -> None:
    """Reference: a B-series study whose tall columns have not run yet (their rows pending, without metrics):
    finding 2's verdict rests on the 6 short comparisons (B2 > B3 > B4 > B5 for runout and the reverse for
    height) and says so, naming the 4 tall cases without results."""
    root = make_study(tmp_path, holds_model, _b_cases(), h5=False)
    doc = json.loads((root / "study.json").read_text())
    for r in doc["rows"]:
        if r["case"].startswith("tall"):
            for k in ("normalized_runout", "normalized_height", "runout_distance", "deposit_height"):
                r.pop(k, None)
            r["status"] = "pending"
    (root / "study.json").write_text(json.dumps(doc))
    f = R.evaluate_findings(R.read_study_dir(root))[1]
    assert f.verdict == "holds (partial: 6 compared, 4 missing)"
    assert f.missing == [f"tall B{b} (not run)" for b in (2, 3, 4, 5)]


def test_single_seed_marked(tmp_path: Path) -> None:
    """Reference: with one seed per case there is no spread (std undefined, ddof = 1): the sign of each difference
    decides, here all as built by holds_model, and the verdicts carry "(1 seed)"."""
    study = R.read_study_dir(make_study(tmp_path, holds_model, seeds=(1,), h5=False))
    f = R.evaluate_findings(study)
    assert [x.verdict for x in f] == ["holds (1 seed)"] * 5
    assert "(n=1)" in f[0].values


def test_failed_row_and_no_frames(tmp_path: Path) -> None:
    """Reference: a failed row carries no metrics and no run files, and result.h5 has no /frames (as carried back
    from a GPU machine); the report must still write its figures from the done seeds (n = 3 of 4 rows for the case
    with the failure) and skip, with a reason, the figures whose cases the study lacks (no orientation series here)."""
    import h5py

    cases = [("short", A, 2.0, None) for A in (1 / 3, 0.5, 1.0, 2.0, 3.0)]
    root = make_study(tmp_path, holds_model, cases, failed=("short_A1_B2",))
    with h5py.File(root / "runs/short_A1_B2/seed1/result.h5", "r") as f:
        assert "frames" not in f
    res = R.report(root, out=tmp_path / "figs")
    names = {p.name for p in res.paths}
    assert {"fig4_shape.png", "fig5_velocity_contours.png", "fig6_energies.png", "summary_table.md"} <= names
    assert any(s.startswith("skipped fig10_orientation.png") for s in res.skipped)
    assert R.read_study_dir(root).cases["short_A1_B2"].stat("normalized_runout").n == 3
    assert "| short_A1_B2 | column | 3/4 |" in (tmp_path / "figs" / "summary_table.md").read_text()
    # short columns only: finding 1 rests on its 8 short comparisons and says that the tall ones are missing
    assert res.findings[0].verdict == "holds (partial: 8 compared, 1 missing)"
    assert res.findings[0].missing == ["tall A series (no tall cases)"]
    # the findings go to the figure directory given (the study directory is left as it was)
    assert (tmp_path / "figs" / "findings.md").is_file() and not (root / "findings.md").exists()


def test_finding_5_without_tall_columns_is_partial(tmp_path: Path) -> None:
    """Reference: a study of short columns only has none of finding 5's tall-against-short comparisons; its
    verdict rests on the kinetic-peak times alone and must say so (partial), naming each shape case's missing tall
    column, rather than "holds" with nothing missing."""
    cases = [("short", A, 2.0, None) for A in (0.5, 1.0, 2.0)]
    f = R.evaluate_findings(R.read_study_dir(make_study(tmp_path, holds_model, cases, h5=False)))[4]
    assert f.missing == [f"A{a}-B2 tall (not in the study)" for a in ("1/2", "1", "2")]
    assert f.verdict.endswith(f"(partial: {len(f.comparisons)} compared, 3 missing)")
    assert all("peak KE_t" in c.label for c in f.comparisons)


def test_tube_study(tmp_path: Path) -> None:
    """Reference: the Man et al. tube case has none of the column figures; the report writes R_f per seed instead
    (figure and table with each seed's value) and skips the column figures."""
    rows = [
        {"case": "man2021_cubes_tube", "seed": s, "run_dir": f"runs/t/seed{s}", "status": "done", "kind": "tube"}
        | {"aspect_ratio": 1.0, "blockiness": 8.0, "orientation": "random", "column_height": 0.285}
        | {"runout_radius": 0.22 + 0.001 * s, "initial_radius": 0.057, "normalized_runout": 2.9}
        for s in (1, 2)
    ]
    (tmp_path / "study.json").write_text(json.dumps({"study": "tube", "varying": [], "rows": rows, "aggregate": []}))
    res = R.report(tmp_path)
    assert {"tube_runout.png", "tube_runout.md"} <= {p.name for p in res.paths}
    assert "0.222" in (res.out / "tube_runout.md").read_text()
    assert any(s.startswith("skipped fig4_shape.png") for s in res.skipped)
    assert res.warnings  # the run directories have no result.h5


def test_cli_not_a_study(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Reference: the CLI contract (exit status 2 and a ``sqwarp: error:`` line on stderr for bad input), through
    report_main and through ``sqwarp report`` itself, on a directory without study.json and on invalid JSON."""
    from sqwarp.cli import main

    assert R.report_main(argparse.Namespace(study_dir=str(tmp_path), out=None)) == 2
    assert capsys.readouterr().err.startswith("sqwarp: error:")
    (tmp_path / "study.json").write_text("{not json")
    assert main(["report", str(tmp_path)]) == 2
    assert "sqwarp: error:" in capsys.readouterr().err
    with pytest.raises(R.StudyError):
        R.report(tmp_path / "missing")


def test_end_wall_runs_listed(tmp_path: Path) -> None:
    """Reference: metrics.reaches_end_wall's rule, front >= L_box - d_eq / 2, here with L_box = 0.5 m and
    d_eq = 3.17 mm (threshold 0.4984 m). Three runs of one tall case: seed 1 from before the metric, front 0.499 m
    (beyond the threshold: filled in as reached from its result.h5 config); seed 2, front 0.49 m (short of it by
    more than 8 mm: not reached); seed 3 with the metric stored as True by its run. Seeds 1 and 3 must be listed,
    in findings.md too; the short case, whose config has no box, gets no flag."""
    import h5py

    root = make_study(tmp_path, holds_model, [("short", 1.0, 2.0, None), ("tall", 1.0, 2.0, None)])
    doc = json.loads((root / "study.json").read_text())
    box = "[domain]\nsize = [0.5, 0.06, 0.2]\n[shape]\nd_eq = 0.00317\n"
    for r in doc["rows"]:
        if r["case"] == "tall_A1_B2":
            r["runout_distance_network"] = {1: 0.499, 2: 0.49, 3: 0.3}[r["seed"]]
            if r["seed"] == 3:
                r["runout_end_wall"] = True
            else:
                with h5py.File(root / r["run_dir"] / "result.h5", "a") as f:
                    f.attrs["config"] = box
        else:
            r["runout_distance_network"] = 0.499
    (root / "study.json").write_text(json.dumps(doc))
    study = R.read_study_dir(root)
    R.complete_metrics(study)
    seeds = {r["seed"]: r.get("runout_end_wall") for r in study.cases["tall_A1_B2"].done}
    assert seeds == {1: True, 2: False, 3: True}
    assert all("runout_end_wall" not in r for r in study.cases["short_A1_B2"].done)
    listed = R.end_wall_runs(study)
    assert listed == ["tall_A1_B2 seed 1", "tall_A1_B2 seed 3"]
    R.write_findings(R.evaluate_findings(study), root, listed)
    md = (root / "findings.md").read_text()
    assert "reached the end wall" in md and "tall_A1_B2 seed 1, tall_A1_B2 seed 3" in md


def test_end_wall_from_summary_config(tmp_path: Path) -> None:
    """Reference: metrics.reaches_end_wall's rule (threshold 0.4984 m for L_box = 0.5 m, d_eq = 3.17 mm), with the
    box read from ``summary.json``'s ``config`` table where the run directory keeps no ``result.h5`` (a study slimmed
    for results/). Seed 1's front 0.499 m is beyond the threshold (reached), seed 2's 0.49 m is short of it by more
    than 8 mm (not reached); seed 3's summary.json has no config (no flag, as the rule cannot be applied)."""
    root = make_study(tmp_path, holds_model, [("tall", 1.0, 2.0, None)], h5=False)
    doc = json.loads((root / "study.json").read_text())
    for r in doc["rows"]:
        if r.get("status") != "done":
            continue
        r["runout_distance_network"] = {1: 0.499, 2: 0.49, 3: 0.499}[r["seed"]]
        summ = root / r["run_dir"] / "summary.json"
        s = json.loads(summ.read_text())
        if r["seed"] != 3:
            s["config"] = {"domain": {"size": [0.5, 0.06, 0.2]}, "shape": {"d_eq": 0.00317}}
        summ.write_text(json.dumps(s))
    (root / "study.json").write_text(json.dumps(doc))
    study = R.read_study_dir(root)
    R.complete_metrics(study)
    seeds = {r["seed"]: r.get("runout_end_wall") for r in study.cases["tall_A1_B2"].done}
    assert seeds == {1: True, 2: False, 3: None}
    assert R.end_wall_runs(study) == ["tall_A1_B2 seed 1"]
