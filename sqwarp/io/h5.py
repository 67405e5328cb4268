# SPDX-License-Identifier: Apache-2.0
"""HDF5 files of a run: ``result.h5`` (:class:`ResultWriter`), ``checkpoint.h5`` and ``prepared.h5``.

Layout of ``result.h5`` (the user-facing contract, ``docs/hdf5.md``):

- ``/particles/semi_axes`` (N, 3) [m], ``exponents`` (N, 2), ``mass`` (N,) [kg], ``inertia`` (N, 3) [kg m^2];
- ``/frames/time`` (T,) float64 [s], ``position`` (T, N, 3), ``quaternion`` (T, N, 4) (x, y, z, w),
  ``velocity`` (T, N, 3) [m/s], ``angular_velocity`` (T, N, 3) [rad/s, world frame], float32;
- ``/series/<name>`` (S,) float64 (int64 for counts), one sample per :meth:`ResultWriter.append_series`;
- ``/metrics`` attributes; file attributes ``sqwarp_version``, ``warp_version``, ``device``, ``config``.

Every dataset carries a ``units`` (``"1"``: dimensionless) and a one-line ``description`` attribute, from the
tables :data:`RESULT_DATASETS`, :data:`CHECKPOINT_DATASETS` and :data:`PREPARED_DATASETS`, which also generate
the schema in ``docs/hdf5.md`` (:func:`schema_markdown`, :func:`write_schema_docs`).

Crash safety: the file is written with HDF5's default (earliest) file-format bounds on purpose. With
``libver="latest"`` (superblock v3) HDF5 marks the file "open for write" and a killed writer leaves a file
that cannot be reopened without ``h5clear``; with the default superblock a file flushed with ``H5Fflush``
stays readable after ``SIGKILL`` (tested in ``tests/test_io.py``). Readers of a file that is still being
written (e.g. ``sqwarp render`` on a running run) should use :func:`open_result` (HDF5 file locking off).

Checkpoints and prepared columns are replaced atomically (written to ``path + ".tmp"``, fsynced, then
``os.replace``), so a crash never leaves a half-written checkpoint in place of the previous one.

h5py is imported inside the functions, so ``import sqwarp.io.h5`` needs only NumPy.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

#: Time-series names every ``result.h5`` has (``docs/hdf5.md``).
REQUIRED_SERIES: tuple[str, ...] = (
    "time",
    "potential_energy",
    "kinetic_energy_translational",
    "kinetic_energy_rotational",
    "dissipated_energy",
    "contact_count",
    "coordination_number",
    "mean_normal_force",
    "max_overlap_ratio",
    "newton_failures",
)
#: Required file attributes.
REQUIRED_ATTRS: tuple[str, ...] = ("sqwarp_version", "warp_version", "device", "config")
#: Per-particle constants under ``/particles`` and their trailing shapes.
PARTICLE_FIELDS: dict[str, tuple[int, ...]] = {
    "semi_axes": (3,),
    "exponents": (2,),
    "mass": (),
    "inertia": (3,),
}
#: Per-frame per-particle datasets under ``/frames`` and their trailing (component) shapes.
FRAME_FIELDS: dict[str, tuple[int, ...]] = {
    "position": (3,),
    "quaternion": (4,),
    "velocity": (3,),
    "angular_velocity": (3,),
}


class DatasetDoc(NamedTuple):
    """What a dataset holds: ``units`` (SI, ``"1"`` for dimensionless), a one-line ``description``, and for the
    docs its ``shape`` (N particles, T frames, S series samples, K contacts) and ``dtype``."""

    units: str
    description: str
    shape: str
    dtype: str


#: The datasets of ``result.h5`` by path (``fnmatch`` patterns: ``*`` stands for a frame number or time), the
#: single source of their ``units`` and ``description`` attributes (:class:`ResultWriter`) and of
#: ``docs/hdf5.md`` (:func:`schema_markdown`).
RESULT_DATASETS: dict[str, DatasetDoc] = {
    "particles/semi_axes": DatasetDoc("m", "semi-axes (a, b, c) along the body x, y, z axes", "(N, 3)", "float64"),
    "particles/exponents": DatasetDoc(
        "1", "superquadric exponents (m, n): ((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n = 1", "(N, 2)", "float64"
    ),
    "particles/mass": DatasetDoc("kg", "particle mass", "(N,)", "float64"),
    "particles/inertia": DatasetDoc(
        "kg m^2", "principal moments of inertia about the body x, y, z axes", "(N, 3)", "float64"
    ),
    "frames/time": DatasetDoc("s", "simulated time of each frame (0: the collapse starts)", "(T,)", "float64"),
    "frames/position": DatasetDoc("m", "centre of mass, world frame", "(T, N, 3)", "float32"),
    "frames/quaternion": DatasetDoc(
        "1", "orientation, unit quaternion (x, y, z, w), body-to-world", "(T, N, 4)", "float32"
    ),
    "frames/velocity": DatasetDoc("m/s", "velocity of the centre of mass", "(T, N, 3)", "float32"),
    "frames/angular_velocity": DatasetDoc("rad/s", "angular velocity, world frame", "(T, N, 3)", "float32"),
    "series/time": DatasetDoc("s", "simulated time of each sample", "(S,)", "float64"),
    "series/potential_energy": DatasetDoc(
        "J", "gravitational potential energy sum m (-g . x), 0 at the origin", "(S,)", "float64"
    ),
    "series/kinetic_energy_translational": DatasetDoc(
        "J", "translational kinetic energy sum m v^2 / 2", "(S,)", "float64"
    ),
    "series/kinetic_energy_rotational": DatasetDoc("J", "rotational kinetic energy sum w . I w / 2", "(S,)", "float64"),
    "series/dissipated_energy": DatasetDoc(
        "J", "energy dissipated by contact damping and friction since t = 0", "(S,)", "float64"
    ),
    "series/elastic_energy": DatasetDoc(
        "J", "elastic energy stored in the particle and wall contacts", "(S,)", "float64"
    ),
    "series/wall_work": DatasetDoc("J", "work done on the particles by moving walls since t = 0", "(S,)", "float64"),
    "series/contact_count": DatasetDoc("1", "touching particle pairs K", "(S,)", "int64"),
    "series/wall_contact_count": DatasetDoc("1", "touching particle-wall contacts", "(S,)", "int64"),
    "series/coordination_number": DatasetDoc(
        "1", "mean contacts per particle 2 K / N (walls not counted)", "(S,)", "float64"
    ),
    "series/mean_normal_force": DatasetDoc(
        "N", "mean normal-force magnitude over the touching pairs", "(S,)", "float64"
    ),
    "series/max_overlap_ratio": DatasetDoc(
        "1", "largest pair overlap / the smaller of the two particles' smallest semi-axes", "(S,)", "float64"
    ),
    "series/newton_failures": DatasetDoc(
        "1", "narrow-phase solves failed (after the fallback) since the previous sample", "(S,)", "int64"
    ),
    "series/newton_fallbacks": DatasetDoc(
        "1", "narrow-phase homotopy fallbacks run since the previous sample", "(S,)", "int64"
    ),
    "series/deposit_kinetic_energy": DatasetDoc(
        "J",
        "kinetic energy (translational + rotational) of the deposit, the largest contact cluster",
        "(S,)",
        "float64",
    ),
    "series/front": DatasetDoc(
        "m",
        "front of the flow: where the front-view profile of all particles changes from two layers to one "
        "(column runs; NaN elsewhere)",
        "(S,)",
        "float64",
    ),
    "orientation/frame_*": DatasetDoc(
        "1", "particles per 10-degree bin of long-axis angle in the x-z plane (from +x), frame NNNNNN", "(18,)", "int64"
    ),
    "orientation/edges_deg": DatasetDoc("deg", "bin edges of the orientation histograms, 0 to 180", "(19,)", "float64"),
    "velocity_field/t_*": DatasetDoc(
        "m/s", "mean particle speed per x-z cell at the time in the name [s], NaN where empty", "(nz, nx)", "float64"
    ),
    "velocity_field/x_edges": DatasetDoc("m", "cell edges along x of the velocity fields", "(nx + 1,)", "float64"),
    "velocity_field/z_edges": DatasetDoc("m", "cell edges along z of the velocity fields", "(nz + 1,)", "float64"),
}
#: The datasets of ``checkpoint.h5`` (``state/*``, ``control/*``, ``contacts/*``: the named arrays of
#: ``State.state_dict``, ``Control.state_dict`` and ``Contacts.state_dict``, internal).
CHECKPOINT_DATASETS: dict[str, DatasetDoc] = {
    "x": DatasetDoc("m", "centre of mass, world frame", "(N, 3)", "float32"),
    "q": DatasetDoc("1", "orientation, unit quaternion (x, y, z, w), body-to-world", "(N, 4)", "float32"),
    "v": DatasetDoc("m/s", "velocity of the centre of mass", "(N, 3)", "float32"),
    "w": DatasetDoc("rad/s", "angular velocity, world frame", "(N, 3)", "float32"),
    "sample_pairs": DatasetDoc(
        "1",
        "particle indices of the touching pairs at the checkpoint's sample (collapse checkpoints)",
        "(K, 2)",
        "int64",
    ),
    "state/*": DatasetDoc(
        "various", "particle state array by name (State.state_dict: x, x_res, q, v, w, ...)", "(N, ...)", "..."
    ),
    "control/*": DatasetDoc(
        "various",
        "wall motion and gate state (Control.state_dict: wall_point, wall_velocity, wall_active)",
        "(W, ...)",
        "...",
    ),
    "contacts/*": DatasetDoc(
        "various", "pair list, contact histories, wall-contact slots (Contacts.state_dict, internal)", "...", "..."
    ),
}
#: The datasets of ``prepared.h5`` (the deposited column, as deposited: float32 from a run).
PREPARED_DATASETS: dict[str, DatasetDoc] = {
    **{k: CHECKPOINT_DATASETS[k] for k in ("x", "q", "v", "w")},
    "semi_axes": RESULT_DATASETS["particles/semi_axes"]._replace(dtype="float32"),
    "exponents": RESULT_DATASETS["particles/exponents"]._replace(dtype="float32"),
}


def dataset_doc(path: str, table: Mapping[str, DatasetDoc] = RESULT_DATASETS) -> DatasetDoc | None:
    """The entry of ``table`` for a dataset path (leading ``/`` ignored; exact names first, then patterns), or
    None for an undocumented dataset."""
    from fnmatch import fnmatchcase

    name = path.lstrip("/")
    if name in table:
        return table[name]
    return next((d for k, d in table.items() if "*" in k and fnmatchcase(name, k)), None)


def _document(ds, table: Mapping[str, DatasetDoc] = RESULT_DATASETS) -> None:
    """Set the ``units`` and ``description`` attributes of h5py dataset ``ds`` from ``table`` (if listed)."""
    doc = dataset_doc(ds.name, table)
    if doc is not None:
        ds.attrs["units"] = doc.units
        ds.attrs["description"] = doc.description


def schema_markdown() -> str:
    """The dataset tables of ``docs/hdf5.md`` (one per file: path, shape, dtype, units, description), generated
    from :data:`RESULT_DATASETS`, :data:`CHECKPOINT_DATASETS` and :data:`PREPARED_DATASETS`;
    :func:`write_schema_docs` puts them in place."""
    out: list[str] = []
    for fname, table in (
        ("result.h5", RESULT_DATASETS),
        ("checkpoint.h5", CHECKPOINT_DATASETS),
        ("prepared.h5", PREPARED_DATASETS),
    ):
        out += [f"### {fname}", "", "| dataset | shape | dtype | units | description |", "|---|---|---|---|---|"]
        row = "| `/{}` | {} | {} | {} | {} |"
        out += [row.format(k, d.shape, d.dtype, d.units, d.description.replace("|", "\\|")) for k, d in table.items()]
        out.append("")
    return "\n".join(out)


_DOCS_BEGIN = "<!-- BEGIN generated by sqwarp.io.h5.write_schema_docs -->"
_DOCS_END = "<!-- END generated -->"


def write_schema_docs(path: str | os.PathLike) -> None:
    """Replace the generated block of the markdown file ``path`` (between its BEGIN and END markers) by
    :func:`schema_markdown` (``python -c "from sqwarp.io.h5 import write_schema_docs as w; w('docs/hdf5.md')"``)."""
    p = Path(path)
    text = p.read_text()
    i0, i1 = text.index(_DOCS_BEGIN) + len(_DOCS_BEGIN), text.index(_DOCS_END)
    p.write_text(text[:i0] + "\n\n" + schema_markdown() + "\n" + text[i1:])


_INT_SERIES_SUFFIXES = ("_count", "_failures", "_fallbacks")
_COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
_SERIES_CHUNK = 1024
_CHECKPOINT_FORMAT = "sqwarp-checkpoint-1"
_PREPARED_FORMAT = "sqwarp-prepared-1"


def _series_dtype(name: str) -> np.dtype:
    """int64 for counters (names ending in ``_count``, ``_failures``, ``_fallbacks``), else float64."""
    return np.dtype(np.int64) if name.endswith(_INT_SERIES_SUFFIXES) else np.dtype(np.float64)


def _attr_value(v: Any) -> Any:
    """A value h5py can store as an attribute: numpy scalars to Python scalars, None to NaN, str as is."""
    if v is None:
        return float("nan")
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (str, bytes, bool, int, float, np.ndarray)):
        return v
    if isinstance(v, (list, tuple)):
        return np.asarray(v)
    return str(v)


def _json_default(o: Any) -> Any:
    """JSON encoder fallback for numpy scalars and arrays and paths (meta dicts of checkpoints)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"checkpoint meta value of type {type(o).__name__} is not JSON-serialisable")


def open_result(path: str | os.PathLike):
    """Open a ``result.h5`` read-only, also while a run is still writing it (HDF5 file locking off).

    Args:
        path: The file.

    Returns:
        An open ``h5py.File`` (use it as a context manager).
    """
    import h5py

    try:
        return h5py.File(path, "r", locking=False)
    except OSError as exc:
        # the same process already has the file open with locking on (e.g. a ResultWriter): HDF5 then wants
        # matching flags and shares the open file
        if "locking" not in str(exc):
            raise
        return h5py.File(path, "r")


class ResultWriter:
    """Incremental writer of ``result.h5`` (see the module docstring for the layout).

    Args:
        path: Output file.
        particles: Per-particle constants: ``semi_axes`` (N, 3) [m], ``exponents`` (N, 2), ``mass`` (N,) [kg],
            ``inertia`` (N, 3) [kg m^2] (principal, body frame). Stored as float64. Optional with
            ``mode="a"`` on an existing file (then, if given, checked against the stored ones).
        attrs: File attributes; ``sqwarp_version``, ``warp_version``, ``device`` and ``config`` (resolved
            config, TOML text) are required when a new file is created. Further keys are stored too.
        series_names: Names of the ``/series`` datasets (sequence of names, or mapping name -> dtype). The
            required names (:data:`REQUIRED_SERIES`) are always included. Default dtypes: int64 for names
            ending in ``_count``, ``_failures`` or ``_fallbacks``, float64 otherwise.
        mode: ``"w"`` create (truncating an existing file), ``"a"`` append to an existing file (resume; it is
            created as with ``"w"`` if missing).
        series_flush_every: Flush the file after every this many :meth:`append_series` calls (frames, metrics
            and group arrays always flush).

    Raises:
        ValueError: inconsistent particle arrays, missing required attributes, an existing file with a
            different particle count, or an unknown mode.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        particles: Mapping[str, np.ndarray] | None = None,
        attrs: Mapping[str, Any] | None = None,
        series_names: Iterable[str] | Mapping[str, Any] = REQUIRED_SERIES,
        mode: str = "w",
        series_flush_every: int = 1,
    ) -> None:
        import h5py

        if mode not in ("w", "a"):
            raise ValueError(f"mode must be 'w' or 'a', got {mode!r}")
        self.path = Path(path)
        self._series_flush_every = max(1, int(series_flush_every))
        self._series_pending = 0
        if isinstance(series_names, Mapping):
            names = {str(k): np.dtype(v) for k, v in series_names.items()}
        else:
            names = {str(k): _series_dtype(str(k)) for k in series_names}
        for k in REQUIRED_SERIES:
            names.setdefault(k, _series_dtype(k))
        self._series_dtypes = names

        create = mode == "w" or not self.path.exists()
        if create:
            if particles is None:
                raise ValueError("particles (semi_axes, exponents, mass, inertia) are required for a new file")
            missing = [k for k in REQUIRED_ATTRS if k not in (attrs or {})]
            if missing:
                raise ValueError(f"result.h5 attributes missing: {', '.join(missing)}")
        parts = self._check_particles(particles) if particles is not None else None

        self.path.parent.mkdir(parents=True, exist_ok=True)
        # default libver on purpose: see the module docstring (crash safety)
        self._f = h5py.File(self.path, "w" if create else "r+")
        f = self._f
        try:
            for k, v in (attrs or {}).items():
                f.attrs[k] = _attr_value(v)
            if create:
                self.n_particles = len(parts["mass"])
                g = f.create_group("particles")
                for k, a in parts.items():
                    g.create_dataset(k, data=a)
                self._create_frames(f.create_group("frames"))
                f.create_group("series")
            else:
                self.n_particles = int(f["particles/mass"].shape[0])
                if parts is not None:
                    if len(parts["mass"]) != self.n_particles:
                        raise ValueError(
                            f"{self.path} holds {self.n_particles} particles, the given constants {len(parts['mass'])}"
                        )
                    for k, a in parts.items():
                        if not np.array_equal(f["particles"][k][...], a):
                            raise ValueError(f"{self.path}: /particles/{k} differs from the given constants")
                if "frames" not in f:
                    self._create_frames(f.create_group("frames"))
                f.require_group("series")
            self._ensure_series()
            self._document_all()
            f.flush()
        except Exception:
            f.close()
            raise

    # ------------------------------------------------------------------ set-up helpers
    @staticmethod
    def _check_particles(particles: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {}
        n = None
        for k, tail in PARTICLE_FIELDS.items():
            if k not in particles:
                raise ValueError(f"particles[{k!r}] is required")
            a = np.asarray(particles[k], dtype=np.float64)
            if a.ndim != 1 + len(tail) or a.shape[1:] != tail:
                raise ValueError(f"particles[{k!r}] must have shape (N, {', '.join(map(str, tail))}), got {a.shape}")
            n = a.shape[0] if n is None else n
            if a.shape[0] != n:
                raise ValueError(f"particles[{k!r}] has {a.shape[0]} rows, expected {n}")
            out[k] = a
        return out

    def _create_frames(self, g) -> None:
        n = self.n_particles
        g.create_dataset("time", shape=(0,), maxshape=(None,), chunks=(_SERIES_CHUNK,), dtype=np.float64)
        # one frame per compressed chunk: appending a frame writes a new chunk and never rewrites one that holds
        # earlier frames, so a process killed while writing can damage only the frame it was writing (after the
        # last checkpoint, which a resume drops); several frames per chunk would put the earlier ones at risk
        for k, tail in FRAME_FIELDS.items():
            g.create_dataset(
                k,
                shape=(0, n, *tail),
                maxshape=(None, n, *tail),
                chunks=(1, max(1, n), *tail),
                dtype=np.float32,
                **_COMPRESSION,
            )

    def _ensure_series(self) -> None:
        """Create missing /series datasets, padded to the current length (NaN, or -1 for counters)."""
        g = self._f["series"]
        length = int(g["time"].shape[0]) if "time" in g else 0
        for k, dt in self._series_dtypes.items():
            if k in g:
                continue
            d = g.create_dataset(k, shape=(length,), maxshape=(None,), chunks=(_SERIES_CHUNK,), dtype=dt)
            if length:
                d[...] = -1 if dt.kind == "i" else np.nan

    def _document_all(self) -> None:
        """``units``/``description`` attributes (:data:`RESULT_DATASETS`) on every dataset of the file that
        lacks them (new files, and files of older versions that are appended to)."""
        import h5py

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and "units" not in obj.attrs:
                _document(obj)

        self._f.visititems(visit)

    # ------------------------------------------------------------------ properties
    @property
    def frame_count(self) -> int:
        """Number of frames T written so far."""
        return int(self._f["frames/time"].shape[0])

    @property
    def series_count(self) -> int:
        """Number of series samples S written so far."""
        return int(self._f["series/time"].shape[0])

    @property
    def file(self):
        """The underlying open ``h5py.File`` (for extras not covered by the methods)."""
        return self._f

    # ------------------------------------------------------------------ writing
    def append_frame(self, time: float, x: np.ndarray, q: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
        """Append one frame and flush the file.

        Args:
            time: Simulation time [s].
            x: Positions (N, 3) [m]. q: Quaternions (N, 4), (x, y, z, w). v: Velocities (N, 3) [m/s].
            w: Angular velocities (N, 3) [rad/s], world frame. Any float dtype; stored as float32.

        Raises:
            ValueError: an array has the wrong shape.
        """
        n = self.n_particles
        data = {}
        for (k, tail), a in zip(FRAME_FIELDS.items(), (x, q, v, w), strict=True):
            a = np.asarray(a, dtype=np.float32)
            if a.shape != (n, *tail):
                raise ValueError(f"frame {k} must have shape {(n, *tail)}, got {a.shape}")
            data[k] = a
        g = self._f["frames"]
        t = self.frame_count
        for k, a in data.items():
            g[k].resize(t + 1, axis=0)
            g[k][t] = a
        # time last: a reader that sees frame t in /frames/time also sees its data
        g["time"].resize((t + 1,))
        g["time"][t] = float(time)
        self._f.flush()
        self._series_pending = 0

    def append_series(self, sample: Mapping[str, Any]) -> None:
        """Append one time-series sample (one value per series name).

        Args:
            sample: ``{name: scalar}`` with exactly the registered series names (``time`` [s] included).

        Raises:
            KeyError: a registered name is missing, or an unregistered name is given.
        """
        missing = [k for k in self._series_dtypes if k not in sample]
        unknown = [k for k in sample if k not in self._series_dtypes]
        if missing or unknown:
            raise KeyError(f"series sample: missing {missing}, not registered {unknown}")
        g = self._f["series"]
        s = self.series_count
        for k in sorted(self._series_dtypes, key=lambda n: n == "time"):  # time last, as for frames
            d = g[k]
            d.resize((s + 1,))
            d[s] = np.asarray(sample[k]).astype(d.dtype)
        self._series_pending += 1
        if self._series_pending >= self._series_flush_every:
            self.flush()

    def truncate_after(self, time: float, *, atol: float = 0.0) -> None:
        """Drop frames and series samples with time > ``time + atol`` (resume from a checkpoint at ``time``).

        Assumes non-decreasing times (as written by a run). Also trims /series datasets left longer than
        ``/series/time`` by an interrupted :meth:`append_series`.

        Args:
            time: Keep samples at or before this time [s].
            atol: Absolute tolerance [s] for the comparison.
        """
        limit = float(time) + float(atol)
        for grp, fields in (("frames", ("time", *FRAME_FIELDS)), ("series", None)):
            g = self._f[grp]
            tt = g["time"][...]
            keep = int(np.searchsorted(tt, limit, side="right"))
            for k in fields if fields is not None else list(g):
                if g[k].shape[0] > keep:
                    g[k].resize(keep, axis=0)
        self.flush()

    def write_metrics(self, metrics: Mapping[str, Any]) -> None:
        """Set attributes of group ``/metrics`` (created if missing) and flush.

        Args:
            metrics: ``{name: value}``; scalars, strings or small arrays (None is stored as NaN).
        """
        g = self._f.require_group("metrics")
        for k, v in metrics.items():
            g.attrs[k] = _attr_value(v)
        self.flush()

    def write_group_arrays(
        self, group: str, arrays: Mapping[str, np.ndarray], attrs: Mapping[str, Any] | None = None
    ) -> None:
        """Write (or replace) datasets in ``group`` (e.g. ``"orientation_histogram"``, ``"fields/velocity"``).

        Args:
            group: Group path, relative to the file root (created if missing).
            arrays: ``{name: array}``; stored with their dtype, gzip-compressed when larger than 1 KiB.
            attrs: Optional attributes of the group.
        """
        g = self._f.require_group(group)
        for k, a in arrays.items():
            a = np.asarray(a)
            if k in g:
                del g[k]
            kw = _COMPRESSION if a.ndim > 0 and a.nbytes > 1024 else {}
            _document(g.create_dataset(k, data=a, **kw))
        for k, v in (attrs or {}).items():
            g.attrs[k] = _attr_value(v)
        self.flush()

    def flush(self) -> None:
        """Flush HDF5 buffers to disk (the file is then readable as of now even if the process dies)."""
        self._f.flush()
        self._series_pending = 0

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        if self._f.id.valid:
            self._f.flush()
            self._f.close()

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------- atomic array files
def _write_arrays_atomic(
    path: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any],
    docs: Mapping[str, DatasetDoc] | None = None,
):
    """Write ``arrays`` ("/" in keys makes groups) and ``attrs`` to ``path`` via tmp + fsync + replace; the
    datasets listed in ``docs`` get their ``units`` and ``description`` attributes."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with h5py.File(tmp, "w") as f:
            for k, a in arrays.items():
                # no compression / conversion: the round trip must be bit-exact and fast
                ds = f.create_dataset(k, data=np.asarray(a))
                if docs is not None:
                    _document(ds, docs)
            for k, v in attrs.items():
                f.attrs[k] = v
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable; not possible on every platform / file system
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def _read_arrays(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    import h5py

    arrays: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                arrays[name] = obj[()] if obj.shape == () else obj[...]

        f.visititems(visit)
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    for k, a in arrays.items():
        if not isinstance(a, np.ndarray):
            arrays[k] = np.asarray(a)
    return arrays, attrs


def write_checkpoint(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
    """Write a checkpoint atomically (``path + ".tmp"``, fsync, ``os.replace``).

    Args:
        path: Output file (``checkpoint.h5``).
        arrays: ``{name: array}``, stored bit-exactly with dtypes and shapes ("/" in a name makes groups).
        meta: JSON-serialisable values (numpy scalars/arrays are converted), stored as one JSON string
            attribute.

    Raises:
        TypeError: a meta value is not JSON-serialisable.
    """
    text = json.dumps(dict(meta), default=_json_default)
    _write_arrays_atomic(path, arrays, {"format": _CHECKPOINT_FORMAT, "meta": text}, CHECKPOINT_DATASETS)


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`write_checkpoint`.

    Returns:
        ``(arrays, meta)``: the arrays exactly as written, and the meta dict (JSON round trip: tuples come
        back as lists).
    """
    arrays, attrs = _read_arrays(path)
    return arrays, json.loads(attrs.get("meta", "{}"))


def read_checkpoint_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The meta dict of a file written by :func:`write_checkpoint`, without reading its arrays (e.g. to check a
    run's stored config before resuming it).

    Raises:
        ValueError: the file is not a checkpoint.
    """
    import h5py

    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format")
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        if fmt != _CHECKPOINT_FORMAT:
            raise ValueError(f"{path} is not a checkpoint (format {fmt!r})")
        text = f.attrs.get("meta", "{}")
    return json.loads(text.decode() if isinstance(text, bytes) else text)


class PreparedColumn(NamedTuple):
    """A prepared (deposited) column as read by :func:`read_prepared`; arrays as written (usually float32)."""

    x: np.ndarray  #: centres (N, 3) [m]
    q: np.ndarray  #: quaternions (N, 4), (x, y, z, w)
    v: np.ndarray  #: velocities (N, 3) [m/s]
    w: np.ndarray  #: angular velocities (N, 3) [rad/s], world frame
    semi_axes: np.ndarray  #: (N, 3) [m]
    exponents: np.ndarray  #: (N, 2) (m, n)
    meta: dict  #: JSON-serialisable information (deposition report, config, ...)


_PREPARED_SHAPES = {"x": 3, "q": 4, "v": 3, "w": 3, "semi_axes": 3, "exponents": 2}


def write_prepared(
    path: str | os.PathLike,
    x: np.ndarray,
    q: np.ndarray,
    v: np.ndarray,
    w: np.ndarray,
    semi_axes: np.ndarray,
    exponents: np.ndarray,
    meta: Mapping[str, Any] | None = None,
) -> None:
    """Write a prepared (deposited) column atomically, arrays bit-exact with their dtypes.

    Args:
        path: Output file (``prepared.h5``).
        x: (N, 3) [m]. q: (N, 4) (x, y, z, w). v: (N, 3) [m/s]. w: (N, 3) [rad/s]. semi_axes: (N, 3) [m].
        exponents: (N, 2). meta: JSON-serialisable dict.

    Raises:
        ValueError: an array has the wrong shape.
    """
    arrays = {}
    n = None
    for k, a in zip(_PREPARED_SHAPES, (x, q, v, w, semi_axes, exponents), strict=True):
        a = np.asarray(a)
        n = a.shape[0] if n is None and a.ndim == 2 else n
        if a.shape != (n, _PREPARED_SHAPES[k]):
            raise ValueError(f"prepared {k} must have shape (N, {_PREPARED_SHAPES[k]}), got {a.shape}")
        arrays[k] = a
    text = json.dumps(dict(meta or {}), default=_json_default)
    _write_arrays_atomic(path, arrays, {"format": _PREPARED_FORMAT, "meta": text}, PREPARED_DATASETS)


def read_prepared(path: str | os.PathLike) -> PreparedColumn:
    """Read a file written by :func:`write_prepared`.

    Returns:
        :class:`PreparedColumn` (a NamedTuple: ``x, q, v, w, semi_axes, exponents, meta``).

    Raises:
        ValueError: the file is not a prepared column.
    """
    arrays, attrs = _read_arrays(path)
    if attrs.get("format") != _PREPARED_FORMAT:
        raise ValueError(f"{path} is not a prepared column (format {attrs.get('format')!r})")
    return PreparedColumn(**{k: arrays[k] for k in _PREPARED_SHAPES}, meta=json.loads(attrs.get("meta", "{}")))
