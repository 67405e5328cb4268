# SPDX-License-Identifier: Apache-2.0
"""Tests of the velocity snapshots (``sqwarp.render``): one colour scale per render call, no gate after its
removal, snapshot times checked against the stored frames, and mm axes with ticks. The runs are synthetic
``result.h5`` files written with :class:`sqwarp.io.h5.ResultWriter` (no simulation)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from sqwarp.io.h5 import REQUIRED_SERIES, ResultWriter
from sqwarp.render import RenderError, gate_at, select_frames, speed_range

DOMAIN = (0.2, 0.02, 0.1)
GATE_X = 0.07  # between the 50 and 100 mm grid lines
N = 12


def _config(gate: str = "delete", gate_speed: float = 1.0, kind: str = "column", name: str = "case_A1") -> str:
    return (
        f'[run]\nname = "{name}"\nkind = "{kind}"\n'
        f"[domain]\nsize = [{DOMAIN[0]}, {DOMAIN[1]}, {DOMAIN[2]}]\n"
        f'[column]\nlength = {GATE_X}\ngate = "{gate}"\ngate_speed = {gate_speed}\n'
        "[output]\nframe_interval = 0.1\nrender_times = [0.1]\n"
    )


def _cfg(**kw) -> dict:
    return tomllib.loads(_config(**kw))


def _positions() -> np.ndarray:
    """Two rows of 6 mm spheres on the floor, centres at x = 5..55 mm: nothing above z = 20 mm."""
    i = np.arange(N)
    return np.column_stack([0.005 + 0.01 * (i // 2), np.full(N, 0.01), 0.003 + 0.0065 * (i % 2)])


def _write_run(path, speeds, *, config: str, dt: float = 0.1) -> None:
    """result.h5 with one frame per entry of ``speeds`` at t = 0, dt, 2 dt, ..., every particle of frame k moving
    along x at a speed rising linearly from 0 to ``speeds[k]``."""
    parts = {
        "semi_axes": np.full((N, 3), 3e-3),
        "exponents": np.full((N, 2), 2.0),
        "mass": np.full(N, 1e-4),
        "inertia": np.full((N, 3), 1e-10),
    }
    attrs = {"sqwarp_version": "0", "warp_version": "0", "device": "cpu", "config": config}
    q = np.tile([0.0, 0.0, 0.0, 1.0], (N, 1))
    with ResultWriter(path / "result.h5", particles=parts, attrs=attrs) as w:
        for k, s in enumerate(speeds):
            v = np.zeros((N, 3))
            v[:, 0] = np.linspace(0.0, s, N)
            w.append_frame(dt * k, _positions(), q, v, np.zeros((N, 3)))
            w.append_series({**{n: 0.0 for n in REQUIRED_SERIES}, "time": dt * k, "potential_energy": 1.0})


def _png(path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


def _render_run(run_dir, times):
    """render_run with ``times``: the returned list holds one PNG per distinct frame plus series.png."""
    from sqwarp.render import render_run

    paths = render_run(run_dir, times=times)
    assert paths[-1].name == "series.png" and all(p.exists() for p in paths)
    return paths


def _pixel_box(window=(1600, 600)):
    """Pixel rectangles (left, bottom, width, height) of the image axes and the colour bar of a DOMAIN snapshot."""
    from sqwarp.render import _font_size, _snapshot_layout

    t_floor = 0.015 * DOMAIN[2]
    return _snapshot_layout(window, DOMAIN[0] / (DOMAIN[2] + t_floor), _font_size(window))


# ------------------------------------------------------------------------------------------------------------
# shared colour scale


def test_speed_range_is_max_over_frames():
    """Reference: NumPy's max of |v| over all frames together (the colour range must cover every particle of
    every frame); the same float64 norms, so equal to 1e-12 relative. Non-finite speeds are left out, and
    frames at rest give (0, 1) instead of an empty range."""
    rng = np.random.default_rng(5)
    frames = [rng.normal(scale=s, size=(50, 3)) for s in (0.01, 3.0, 0.2)]
    ref = max(float(np.max(np.linalg.norm(v, axis=1))) for v in frames)
    lo, hi = speed_range(frames)
    assert lo == 0.0 and hi == pytest.approx(ref, rel=1e-12)
    frames[0][3] = np.nan
    assert speed_range(frames)[1] == pytest.approx(ref, rel=1e-12)
    assert speed_range([np.zeros((4, 3))]) == (0.0, 1.0)
    assert speed_range([]) == (0.0, 1.0)


def test_render_run_shares_colour_scale(tmp_path):
    """Reference: the frames' top speeds 0.05 and 2.0 m/s. render_run must use (0, 2.0) for both snapshots
    (``clim``, equal to the float32 speed to 1e-6 relative) and draw the same colour bar: the PNGs' colour-bar
    strips (bar, tick labels, title) are identical pixel for pixel (same Agg drawing of the same range). A
    per-frame range (``clim=None``, the old behaviour) gives different strips, so the comparison can fail."""
    pytest.importorskip("pyvista")
    pytest.importorskip("matplotlib")
    from sqwarp.render import render_velocity_snapshot

    _write_run(tmp_path, [0.05, 2.0], config=_config())
    paths = _render_run(tmp_path, [0.0, 0.1])
    assert paths.clim[0] == 0.0 and paths.clim[1] == pytest.approx(2.0, rel=1e-6)
    (ax_l, ax_b, aw, ah), (cb_l, *_) = _pixel_box()
    rows = slice(600 - (ax_b + ah), 600 - ax_b)
    strip = [_png(p)[rows, cb_l:] for p in paths[:2]]
    assert np.array_equal(strip[0], strip[1])
    # the negative control: each frame scaled to its own maximum
    x = _positions()
    semi, expo, q = np.full((N, 3), 3e-3), np.full((N, 2), 2.0), np.tile([0.0, 0.0, 0.0, 1.0], (N, 1))
    own = []
    for k, s in enumerate((0.05, 2.0)):
        v = np.zeros((N, 3))
        v[:, 0] = np.linspace(0.0, s, N)
        p = render_velocity_snapshot(tmp_path / f"own{k}.png", x, q, semi, expo, v, time=0.1 * k, domain=DOMAIN)
        own.append(_png(p)[rows, cb_l:])
    assert not np.array_equal(own[0], own[1])


# ------------------------------------------------------------------------------------------------------------
# gate


def test_gate_at():
    """Reference: the runner's gate removal (sqwarp/runner.py): ``gate = "delete"`` deactivates the gate at
    t = 0 (frame times count from then), ``"lift"`` moves it up at gate_speed from t = 0 with its lower edge at
    its point's height (scene/column.py), so at t its edge is at gate_speed * t (exact: one product); tube and
    particles runs have no gate."""
    assert gate_at(_cfg(), 0.0) is None
    assert gate_at(_cfg(), 0.25) is None
    assert gate_at(_cfg(), -0.01) == (GATE_X, 0.0)
    lift = _cfg(gate="lift", gate_speed=0.2)
    assert gate_at(lift, 0.0) == (GATE_X, 0.0)
    assert gate_at(lift, 0.25) == (GATE_X, 0.2 * 0.25)
    assert gate_at(lift, 0.5) is None  # lower edge at 0.1 m = the domain top
    assert gate_at(_cfg(kind="tube"), -1.0) is None
    assert gate_at(_cfg(kind="particles"), 0.1) is None
    assert gate_at({}, 0.1) is None


def test_no_gate_line_after_deletion(tmp_path):
    """Reference: the gate's pixel column (x = 70 mm mapped through the axes' pixel box, +-3 px for the 3 pt
    line and rounding) above the particles (z in 30..95 mm; the particles end at 12 mm) holds only background
    and grid: no near-black pixel (max channel < 60; white is 255, the grid ~205). With ``gate = "lift"``
    (0.1 m/s, edge at 10 mm at t = 0.1 s) the same pixels hold the gate: > 100 near-black ones (a ~4 px line
    over ~270 px)."""
    pytest.importorskip("pyvista")
    pytest.importorskip("matplotlib")
    (ax_l, ax_b, aw, ah), _ = _pixel_box()
    z0, z1 = -0.015 * DOMAIN[2], DOMAIN[2]
    col = ax_l + GATE_X / DOMAIN[0] * aw
    row = lambda z: 600 - (ax_b + (z - z0) / (z1 - z0) * ah)  # noqa: E731
    window = (slice(int(row(0.095)), int(row(0.03))), slice(int(col) - 3, int(col) + 4))
    dark = {}
    for gate in ("delete", "lift"):
        run_dir = tmp_path / gate
        run_dir.mkdir()
        _write_run(run_dir, [0.5, 0.5], config=_config(gate=gate, gate_speed=0.1))
        paths = _render_run(run_dir, [0.1])
        dark[gate] = int(np.sum(_png(paths[0])[window].max(axis=2) < 60))
    assert dark["delete"] == 0
    assert dark["lift"] > 100


# ------------------------------------------------------------------------------------------------------------
# snapshot times


def test_select_frames():
    """Reference: nearest stored frame, accepted within [first - dt/2, last + dt/2] (frames every dt = 0.1 s;
    1e-9 s slack for the float times); outside it a RenderError (a ValueError) naming the stored range."""
    ft = [0.0, 0.1, 0.2]
    assert select_frames(ft, [0.12, 0.0, 0.24, -0.04, 0.2]) == [1, 0, 2, 0, 2]
    for t in (0.26, -0.06, float("nan")):
        with pytest.raises(RenderError, match=r"t = 0\.000 s to t = 0\.200 s"):
            select_frames(ft, [t])
    assert select_frames([0.3], [0.32], frame_interval=0.1) == [0]  # one frame: the config's interval
    with pytest.raises(RenderError, match="no frames"):
        select_frames([], [0.1])
    assert issubclass(RenderError, ValueError)


def test_render_times_named_by_frame_and_checked(tmp_path):
    """Reference: the stored frames 0, 0.1, 0.2 s. ``times = [0.12]`` renders frame 1 and names the file by its
    time (velocity_t0.100.png), recorded in ``snapshots``; 0.31 s (past 0.2 + 0.05) is rejected before anything
    is written, the message naming result.h5 and the stored range."""
    pytest.importorskip("pyvista")
    pytest.importorskip("matplotlib")
    from sqwarp.render import Snapshot, render_run

    _write_run(tmp_path, [0.1, 0.2, 0.3], config=_config())
    paths = _render_run(tmp_path, [0.12])
    assert [p.name for p in paths] == ["velocity_t0.100.png", "series.png"]
    assert paths.snapshots == [Snapshot(0.12, 1, 0.1, paths[0])]
    with pytest.raises(RenderError, match=r"result\.h5.*0\.31 s.*t = 0\.000 s to t = 0\.200 s"):
        render_run(tmp_path, times=[0.31], out_dir=tmp_path / "rejected")
    assert not (tmp_path / "rejected").exists()


# ------------------------------------------------------------------------------------------------------------
# axes


def test_snapshot_figure_has_mm_axes():
    """Reference: the domain (200 x 100 mm) and the figure's pixel size. The image axes must span x 0..200 mm
    and z -1.5..100 mm (the floor slab 1.5 % of the height below 0), with the titles "x [mm]", "z [mm]",
    numeric tick labels including 0 and 100, the case name and time as title, and the colour bar (0, clim) titled
    "speed [m/s]". Every label must lie inside the 1600 x 600 px figure (not clipped), and the particle image
    must be pasted 1:1: its pixel count equals the axes' (within 1 px, the rounding of the axes' position),
    so x and z have one scale (mm per px equal to 1 px in the axes height)."""
    pytest.importorskip("pyvista")
    pytest.importorskip("matplotlib")
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from sqwarp.render import velocity_figure

    x = _positions()
    v = np.zeros((N, 3))
    v[:, 0] = 0.3
    fig = velocity_figure(
        x,
        np.tile([0.0, 0.0, 0.0, 1.0], (N, 1)),
        np.full((N, 3), 3e-3),
        np.full((N, 2), 2.0),
        v,
        time=0.25,
        domain=DOMAIN,
        clim=(0.0, 0.8),
        title="short_A1_B2",
    )
    assert tuple(fig.get_size_inches() * fig.dpi) == (1600, 600)
    ax, cax = fig.axes
    assert ax.get_xlim() == pytest.approx((0.0, 200.0), abs=1e-9)
    assert ax.get_ylim() == pytest.approx((-1.5, 100.0), abs=1e-9)
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [mm]", "z [mm]")
    assert ax.get_title() == "short_A1_B2, t = 0.250 s"
    assert cax.get_ylim() == pytest.approx((0.0, 0.8))
    assert cax.get_ylabel() == "speed [m/s]"
    canvas = FigureCanvasAgg(fig)  # the Agg canvas savefig uses for PNG
    canvas.draw()
    renderer = canvas.get_renderer()

    def shown(axis, lim):  # the tick labels drawn: the locator also returns ticks outside the limits
        return [t for loc, t in zip(axis.get_majorticklocs(), axis.get_ticklabels()) if lim[0] <= loc <= lim[1]]

    xt, zt, ct = shown(ax.xaxis, ax.get_xlim()), shown(ax.yaxis, ax.get_ylim()), shown(cax.yaxis, cax.get_ylim())
    name = lambda ts: [t.get_text().replace("\N{MINUS SIGN}", "-") for t in ts]  # noqa: E731
    assert {"0", "100", "200"} <= set(name(xt)) and {"0", "100"} <= set(name(zt)) and "0.8" in name(ct)
    for t in [*xt, *zt, *ct, ax.xaxis.label, ax.yaxis.label, cax.yaxis.label, ax.title]:
        bb = t.get_window_extent(renderer)
        assert bb.x0 >= 0 and bb.y0 >= 0 and bb.x1 <= 1600 and bb.y1 <= 600, t.get_text()
    box = ax.get_window_extent(renderer)
    rows, cols = ax.images[0].get_array().shape[:2]
    assert abs(cols - box.width) <= 1 and abs(rows - box.height) <= 1
    assert 200.0 / cols == pytest.approx(101.5 / rows, rel=1.0 / rows)
