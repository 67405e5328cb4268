# SPDX-License-Identifier: Apache-2.0
"""VTK XML output for ParaView, written with NumPy only (no ``vtk`` import).

- :func:`write_vtp`: one PolyData file per frame, a point (and a vertex cell) per particle centre with point
  data ``id`` (int32 particle index), ``quaternion`` (4, x y z w), ``semi_axes`` (3) [m], ``exponents`` (2,
  m n), ``velocity`` (3) [m/s], ``speed`` (1) [m/s], ``angular_velocity`` (3) [rad/s], ``shape_tensor`` (9)
  [m] (:func:`shape_tensor`, symmetric ``R diag(a, b, c) R^T``), ``glyph_tensor`` (9) [m] (:func:`glyph_tensor`,
  the active tensors: ParaView's Tensor Glyph with the Superquadric source draws the true shapes from it,
  ``docs/paraview.md``), ``roundness`` (2: ``ThetaRoundness = 2/m``, ``PhiRoundness = 2/n`` of that source),
  and, where the runner passes them, ``force`` (3) [N] and ``torque`` (3) [N m] (net contact + wall load);
- :func:`superquadric_mesh` / :func:`write_mesh_vtp`: triangulated superquadric surfaces of all particles in
  one PolyData, with per-vertex ``speed`` and ``particle_id``;
- :func:`write_walls_vtp`: the walls (box planes cut to the domain, the gate above its lower edge, the tube);
- :func:`write_contacts_vtp`: the contact network, a line per touching pair with its ``normal_force`` [N];
- :func:`write_pvd` and :class:`VtkSeries`: the ``.pvd`` collections that make the frames time series.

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

from sqwarp.quat import rotation_matrices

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
    tensors: str | None = None,
    lines: np.ndarray | None = None,
    polys: tuple[np.ndarray, np.ndarray] | None = None,
    cell_data: dict[str, np.ndarray] | None = None,
) -> str:
    """A whole PolyData file as text.

    Args:
        points: (P, 3). point_data: ``{name: (P,) or (P, k)}``.
        verts: one vertex cell per point. triangles: (T, 3) vertex indices. lines: (L, 2) vertex indices.
        polys: ``(connectivity, offsets)`` of polygons of any size (VTK's layout; not with ``triangles``).
        cell_data: ``{name: (C,) or (C, k)}`` in VTK's cell order (verts, lines, polys).
        scalars, vectors, tensors: names of the active point-data attributes.
    """
    n = len(points)
    parts = [
        '<?xml version="1.0"?>',
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">',
        "<PolyData>",
    ]
    if triangles is not None:
        tri = np.asarray(triangles, np.int64)
        polys = (tri.ravel(), 3 * np.arange(1, len(tri) + 1, dtype=np.int64))
    nverts = n if verts else 0
    nlines = 0 if lines is None else len(lines)
    npolys = 0 if polys is None else len(polys[1])
    parts.append(
        f'<Piece NumberOfPoints="{n}" NumberOfVerts="{nverts}" NumberOfLines="{nlines}" NumberOfStrips="0" '
        f'NumberOfPolys="{npolys}">'
    )
    active = (("Scalars", scalars), ("Vectors", vectors), ("Tensors", tensors))
    attr = "".join(f' {k}="{v}"' for k, v in active if v is not None)
    parts.append(f"<PointData{attr}>")
    for name, a in point_data.items():
        ncomp = 1 if a.ndim == 1 else a.shape[1]
        parts.append(_data_array(name, a, ncomp, binary))
    parts.append("</PointData>")
    if cell_data:
        parts.append("<CellData>")
        for name, a in cell_data.items():
            parts.append(_data_array(name, a, 1 if a.ndim == 1 else a.shape[1], binary))
        parts.append("</CellData>")
    parts.append("<Points>")
    parts.append(_data_array("Points", np.asarray(points).reshape(n, 3), 3, binary))
    parts.append("</Points>")
    if verts:
        ids = np.arange(n, dtype=np.int64)
        parts.append("<Verts>")
        parts.append(_data_array("connectivity", ids, 1, binary))
        parts.append(_data_array("offsets", ids + 1, 1, binary))
        parts.append("</Verts>")
    if lines is not None:
        parts.append("<Lines>")
        parts.append(_data_array("connectivity", np.asarray(lines, np.int64).ravel(), 1, binary))
        parts.append(_data_array("offsets", 2 * np.arange(1, nlines + 1, dtype=np.int64), 1, binary))
        parts.append("</Lines>")
    if polys is not None:
        parts.append("<Polys>")
        parts.append(_data_array("connectivity", np.asarray(polys[0], np.int64), 1, binary))
        parts.append(_data_array("offsets", np.asarray(polys[1], np.int64), 1, binary))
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
    force: np.ndarray | None = None,
    torque: np.ndarray | None = None,
) -> Path:
    """Write particle centres as VTK XML PolyData: one point and one vertex cell per particle.

    Point data (module docstring): ``id``, ``quaternion``, ``semi_axes``, ``exponents``, ``velocity``, ``speed``,
    ``angular_velocity``, ``shape_tensor``, ``glyph_tensor``, ``roundness``, and ``force``/``torque`` if given.

    Args:
        path: Output ``.vtp`` file.
        x: Centres (N, 3) [m]. q: Quaternions (N, 4), (x, y, z, w). semi_axes: (N, 3) [m].
        exponents: (N, 2) (m, n). v: Velocities (N, 3) [m/s]. w: Angular velocities (N, 3) [rad/s], world.
            float32 or float64 (kept); other dtypes are written as float32.
        binary: Inline base64 binary (default) or ASCII.
        extra: Further point-data arrays, (N,) or (N, k).
        force: Net contact + wall force on each particle (N, 3) [N], world frame (no gravity).
        torque: Net contact + wall torque about each centre (N, 3) [N m], world frame.

    Returns:
        The path written.

    Raises:
        ValueError: an array has the wrong shape.
    """
    x = _as_float(x, (3,), "x", None)
    n = len(x)
    v = _as_float(v, (3,), "v", n)
    q = _as_float(q, (4,), "q", n)
    abc = _as_float(semi_axes, (3,), "semi_axes", n)
    mn = _as_float(exponents, (2,), "exponents", n)
    data = {
        "id": np.arange(n, dtype=np.int32),
        "quaternion": q,
        "semi_axes": abc,
        "exponents": mn,
        "velocity": v,
        "speed": np.linalg.norm(v, axis=1).astype(v.dtype),
        "angular_velocity": _as_float(w, (3,), "w", n),
        "shape_tensor": shape_tensor(q, abc).astype(abc.dtype),
        "glyph_tensor": glyph_tensor(q, abc).astype(abc.dtype),
        "roundness": (2.0 / mn.astype(np.float64)).astype(mn.dtype),
    }
    for k, a in (("force", force), ("torque", torque)):
        if a is not None:
            data[k] = _as_float(a, (3,), k, n)
    for k, a in (extra or {}).items():
        a = np.asarray(a)
        if a.shape[0] != n or a.ndim not in (1, 2):
            raise ValueError(f"extra[{k!r}] must have shape (N,) or (N, k), got {a.shape}")
        data[k] = a
    xml = _polydata_xml(x, data, verts=True, binary=binary, scalars="speed", vectors="velocity", tensors="glyph_tensor")
    path = Path(path)
    _atomic_write_text(path, xml)
    return path


def shape_tensor(q: np.ndarray, semi_axes: np.ndarray) -> np.ndarray:
    """The symmetric shape tensors ``S = R diag(a, b, c) R^T`` (R body-to-world from ``q``).

    Its eigenvalues are the semi-axes and its eigenvectors the body axes (defined only up to sign, and only up
    to rotations within an eigenspace: a body with ``a = b = c``, a superball, has ``S = a I`` whatever its
    orientation, so use :func:`glyph_tensor` to draw it).

    Args:
        q: Quaternions (N, 4), (x, y, z, w). semi_axes: (N, 3) [m].

    Returns:
        float64 (N, 9) [m], row-major (xx, xy, xz, yx, ...; symmetric, so also VTK's order).
    """
    R = rotation_matrices(np.atleast_2d(q))
    abc = np.atleast_2d(np.asarray(semi_axes, np.float64))
    return np.einsum("nik,nk,njk->nij", R, abc, R).reshape(-1, 9)


def glyph_tensor(q: np.ndarray, semi_axes: np.ndarray) -> np.ndarray:
    """Tensors for VTK's ``vtkTensorGlyph`` (ParaView's Tensor Glyph) with ``ExtractEigenvalues`` off and a
    ``vtkSuperquadricSource`` glyph (Size 1, not toroidal, its default symmetry axis y): the glyph's x, y and z
    axes are mapped to the body's ``a x_body``, ``c z_body`` and ``-b y_body`` (a proper rotation), so the
    glyph's symmetry axis (``PhiRoundness`` = 2/n) is the body's z axis and ``ThetaRoundness`` = 2/m belongs to
    its x-y plane, for any exponents and semi-axes.

    Args:
        q: Quaternions (N, 4), (x, y, z, w). semi_axes: (N, 3) [m].

    Returns:
        float64 (N, 9) [m]: three 3-vectors, VTK's column order (column 0, then 1, then 2) of
        ``[a R e_x, c R e_z, -b R e_y]``.
    """
    R = rotation_matrices(np.atleast_2d(q))
    abc = np.atleast_2d(np.asarray(semi_axes, np.float64))
    cols = np.stack([abc[:, 0, None] * R[:, :, 0], abc[:, 2, None] * R[:, :, 2], -abc[:, 1, None] * R[:, :, 1]], 1)
    return cols.reshape(-1, 9)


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
        R = rotation_matrices(np.atleast_2d(q))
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


# ---------------------------------------------------------------------- contact network
def write_contacts_vtp(
    path: str | os.PathLike, x: np.ndarray, pairs: np.ndarray, fn: np.ndarray, *, binary: bool = True
) -> Path:
    """Write the contact network: a point per particle centre, a line per touching pair.

    Point data ``id`` (int32). Cell data (one per line, in the order of ``pairs``): ``normal_force`` [N]
    (float32, the pair's normal-force magnitude) and ``pair`` (int32, (K, 2), the two particle indices).

    Args:
        path: Output ``.vtp`` file. x: Centres (N, 3) [m]. pairs: (K, 2) particle indices.
        fn: Normal-force magnitudes (K,) [N]. binary: Inline base64 binary (default) or ASCII.

    Returns:
        The path written.

    Raises:
        ValueError: inconsistent shapes or an index outside [0, N).
    """
    x = _as_float(x, (3,), "x", None)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    fn = np.asarray(fn, np.float32).reshape(-1)
    if len(fn) != len(pairs):
        raise ValueError(f"fn has {len(fn)} entries for {len(pairs)} pairs")
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= len(x)):
        raise ValueError("pair indices must lie in [0, N)")
    cells = {"normal_force": fn, "pair": pairs.astype(np.int32)}
    xml = _polydata_xml(x, {"id": np.arange(len(x), dtype=np.int32)}, lines=pairs, cell_data=cells, binary=binary)
    path = Path(path)
    _atomic_write_text(path, xml)
    return path


# ---------------------------------------------------------------------- walls
def _plane_polygon(point, normal, lo, hi, edge_dir, edge_min) -> np.ndarray:
    """The convex polygon (V, 3) where the plane through ``point`` with ``normal`` cuts the box [lo, hi], less
    the part below the wall's lower edge (``(p - point) . edge_dir < edge_min``, where ``edge_dir`` is not 0);
    vertices in order around the polygon, (0, 3) if the plane misses the box."""
    p0, nrm = np.asarray(point, np.float64), np.asarray(normal, np.float64)
    nrm = nrm / np.linalg.norm(nrm)
    bits = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], np.float64)
    corners = np.asarray(lo, np.float64) + bits * (np.asarray(hi, np.float64) - lo)
    d = (corners - p0) @ nrm
    tol = 1e-9 * float(np.max(np.abs(np.asarray(hi, np.float64) - lo)))
    pts = [corners[k] for k in range(8) if abs(d[k]) <= tol]
    for i in range(8):
        for j in range(i + 1, 8):
            if np.sum(bits[i] != bits[j]) == 1 and d[i] * d[j] < 0 and abs(d[i]) > tol and abs(d[j]) > tol:
                pts.append(corners[i] + d[i] / (d[i] - d[j]) * (corners[j] - corners[i]))
    poly = _sorted_around(np.array(pts).reshape(-1, 3), nrm)
    e = np.asarray(edge_dir, np.float64)
    if len(poly) and np.linalg.norm(e) > 0:
        poly = _clip_polygon(poly, e / np.linalg.norm(e), float(edge_min) + float(p0 @ (e / np.linalg.norm(e))))
    return poly


def _sorted_around(pts: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """Distinct points of a convex planar polygon, ordered counter-clockwise about ``nrm``."""
    if len(pts) < 3:
        return np.zeros((0, 3))
    pts = np.unique(np.round(pts, 12), axis=0)
    u = np.cross(nrm, [1.0, 0.0, 0.0] if abs(nrm[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    c = pts.mean(axis=0)
    ang = np.arctan2((pts - c) @ np.cross(nrm, u), (pts - c) @ u)
    return pts[np.argsort(ang)] if len(pts) >= 3 else np.zeros((0, 3))


def _clip_polygon(poly: np.ndarray, e: np.ndarray, level: float) -> np.ndarray:
    """The part of a convex polygon where ``p . e >= level`` (Sutherland-Hodgman against one plane)."""
    s = poly @ e - level
    out = []
    for k in range(len(poly)):
        a, b, sa, sb = poly[k], poly[(k + 1) % len(poly)], s[k], s[(k + 1) % len(poly)]
        if sa >= 0:
            out.append(a)
        if sa * sb < 0:
            out.append(a + sa / (sa - sb) * (b - a))
    return np.array(out) if len(out) >= 3 else np.zeros((0, 3))


def _cylinder_quads(point, axis, radius: float, bottom: float, height: float, resolution: int):
    """Points (2 r, 3) and quads (r, 4) of an open cylinder surface: around the axis through ``point``, from
    ``bottom`` to ``bottom + height`` along it (m)."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    phi = 2.0 * np.pi * np.arange(resolution) / resolution
    ring = radius * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    base = np.asarray(point, np.float64) + bottom * a
    pts = np.concatenate([base + ring, base + height * a + ring])
    k = np.arange(resolution)
    # ordered so that each quad's normal points to the axis (inside, where the tube keeps the particles)
    quads = np.stack([k, resolution + k, resolution + (k + 1) % resolution, (k + 1) % resolution], -1)
    return pts, quads


def wall_surfaces(walls: Sequence, box: tuple, *, resolution: int = 48):
    """Surfaces of the active walls, as polygons.

    A plane wall is the polygon where it cuts the domain box (a rectangle for the box's own walls), less the
    part below its lower edge (``edge_dir``/``edge_min``: the gate, which shrinks as it is lifted); a cylinder
    wall (``kind == "cylinder"``) is an open tube of ``resolution`` quads from its lower end
    (``point + edge_min axis``, with ``edge_min`` >= 0) up the box height, so a lifted tube moves with its end.

    Args:
        walls: objects with the attributes of :class:`sqwarp.model.PlaneWall` (``point``, ``normal``,
            ``edge_dir``, ``edge_min``, ``active``, ``kind``, ``radius``, ``velocity``), current positions.
        box: ``(lo, hi)`` corners of the domain [m].
        resolution: Quads around a cylinder.

    Returns:
        ``(points (P, 3) float64 [m], (connectivity, offsets) int64, cell_data)``; each polygon's vertex order
        makes its normal point into the domain (the side the wall pushes particles to, so back-face culling
        hides the walls between a camera and the particles); cell data per polygon:
        ``wall_index`` (int32, the wall's index in ``walls``), ``wall_kind`` (int32, 0 plane, 1 cylinder),
        ``wall_velocity`` ((C, 3) float32 [m/s]).
    """
    lo, hi = (np.asarray(c, np.float64) for c in box)
    pts, conn, offs, idx, kind, vel = [], [], [], [], [], []
    npts = 0
    for k, wl in enumerate(walls):
        if not getattr(wl, "active", True):
            continue
        if getattr(wl, "kind", "plane") == "cylinder":
            bottom = max(0.0, float(wl.edge_min))
            p, faces = _cylinder_quads(wl.point, wl.normal, float(wl.radius), bottom, float(hi[2] - lo[2]), resolution)
        else:
            p = _plane_polygon(wl.point, wl.normal, lo, hi, wl.edge_dir, wl.edge_min)
            faces = np.arange(len(p))[None] if len(p) else np.zeros((0, 0), np.int64)
        for f in faces:
            conn.append(npts + f)
            offs.append(len(f))
            idx.append(k)
            kind.append(int(getattr(wl, "kind", "plane") == "cylinder"))
            vel.append(wl.velocity)
        pts.append(p)
        npts += len(p)
    points = np.concatenate(pts) if pts else np.zeros((0, 3))
    connectivity = np.concatenate(conn).astype(np.int64) if conn else np.zeros(0, np.int64)
    cells = {
        "wall_index": np.array(idx, np.int32),
        "wall_kind": np.array(kind, np.int32),
        "wall_velocity": np.array(vel, np.float32).reshape(-1, 3),
    }
    return points, (connectivity, np.cumsum(offs, dtype=np.int64)), cells


def write_walls_vtp(path: str | os.PathLike, walls: Sequence, box: tuple, *, binary: bool = True) -> Path:
    """Write the active walls' surfaces (:func:`wall_surfaces`) as PolyData polygons with their cell data.

    Args:
        path: Output ``.vtp`` file. walls, box: as for :func:`wall_surfaces`. binary: base64 binary or ASCII.

    Returns:
        The path written.
    """
    points, polys, cells = wall_surfaces(walls, box)
    xml = _polydata_xml(points.astype(np.float32), {}, polys=polys, cell_data=cells, binary=binary)
    path = Path(path)
    _atomic_write_text(path, xml)
    return path


# ---------------------------------------------------------------------- time series of frames
class VtkSeries:
    """Writes ``particles_NNNNNN.vtp`` frames (and optionally ``mesh_NNNNNN.vtp``, ``walls_NNNNNN.vtp``,
    ``contacts_NNNNNN.vtp``, numbered like the particle frame of the same time) into a directory and rewrites
    ``particles.pvd`` (``mesh.pvd``, ``walls.pvd``, ``contacts.pvd``) after each frame, so ParaView can open a
    running run.

    Args:
        directory: The run's ``vtk/`` directory (created).
        resume: Keep the frames listed in the existing ``.pvd`` files (call :meth:`truncate_after` with the
            checkpoint time next); otherwise start from frame 0.
        meshes: Default for :meth:`write`'s ``meshes``.
        mesh_resolution: Surface mesh resolution (see :func:`superquadric_mesh`).
        binary: Inline base64 binary (default) or ASCII.
        box: ``(lo, hi)`` corners of the domain [m], which bounds the plane walls (:func:`wall_surfaces`);
            needed for :meth:`write`'s ``walls``.
    """

    SERIES = ("particles", "mesh", "walls", "contacts")

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        resume: bool = False,
        meshes: bool = False,
        mesh_resolution: int = 8,
        binary: bool = True,
        box: tuple | None = None,
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.meshes = bool(meshes)
        self.mesh_resolution = int(mesh_resolution)
        self.binary = bool(binary)
        self.box = box
        #: ``{series: [(time [s], file name), ...]}``, one list per name of :attr:`SERIES`
        self.series: dict[str, list[tuple[float, str]]] = {k: [] for k in self.SERIES}
        if resume:
            for k in self.SERIES:
                if self.series_pvd(k).exists():
                    self.series[k] = read_pvd(self.series_pvd(k))

    @property
    def entries(self) -> list[tuple[float, str]]:
        """The particle frames ``(time [s], file name)``."""
        return self.series["particles"]

    @property
    def mesh_entries(self) -> list[tuple[float, str]]:
        """The surface-mesh frames ``(time [s], file name)``."""
        return self.series["mesh"]

    def series_pvd(self, name: str) -> Path:
        """``<directory>/<name>.pvd`` of one of :attr:`SERIES`."""
        return self.directory / f"{name}.pvd"

    def _add(self, name: str, time: float, k: int, writer, *args, **kw) -> None:
        """Write frame ``k`` of series ``name`` with ``writer(path, *args, **kw)`` and rewrite its ``.pvd``."""
        fname = f"{name}_{k:06d}.vtp"
        writer(self.directory / fname, *args, binary=self.binary, **kw)
        self.series[name].append((float(time), fname))
        write_pvd(self.series_pvd(name), self.series[name])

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
        force: np.ndarray | None = None,
        torque: np.ndarray | None = None,
        walls: Sequence | None = None,
        contacts: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Path:
        """Write the next frame and rewrite the ``.pvd`` file(s).

        Args:
            time: Simulation time [s]. Arrays, ``force`` and ``torque`` as in :func:`write_vtp`.
            meshes: Also write the surface meshes (default: the constructor's ``meshes``).
            walls: The walls at this time (:func:`wall_surfaces`; needs the constructor's ``box``): also write
                ``walls_NNNNNN.vtp``.
            contacts: ``(pairs (K, 2), normal forces (K,) [N])`` of the touching pairs: also write
                ``contacts_NNNNNN.vtp`` (:func:`write_contacts_vtp`).

        Returns:
            The path of the particle ``.vtp`` written.
        """
        k = len(self.entries)
        arrays = (x, q, semi_axes, exponents, v, w)
        self._add("particles", time, k, write_vtp, *arrays, force=force, torque=torque)
        if self.meshes if meshes is None else meshes:
            self._add("mesh", time, k, write_mesh_vtp, x, q, semi_axes, exponents, v, resolution=self.mesh_resolution)
        if walls is not None:
            if self.box is None:
                raise ValueError("VtkSeries(box=...) is needed to write walls")
            self._add("walls", time, k, write_walls_vtp, walls, self.box)
        if contacts is not None:
            self._add("contacts", time, k, write_contacts_vtp, x, *contacts)
        return self.directory / self.entries[-1][1]

    write_frame = write

    def truncate_after(self, time: float, *, atol: float = 0.0) -> None:
        """Forget (and delete) frames with time > ``time + atol``; the next :meth:`write` follows them."""
        limit = float(time) + float(atol)
        for name, entries in self.series.items():
            keep = [e for e in entries if e[0] <= limit]
            for t, rel in entries:
                if t > limit:
                    (self.directory / rel).unlink(missing_ok=True)
            entries[:] = keep
            if self.series_pvd(name).exists() or keep:
                write_pvd(self.series_pvd(name), keep)

    def __len__(self) -> int:
        return len(self.entries)


def frame_paths(directory: str | os.PathLike) -> Sequence[tuple[float, Path]]:
    """``(time, absolute path)`` of the frames listed in ``<directory>/particles.pvd``."""
    d = Path(directory)
    return [(t, d / rel) for t, rel in read_pvd(d / "particles.pvd")]
