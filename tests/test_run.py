# SPDX-License-Identifier: Apache-2.0
"""End to end: a tiny column collapse (deposition, gate deletion, collapse) through ``sqwarp run`` on the CPU,
checking the whole run directory, the energy balance, resume, and the CLI."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from sqwarp.cli import main
from sqwarp.config import dumps_toml, load_config
from sqwarp.runner import RunAborted, RunDirError, run

TINY = {
    "run": {"name": "tiny", "kind": "column", "seed": 3},
    "shape": {"aspect_ratio": 1.0, "blockiness": 2.0, "d_eq": 0.009},
    "material": {"youngs_modulus": 1.0e6, "restitution": 0.5, "friction": 0.5, "wall_friction": 0.5},
    "domain": {"size": [0.25, 0.02, 0.12]},
    "column": {"length": 0.045, "height": 0.06},
    "time": {"dt": 5.0e-5, "end_time": 0.3},
    "deposition": {"max_time": 0.25, "min_time": 0.03, "ke_ratio": 1.0e-3},
    "rest": {"min_time": 0.3},
    "output": {
        "frame_interval": 0.05,
        "series_interval": 0.005,
        "render_times": [0.1],
        "checkpoint_interval": 0.05,
    },
}

REQUIRED_DATASETS = [
    "particles/semi_axes",
    "particles/exponents",
    "particles/mass",
    "particles/inertia",
    "frames/time",
    "frames/position",
    "frames/quaternion",
    "frames/velocity",
    "frames/angular_velocity",
    "series/time",
    "series/potential_energy",
    "series/kinetic_energy_translational",
    "series/kinetic_energy_rotational",
    "series/dissipated_energy",
    "series/contact_count",
    "series/coordination_number",
    "series/mean_normal_force",
    "series/max_overlap_ratio",
    "series/newton_failures",
]
REQUIRED_METRICS = [
    "runout_distance",
    "runout_distance_network",
    "runout_distance_layers",
    "deposit_height",
    "initial_length",
    "initial_height",
    "normalized_runout",
    "normalized_height",
    "packing_fraction_initial",
]


def _tiny(device: str) -> dict:
    """TINY on ``device``: CUDA runs use the deterministic mode, so resume and rerun can be compared bitwise there
    too (CPU runs are deterministic by default)."""
    import copy

    cfg = copy.deepcopy(TINY)
    if device != "cpu":
        cfg["solver"] = {"deterministic": True}
    return cfg


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, device):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    res = run(_tiny(device), out=out, device=device, progress=False)
    return res


def test_run_directory_complete(tiny_run):
    """The run directory holds everything README "The run directory" lists: result.h5 with the required datasets and
    attributes, summary.json with the run info and physical metrics (L_f > L_i, H_f <= H_i), VTK frames and a PVD
    that PyVista opens, the prepared column and the checkpoint."""
    out = tiny_run.out
    for name in ("result.h5", "summary.json", "checkpoint.h5", "prepared.h5", "vtk/particles.pvd"):
        assert (out / name).exists(), name
    with h5py.File(out / "result.h5", "r") as f:
        for d in REQUIRED_DATASETS:
            assert d in f, d
        for a in ("sqwarp_version", "warp_version", "device", "config"):
            assert a in f.attrs, a
        load_config(str(f.attrs["config"]))  # the stored config is the resolved, valid config
        n = f["particles/mass"].shape[0]
        T = f["frames/time"].shape[0]
        assert f["frames/position"].shape == (T, n, 3) and f["frames/quaternion"].shape == (T, n, 4)
        # long-axis histograms at every frame (18 bins over 0-180 deg, counting every particle with an angle)
        assert f["orientation/frame_000000"].shape == (18,) and f["orientation/edges_deg"][-1] == 180.0
        assert int(f["orientation/frame_000000"][...].sum()) == n
        assert any(k.startswith("t_0.1") for k in f["velocity_field"])  # the requested render time
        m = f["metrics"].attrs
        for k in REQUIRED_METRICS:
            assert k in m, k
        assert m["runout_distance"] > m["initial_length"]
        assert m["deposit_height"] <= m["initial_height"]
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["particle_count"] == n and s["run"]["steps"] > 0
    assert s["run"]["narrow_failures"] == 0
    assert "config" in s and "metrics" in s
    pv = pytest.importorskip("pyvista")
    mesh = pv.read(out / "vtk" / "particles_000000.vtp")
    assert mesh.n_points == n and "speed" in mesh.point_data and "quaternion" in mesh.point_data
    reader = pv.get_reader(out / "vtk" / "particles.pvd")
    assert len(reader.time_values) == T


def test_energy_balance(tiny_run):
    """Energy conservation (work-energy theorem) over the collapse: initial potential + elastic + kinetic =
    potential + kinetic (translational, rotational) + dissipated + elastic at every sample, within 1 % of the
    initial potential energy (the O(dt/t_c) error of the integrator is about 0.3 % at dt = t_c/50)."""
    with h5py.File(tiny_run.out / "result.h5", "r") as f:
        s = {k: f["series"][k][...] for k in f["series"]}
    total = (
        s["potential_energy"]
        + s["kinetic_energy_translational"]
        + s["kinetic_energy_rotational"]
        + s["dissipated_energy"]
        + s["elastic_energy"]
    )
    E_p0 = s["potential_energy"][0]
    assert s["elastic_energy"][0] > 0  # the contacts of the prepared column were evaluated at t = 0
    assert np.max(np.abs(total - total[0])) < 1e-2 * E_p0
    assert s["dissipated_energy"][-1] > 0.05 * E_p0  # the collapse really happened


def test_render_outputs(tiny_run, tmp_path):
    """`sqwarp render` writes a velocity snapshot of the configured window size and a series plot, not blank."""
    pytest.importorskip("pyvista")
    Image = pytest.importorskip("PIL.Image")

    rc = main(["render", str(tiny_run.out)])
    assert rc == 0
    pngs = sorted((tiny_run.out / "render").glob("*.png"))
    names = [p.name for p in pngs]
    assert "series.png" in names and any(n.startswith("velocity_t0.100") for n in names)
    for p in pngs:
        im = np.asarray(Image.open(p).convert("RGB")).astype(float)
        assert im.std() > 5.0 and len(np.unique(im.reshape(-1, 3), axis=0)) > 20
    snap = Image.open(next(p for p in pngs if p.name.startswith("velocity")))
    assert snap.size == (1600, 600)


def test_resume_reproduces_uninterrupted(tiny_run, tmp_path, device):
    """A run killed after its second checkpoint and resumed with --resume ends in exactly the state of the
    uninterrupted run (CPU runs are deterministic and the checkpoint holds every persistent array: state, pair
    list, warm starts, tangential histories, walls), and its series continue without a gap or a duplicate."""
    out = tmp_path / "killed"
    with pytest.raises(RunAborted):
        run(_tiny(device), out=out, device=device, progress=False, abort_after_checkpoints=3)
    res = run(_tiny(device), out=out, device=device, progress=False, resume=True)
    with h5py.File(tiny_run.out / "result.h5", "r") as a, h5py.File(res.out / "result.h5", "r") as b:
        for k in ("position", "quaternion", "velocity", "angular_velocity"):
            assert np.array_equal(a["frames"][k][-1], b["frames"][k][-1]), k
        assert np.array_equal(a["frames/time"][...], b["frames/time"][...])
        assert np.array_equal(a["series/time"][...], b["series/time"][...])
        assert np.array_equal(a["series/dissipated_energy"][...], b["series/dissipated_energy"][...])
    assert res.summary["run"]["resumed"] is True


def test_resume_refuses_mismatched_checkpoint(tmp_path, device):
    """A checkpoint whose solver arrays do not match this version's (here one array stored with another dtype, as
    a checkpoint of an older layout would be) is refused with a clear error naming --resume, before anything is
    written: the checkpoint is left as it was."""
    from sqwarp.io.h5 import read_checkpoint, write_checkpoint

    out = tmp_path / "old"
    with pytest.raises(RunAborted):
        run(_tiny(device), out=out, device=device, progress=False, abort_after_checkpoints=1)
    arrays, meta = read_checkpoint(out / "checkpoint.h5")
    name = next(n for n in arrays if n.startswith("contacts/") and arrays[n].dtype == np.int8)
    arrays[name] = arrays[name].astype(np.int32)
    write_checkpoint(out / "checkpoint.h5", arrays, meta)
    before = (out / "checkpoint.h5").read_bytes()
    with pytest.raises(RunDirError, match="another version of sqwarp"):
        run(_tiny(device), out=out, device=device, progress=False, resume=True)
    assert (out / "checkpoint.h5").read_bytes() == before


def test_resume_refuses_positional_checkpoint(tmp_path, device):
    """A checkpoint of the older layout (the solver's arrays under positional names ``p0``, ``p1``, ... instead of
    the named ``state/``, ``control/``, ``contacts/`` dictionaries) is refused with the same clear error."""
    from sqwarp.io.h5 import read_checkpoint, write_checkpoint

    out = tmp_path / "positional"
    with pytest.raises(RunAborted):
        run(_tiny(device), out=out, device=device, progress=False, abort_after_checkpoints=1)
    arrays, meta = read_checkpoint(out / "checkpoint.h5")
    named = sorted(k for k in arrays if k.split("/")[0] in ("state", "control", "contacts"))
    old = {k: v for k, v in arrays.items() if k not in named}
    old.update({f"p{k}": arrays[n] for k, n in enumerate(named)})
    write_checkpoint(out / "checkpoint.h5", old, meta | {"persistent_names": [f"p{k}" for k in range(len(named))]})
    with pytest.raises(RunDirError, match="another version of sqwarp"):
        run(_tiny(device), out=out, device=device, progress=False, resume=True)


def test_cli_run_and_no_overwrite(tmp_path, capsys, device):
    """`sqwarp run` on an explicit-particle verification scene succeeds (exit 0), refuses to overwrite the
    run directory a second time (exit 2) and accepts --overwrite."""
    cfg = {
        "run": {"name": "drop", "kind": "particles"},
        "material": {"youngs_modulus": 1.0e7, "poisson_ratio": 0.3},
        "domain": {"size": [0.05, 0.05, 0.05]},
        "time": {"dt": 1.5e-5, "end_time": 0.02},
        "output": {"frame_interval": 0.01, "series_interval": 0.002, "render_times": []},
        "particles": [
            {
                "position": [0.025, 0.025, 0.006],
                "shape": {"aspect_ratio": 2.0, "blockiness": 4.0, "d_eq": 0.006},
            }
        ],
    }
    p = tmp_path / "drop.toml"
    p.write_text(dumps_toml(cfg))
    out = tmp_path / "drop"
    assert main(["run", str(p), "--out", str(out), "--device", device, "--quiet"]) == 0
    assert (out / "result.h5").exists()
    assert main(["run", str(p), "--out", str(out), "--device", device, "--quiet"]) == 2
    assert main(["run", str(p), "--out", str(out), "--device", device, "--quiet", "--overwrite"]) == 0


def test_version_and_help(capsys):
    """`sqwarp --version` prints the version; each verb has --help."""
    import sqwarp

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and sqwarp.__version__ in capsys.readouterr().out
    for verb in ("demo", "run", "render"):
        with pytest.raises(SystemExit) as e:
            main([verb, "--help"])
        assert e.value.code == 0


def test_rerun_from_prepared_column(tiny_run, tmp_path, device):
    """column.prepared starts the collapse from a saved prepared.h5 (no deposition) and reproduces the original
    run's collapse exactly on the CPU (same initial state, deterministic CPU run); a missing file is a config
    error naming the key."""

    cfg = _tiny(device)
    cfg["column"]["prepared"] = str(tiny_run.out / "prepared.h5")
    res = run(cfg, out=tmp_path / "rerun", device=device, progress=False)
    assert res.summary["preparation"]["prepared_from"].endswith("prepared.h5")
    with h5py.File(tiny_run.out / "result.h5", "r") as a, h5py.File(res.out / "result.h5", "r") as b:
        assert np.array_equal(a["frames/position"][-1], b["frames/position"][-1])
    cfg["column"]["prepared"] = str(tmp_path / "missing.h5")
    with pytest.raises(Exception, match="column.prepared"):
        load_config(cfg)


def test_tiny_tube_collapse(tmp_path, device):
    """The Man et al. workflow in miniature: cubes (B = 8) deposited inside a cylinder, the cylinder lifted, the
    column spreading on the floor. The run directory is complete and the deposit reaches beyond the tube radius
    (R_f > R_0) with no narrow-phase failure, and while the tube is lifted the energy account closes once the
    work it does on the particles is counted."""
    cfg = {
        "run": {"name": "tube", "kind": "tube", "seed": 1},
        "shape": {"aspect_ratio": 1.0, "blockiness": 8.0, "d_eq": 0.012},
        "material": {
            "density": 681.0,
            "youngs_modulus": 5.0e6,
            "poisson_ratio": 0.3,
            "restitution": 0.2,
            "wall_restitution": 0.2,
            "friction": 0.84,
            "wall_friction": 0.4,
        },
        "domain": {"size": [0.3, 0.3, 0.15]},
        "tube": {"diameter": 0.06, "height": 0.06, "lift_speed": 1.0},
        "time": {"dt": 3.0e-5, "end_time": 0.3},
        # 0.3 s: the lattice's top (0.34 m, check_deposition) needs 0.24 s to fall to the tube's height
        "deposition": {"max_time": 0.3, "min_time": 0.03, "ke_ratio": 1.0e-3},
        "rest": {"min_time": 0.3},
        "output": {"frame_interval": 0.1, "series_interval": 0.01, "render_times": [], "checkpoint_interval": 0.1},
    }
    res = run(cfg, out=tmp_path / "tube", device=device, progress=False)
    m = res.metrics
    assert m["runout_radius"] > m["initial_radius"] == 0.03
    assert res.summary["run"]["narrow_failures"] == 0
    assert (res.out / "result.h5").exists() and (res.out / "summary.json").exists()
    # energy balance with the lifted tube's work, while the tube is being lifted (work-energy theorem, as in
    # test_energy_balance: the integrator's O(dt/t_c) error is well below 1 % of the initial potential energy).
    # The work is real (friction of the tube drawn up through the column: about 20 % of E_p0 here, so leaving it
    # out would miss by 20x the tolerance). Later, while the cubes spread, the account drifts by a further
    # ~2 % of E_p0: the non-conservative blocky contact at this soft E (test_blocky.py::test_collision_energy)
    with h5py.File(res.out / "result.h5", "r") as f:
        s = {k: f["series"][k][...] for k in f["series"]}
    total = (
        s["potential_energy"]
        + s["kinetic_energy_translational"]
        + s["kinetic_energy_rotational"]
        + s["dissipated_energy"]
        + s["elastic_energy"]
        - s["wall_work"]
    )
    E_p0 = s["potential_energy"][0]
    lift = s["time"] <= cfg["tube"]["height"] / cfg["tube"]["lift_speed"] + 1e-9
    assert s["wall_work"][lift][-1] > 0.05 * E_p0
    assert np.max(np.abs(total[lift] - total[0])) < 1e-2 * E_p0


def test_resume_keeps_grown_wall_slots(tiny_run, tmp_path, device, monkeypatch):
    """Wall-contact slots through a checkpoint: the run starts with one slot per particle, so the slots grow as
    particles touch more walls at once (each growth reruns its block; the deposited column's corner particles
    touch three), and it is killed after its third checkpoint; the resumed run, made to start with five slots,
    takes the checkpoint's three. The slots change no arithmetic, only where histories are stored, so the run
    ends bitwise in the state of the uninterrupted run with the default slots (as
    ``test_resume_reproduces_uninterrupted``)."""
    import sqwarp.kernels.walls as walls_module

    from sqwarp.io.h5 import read_checkpoint

    out = tmp_path / "killed"
    monkeypatch.setattr(walls_module, "DEFAULT_WALL_SLOTS", 1)
    with pytest.raises(RunAborted):
        run(_tiny(device), out=out, device=device, progress=False, abort_after_checkpoints=3)
    _, meta = read_checkpoint(out / "checkpoint.h5")
    assert int(meta["wall_slots"]) == 3
    monkeypatch.setattr(walls_module, "DEFAULT_WALL_SLOTS", 5)
    res = run(_tiny(device), out=out, device=device, progress=False, resume=True)
    with h5py.File(tiny_run.out / "result.h5", "r") as a, h5py.File(res.out / "result.h5", "r") as b:
        for k in ("position", "quaternion", "velocity", "angular_velocity"):
            assert np.array_equal(a["frames"][k][-1], b["frames"][k][-1]), k
