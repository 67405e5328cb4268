# SPDX-License-Identifier: Apache-2.0
"""Static description of a DEM system: per-particle constants, material, contact-law options and walls
(Newton's ``Model`` pattern). Built on the host, stored as ``wp.array``s on one device."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from sqwarp.physics import rayleigh_time
from sqwarp.shapes import Superquadric

CURVATURE_RADIUS_UPDATES = ("step", "onset")
"""Values of :attr:`Material.curvature_radius_update`."""


@dataclass(frozen=True)
class Material:
    """Particle material and the contact law's parameters (SI units).

    ``restitution`` is the *input* coefficient e mapped to the Hertz damping ratio
    beta = ln e / sqrt(ln^2 e + pi^2) (Tsuji/LIGGGHTS form). With ``clamp_tension`` (the default) the normal
    force is clamped at zero, so no contact pulls; for one head-on Hertz impact this realises a larger
    restitution than e (0.5 -> 0.550, 0.2 -> 0.325; docs/references.md, [D2]). With
    ``clamp_tension=False`` the realised restitution equals e.
    """

    density: float = 2500.0
    """Particle density [kg/m^3]."""
    youngs_modulus: float = 1.0e6
    """Young's modulus E [Pa]."""
    poisson_ratio: float = 0.2
    """Poisson ratio nu [-]."""
    restitution: float = 0.5
    """Particle-particle restitution coefficient e in (0, 1] [-]."""
    friction: float = 0.5
    """Particle-particle Coulomb friction coefficient mu [-]."""
    wall_friction: float = 0.5
    """Particle-wall Coulomb friction coefficient [-]."""
    wall_restitution: float = 0.5
    """Particle-wall restitution coefficient [-]."""
    wall_youngs_modulus: float | None = None
    """Wall Young's modulus [Pa]; ``None`` means the particle's; ``math.inf`` a rigid wall."""
    wall_poisson_ratio: float | None = None
    """Wall Poisson ratio; ``None`` means the particle's."""
    clamp_tension: bool = True
    """Clamp the normal contact force at zero (no attraction from damping while separating)."""
    curvature_radius_min: float = 0.3
    """Lower clamp of each particle's contact curvature radius, in units of its volume-equivalent radius."""
    curvature_radius_max: float = 10.0
    """Upper clamp of each particle's contact curvature radius, in units of its volume-equivalent radius."""
    curvature_radius_update: str = "step"
    """When the contact radius R* is evaluated: ``"step"`` (MFiX's rule, the default) from the curvature at the
    current contact points every step; ``"onset"`` once, at a contact's first touching step, and kept until it
    ends (particle-particle and wall contacts). ``"step"`` lets the Hertz stiffness change within a contact, so the
    elastic force does net work when the contact points move over regions of different curvature (blocky bodies:
    faces against edges); ``"onset"`` makes the normal force a potential force (with the common-normal geometry,
    ``Solver(contact_geometry="common_normal")``, frictionless undamped collisions conserve energy)."""
    rolling_friction: float = 0.0
    """Rolling-resistance coefficient (constant directional torque model, off by default) [-]."""

    def __post_init__(self) -> None:
        if self.curvature_radius_update not in CURVATURE_RADIUS_UPDATES:
            raise ValueError(
                f"curvature_radius_update must be one of {', '.join(map(repr, CURVATURE_RADIUS_UPDATES))}, "
                f"got {self.curvature_radius_update!r}"
            )

    def effective(self) -> dict[str, float]:
        """Pair constants of the Hertz-Mindlin law: E* and G* for particle-particle and particle-wall pairs [Pa],
        and the damping factors sqrt(5) |beta| for both (see ``kernels/contact_force.py``)."""
        E, nu = self.youngs_modulus, self.poisson_ratio
        Ew = E if self.wall_youngs_modulus is None else self.wall_youngs_modulus
        nuw = nu if self.wall_poisson_ratio is None else self.wall_poisson_ratio
        G = E / (2.0 * (1.0 + nu))
        e_pp = 1.0 / ((1 - nu**2) / E * 2.0)
        g_pp = 1.0 / (2.0 * (2.0 - nu) * (1.0 + nu) / E * 2.0)
        inv_e_w = (1 - nu**2) / E + (0.0 if math.isinf(Ew) else (1 - nuw**2) / Ew)
        inv_g_w = 2.0 * (2.0 - nu) * (1.0 + nu) / E + (0.0 if math.isinf(Ew) else 2.0 * (2.0 - nuw) * (1.0 + nuw) / Ew)
        return {
            "E_star": e_pp,
            "G_star": g_pp,
            "E_star_wall": 1.0 / inv_e_w,
            "G_star_wall": 1.0 / inv_g_w,
            "G": G,
            "damping": damping_factor(self.restitution),
            "damping_wall": damping_factor(self.wall_restitution),
        }


def damping_factor(e: float) -> float:
    """sqrt(5) |beta| with beta = ln e / sqrt(ln^2 e + pi^2): the Hertz damping coefficient is
    ``damping * sqrt(K m*) * delta^(1/4)`` with K = 4/3 E* sqrt(R*) (Tsuji et al. 1992; docs/references.md)."""
    if not (0.0 < e <= 1.0):
        raise ValueError(f"restitution must lie in (0, 1], got {e}")
    if e == 1.0:
        return 0.0
    le = math.log(e)
    return math.sqrt(5.0) * abs(le) / math.sqrt(le * le + math.pi**2)


@dataclass
class PlaneWall:
    """An infinite plane (optionally bounded below along ``edge_dir``) that pushes particles towards +normal.

    A contact is counted only where ``(p - point) . edge_dir >= edge_min`` at the contact point p, which lets a
    gate end at a lower edge that can be lifted. Units: m, m/s.
    """

    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    edge_dir: tuple[float, float, float] = (0.0, 0.0, 0.0)
    edge_min: float = -1.0
    active: bool = True
    name: str = ""
    kind: str = "plane"
    """``"plane"``, or ``"cylinder"`` (see :class:`CylinderWall`)."""
    radius: float = 0.0
    """Cylinder radius [m] (cylinders only)."""


def CylinderWall(
    center: tuple[float, float, float],
    radius: float,
    *,
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    edge_min: float = 0.0,
    name: str = "tube",
) -> PlaneWall:
    """A cylinder of ``radius`` [m] around the axis through ``center`` that keeps particles inside. Its lower end
    is at ``center`` (contacts count where the contact point is at least ``edge_min`` above it along the axis),
    so moving it along the axis lifts it off the particles below."""
    return PlaneWall(
        point=center,
        normal=axis,
        velocity=velocity,
        edge_dir=axis,
        edge_min=edge_min,
        name=name,
        kind="cylinder",
        radius=float(radius),
    )


@dataclass
class Model:
    """Per-particle constants and system-wide parameters, device arrays of length N (float32 unless stated).

    Build with :meth:`Model.from_shapes`.
    """

    particle_count: int
    device: str
    shapes: list[Superquadric]
    semi_axes: wp.array
    """Semi-axes (a, b, c) [m], (N,), vec3."""
    exponents: wp.array
    """Exponents (m, n) [-], (N,), vec2."""
    bounding_radius: wp.array
    """Exact bounding-sphere radius about the centre [m], (N,), float32."""
    equivalent_radius: wp.array
    """Volume-equivalent sphere radius r_v [m], (N,), float32 (sets the curvature-radius clamp)."""
    mass: wp.array
    """Mass [kg], (N,), float32."""
    inv_mass: wp.array
    """1 / mass [1/kg], (N,), float32."""
    inertia: wp.array
    """Principal moments of inertia (Ixx, Iyy, Izz) in the body frame [kg m^2], (N,), vec3."""
    inv_inertia: wp.array
    """Inverse principal moments [1/(kg m^2)], (N,), vec3."""
    material: Material = field(default_factory=Material)
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    """Gravitational acceleration [m/s^2]."""
    walls: list[PlaneWall] = field(default_factory=list)
    lock_rotation: bool = False
    """If true, the integrator keeps orientations fixed and angular velocities zero."""
    exponent_class: tuple[float, float] | None = None
    """Common (m, n) of all particles (kernels specialise on it), or None for mixed exponents."""
    all_spheres: bool = False
    """True if every particle is a sphere (``a = b = c``, ``m = n = 2``): the solver then uses the closed-form
    sphere contact geometry instead of the deepest-point iterations (``Solver(closed_form_spheres=...)``)."""

    @staticmethod
    def from_shapes(
        shapes: Sequence[Superquadric],
        *,
        material: Material | None = None,
        device: str | None = None,
        gravity: Sequence[float] = (0.0, 0.0, -9.81),
        walls: Sequence[PlaneWall] = (),
    ) -> Model:
        """Build a model of ``len(shapes)`` particles, one :class:`Superquadric` each (the same object may be
        repeated), with the material's density."""
        mat = material or Material()
        dev = str(wp.get_device(device))
        shapes = list(shapes)
        n = len(shapes)
        sa = np.array([[s.a, s.b, s.c] for s in shapes], np.float64).reshape(n, 3)
        ex = np.array([[s.m, s.n] for s in shapes], np.float64).reshape(n, 2)
        # closed forms are evaluated once per distinct shape
        cache: dict[tuple, tuple] = {}
        rb = np.empty(n)
        rv = np.empty(n)
        mass = np.empty(n)
        inertia = np.empty((n, 3))
        for k, s in enumerate(shapes):
            key = (s.a, s.b, s.c, s.m, s.n)
            if key not in cache:
                cache[key] = (
                    s.bounding_radius,
                    s.equivalent_radius,
                    s.volume * mat.density,
                    np.asarray(s.inertia(mat.density)),
                )
            rb[k], rv[k], mass[k], inertia[k] = cache[key]
        from sqwarp.kernels.superquadric import exponent_class

        def arr(a, dt):
            return wp.array(np.asarray(a, np.float32), dtype=dt, device=dev)

        return Model(
            particle_count=n,
            device=dev,
            shapes=shapes,
            semi_axes=arr(sa, wp.vec3),
            exponents=arr(ex, wp.vec2),
            bounding_radius=arr(rb, wp.float32),
            equivalent_radius=arr(rv, wp.float32),
            mass=arr(mass, wp.float32),
            inv_mass=arr(1.0 / mass, wp.float32),
            inertia=arr(inertia, wp.vec3),
            inv_inertia=arr(1.0 / inertia, wp.vec3),
            material=mat,
            gravity=tuple(float(g) for g in gravity),
            walls=list(walls),
            exponent_class=exponent_class(ex) if n else None,
            all_spheres=bool(n) and bool(np.all(ex == 2.0)) and bool(np.all(sa == sa[:, :1])),
        )

    @property
    def max_bounding_radius(self) -> float:
        """Largest bounding radius of all particles [m] (host value)."""
        return max((s.bounding_radius for s in set(self.shapes)), default=0.0)

    @property
    def min_semi_axis(self) -> float:
        """Smallest semi-axis of all particles [m] (sets the Rayleigh time step)."""
        return min((min(s.a, s.b, s.c) for s in set(self.shapes)), default=0.0)

    def rayleigh_time_step(self) -> float:
        """Rayleigh time dt_R = pi R sqrt(rho/G) / (0.1631 nu + 0.8766) with R the smallest semi-axis of all
        particles [s] (LIGGGHTS' superquadric convention; docs/references.md, [D5])."""
        mat = self.material
        props = {"youngs_modulus": mat.youngs_modulus, "poisson_ratio": mat.poisson_ratio, "density": mat.density}
        return min(rayleigh_time(s, props) for s in set(self.shapes))
