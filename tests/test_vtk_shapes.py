# SPDX-License-Identifier: Apache-2.0
"""The VTK frames carry the real shapes: shapes rebuilt from the files match the particles written, the walls and
the contact network are where they should be, every step of a series is read back, a run's frames agree with its
result.h5, and the per-particle loads written with them are the solver's forces without changing the run.

References: the particles given to the writer (semi-axes, quaternions, exponents), the implicit superquadric
surface equation ``((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n = 1`` in the body frame, the domain box and wall
positions given, the pairs and forces given, the HDF5 frames of the same run, and Newton's second law over one
step of the solver (m dv/dt = F + m g).
"""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sqwarp.io.vtk import VtkSeries, glyph_tensor, read_pvd, shape_tensor, wall_surfaces
from sqwarp.metrics import rotation_matrices

pv = pytest.importorskip("pyvista")

# one particle per row: semi-axes (a, b, c) [m] all different, exponents (m, n), m != n in some
SEMI = np.array(
    [[3e-3, 2e-3, 1e-3], [1e-3, 2.5e-3, 4e-3], [2e-3, 1.2e-3, 3e-3], [4e-3, 3e-3, 2e-3], [1.5e-3, 3.5e-3, 2.5e-3]]
)
EXPO = np.array([[2.0, 2.0], [3.0, 3.0], [4.0, 8.0], [8.0, 4.0], [2.0, 5.0]])
BOX = ((0.0, 0.0, 0.0), (0.25, 0.02, 0.12))


def _particles(seed: int = 0, n: int = len(SEMI)):
    """Centres (N, 3) [m], unit quaternions (N, 4) xyzw, velocities (N, 3), angular velocities (N, 3), float64."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x = rng.uniform([0.01, 0.005, 0.01], [0.2, 0.015, 0.1], (n, 3))
    return x, q, rng.normal(size=(n, 3)), rng.normal(size=(n, 3))


def _surface_F(p_body: np.ndarray, abc: np.ndarray, mn: np.ndarray) -> np.ndarray:
    """The implicit function of the module docstring (1 on the surface), float64."""
    x, y, z = np.abs(p_body).T
    m, n = mn
    return ((x / abc[0]) ** m + (y / abc[1]) ** m) ** (n / m) + (z / abc[2]) ** n


def _write_frame(tmp_path, seed=0, **kw):
    x, q, v, w = _particles(seed)
    s = VtkSeries(tmp_path / "vtk", box=BOX)
    s.write(0.0, x, q, SEMI, EXPO, v, w, **kw)
    return (x, q, v, w), pv.read(tmp_path / "vtk" / "particles_000000.vtp")


def test_point_arrays_and_shape_tensor(tmp_path):
    """id, speed, roundness as written; the shape tensor's eigenvalues are the semi-axes and its eigenvectors the
    body axes R e_k of the quaternion's rotation (up to sign; all semi-axes differ here), to float32 round-off;
    the glyph tensor's columns are a R e_x, c R e_z, -b R e_y."""
    (x, q, v, w), m = _write_frame(tmp_path, force=np.ones((5, 3)), torque=np.zeros((5, 3)))
    pd = m.point_data
    np.testing.assert_array_equal(pd["id"], np.arange(5))
    np.testing.assert_allclose(pd["speed"], np.linalg.norm(v, axis=1), rtol=1e-6)
    np.testing.assert_allclose(pd["roundness"], 2.0 / EXPO, rtol=1e-7)
    assert pd["force"].shape == (5, 3) and pd["torque"].shape == (5, 3)
    R = rotation_matrices(q)
    S = np.asarray(pd["shape_tensor"], np.float64).reshape(-1, 3, 3)
    G = np.asarray(pd["glyph_tensor"], np.float64).reshape(-1, 3, 3)  # rows: VTK's columns
    for i in range(5):
        np.testing.assert_allclose(S[i], S[i].T, atol=1e-9)
        lam, vec = np.linalg.eigh(S[i])
        order = np.argsort(SEMI[i])
        np.testing.assert_allclose(lam, SEMI[i][order], rtol=1e-5)
        for k, axis in enumerate(order):  # eigenvector of a_axis is +- R e_axis
            assert abs(abs(vec[:, k] @ R[i][:, axis]) - 1.0) < 1e-5
        want = np.stack([SEMI[i, 0] * R[i][:, 0], SEMI[i, 2] * R[i][:, 2], -SEMI[i, 1] * R[i][:, 1]])
        np.testing.assert_allclose(G[i], want, atol=1e-7 * SEMI[i].max())


def test_glyphs_on_the_surface(tmp_path):
    """sqwarp.vtk_view.glyphs rebuilds each particle's surface from the file: every vertex, taken into the body
    frame of the original (float64) particle, satisfies the surface equation to float32 round-off of the stored
    centre, quaternion and semi-axes; the glyphs carry each particle's speed and id."""
    from sqwarp.vtk_view import glyphs

    (x, q, v, w), m = _write_frame(tmp_path)
    g = glyphs(m, resolution=6)
    per = g.n_points // 5
    R = rotation_matrices(q)
    for i in range(5):
        p = np.asarray(g.points[i * per : (i + 1) * per], np.float64)
        F = _surface_F((p - x[i]) @ R[i], SEMI[i], EXPO[i])
        assert np.max(np.abs(F - 1.0)) < 2e-5 * EXPO[i].max(), i
        assert np.all(g.point_data["id"][i * per : (i + 1) * per] == i)
    np.testing.assert_allclose(g.point_data["speed"][::per], np.linalg.norm(v, axis=1), rtol=1e-6)


def test_vtk_tensor_glyph_recipe(tmp_path):
    """The ParaView recipe of docs/paraview.md with VTK's own classes (ParaView's Tensor Glyph is vtkTensorGlyph,
    its Superquadric glyph vtkSuperquadricSource): glyph_tensor, ExtractEigenvalues off, source Size 1, not
    toroidal, ThetaRoundness = 2/m, PhiRoundness = 2/n. One roundness pair per filter, so one shape (m = 3,
    n = 6) with different semi-axes and orientations; every glyph vertex lies on its particle's surface."""
    from vtkmodules.vtkFiltersCore import vtkTensorGlyph
    from vtkmodules.vtkFiltersSources import vtkSuperquadricSource

    x, q, v, w = _particles(3)
    mn = np.array([3.0, 6.0])
    s = VtkSeries(tmp_path / "vtk")
    s.write(0.0, x, q, SEMI, np.tile(mn, (5, 1)), v, w)
    frame = pv.read(tmp_path / "vtk" / "particles_000000.vtp")
    assert frame.GetPointData().GetTensors().GetName() == "glyph_tensor"  # the file's active tensors
    src = vtkSuperquadricSource()
    src.SetSize(1.0)
    src.SetToroidal(0)
    src.SetThetaRoundness(2.0 / mn[0])
    src.SetPhiRoundness(2.0 / mn[1])
    tg = vtkTensorGlyph()
    tg.SetInputData(frame)
    tg.SetSourceConnection(src.GetOutputPort())
    tg.ExtractEigenvaluesOff()
    tg.SetScaleFactor(1.0)
    tg.Update()
    out = pv.wrap(tg.GetOutput())
    per = out.n_points // 5
    assert per * 5 == out.n_points and per > 0
    R = rotation_matrices(q)
    for i in range(5):
        p = np.asarray(out.points[i * per : (i + 1) * per], np.float64)
        F = _surface_F((p - x[i]) @ R[i], SEMI[i], mn)
        assert np.max(np.abs(F - 1.0)) < 1e-4, i


def test_shape_tensor_of_a_superball_loses_orientation():
    """Why the glyph tensor exists: for a = b = c the symmetric shape tensor is a I whatever the orientation,
    while the glyph tensor still carries the body axes."""
    q = np.array([[0.3, -0.2, 0.5, 0.7]])
    q /= np.linalg.norm(q)
    abc = np.array([[2e-3, 2e-3, 2e-3]])
    np.testing.assert_allclose(shape_tensor(q, abc).reshape(3, 3), 2e-3 * np.eye(3), atol=1e-15)
    G = glyph_tensor(q, abc).reshape(3, 3)
    np.testing.assert_allclose(G[0], 2e-3 * rotation_matrices(q)[0][:, 0], atol=1e-15)


def test_read_frames_every_step(tmp_path):
    """read_frames returns every step of particles.pvd with its time and its own positions (pyvista.read of the
    .pvd gives only the first)."""
    from sqwarp.vtk_view import read_frames

    s = VtkSeries(tmp_path / "vtk")
    xs = []
    for k, t in enumerate((0.0, 0.05, 0.125)):
        x, q, v, w = _particles(k)
        s.write(t, x, q, SEMI, EXPO, v, w)
        xs.append(x)
    frames = read_frames(tmp_path)
    assert [t for t, _ in frames] == [0.0, 0.05, 0.125]
    for (_, m), x in zip(frames, xs):
        np.testing.assert_array_equal(m.points, x)  # float64 in, float64 kept
    assert len(pv.read(tmp_path / "vtk" / "particles.pvd")) == 1  # one block: the active (first) time only


def test_walls_file_bounds(tmp_path):
    """Box walls are the box faces; the gate (plane x = L_i, lower edge lifted to z = 0.03) spans z from its edge
    to the box top; an inactive wall is left out; the tube is a cylinder of its radius around its axis from its
    (lifted) lower end, one box height long."""
    from sqwarp.model import CylinderWall, PlaneWall
    from sqwarp.scene.packing import box_walls

    lo, hi = BOX
    walls = box_walls(lo, hi, top=False)
    gate = PlaneWall(point=(0.05, 0.0, 0.03), normal=(-1.0, 0.0, 0.0), edge_dir=(0.0, 0.0, 1.0), edge_min=0.0)
    walls = [*walls, gate, replace(gate, point=(0.1, 0.0, 0.0), active=False)]
    x, q, v, w = _particles()
    s = VtkSeries(tmp_path / "vtk", box=BOX)
    s.write(0.0, x, q, SEMI, EXPO, v, w, walls=walls)
    m = pv.read(tmp_path / "vtk" / "walls_000000.vtp")
    idx = np.asarray(m.cell_data["wall_index"])
    assert sorted(idx) == list(range(len(walls) - 1))
    assert read_pvd(tmp_path / "vtk" / "walls.pvd") == [(0.0, "walls_000000.vtp")]
    np.testing.assert_allclose(m.bounds, [0, 0.25, 0, 0.02, 0, 0.12], atol=1e-7)
    for k, wl in enumerate(walls[:-2]):  # each box wall: the box face it lies in
        b = np.asarray(m.extract_cells(np.flatnonzero(idx == k)).bounds).reshape(3, 2)
        axis = int(np.flatnonzero(wl.normal)[0])
        want = np.array([lo, hi], float).T.copy()
        want[axis] = wl.point[axis]
        np.testing.assert_allclose(b, want, atol=1e-7)
    b = np.asarray(m.extract_cells(np.flatnonzero(idx == len(walls) - 2)).bounds)
    np.testing.assert_allclose(b, [0.05, 0.05, 0.0, 0.02, 0.03, 0.12], atol=1e-7)
    tube = CylinderWall((0.1, 0.01, 0.02), 0.03)
    pts, (conn, offs), cells = wall_surfaces([tube], BOX, resolution=32)
    assert len(offs) == 32 and np.all(cells["wall_kind"] == 1)
    np.testing.assert_allclose(np.hypot(pts[:, 0] - 0.1, pts[:, 1] - 0.01), 0.03, rtol=1e-12)
    np.testing.assert_allclose([pts[:, 2].min(), pts[:, 2].max()], [0.02, 0.14], atol=1e-12)
    # every polygon's normal (vertex order, right-hand rule) points into the domain: the plane's normal, the axis
    tube_surface = (pts, (conn, offs), cells)
    for (points, (cn, of), cd), inward in (
        (wall_surfaces(walls, BOX), lambda c, k: np.asarray(walls[k].normal, float)),
        (tube_surface, lambda c, k: np.array([0.1, 0.01, c[2]]) - c),
    ):
        for poly, k in zip(np.split(cn, of[:-1]), cd["wall_index"]):
            p = points[poly]
            nrm = np.sum(np.cross(p, np.roll(p, -1, axis=0)), axis=0)  # Newell's polygon normal
            assert nrm @ inward(p.mean(axis=0), k) > 0


def test_contact_network(tmp_path):
    """One line per touching pair between the two centres, its normal force and pair as cell data."""
    x, q, v, w = _particles()
    pairs = np.array([[0, 1], [1, 3], [2, 4], [0, 4]])
    fn = np.array([0.5, 1.25, 3e-3, 7.0])
    s = VtkSeries(tmp_path / "vtk")
    s.write(0.0, x, q, SEMI, EXPO, v, w, contacts=(pairs, fn))
    m = pv.read(tmp_path / "vtk" / "contacts_000000.vtp")
    assert m.n_lines == 4 and m.n_cells == 4
    np.testing.assert_array_equal(m.lines.reshape(-1, 3)[:, 1:], pairs)
    np.testing.assert_array_equal(m.cell_data["pair"], pairs)
    np.testing.assert_allclose(m.cell_data["normal_force"], fn, rtol=1e-7)
    np.testing.assert_array_equal(m.points, x)


# ------------------------------------------------------------------------------------------------------------
# the loads and a tiny run


def _bed(friction: float):
    """24 falling, colliding B = 5 superballs in a box (CPU)."""
    from sqwarp.model import Material, Model
    from sqwarp.scene.packing import box_walls, lattice_pack
    from sqwarp.shapes import Superquadric
    from sqwarp.solver import Solver
    from sqwarp.state import State

    s = Superquadric.from_aspect(1.0, 5.0, 0.01)
    lo, hi = (0.0, 0.0, 0.0), (0.04, 0.04, 0.06)
    x, q = lattice_pack(s, lo, hi, count=24, rng=1, orientation="random", spacing_factor=1.02, jitter=0.5)
    mat = Material(
        density=2500.0, youngs_modulus=5.0e6, poisson_ratio=0.3, restitution=0.3, wall_restitution=0.3,
        friction=friction, wall_friction=friction,
    )  # fmt: skip
    model = Model.from_shapes([s] * len(x), material=mat, device="cpu", walls=box_walls(lo, hi))
    st = State(len(x), "cpu")
    st.set_from_numpy(x, q, v=np.tile([0.0, 0.0, -0.5], (len(x), 1)))
    return model, st, Solver(model, 2.0e-5, check_interval=50)


@pytest.mark.parametrize("friction", [0.0, 0.5])
def test_particle_loads_are_the_solver_forces(friction):
    """The loads written to the frames (``Solver.particle_loads``) are the force of the next step: m (v' - v)
    / dt - m g over one step equals them to float32 round-off without friction (with friction they differ by the
    step's tangential-spring increment, a few % here at impact); and evaluating them does not change the run:
    the state after further steps is bitwise that of a run without the evaluation."""
    (m1, s1, sv1), (_, s2, sv2) = _bed(friction), _bed(friction)
    for sv, st in ((sv1, s1), (sv2, s2)):
        sv.simulate(st, 300)
    v0 = s1.v.numpy().copy()
    f, t = sv1.particle_loads(s1)
    assert int((sv1.contacts.status.numpy() == 1).sum()) > 0 and np.isfinite(t).all()
    for sv, st in ((sv1, s1), (sv2, s2)):
        sv.simulate(st, 1)
    mass = m1.mass.numpy().astype(np.float64)[:, None]
    f_step = mass * ((s1.v.numpy() - v0) / 2.0e-5 - np.asarray(m1.gravity))
    err = np.abs(f_step - f).max() / np.abs(f).max()
    assert err < (1e-4 if friction == 0.0 else 0.1), err
    for sv, st in ((sv1, s1), (sv2, s2)):
        sv.simulate(st, 200)
    for k in ("x", "q", "v", "w"):
        np.testing.assert_array_equal(getattr(s1, k).numpy(), getattr(s2, k).numpy())


@pytest.fixture(scope="module")
def tiny_vtk_run(tmp_path_factory):
    """test_run.TINY (a 75-sphere column collapse, CPU, ~8 s) with the contact network on and the gate lifted at
    0.5 m/s (a moving wall), not deleted."""
    from test_run import TINY

    from sqwarp.runner import run

    cfg = copy.deepcopy(TINY)
    cfg["output"]["vtk_contacts"] = True
    cfg["column"].update(gate="lift", gate_speed=0.5)
    return run(cfg, out=tmp_path_factory.mktemp("runs") / "tiny_vtk", device="cpu", progress=False)


def test_tiny_run_frames_match_result_h5(tiny_vtk_run):
    """Every VTK frame of a run against the HDF5 frame of the same time: times, positions and quaternions equal
    (both float32, the same values), semi-axes from the shape tensor; the contact network has the sample's
    contact count and mean normal force (/series at the frame times); the lifted gate's lower edge is at
    z = 0.5 m/s t while below the box top (then it is left out); forces and torques are finite, not all zero."""
    import h5py

    from sqwarp.vtk_view import read_frames

    out = tiny_vtk_run.out
    frames = read_frames(out)
    nets = read_frames(out, "contacts")
    walls = read_frames(out, "walls")
    with h5py.File(out / "result.h5", "r") as f:
        times = f["frames/time"][...]
        X, Q = f["frames/position"][...], f["frames/quaternion"][...]
        semi = f["particles/semi_axes"][...]
        st, cc, mf = (f["series"][k][...] for k in ("time", "contact_count", "mean_normal_force"))
    assert len(frames) == len(nets) == len(walls) == len(times) > 2
    for k, ((t, m), (_, net), (_, wl)) in enumerate(zip(frames, nets, walls)):
        assert t == times[k]
        np.testing.assert_array_equal(m.points, X[k])
        np.testing.assert_array_equal(m.point_data["quaternion"], Q[k])
        lam = np.linalg.eigvalsh(np.asarray(m.point_data["shape_tensor"], np.float64).reshape(-1, 3, 3))
        np.testing.assert_allclose(lam, np.sort(semi, axis=1), rtol=1e-6)
        j = int(np.flatnonzero(np.isclose(st, t, rtol=0, atol=1e-12))[0])
        assert net.n_lines == cc[j]
        np.testing.assert_allclose(np.mean(net.cell_data["normal_force"]), mf[j], rtol=1e-5)
        gate = np.flatnonzero(np.asarray(wl.cell_data["wall_index"]) == 5)
        assert len(gate) == (0.5 * t < 0.12)
        if len(gate):
            b = wl.extract_cells(gate).bounds
            # the device moves the wall in float32 steps of v dt: 4e-6 m off after 2,000 steps
            np.testing.assert_allclose([b[0], b[4], b[5]], [0.045, 0.5 * t, 0.12], atol=1e-5)
        force = np.asarray(m.point_data["force"])
        assert np.isfinite(force).all() and np.abs(force).max() > 0
        assert np.isfinite(m.point_data["torque"]).all()


def test_paraview_page_pyvista_example(tiny_vtk_run, tmp_path):
    """The PyVista block of docs/paraview.md, run as written on a run with the contact network (the demo's
    settings: ``output.vtk_contacts = true``), offscreen: it reads every frame, builds the glyphs and writes the
    PNG. Without the network (the contact files removed), ``render_frame(..., contacts=True)`` stops with a
    FileNotFoundError that names ``output.vtk_contacts``."""
    import re
    import shutil

    from sqwarp.render import ensure_offscreen
    from sqwarp.vtk_view import render_frame

    ensure_offscreen()
    page = (Path(__file__).resolve().parent.parent / "docs" / "paraview.md").read_text()
    block = re.search(r"## PyVista.*?```python\n(.*?)```", page, re.S).group(1)
    assert 'render_frame("runs/demo", "frame.png", index=-1, contacts=True)' in block
    code = block.replace('"runs/demo"', repr(str(tiny_vtk_run.out))).replace(
        '"frame.png"', repr(str(tmp_path / "f.png"))
    )
    pv.OFF_SCREEN = True
    exec(compile(code, "docs/paraview.md", "exec"), {})
    assert (tmp_path / "f.png").stat().st_size > 0
    bare = tmp_path / "bare"
    shutil.copytree(tiny_vtk_run.out, bare)
    for f in (bare / "vtk").glob("contacts*"):
        f.unlink()
    with pytest.raises(FileNotFoundError, match="output.vtk_contacts = true"):
        render_frame(bare, tmp_path / "g.png", contacts=True)
