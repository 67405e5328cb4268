# SPDX-License-Identifier: Apache-2.0
"""Offscreen PNG rendering: velocity snapshots of the particles (PyVista) and time-series plots (Matplotlib).

Both libraries are imported inside the functions (``pip install sqwarp[render]``).

Offscreen OpenGL. VTK >= 9.4 PyPI wheels pick an X window when ``DISPLAY`` is set and otherwise fall back to
EGL and then OSMesa, both loaded at run time from system libraries; when none works VTK crashes the process
(SIGSEGV) instead of raising. So :func:`ensure_offscreen` first probes, each in a short subprocess, the
candidates in order: X (only when ``DISPLAY`` is set), EGL (``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow``;
needs ``libEGL.so.1`` with a vendor ICD, e.g. Debian/Ubuntu ``libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1``
for Mesa's software renderer, or the NVIDIA driver's EGL on GPU hosts), OSMesa
(``vtkOSOpenGLRenderWindow``; needs ``libOSMesa.so``, Debian/Ubuntu ``libosmesa6``) and a private Xvfb server
(needs the ``xvfb`` package). The first that renders a non-blank image is used for the rest of the process;
``SQWARP_RENDER_BACKEND`` (``x``, ``egl``, ``osmesa``, ``xvfb``) skips the probe.
"""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sqwarp.io.vtk import superquadric_mesh

_WINDOW_CLASS = {"egl": "vtkEGLRenderWindow", "osmesa": "vtkOSOpenGLRenderWindow"}
# VTK's built-in "arial" face draws square brackets like parentheses; "times" keeps "[m/s]" legible
_FONT = "times"
_BACKEND: str | None = None
_XVFB: subprocess.Popen | None = None

_PROBE = r"""
import sys
import pyvista as pv
pv.OFF_SCREEN = True
p = pv.Plotter(off_screen=True, window_size=(64, 48))
p.add_mesh(pv.Sphere(), color="red")
img = p.screenshot(return_img=True)
p.close()
sys.stdout.write("SQWARP_PROBE %.3f\n" % float(img.std()))
"""

_INSTALL_HINT = (
    "no offscreen OpenGL context could be created for VTK. Install one of: Mesa EGL (Debian/Ubuntu: apt-get "
    "install libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1), OSMesa (apt-get install libosmesa6), or Xvfb "
    "(apt-get install xvfb); or set DISPLAY to a running X server."
)


def _probe(env_over: Mapping[str, str]) -> bool:
    """Render a tiny scene in a subprocess with ``env_over`` applied; True if it gave a non-blank image."""
    env = dict(os.environ)
    env.update(env_over)
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return False
    for line in r.stdout.splitlines():
        if line.startswith("SQWARP_PROBE"):
            return r.returncode == 0 and float(line.split()[1]) > 0.0
    return False


def _start_xvfb() -> str | None:
    """Start a private Xvfb server (stopped at exit); its DISPLAY string, or None if Xvfb is unavailable."""
    global _XVFB
    exe = shutil.which("Xvfb")
    if exe is None:
        return None
    for num in range(99, 140):
        if Path(f"/tmp/.X{num}-lock").exists() or Path(f"/tmp/.X11-unix/X{num}").exists():
            continue
        proc = subprocess.Popen(
            [exe, f":{num}", "-screen", "0", "1920x1080x24", "-nolisten", "tcp"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for _ in range(50):  # wait up to 5 s for the socket
            if Path(f"/tmp/.X11-unix/X{num}").exists():
                _XVFB = proc
                atexit.register(proc.terminate)
                return f":{num}"
            if proc.poll() is not None:
                break
            try:
                proc.wait(timeout=0.1)
            except subprocess.TimeoutExpired:
                pass
        if proc.poll() is None:
            proc.terminate()
    return None


def ensure_offscreen() -> str:
    """Select a working offscreen OpenGL path for VTK once per process (see the module docstring).

    Returns:
        The backend used: ``"x"``, ``"egl"``, ``"osmesa"``, ``"xvfb"``, or the user's
        ``VTK_DEFAULT_OPENGL_WINDOW`` class name when that is set and works.

    Raises:
        RuntimeError: no backend works; the message names the system packages to install.
    """
    global _BACKEND
    if _BACKEND is not None:
        return _BACKEND
    import pyvista as pv

    pv.OFF_SCREEN = True
    forced = os.environ.get("SQWARP_RENDER_BACKEND", "").strip().lower()
    if forced and forced not in ("x", "egl", "osmesa", "xvfb"):
        raise RuntimeError(f"SQWARP_RENDER_BACKEND={forced!r}: expected one of x, egl, osmesa, xvfb")
    order = [forced] if forced else (["x"] if os.environ.get("DISPLAY") else []) + ["egl", "osmesa", "xvfb"]
    user_window = os.environ.get("VTK_DEFAULT_OPENGL_WINDOW")
    if user_window and not forced:
        if _probe({}):  # the user's explicit VTK choice works: keep it
            _BACKEND = user_window
            return _BACKEND
        os.environ.pop("VTK_DEFAULT_OPENGL_WINDOW")
    for name in order:
        if name == "x":
            if forced or _probe({}):
                _BACKEND = "x"
                return _BACKEND
        elif name in _WINDOW_CLASS:
            env = {"VTK_DEFAULT_OPENGL_WINDOW": _WINDOW_CLASS[name]}
            if forced or _probe(env):
                # VTK reads the variable when a render window is created, so setting it now is in time
                os.environ.update(env)
                _BACKEND = name
                return _BACKEND
        else:  # xvfb
            display = _start_xvfb()
            if display is not None and (forced or _probe({"DISPLAY": display})):
                os.environ["DISPLAY"] = display
                _BACKEND = "xvfb"
                return _BACKEND
    raise RuntimeError(_INSTALL_HINT)


def _auto_resolution(n: int) -> int:
    """Mesh resolution by particle count: ~10^6-10^7 triangles at most keeps software rendering to seconds."""
    if n <= 2000:
        return 12
    if n <= 8000:
        return 8
    return 6


def render_velocity_snapshot(
    png_path: str | os.PathLike,
    x: np.ndarray,
    q: np.ndarray,
    semi_axes: np.ndarray,
    exponents: np.ndarray,
    v: np.ndarray,
    *,
    time: float,
    gate_x: float | None = None,
    domain: Sequence[float] | None = None,
    window: tuple[int, int] = (1600, 600),
    clim: tuple[float, float] | None = None,
    resolution: int | None = None,
    cmap: str = "turbo",
    title: str | None = None,
) -> Path:
    """Side view (looking along +y; x to the right, z up; parallel projection) of the particles as
    superquadric surfaces coloured by speed, saved as PNG.

    Args:
        png_path: Output PNG.
        x: Centres (N, 3) [m]. q: Quaternions (N, 4), (x, y, z, w). semi_axes: (N, 3) [m]. exponents: (N, 2).
        v: Velocities (N, 3) [m/s].
        time: Time stamp shown as ``t = 0.100 s`` [s].
        gate_x: Gate position [m]; drawn as a vertical line when given.
        domain: Box extent ``(Lx, Ly, Lz)`` from the origin [m] (view and floor); default the particles'
            bounding box.
        window: Image size (width, height) [px].
        clim: Speed colour range [m/s]; default ``(0, max speed)``.
        resolution: Surface mesh resolution; default by particle count (12, 8, 6 above 2000, 8000 particles).
        cmap: Matplotlib colour-map name.
        title: Optional text shown top right.

    Returns:
        The PNG path.
    """
    ensure_offscreen()
    import pyvista as pv

    x = np.asarray(x, np.float64)
    n = len(x)
    speed = np.linalg.norm(np.asarray(v, np.float64), axis=1) if n else np.zeros(0)
    if domain is None:
        lo = x.min(axis=0) if n else np.zeros(3)
        hi = x.max(axis=0) if n else np.ones(3)
        r = float(np.max(semi_axes)) if n else 0.0
        lo, hi = np.minimum(lo - r, [np.inf, np.inf, 0.0]), hi + r
    else:
        lo, hi = np.zeros(3), np.asarray(domain, np.float64)
    ext = np.maximum(hi - lo, 1e-12)
    if clim is None:
        smax = float(speed.max()) if n else 0.0
        clim = (0.0, smax if smax > 0.0 else 1.0)

    p = pv.Plotter(off_screen=True, window_size=tuple(int(s) for s in window))
    try:
        p.set_background("white")
        if n:
            res = _auto_resolution(n) if resolution is None else int(resolution)
            pts, tris = superquadric_mesh(semi_axes, exponents, q, x, res)
            mesh = pv.PolyData.from_regular_faces(pts.astype(np.float32), tris)
            mesh.point_data["speed"] = np.repeat(speed.astype(np.float32), len(pts) // n)
            p.add_mesh(
                mesh,
                scalars="speed",
                cmap=cmap,
                clim=clim,
                show_scalar_bar=True,
                scalar_bar_args={
                    "title": "speed [m/s]",
                    "vertical": True,
                    "position_x": 0.9,
                    "position_y": 0.15,
                    "height": 0.7,
                    "width": 0.04,
                    "color": "black",
                    "fmt": "%.2g",
                    "title_font_size": 16,
                    "label_font_size": 14,
                    "font_family": _FONT,
                },
            )
        # floor: a thin slab below z = 0 over the domain length (edge-on in this view)
        t_floor = 0.015 * ext[2]
        p.add_mesh(pv.Box((lo[0], hi[0], lo[1], hi[1], -t_floor, 0.0)), color="dimgray")
        y_front = lo[1] - 0.05 * ext[1]  # in front of every particle as seen from -y
        if gate_x is not None:
            p.add_mesh(pv.Line((gate_x, y_front, 0.0), (gate_x, y_front, hi[2])), color="black", line_width=3)
        # domain outline in the view plane
        corners = np.array(
            [[lo[0], y_front, 0.0], [hi[0], y_front, 0.0], [hi[0], y_front, hi[2]], [lo[0], y_front, hi[2]]]
        )
        p.add_mesh(pv.MultipleLines(np.vstack([corners, corners[:1]])), color="lightgray", line_width=1)
        p.add_text(f"t = {time:.3f} s", position=(0.015, 0.9), viewport=True, font_size=14, color="black", font=_FONT)
        if title:
            p.add_text(title, position=(0.6, 0.92), viewport=True, font_size=11, color="black", font=_FONT)

        c = 0.5 * (lo + hi)
        p.enable_parallel_projection()
        p.camera.focal_point = tuple(c)
        p.camera.position = (c[0], lo[1] - 10.0 * float(ext.max()) - 1.0, c[2])
        p.camera.up = (0.0, 0.0, 1.0)
        aspect = window[0] / window[1]
        # the scalar bar takes the right ~15 % of the image: fit the domain into the rest, with a margin
        usable = 0.82 * aspect
        p.camera.parallel_scale = 0.5 * max(ext[2] + t_floor, ext[0] / usable) * 1.12
        # shift the view so the domain sits left of the scalar bar
        shift = 0.5 * (1.0 - 0.82) * p.camera.parallel_scale * aspect * 0.9
        p.camera.focal_point = (c[0] + shift, c[1], c[2])
        p.camera.position = (c[0] + shift, lo[1] - 10.0 * float(ext.max()) - 1.0, c[2])
        p.reset_camera_clipping_range()
        png_path = Path(png_path)
        png_path.parent.mkdir(parents=True, exist_ok=True)
        p.screenshot(str(png_path))
    finally:
        p.close()
    return png_path


def plot_series(png_path: str | os.PathLike, series: Mapping[str, Any], *, E_p0: float) -> Path:
    """Time-series figure (Matplotlib, Agg): energies / E_p0, coordination number, mean normal force vs time.

    Args:
        png_path: Output PNG.
        series: Arrays by ``/series`` name (a dict or the ``/series`` group of ``result.h5``): ``time`` [s],
            ``potential_energy``, ``kinetic_energy_translational``, ``kinetic_energy_rotational``,
            ``dissipated_energy`` [J], optional ``elastic_energy`` and ``wall_work`` [J],
            ``coordination_number``, ``mean_normal_force`` [N]; missing ones are left out of the plot. The
            dashed "sum" (energy balance: E_p + E_k + E_d + E_el - W_wall, 1 for a closed account) is drawn when
            the four required energies are present.
        E_p0: Normalising energy [J] (initial potential energy of the column).

    Returns:
        The PNG path.
    """
    from matplotlib.figure import Figure

    def get(k):
        return np.asarray(series[k][...], np.float64) if k in series else None

    t = get("time")
    if t is None:
        raise KeyError("series['time'] is required")
    e0 = float(E_p0) if E_p0 and np.isfinite(E_p0) and E_p0 != 0.0 else 1.0
    fig = Figure(figsize=(12, 3.8), dpi=100, layout="constrained")
    ax_e, ax_z, ax_f = fig.subplots(1, 3)
    labels = {
        "potential_energy": r"$E_p$",
        "kinetic_energy_translational": r"$E_{k,t}$",
        "kinetic_energy_rotational": r"$E_{k,r}$",
        "dissipated_energy": r"$E_d$",
        "elastic_energy": r"$E_{el}$",  # optional (stored contact energy); part of the balance when present
    }
    total = np.zeros_like(t)
    have_all = True
    for k, lab in labels.items():
        y = get(k)
        if y is None:
            have_all = have_all and k == "elastic_energy"
            continue
        total = total + y
        ax_e.plot(t, y / e0, label=lab)
    W = get("wall_work")
    if W is not None and np.any(W != 0.0):
        # work done on the particles by moving walls (a lifted tube): energy put in, so it leaves the sum
        total = total - W
        ax_e.plot(t, W / e0, label=r"$W_{wall}$")
    if have_all:
        ax_e.plot(t, total / e0, "k--", lw=0.8, label="sum")
    ax_e.set_xlabel("time [s]")
    ax_e.set_ylabel(r"energy / $E_{p,0}$")
    ax_e.legend(fontsize=8)
    for ax, k, ylab in (
        (ax_z, "coordination_number", "coordination number [-]"),
        (ax_f, "mean_normal_force", "mean normal force [N]"),
    ):
        y = get(k)
        if y is not None:
            ax.plot(t, y, color="C0")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylab)
    for ax in (ax_e, ax_z, ax_f):
        ax.grid(alpha=0.3)
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path)
    return png_path


def render_run(
    run_dir: str | os.PathLike,
    times: Sequence[float] | None = None,
    *,
    out_dir: str | os.PathLike | None = None,
) -> list[Path]:
    """PNGs of a finished or running run: velocity snapshots at ``times`` and the time-series figure.

    Args:
        run_dir: Run directory holding ``result.h5``.
        times: Snapshot times [s]; each uses the nearest stored frame. Default: the config's
            ``output.render_times`` that lie within the stored frames, else the last frame.
        out_dir: Output directory; default ``run_dir/render``.

    Returns:
        Paths written: ``velocity_t<time>.png`` per snapshot, then ``series.png``.

    Raises:
        FileNotFoundError: no ``result.h5`` in ``run_dir``.
    """
    import tomllib

    from sqwarp.io.h5 import open_result

    run_dir = Path(run_dir)
    h5 = run_dir / "result.h5"
    if not h5.exists():
        raise FileNotFoundError(f"{h5} not found")
    out = Path(out_dir) if out_dir is not None else run_dir / "render"
    paths: list[Path] = []
    with open_result(h5) as f:
        try:
            cfg = tomllib.loads(str(f.attrs.get("config", "")))
        except tomllib.TOMLDecodeError:
            cfg = {}
        domain = cfg.get("domain", {}).get("size")
        is_column = cfg.get("run", {}).get("kind", "column") == "column"
        gate_x = cfg.get("column", {}).get("length") if is_column else None
        ft = f["frames/time"][...]
        semi = f["particles/semi_axes"][...]
        expo = f["particles/exponents"][...]
        if len(ft):
            if times is None:
                want = [t for t in cfg.get("output", {}).get("render_times", []) if t <= ft[-1] + 1e-12]
                times = want or [float(ft[-1])]
            for t in times:
                k = int(np.argmin(np.abs(ft - float(t))))
                fr = f["frames"]
                paths.append(
                    render_velocity_snapshot(
                        out / f"velocity_t{ft[k]:.3f}.png",
                        fr["position"][k],
                        fr["quaternion"][k],
                        semi,
                        expo,
                        fr["velocity"][k],
                        time=float(ft[k]),
                        gate_x=gate_x,
                        domain=domain,
                    )
                )
        s = f["series"]
        if "time" in s and s["time"].shape[0] > 0:
            n = s["time"].shape[0]  # columns may be one sample longer while a run is writing
            data = {k: s[k][:n] for k in s}
            e0 = float(data["potential_energy"][0]) if "potential_energy" in data else 1.0
            paths.append(plot_series(out / "series.png", data, E_p0=e0))
    return paths
