# SPDX-License-Identifier: Apache-2.0
"""Offscreen PNG rendering: velocity snapshots of the particles and time-series plots (Matplotlib).

A velocity snapshot is a PyVista image of the particles (side view, parallel projection, coloured by speed)
pasted into a Matplotlib figure with x and z axes in mm, the floor, the gate while it stands, the case name and
time as title and a speed colour bar in m/s; :func:`render_run` gives every snapshot of one call the same
colour range.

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
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sqwarp.io.vtk import superquadric_mesh

_WINDOW_CLASS = {"egl": "vtkEGLRenderWindow", "osmesa": "vtkOSOpenGLRenderWindow"}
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


class RenderError(ValueError):
    """A render request the run cannot serve, e.g. a snapshot time outside the stored frames."""


class Snapshot(NamedTuple):
    """One velocity snapshot of :func:`render_run`: the time asked for, the stored frame used and its PNG."""

    requested: float | None
    """Time asked for [s] (``times`` or the config's ``output.render_times``); None for the last-frame default."""
    frame: int
    """Index of the stored frame used (the nearest one) in ``/frames``."""
    time: float
    """Time of that frame [s]; the PNG is named and titled by it."""
    path: Path
    """The PNG written."""


class RenderedPaths(list):
    """The paths :func:`render_run` wrote (a plain ``list`` of :class:`~pathlib.Path`, in order), with what was
    used: ``clim``, the speed colour range shared by every snapshot [m/s] (None without snapshots), and
    ``snapshots``, one :class:`Snapshot` per requested time (two times on one frame share one PNG)."""

    def __init__(self, paths=(), *, clim: tuple[float, float] | None = None, snapshots: Sequence[Snapshot] = ()):
        super().__init__(paths)
        self.clim = clim
        self.snapshots = list(snapshots)


def speed_range(velocities: Iterable[np.ndarray]) -> tuple[float, float]:
    """The speed colour range shared by a set of snapshots: ``(0, max speed over all frames)``.

    The maximum (not a percentile) so that no particle of any frame lies outside the colour bar.

    Args:
        velocities: Velocity arrays (N, 3) [m/s], one per frame; non-finite entries are ignored.

    Returns:
        ``(0.0, max |v|)`` [m/s]; ``(0.0, 1.0)`` when every particle rests (or there are none).
    """
    smax = 0.0
    for v in velocities:
        s = np.linalg.norm(np.asarray(v, np.float64).reshape(-1, 3), axis=1)
        s = s[np.isfinite(s)]
        if s.size:
            smax = max(smax, float(s.max()))
    return (0.0, smax if smax > 0.0 else 1.0)


def gate_at(cfg: Mapping[str, Any], time: float) -> tuple[float, float] | None:
    """Where the gate of a column run stands in a frame at ``time``, for drawing.

    Time is counted from gate removal, so every frame of a run has ``time >= 0``:

    - ``time < 0`` (before removal): the closed gate, ``(column.length, 0)``;
    - ``column.gate = "delete"`` (the default): deleted at t = 0, so None for ``time >= 0``;
    - ``column.gate = "lift"``: the gate moving up at ``column.gate_speed``, its lower edge at
      ``gate_speed * time``; None once that edge is at or above the domain top (``domain.size[2]``).

    Args:
        cfg: The run's configuration (the TOML of ``result.h5``'s ``config`` attribute, parsed).
        time: Frame time [s].

    Returns:
        ``(x, z_bottom)`` of the gate [m], or None when no gate is to be drawn (gate gone, a ``tube`` or
        ``particles`` run, or no ``column.length`` in ``cfg``).
    """
    if cfg.get("run", {}).get("kind", "column") != "column":
        return None
    col = cfg.get("column", {})
    if "length" not in col:
        return None
    gx = float(col["length"])
    if time < 0.0:
        return (gx, 0.0)
    if col.get("gate", "delete") != "lift":
        return None
    zb = float(col.get("gate_speed", 1.0)) * float(time)
    size = cfg.get("domain", {}).get("size")
    if size is not None and zb >= float(size[2]):
        return None
    return (gx, zb)


def _frame_window(frame_times: np.ndarray, frame_interval: float | None) -> tuple[float, float, float]:
    """``(lo, hi, interval)``: the times a snapshot may ask for, the stored frames +- half a frame interval.

    The interval is the median spacing of the stored frames; with a single frame ``frame_interval`` (the
    config's ``output.frame_interval``) or 0.
    """
    ft = np.asarray(frame_times, np.float64)
    if len(ft) > 1:
        dt = float(np.median(np.diff(ft)))
    else:
        dt = float(frame_interval) if frame_interval else 0.0
    return float(ft[0]) - 0.5 * dt, float(ft[-1]) + 0.5 * dt, dt


def select_frames(
    frame_times: Sequence[float], times: Sequence[float], *, frame_interval: float | None = None
) -> list[int]:
    """The stored frame (the nearest one) for each requested snapshot time.

    Args:
        frame_times: Stored frame times (T,) [s], increasing.
        times: Requested times [s].
        frame_interval: Frame interval [s] used when only one frame is stored (else the frames' spacing).

    Returns:
        One frame index per requested time.

    Raises:
        RenderError: no frames, or a time that is not finite or lies outside the stored frames by more than half
            a frame interval (``[first - dt/2, last + dt/2]``); the message names the stored range.
    """
    ft = np.asarray(frame_times, np.float64)
    if not len(ft):
        raise RenderError("no frames are stored yet, so there is no snapshot to render")
    lo, hi, dt = _frame_window(ft, frame_interval)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(ft))))
    out = []
    for t in times:
        t = float(t)
        if not (np.isfinite(t) and lo - tol <= t <= hi + tol):
            every = f" every {dt:.3g} s" if len(ft) > 1 else ""
            raise RenderError(
                f"snapshot time {t:g} s is outside the stored frames: {len(ft)} frame(s){every} from "
                f"t = {ft[0]:.3f} s to t = {ft[-1]:.3f} s; a time in [{lo:.3f}, {hi:.3f}] s uses the nearest frame"
            )
        out.append(int(np.argmin(np.abs(ft - t))))
    return out


def _view_region(
    x: np.ndarray, semi_axes: np.ndarray, domain: Sequence[float] | None
) -> tuple[np.ndarray, np.ndarray, float]:
    """``(lo, hi, t_floor)``: the box shown [m] (the domain from the origin, else the particles' bounding box
    down to z = 0) and the drawn floor slab's thickness [m]."""
    n = len(x)
    if domain is None:
        lo = x.min(axis=0) if n else np.zeros(3)
        hi = x.max(axis=0) if n else np.ones(3)
        r = float(np.max(semi_axes)) if n else 0.0
        lo, hi = np.minimum(lo - r, [np.inf, np.inf, 0.0]), hi + r
    else:
        lo, hi = np.zeros(3), np.asarray(domain, np.float64)
    hi = np.maximum(hi, lo + 1e-12)
    return lo, hi, 0.015 * float(hi[2] - lo[2])


def _font_size(window: tuple[int, int]) -> float:
    """Font size [pt at 100 dpi] of the snapshot figure: 12 pt at 1600 x 600 px, 8 pt at least."""
    return float(np.clip(min(window[1] / 50.0, window[0] / 130.0), 8.0, 13.0))


def _snapshot_layout(window: tuple[int, int], aspect: float, fs: float) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Pixel rectangles ``(left, bottom, width, height)`` of the image axes and of the colour bar.

    The axes get the view's aspect ratio (width / height of the shown region, so the particle image is pasted
    1:1, equal scales in x and z), as large as the margins for tick labels, axis titles, title and colour bar
    allow, centred in the free space.
    """
    W, H = int(window[0]), int(window[1])
    em = fs * 100.0 / 72.0  # font size in px at 100 dpi
    left, bottom, top, right = 4.8 * em, 3.6 * em, 2.4 * em, 7.0 * em
    cb_gap, cb_w = 1.0 * em, 1.2 * em
    aw_max, ah_max = W - left - right, H - bottom - top
    if aw_max < 16 or ah_max < 16:
        raise ValueError(f"window {W} x {H} px leaves no room for the plot; use at least about 400 x 200 px")
    if aw_max / ah_max > aspect:
        ah, aw = int(ah_max), max(1, int(round(int(ah_max) * aspect)))
    else:
        aw, ah = int(aw_max), max(1, int(round(int(aw_max) / aspect)))
    x0 = int(round(left + 0.5 * (aw_max - aw)))
    y0 = int(round(bottom + 0.5 * (ah_max - ah)))
    return (x0, y0, aw, ah), (int(round(x0 + aw + cb_gap)), y0, max(4, int(round(cb_w))), ah)


def _render_particles(
    x: np.ndarray,
    q: np.ndarray,
    semi_axes: np.ndarray,
    exponents: np.ndarray,
    speed: np.ndarray,
    *,
    center: tuple[float, float, float],
    height: float,
    size_px: tuple[int, int],
    clim: tuple[float, float],
    cmap: str,
    resolution: int | None,
) -> np.ndarray:
    """PyVista image (height_px, width_px, 3) of the particles, looking along +y with a parallel projection:
    the image spans ``height`` [m] in z around ``center`` and ``height * width_px / height_px`` in x."""
    ensure_offscreen()
    import pyvista as pv

    n = len(x)
    p = pv.Plotter(off_screen=True, window_size=(int(size_px[0]), int(size_px[1])))
    try:
        p.set_background("white")
        res = _auto_resolution(n) if resolution is None else int(resolution)
        pts, tris = superquadric_mesh(semi_axes, exponents, q, x, res)
        mesh = pv.PolyData.from_regular_faces(pts.astype(np.float32), tris)
        mesh.point_data["speed"] = np.repeat(speed.astype(np.float32), len(pts) // n)
        # more ambient, less diffuse light than VTK's default: the shading keeps the shapes legible while the
        # colours stay close to the colour bar's
        p.add_mesh(mesh, scalars="speed", cmap=cmap, clim=clim, show_scalar_bar=False, ambient=0.3, diffuse=0.7)
        depth = float(np.ptp(pts[:, 1])) + height + 1.0
        p.enable_parallel_projection()
        p.camera.focal_point = center
        p.camera.position = (center[0], center[1] - 10.0 * depth, center[2])
        p.camera.up = (0.0, 0.0, 1.0)
        p.camera.parallel_scale = 0.5 * height
        p.reset_camera_clipping_range()
        img = p.screenshot(return_img=True)
    finally:
        p.close()
    return np.asarray(img)[..., :3]


def velocity_figure(
    x: np.ndarray,
    q: np.ndarray,
    semi_axes: np.ndarray,
    exponents: np.ndarray,
    v: np.ndarray,
    *,
    time: float,
    gate_x: float | None = None,
    gate_bottom: float = 0.0,
    domain: Sequence[float] | None = None,
    window: tuple[int, int] = (1600, 600),
    clim: tuple[float, float] | None = None,
    resolution: int | None = None,
    cmap: str = "turbo",
    title: str | None = None,
):
    """The velocity snapshot as a Matplotlib figure (see :func:`render_velocity_snapshot` for the arguments).

    The particles are rendered by PyVista at exactly the pixel size of the image axes and pasted with
    ``imshow(extent=...)`` in mm; floor, gate, grid, ticks, axis titles (``x [mm]``, ``z [mm]``), title and the
    colour bar (``speed [m/s]``) are Matplotlib's.

    Returns:
        A ``matplotlib.figure.Figure`` of ``window`` pixels at 100 dpi (Agg; save it with ``savefig``). Its first
        axes hold the image (limits in mm), the second the colour bar (limits ``clim``).
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle
    from matplotlib.ticker import AutoMinorLocator

    x = np.asarray(x, np.float64).reshape(-1, 3)
    n = len(x)
    semi_axes = np.asarray(semi_axes, np.float64)
    speed = np.linalg.norm(np.asarray(v, np.float64).reshape(-1, 3), axis=1) if n else np.zeros(0)
    if clim is None:
        clim = speed_range([np.asarray(v, np.float64).reshape(-1, 3)])
    clim = (float(clim[0]), float(clim[1]))
    if not clim[1] > clim[0]:
        clim = (clim[0], clim[0] + 1.0)
    lo, hi, t_floor = _view_region(x, semi_axes, domain)
    z0, z1 = float(lo[2]) - t_floor, float(hi[2])
    window = (int(window[0]), int(window[1]))
    fs = _font_size(window)
    (ax_l, ax_b, aw, ah), cb_rect = _snapshot_layout(window, float(hi[0] - lo[0]) / (z1 - z0), fs)
    # the image spans (z1 - z0) in z and, by the pixel counts (equal scales), (z1 - z0) * aw / ah in x, which
    # differs from the region's x span by less than half a pixel: it is pasted over the region exactly
    cx = 0.5 * float(lo[0] + hi[0])
    if n:
        center = (cx, 0.5 * float(lo[1] + hi[1]), 0.5 * (z0 + z1))
        img = _render_particles(
            x,
            q,
            semi_axes,
            exponents,
            speed,
            center=center,
            height=z1 - z0,
            size_px=(aw, ah),
            clim=clim,
            cmap=cmap,
            resolution=resolution,
        )
    else:
        img = np.full((ah, aw, 3), 255, np.uint8)
    mm = 1e3
    extent = (mm * float(lo[0]), mm * float(hi[0]), mm * z0, mm * z1)

    W, H = window
    fig = Figure(figsize=(W / 100.0, H / 100.0), dpi=100, facecolor="white")
    ax = fig.add_axes((ax_l / W, ax_b / H, aw / W, ah / H))
    ax.imshow(img, extent=extent, origin="upper", interpolation="nearest", aspect="auto", zorder=0)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    # floor: a slab below z = 0 over the shown length
    ax.add_patch(
        Rectangle((mm * lo[0], mm * z0), mm * (hi[0] - lo[0]), mm * (0.0 - z0), color="dimgray", lw=0, zorder=2)
    )
    if gate_x is not None and gate_bottom < z1:
        zb = max(float(gate_bottom), 0.0)
        ax.plot([mm * gate_x] * 2, [mm * zb, mm * z1], color="black", lw=3.0, solid_capstyle="butt", zorder=4)
    ax.xaxis.set_minor_locator(AutoMinorLocator())
    ax.yaxis.set_minor_locator(AutoMinorLocator())
    ax.grid(True, which="major", color="0.45", alpha=0.35, lw=0.6)
    ax.tick_params(labelsize=fs, direction="out")
    ax.set_xlabel("x [mm]", fontsize=fs)
    ax.set_ylabel("z [mm]", fontsize=fs)
    head = f"t = {float(time):.3f} s"
    ax.set_title(f"{title}, {head}" if title else head, fontsize=fs * 1.05)
    cax = fig.add_axes((cb_rect[0] / W, cb_rect[1] / H, cb_rect[2] / W, cb_rect[3] / H))
    sm = ScalarMappable(norm=Normalize(*clim), cmap=colormaps[cmap])
    cb = fig.colorbar(sm, cax=cax)
    cb.set_label("speed [m/s]", fontsize=fs)
    cb.ax.tick_params(labelsize=fs)
    return fig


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
    gate_bottom: float = 0.0,
    domain: Sequence[float] | None = None,
    window: tuple[int, int] = (1600, 600),
    clim: tuple[float, float] | None = None,
    resolution: int | None = None,
    cmap: str = "turbo",
    title: str | None = None,
) -> Path:
    """Side view (looking along +y; x to the right, z up; parallel projection, equal scales) of the particles as
    superquadric surfaces coloured by speed, with x and z axes in mm and a speed colour bar, saved as PNG.

    Args:
        png_path: Output PNG.
        x: Centres (N, 3) [m]. q: Quaternions (N, 4), (x, y, z, w). semi_axes: (N, 3) [m]. exponents: (N, 2).
        v: Velocities (N, 3) [m/s].
        time: Frame time shown in the title as ``t = 0.100 s`` [s].
        gate_x: Gate position [m]; drawn as a vertical black line when given (the caller decides whether the
            gate is still there: :func:`render_run` uses :func:`gate_at`).
        gate_bottom: Height of the gate's lower edge [m] (a lifted gate is drawn from there to the top).
        domain: Box extent ``(Lx, Ly, Lz)`` from the origin [m] (the axes' limits and floor); default the
            particles' bounding box.
        window: Image size (width, height) [px].
        clim: Speed colour range [m/s]; default ``(0, max speed)`` of this frame. Pass one range to every
            snapshot that is to be compared (:func:`render_run` does, :func:`speed_range`).
        resolution: Surface mesh resolution; default by particle count (12, 8, 6 above 2000, 8000 particles).
        cmap: Matplotlib colour-map name.
        title: Case name; the title reads ``"<title>, t = 0.100 s"`` (just the time without it).

    Returns:
        The PNG path.
    """
    fig = velocity_figure(
        x,
        q,
        semi_axes,
        exponents,
        v,
        time=time,
        gate_x=gate_x,
        gate_bottom=gate_bottom,
        domain=domain,
        window=window,
        clim=clim,
        resolution=resolution,
        cmap=cmap,
        title=title,
    )
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=100)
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
) -> RenderedPaths:
    """PNGs of a finished or running run: velocity snapshots at ``times`` and the time-series figure.

    All snapshots of one call share one speed colour range, ``(0, max speed)`` over the frames rendered
    (:func:`speed_range`). Each is titled ``"<run.name>, t = <frame time> s"`` and shows the gate only while it
    stands (:func:`gate_at`: never for ``column.gate = "delete"``, whose frames all come after the deletion).

    Args:
        run_dir: Run directory holding ``result.h5``.
        times: Snapshot times [s]; each uses the nearest stored frame and must lie within the stored frames
            +- half a frame interval. Default: the config's ``output.render_times`` that lie within the stored
            frames (later ones are skipped: the run ended or is still running), else the last frame.
        out_dir: Output directory; default ``run_dir/render``.

    Returns:
        Paths written: ``velocity_t<frame time>.png`` per distinct frame (named by the frame used, not the time
        asked for), then ``series.png``. The list also carries ``clim`` and ``snapshots`` (requested time ->
        frame index, frame time, path): :class:`RenderedPaths`.

    Raises:
        FileNotFoundError: no ``result.h5`` in ``run_dir``.
        RenderError: (a ``ValueError``) a requested time outside the stored frames, or times requested of a run
            without frames; the message names the stored range.
    """
    import tomllib

    from sqwarp.io.h5 import open_result

    run_dir = Path(run_dir)
    h5 = run_dir / "result.h5"
    if not h5.exists():
        raise FileNotFoundError(f"{h5} not found")
    out = Path(out_dir) if out_dir is not None else run_dir / "render"
    paths = RenderedPaths()
    with open_result(h5) as f:
        try:
            cfg = tomllib.loads(str(f.attrs.get("config", "")))
        except tomllib.TOMLDecodeError:
            cfg = {}
        domain = cfg.get("domain", {}).get("size")
        name = cfg.get("run", {}).get("name") or None
        frame_interval = cfg.get("output", {}).get("frame_interval")
        ft = f["frames/time"][...]
        requested: list[float | None]
        if len(ft) and times is None:
            lo, _, _ = _frame_window(ft, frame_interval)
            want = [float(t) for t in cfg.get("output", {}).get("render_times", [])]
            requested = [t for t in want if lo <= t <= ft[-1] + 1e-12]
            idx = select_frames(ft, requested, frame_interval=frame_interval) if requested else [len(ft) - 1]
            requested = requested or [None]
        elif times:
            requested = [float(t) for t in times]
            try:
                idx = select_frames(ft, requested, frame_interval=frame_interval)
            except RenderError as exc:
                raise RenderError(f"{h5}: {exc}") from None
        else:
            requested, idx = [], []
        frames = list(dict.fromkeys(idx))  # distinct frames, in the order asked
        if frames:
            semi = f["particles/semi_axes"][...]
            expo = f["particles/exponents"][...]
            fr = f["frames"]
            vel = {k: fr["velocity"][k] for k in frames}
            paths.clim = speed_range(vel.values())
            by_frame: dict[int, Path] = {}
            for k in frames:
                t = float(ft[k])
                gate = gate_at(cfg, t)
                by_frame[k] = render_velocity_snapshot(
                    out / f"velocity_t{t:.3f}.png",
                    fr["position"][k],
                    fr["quaternion"][k],
                    semi,
                    expo,
                    vel[k],
                    time=t,
                    gate_x=None if gate is None else gate[0],
                    gate_bottom=0.0 if gate is None else gate[1],
                    domain=domain,
                    clim=paths.clim,
                    title=name,
                )
                paths.append(by_frame[k])
            paths.snapshots = [Snapshot(r, k, float(ft[k]), by_frame[k]) for r, k in zip(requested, idx)]
        s = f["series"]
        if "time" in s and s["time"].shape[0] > 0:
            n = s["time"].shape[0]  # columns may be one sample longer while a run is writing
            data = {k: s[k][:n] for k in s}
            e0 = float(data["potential_energy"][0]) if "potential_energy" in data else 1.0
            paths.append(plot_series(out / "series.png", data, E_p0=e0))
    return paths
