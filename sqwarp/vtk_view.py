# SPDX-License-Identifier: Apache-2.0
"""PyVista helpers for a run's VTK frames (``<run>/vtk/*.pvd``, written by :class:`sqwarp.io.vtk.VtkSeries`).

- :func:`read_frames`: every step of a ``.pvd`` series as ``(time, PolyData)`` (``pyvista.read`` of a ``.pvd``
  returns only its first time step: PyVista's PVD reader reads the active time, which this sets in turn);
- :func:`glyphs`: the superquadric surfaces of a particle frame, rebuilt from its point arrays (``semi_axes``,
  ``exponents``, ``quaternion``), coloured by ``speed``;
- :func:`render_frame`: an offscreen PNG of one frame (glyphs, walls, optionally the contact network).

PyVista is imported inside the functions, so importing this module needs only NumPy.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from sqwarp.io.vtk import superquadric_mesh


def read_frames(run_dir: str | os.PathLike, series: str = "particles") -> list[tuple[float, object]]:
    """Every time step of ``<run_dir>/vtk/<series>.pvd``.

    Args:
        run_dir: A run directory (or its ``vtk/`` directory).
        series: ``"particles"``, ``"walls"``, ``"contacts"`` or ``"mesh"``.

    Returns:
        ``[(time [s], pyvista.PolyData), ...]`` in time order, one entry per frame.

    Raises:
        FileNotFoundError: no such ``.pvd``.
    """
    import pyvista as pv

    d = Path(run_dir)
    pvd = d / f"{series}.pvd" if (d / f"{series}.pvd").exists() else d / "vtk" / f"{series}.pvd"
    if not pvd.exists():
        raise FileNotFoundError(f"no {series}.pvd in {d} or {d / 'vtk'}")
    reader = pv.get_reader(str(pvd))
    frames = []
    for t in reader.time_values:
        reader.set_active_time_value(t)
        frames.append((float(t), reader.read()[0]))
    return frames


def glyphs(frame, resolution: int = 8):
    """The superquadric surfaces of the particles of one frame.

    Args:
        frame: A particle frame (``pyvista.PolyData`` of ``particles_NNNNNN.vtp``: points = centres [m], point
            arrays ``semi_axes`` (N, 3) [m], ``exponents`` (N, 2), ``quaternion`` (N, 4) x y z w, ``speed`` [m/s],
            ``id``).
        resolution: Latitude intervals per surface (:func:`sqwarp.io.vtk.superquadric_mesh`).

    Returns:
        ``pyvista.PolyData`` of triangles (float64 points [m]) with point data ``speed`` (float32 [m/s], active
        scalars) and ``id`` (int32) of each vertex's particle.
    """
    import pyvista as pv

    pd = frame.point_data
    n = frame.n_points
    pts, tris = superquadric_mesh(
        np.asarray(pd["semi_axes"]), np.asarray(pd["exponents"]), np.asarray(pd["quaternion"]),
        np.asarray(frame.points), resolution,
    )  # fmt: skip
    faces = np.hstack([np.full((len(tris), 1), 3, np.int64), tris]).ravel()
    mesh = pv.PolyData(pts, faces)
    per = len(pts) // max(n, 1)
    speed = np.asarray(pd["speed"]) if "speed" in pd else np.zeros(n)
    ids = np.asarray(pd["id"]) if "id" in pd else np.arange(n)
    mesh.point_data["speed"] = np.repeat(speed.astype(np.float32), per)
    mesh.point_data["id"] = np.repeat(ids.astype(np.int32), per)
    mesh.set_active_scalars("speed")
    return mesh


def render_frame(
    run_dir: str | os.PathLike,
    png_path: str | os.PathLike,
    *,
    index: int = -1,
    resolution: int = 8,
    window_size: tuple[int, int] = (1200, 520),
    contacts: bool = False,
    clim: tuple[float, float] | None = None,
) -> Path:
    """Render frame ``index`` of a run offscreen: particle glyphs coloured by speed among the walls (the walls
    facing away from the camera, i.e. between it and the particles, culled), and with ``contacts`` a second
    panel of the contact network coloured by normal force.

    Args:
        run_dir: The run directory. png_path: Output PNG. index: Frame index (-1: the last).
        resolution: Glyph resolution. window_size: Pixels (width, height). contacts: Add the contact panel
            (needs ``vtk/contacts.pvd``: ``output.vtk_contacts = true``; FileNotFoundError saying so without it).
        clim: Speed colour range [m/s] (default: 0 to the frame's largest speed).

    Returns:
        The PNG path.
    """
    import pyvista as pv

    from sqwarp.render import ensure_offscreen

    ensure_offscreen()
    run_dir = Path(run_dir)
    if contacts and not any((d / "contacts.pvd").exists() for d in (run_dir, run_dir / "vtk")):
        raise FileNotFoundError(
            f"{run_dir} holds no contact network (vtk/contacts.pvd): the run was made with output.vtk_contacts = "
            "false; run it with output.vtk_contacts = true (sqwarp demo does), or call render_frame with "
            "contacts=False"
        )
    t, frame = read_frames(run_dir)[index]
    walls = read_frames(run_dir, "walls")[index][1] if (run_dir / "vtk" / "walls.pvd").exists() else None
    p = pv.Plotter(off_screen=True, window_size=window_size, shape=(1, 2 if contacts else 1), border=False)
    p.set_background("white")
    g = glyphs(frame, resolution)
    clim = clim or (0.0, max(float(np.max(g.point_data["speed"], initial=0.0)), 1e-9))
    bar = {"title": "speed [m/s]", "color": "black", "position_x": 0.25, "width": 0.5, "fmt": "%.2f"}
    p.add_mesh(g, scalars="speed", cmap="viridis", clim=clim, smooth_shading=True, scalar_bar_args=bar)
    _add_walls(p, walls)
    p.add_text(f"t = {t:.3f} s", font_size=11, color="black")
    _side_camera(p, frame)
    if contacts:
        p.subplot(0, 1)
        net = read_frames(run_dir, "contacts")[index][1]
        p.add_mesh(
            frame.extract_points(range(frame.n_points)), color="grey", point_size=4, render_points_as_spheres=True
        )
        fbar = {"title": "normal force [N]", "color": "black", "position_x": 0.25, "width": 0.5, "fmt": "%.3f"}
        p.add_mesh(net, scalars="normal_force", cmap="plasma", line_width=3, scalar_bar_args=fbar)
        _add_walls(p, walls)
        p.add_text(f"contact network, {net.n_lines} pairs", font_size=11, color="black")
        _side_camera(p, frame)
    png = Path(png_path)
    png.parent.mkdir(parents=True, exist_ok=True)
    p.screenshot(str(png))
    p.close()
    return png


def _add_walls(p, walls) -> None:
    """The walls, light grey, back faces culled (their normals point into the domain)."""
    if walls is not None and walls.n_cells:
        p.add_mesh(walls, color="lightgrey", opacity=0.6, culling="back", show_edges=True, edge_color="grey")


def _side_camera(p, frame) -> None:
    """A view from -y, a little from above, framing the particles (the collapse, not the whole box)."""
    lo, hi = np.asarray(frame.bounds).reshape(3, 2).T
    c = 0.5 * (lo + hi)
    span = max(hi[0] - lo[0], hi[2] - lo[2], 1e-3)
    p.camera.focal_point = c
    p.camera.position = c + span * np.array([0.5, -3.0, 1.0])
    p.camera.up = (0.0, 0.0, 1.0)
    p.camera.view_angle = 30.0
