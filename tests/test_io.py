# SPDX-License-Identifier: Apache-2.0
"""Tests of the run-directory I/O (``sqwarp.io``) and the offscreen rendering (``sqwarp.render``).

References: the data written (round trips must be exact: HDF5 and base64/ASCII VTK store the given bits),
the interface contract's dataset names and shapes, the implicit superquadric surface equation, mesh topology
(Euler characteristic, edge manifoldness) and the closed-form superquadric volume.
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from sqwarp.io.h5 import (
    FRAME_FIELDS,
    REQUIRED_SERIES,
    ResultWriter,
    open_result,
    read_checkpoint,
    read_prepared,
    write_checkpoint,
    write_prepared,
)
from sqwarp.io.vtk import VtkSeries, read_pvd, superquadric_mesh, write_mesh_vtp, write_vtp

h5py = pytest.importorskip("h5py")

N = 7
ATTRS = {"sqwarp_version": "0.1.0", "warp_version": "1.x", "device": "cpu", "config": '[run]\nname = "t"\n'}


def _particles(n: int = N, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "semi_axes": rng.uniform(1e-3, 2e-3, (n, 3)),
        "exponents": rng.uniform(2.0, 8.0, (n, 2)),
        "mass": rng.uniform(1e-5, 2e-5, n),
        "inertia": rng.uniform(1e-11, 2e-11, (n, 3)),
    }


def _frame(seed: int, n: int = N):
    rng = np.random.default_rng(100 + seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return rng.random((n, 3)), q, rng.normal(size=(n, 3)), rng.normal(size=(n, 3))


def _sample(t: float, extra: tuple[str, ...] = ()) -> dict:
    s = {k: (int(10 * t) if k.endswith(("_count", "_failures")) else 1.5 * t + len(k)) for k in REQUIRED_SERIES}
    s["time"] = t
    for k in extra:
        s[k] = -t
    return s


# ------------------------------------------------------------------------------------------------------------
# result.h5


def test_result_writer_layout_and_flush(tmp_path):
    """Reference: docs/hdf5.md's required names/shapes/dtypes, and the written data itself (per-particle
    frames stored as float32, so they equal ``input.astype(float32)`` exactly; time and series float64).
    After every append the file is opened by a second reader (locking off, as ``sqwarp render`` on a running
    run does) and must show all data so far: flush-per-frame is the crash-safety contract."""
    path = tmp_path / "result.h5"
    parts = _particles()
    frames = [_frame(k) for k in range(3)]
    w = ResultWriter(path, particles=parts, attrs=ATTRS, series_names=(*REQUIRED_SERIES, "elastic_energy"))
    for k, (x, q, v, om) in enumerate(frames):
        w.append_frame(0.1 * k, x, q, v, om)
        w.append_series(_sample(0.1 * k, ("elastic_energy",)))
        with open_result(path) as f:
            assert f["frames/time"].shape == (k + 1,)
            assert f["series/time"].shape == (k + 1,)
            np.testing.assert_array_equal(f["frames/position"][k], x.astype(np.float32))
        if k == 1:  # a reader in another process sees what is on disk, i.e. only flushed data
            code = (
                f"from sqwarp.io.h5 import open_result; f = open_result({str(path)!r}); "
                "print(f['frames/time'].shape[0], f['series/time'].shape[0], "
                "float(f['frames/position'][1, 0, 0]))"
            )
            r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
            assert r.returncode == 0, r.stderr
            assert r.stdout.split() == ["2", "2", repr(float(np.float32(x[0, 0])))]
    w.write_metrics({"runout_distance": 0.25, "normalized_runout": np.float64(1.5), "note": "ok"})
    w.write_group_arrays("orientation_histogram", {"counts": np.arange(36), "edges_deg": np.linspace(0, 180, 37)})
    w.close()

    with h5py.File(path, "r") as f:
        for k in ATTRS:
            assert f.attrs[k] == ATTRS[k]
        for k, a in parts.items():
            np.testing.assert_array_equal(f["particles"][k][...], a)
        assert f["frames/time"].dtype == np.float64
        np.testing.assert_array_equal(f["frames/time"][...], [0.0, 0.1, 0.2])
        for j, (name, tail) in enumerate(FRAME_FIELDS.items()):
            d = f["frames"][name]
            assert d.shape == (3, N, *tail) and d.dtype == np.float32
            assert d.compression == "gzip" and d.maxshape[0] is None
            for k in range(3):
                np.testing.assert_array_equal(d[k], frames[k][j].astype(np.float32))
        for name in (*REQUIRED_SERIES, "elastic_energy"):
            assert f["series"][name].shape == (3,)
        assert f["series/contact_count"].dtype == np.int64 and f["series/time"].dtype == np.float64
        np.testing.assert_array_equal(f["series/elastic_energy"][...], [-0.0, -0.1, -0.2])
        assert f["metrics"].attrs["runout_distance"] == 0.25 and f["metrics"].attrs["note"] == "ok"
        np.testing.assert_array_equal(f["orientation_histogram/counts"][...], np.arange(36))


def test_result_writer_rejects_bad_input(tmp_path):
    """Reference: the contract (required attributes, fixed series names, (N, k) frame shapes); a mistake must
    raise instead of writing a file with silently missing or misaligned data."""
    with pytest.raises(ValueError, match="config"):
        ResultWriter(tmp_path / "a.h5", particles=_particles(), attrs={"device": "cpu"})
    with ResultWriter(tmp_path / "b.h5", particles=_particles(), attrs=ATTRS) as w:
        with pytest.raises(ValueError, match="position"):
            w.append_frame(0.0, np.zeros((N + 1, 3)), np.zeros((N, 4)), np.zeros((N, 3)), np.zeros((N, 3)))
        with pytest.raises(KeyError, match="typo"):
            w.append_series({**_sample(0.0), "typo": 1.0})
        with pytest.raises(KeyError, match="time"):
            w.append_series({k: 0.0 for k in REQUIRED_SERIES if k != "time"})


def test_result_survives_sigkill(tmp_path):
    """Reference: the frames written before the process died. A writer killed by SIGKILL (no close, no atexit)
    must leave an HDF5 file that opens normally and holds every flushed frame bit-exactly (the default
    superblock, not libver='latest' whose 'open for write' flag would make the file unreadable)."""
    path = tmp_path / "killed.h5"
    script = textwrap.dedent(
        f"""
        import os, signal, numpy as np
        from sqwarp.io.h5 import ResultWriter, REQUIRED_SERIES
        n = {N}
        parts = {{"semi_axes": np.ones((n, 3)), "exponents": np.full((n, 2), 2.0), "mass": np.ones(n),
                 "inertia": np.ones((n, 3))}}
        w = ResultWriter({str(path)!r}, particles=parts, attrs={ATTRS!r})
        for k in range(3):
            a = np.full((n, 3), k, np.float32)
            w.append_frame(0.5 * k, a, np.tile([0.0, 0, 0, 1], (n, 1)), a, a)
            w.append_series({{name: k for name in REQUIRED_SERIES}})
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == -9, r.stderr
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["frames/time"][...], [0.0, 0.5, 1.0])
        np.testing.assert_array_equal(f["frames/velocity"][2], np.full((N, 3), 2.0, np.float32))
        np.testing.assert_array_equal(f["series/contact_count"][...], [0, 1, 2])


def test_frame_append_leaves_earlier_chunks_untouched(tmp_path):
    """Crash safety of the frames (the reference: the stored bytes themselves). A process killed while it writes a
    frame can damage only what it was writing; a compressed chunk holding several frames is rewritten whole at
    every append into it, so a kill there used to leave the earlier frames unreadable ("filter returned failure
    during read") and the resume could not truncate the file to its checkpoint. Each /frames dataset is therefore
    chunked one frame per chunk, and appending frames and series samples (then truncating, as a resume does) must
    leave every earlier frame's stored chunk byte-for-byte as it was (exact comparison of the raw chunks)."""
    path = tmp_path / "chunks.h5"
    fields = ("position", "quaternion", "velocity", "angular_velocity")

    def frame(w, k):
        a = np.full((N, 3), k, np.float32)
        w.append_frame(0.1 * k, a, np.tile([0.0, 0, 0, 1], (N, 1)), a, a)
        w.append_series({name: k for name in REQUIRED_SERIES})

    def raw(f, k):
        return {name: f["frames"][name].id.read_direct_chunk((k, 0, 0))[1] for name in fields}

    with ResultWriter(path, particles=_particles(), attrs=ATTRS) as w:
        for k in range(3):
            frame(w, k)
        f = w.file
        assert all(f["frames"][name].chunks[0] == 1 for name in fields)
        before = [raw(f, k) for k in range(3)]
        for k in range(3, 6):
            frame(w, k)
        assert [raw(f, k) for k in range(3)] == before
        w.truncate_after(0.45)  # keeps frames 0-4
        assert w.frame_count == 5 and [raw(f, k) for k in range(3)] == before


def test_truncate_after_and_resume(tmp_path):
    """Reference: the times written. Resuming from a checkpoint at t = 0.2 s (mode 'a', truncate_after) must
    drop exactly the frames/series with t > 0.2 s and continue appending behind them, so the resumed file
    equals one written without interruption; a series name new on resume is NaN-padded for old samples."""
    path = tmp_path / "result.h5"
    with ResultWriter(path, particles=_particles(), attrs=ATTRS) as w:
        for k in range(5):
            w.append_frame(0.1 * k, *_frame(k))
            w.append_series(_sample(0.1 * k))
    with ResultWriter(path, attrs=ATTRS, mode="a", series_names=(*REQUIRED_SERIES, "extra")) as w:
        w.truncate_after(0.2)
        assert w.frame_count == 3 and w.series_count == 3
        w.append_frame(0.3, *_frame(9))
        w.append_series(_sample(0.3, ("extra",)))
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["frames/time"][...], [0.0, 0.1, 0.2, 0.3])
        np.testing.assert_array_equal(f["series/time"][...], [0.0, 0.1, 0.2, 0.3])
        for name in FRAME_FIELDS:
            assert f["frames"][name].shape[0] == 4
        np.testing.assert_array_equal(f["frames/position"][3], _frame(9)[0].astype(np.float32))
        np.testing.assert_array_equal(f["frames/position"][2], _frame(2)[0].astype(np.float32))
        ex = f["series/extra"][...]
        assert np.isnan(ex[:3]).all() and ex[3] == -0.3
    with pytest.raises(ValueError, match="particles"):
        ResultWriter(path, particles=_particles(N + 1), attrs=ATTRS, mode="a")


# ------------------------------------------------------------------------------------------------------------
# checkpoint / prepared


def test_checkpoint_roundtrip_bit_exact(tmp_path):
    """Reference: the arrays themselves; a checkpoint must restore the state bit for bit (resume
    determinism), including NaN, -0.0, subnormals, integer and boolean arrays and 0-d arrays; meta comes back
    as its JSON round trip. Atomic replace: a failed write leaves the previous checkpoint intact, no .tmp."""
    rng = np.random.default_rng(1)
    arrays = {
        "x": rng.random((11, 3)).astype(np.float32),
        "dissipated": np.array([0.0, -0.0, np.nan, np.inf, 5e-324, 1.0 / 3.0]),
        "ids": np.arange(5, dtype=np.int32),
        "flags": np.array([True, False, True]),
        "solver/p0": rng.random((4, 2)).astype(np.float32),
        "scalar": np.array(3.25),
    }
    meta = {"time": 0.125, "step": np.int64(12500), "names": ["p0", "p1"], "report": {"a": 1.0}}
    path = tmp_path / "checkpoint.h5"
    write_checkpoint(path, arrays, meta)
    got, gmeta = read_checkpoint(path)
    assert set(got) == set(arrays)
    for k, a in arrays.items():
        assert got[k].dtype == a.dtype and got[k].shape == a.shape and got[k].tobytes() == a.tobytes(), k
    assert gmeta == {"time": 0.125, "step": 12500, "names": ["p0", "p1"], "report": {"a": 1.0}}
    with pytest.raises(TypeError):
        write_checkpoint(path, {"x": np.zeros(2)}, {"bad": object()})
    got2, _ = read_checkpoint(path)
    assert got2["x"].tobytes() == arrays["x"].tobytes()
    assert not (tmp_path / "checkpoint.h5.tmp").exists()


def test_prepared_roundtrip(tmp_path):
    """Reference: the arrays written (bit-exact, dtypes kept) and the meta dict (JSON round trip)."""
    x, q, v, w = (a.astype(np.float32) for a in _frame(3))
    p = _particles()
    write_prepared(tmp_path / "prepared.h5", x, q, v, w, p["semi_axes"], p["exponents"], {"report": {"n": N}})
    got = read_prepared(tmp_path / "prepared.h5")
    for a, b in zip(got[:6], (x, q, v, w, p["semi_axes"], p["exponents"]), strict=True):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    assert got.meta == {"report": {"n": N}}
    write_checkpoint(tmp_path / "c.h5", {"x": x}, {})
    with pytest.raises(ValueError, match="not a prepared column"):
        read_prepared(tmp_path / "c.h5")


# ------------------------------------------------------------------------------------------------------------
# VTK


@pytest.mark.parametrize("binary", [True, False])
def test_vtp_readable_by_pyvista(tmp_path, binary):
    """Reference: the input arrays; VTK's own XML reader (through PyVista) must give back every point-data
    array bit-exactly (float32 in, float32 out; base64 is lossless and the ASCII writer prints round-trip
    reprs), one vertex cell per particle, and speed = |v| computed in the same precision."""
    pv = pytest.importorskip("pyvista")
    x, q, v, w = (a.astype(np.float32) for a in _frame(5))
    p = _particles()
    path = write_vtp(tmp_path / "p.vtp", x, q, p["semi_axes"], p["exponents"], v, w, binary=binary)
    m = pv.read(path)
    assert m.n_points == N and m.n_verts == N and m.n_cells == N
    np.testing.assert_array_equal(m.points, x)
    expect = {
        "quaternion": q,
        "semi_axes": p["semi_axes"],
        "exponents": p["exponents"],
        "velocity": v,
        "speed": np.linalg.norm(v, axis=1),
        "angular_velocity": w,
    }
    for k, a in expect.items():
        assert k in m.point_data, k
        np.testing.assert_array_equal(np.asarray(m.point_data[k]).reshape(a.shape), a.astype(m.point_data[k].dtype))


def test_vtk_series_pvd(tmp_path):
    """Reference: the frames written. particles.pvd must list every frame (time, file) in order, be readable
    by VTK's PVD reader (time values equal), and after truncate_after (resume) list only the kept frames, the
    next frame reusing the freed index."""
    pv = pytest.importorskip("pyvista")
    p = _particles()
    s = VtkSeries(tmp_path / "vtk", meshes=True, mesh_resolution=4)
    for k in range(3):
        x, q, v, w = _frame(k)
        s.write(0.05 * k, x, q, p["semi_axes"], p["exponents"], v, w)
    names = [f"particles_{k:06d}.vtp" for k in range(3)]
    assert read_pvd(s.pvd_path) == [(0.0, names[0]), (0.05, names[1]), (0.1, names[2])]
    root = ET.parse(s.pvd_path).getroot()
    assert root.get("type") == "Collection"
    reader = pv.get_reader(str(s.pvd_path))
    np.testing.assert_allclose(reader.time_values, [0.0, 0.05, 0.1], rtol=0, atol=0)
    assert len(read_pvd(s.mesh_pvd_path)) == 3

    s2 = VtkSeries(tmp_path / "vtk", resume=True)
    s2.truncate_after(0.05)
    assert [e[1] for e in read_pvd(s2.pvd_path)] == names[:2]
    assert not (tmp_path / "vtk" / names[2]).exists() and not (tmp_path / "vtk" / "mesh_000002.vtp").exists()
    x, q, v, w = _frame(7)
    assert s2.write(0.1, x, q, p["semi_axes"], p["exponents"], v, w).name == names[2]


SHAPES = [
    (1.0, 1.0, 1.0, 2.0, 2.0),
    (1.0, 1.0, 2.0, 4.0, 4.0),
    (1.0, 0.7, 0.5, 3.0, 8.0),
    (1.0, 1.0, 0.5, 10.0, 10.0),
]


def _F(p: np.ndarray, a, b, c, m, n) -> np.ndarray:
    """Implicit superquadric function (sqwarp.shapes docstring), written independently of the mesh code."""
    x, y, z = np.abs(p).T
    return ((x / a) ** m + (y / b) ** m) ** (n / m) + (z / c) ** n - 1.0


@pytest.mark.parametrize("shape", SHAPES)
def test_superquadric_mesh_closed_and_on_surface(shape):
    """References: (1) the implicit surface F = 0: vertices mapped back to the body frame satisfy |F| < 1e-6
    (float64 trig/pow and one rotation give ~1e-14; 1e-6 leaves room only for a wrong exponent convention);
    (2) topology of a closed orientable genus-0 surface: every edge shared by exactly two triangles with
    opposite directions, Euler characteristic V - E + F = 2; (3) geometry: the signed (divergence) volume is
    positive (outward normals) and converges to the closed-form volume at second order in the angular step,
    |V_h/V - 1| < (pi/res)^2 at res = 48 and the error ratio between res 24 and 48 in [3, 5] (theory: 4)."""
    from sqwarp.shapes import Superquadric

    a, b, c, m, n = shape
    rng = np.random.default_rng(2)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x0 = rng.normal(size=3)
    pts, tris = superquadric_mesh([a, b, c], [m, n], q, x0, resolution=12)
    assert pts.shape == (2 + 11 * 24, 3) and tris.shape == (4 * 12 * 11, 3)
    # body frame: R^T (p - x0), with R from the quaternion (x, y, z, w) written out independently
    qx, qy, qz, qw = q
    R = np.array(
        [
            [1 - 2 * (qy**2 + qz**2), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx**2 + qz**2), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx**2 + qy**2)],
        ]
    )
    body = (pts - x0) @ R
    assert np.max(np.abs(_F(body, a, b, c, m, n))) < 1e-6

    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    directed = {tuple(e) for e in edges.tolist()}
    assert len(directed) == len(edges), "a directed edge repeats: inconsistent orientation"
    assert all((j, i) in directed for i, j in directed), "an edge has only one triangle: open mesh"
    n_edges = len(edges) // 2
    assert len(pts) - n_edges + len(tris) == 2
    assert np.all(
        np.linalg.norm(np.cross(pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]]), axis=1) > 0
    )

    def rel_err(res):
        p, t = superquadric_mesh([a, b, c], [m, n], resolution=res)
        vol = np.einsum("ij,ij->i", p[t[:, 0]], np.cross(p[t[:, 1]], p[t[:, 2]])).sum() / 6.0
        return vol / Superquadric(a, b, c, m, n).volume - 1.0

    e24, e48 = rel_err(24), rel_err(48)
    assert e48 < 0.0 or abs(e48) < 1e-3  # inscribed polyhedron: from below
    assert abs(e48) < (math.pi / 48) ** 2
    assert 3.0 < e24 / e48 < 5.0


def test_mesh_vtp_readable(tmp_path):
    """Reference: superquadric_mesh's own counts and the particle speeds: the merged surface PolyData read by
    VTK has N*P points and N*T triangles, per-vertex speed equal to |v| of its particle (float32) and
    particle_id blocks of P vertices."""
    pv = pytest.importorskip("pyvista")
    x, q, v, _ = _frame(4)
    p = _particles()
    path = write_mesh_vtp(tmp_path / "mesh.vtp", x, q, p["semi_axes"], p["exponents"], v, resolution=5)
    mesh = pv.read(path)
    per, tri = 2 + 4 * 10, 4 * 5 * 4
    assert mesh.n_points == N * per and mesh.n_cells == N * tri
    assert mesh.n_open_edges == 0
    np.testing.assert_array_equal(mesh["speed"], np.repeat(np.linalg.norm(v, axis=1).astype(np.float32), per))
    np.testing.assert_array_equal(mesh["particle_id"], np.repeat(np.arange(N), per))


# ------------------------------------------------------------------------------------------------------------
# rendering


def _png(path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


def test_render_velocity_snapshot(tmp_path):
    """Reference: the requested window size (the PNG must have exactly those pixels) and non-blankness:
    a white background with coloured particles, floor, gate and scalar bar gives pixel std > 20 (of 255) and
    > 50 distinct colours; a blank or all-white frame has std ~ 0 and one colour. The gate (a 3 px black line)
    must be visible: with gate_x given there are > 100 more near-black pixels than without (the rest of the
    scene, text included, is identical)."""
    pytest.importorskip("pyvista")
    from sqwarp.render import ensure_offscreen, render_velocity_snapshot

    ensure_offscreen()  # raises with the system packages to install if no OpenGL path works
    rng = np.random.default_rng(3)
    n = 60
    x = np.column_stack([rng.uniform(0.005, 0.06, n), rng.uniform(0.005, 0.055, n), rng.uniform(0.004, 0.06, n)])
    q = rng.normal(size=(n, 4))
    semi = np.tile([2e-3, 2e-3, 4e-3], (n, 1))
    expo = np.full((n, 2), 4.0)
    v = np.column_stack([10 * x[:, 2], np.zeros(n), np.zeros(n)])
    kw = dict(time=0.1, domain=(0.3, 0.06, 0.1), window=(800, 300))
    p1 = render_velocity_snapshot(tmp_path / "a.png", x, q, semi, expo, v, gate_x=0.0625, **kw)
    p0 = render_velocity_snapshot(tmp_path / "b.png", x, q, semi, expo, v, **kw)
    img, img0 = _png(p1), _png(p0)
    assert img.shape == (300, 800, 3)
    assert img.std() > 20.0
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    dark = lambda im: int(np.sum(im.max(axis=2) < 40))  # noqa: E731
    assert dark(img) > dark(img0) + 100  # a 3 px line over ~0.7 of 300 px height


def test_render_run(tmp_path):
    """Reference: the run-directory contract (``sqwarp render RUN_DIR``): from a result.h5 with frames at
    0, 0.1, 0.2 s and the config's render_times (0.1, 0.25), render/ gets the snapshot of the stored frame 0.1
    (0.25 lies beyond the last frame) and series.png; an explicit ``times`` picks the nearest frames."""
    pytest.importorskip("pyvista")
    pytest.importorskip("matplotlib")
    from sqwarp.render import render_run

    cfg = "[domain]\nsize = [0.2, 0.05, 0.1]\n[column]\nlength = 0.05\n[output]\nrender_times = [0.1, 0.25]\n"
    parts = _particles()
    parts["semi_axes"] = np.full((N, 3), 3e-3)
    with ResultWriter(tmp_path / "result.h5", particles=parts, attrs={**ATTRS, "config": cfg}) as w:
        for k in range(3):
            x, q, v, om = _frame(k)
            w.append_frame(0.1 * k, x * [0.05, 0.05, 0.05], q, v, om)
            w.append_series(_sample(0.1 * k))
    paths = render_run(tmp_path)
    assert [p.name for p in paths] == ["velocity_t0.100.png", "series.png"]
    assert all(p.parent == tmp_path / "render" and p.stat().st_size > 0 for p in paths)
    paths = render_run(tmp_path, times=[0.0, 0.19], out_dir=tmp_path / "r2")
    assert [p.name for p in paths] == ["velocity_t0.000.png", "velocity_t0.200.png", "series.png"]


def test_plot_series(tmp_path):
    """Reference: matplotlib's Agg output of the three-panel figure (12 x 3.8 in at 100 dpi = 1200 x 380 px)
    must exist and be non-blank (pixel std > 5 of 255 from axes, curves and labels)."""
    pytest.importorskip("matplotlib")
    from sqwarp.render import plot_series

    t = np.linspace(0.0, 1.0, 50)
    series = {
        "time": t,
        "potential_energy": 1.0 - 0.3 * t,
        "kinetic_energy_translational": 0.1 * np.sin(np.pi * t),
        "kinetic_energy_rotational": 0.01 * np.sin(np.pi * t),
        "dissipated_energy": 0.3 * t,
        "coordination_number": 4.0 - t,
        "mean_normal_force": 1e-3 * (1 + t),
    }
    path = plot_series(tmp_path / "series.png", series, E_p0=1.0)
    img = _png(path)
    assert img.shape == (380, 1200, 3)
    assert img.std() > 5.0


def test_import_stays_light():
    """Reference: the design rule that h5py, PyVista, VTK and Matplotlib load only when used: importing
    sqwarp, sqwarp.io and sqwarp.render in a fresh interpreter must not import them."""
    code = (
        "import sys, sqwarp, sqwarp.io, sqwarp.render; "
        "print(sorted(m for m in ('h5py', 'pyvista', 'vtk', 'matplotlib') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
