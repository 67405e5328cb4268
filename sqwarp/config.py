# SPDX-License-Identifier: Apache-2.0
"""Run configuration: TOML -> validated, frozen dataclasses. Every check and error message lives here.

``load_config(path_or_dict)`` validates every key before any work starts: unknown keys, wrong types, values out
of range, a time step above the stability limit, overlapping explicit particles and particles outside the
domain all raise :class:`ConfigError` naming the key path and the allowed range. The schema is documented in
``docs/config.md`` and by the ``SCHEMA`` table below (one row per key: type, default, check, meaning).
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqwarp.physics import hertz_duration, rayleigh_time


class ConfigError(ValueError):
    """A configuration key is missing, unknown, of the wrong type or out of range. ``key`` is its dotted path."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"config key '{key}': {message}")
        self.key = key


# ---------------------------------------------------------------------------------------------- value checkers
def _num(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(key, f"expected a number, got {type(v).__name__} {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ConfigError(key, f"expected a finite number, got {v!r}")
    return x


def _range(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False):
    def check(key: str, v: Any) -> float:
        x = _num(key, v)
        lo_s = "(" if lo_open else "["
        hi_s = ")" if hi_open else "]"
        lo_t = "-inf" if lo is None else f"{lo:g}"
        hi_t = "inf" if hi is None else f"{hi:g}"
        desc = f"{lo_s}{lo_t}, {hi_t}{hi_s}"
        if lo is not None and (x < lo or (lo_open and x == lo)):
            raise ConfigError(key, f"{x:g} is out of range, allowed {desc}")
        if hi is not None and (x > hi or (hi_open and x == hi)):
            raise ConfigError(key, f"{x:g} is out of range, allowed {desc}")
        return x

    return check


def _int(lo: int = 0):
    def check(key: str, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(key, f"expected an integer, got {type(v).__name__} {v!r}")
        if v < lo:
            raise ConfigError(key, f"{v} is out of range, allowed >= {lo}")
        return int(v)

    return check


def _bool(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(key, f"expected true or false, got {v!r}")
    return v


def _str(*choices: str):
    def check(key: str, v: Any) -> str:
        if not isinstance(v, str):
            raise ConfigError(key, f"expected a string, got {type(v).__name__} {v!r}")
        if choices and v not in choices:
            raise ConfigError(key, f"{v!r} is not one of {', '.join(map(repr, choices))}")
        return v

    return check


def _vec(n: int, item: Callable[[str, Any], float] | None = None):
    item = item or _num

    def check(key: str, v: Any) -> tuple[float, ...]:
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise ConfigError(key, f"expected a list of {n} numbers, got {v!r}")
        return tuple(item(f"{key}[{k}]", x) for k, x in enumerate(v))

    return check


def _list(item: Callable[[str, Any], Any]):
    def check(key: str, v: Any) -> tuple:
        if not isinstance(v, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {v!r}")
        return tuple(item(f"{key}[{k}]", x) for k, x in enumerate(v))

    return check


def _orientation(key: str, v: Any) -> str | float:
    if isinstance(v, str):
        if v != "random":
            raise ConfigError(key, f'expected "random" or an angle in degrees, got {v!r}')
        return v
    return _range(-360.0, 360.0)(key, v)


def _wall_modulus(key: str, v: Any) -> float | None:
    if isinstance(v, str):
        if v != "rigid":
            raise ConfigError(key, f'expected a modulus [Pa] > 0 or "rigid", got {v!r}')
        return math.inf
    return _range(0.0, None, lo_open=True)(key, v)


POS = _range(0.0, None, lo_open=True)
NONNEG = _range(0.0)
UNIT_OPEN = _range(0.0, 1.0, lo_open=True)

# Schema: section -> key -> (checker, default or REQUIRED, one-line description). The sections ``particles``
# (a list of tables) and ``particles[].shape`` are checked by ``_particle``.
REQUIRED = object()
SCHEMA: dict[str, dict[str, tuple[Callable, Any, str]]] = {
    "run": {
        "name": (_str(), "run", "label of the run"),
        "kind": (
            _str("column", "tube", "particles"),
            "column",
            "column: Jin et al.'s box and gate; tube: Man et al.'s lifted cylinder; particles: explicit list",
        ),
        "seed": (_int(0), 0, "random seed (lattice jitter and orientations)"),
    },
    "shape": {
        "aspect_ratio": (POS, 1.0, "A = c/a (a = b)"),
        "blockiness": (_range(2.0, 64.0), 2.0, "B = m = n, in [2, 64]"),
        "d_eq": (POS, 3.17e-3, "volume-equivalent diameter [m]"),
    },
    "material": {
        "density": (POS, 2500.0, "particle density [kg/m^3]"),
        "youngs_modulus": (POS, 1.0e6, "Young's modulus E [Pa]"),
        "poisson_ratio": (_range(0.0, 0.5, hi_open=True), 0.2, "Poisson ratio in [0, 0.5)"),
        "restitution": (UNIT_OPEN, 0.5, "particle-particle restitution in (0, 1]"),
        "friction": (NONNEG, 0.5, "particle-particle Coulomb coefficient"),
        "wall_friction": (NONNEG, 0.5, "particle-wall Coulomb coefficient"),
        "wall_restitution": (UNIT_OPEN, 0.5, "particle-wall restitution in (0, 1]"),
        "wall_youngs_modulus": (_wall_modulus, None, 'wall modulus [Pa] or "rigid"; default the particles\''),
        "clamp_tension": (_bool, True, "clamp the normal force at zero (no attraction)"),
        "curvature_radius_min": (POS, 0.3, "lower clamp of a contact curvature radius / r_v"),
        "curvature_radius_max": (POS, 10.0, "upper clamp of a contact curvature radius / r_v"),
        "curvature_radius_update": (
            _str("step", "onset"),
            "step",
            "contact radius R* from the current curvature every step (MFiX), or kept from each contact's onset",
        ),
        "rolling_friction": (NONNEG, 0.0, "rolling-resistance coefficient (0 = off)"),
    },
    "domain": {
        "size": (_vec(3, POS), (0.5, 0.06, 0.2), "box extent (x, y, z) from the origin [m]"),
        "gravity": (_vec(3), (0.0, 0.0, -9.81), "gravitational acceleration [m/s^2]"),
    },
    "column": {
        "length": (POS, 0.06, "L_i: the gate stands at x = length [m]"),
        "height": (POS, 0.06, "H_i: target column height after trimming [m]"),
        "orientation": (_orientation, "random", '"random" or long-axis angle from +x about y [deg]'),
        "gate": (_str("delete", "lift"), "delete", "gate removal: instant deletion or lifting"),
        "gate_speed": (NONNEG, 1.0, 'lifting speed of the gate [m/s] (gate = "lift")'),
        "fill_factor": (
            _range(1.0, 4.0),
            1.15,
            "particles generated / particles of the target column at phi 0.62",
        ),
        "spacing_factor": (_range(1.0, 2.0), 1.03, "lattice spacing / bounding diameter"),
        "prepared": (_str(), "", "path of a prepared.h5 to start the collapse from (skips deposition)"),
    },
    "tube": {
        "diameter": (POS, 0.114, 'inner diameter of the tube [m] (run.kind = "tube"), centred in the domain'),
        "height": (POS, 0.285, "column height in the tube after trimming [m]"),
        "lift_speed": (POS, 6.0, "lifting speed of the tube [m/s]"),
        "fill_factor": (
            _range(1.0, 4.0),
            1.15,
            "particles generated / particles of the target column at phi 0.62",
        ),
    },
    "time": {
        "dt": (POS, 1.0e-5, "time step [s]; at most 0.3 x the Rayleigh time of the smallest semi-axis"),
        "end_time": (POS, 1.0, "time cap of the collapse after gate removal [s]"),
    },
    "deposition": {
        "ke_ratio": (POS, 1.0e-4, "equilibrium: kinetic / potential energy (above the floor) below this"),
        "max_time": (
            POS,
            0.5,
            "time cap of each settling stage [s]; at least the generated particles' fall to the column height",
        ),
        "min_time": (NONNEG, 0.02, "minimum duration of each settling stage [s]"),
        "insertion": (
            _str("lattice", "random"),
            "lattice",
            "how the particles are generated: a lattice of bounding spheres, or random sequential insertion "
            "with the exact overlap test (denser for elongated and flat particles)",
        ),
    },
    "rest": {
        "ke_ratio": (
            POS,
            1.0e-4,
            "rest: kinetic energy of the deposit network / initial potential below this",
        ),
        "min_time": (NONNEG, 0.2, "no rest verdict before this time after gate removal [s]"),
    },
    "output": {
        "frame_interval": (POS, 0.05, "time between frames in result.h5 and VTK [s]"),
        "series_interval": (POS, 0.005, "time between /series samples [s]"),
        "vtk": (_bool, True, "write vtk/particles_NNNNNN.vtp and particles.pvd"),
        "vtk_meshes": (_bool, False, "also write superquadric surface meshes (vtk/mesh_NNNNNN.vtp)"),
        "vtk_contacts": (_bool, False, "also write the contact network (vtk/contacts_NNNNNN.vtp, a line per pair)"),
        "render_times": (_list(NONNEG), (0.1, 0.25), "times after gate removal for velocity snapshots [s]"),
        "checkpoint_interval": (
            POS,
            0.05,
            "time between checkpoint.h5 updates, in each deposition stage and in the collapse [s]",
        ),
    },
    "solver": {
        "skin_factor": (_range(0.01, 2.0), 0.2, "pair-list skin / largest bounding radius"),
        "check_interval": (_int(1), 100, "steps per block between host checks (and per CUDA graph)"),
        "deterministic": (
            _bool,
            False,
            "bitwise repeatable GPU runs (Warp's deterministic atomics; 8.7x slower on an H100)",
        ),
        "narrowphase_precision": (
            _str("float32", "float64"),
            "float32",
            "arithmetic of the narrow-phase solve (state and contact arrays stay float32)",
        ),
        "pair_filter": (
            _str("auto", "sphere", "box"),
            "auto",
            "pair-list filter: bounding spheres, or also inflated bounding boxes (rotation-aware rebuild); "
            "auto = box for elongated bodies (r^3 / abc > 3.5)",
        ),
        "contact_geometry": (
            _str("deepest_point", "common_normal"),
            "deepest_point",
            "particle-particle contact geometry: MFiX's deepest points, or refined to the common normal "
            "(energy-conserving with curvature_radius_update = onset)",
        ),
    },
}
PARTICLE_KEYS = {"position", "quaternion", "velocity", "angular_velocity", "shape"}
SHAPE_KEYS = {"semi_axes", "exponents", "aspect_ratio", "blockiness", "d_eq"}


@dataclass(frozen=True)
class ParticleSpec:
    """One explicit particle (``run.kind = "particles"``)."""

    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    velocity: tuple[float, float, float]
    angular_velocity: tuple[float, float, float]
    semi_axes: tuple[float, float, float]
    exponents: tuple[float, float]


@dataclass(frozen=True)
class Config:
    """A validated run configuration. ``sections`` maps section -> key -> value (defaults filled in);
    ``particles`` is the explicit list (may be empty); ``source`` the TOML text it came from (or None)."""

    sections: Mapping[str, Mapping[str, Any]]
    particles: tuple[ParticleSpec, ...] = ()
    source: str | None = None
    raw: Mapping[str, Any] = field(default_factory=dict)

    def __getattr__(self, name: str) -> Any:
        secs = object.__getattribute__(self, "sections")
        if name in secs:
            return _Section(secs[name])
        raise AttributeError(name)

    def to_toml(self) -> str:
        """The resolved configuration (defaults included) as TOML text."""
        return dumps_toml(self.to_dict())

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {s: dict(v) for s, v in self.sections.items()}
        for s in out.values():
            for k, v in list(s.items()):
                if v is None:
                    del s[k]
                elif isinstance(v, float) and math.isinf(v):
                    s[k] = "rigid"
                elif isinstance(v, tuple):
                    s[k] = list(v)
        if self.particles:
            out["particles"] = [
                {
                    "position": list(p.position),
                    "quaternion": list(p.quaternion),
                    "velocity": list(p.velocity),
                    "angular_velocity": list(p.angular_velocity),
                    "shape": {"semi_axes": list(p.semi_axes), "exponents": list(p.exponents)},
                }
                for p in self.particles
            ]
        return out


class _Section:
    def __init__(self, d: Mapping[str, Any]) -> None:
        self._d = d

    def __getattr__(self, name: str) -> Any:
        try:
            return self._d[name]
        except KeyError:
            raise AttributeError(name) from None


# ---------------------------------------------------------------------------------------------------- loading
def load_config(source: str | Path | Mapping[str, Any]) -> Config:
    """Read and validate a configuration from a TOML file path, TOML text (a string containing a newline) or a
    dict. Raises :class:`ConfigError` (naming the key) for any invalid entry; nothing is written."""
    text: str | None = None
    if isinstance(source, Mapping):
        raw = copy.deepcopy(dict(source))
    else:
        s = str(source)
        if "\n" in s:
            text = s
        else:
            p = Path(s)
            if not p.is_file():
                raise ConfigError("<file>", f"no such config file: {s}")
            text = p.read_text()
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("<file>", f"not valid TOML: {exc}") from None
    return validate(raw, source_text=text)


def validate(raw: Mapping[str, Any], *, source_text: str | None = None) -> Config:
    """Validate a parsed TOML document (see :func:`load_config`).

    A run config must have a ``[run]`` table (its keys may all take their defaults, ``[run]`` alone is enough): an
    empty file, a file of comments or one without ``[run]`` (e.g. a study file, with its ``[study]`` table, or a
    mistyped file name's contents) raises :class:`ConfigError` naming ``run``, for TOML files, TOML text and dicts
    alike (every shipped config and every config dict of the tests has one)."""
    if not isinstance(raw, Mapping):
        raise ConfigError("<root>", "expected a table")
    if "run" not in raw:
        if not raw:
            why = "the config is empty"
        elif "study" in raw:
            why = "this is a study file ([study] table): run it with `sqwarp study`"
        else:
            why = f"no [run] table (tables given: {', '.join(sorted(map(str, raw)))})"
        raise ConfigError("run", f"required: a run config starts with a [run] table; {why}")
    sections: dict[str, dict[str, Any]] = {}
    for sec in raw:
        if sec not in SCHEMA and sec != "particles":
            raise ConfigError(sec, f"unknown section; allowed: {', '.join(sorted([*SCHEMA, 'particles']))}")
    for sec, keys in SCHEMA.items():
        given = raw.get(sec, {})
        if not isinstance(given, Mapping):
            raise ConfigError(sec, f"expected a table, got {given!r}")
        for k in given:
            if k not in keys:
                raise ConfigError(f"{sec}.{k}", f"unknown key; allowed in [{sec}]: {', '.join(sorted(keys))}")
        out = {}
        for k, (check, default, _doc) in keys.items():
            out[k] = check(f"{sec}.{k}", given[k]) if k in given else default
        sections[sec] = out
    # cross-key checks
    mat = sections["material"]
    if mat["curvature_radius_min"] > mat["curvature_radius_max"]:
        raise ConfigError(
            "material.curvature_radius_min",
            f"{mat['curvature_radius_min']:g} exceeds material.curvature_radius_max = {mat['curvature_radius_max']:g}",
        )
    size = sections["domain"]["size"]
    col = sections["column"]
    kind = sections["run"]["kind"]
    particles: tuple[ParticleSpec, ...] = ()
    if kind == "tube":
        tube = sections["tube"]
        if tube["diameter"] >= min(size[0], size[1]):
            raise ConfigError(
                "tube.diameter", f"{tube['diameter']:g} m does not fit the domain {size[0]:g} x {size[1]:g} m"
            )
        if tube["height"] > size[2]:
            raise ConfigError("tube.height", f"{tube['height']:g} m exceeds domain.size[2] = {size[2]:g} m")
    if kind in ("column", "tube"):
        if "particles" in raw:
            raise ConfigError("particles", 'explicit particles need run.kind = "particles"')
    if kind == "column":
        if "particles" in raw:
            raise ConfigError("particles", 'explicit particles need run.kind = "particles"')
        if col["length"] >= size[0]:
            raise ConfigError(
                "column.length", f"{col['length']:g} m must be smaller than domain.size[0] = {size[0]:g} m"
            )
        if col["height"] > size[2]:
            raise ConfigError("column.height", f"{col['height']:g} m exceeds domain.size[2] = {size[2]:g} m")
    elif kind == "particles":
        plist = raw.get("particles")
        if not isinstance(plist, list) or not plist:
            raise ConfigError("particles", 'run.kind = "particles" needs a non-empty [[particles]] list')
        particles = tuple(_particle(f"particles[{k}]", p, sections["shape"]) for k, p in enumerate(plist))
    cfg = Config(sections=sections, particles=particles, source=source_text, raw=dict(raw))
    _check_time_step(cfg)
    if particles:
        _check_particles_geometry(cfg)
    if kind == "column":
        _check_column_fits(cfg)
        prepared = cfg.sections["column"]["prepared"]
        if prepared and not Path(prepared).is_file():
            raise ConfigError("column.prepared", f"no such file: {prepared}")
    if kind == "tube" and 2.0 * column_shape(cfg).bounding_radius > cfg.sections["tube"]["diameter"]:
        raise ConfigError("tube.diameter", "narrower than one particle")
    return cfg


def _particle(key: str, p: Any, shape_defaults: Mapping[str, Any]) -> ParticleSpec:
    if not isinstance(p, Mapping):
        raise ConfigError(key, f"expected a table, got {p!r}")
    for k in p:
        if k not in PARTICLE_KEYS:
            raise ConfigError(f"{key}.{k}", f"unknown key; allowed: {', '.join(sorted(PARTICLE_KEYS))}")
    if "position" not in p:
        raise ConfigError(f"{key}.position", "required")
    pos = _vec(3)(f"{key}.position", p["position"])
    quat = _vec(4)(f"{key}.quaternion", p.get("quaternion", [0.0, 0.0, 0.0, 1.0]))
    qn = math.sqrt(sum(c * c for c in quat))
    if qn < 1e-12:
        raise ConfigError(f"{key}.quaternion", "must be non-zero (x, y, z, w)")
    quat = tuple(c / qn for c in quat)
    vel = _vec(3)(f"{key}.velocity", p.get("velocity", [0.0, 0.0, 0.0]))
    omg = _vec(3)(f"{key}.angular_velocity", p.get("angular_velocity", [0.0, 0.0, 0.0]))
    sh = p.get("shape", {})
    if not isinstance(sh, Mapping):
        raise ConfigError(f"{key}.shape", f"expected a table, got {sh!r}")
    for k in sh:
        if k not in SHAPE_KEYS:
            raise ConfigError(f"{key}.shape.{k}", f"unknown key; allowed: {', '.join(sorted(SHAPE_KEYS))}")
    if "semi_axes" in sh or "exponents" in sh:
        abc = _vec(3, POS)(f"{key}.shape.semi_axes", sh.get("semi_axes"))
        mn = _vec(2, _range(2.0, 64.0))(f"{key}.shape.exponents", sh.get("exponents", [2.0, 2.0]))
    else:
        from sqwarp.shapes import Superquadric

        A = POS(f"{key}.shape.aspect_ratio", sh.get("aspect_ratio", shape_defaults["aspect_ratio"]))
        B = _range(2.0, 64.0)(f"{key}.shape.blockiness", sh.get("blockiness", shape_defaults["blockiness"]))
        d = POS(f"{key}.shape.d_eq", sh.get("d_eq", shape_defaults["d_eq"]))
        s = Superquadric.from_aspect(A, B, d)
        abc, mn = (s.a, s.b, s.c), (s.m, s.n)
    return ParticleSpec(pos, quat, vel, omg, abc, mn)


def column_shape(cfg: Config):
    """The :class:`~sqwarp.shapes.Superquadric` of a column run."""
    from sqwarp.shapes import Superquadric

    s = cfg.sections["shape"]
    return Superquadric.from_aspect(s["aspect_ratio"], s["blockiness"], s["d_eq"])


def particle_shapes(cfg: Config) -> list:
    """One :class:`~sqwarp.shapes.Superquadric` per explicit particle."""
    from sqwarp.shapes import Superquadric

    return [Superquadric(*p.semi_axes, *p.exponents) for p in cfg.particles]


DT_FRACTION = 0.3
"""Largest allowed dt as a fraction of the Rayleigh time (EDEM's range is 0.1-0.4; 0.3 keeps >= ~30 steps per
Hertz contact at the study's impact speeds)."""


HERTZ_STEPS = 20
"""Fewest time steps allowed per Hertz contact of the stiffest clamped radius at 1 m/s."""


def _check_time_step(cfg: Config) -> None:
    shapes = particle_shapes(cfg) if cfg.particles else [column_shape(cfg)]
    mat = cfg.sections["material"]
    limit = DT_FRACTION * min(rayleigh_time(s, mat) for s in shapes)
    dt = cfg.sections["time"]["dt"]
    if dt > limit:
        raise ConfigError(
            "time.dt",
            f"{dt:g} s is above the stability limit {limit:.3g} s "
            f"({DT_FRACTION:g} x the Rayleigh time of the smallest semi-axis)",
        )
    tc = min(hertz_duration(s, mat) for s in shapes)
    if dt > tc / HERTZ_STEPS:
        raise ConfigError(
            "time.dt",
            f"{dt:g} s resolves the stiffest Hertz contact (t_c = {tc:.3g} s at 1 m/s with R* at the clamp "
            f"material.curvature_radius_max) with fewer than {HERTZ_STEPS} steps; use dt <= {tc / HERTZ_STEPS:.3g} s",
        )


def _check_column_fits(cfg: Config) -> None:
    s = column_shape(cfg)
    col, size = cfg.sections["column"], cfg.sections["domain"]["size"]
    need = 2.0 * s.bounding_radius * col["spacing_factor"]
    if col["length"] < need or size[1] < need:
        raise ConfigError(
            "column.length",
            f"the column ({col['length']:g} x {size[1]:g} m) is narrower than one particle ({need:.3g} m)",
        )


def _check_particles_geometry(cfg: Config) -> None:
    """Explicit particles: inside the box (support extents along the axes) and not overlapping each other
    (bounding-sphere pairs checked exactly with the narrow phase on the CPU)."""
    import numpy as np

    from sqwarp.shapes import Superquadric

    size = cfg.sections["domain"]["size"]
    ps = cfg.particles
    x = np.array([p.position for p in ps], np.float64)
    q = np.array([p.quaternion for p in ps], np.float64)
    shapes = [Superquadric(*p.semi_axes, *p.exponents) for p in ps]
    from sqwarp.quat import rotation_matrices

    R = rotation_matrices(q)
    for k, (s, Rk) in enumerate(zip(shapes, R)):
        for ax in range(3):
            e = np.zeros(3)
            e[ax] = 1.0
            ext_hi = float(s.support_height(Rk.T @ e))
            ext_lo = float(s.support_height(-(Rk.T @ e)))
            if x[k, ax] + ext_hi > size[ax] + 1e-12 or x[k, ax] - ext_lo < -1e-12:
                raise ConfigError(
                    f"particles[{k}].position",
                    f"particle extends outside the domain along axis {'xyz'[ax]} "
                    f"([{x[k, ax] - ext_lo:.4g}, {x[k, ax] + ext_hi:.4g}] m, domain [0, {size[ax]:g}] m)",
                )
    rb = np.array([s.bounding_radius for s in shapes])
    ii, jj = np.triu_indices(len(ps), 1)
    close = np.linalg.norm(x[jj] - x[ii], axis=1) < rb[ii] + rb[jj]
    ii, jj = ii[close], jj[close]
    if len(ii) == 0:
        return
    from sqwarp.geometry import pair_overlaps

    ov = pair_overlaps(x, q, shapes, ii, jj)
    bad = np.nonzero(ov > 0.0)[0]
    if len(bad):
        k = int(bad[0])
        raise ConfigError(
            f"particles[{jj[k]}].position",
            f"overlaps particles[{ii[k]}] by {ov[k]:.3g} m (explicit particles must not overlap)",
        )


# ------------------------------------------------------------------------------------------------ schema docs
_DOC_DEFAULTS = {"material.wall_youngs_modulus": "(the particles')"}
"""Defaults shown in words in the docs (where the schema's default is a placeholder such as None)."""


def schema_markdown() -> str:
    """The key tables of ``docs/config.md`` (one per section: key, default, meaning), generated from
    :data:`SCHEMA`; :func:`write_schema_docs` rewrites them in place
    (``python -c "from sqwarp.config import write_schema_docs; write_schema_docs('docs/config.md')"``)."""
    out: list[str] = []
    for sec, keys in SCHEMA.items():
        out += [f"## [{sec}]", "", "| key | default | meaning |", "|---|---|---|"]
        for k, (_check, default, doc) in keys.items():
            name = f"{sec}.{k}"
            shown = _DOC_DEFAULTS.get(name, f'"{default}"' if isinstance(default, str) else str(default))
            out.append(f"| `{name}` | {shown} | {doc} |")
        out.append("")
    return "\n".join(out)


def write_schema_docs(path: str | Path) -> None:
    """Replace the key tables of the markdown file ``path`` (from ``## [run]`` to the ``## [[particles]]``
    section) by :func:`schema_markdown`."""
    p = Path(path)
    text = p.read_text()
    first = f"## [{next(iter(SCHEMA))}]"
    i0, i1 = text.index(first), text.index("## [[particles]]")
    p.write_text(text[:i0] + schema_markdown() + "\n" + text[i1:])


# ------------------------------------------------------------------------------------------------ TOML writer
def dumps_toml(d: Mapping[str, Any]) -> str:
    """Minimal TOML writer for the resolved config (tables of scalars and lists, arrays of tables)."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, Mapping):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        raise TypeError(type(v))

    lines: list[str] = []
    for sec, body in d.items():
        if isinstance(body, list):
            for item in body:
                lines.append(f"[[{sec}]]")
                lines += [f"{k} = {val(v)}" for k, v in item.items()]
                lines.append("")
            continue
        lines.append(f"[{sec}]")
        lines += [f"{k} = {val(v)}" for k, v in body.items()]
        lines.append("")
    return "\n".join(lines)


__all__ = [
    "Config",
    "ConfigError",
    "ParticleSpec",
    "SCHEMA",
    "load_config",
    "validate",
    "dumps_toml",
    "schema_markdown",
    "write_schema_docs",
]
