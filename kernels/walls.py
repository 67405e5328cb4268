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
from sqwarp.kernels.bundles import Particles, ParticleState, Walls, bundle
from sqwarp.kernels.contact_force import ContactLaw, clamp_radius, contact_radius, hertz_mindlin, rolling_torque
from sqwarp.kernels.superquadric import mean_curvature, shape_funcs

_KERNELS: dict = {}

KIND_PLANE = 0
KIND_CYLINDER = 1


@wp.func
def used_slots(walls: Walls, base: int) -> int:
    """Wall-contact slots in use of the particle whose slots start at entry ``base``."""
    used = int(0)
    for s_ in range(walls.slots):
        if walls.slot_wall[base + s_] != wp.int8(0):
            used = used + 1
    return used


@wp.func
def wall_gap(rel: wp.vec3, nrm: wp.vec3, cyl: bool, Rc: float) -> float:
    """Distance [m] of a particle's centre, at ``rel`` from the wall's point, to a plane wall with normal ``nrm``
    or (``cyl``) to the surface of a cylinder wall of axis ``nrm`` and radius ``Rc``, positive on the domain's
    side: compared with the bounding radius, a cheap rejection."""
    gap = wp.dot(rel, nrm)
    if cyl:
        gap = Rc - wp.length(rel - nrm * wp.dot(rel, nrm))
    return gap


@wp.func
def contact_slot(walls: Walls, base: int, k: int):
    """The slot of the particle's contact with wall ``k`` (its slots start at entry ``base``): the one holding
    wall k, else (a new contact) the first free one, whose history is clear, claimed for it; -1 where none is
    free. Returns (slot entry, 1 if claimed now else 0)."""
    h = int(-1)
    free = int(-1)
    for s_ in range(walls.slots):
        sw = int(walls.slot_wall[base + s_])
        if sw == k + 1:
            h = base + s_
        if sw == 0 and free < 0:
            free = base + s_
    claimed = int(0)
    if h < 0 and free >= 0:
        h = free
        walls.slot_wall[h] = wp.int8(k + 1)
        claimed = 1
    return h, claimed


@wp.func
def release_slot(walls: Walls, base: int, k: int, law: ContactLaw) -> int:
    """Free (cleared) the slot holding wall ``k`` of the particle whose slots start at ``base``, a contact that
    just ended: free slots are clear (the slot table is saved and restored with the histories,
    ``Contacts.state_dict``). Returns the slots freed (0 or 1)."""
    freed = int(0)
    for s_ in range(walls.slots):
        hs = base + s_
        if int(walls.slot_wall[hs]) == k + 1:
            walls.hist_xi[hs] = wp.vec3(0.0)
            walls.hist_es[hs] = 0.0
            if law.radius_at_onset != 0:
                walls.hist_rs[hs] = 0.0
            walls.normal_force[hs] = 0.0
            walls.elastic[hs] = 0.0
            walls.slot_wall[hs] = wp.int8(0)
            freed = freed + 1
    return freed


def make_wall_kernel(exponents: tuple[float, float] | None):
    """Particle-wall force kernel for one exponent class (cached):
    ``wall_forces(particles, state, walls, law, dt)``, one thread per particle, adding each particle's wall forces,
    torques and dissipation to ``state`` and updating its wall-contact slots and the walls' work on it."""
    if exponents in _KERNELS:
        return _KERNELS[exponents]
    sf = shape_funcs(exponents)

    @wp.func
    def deepest_point(
        xc: wp.vec3, R: wp.mat33, abc: wp.vec3, mn: wp.vec2, P: wp.vec3, nrm: wp.vec3, cyl: bool, Rc: float
    ):
        """The particle's deepest point against a wall (module docstring) for its centre ``xc`` [m], rotation
        ``R``, semi-axes and exponents. Returns (unit normal into the domain at the contact, towards the particle;
        the deepest point in the body frame [m]; the overlap [m], > 0 where it crosses the wall; the contact point
        [m], world, halfway into the overlap)."""
        n_in = nrm
        if cyl:
            # inside a cylinder (axis nrm through P): the deepest point is where the surface normal is radial; a
            # fixed-point iteration on the radial direction of the support point converges in a few steps because
            # the particle is small against the cylinder radius
            rel = xc - P
            rp = rel - nrm * wp.dot(rel, nrm)
            u = wp.vec3(1.0, 0.0, 0.0)
            if wp.length(rp) > 1.0e-12:
                u = wp.normalize(rp)
            for _it in range(4):
                sb0 = sf.support(wp.transpose(R) * u, abc, mn)
                s0 = xc + R * sb0 - P
                sp = s0 - nrm * wp.dot(s0, nrm)
                if wp.length(sp) > 1.0e-12:
                    u = wp.normalize(sp)
            n_in = -u
        sb = sf.support(wp.transpose(R) * (-n_in), abc, mn)
        s = xc + R * sb
        delta = -wp.dot(s - P, nrm)
        if cyl:
            sr = (s - P) - nrm * wp.dot(s - P, nrm)
            delta = wp.length(sr) - Rc
        c = s + n_in * (0.5 * delta)
        return n_in, sb, delta, c

    @wp.func
    def wall_contact_law(
        i: int,
        k: int,
        h: int,
        n_in: wp.vec3,
        sb: wp.vec3,
        delta: float,
        c: wp.vec3,
        xc: wp.vec3,
        abc: wp.vec3,
        mn: wp.vec2,
        cyl: bool,
        Rc: float,
        particles: Particles,
        state: ParticleState,
        walls: Walls,
        law: ContactLaw,
        dt: float,
    ):
        """Contact law of particle ``i`` against wall ``k`` in slot entry ``h`` (-1: no slot free): the history
        read from the slot (a contact without one starts from a clear history and keeps none; counted in
        ``walls.overflow``, and ``Solver.simulate`` reruns the block with more slots), the Hertz-Mindlin law with
        the wall's infinite mass and curvature radius, and the slot's new history and outputs stored. Returns the
        contact force on the particle [N], its lever arm from the centre [m], the rolling torque [N m], and the
        energies dissipated by the law and by rolling resistance [J]."""
        xi_old = wp.vec3(0.0)
        es_old = float(0.0)
        rs_old = float(0.0)
        if h >= 0:
            xi_old = walls.hist_xi[h]
            es_old = walls.hist_es[h]
            if law.radius_at_onset != 0:
                rs_old = walls.hist_rs[h]
        else:
            wp.atomic_add(walls.overflow, 0, 1)
        NN, g, H = sf.gauge_hess(sb, abc, mn)
        kc = wp.abs(mean_curvature(g, H))
        if cyl:
            # concave wall: 1/R* = 1/R_particle - 1/R_cylinder
            kc = wp.max(kc - 1.0 / Rc, 0.0)
        r_star = clamp_radius(1.0 / wp.max(kc, 1.0e-30), particles.equivalent_radius[i], law)
        if law.radius_at_onset != 0:
            r_star = contact_radius(r_star, rs_old, law)
        r = c - xc
        vc = state.v[i] + wp.cross(state.w[i], r) - walls.velocity[k]
        vn = wp.dot(vc, n_in)
        vt = vc - n_in * vn
        mass = particles.mass[i]
        fn, ft, hx, es, diss, el = hertz_mindlin(delta, vn, vt, n_in, xi_old, es_old, r_star, mass, dt, law)
        fc = n_in * fn + ft
        req = particles.equivalent_radius[i]
        mr, dr = rolling_torque(state.w[i], fn, r_star, 0.4 * mass * req * req, dt, law)
        if h >= 0:
            walls.hist_xi[h] = hx
            walls.hist_es[h] = es
            if law.radius_at_onset != 0:
                walls.hist_rs[h] = r_star
            walls.normal_force[h] = fn
            walls.elastic[h] = el
        return fc, r, mr, diss, dr

    @wp.kernel(enable_backward=False)
    def wall_forces(particles: Particles, state: ParticleState, walls: Walls, law: ContactLaw, dt: float):
        i = wp.tid()
        xc = state.x[i]
        rb = particles.bounding_radius[i]
        fsum = wp.vec3(0.0)
        tsum = wp.vec3(0.0)
        dsum = float(0.0)
        wsum = float(0.0)
        any_touch = int(0)
        base = i * walls.slots
        # slots in use (a particle far from every wall has none: its walls then cost no slot reads)
        used = used_slots(walls, base)
        for k in range(walls.point.shape[0]):
            nrm = walls.normal[k]
            P = walls.point[k]
            touching = int(0)
            cyl = walls.kind[k] == KIND_CYLINDER
            Rc = walls.radius[k]
            if walls.active[k] != 0 and wall_gap(xc - P, nrm, cyl, Rc) < rb:
                R = wp.quat_to_matrix(state.q[i])
                abc = particles.semi_axes[i]
                mn = particles.exponents[i]
                n_in, sb, delta, c = deepest_point(xc, R, abc, mn, P, nrm, cyl, Rc)
                if delta > 0.0 and wp.dot(c - P, walls.edge_dir[k]) >= walls.edge_min[k]:
                    touching = 1
                    h, claimed = contact_slot(walls, base, k)
                    used = used + claimed
                    fc, r, mr, diss, dr = wall_contact_law(
                        i, k, h, n_in, sb, delta, c, xc, abc, mn, cyl, Rc, particles, state, walls, law, dt
                    )
                    fsum = fsum + fc
                    tsum = tsum + wp.cross(r, fc) + mr
                    dsum = dsum + diss + dr
                    # work done on the particle by a moving wall (the dissipation above uses the relative
                    # velocity, so this closes the energy balance of a lifted tube or a pushed gate)
                    wsum = wsum + wp.dot(fc, walls.velocity[k]) * dt
                    any_touch = 1
            if touching == 0 and used > 0:
                used = used - release_slot(walls, base, k, law)
        if any_touch != 0:
            # only this thread adds wall terms to particle i, and a particle touching no wall adds zeros
            wp.atomic_add(state.f, i, fsum)
            wp.atomic_add(state.t, i, tsum)
            wp.atomic_add(state.dissipated, i, wp.float64(dsum))
            walls.work[i] = walls.work[i] + wp.float64(wsum)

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


DEFAULT_WALL_SLOTS = 3
"""Wall-contact slots per particle to start with (fewer where there are fewer walls): a particle in a box corner
touches three walls at once."""


class WallArrays:
    """Device arrays of W walls, and each particle's wall contacts in ``slots`` slots (N * slots entries).

    Slot ``s`` of particle ``i`` is entry ``i * slots + s``: ``slot_wall`` holds the index + 1 of the wall it is in
    contact with (int8; 0: free), the tangential history and the outputs of that contact beside it. A contact
    takes the first free slot when it starts and frees it (cleared) when it ends, so a particle needs as many
    slots as walls it touches at once, not one per wall: 3 slots against 5-6 walls in a box save 50-75 bytes per
    particle. With more walls touched than slots the kernel counts an overflow (:attr:`overflow`) and
    :meth:`Solver.simulate` reruns the block with a slot more (:meth:`set_slots`); with ``slots = W`` none occurs.
    The wall kernel reads and writes these arrays through its ``Walls`` bundle (``bundles.py``: the fields have
    the names of the attributes here).
    """

    def __init__(self, walls, particle_count: int, device: str, slots: int | None = None) -> None:
        self.device = device
        self.count = len(walls)
        self.particle_count = int(particle_count)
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
        if slots is None:
            slots = min(W, DEFAULT_WALL_SLOTS)
        if not 1 <= int(slots) <= 127:
            raise ValueError(f"wall slots per particle must be in [1, 127], got {slots}")
        self.slots = 0
        """Wall-contact slots per particle (at most W are ever needed)."""
        self._onset = False
        self.overflow = wp.zeros(1, dtype=wp.int32, device=device)
        """Wall contacts that found no free slot (int32, shape (1,); cumulative until :meth:`set_slots`)."""
        self.work = wp.zeros(particle_count, dtype=wp.float64, device=device)
        """Work done on each particle by moving walls since the start [J], float64, shape (N,)."""
        self._allocate(int(slots))
        # a model without walls launches over a zero-length view so the kernel loop does nothing
        if self.count == 0:
            self.point = self.point[:0]

    def _allocate(self, slots: int) -> None:
        n = self.particle_count * slots
        self.slots = slots
        self._n = n
        self.slot_wall = wp.zeros(n, dtype=wp.int8, device=self.device)
        """Index + 1 of the wall in contact in each slot (entry ``i * slots + s``), 0 where free; int8, shape
        (N * slots,)."""
        self.hist_xi = wp.zeros(n, dtype=wp.vec3, device=self.device)
        """Tangential spring of each slot's contact [m], shape (N * slots,)."""
        self.hist_es = wp.zeros(n, dtype=float, device=self.device)
        self.hist_rs = wp.zeros(n if self._onset else 0, dtype=float, device=self.device)
        """Contact radius R* kept from each contact's onset (``Material.curvature_radius_update = "onset"``) [m],
        shape (N * slots,) under that rule (:meth:`set_onset_radius`), else empty (the kernel touches it only
        then)."""
        self.normal_force = wp.zeros(n, dtype=float, device=self.device)
        """Normal force of each slot's contact at the last evaluation [N], 0 where free; shape (N * slots,)."""
        self.elastic = wp.zeros(n, dtype=float, device=self.device)
        """Elastic energy of each slot's contact at the last evaluation [J], 0 where free; shape (N * slots,)."""

    def set_onset_radius(self, on: bool) -> None:
        """Allocate (``on``) or release ``hist_rs``, zeroed either way (host-side; recapture a graph after it)."""
        self._onset = bool(on)
        self.hist_rs = wp.zeros(self._n if on else 0, dtype=float, device=self.device)

    def set_slots(self, slots: int) -> None:
        """Re-lay the slot arrays out with ``slots`` slots per particle, keeping every contact, and zero
        :attr:`overflow` (host side, between blocks; recapture a graph after it).

        Raises:
            ValueError: fewer slots than some particle has contacts in use.
        """
        slots = int(slots)
        if not 1 <= slots <= 127:
            raise ValueError(f"wall slots per particle must be in [1, 127], got {slots}")
        old = self.slots
        n = self.particle_count
        sw = self.slot_wall.numpy().reshape(n, old)
        used = sw != 0
        if slots < old and used.sum(axis=1).max(initial=0) > slots:
            raise ValueError(f"cannot fit the wall contacts in {slots} slots per particle: some particle has more")
        names = ["slot_wall", "hist_xi", "hist_es", "normal_force", "elastic"] + (["hist_rs"] if self._onset else [])
        data = {nm: getattr(self, nm).numpy() for nm in names}
        # each particle's contacts keep their order, packed to its first slots (free slots hold zeros)
        keep = np.argsort(~used, axis=1, kind="stable")[:, : min(old, slots)]
        rows = np.arange(n)[:, None]
        self._allocate(slots)
        for nm in names:
            a = data[nm].reshape((n, old) + data[nm].shape[1:])
            dst = np.zeros((n, slots) + a.shape[2:], dtype=a.dtype)
            dst[:, : keep.shape[1]] = a[rows, keep]
            getattr(self, nm).assign(dst.reshape((n * slots,) + a.shape[2:]))
        self.overflow.zero_()

    def overflowed(self) -> bool:
        """Whether a wall contact found no free slot since the last :meth:`set_slots` (host sync)."""
        return self.slots < self.count and int(self.overflow.numpy()[0]) > 0

    def contact_matrix(self) -> np.ndarray:
        """Which particle touches which wall at the last evaluation: bool, shape (N, W) (host copy)."""
        return self.per_wall(np.ones(self._n, np.float32)) != 0

    def per_wall(self, values) -> np.ndarray:
        """A per-slot quantity (``normal_force``, ``elastic``; array or numpy, shape (N * slots,)) laid out per
        wall: float64, shape (N, W), 0 where a particle does not touch the wall (host copy)."""
        vals = values.numpy() if isinstance(values, wp.array) else np.asarray(values)
        n, W = self.particle_count, max(self.count, 1)
        sw = self.slot_wall.numpy().astype(np.int64).reshape(n, self.slots)
        out = np.zeros((n, W), np.float64)
        i, s = np.nonzero(sw)
        out[i, sw[i, s] - 1] = vals.reshape(n, self.slots)[i, s]
        return out[:, : self.count]


def launch_wall_forces(kernel, model, state, walls: WallArrays, law: ContactLaw, dt: float) -> None:
    """Add the wall contact forces and torques of every particle to ``state.f``/``state.t``."""
    if walls.count == 0 or model.particle_count == 0:
        return
    wp.launch(
        kernel,
        dim=model.particle_count,
        inputs=[bundle(Particles, model), bundle(ParticleState, state), bundle(Walls, walls), law, float(dt)],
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
