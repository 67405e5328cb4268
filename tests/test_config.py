# SPDX-License-Identifier: Apache-2.0
"""Config validation: every malformed config is rejected before any work with a message naming the key, the CLI
exits with status 2 and writes nothing (README, "Bad input and failures"; docs/config.md)."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest

from sqwarp.cli import demo_config_text, main
from sqwarp.config import ConfigError, load_config

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def _demo() -> dict:
    return tomllib.loads(demo_config_text())


def _set(d: dict, path: str, value) -> dict:
    d = copy.deepcopy(d)
    *head, last = path.split(".")
    cur = d
    for h in head:
        cur = cur.setdefault(h, {})
    cur[last] = value
    return d


def _particles(ps: list[dict]) -> dict:
    return {
        "run": {"kind": "particles"},
        "domain": {"size": [0.1, 0.1, 0.1]},
        "time": {"dt": 1e-5},
        "particles": ps,
    }


SPHERE = {"semi_axes": [0.005, 0.005, 0.005], "exponents": [2.0, 2.0]}

# (description, config dict, key that the message must name)
BAD = [
    ("unknown section", _set(_demo(), "solverr.x", 1), "solverr"),
    ("unknown key", _set(_demo(), "material.youngs", 1e6), "material.youngs"),
    ("wrong type: string for a number", _set(_demo(), "material.density", "2500"), "material.density"),
    ("wrong type: bool for a number", _set(_demo(), "time.dt", True), "time.dt"),
    ("negative density", _set(_demo(), "material.density", -1.0), "material.density"),
    ("zero Young's modulus", _set(_demo(), "material.youngs_modulus", 0.0), "material.youngs_modulus"),
    ("Poisson ratio 0.5", _set(_demo(), "material.poisson_ratio", 0.5), "material.poisson_ratio"),
    ("restitution > 1", _set(_demo(), "material.restitution", 1.2), "material.restitution"),
    ("restitution 0", _set(_demo(), "material.restitution", 0.0), "material.restitution"),
    ("negative friction", _set(_demo(), "material.friction", -0.1), "material.friction"),
    ("B < 2", _set(_demo(), "shape.blockiness", 1.5), "shape.blockiness"),
    ("A <= 0", _set(_demo(), "shape.aspect_ratio", 0.0), "shape.aspect_ratio"),
    ("negative d_eq", _set(_demo(), "shape.d_eq", -0.001), "shape.d_eq"),
    ("dt above the stability limit", _set(_demo(), "time.dt", 1e-2), "time.dt"),
    ("negative dt", _set(_demo(), "time.dt", -1e-5), "time.dt"),
    ("domain size of 2 numbers", _set(_demo(), "domain.size", [0.4, 0.02]), "domain.size"),
    ("negative domain size", _set(_demo(), "domain.size", [0.4, -0.02, 0.2]), "domain.size[1]"),
    ("gate mode", _set(_demo(), "column.gate", "open"), "column.gate"),
    ("orientation string", _set(_demo(), "column.orientation", "sideways"), "column.orientation"),
    ("column longer than box", _set(_demo(), "column.length", 0.5), "column.length"),
    ("column too tall", _set(_demo(), "column.height", 0.5), "column.height"),
    ("run kind", _set(_demo(), "run.kind", "tube2"), "run.kind"),
    ("check interval 0", _set(_demo(), "solver.check_interval", 0), "solver.check_interval"),
    (
        "narrow-phase precision",
        _set(_demo(), "solver.narrowphase_precision", "float16"),
        "solver.narrowphase_precision",
    ),
    ("narrow-phase precision type", _set(_demo(), "solver.narrowphase_precision", 64), "solver.narrowphase_precision"),
    ("render time negative", _set(_demo(), "output.render_times", [-0.1]), "output.render_times[0]"),
    ("clamp order", _set(_demo(), "material.curvature_radius_min", 20.0), "material.curvature_radius_min"),
    (
        "overlapping explicit particles",
        _particles(
            [
                {"position": [0.05, 0.05, 0.05], "shape": SPHERE},
                {"position": [0.058, 0.05, 0.05], "shape": SPHERE},
            ]
        ),
        "particles[1].position",
    ),
    (
        "particle outside the box",
        _particles([{"position": [0.098, 0.05, 0.05], "shape": SPHERE}]),
        "particles[0].position",
    ),
    (
        "explicit particle exponent < 2",
        _particles([{"position": [0.05, 0.05, 0.05], "shape": {"semi_axes": [0.005] * 3, "exponents": [1.0, 2.0]}}]),
        "particles[0].shape.exponents[0]",
    ),
    (
        "explicit particle unknown key",
        _particles([{"position": [0.05] * 3, "colour": 1}]),
        "particles[0].colour",
    ),
    (
        "explicit particle zero quaternion",
        _particles([{"position": [0.05] * 3, "quaternion": [0, 0, 0, 0]}]),
        "quaternion",
    ),
    ("particles list missing", {"run": {"kind": "particles"}}, "particles"),
]


@pytest.mark.parametrize("desc,cfg,key", BAD, ids=[b[0] for b in BAD])
def test_bad_config_names_key(desc, cfg, key):
    """Each malformed config raises ConfigError whose message names the offending key path (docs/config.md)."""
    with pytest.raises(ConfigError) as ei:
        load_config(cfg)
    assert key in str(ei.value), str(ei.value)


def _dump(d: dict) -> str:
    from sqwarp.config import dumps_toml

    return dumps_toml(d)


@pytest.mark.parametrize("desc,cfg,key", BAD[:8] + BAD[-5:-2], ids=[b[0] for b in BAD[:8] + BAD[-5:-2]])
def test_cli_bad_config_exit_2_nothing_written(tmp_path, capsys, desc, cfg, key):
    """The CLI rejects a bad config with exit status 2 and a message naming the key, and creates no output."""
    p = tmp_path / "bad.toml"
    p.write_text(_dump(cfg))
    out = tmp_path / "run"
    rc = main(["run", str(p), "--out", str(out), "--device", "cpu", "--quiet"])
    assert rc == 2
    assert key in capsys.readouterr().err
    assert not out.exists()


def test_cli_missing_file_and_non_empty_out(tmp_path, capsys):
    """A missing config file is bad input (exit 2); so is an existing non-empty --out without --resume or
    --overwrite, and the existing directory is left untouched."""
    assert main(["run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    out = tmp_path / "existing"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    p = tmp_path / "ok.toml"
    p.write_text(demo_config_text())
    assert main(["run", str(p), "--out", str(out), "--device", "cpu", "--quiet"]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "x" and len(list(out.iterdir())) == 1


def test_all_shipped_configs_validate():
    """Every TOML under configs/ validates (the study cases, verification scenes and the demo), its deposition
    time included (``check_deposition``); a study file (a [study] table) validates as a study, which validates
    each of its case configs."""
    from sqwarp.scene.lattice import check_deposition
    from sqwarp.study import load_study

    files = sorted(CONFIG_DIR.rglob("*.toml"))
    assert files
    for f in files:
        if "study" in tomllib.loads(f.read_text()):
            assert load_study(f, "/nonexistent").tasks()
        else:
            check_deposition(load_config(f))


def test_resolved_config_round_trip():
    """The resolved config written to result.h5 and summary.json (to_toml) parses back to the same config."""
    c = load_config(demo_config_text())
    c2 = load_config(c.to_toml())
    assert c2.sections == c.sections


def test_docs_list_every_key():
    """docs/config.md documents every key of the schema: its key tables are exactly the ones generated from
    SCHEMA (regenerate with ``sqwarp.config.write_schema_docs("docs/config.md")``)."""
    from sqwarp.config import SCHEMA, schema_markdown

    text = (CONFIG_DIR.parent / "docs" / "config.md").read_text()
    for sec, keys in SCHEMA.items():
        for k in keys:
            assert f"`{sec}.{k}`" in text, f"{sec}.{k}"
    assert schema_markdown() in text, "docs/config.md is out of date: run sqwarp.config.write_schema_docs"


def test_narrowphase_precision_reaches_solver():
    """``solver.narrowphase_precision`` (default float32) is the precision of the Solver that ``build_system``
    makes; its allowed values are the device code's ``PRECISIONS``; the Solver rejects any other value."""
    import numpy as np
    from sqwarp.kernels.superquadric import PRECISIONS

    from sqwarp.config import SCHEMA, column_shape
    from sqwarp.scene.column import build_system, material_from_config
    from sqwarp.solver import Solver

    for value in PRECISIONS:
        SCHEMA["solver"]["narrowphase_precision"][0]("solver.narrowphase_precision", value)
    assert load_config(demo_config_text()).sections["solver"]["narrowphase_precision"] == "float32"
    cfg = load_config(_set(_demo(), "solver.narrowphase_precision", "float64"))
    s = column_shape(cfg)
    x = np.array([[0.02, 0.02, 0.02], [0.04, 0.02, 0.02]])
    q = np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
    z = np.zeros((2, 3))
    model, _, solver = build_system(cfg, [s, s], x, q, z, z, "cpu", material=material_from_config(cfg))
    assert solver.precision == "float64"
    with pytest.raises(ValueError, match="precision"):
        Solver(model, 1e-6, precision="float16")


def test_deposition_max_time_covers_the_lattice_fall(tmp_path, capsys):
    """A column whose first settling stage would end before the top of its generated lattice has landed is rejected
    before anything runs: the stage's trim would delete particles still falling, and the column would stand
    lower than column.height (a tall A3-B2 column at deposition.max_time = 0.6 s kept 18,304 of 27,701 particles
    and stood 0.129 m instead of 0.18 m). Reference: the free-fall time sqrt(2 (h - H_i) / g) of the lattice's
    top to the target height, with h checked against the lattice the deposition generates (float64 positions):
    the highest particle's top lies at or below h (the bound is never short) and within three lattice spacings
    of it (one spare layer, the partial last layer and the margin; the bound is not loose). The threshold is
    exact arithmetic (the fall from h to column.height), tested just above and below. `sqwarp run` exits 2
    naming the key and writes nothing; `sqwarp study` names the case."""
    import math

    from sqwarp.config import column_shape
    from sqwarp.scene.column import _generate
    from sqwarp.scene.lattice import check_deposition, landing_time
    from sqwarp.study import StudyError, load_study

    raw = tomllib.loads((CONFIG_DIR / "study" / "tall_A3_B2.toml").read_text())
    cfg = load_config(raw)
    shape = column_shape(cfg)
    x, _, _ = _generate(cfg, shape, "cpu")
    t_land = landing_time(cfg)
    H = cfg.sections["column"]["height"]
    h = H + 0.5 * 9.81 * t_land**2  # the lattice top the check assumed
    z_top = float(x[:, 2].max()) + shape.bounding_radius
    spacing = 2.0 * shape.bounding_radius * cfg.sections["column"]["spacing_factor"]
    assert z_top <= h <= z_top + 3.0 * spacing
    assert t_land == pytest.approx(math.sqrt(2.0 * (z_top - H) / 9.81), rel=0.02)  # 2.94 m: about 0.75 s
    need = t_land
    check_deposition(load_config(_set(raw, "deposition.max_time", need * (1 + 1e-12))))
    for short in (0.6, need * (1 - 1e-9)):
        with pytest.raises(ConfigError) as ei:
            check_deposition(load_config(_set(raw, "deposition.max_time", short)))
        assert "deposition.max_time" in str(ei.value) and f"{need:.3g} s to fall" in str(ei.value)
    # a prepared column starts after the deposition: nothing to check
    prep = tmp_path / "prepared.h5"
    prep.write_bytes(b"")
    check_deposition(load_config(_set(_set(raw, "deposition.max_time", 0.6), "column.prepared", str(prep))))

    bad = tmp_path / "tall.toml"
    bad.write_text(_dump(_set(raw, "deposition.max_time", 0.6)))
    out = tmp_path / "run"
    assert main(["run", str(bad), "--out", str(out), "--device", "cpu", "--quiet"]) == 2
    assert "deposition.max_time" in capsys.readouterr().err
    assert not out.exists()
    study = tmp_path / "study.toml"
    study.write_text('[study]\nname = "s"\nbase = "tall.toml"\nseeds = [1]\n[[group]]\nname = "tall_A3"\n')
    with pytest.raises(StudyError, match=r"case tall_A3 \(seed 1\).*deposition\.max_time"):
        load_study(study, tmp_path / "out")
    assert not (tmp_path / "out").exists()
