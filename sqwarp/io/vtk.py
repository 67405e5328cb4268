# SPDX-License-Identifier: Apache-2.0
"""VTK XML output for ParaView, written with NumPy only (no ``vtk`` import).

- :func:`write_vtp`: one PolyData file per frame, a point (and a vertex cell) per particle centre with point
  data ``quaternion`` (4, x y z w), ``semi_axes`` (3) [m], ``exponents`` (2), ``velocity`` (3) [m/s],
  ``speed`` (1) [m/s], ``angular_velocity`` (3) [rad/s] (in ParaView, draw them with a glyph filter);
- :func:`superquadric_mesh` / :func:`write_mesh_vtp`: triangulated superquadric surfaces of all particles in
  one PolyData, with per-vertex ``speed`` and ``particle_id``.
- :func:`write_pvd` and :class:`VtkSeries`: the ``.pvd`` collection that makes the frames a time series.

Binary output is VTK's inline base64 format (``format="binary"``, little endian, UInt64 size header), which
``vtkXMLPolyDataReader`` (ParaView, PyVista) reads; ``binary=False`` writes ASCII. Files are written to a
temporary name and renamed, so a reader never sees a partial file.

Surface parametrisation (signed powers, ``spow(t, e) = sign(t) |t|^e``), matching the implicit surface
``F = ((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n - 1 = 0`` of :mod:`sqwarp.shapes`:

``x = a spow(cos eta, 2/n) spow(cos w, 2/m)``, ``y = b spow(cos eta, 2/n) spow(sin w, 2/m)``,
``z = c spow(sin eta, 2/n)``, ``eta`` in [-pi/2, pi/2] (latitude), ``w`` in [-pi, pi) (longitude).
"""

from __future__ import annotations

import base64
import os
import struct
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

_VTK_TYPES = {
    np.dtype(np.float32): "Float32",
    np.dtype(np.float64): "Float64",
    np.dtype(np.int32): "Int32",
    np.dtype(np.int64): "Int64",
    np.dtype(np.uint8): "UInt8",
}


# ---------------------------------------------------------------------- low-level XML helpers
def _data_array(name: str, a: np.ndarray, ncomp: int, binary: bool) -> str:
    """One ``<DataArray>`` element (inline), binary base64 or ASCII."""
    a = np.ascontiguousarray(a)
    if a.dtype not in _VTK_TYPES:
        a = a.astype(np.float64 if a.dtype.kind == "f" else np.int64)
    le = a.astype(a.dtype.newbyteorder("<"), copy=False)
    if binary:
        raw = le.tobytes()
        # header and data are encoded as one base64 stream: VTK decodes the uncompressed form continuously,
        # and a separately encoded 8-byte header would put '=' padding in the middle
        text = base64.b64encode(struct.pack("<Q", len(raw)) + raw).decode("ascii")
        fmt = "binary"
    else:
        # repr of the float64 value of a float32 round-trips to the same float32
        text = " ".join(map(repr, le.ravel().tolist()))
        fmt = "ascii"
    return (
        f'<DataArray type="{_VTK_TYPES[le.dtype.newbyteorder("=")]}" Name="{name}" '
        f'NumberOfComponents="{ncomp}" format="{fmt}">{text}</DataArray>'
    )


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="ascii")
    os.replace(tmp, path)


def _polydata_xml(
    points: np.ndarray,
    point_data: dict[str, np.ndarray],
    *,
    verts: bool = False,
    triangles: np.ndarray | None = None,
    binary: bool = True,
    scalars: str | None = None,
    vectors: str | None = None,
) -> str:
    n = len(points)
    parts = [
        '<?xml version="1.0"?>',
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">',
        "<PolyData>",
    ]
    nverts = n if verts else 0
    npolys = 0 if triangles is None else len(triangles)
    parts.append(
        f'<Piece NumberOfPoints="{n}" NumberOfVerts="{nverts}" NumberOfLines="0" NumberOfStrips="0" '
        f'NumberOfPolys="{npolys}">'
    )
    attr = "".join(f' {k}="{v}"' for k, v in (("Scalars", scalars), ("Vectors", vectors)) if v is not None)
    parts.append(f"<PointData{attr}>")
    for name, a in point_data.items():
        ncomp = 1 if a.ndim == 1 else a.shape[1]
        parts.append(_data_array(name, a, ncomp, binary))
    parts.append("</PointData>")
    parts.append("<Points>")
    parts.append(_data_array("Points", np.asarray(points).reshape(n, 3), 3, binary))
    parts.append("</Points>")
    if verts:
        ids = np.arange(n, dtype=np.int64)
        parts.append("<Verts>")
        parts.append(_data_array("connectivity", ids, 1, binary))
        parts.append(_data_array("offsets", ids + 1, 1, binary))
        parts.append("</Verts>")
    if triangles is not None:
        parts.append("<Polys>")
        parts.append(_data_array("connectivity", np.asarray(triangles, np.int64).ravel(), 1, binary))
        parts.append(_data_array("offsets", 3 * np.arange(1, npolys + 1, dtype=np.int64), 1, binary))
        parts.append("</Polys>")
    parts += ["</Piece>", "</PolyData>", "</VTKFile>", ""]
    return "\n".join(parts)


def _as_float(a: np.ndarray, shape_tail: tuple[int, ...], name: str, n: int | None) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype not in (np.float32, np.float64):
        a = a.astype(np.float32)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or (n is not None and a.shape[0] != n):
        want = ("N", *shape_tail)
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    return a


# ---------------------------------------------------------------------- particle centres
def write_vtp(
    path: str | os.PathLike,
    x: np.ndarray,
    q: np.ndarray,
    semi_axes: np.ndarray,
    exponents: np.ndarray,
    v: np.ndarray,
    w: np.ndarray,
    *,
    binary: bool = True,
    extra: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write particle centres as VTK XML PolyData: one point and one vertex cell per particle.

    Args:
        path: Output ``.vtp`` file.
        x: Centres (N, 3) [m]. q: Quaternions (N, 4), (x, y, z, w). semi_axes: (N, 3) [m].
        exponents: (N, 2) (m, n). v: Velocities (N, 3) [m/s]. w: Angular velocities (N, 3) [rad/s], world.
            float32 or float64 (kept); other dtypes are written as float32.
        binary: Inline base64 binary (default) or ASCII.
        extra: Further point-data arrays, (N,) or (N, k).

    Returns:
        The path written.

    Raises:
        ValueError: an array has the wrong shape.
    """
    x = _as_float(x, (3,), "x", None)
    n = len(x)
    v = _as_float(v, (3,), "v", n)
    data = {
        "quaternion": _as_float(q, (4,), "q", n),
        "semi_axes": _as_float(semi_axes, (3,), "semi_axes", n),
        "exponents": _as_float(exponents, (2,), "exponents", n),
        "velocity": v,
        "speed": np.linalg.norm(v, axis=1).astype(v.dtype),
        "angular_velocity": _as_float(w, (3,), "w", n),
    }
    for k, a in (extra or {}).items():
        a = np.asarray(a)
        if a.shape[0] != n or a.ndim not in (1, 2):
            raise ValueError(f"extra[{k!r}] must have shape (N,) or (N, k), got {a.shape}")
        data[k] = a
    xml = _polydata_xml(x, data, verts=True, binary=binary, scalars="speed", vectors="velocity")
    path = Path(path)
    _atomic_write_text(path, xml)
    return path


def write_pvd(path: str | os.PathLike, entries: Iterable[tuple[float, str]]) -> Path:
    """Write a ParaView collection (``.pvd``) listing time steps.

    Args:
        path: Output ``.pvd`` file.
        entries: ``(time [s], file path relative to the .pvd's directory)`` pairs.

    Returns:
        The path written.
    """
    lines = [
        '<?xml version="1.0"?>',
        '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
        "<Collection>",
    ]
    for t, rel in entries:
        rel = str(rel).replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")
        lines.append(f'<DataSet timestep="{float(t)!r}" group="" part="0" file="{rel}"/>')
    lines += ["</Collection>", "</VTKFile>", ""]
    path = Path(path)
    _atomic_write_text(path, "\n".join(lines))
    return path


def read_pvd(path: str | os.PathLike) -> list[tuple[float, str]]:
    """The ``(time, relative file)`` entries of a ``.pvd`` written by :func:`write_pvd`."""
    root = ET.parse(path).getroot()
    return [(float(d.get("timestep")), d.get("file")) for d in root.iter("DataSet")]


# ---------------------------------------------------------------------- superquadric surfaces
def _spow(t: np.ndarray, e: np.ndarray) -> np.ndarray:
    return np.sign(t) * np.abs(t) ** e


def _rotation_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of unit quaternions (N, 4), (x, y, z, w), body-to-world."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _template_triangles(nu: int, nv: int) -> np.ndarray:
    """Triangles (2 nv (nu - 1), 3) of the latitude-longitude grid: south pole 0, rings, north pole last.

    Counter-clockwise seen from outside (outward normals, checked in tests by the signed volume).
    """
    rings = nu - 1
    j = np.arange(nv)
    jn = (j + 1) % nv
    south = np.stack([np.zeros(nv, np.int64), 1 + jn, 1 + j], -1)
    top = 1 + (rings - 1) * nv
    north_id = 1 + rings * nv
    north = np.stack([np.full(nv, north_id, np.int64), top + j, top + jn], -1)
    r = np.arange(rings - 1)[:, None]
    a = 1 + r * nv + j
    b = 1 + r * nv + jn
    c = b + nv
    d = a + nv
    quads = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=1).reshape(-1, 3)
    return np.concatenate([south, quads, north]).astype(np.int64)


def superquadric_mesh(
    semi_axes: np.ndarray,
    exponents: np.ndarray,
    q: np.ndarray | None = None,
    x: np.ndarray | None = None,
    resolution: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed triangle meshes of superquadric surfaces (signed-power parametrisation, module docstring).

    Each particle gets ``2 + (resolution - 1) 2 resolution`` vertices (a single vertex at each pole, so the
    mesh is closed and has no degenerate triangles) and ``4 resolution (resolution - 1)`` triangles.

    Args:
        semi_axes: (N, 3) or (3,) [m].
        exponents: (N, 2) or (2,), (m, n).
        q: Quaternions (N, 4) or (4,), (x, y, z, w), body-to-world; default identity.
        x: Centres (N, 3) or (3,) [m]; default the origin.
        resolution: Latitude intervals pole to pole (>= 3); longitude uses twice as many.

    Returns:
        ``(points, triangles)``: float64 (N P, 3) world coordinates [m], int64 (N T, 3) vertex indices; the
        vertices of particle ``i`` are rows ``i P`` to ``(i + 1) P - 1``.

    Raises:
        ValueError: ``resolution < 3`` or inconsistent shapes.
    """
    if int(resolution) < 3:
        raise ValueError(f"resolution must be >= 3, got {resolution}")
    nu, nv = int(resolution), 2 * int(resolution)
    abc = np.atleast_2d(np.asarray(semi_axes, np.float64))
    mn = np.atleast_2d(np.asarray(exponents, np.float64))
    n = len(abc)
    if abc.shape != (n, 3) or mn.shape != (n, 2):
        raise ValueError(f"semi_axes must be (N, 3) and exponents (N, 2), got {abc.shape}, {mn.shape}")
    e1 = (2.0 / mn[:, 1])[:, None]  # latitude exponent 2/n
    e2 = (2.0 / mn[:, 0])[:, None]  # longitude exponent 2/m
    eta = -0.5 * np.pi + np.pi * np.arange(1, nu) / nu
    om = -np.pi + 2.0 * np.pi * np.arange(nv) / nv
    ce, se = _spow(np.cos(eta)[None], e1), _spow(np.sin(eta)[None], e1)  # (N, nu-1)
    co, so = _spow(np.cos(om)[None], e2), _spow(np.sin(om)[None], e2)  # (N, nv)
    P = 2 + (nu - 1) * nv
    body = np.empty((n, P, 3))  # filled in place: first-touch allocation dominates for ~10^4 particles
    body[:, 0] = 0.0
    body[:, -1] = 0.0
    body[:, 0, 2], body[:, -1, 2] = -abc[:, 2], abc[:, 2]
    ring = body[:, 1:-1].reshape(n, nu - 1, nv, 3)  # a view (splitting one axis)
    ring[..., 0] = abc[:, 0, None, None] * ce[:, :, None] * co[:, None, :]
    ring[..., 1] = abc[:, 1, None, None] * ce[:, :, None] * so[:, None, :]
    ring[..., 2] = abc[:, 2, None, None] * se[:, :, None]
    if q is not None:
        R = _rotation_matrices(np.atleast_2d(q))
        if len(R) != n:
            raise ValueError(f"q must have N = {n} rows, got {len(R)}")
        body = body @ R.transpose(0, 2, 1)  # row vectors: p_world^T = p_body^T R^T (batched matmul is fast)
    if x is not None:
        xc = np.atleast_2d(np.asarray(x, np.float64))
        if xc.shape != (n, 3):
            raise ValueError(f"x must be (N, 3), got {xc.shape}")
        body += xc[:, None, :]
    tri = _template_triangles(nu, nv)
    tris = (tri[None] + (P * np.arange(n, dtype=np.int64))[:, None, None]).reshape(-1, 3)
    return body.reshape(-1, 3), tris


def write_mesh_vtp(
    path: str | os.PathLike,
    x: np.ndarray,
    q: np.ndarray,
    semi_axes: np.ndarray,
    exponents: np.ndarray,
    v: np.ndarray | None = None,
    *,
    resolution: int = 8,
    binary: bool = True,
) -> Path:
    """Write all particles' superquadric surface meshes as one PolyData (triangles).

    Point data: ``speed`` [m/s] (float32, the particle's speed at each of its vertices; zeros if ``v`` is
    None) and ``particle_id`` (int32).

    Args:
        path: Output ``.vtp`` file.
        x: (N, 3) [m]. q: (N, 4) (x, y, z, w). semi_axes: (N, 3) [m]. exponents: (N, 2). v: (N, 3) [m/s].
        resolution: Passed to :func:`superquadric_mesh`.
        binary: Inline base64 binary (default) or ASCII.

    Returns:
        The path written.
    """
    pts, tris = superquadric_mesh(semi_axes, exponents, q, x, resolution)
    n = len(np.atleast_2d(semi_axes))
    per = len(pts) // max(n, 1)
    speed = np.zeros(n, np.float32) if v is None else np.linalg.norm(np.asarray(v, np.float64), axis=1)
    data = {
        "speed": np.repeat(speed.astype(np.float32), per),
        "particle_id": np.repeat(np.arange(n, dtype=np.int32), per),
    }
    xml = _polydata_xml(pts.astype(np.float32), data, triangles=tris, binary=binary, scalars="speed")
    path = Path(path)
    _atomic_write_text(path, xml)
    return path


# ---------------------------------------------------------------------- time series of frames
class VtkSeries:
    """Writes ``particles_NNNNNN.vtp`` frames (and optionally ``mesh_NNNNNN.vtp``) into a directory and
    rewrites ``particles.pvd`` (``mesh.pvd``) after each frame, so ParaView can open a running run.

    Args:
        directory: The run's ``vtk/`` directory (created).
        resume: Keep the frames listed in an existing ``particles.pvd`` (call :meth:`truncate_after` with the
            checkpoint time next); otherwise start from frame 0.
        meshes: Default for :meth:`write`'s ``meshes``.
        mesh_resolution: Surface mesh resolution (see :func:`superquadric_mesh`).
        binary: Inline base64 binary (default) or ASCII.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        resume: bool = False,
        meshes: bool = False,
        mesh_resolution: int = 8,
        binary: bool = True,
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.meshes = bool(meshes)
        self.mesh_resolution = int(mesh_resolution)
        self.binary = bool(binary)
        self.entries: list[tuple[float, str]] = []
        self.mesh_entries: list[tuple[float, str]] = []
        if resume:
            if self.pvd_path.exists():
                self.entries = read_pvd(self.pvd_path)
            if self.mesh_pvd_path.exists():
                self.mesh_entries = read_pvd(self.mesh_pvd_path)

    @property
    def pvd_path(self) -> Path:
        """``<directory>/particles.pvd``."""
        return self.directory / "particles.pvd"

    @property
    def mesh_pvd_path(self) -> Path:
        """``<directory>/mesh.pvd``."""
        return self.directory / "mesh.pvd"

    def write(
        self,
        time: float,
        x: np.ndarray,
        q: np.ndarray,
        semi_axes: np.ndarray,
        exponents: np.ndarray,
        v: np.ndarray,
        w: np.ndarray,
        *,
        meshes: bool | None = None,
    ) -> Path:
        """Write the next frame and rewrite the ``.pvd`` file(s).

        Args:
            time: Simulation time [s]. Arrays as in :func:`write_vtp`.
            meshes: Also write the surface meshes (default: the constructor's ``meshes``).

        Returns:
            The path of the particle ``.vtp`` written.
        """
        k = len(self.entries)
        name = f"particles_{k:06d}.vtp"
        path = write_vtp(self.directory / name, x, q, semi_axes, exponents, v, w, binary=self.binary)
        self.entries.append((float(time), name))
        write_pvd(self.pvd_path, self.entries)
        if self.meshes if meshes is None else meshes:
            mname = f"mesh_{len(self.mesh_entries):06d}.vtp"
            write_mesh_vtp(
                self.directory / mname, x, q, semi_axes, exponents, v,
                resolution=self.mesh_resolution, binary=self.binary,
            )  # fmt: skip
            self.mesh_entries.append((float(time), mname))
            write_pvd(self.mesh_pvd_path, self.mesh_entries)
        return path

    write_frame = write

    def truncate_after(self, time: float, *, atol: float = 0.0) -> None:
        """Forget (and delete) frames with time > ``time + atol``; the next :meth:`write` follows them."""
        limit = float(time) + float(atol)
        for entries, pvd in ((self.entries, self.pvd_path), (self.mesh_entries, self.mesh_pvd_path)):
            keep = [e for e in entries if e[0] <= limit]
            for t, rel in entries:
                if t > limit:
                    (self.directory / rel).unlink(missing_ok=True)
            entries[:] = keep
            if pvd.exists() or keep:
                write_pvd(pvd, keep)

    def __len__(self) -> int:
        return len(self.entries)


def frame_paths(directory: str | os.PathLike) -> Sequence[tuple[float, Path]]:
    """``(time, absolute path)`` of the frames listed in ``<directory>/particles.pvd``."""
    d = Path(directory)
    return [(t, d / rel) for t, rel in read_pvd(d / "particles.pvd")]
