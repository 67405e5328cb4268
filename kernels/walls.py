# SPDX-License-Identifier: Apache-2.0
"""Plane walls: analytic superquadric-plane contact through the support point, the Hertz-Mindlin law of
``contact_force.py`` with the wall's constants, and prescribed wall motion.

A wall is a plane through ``point`` with unit ``normal`` pointing into the domain. A particle's deepest point is
its support point along ``-normal`` (closed form, ``superquadric.support``); the overlap is that point's depth
below the plane. The wall has infinite mass and curvature radius, so ``m* = m`` and ``R*`` is the particle's
clamped curvature radius at the support point (MFiX's convention). An optional lower edge
``(p - point) . edge_dir >= edge_min`` (at the contact point) bounds the plane, which makes a liftable gate.
Walls move by ``velocity`` [m/s]; an inactive wall (``active = 0``) exerts nothing.

A cylinder wall (``kind = "cylinder"``: axis through ``point`` along ``normal``, ``radius``) holds particles
inside it (the Man et al. tube). Its deepest point is where the particle's surface normal is radial, found by a
short fixed-point iteration on the support point; the concave wall's curvature enters ``R*`` as
``1/R* = 1/R_particle - 1/R_cylinder``.
"""

from __future__ import annotations

import numpy as np
import warp as wp
from sqwarp.kernels.contact_force import ContactLaw, clamp_radius, contact_radius, hertz_mindlin, rolling_torque
from sqwarp.kernels.superquadric import mean_curvature, shape_funcs

_KERNELS: dict = {}

KIND_PLANE = 0
KIND_CYLINDER = 1


def make_wall_kernel(exponents: tuple[float, float] | None):
    """Particle-wall force kernel for one exponent class (cached)."""
    if exponents in _KERNELS:
        return _KERNELS[exponents]
    sf = shape_funcs(exponents)

    @wp.kernel(enable_backward=False)
    def wall_forces(
        x: wp.array(dtype=wp.vec3),
        q: wp.array(dtype=wp.quat),
        v: wp.array(dtype=wp.vec3),
        w: wp.array(dtype=wp.vec3),
        semi_axes: wp.array(dtype=wp.vec3),
        exponents_: wp.array(dtype=wp.vec2),
        bounding_radius: wp.array(dtype=float),
        equivalent_radius: wp.array(dtype=float),
        mass: wp.array(dtype=float),
        wall_point: wp.array(dtype=wp.vec3),
        wall_normal: wp.array(dtype=wp.vec3),
        wall_velocity: wp.array(dtype=wp.vec3),
        wall_edge_dir: wp.array(dtype=wp.vec3),
        wall_edge_min: wp.array(dtype=float),
        wall_active: wp.array(dtype=wp.int32),
        wall_kind: wp.array(dtype=wp.int32),
        wall_radius: wp.array(dtype=float),
        law: ContactLaw,
        dt: float,
        hist_xi: wp.array(dtype=wp.vec3),
        hist_es: wp.array(dtype=float),
        hist_rs: wp.array(dtype=float),
        # outputs
        f: wp.array(dtype=wp.vec3),
        torque: wp.array(dtype=wp.vec3),
        dissipated: wp.array(dtype=wp.float64),
        wall_contact: wp.array(dtype=wp.int8),
        wall_normal_force: wp.array(dtype=float),
        wall_elastic: wp.array(dtype=float),
        wall_work: wp.array(dtype=wp.float64),
    ):
        i = wp.tid()
        nw = wall_point.shape[0]
        xi_ = x[i]
        rb = bounding_radius[i]
        fsum = wp.vec3(0.0)
        tsum = wp.vec3(0.0)
        dsum = float(0.0)
        wsum = float(0.0)
        any_touch = int(0)
        for k in range(nw):
            h = i * nw + k
            nrm = wall_normal[k]
            P = wall_point[k]
            touching = int(0)
            cyl = wall_kind[k] == KIND_CYLINDER
            Rc = wall_radius[k]
            rel = xi_ - P
            # cheap rejection with the bounding sphere: distance to the plane, or to the cylinder surface
            gap = wp.dot(rel, nrm)
            if cyl:
                gap = Rc - wp.length(rel - nrm * wp.dot(rel, nrm))
            if wall_active[k] != 0 and gap < rb:
                R = wp.quat_to_matrix(q[i])
                abc = semi_axes[i]
                mn = exponents_[i]
                n_in = nrm  # unit normal into the domain at the contact (towards the particle)
                if cyl:
                    # inside a cylinder (axis nrm through P): the deepest point is where the surface normal is
                    # radial; a fixed-point iteration on the radial direction of the support point converges in
                    # a few steps because the particle is small against the cylinder radius
                    rp = rel - nrm * wp.dot(rel, nrm)
                    u = wp.vec3(1.0, 0.0, 0.0)
                    if wp.length(rp) > 1.0e-12:
                        u = wp.normalize(rp)
                    for _it in range(4):
                        sb0 = sf.support(wp.transpose(R) * u, abc, mn)
                        s0 = xi_ + R * sb0 - P
                        sp = s0 - nrm * wp.dot(s0, nrm)
                        if wp.length(sp) > 1.0e-12:
                            u = wp.normalize(sp)
                    n_in = -u
                sb = sf.support(wp.transpose(R) * (-n_in), abc, mn)
                s = xi_ + R * sb
                delta = -wp.dot(s - P, nrm)
                if cyl:
                    sr = (s - P) - nrm * wp.dot(s - P, nrm)
                    delta = wp.length(sr) - Rc
                c = s + n_in * (0.5 * delta)
                if delta > 0.0 and wp.dot(c - P, wall_edge_dir[k]) >= wall_edge_min[k]:
                    touching = 1
                    NN, g, H = sf.gauge_hess(sb, abc, mn)
                    kc = wp.abs(mean_curvature(g, H))
                    if cyl:
                        # concave wall: 1/R* = 1/R_particle - 1/R_cylinder
                        kc = wp.max(kc - 1.0 / Rc, 0.0)
                    r_star = clamp_radius(1.0 / wp.max(kc, 1.0e-30), equivalent_radius[i], law)
                    if law.radius_at_onset != 0:
                        r_star = contact_radius(r_star, hist_rs[h], law)
                    r = c - xi_
                    vc = v[i] + wp.cross(w[i], r) - wall_velocity[k]
                    vn = wp.dot(vc, n_in)
                    vt = vc - n_in * vn
                    fn, ft, hx, es, diss, el = hertz_mindlin(
                        delta, vn, vt, n_in, hist_xi[h], hist_es[h], r_star, mass[i], dt, law
                    )
                    hist_xi[h] = hx
                    hist_es[h] = es
                    if law.radius_at_onset != 0:
                        hist_rs[h] = r_star
                    fc = n_in * fn + ft
                    req = equivalent_radius[i]
                    mr, dr = rolling_torque(w[i], fn, r_star, 0.4 * mass[i] * req * req, dt, law)
                    fsum = fsum + fc
                    tsum = tsum + wp.cross(r, fc) + mr
                    dsum = dsum + diss + dr
                    # work done on the particle by a moving wall (the dissipation above uses the relative
                    # velocity, so this closes the energy balance of a lifted tube or a pushed gate)
                    wsum = wsum + wp.dot(fc, wall_velocity[k]) * dt
                    wall_normal_force[h] = fn
                    wall_elastic[h] = el
                    wall_contact[h] = wp.int8(1)
                    any_touch = 1
            if touching == 0 and wall_contact[h] != wp.int8(0):
                # a contact just ended: clear its history and outputs. Entries whose flag is already 0 are clear
                # (the flag is saved and restored with the histories: Solver._persistent_arrays), so most entries,
                # far from their wall, cost a 1-byte read and no writes
                hist_xi[h] = wp.vec3(0.0)
                hist_es[h] = 0.0
                if law.radius_at_onset != 0:
                    hist_rs[h] = 0.0
                wall_normal_force[h] = 0.0
                wall_elastic[h] = 0.0
                wall_contact[h] = wp.int8(0)
        if any_touch != 0:
            # only this thread adds wall terms to particle i, and a particle touching no wall adds zeros
            wp.atomic_add(f, i, fsum)
            wp.atomic_add(torque, i, tsum)
            wp.atomic_add(dissipated, i, wp.float64(dsum))
            wall_work[i] = wall_work[i] + wp.float64(wsum)

    _KERNELS[exponents] = wall_forces
    return wall_forces


@wp.kernel(enable_backward=False)
def move_walls(
    wall_velocity: wp.array(dtype=wp.vec3),
    dt: float,
    # outputs
    wall_point: wp.array(dtype=wp.vec3),
):
    k = wp.tid()
    wall_point[k] = wall_point[k] + wall_velocity[k] * dt


class WallArrays:
    """Device arrays of W plane walls and the per-(particle, wall) contact history (N * W entries)."""

    def __init__(self, walls, particle_count: int, device: str) -> None:
        self.device = device
        self.count = len(walls)
        W = max(self.count, 1)

        def vec(name, default=(0.0, 0.0, 0.0)):
            a = np.array([getattr(wl, name) for wl in walls] or [default], np.float32).reshape(-1, 3)
            return wp.array(a, dtype=wp.vec3, device=device)

        normals = np.array([wl.normal for wl in walls] or [(0.0, 0.0, 1.0)], np.float64).reshape(-1, 3)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        self.point = vec("point")
        self.normal = wp.array(normals.astype(np.float32), dtype=wp.vec3, device=device)
        self.velocity = vec("velocity")
        self.edge_dir = vec("edge_dir")
        self.edge_min = wp.array(
            np.array([wl.edge_min for wl in walls] or [-1.0], np.float32), dtype=float, device=device
        )
        self.active = wp.array(
            np.array([1 if wl.active else 0 for wl in walls] or [0], np.int32), dtype=wp.int32, device=device
        )
        kinds = [KIND_CYLINDER if getattr(wl, "kind", "plane") == "cylinder" else KIND_PLANE for wl in walls]
        self.kind = wp.array(np.array(kinds or [0], np.int32), dtype=wp.int32, device=device)
        self.radius = wp.array(
            np.array([getattr(wl, "radius", 0.0) for wl in walls] or [0.0], np.float32),
            dtype=float,
            device=device,
        )
        n = particle_count * W
        self.hist_xi = wp.zeros(n, dtype=wp.vec3, device=device)
        self.hist_es = wp.zeros(n, dtype=float, device=device)
        self._n = n
        self.hist_rs = wp.zeros(0, dtype=float, device=device)
        """Contact radius R* kept from each contact's onset (``Material.curvature_radius_update = "onset"``) [m],
        shape (N * W,) under that rule (:meth:`set_onset_radius`), else empty (the kernel touches it only then)."""
        self.contact = wp.zeros(n, dtype=wp.int8, device=device)
        """1 where particle i touches wall k (entry ``i * W + k``), else 0; int8 (1 B per entry), shape (N * W,)."""
        self.normal_force = wp.zeros(n, dtype=float, device=device)
        self.elastic = wp.zeros(n, dtype=float, device=device)
        self.work = wp.zeros(particle_count, dtype=wp.float64, device=device)
        """Work done on each particle by moving walls since the start [J], float64, shape (N,)."""
        # a model without walls launches over a zero-length view so the kernel loop does nothing
        if self.count == 0:
            self.point = self.point[:0]

    def set_onset_radius(self, on: bool) -> None:
        """Allocate (``on``) or release ``hist_rs``, zeroed either way (host-side; recapture a graph after it)."""
        self.hist_rs = wp.zeros(self._n if on else 0, dtype=float, device=self.device)


def launch_wall_forces(kernel, model, state, walls: WallArrays, law: ContactLaw, dt: float) -> None:
    """Add the wall contact forces and torques of every particle to ``state.f``/``state.t``."""
    if walls.count == 0 or model.particle_count == 0:
        return
    wp.launch(
        kernel,
        dim=model.particle_count,
        inputs=[
            state.x,
            state.q,
            state.v,
            state.w,
            model.semi_axes,
            model.exponents,
            model.bounding_radius,
            model.equivalent_radius,
            model.mass,
            walls.point,
            walls.normal,
            walls.velocity,
            walls.edge_dir,
            walls.edge_min,
            walls.active,
            walls.kind,
            walls.radius,
            law,
            float(dt),
            walls.hist_xi,
            walls.hist_es,
            walls.hist_rs,
        ],
        outputs=[state.f, state.t, state.dissipated, walls.contact, walls.normal_force, walls.elastic, walls.work],
        device=model.device,
    )


def launch_move_walls(walls: WallArrays, dt: float) -> None:
    """Advance every wall by its velocity over ``dt``."""
    if walls.count == 0:
        return
    wp.launch(
        move_walls,
        dim=walls.count,
        inputs=[walls.velocity, float(dt)],
        outputs=[walls.point],
        device=walls.device,
    )
