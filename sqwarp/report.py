# SPDX-License-Identifier: Apache-2.0
"""``sqwarp report DIR``: the reference study's figures and findings table from a study directory.

A study directory (written by ``sqwarp study``) holds ``study.json`` (rows: one per case and seed, with the case's
configuration fields and the run's scalar metrics; aggregate: one per case) and one run directory per row with
``summary.json`` and ``result.h5``. :func:`report` reads them and writes

- PNG figures (Matplotlib, Agg, no pyplot state) in the figure directory (default ``STUDY_DIR/report``), named
  after the paper's figures (``fig4_shape.png`` ... ``fig13_energies.png``; see ``docs/report.md``),
- ``summary_table.md`` there (per case: seeds, normalised runout and height, energy balance, narrow-phase
  failures, wall time, device),
- ``findings.md`` and ``findings.json`` in the study directory (in the figure directory when one is given): the
  five findings of the paper (as ``docs/report.md`` states them) checked against the study's numbers, one verdict
  each.

Statistics over seeds are recomputed from the rows with status ``done`` (mean, sample standard deviation with
ddof = 1, undefined for a single seed): the definition of ``study.json``'s aggregate. Metrics a row lacks but the
run's ``/series`` gives (final potential, peak translational kinetic and dissipated energy ratios, the time of the
kinetic peak, and ``stop_time``, the last sample's time) are filled in from ``result.h5``, and so is a column's
``runout_end_wall`` (from the box length in the run's config) for runs written before that metric.

Verdict rule for a claim ``a > b`` on two means with standard deviations ``sa``, ``sb`` over seeds: the spread is
``sqrt(sa^2 + sb^2)``; the claim *holds* if ``a - b > spread``, *does not hold* if ``b - a > spread``, and is
*within the spread* otherwise. When either side has a single seed there is no spread: the sign of ``a - b``
decides and the verdict gets ``(1 seed)``. A finding made of several comparisons holds if every part holds, does
not hold if any part does not hold, and is within the spread otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sqwarp.metrics import reaches_end_wall
from sqwarp.study import StudyError

HEIGHTS = ("short", "tall")
#: columns at most this tall [m] are "short" (the study's short columns are 0.06 m, tall ones 0.18 m)
SHORT_MAX_HEIGHT = 0.12
#: energy curves of Figs. 6 and 13: (series name, axis label)
ENERGY_CURVES = (
    ("potential_energy", "$E_p / E_{p0}$"),
    ("kinetic_energy_translational", "$E_{k,t} / E_{p0}$"),
    ("dissipated_energy", "$E_d / E_{p0}$"),
)
#: energy characteristics of Fig. 7: (metric, axis label)
ENERGY_CHARACTERISTICS = (
    ("final_potential_ratio", "final $E_p / E_{p0}$"),
    ("peak_kinetic_translational_ratio", "peak $E_{k,t} / E_{p0}$"),
    ("dissipated_ratio", "dissipated $E_d / E_{p0}$"),
)
RUNOUT_HEIGHT = (("normalized_runout", "$(L_f - L_i) / L_i$"), ("normalized_height", "$H_f / H_i$"))
#: window of the translational kinetic energy peak (end of the accelerating fall to end of the transition) [s]
STAGE_WINDOW = (0.05, 0.2)
CONTOUR_MARGIN = 0.01  #: [m] added beyond the furthest occupied velocity-field cell
TIME_TOL = 0.003  #: [s] a stored field or frame matches a requested time within this (series every 5 ms)
FRAME_TOL = 0.026  #: [s] orientation frames are every 50 ms
MAN2021_RF = (("measured (Man et al. 2021)", 0.225), ("paper's simulation", 0.220))  #: R_f references [m]
DPI = 110
_STYLE = {"short": {"color": "C0", "marker": "o", "ls": "-"}, "tall": {"color": "C3", "marker": "s", "ls": "--"}}


# ---------------------------------------------------------------------------------------------------- data model
def _finite(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class Stat:
    """Mean and sample standard deviation (ddof = 1; None for fewer than 2 values) over ``n`` seeds; ``const``
    marks an exact reference value (no spread, never "1 seed")."""

    mean: float
    std: float | None
    n: int
    const: bool = False

    @classmethod
    def of(cls, values: Iterable[Any]) -> Stat:
        v = np.array([float(x) for x in values if _finite(x)], dtype=np.float64)
        if v.size == 0:
            return cls(math.nan, None, 0)
        return cls(float(v.mean()), float(v.std(ddof=1)) if v.size >= 2 else None, int(v.size))

    @classmethod
    def constant(cls, value: float) -> Stat:
        return cls(float(value), 0.0, 0, True)

    @property
    def ok(self) -> bool:
        return self.const or self.n > 0

    def fmt(self, digits: int = 3) -> str:
        if self.const:
            return f"{self.mean:.{digits}g}"
        if self.n == 0:
            return "n/a"
        if self.std is None:
            return f"{self.mean:.{digits}g} (n=1)"
        return f"{self.mean:.{digits}g} ± {self.std:.2g} (n={self.n})"


@dataclass
class Case:
    """One case of the study (its rows, one per seed, sorted by seed)."""

    name: str
    kind: str  #: "column" or "tube"
    height: str  #: "short", "tall" ("" for tubes)
    A: float  #: aspect ratio c/a
    B: float  #: blockiness m = n
    theta: float | None  #: prescribed long-axis angle [deg]; None: random orientation
    rows: list[dict] = field(default_factory=list)

    @property
    def done(self) -> list[dict]:
        return [r for r in self.rows if r.get("status") == "done"]

    def stat(self, key: str) -> Stat:
        return Stat.of(r.get(key) for r in self.done)

    def first(self) -> dict | None:
        """The done row of the lowest seed."""
        d = self.done
        return d[0] if d else None


@dataclass
class RunData:
    """What the report reads from one ``result.h5``."""

    series: dict[str, np.ndarray]
    fields: dict[float, np.ndarray]  #: /velocity_field speed (nz, nx) [m/s] by time [s]
    x_edges: np.ndarray | None
    z_edges: np.ndarray | None
    orientation: list[tuple[float, np.ndarray]]  #: (time [s], counts (18,)) by time
    edges_deg: np.ndarray | None
    config: str = ""  #: the run's configuration (TOML), the file attribute ``config``


@dataclass
class Study:
    """A loaded study directory."""

    path: Path
    name: str
    varying: list[str]
    cases: dict[str, Case]
    warnings: list[str] = field(default_factory=list)
    _runs: dict[str, RunData | None] = field(default_factory=dict, repr=False)

    def first_run(self, case: Case) -> RunData | None:
        """``result.h5`` of the case's lowest done seed that has one (the seed shown in contours and histograms)."""
        for row in case.done:
            if (self.path / str(row.get("run_dir", "")) / "result.h5").is_file():
                return self.run_data(row)
        return None

    def column_cases(self, height: str | None = None) -> list[Case]:
        return [c for c in self.cases.values() if c.kind == "column" and (height is None or c.height == height)]

    def run_data(self, row: dict | None) -> RunData | None:
        """The row's ``result.h5`` contents (cached); None (with a warning) when it is missing or unreadable."""
        if row is None:
            return None
        key = str(row.get("run_dir", ""))
        if key not in self._runs:
            p = self.path / key / "result.h5"
            self._runs[key] = None
            if not p.is_file():
                self.warnings.append(f"{p} is missing: its run is left out of the curves and contours")
                return None
            try:
                self._runs[key] = read_run(p)
            except (OSError, KeyError, ValueError) as exc:
                self.warnings.append(f"cannot read {p}: {exc}")
        return self._runs[key]


def _orientation(v: Any) -> float | None:
    if v is None or (isinstance(v, str) and v.strip().lower() == "random"):
        return None
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def _num(v: Any, default: float = math.nan) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return default


def _case_from_row(name: str, row: dict) -> Case:
    kind = str(row.get("kind") or ("tube" if "tube" in name else "column"))
    h = _num(row.get("column_height"))
    if kind == "tube":
        height = ""
    elif math.isfinite(h):
        height = "short" if h <= SHORT_MAX_HEIGHT else "tall"
    else:
        height = "tall" if name.startswith("tall") else "short"
    return Case(
        name,
        kind,
        height,
        _num(row.get("aspect_ratio")),
        _num(row.get("blockiness")),
        _orientation(row.get("orientation")),
    )


def read_study_dir(study_dir: str | Path) -> Study:
    """Read ``study.json`` of a study directory (result files are read later, on demand).

    Raises:
        StudyError: no ``study.json``, or it is not a JSON object with a ``rows`` list.
    """
    path = Path(study_dir)
    f = path / "study.json"
    if not f.is_file():
        raise StudyError(f"{path} has no study.json (not a study directory written by sqwarp study)")
    try:
        data = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StudyError(f"cannot read {f}: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        raise StudyError(f"{f} has no 'rows' list")
    cases: dict[str, Case] = {}
    rows = [r for r in data["rows"] if isinstance(r, dict)]
    for row in sorted(rows, key=lambda r: (str(r.get("case")), _num(r.get("seed"), 0.0))):
        name = str(row.get("case", "?"))
        if name not in cases:
            cases[name] = _case_from_row(name, row)
        cases[name].rows.append(row)
    return Study(path, str(data.get("study", path.name)), list(data.get("varying") or []), cases)


def read_run(path: str | Path) -> RunData:
    """Read /series, /velocity_field and /orientation of a ``result.h5`` (/frames is never needed)."""
    import h5py

    with h5py.File(path, "r", locking=False) as f:
        series = {k: np.asarray(v[...]) for k, v in f["series"].items()} if "series" in f else {}
        fields: dict[float, np.ndarray] = {}
        xe = ze = edges = None
        if "velocity_field" in f:
            g = f["velocity_field"]
            fields = {float(k[2:]): np.asarray(g[k][...], np.float64) for k in g if k.startswith("t_")}
            xe = np.asarray(g["x_edges"][...], np.float64) if "x_edges" in g else None
            ze = np.asarray(g["z_edges"][...], np.float64) if "z_edges" in g else None
        orient: list[tuple[float, np.ndarray]] = []
        if "orientation" in f:
            g = f["orientation"]
            for k in g:
                t = g.attrs.get("time_" + k[6:]) if k.startswith("frame_") else None
                if t is not None:
                    orient.append((float(t), np.asarray(g[k][...], np.float64)))
            edges = np.asarray(g["edges_deg"][...], np.float64) if "edges_deg" in g else None
        config = f.attrs.get("config", "")
    orient.sort(key=lambda p: p[0])
    if xe is None or ze is None:
        fields = {}
    return RunData(series, fields, xe, ze, orient, edges, config if isinstance(config, str) else "")


def _e0(row: dict, series: dict[str, np.ndarray]) -> float:
    e0 = row.get("initial_potential_energy")
    if _finite(e0) and e0 > 0:
        return float(e0)
    pe = series.get("potential_energy")
    return float(pe[0]) if pe is not None and len(pe) and pe[0] > 0 else math.nan


def _run_config(study: Study, row: dict, run: RunData | None) -> dict | None:
    """The row's run configuration: ``result.h5``'s ``config`` attribute (TOML) or, where only ``summary.json`` is
    kept (a study slimmed for ``results/``), its ``config`` table; None when neither can be read."""
    if run is not None and run.config:
        try:
            return tomllib.loads(run.config)
        except tomllib.TOMLDecodeError:
            return None
    p = study.path / str(row.get("run_dir", "")) / "summary.json"
    try:
        cfg = json.loads(p.read_text()).get("config")
    except (OSError, ValueError, AttributeError):
        return None
    return cfg if isinstance(cfg, dict) else None


def _end_wall(row: dict, cfg: dict | None) -> bool | None:
    """``runout_end_wall`` of a column row from its config's box length and d_eq (runs from before the metric)."""
    try:
        length, d_eq = float(cfg["domain"]["size"][0]), float(cfg["shape"]["d_eq"])
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    front = row.get("runout_distance_network")
    return reaches_end_wall(float(front), length, d_eq) if _finite(front) else None


def complete_metrics(study: Study) -> None:
    """Fill metrics a done row lacks from its ``result.h5``: energy ratios, peak kinetic time and ``stop_time``
    from ``/series``, and for columns ``runout_end_wall`` from the config's box length (the config of ``result.h5``,
    else of ``summary.json``)."""
    for case in study.cases.values():
        for row in case.done:
            run = study.run_data(row)
            if case.kind == "column" and not isinstance(row.get("runout_end_wall"), bool):
                reached = _end_wall(row, _run_config(study, row, run))
                if reached is not None:
                    row["runout_end_wall"] = reached
            s = run.series if run is not None else {}
            if len(s.get("time", ())) == 0 or len(s.get("potential_energy", ())) == 0:
                continue
            t = np.asarray(s["time"], np.float64)
            e0 = _e0(row, s)
            got = {"stop_time": t[-1], "final_potential_ratio": s["potential_energy"][-1] / e0}
            if "kinetic_energy_translational" in s:
                ke = np.asarray(s["kinetic_energy_translational"], np.float64)
                got["peak_kinetic_translational_ratio"] = ke.max() / e0
                got["peak_kinetic_time"] = t[int(np.argmax(ke))]
            if "dissipated_energy" in s:
                got["dissipated_ratio"] = s["dissipated_energy"][-1] / e0
            for k, v in got.items():
                if not _finite(row.get(k)):
                    row[k] = float(v)


# ---------------------------------------------------------------------------------------------------- case series
def _close(a: float | None, b: float) -> bool:
    return a is not None and math.isfinite(a) and math.isclose(a, b, rel_tol=0.02, abs_tol=1e-9)


def a_series(study: Study, height: str) -> list[Case]:
    """Shape series over the aspect ratio: B = 2, random orientation, sorted by A."""
    cs = [c for c in study.column_cases(height) if c.theta is None and _close(c.B, 2.0)]
    return sorted(cs, key=lambda c: c.A)


def b_series(study: Study, height: str) -> list[Case]:
    """Shape series over the blockiness: A = 1, random orientation, sorted by B."""
    cs = [c for c in study.column_cases(height) if c.theta is None and _close(c.A, 1.0)]
    return sorted(cs, key=lambda c: c.B)


def shape_series(study: Study, height: str) -> list[Case]:
    """The A series followed by the B series (A1-B2 once)."""
    out = a_series(study, height)
    return out + [c for c in b_series(study, height) if c not in out]


def orientation_series(study: Study, height: str) -> list[Case]:
    """Cases with a prescribed long-axis angle, sorted by (A, B, theta)."""
    cs = [c for c in study.column_cases(height) if c.theta is not None]
    return sorted(cs, key=lambda c: (c.A, c.B, c.theta))


def _pick(cases: Sequence[Case], A: float | None = None, B: float | None = None, theta: float | None = None):
    for c in cases:
        if (
            (A is None or _close(c.A, A))
            and (B is None or _close(c.B, B))
            and (theta is None or _close(c.theta, theta))
        ):
            return c
    return None


def _fa(a: float) -> str:
    """A value as the paper writes it: 1/3, 1/2, 1, 2, 3."""
    for frac, s in ((1 / 3, "1/3"), (0.5, "1/2"), (0.25, "1/4")):
        if _close(a, frac):
            return s
    return f"{a:g}"


# ---------------------------------------------------------------------------------------------------- findings
@dataclass
class Comparison:
    """One claim ``a > b`` and its verdict."""

    label: str
    a_case: str
    b_case: str
    a: Stat
    b: Stat
    difference: float
    spread: float | None
    verdict: str


@dataclass
class Finding:
    """One of the paper's findings checked against the study."""

    number: int
    claim: str
    compared: str
    values: str
    verdict: str
    comparisons: list[Comparison] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    note: str = ""


def compare(a: Stat, b: Stat) -> tuple[str, float | None]:
    """Verdict on the claim ``a > b`` (module docstring's rule) and the spread used (None: single seed)."""
    d = a.mean - b.mean
    if any(not s.const and s.n < 2 for s in (a, b)):
        return ("holds" if d > 0 else "does not hold" if d < 0 else "within the spread") + " (1 seed)", None
    spread = math.hypot(a.std or 0.0, b.std or 0.0)
    return ("holds" if d > spread else "does not hold" if -d > spread else "within the spread"), spread


def combine(verdicts: Sequence[str]) -> str:
    """A finding's verdict from its parts' verdicts ("not tested" when there are none)."""
    if not verdicts:
        return "not tested"
    base = [v.replace(" (1 seed)", "") for v in verdicts]
    out = "does not hold" if "does not hold" in base else "holds" if all(v == "holds" for v in base) else None
    out = out or "within the spread"
    return out + (" (1 seed)" if any(v.endswith("(1 seed)") for v in verdicts) else "")


class _Parts:
    """Collects the comparisons of one finding."""

    def __init__(self) -> None:
        self.items: list[Comparison] = []
        self.missing: list[str] = []

    def no_cases(self, study: Study, label: str) -> None:
        """A height of a series the study has no cases of: missing, in a study of columns (a study of tubes
        tests none of the column findings, and says only that)."""
        if study.column_cases():
            self.missing.append(label)

    def add(self, label: str, a: Stat, b: Stat, a_name: str, b_name: str) -> None:
        if not (a.ok and b.ok):
            self.missing.append(label)
            return
        verdict, spread = compare(a, b)
        self.items.append(Comparison(label, a_name, b_name, a, b, a.mean - b.mean, spread, verdict))

    def greater(self, label: str, ca: Case | None, cb: Case | None, key: str) -> None:
        """Claim: mean ``key`` of case ``ca`` > that of case ``cb``."""
        if ca is None or cb is None:
            self.missing.append(label)
            return
        self.add(label, ca.stat(key), cb.stat(key), ca.name, cb.name)

    def finding(self, number: int, claim: str, compared: str, values: Sequence[str], note: str = "") -> Finding:
        verdict = combine([c.verdict for c in self.items])
        if self.items and self.missing:  # a verdict on the parts present only: say how many those are
            verdict += f" (partial: {len(self.items)} compared, {len(self.missing)} missing)"
        return Finding(number, claim, compared, "<br>".join(values), verdict, self.items, self.missing, note)


def _values(prefix: str, cases: Sequence[Case], key: str, label: Callable[[Case], str]) -> str:
    return f"{prefix}: " + ", ".join(f"{label(c)} {c.stat(key).fmt()}" for c in cases)


def _weakening_note(h: str, cs: Sequence[Case]) -> str:
    r = {
        a: (c.stat("normalized_runout").mean if c else math.nan) for a in (1 / 3, 0.5, 1, 2, 3) for c in [_pick(cs, a)]
    }
    drops = [(r[1] - r[0.5], r[0.5] - r[1 / 3]), (r[1] - r[2], r[2] - r[3])]
    parts = []
    for (inner, outer), (x, y) in zip(drops, (("1/2", "1/3"), ("2", "3"))):
        if math.isfinite(inner) and math.isfinite(outer):
            word = "weakens" if abs(outer) < abs(inner) else "does not weaken"
            parts.append(f"A1→A{x} {inner:+.3g}, A{x}→A{y} {outer:+.3g} ({word})")
    return f"{h} runout drop: " + "; ".join(parts) if parts else ""


def finding_1(study: Study) -> Finding:
    """Runout largest and height lowest at A = 1 (B = 2, random orientation), for short and tall columns."""
    parts, values, notes = _Parts(), [], []
    for h in HEIGHTS:
        cs = a_series(study, h)
        if not cs:
            parts.no_cases(study, f"{h} A series (no {h} cases)")
            continue
        for hi, lo in ((1, 0.5), (1, 2), (0.5, 1 / 3), (2, 3)):
            ch, cl = _pick(cs, hi), _pick(cs, lo)
            parts.greater(f"{h} runout A{_fa(hi)} > A{_fa(lo)}", ch, cl, "normalized_runout")
            parts.greater(f"{h} height A{_fa(lo)} > A{_fa(hi)}", cl, ch, "normalized_height")
        for key, word in (("normalized_runout", "runout"), ("normalized_height", "height")):
            values.append(_values(f"{h} {word}", cs, key, lambda c: f"A{_fa(c.A)}"))
        notes.append(_weakening_note(h, cs))
    return parts.finding(
        1,
        "Runout largest and height lowest at A = 1; elongated and flat particles run out less, stand higher, "
        "the effect weakening further from A = 1",
        "B = 2, random orientation: (L_f-L_i)/L_i at A1 > A1/2, A1 > A2, A1/2 > A1/3, A2 > A3; H_f/H_i the "
        "opposite; short and tall",
        values,
        "; ".join(n for n in notes if n),
    )


def finding_2(study: Study) -> Finding:
    """Runout decreasing and height increasing from each B to the next (A = 1)."""
    parts, values = _Parts(), []
    for h in HEIGHTS:
        cs = b_series(study, h)
        if not cs:
            parts.no_cases(study, f"{h} B series (no {h} cases)")
            continue
        parts.missing += [f"{h} B{b:g}" for b in (2.0, 3.0, 4.0, 5.0) if _pick(cs, B=b) is None]
        parts.missing += [f"{h} B{c.B:g} (not run)" for c in cs if not c.stat("normalized_runout").ok]
        done = [c for c in cs if c.stat("normalized_runout").ok]
        for c0, c1 in zip(done[:-1], done[1:]):  # each B with results to the next one with results
            parts.greater(f"{h} runout B{c0.B:g} > B{c1.B:g}", c0, c1, "normalized_runout")
            parts.greater(f"{h} height B{c1.B:g} > B{c0.B:g}", c1, c0, "normalized_height")
        for key, word in (("normalized_runout", "runout"), ("normalized_height", "height")):
            values.append(_values(f"{h} {word}", cs, key, lambda c: f"B{c.B:g}"))
    return parts.finding(
        2,
        "Runout decreases and height increases as B grows",
        "A = 1, random orientation: (L_f-L_i)/L_i at B2 > B3 > B4 > B5 (each B with results to the next), H_f/H_i the "
        "reverse; short and tall",
        values,
    )


def _theta_cases(study: Study, h: str) -> list[Case]:
    return [c for c in orientation_series(study, h) if _close(c.A, 3.0) and _close(c.B, 2.0)]


def _duration_key(cases: Sequence[Case]) -> str:
    has = any(_finite(r.get("collapse_duration")) for c in cases for r in c.done)
    return "collapse_duration" if has else "stop_time"


def finding_3(study: Study) -> Finding:
    """theta = 0 runs out least of the four angles and its motion lasts longest."""
    parts, values = _Parts(), []
    for h in HEIGHTS:
        cs = _theta_cases(study, h)
        if not cs:
            parts.no_cases(study, f"{h} orientation series (no {h} cases)")
            continue
        dur = _duration_key(cs)
        c0 = _pick(cs, theta=0.0)
        for th in (45.0, 90.0, 135.0):
            ct = _pick(cs, theta=th)
            parts.greater(f"{h} runout theta{th:g} > theta0", ct, c0, "normalized_runout")
            parts.greater(f"{h} {dur} theta0 > theta{th:g}", c0, ct, dur)
        values.append(_values(f"{h} runout", cs, "normalized_runout", lambda c: f"θ{c.theta:g}"))
        values.append(_values(f"{h} {dur} [s]", cs, dur, lambda c: f"θ{c.theta:g}"))
        if any(_finite(r.get("front_end_time")) for c in cs for r in c.done):  # runs that record the front
            values.append(_values(f"{h} front_end_time [s]", cs, "front_end_time", lambda c: f"θ{c.theta:g}"))
    return parts.finding(
        3,
        "theta ~ 0 gives a clearly shorter runout than other angles; its motion lasts longest (~3.1 s)",
        "A3-B2: (L_f-L_i)/L_i at theta 45, 90, 135 > theta 0; duration (collapse_duration, else the stop time) "
        "at theta 0 > the others; short and tall (front_end_time, the end of the front's advance, where recorded)",
        values,
    )


def _range_stat(cases: Sequence[Case], key: str) -> tuple[Stat, str]:
    """Range (max - min of the means) over cases, with the spread of the two extreme cases' difference."""
    st = [(c.stat(key), c) for c in cases]
    st = [(s, c) for s, c in st if s.ok]
    if len(st) < 2:
        return Stat(math.nan, None, 0), ""
    (hi, chi), (lo, clo) = max(st, key=lambda p: p[0].mean), min(st, key=lambda p: p[0].mean)
    std = math.hypot(hi.std, lo.std) if hi.std is not None and lo.std is not None else None
    return Stat(hi.mean - lo.mean, std, min(hi.n, lo.n)), f"{chi.name} - {clo.name}"


def finding_4(study: Study) -> Finding:
    """Short: theta 135 runs out furthest; tall: theta 90; the range over theta in {45, 90, 135} is smaller than
    the range over A at B = 2."""
    parts, values = _Parts(), []
    for h, best in (("short", 135.0), ("tall", 90.0)):
        cs = _theta_cases(study, h)
        if not cs:
            parts.no_cases(study, f"{h} orientation series (no {h} cases)")
        if cs:
            cb = _pick(cs, theta=best)
            for th in sorted({0.0, 45.0, 90.0, 135.0} - {best}):
                parts.greater(f"{h} runout theta{best:g} > theta{th:g}", cb, _pick(cs, theta=th), "normalized_runout")
        shapes = a_series(study, h)
        thetas = [c for c in cs if any(_close(c.theta, t) for t in (45.0, 90.0, 135.0))]
        if shapes and thetas:
            rs, ns = _range_stat(shapes, "normalized_runout")
            ro, no = _range_stat(thetas, "normalized_runout")
            parts.add(f"{h} runout range over A > over theta 45-135", rs, ro, ns, no)
            values.append(f"{h} runout range: over A {rs.fmt()} ({ns}); over theta 45-135 {ro.fmt()} ({no})")
        if cs:
            values.append(_values(f"{h} runout", cs, "normalized_runout", lambda c: f"θ{c.theta:g}"))
    return parts.finding(
        4,
        "Short columns: theta ~ 135 runs out furthest; tall columns: theta ~ 90; orientation matters less than "
        "shape, except theta ~ 0",
        "A3-B2 (L_f-L_i)/L_i: short theta135 > the other angles, tall theta90 > the others; range of the means over "
        "theta 45-135 < range over the A series (B = 2), spread of a range = that of its two extreme cases",
        values,
    )


def finding_5(study: Study) -> Finding:
    """Tall columns run out further (normalised) and stand lower than short ones; the kinetic peak lies in the
    transition window."""
    parts, values = _Parts(), []
    short, tall = shape_series(study, "short"), shape_series(study, "tall")
    for c in tall:  # a tall case without its short one compares nothing
        if _pick(short, A=c.A, B=c.B) is None:
            parts.missing.append(f"A{_fa(c.A)}-B{c.B:g} short (not in the study)")
    for cs in short:
        lab = f"A{_fa(cs.A)}-B{cs.B:g}"
        ct = _pick(tall, A=cs.A, B=cs.B)
        if ct is None:
            parts.missing.append(f"{lab} tall (not in the study)")
            continue
        parts.greater(f"{lab} runout tall > short", ct, cs, "normalized_runout")
        parts.greater(f"{lab} height short > tall", cs, ct, "normalized_height")
        r, z = ("normalized_runout", "normalized_height")
        values.append(
            f"{lab}: runout short {cs.stat(r).fmt()} / tall {ct.stat(r).fmt()}; height short {cs.stat(z).fmt()} / "
            f"tall {ct.stat(z).fmt()}"
        )
    lo, hi = (Stat.constant(t) for t in STAGE_WINDOW)
    peaks = []
    for c in study.column_cases():
        s = c.stat("peak_kinetic_time")
        parts.add(f"{c.name} peak KE_t time > {lo.mean:g} s", s, lo, c.name, "window start")
        parts.add(f"{c.name} peak KE_t time < {hi.mean:g} s", hi, s, "window end", c.name)
        peaks += [(s, c.name)] if s.ok else []
    if peaks:
        out = [f"{n} {s.fmt()}" for s, n in peaks if not lo.mean <= s.mean <= hi.mean]
        values.append(
            f"peak KE_t time over {len(peaks)} cases: means {min(p[0].mean for p in peaks):.3g}-"
            f"{max(p[0].mean for p in peaks):.3g} s; outside the window: {', '.join(out) or 'none'}"
        )
    return parts.finding(
        5,
        "Tall columns reach larger normalised runout and smaller normalised height than short ones; three stages: "
        "accelerating fall (0-0.1 s), transition (0.1-0.2 s), decelerating slip",
        "each shape case in both: (L_f-L_i)/L_i tall > short and H_f/H_i short > tall; every column case: time of "
        f"the translational KE peak within {STAGE_WINDOW[0]:g}-{STAGE_WINDOW[1]:g} s",
        values,
    )


def evaluate_findings(study: Study) -> list[Finding]:
    """The five findings of the paper checked against the study (uses the rows' metrics only)."""
    return [f(study) for f in (finding_1, finding_2, finding_3, finding_4, finding_5)]


def findings_markdown(findings: Sequence[Finding]) -> str:
    """The findings table (markdown)."""
    lines = [
        "| # | paper's finding | compared | ours (mean ± std over seeds, n) | verdict |",
        "|---|---|---|---|---|",
    ]
    for f in findings:
        vals = f.values or "no cases in this study"
        if f.note:
            vals += f"<br>note: {f.note}"
        if f.missing:
            shown = ", ".join(f.missing[:4]) + (
                f", ... ({len(f.missing)} in all; findings.json lists them)" if len(f.missing) > 4 else ""
            )
            vals += f"<br>missing (cases not run): {shown}"
        lines.append(f"| {f.number} | {f.claim} | {f.compared} | {vals} | **{f.verdict}** |")
    return "\n".join(lines) + "\n"


def end_wall_runs(study: Study) -> list[str]:
    """The done column runs whose deposit reached the box's end wall (``runout_end_wall``), as "case seed k"."""
    return [
        f"{c.name} seed {r.get('seed')}"
        for c in study.column_cases()
        for r in c.done
        if r.get("runout_end_wall") is True
    ]


def write_findings(findings: Sequence[Finding], study_dir: str | Path, end_wall: Sequence[str] = ()) -> list[Path]:
    """Write ``findings.md`` and ``findings.json`` into the study directory; ``end_wall`` lists the runs whose
    deposit reached the end wall (their runout is the box's length, a lower bound of the free runout)."""
    d = Path(study_dir)
    md = d / "findings.md"
    rule = (
        "Verdict of a claim a > b (means over seeds, stds sa, sb): spread = sqrt(sa^2 + sb^2); holds if a - b > "
        "spread, does not hold if b - a > spread, else within the spread; with a single seed the sign decides, "
        "marked (1 seed). A finding holds if every part holds, does not hold if any part does not hold; a verdict "
        "on some of its comparisons only (cases not run) says how many (partial: k compared, m missing).\n\n"
    )
    walls = ""
    if end_wall:
        walls = (
            "\nRuns whose deposit reached the end wall of the box (their L_f is the box's length, a lower bound of "
            "the runout they would have had in a longer box; a comparison that needs their runout to be the "
            "smaller one cannot be decided by them): " + ", ".join(end_wall) + ".\n"
        )
    md.write_text(
        "# Findings of Jin, Ye & Sun (2025) checked against this study\n\n" + rule + findings_markdown(findings) + walls
    )
    js = d / "findings.json"
    js.write_text(json.dumps(_clean([asdict(f) for f in findings]), indent=2, default=_json_safe, allow_nan=False))
    return [md, js]


def _clean(o: Any) -> Any:
    """Non-finite floats to None (JSON has no NaN), recursively."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (float, np.floating)) and not math.isfinite(o):
        return None
    return o


def _json_safe(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


# ---------------------------------------------------------------------------------------------------- figures
class _Out:
    """Figure directory, paths written and figures skipped."""

    def __init__(self, d: Path) -> None:
        self.dir, self.paths, self.skipped = d, [], []

    def save(self, fig: Any, name: str) -> Path:
        p = self.dir / name
        fig.savefig(p, dpi=DPI)
        self.paths.append(p)
        return p

    def skip(self, name: str, why: str) -> None:
        self.skipped.append(f"skipped {name}: {why}")


def _figure(nrows: int, ncols: int, width: float, height: float, polar: bool = False, grid: bool = False):
    """A Matplotlib figure (Agg, not registered with pyplot) and its (nrows, ncols) axes. ``grid``: fixed margins
    instead of the constrained layout (which costs seconds per figure on grids of many panels)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout=None if grid else "constrained")
    kw = {"subplot_kw": {"projection": "polar"}} if polar else {}
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    if grid:
        fig.subplots_adjust(
            left=0.75 / width, right=1.0 - 1.2 / width, bottom=0.5 / height, top=1.0 - 0.75 / height, wspace=0.3
        )
    return fig, axes


def _errorbars(ax: Any, x: Sequence[float], stats: Sequence[Stat], label: str, style: dict) -> None:
    """Means against x with +-std error bars (none where a single seed)."""
    pts = [(xi, s) for xi, s in zip(x, stats) if s.ok and math.isfinite(xi)]
    if pts:
        ys = [s.mean for _, s in pts]
        err = [s.std if s.std is not None else 0.0 for _, s in pts]
        ax.errorbar([p[0] for p in pts], ys, yerr=err, label=label, capsize=3, **style)


def _shape_axis(ax: Any, values: Sequence[float], log: bool) -> None:
    if log:
        ax.set_xscale("log")
    vals = sorted({round(v, 6) for v in values if math.isfinite(v)})
    ax.set_xticks(vals, [_fa(v) for v in vals])
    ax.minorticks_off()


def _fig_against_shape(study: Study, out: _Out, name: str, metrics: Sequence[tuple[str, str]], title: str) -> None:
    """Metrics (rows) against A at B = 2 and against B at A = 1 (columns), short and tall (Figs. 4 and 7)."""
    series = {h: (a_series(study, h), b_series(study, h)) for h in HEIGHTS}
    if not any(a or b for a, b in series.values()):
        return out.skip(name, "no shape-series cases (random orientation with B = 2 or A = 1)")
    fig, axes = _figure(len(metrics), 2, 9.0, 3.0 * len(metrics) + 0.5)
    for h, (acs, bcs) in series.items():
        for col, (cs, attr) in enumerate(((acs, "A"), (bcs, "B"))):
            for row, (key, _) in enumerate(metrics):
                _errorbars(axes[row, col], [getattr(c, attr) for c in cs], [c.stat(key) for c in cs], h, _STYLE[h])
    for row, (_, label) in enumerate(metrics):
        for col, (attr, what) in enumerate((("A", "aspect ratio A (B = 2)"), ("B", "blockiness B (A = 1)"))):
            ax = axes[row, col]
            cs = [c for h in HEIGHTS for c in series[h][col]]
            _shape_axis(ax, [getattr(c, attr) for c in cs], log=attr == "A")
            ax.set_xlabel(what)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
    fig.suptitle(f"{title} ({study.name}; mean ± std over seeds)")
    out.save(fig, name)


def _fig_orientation(study: Study, out: _Out) -> None:
    """Normalised runout and height against theta (Fig. 10), with the random-orientation A3-B2 reference."""
    name = "fig10_orientation.png"
    series = {h: [c for c in orientation_series(study, h) if c.stat("normalized_runout").ok] for h in HEIGHTS}
    if not any(series.values()):
        return out.skip(name, "no finished orientation-series runs (prescribed long-axis angle)")
    fig, axes = _figure(1, 2, 10.0, 4.0)
    for col, (key, label) in enumerate(RUNOUT_HEIGHT):
        ax = axes[0, col]
        for h, cs in series.items():
            _errorbars(ax, [c.theta for c in cs], [c.stat(key) for c in cs], h, _STYLE[h])
            ref = _pick(a_series(study, h), A=3.0)
            if ref is not None and ref.stat(key).ok:
                ax.axhline(ref.stat(key).mean, color=_STYLE[h]["color"], ls=":", label=f"{ref.name} (random)")
        ax.set_xticks([0, 45, 90, 135])
        ax.set_xlabel("long-axis angle θ [deg]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Orientation series, A3-B2 ({study.name}; mean ± std over seeds)")
    out.save(fig, name)


def _field_at(run: RunData | None, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    if run is None or not run.fields:
        return None
    tk = min(run.fields, key=lambda k: abs(k - t))
    return (run.fields[tk], run.x_edges, run.z_edges) if abs(tk - t) <= TIME_TOL else None


def _occupied_extent(fields: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[float, float]:
    """Furthest x and highest z of any occupied cell, plus the margin, within the grid [m]."""
    xm = zm = 0.0
    for spd, xe, ze in fields:
        ok = np.isfinite(spd)
        cols, rows = np.flatnonzero(ok.any(axis=0)), np.flatnonzero(ok.any(axis=1))
        if cols.size:
            xm = max(xm, min(xe[cols[-1] + 1] + CONTOUR_MARGIN, xe[-1]))
        if rows.size:
            zm = max(zm, min(ze[rows[-1] + 1] + CONTOUR_MARGIN, ze[-1]))
    return xm or float(fields[0][1][-1]), zm or float(fields[0][2][-1])


def _contour_grid(study: Study, out: _Out, name: str, cases: Sequence[Case], times: Sequence[float], title: str):
    """Side-view velocity contours: rows = cases (first seed), columns = times, one shared colour scale."""
    grid = [[_field_at(study.first_run(c), t) for t in times] for c in cases]
    fields = [f for row in grid for f in row if f is not None]
    if not fields:
        return out.skip(name, "no /velocity_field at the requested times in the cases' result.h5")
    vmax = max(float(np.nanmax(f[0])) if np.isfinite(f[0]).any() else 0.0 for f in fields) or 1.0
    xm, zm = _occupied_extent(fields)
    pw = 4.2 if len(times) < 3 else 3.4
    ph = pw * zm / xm  # panel height [in] at equal aspect
    # figure size from the panel size, the gaps (0.3 pw across, 0.75 in down) and the margins of _figure(grid=True)
    W, H = pw * (1.3 * len(times) - 0.3) + 1.95, ph * len(cases) + 0.75 * (len(cases) - 1) + 1.25
    fig, axes = _figure(len(cases), len(times), W, H, grid=True)
    fig.subplots_adjust(hspace=0.75 / ph)
    mesh = None
    for i, c in enumerate(cases):
        for j, t in enumerate(times):
            ax, f = axes[i, j], grid[i][j]
            if f is None:
                ax.text(0.5, 0.5, f"no field at t = {t:g} s", ha="center", va="center", transform=ax.transAxes)
            else:
                spd, xe, ze = f
                mesh = ax.pcolormesh(xe * 1e3, ze * 1e3, np.ma.masked_invalid(spd), vmin=0.0, vmax=vmax, cmap="turbo")
            ax.set_xlim(0.0, xm * 1e3)
            ax.set_ylim(0.0, zm * 1e3)
            ax.set_aspect("equal")
            ax.set_title(f"{c.name}, t = {t:g} s", fontsize=9)
            ax.set_xlabel("x [mm]", fontsize=8)
            ax.set_ylabel("z [mm]", fontsize=8)
            ax.tick_params(labelsize=7)
    if mesh is not None:
        cax = fig.add_axes((1.0 - 1.0 / W, 0.5 / H, 0.18 / W, 1.0 - 1.25 / H))
        fig.colorbar(mesh, cax=cax, label="mean particle speed [m/s]")
    fig.suptitle(title)
    out.save(fig, name)


def _stored_times(study: Study, cases: Sequence[Case]) -> list[float]:
    ts = {t for c in cases for run in [study.first_run(c)] if run is not None for t in run.fields}
    return sorted(t for t in ts if t > TIME_TOL)


def _choose_times(stored: Sequence[float], wanted: Sequence[float], count: int) -> list[float]:
    """The wanted times that are stored, topped up with other stored times (ascending) up to ``count``."""
    chosen = [w for w in wanted if any(abs(s - w) <= TIME_TOL for s in stored)]
    for s in stored:
        if len(chosen) >= count:
            break
        if all(abs(s - c) > TIME_TOL for c in chosen):
            chosen.append(s)
    return sorted(chosen)


def _fig_contours(
    study: Study, out: _Out, base: str, series: Callable, wanted: Sequence[float], count: int, what: str
) -> None:
    """One velocity-contour file per column height (``base.png`` short, ``base_tall.png`` tall) at the wanted
    times stored (topped up with other stored times up to ``count``)."""
    for h in HEIGHTS:
        name = f"{base}.png" if h == "short" else f"{base}_tall.png"
        cases = series(study, h)
        if not cases:
            out.skip(name, f"no {h} {what}-series cases")
            continue
        times = _choose_times(_stored_times(study, cases), wanted, count)
        if not times:
            out.skip(name, f"no velocity field stored at {', '.join(f'{w:g}' for w in wanted)} s")
            continue
        _contour_grid(study, out, name, cases, times, f"Velocity contours, {h} columns, {what} series ({study.name})")


def mean_curve(
    study: Study, case: Case, key: str, normalise: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    """Mean (and std over seeds, None for one seed) of ``/series/key`` of a case's done runs, on the time grid of
    its longest run; a run that stopped earlier (at rest) holds its last value. ``normalise`` divides by E_p0."""
    curves = []
    for row in case.done:
        run = study.run_data(row)
        if run is None or key not in run.series or len(run.series.get("time", ())) == 0:
            continue
        y = np.asarray(run.series[key], np.float64)
        curves.append((np.asarray(run.series["time"], np.float64), y / _e0(row, run.series) if normalise else y))
    if not curves:
        return None
    t = max((c[0] for c in curves), key=len)
    ys = np.array([np.interp(t, ct, cy) for ct, cy in curves])
    return t, ys.mean(axis=0), (ys.std(axis=0, ddof=1) if len(curves) >= 2 else None)


def _curves(ax: Any, study: Study, cases: Sequence[Case], key: str, normalise: bool) -> None:
    """One mean line per case with a +-std band (where n >= 2)."""
    for i, c in enumerate(cases):
        mc = mean_curve(study, c, key, normalise)
        if mc is None:
            continue
        t, m, s = mc
        (line,) = ax.plot(t, m, color=f"C{i % 10}", lw=1.3, label=c.name)
        if s is not None:
            ax.fill_between(t, m - s, m + s, color=line.get_color(), alpha=0.2, lw=0)


def _curve_grid(study: Study, out: _Out, name: str, grid: list[list[tuple]], normalise: bool, title: str) -> None:
    """Panels of time series; ``grid[row][col] = (panel title, cases, series key, y label)``."""
    fig, axes = _figure(len(grid), len(grid[0]), 5.2 * len(grid[0]), 3.3 * len(grid) + 0.5)
    for i, row in enumerate(grid):
        for j, (ptitle, cases, key, ylabel) in enumerate(row):
            ax = axes[i, j]
            _curves(ax, study, cases, key, normalise)
            ax.set_title(ptitle, fontsize=9)
            ax.set_xlabel("time after gate removal [s]")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0] and (i == 0 or not normalise):
                ax.legend(fontsize=7, ncol=2)
    fig.suptitle(f"{title} ({study.name}; mean over seeds, band ± std)")
    out.save(fig, name)


def _fig_energies(study: Study, out: _Out, name: str, series: Callable, what: str) -> None:
    """Energies normalised by E_p0 against time (Figs. 6, 13): rows = energy, columns = short / tall."""
    heights = [h for h in HEIGHTS if series(study, h)]
    if not heights:
        return out.skip(name, f"no {what}-series cases")
    grid = [
        [(f"{h} columns, {what} series", series(study, h), key, label) for h in heights] for key, label in ENERGY_CURVES
    ]
    _curve_grid(study, out, name, grid, True, f"Energy evolution, {what} series")


def _fig_time_series(study: Study, out: _Out, name: str, key: str, ylabel: str, title: str) -> None:
    """A series against time (Figs. 8, 9): rows = shape / orientation series, columns = short / tall."""
    groups = [
        (w, f)
        for w, f in (("shape", shape_series), ("orientation", orientation_series))
        if any(f(study, h) for h in HEIGHTS)
    ]
    heights = [h for h in HEIGHTS if any(f(study, h) for _, f in groups)]
    if not groups:
        return out.skip(name, "no shape- or orientation-series column cases")
    grid = [[(f"{h} columns, {w} series", f(study, h), key, ylabel) for h in heights] for w, f in groups]
    _curve_grid(study, out, name, grid, False, title)


PAPER_THETA0_END = 3.1
"""[s] The paper's end of motion of the tall theta = 0 column ("until about 3.1 s", section 3.2)."""


def _fig_kinetic_tail(study: Study, out: _Out) -> None:
    """The deposit's kinetic energy / E_p0 against time on a log scale, each run of the A3-B2 orientation series
    (colour per angle), with the rest threshold of the runs' config, each run's ``front_end_time`` (a dot on its
    curve) and the paper's 3.1 s: which measure of the end of motion the paper's duration is closest to."""
    name = "fig13_kinetic_tail.png"
    heights = [h for h in HEIGHTS if _theta_cases(study, h)]
    if not heights:
        return out.skip(name, "no orientation-series cases")
    fig, axes = _figure(1, len(heights), max(5.4 * len(heights), 8.0), 3.8)
    for j, h in enumerate(heights):
        ax = axes[0, j]
        thresholds = set()
        for i, c in enumerate(sorted(_theta_cases(study, h), key=lambda c: c.theta)):
            for k, row in enumerate(c.done):
                run = study.run_data(row)
                if run is None or "deposit_kinetic_energy" not in run.series:
                    continue
                t = np.asarray(run.series["time"], np.float64)
                ke = np.asarray(run.series["deposit_kinetic_energy"], np.float64) / _e0(row, run.series)
                label = f"θ{c.theta:g} (n={len(c.done)})" if k == 0 else None
                ax.semilogy(t, np.maximum(ke, 1e-12), color=f"C{i}", lw=0.9, alpha=0.8, label=label)
                te = row.get("front_end_time")
                if _finite(te):
                    ax.semilogy([te], [max(float(np.interp(te, t, ke)), 1e-12)], "o", color=f"C{i}", ms=4)
                cfg = _run_config(study, row, run) or {}
                rest = cfg.get("rest", {}).get("ke_ratio")
                if _finite(rest):
                    thresholds.add(float(rest))
        for r in sorted(thresholds):
            ax.axhline(r, color="k", ls=":", lw=0.8, label=f"rest: {r:g} E_p0")
        ax.axvline(PAPER_THETA0_END, color="k", ls="--", lw=0.8, label="paper: θ0 moves until 3.1 s")
        ax.set_title(f"{h} columns, A3-B2 orientation series", fontsize=9)
        ax.set_xlabel("time after gate removal [s]")
        ax.set_ylabel("deposit kinetic energy / E_p0")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(f"Tail of the kinetic energy (each seed; dots: front_end_time) ({study.name})")
    out.save(fig, name)


def _polar_columns(study: Study, cases: Sequence[Case]) -> list[float | None]:
    """Requested orientation-frame times (0, 0.1, 0.25, 0.5 s stored in some case) and None for the last."""
    runs = [study.first_run(c) for c in cases]
    stored = {t for r in runs if r is not None for t, _ in r.orientation}
    cols: list[float | None] = [w for w in (0.0, 0.1, 0.25, 0.5) if any(abs(s - w) <= FRAME_TOL / 2 for s in stored)]
    return cols + [None] if stored else []


def _frame_at(run: RunData | None, t: float | None) -> tuple[float, np.ndarray] | None:
    if run is None or not run.orientation:
        return None
    if t is None:
        return run.orientation[-1]
    best = min(run.orientation, key=lambda p: abs(p[0] - t))
    return best if abs(best[0] - t) <= FRAME_TOL / 2 else None


def _rose(edges_deg: np.ndarray, frac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outline (theta [rad], r) of a rose diagram: each bin an arc at its value, the 18 bins over [0, 180) deg
    mirrored to [180, 360) (an axis has no sign); one polygon, drawn much faster than one bar per bin."""
    e = np.radians(np.concatenate([edges_deg, edges_deg[1:] + 180.0]))
    f = np.tile(frac, 2)
    th = np.concatenate([np.linspace(e[k], e[k + 1], 4) for k in range(f.size)])
    return th, np.repeat(f, 4)


def _polar_grid(study: Study, out: _Out, name: str, cases: Sequence[Case], title: str) -> None:
    """Polar histograms of the long-axis angle (fraction per bin), rows = cases, columns = times."""
    cols = _polar_columns(study, cases)
    grid = [[_frame_at(study.first_run(c), t) for t in cols] for c in cases]
    if not any(f is not None for row in grid for f in row):
        return out.skip(name, "no /orientation frames in the cases' result.h5")
    runs = [study.first_run(c) for c in cases]
    edges = next((r.edges_deg for r in runs if r is not None and r.edges_deg is not None), np.linspace(0, 180, 19))
    frac = [[f[1] / max(f[1].sum(), 1.0) if f is not None else None for f in row] for row in grid]
    rmax = 1.1 * max(float(x.max()) for row in frac for x in row if x is not None) or 1.0
    W, H = 2.3 * len(cols) + 1.0, 2.6 * len(cases) + 1.2
    fig, axes = _figure(len(cases), len(cols), W, H, polar=True, grid=True)
    fig.subplots_adjust(hspace=0.55, wspace=0.45, top=1.0 - 1.2 / H)
    for i, c in enumerate(cases):
        for j, f in enumerate(grid[i]):
            ax = axes[i, j]
            if f is not None:
                ax.fill(*_rose(edges, frac[i][j]), color="C0", alpha=0.8, lw=0.8)
            ax.set_ylim(0.0, rmax)
            ax.set_xticks(np.radians(np.arange(0, 360, 45)))
            ax.set_yticks([0.5 * rmax, rmax])
            ax.tick_params(labelsize=6)
            ax.set_yticklabels([])
            ax.set_title(f"{c.name}\nt = {f[0]:.2f} s" if f is not None else f"{c.name}\n(no frame)", fontsize=8)
    fig.suptitle(f"{title}: fraction of particles per {edges[1] - edges[0]:g}° bin (outer circle {rmax:.2f})")
    out.save(fig, name)


def _fig_polar(study: Study, out: _Out) -> None:
    """Fig. 12 per height: orientation-series cases and the random A3-B2 shape case."""
    for h in HEIGHTS:
        name = "fig12_orientation_polar.png" if h == "short" else "fig12_orientation_polar_tall.png"
        cases = orientation_series(study, h)
        if not cases:
            out.skip(name, f"no {h} orientation-series cases")
            continue
        ref = _pick(a_series(study, h), A=3.0)
        _polar_grid(study, out, name, cases + ([ref] if ref is not None else []), f"Long-axis angle, {h} columns")


def _fig_tube(study: Study, out: _Out) -> None:
    """Tube cases: R_f per seed (figure and markdown table) instead of the column figures."""
    cases = [c for c in study.cases.values() if c.kind == "tube"]
    if not cases:
        return
    fig, axes = _figure(1, 1, 4.0 + 1.6 * len(cases), 4.0)
    ax = axes[0, 0]
    lines = ["| case | seed | status | R_f [m] | R_0 [m] | (R_f - R_0)/R_0 |", "|---|---|---|---|---|---|"]
    for i, c in enumerate(cases):
        for k, r in enumerate(c.rows):
            rf = r.get("runout_radius")
            lines.append(
                f"| {c.name} | {r.get('seed')} | {r.get('status')} | {_f(rf)} | {_f(r.get('initial_radius'))} "
                f"| {_f(r.get('normalized_runout'))} |"
            )
            if _finite(rf) and r.get("status") == "done":
                ax.plot(i - 0.15 + 0.05 * (k - 0.5 * (len(c.rows) - 1)), rf, "o", color="C0", label="seeds" * (k == 0))
        lines.append(f"| {c.name} | mean ± std | {len(c.done)} done | {c.stat('runout_radius').fmt(4)} | | |")
        _errorbars(ax, [i + 0.2], [c.stat("runout_radius")], "mean ± std" * (i == 0), {"color": "k", "marker": "s"})
    if any(c.name.startswith("man2021") for c in cases):
        for (lab, v), ls in zip(MAN2021_RF, ("--", ":")):
            ax.axhline(v, color="C3", ls=ls, label=f"{lab}: {v} m")
    ax.set_xticks(range(len(cases)), [c.name for c in cases], fontsize=8)
    ax.set_xlim(-0.6, len(cases) - 0.4)
    ax.set_ylabel("runout radius $R_f$ [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(f"Tube collapse: R_f per seed ({study.name})")
    out.save(fig, "tube_runout.png")
    p = out.dir / "tube_runout.md"
    p.write_text(f"# Study {study.name}: tube runout radius per seed\n\n" + "\n".join(lines) + "\n")
    out.paths.append(p)


def _f(v: Any, digits: int = 4) -> str:
    return f"{v:.{digits}g}" if _finite(v) else "-"


def write_summary_table(study: Study, path: str | Path) -> Path:
    """Per case: seeds done, mean ± std of normalised runout and height, L_f (R_f), energy balance error,
    narrow-phase failures (sum over seeds), wall time and device."""
    lines = [
        f"# Study {study.name}: per-case summary (mean ± std over done seeds)\n",
        "| case | kind | done/runs | (L_f-L_i)/L_i | H_f/H_i | L_f or R_f [m] | energy balance error | narrow failures "
        "| wall time [s] | device |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in study.cases.values():
        dist = "runout_radius" if c.kind == "tube" else "runout_distance"
        fails = [r.get("narrow_failures") for r in c.done if _finite(r.get("narrow_failures"))]
        devs = sorted({str(r.get("device")) for r in c.done if r.get("device")})
        cells = [c.stat(k).fmt() for k in ("normalized_runout", "normalized_height", dist, "energy_balance_error")]
        lines.append(
            f"| {c.name} | {c.kind} | {len(c.done)}/{len(c.rows)} | {' | '.join(cells)} | "
            f"{int(sum(fails)) if fails else '-'} | {c.stat('wall_time_s').fmt()} | {', '.join(devs) or '-'} |"
        )
    p = Path(path)
    p.write_text("\n".join(lines) + "\n")
    return p


# ---------------------------------------------------------------------------------------------------- entry points
@dataclass
class ReportResult:
    """What :func:`report` wrote and found."""

    study_dir: Path
    out: Path
    paths: list[Path]
    findings: list[Finding]
    skipped: list[str]
    warnings: list[str]


def _all_figures(study: Study, o: _Out) -> None:
    _fig_against_shape(study, o, "fig4_shape.png", RUNOUT_HEIGHT, "Normalised runout and height against shape")
    _fig_contours(study, o, "fig5_velocity_contours", shape_series, (0.1, 0.25), 0, "shape")
    _fig_energies(study, o, "fig6_energies.png", shape_series, "shape")
    _fig_against_shape(study, o, "fig7_energy_characteristics.png", ENERGY_CHARACTERISTICS, "Energy characteristics")
    _fig_time_series(study, o, "fig8_coordination.png", "coordination_number", "coordination number Z", "Coordination")
    _fig_time_series(
        study,
        o,
        "fig9_mean_normal_force.png",
        "mean_normal_force",
        "mean normal force [N]",
        "Mean contact normal force",
    )
    _fig_orientation(study, o)
    _fig_contours(study, o, "fig11_velocity_orientation", orientation_series, (0.1, 0.25, 0.5), 3, "orientation")
    _fig_polar(study, o)
    _fig_energies(study, o, "fig13_energies.png", orientation_series, "orientation")
    _fig_kinetic_tail(study, o)
    _fig_tube(study, o)


def report(study_dir: str | Path, out: str | Path | None = None) -> ReportResult:
    """Figures, summary table and findings of a study directory (see the module docstring).

    Args:
        study_dir: Directory with ``study.json`` (``sqwarp study``).
        out: Figure directory; default ``study_dir/report``.

    Returns:
        :class:`ReportResult` with the paths written, the findings and the figures skipped (with the reason).

    Raises:
        StudyError: no or invalid ``study.json``.
    """
    study = read_study_dir(study_dir)
    fig_dir = Path(out) if out is not None else study.path / "report"
    fig_dir.mkdir(parents=True, exist_ok=True)
    complete_metrics(study)
    o = _Out(fig_dir)
    _all_figures(study, o)
    o.paths.append(write_summary_table(study, fig_dir / "summary_table.md"))
    findings = evaluate_findings(study)
    o.paths += write_findings(findings, fig_dir if out is not None else study.path, end_wall_runs(study))
    return ReportResult(study.path, fig_dir, o.paths, findings, o.skipped, study.warnings)


def add_report_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``sqwarp report``."""
    p.add_argument("study_dir", help="study directory (with study.json), as written by sqwarp study")
    p.add_argument("--out", default=None, help="figure directory (default STUDY_DIR/report)")


def report_main(args: argparse.Namespace) -> int:
    """Entry of ``sqwarp report``: prints the findings table, skipped figures and each path written; returns the
    exit status (2 when STUDY_DIR is not a study directory)."""
    try:
        res = report(args.study_dir, getattr(args, "out", None))
    except StudyError as exc:
        print(f"sqwarp: error: {exc}", file=sys.stderr)
        return 2
    for w in res.warnings:
        print(f"sqwarp: warning: {w}", file=sys.stderr)
    print(findings_markdown(res.findings))
    for s in res.skipped:
        print(s)
    for p in res.paths:
        print(p)
    return 0


__all__ = [
    "Case",
    "Comparison",
    "Finding",
    "ReportResult",
    "Stat",
    "Study",
    "StudyError",
    "a_series",
    "add_report_arguments",
    "b_series",
    "combine",
    "compare",
    "complete_metrics",
    "evaluate_findings",
    "findings_markdown",
    "read_study_dir",
    "mean_curve",
    "orientation_series",
    "read_run",
    "report",
    "report_main",
    "shape_series",
    "write_findings",
    "write_summary_table",
]
