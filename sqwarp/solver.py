# SPDX-License-Identifier: Apache-2.0
"""The time stepper: one DEM step as a list of physics stages, and a run loop that replays blocks of steps as a
CUDA graph and checks them on the host between blocks.

Per step (``Solver.step``):

1. pair list: rebuild (hash grid, count, scan, fill, carry the per-pair history over) only when some particle
   moved more than half the skin since the last build (a device-side flag and ``wp.capture_if``, so no host
   synchronisation inside a captured block);
2. narrow phase: bounding-sphere and OBB filter, then deepest points by Newton (warm start, homotopy fallback);
3. pair forces: Hertz-Mindlin with damping and friction history, atomic adds on both bodies;
4. wall forces: plane walls through the support point; walls move by their prescribed velocity;
5. integrate: translation and rotation, clear the force accumulators.

Between blocks of ``check_interval`` steps (``Solver.simulate``) the host reads a few counters: a pair-list
overflow (pairs were dropped) rolls the block back to its start, grows the list and runs it again, so no contact
is ever missed; a non-finite state restores the block's start and raises :class:`SimulationError`; narrow-phase
failures are counted (``diagnostics``).

Run state the solver does not own: the :class:`~sqwarp.state.State`, the :class:`~sqwarp.control.Control` (wall
motion, gate state) and the :class:`~sqwarp.contacts.Contacts` (pair list, per-pair data and history, wall
slots), passed as ``solver.step(state, control, contacts)`` / ``solver.simulate(state, steps, control=...,
contacts=...)``; without them the solver uses the ones it made (``solver.control``, ``solver.contact_set``).
Each has ``state_dict()`` / ``load_state_dict()``: a checkpoint is a dictionary of named arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import warp as wp

from sqwarp.contact_data import ContactData
from sqwarp.contacts import Contacts
from sqwarp.control import Control
from sqwarp.kernels.contact_force import (
    ContactLaw,
    launch_pair_forces,
    make_contact_law,
)
from sqwarp.kernels.contact_step import (
    ACTIVE_BLOCK_DIM,
    ACTIVE_MAX_REGISTERS,
    launch_compacted_contact_step,
    launch_contact_step,
    make_compacted_contact_kernels,
    make_contact_kernel,
)
from sqwarp.kernels.integrate import integrate_particles
from sqwarp.kernels.narrowphase import NarrowphaseSettings, launch_narrowphase, make_narrowphase_kernel
from sqwarp.kernels.superquadric import PRECISIONS
from sqwarp.kernels.walls import WallArrays, launch_move_walls, launch_wall_forces, make_wall_kernel
from sqwarp.model import Model
from sqwarp.pairlist import PairList
from sqwarp.state import State


class SimulationError(RuntimeError):
    """The state became non-finite; the solver restored the last good block start."""


@dataclass
class Diagnostics:
    """Host-side counters accumulated over a run."""

    steps: int = 0
    blocks: int = 0
    rollbacks: int = 0
    """Blocks rerun after a pair-list overflow."""
    pair_list_grows: int = 0
    pair_list_shrinks: int = 0
    narrow_failures: int = 0
    """Contacts whose narrow phase did not converge after the fallback (summed over steps)."""
    narrow_fallbacks: int = 0
    """Pair solves that needed the homotopy fallback (summed over steps)."""
    wall_slot_grows: int = 0
    """Blocks rerun with one more wall-contact slot per particle (a particle touched more walls than slots)."""
    common_normal_unconverged: int = 0
    """Contacts whose common-normal refinement (``NarrowphaseSettings.common_normal``) stopped short of its
    tolerance and kept its last iterate (summed over steps)."""


@wp.kernel(enable_backward=False)
def _check_finite(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    w: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    # outputs
    bad: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    s = x[i][0] + x[i][1] + x[i][2] + v[i][0] + v[i][1] + v[i][2] + w[i][0] + w[i][1] + w[i][2]
    s = s + q[i][0] + q[i][1] + q[i][2] + q[i][3]
    if not wp.isfinite(s):
        bad[0] = 1


# Pair-list headroom: between blocks the list grows to PAIR_HEADROOM x its pair count once that count passes
# PAIR_GROW_AT of the capacity (at least by 10 %). Smaller values hold less memory (each slot carries about 90
# bytes) but let a block overflow more often (rolled back and rerun); a settled or slowly flowing pack changes
# its pair count by far less than 5 % per block. (1.25 and 0.9 before: 1.36 slots per pair in a settled bed.)
# Every growth re-captures the block's CUDA graph (tens of ms; on an H100 a compacting A3-B2 bed that grew every
# few blocks ran host-bound at 800 us per step against 214 us of kernels), so a list that grows again within
# PAIR_FAST_STEPS steps of its last growth grows to PAIR_HEADROOM_FAST x its count instead, and once it has not
# grown for PAIR_FAST_STEPS steps a list above PAIR_SHRINK_AT x (PAIR_HEADROOM x count) shrinks back to that.
PAIR_HEADROOM = 1.15
PAIR_GROW_AT = 0.95
PAIR_HEADROOM_FAST = 1.5
PAIR_FAST_STEPS = 2000
PAIR_SHRINK_AT = 1.05

BOX_FILTER_RATIO = 3.5
"""``pair_filter="auto"`` chooses the box filter when some particle's bounding radius cubed exceeds this times the
product of its semi-axes, r^3 / (a b c): sphere 1, A = 1/2 2, B = 5 cube 2.7, A = 1/3 3, A = 2 4, A = 3 9."""


def auto_pair_filter(model: Model) -> str:
    """``"box"`` if some particle's ``r^3 / (a b c)`` (bounding radius r, semi-axes a, b, c) exceeds
    :data:`BOX_FILTER_RATIO`, i.e. its bounding sphere is loose, else ``"sphere"`` (see :class:`Solver`)."""
    if model.particle_count == 0:
        return "sphere"
    abc = model.semi_axes.numpy().astype(np.float64)
    r = model.bounding_radius.numpy().astype(np.float64)
    ratio = r**3 / abc.prod(axis=1)
    return "box" if float(ratio.max()) > BOX_FILTER_RATIO else "sphere"


class Solver:
    """Steps a :class:`Model` and a :class:`State` with a fixed time step.

    Args:
        model: the particles, material and walls.
        dt: time step [s].
        skin: pair-list skin [m]; default 0.2 x the largest bounding radius.
        capacity: pair-list capacity; default: 1.5 x the pairs of the first build (grows on demand).
        settings: narrow-phase iteration settings.
        precision: arithmetic of the narrow-phase solve, ``"float32"`` (default) or ``"float64"`` (the state and
            contact arrays stay float32; a float64 solve widens each pair's inputs and rounds its outputs once).
        check_interval: steps per block between host checks (and per captured CUDA graph).
        use_graph: capture blocks as CUDA graphs (CUDA devices only; default True there).
        fused: run the narrow phase and the contact law of each pair in one kernel (default; same device
            functions as the two-kernel path, which stores the full per-pair geometry every step).
        snapshot: where the block-start copies for a rollback live: ``"device"`` (default) or ``"host"``
            (pinned host memory: about 400 bytes per particle less device memory, for the largest systems, at the
            cost of two device-host copies of the persistent arrays per block).
        deterministic: make GPU runs bitwise repeatable: the floating-point atomic accumulations of the pair
            forces use Warp's deterministic mode (scatter, sort, reduce) instead of order-dependent atomics
            (kernel variants of their own; other solvers are unaffected; pass the flag to ``energies`` for the
            energy sums). CPU runs are deterministic either way. Measured on an H100: 8.7x slower, and Warp's
            scatter records take about 150 kB per particle.
        pair_filter: which particle pairs the pair list keeps: ``"sphere"`` (bounding spheres plus the skin
            overlap), ``"box"`` (and the bounding boxes inflated by half the skin overlap; the rebuild trigger then
            counts rotation too) or ``"auto"`` (default): ``"box"`` where the bounding spheres are loose
            (:func:`auto_pair_filter`: elongated bodies), else ``"sphere"``.
        contact_geometry: ``"deepest_point"`` (MFiX's: the two deepest points, normal from their surface normals,
            overlap their distance along it) or ``"common_normal"`` (refined from the deepest points to the common
            normal: witness points whose normals are anti-parallel and joined along them, so the overlap is the
            separation ``h_A(n) + h_B(-n) - n . (x_B - x_A)`` at its stationary point and its gradient is the applied
            force's: with ``Material.curvature_radius_update = "onset"`` the contact force is conservative;
            a few more Newton iterations per contact). ``None`` (default): as ``settings.common_normal`` says.
        closed_form_spheres: where every particle is a sphere (``Model.all_spheres``), compute the contact
            geometry in closed form (centre line, ``delta = a_A + a_B - |x_B - x_A|``) instead of by the
            deepest-point iterations, which converge to it (default True; either geometry serves both options
            of ``contact_geometry``, as the two coincide for spheres).
        compact: run the fused stage in separate launches, a cheap prefilter of every slot that lists the pairs
            needing the solves, then the solves and contact law of the listed pairs only (default True; bitwise
            equal on the CPU where no pair needs the fallback; on the GPU the solves then run in warps of pairs
            that need them). Not used with ``fused=False``, the closed-form spheres (no solves) or
            ``deterministic`` (the list order varies on the GPU); :attr:`compact` says whether it is in use.
        defer_fallback: with ``compact``, solve the listed pairs without the homotopy fallback and run the few
            whose direct solve failed in a pass of their own, with it (default True): the same results per pair
            (a deferred pair's forces are summed after the others'), and on the GPU a solve kernel with fewer
            registers, so more warps resident (``make_compacted_contact_kernels``, ``bench/cuda_codegen.py``).
        contact_block_dim: CUDA threads per block of the compacted stage's solve kernels (default
            ``ACTIVE_BLOCK_DIM``, 128); ``contact_max_registers``: their register cap per thread (CUDA
            ``__maxnreg__``; None: the compiler's choice; default ``"auto"``: ``ACTIVE_MAX_REGISTERS``, 128,
            for one exponent class with the float32 narrow phase, measured 1.1-1.2x faster per step on an H100,
            else None). Launch tuning only: the results do not depend on them.
        wall_slots: wall-contact slots per particle to start with (default: 3, or the number of walls if fewer;
            :class:`WallArrays`). A block in which some particle touched more walls at once is rerun with a slot
            more (``diagnostics.wall_slot_grows``), so the results do not depend on it.
    """

    def __init__(
        self,
        model: Model,
        dt: float,
        *,
        skin: float | None = None,
        capacity: int | None = None,
        settings: NarrowphaseSettings | None = None,
        check_interval: int = 50,
        use_graph: bool | None = None,
        deterministic: bool = False,
        snapshot: str = "device",
        precision: str = "float32",
        fused: bool = True,
        pair_filter: str = "auto",
        contact_geometry: str | None = None,
        closed_form_spheres: bool = True,
        compact: bool = True,
        defer_fallback: bool = True,
        contact_block_dim: int | None = None,
        contact_max_registers: int | None | str = "auto",
        wall_slots: int | None = None,
    ) -> None:
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite time step [s], got {dt}")
        if snapshot not in ("device", "host"):
            raise ValueError(f"snapshot must be 'device' or 'host', got {snapshot!r}")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(map(repr, PRECISIONS))}, got {precision!r}")
        if pair_filter not in ("auto", "sphere", "box"):
            raise ValueError(f"pair_filter must be 'auto', 'sphere' or 'box', got {pair_filter!r}")
        if contact_geometry not in (None, "deepest_point", "common_normal"):
            raise ValueError(f"contact_geometry must be 'deepest_point' or 'common_normal', got {contact_geometry!r}")
        settings = settings or NarrowphaseSettings()
        if contact_geometry is not None:
            settings = replace(settings, common_normal=contact_geometry == "common_normal")
        self.precision = precision
        self.snapshot = snapshot
        self.pair_filter = auto_pair_filter(model) if pair_filter == "auto" else pair_filter
        """The resolved pair filter, ``"sphere"`` or ``"box"``."""
        self.model = model
        self.dt = float(dt)
        self.device = model.device
        n = model.particle_count
        self.r_max = model.max_bounding_radius
        self.skin = float(skin) if skin is not None else 0.2 * self.r_max
        self._auto_capacity = capacity is None
        cap = int(capacity) if capacity is not None else max(64, 8 * n)
        self.fused = bool(fused)
        wa = WallArrays(model.walls, n, self.device, slots=wall_slots)
        self.control = Control(model.walls, wa.point, wa.velocity, wa.active)
        """The wall motion and gate state in use (:class:`~sqwarp.control.Control`; another one may be passed to
        :meth:`step` / :meth:`simulate`)."""
        self.contact_set = Contacts(self._new_pairs(cap), ContactData(cap, self.device, geometry=not self.fused), wa)
        """The contact state in use (:class:`~sqwarp.contacts.Contacts`: pair list, contact data, wall slots;
        another one may be passed to :meth:`step` / :meth:`simulate`)."""
        self.check_interval = int(check_interval)
        is_cuda = wp.get_device(self.device).is_cuda
        self.use_graph = is_cuda if use_graph is None else (bool(use_graph) and is_cuda)
        self.closed_form_spheres = bool(closed_form_spheres) and model.all_spheres
        """Whether the closed-form sphere geometry is in use (asked for, and every particle a sphere)."""
        # the kernels with floating-point atomics into shared sums (contact forces, energies) come in a
        # deterministic variant of their own, so this solver's choice does not affect any other
        self.deterministic = bool(deterministic)
        self._contact_kernel = None
        self._compact_kernels = None
        self._compact_asked = bool(compact)
        self.defer_fallback = bool(defer_fallback)
        """Whether the compacted stage defers failed direct solves to a fallback pass (``defer_fallback``)."""
        self.contact_block_dim, self.contact_max_registers = _launch_tuning(
            ACTIVE_BLOCK_DIM if contact_block_dim is None else contact_block_dim,
            self._auto_registers(model, precision) if contact_max_registers == "auto" else contact_max_registers,
        )
        self._active_count = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._graph = None
        self.set_narrowphase_settings(settings)
        self._wall_kernel = make_wall_kernel(model.exponent_class)
        self._bad = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._graph = None
        self._graph_state = None
        self.graph_error: str | None = None
        self._last_grow_step: int | None = None
        self.diagnostics = Diagnostics()
        self._radius_at_onset = False
        self.update_material()

    # ------------------------------------------------------------------------------------------ run-state objects
    @property
    def pairs(self) -> PairList:
        """The pair list of :attr:`contact_set`."""
        return self.contact_set.pairs

    @pairs.setter
    def pairs(self, value: PairList) -> None:
        self.contact_set.pairs = value

    @property
    def contacts(self) -> ContactData:
        """The per-pair contact data of :attr:`contact_set` (``contact_set.data``)."""
        return self.contact_set.data

    @contacts.setter
    def contacts(self, value: ContactData) -> None:
        self.contact_set.data = value

    @property
    def walls(self) -> WallArrays:
        """The wall kernels' arrays: :attr:`contact_set`'s slot table and :attr:`control`'s motion arrays."""
        return self.contact_set.walls

    def new_contacts(self) -> Contacts:
        """A fresh :class:`~sqwarp.contacts.Contacts` for this solver's model (empty pair list of the current
        capacity, no history, as many wall slots as in use), e.g. for a second state stepped by this solver."""
        n = self.model.particle_count
        cap = self.pairs.capacity
        data = ContactData(cap, self.device, geometry=not self.fused, onset_radius=self._radius_at_onset)
        wa = WallArrays(self.model.walls, n, self.device, slots=self.walls.slots)
        wa.set_onset_radius(self._radius_at_onset)
        return Contacts(self._new_pairs(cap), data, wa)

    def new_control(self) -> Control:
        """A :class:`~sqwarp.control.Control` with its own copy of the current wall points, velocities and flags."""
        from dataclasses import replace as copy_wall

        c = self.control
        walls = [copy_wall(w) for w in self.model.walls]  # its own host-side mirror, too
        return Control(walls, wp.clone(c.point), wp.clone(c.velocity), wp.clone(c.active))

    def use(self, control: Control | None = None, contacts: Contacts | None = None) -> None:
        """Step with ``control`` and ``contacts`` from now on, where given (:meth:`step` and :meth:`simulate` call
        this with their arguments). Changing either invalidates a captured graph."""
        if contacts is not None and contacts is not self.contact_set:
            self.contact_set = contacts
            self._graph = None
        if control is not None and control is not self.control:
            self.control = control
            self._graph = None
        # the wall kernel's bundle is filled from one owner (WallArrays): its motion arrays are the control's
        wa, c = self.walls, self.control
        if wa.velocity is not c.velocity or wa.active is not c.active or wa.point is not c.point:
            wa.point, wa.velocity, wa.active = c.point, c.velocity, c.active
            self._graph = None

    def persistent_arrays(self, state: State) -> dict[str, wp.array]:
        """Every device array a block rollback restores and a checkpoint saves, by name: ``state/...``
        (:meth:`State.state_dict`), ``control/...`` (:meth:`Control.state_dict`) and ``contacts/...``
        (:meth:`Contacts.state_dict`). Live arrays, not copies."""
        out = {f"state/{k}": a for k, a in state.arrays().items()}
        out.update({f"control/{k}": a for k, a in self.control.arrays().items()})
        out.update({f"contacts/{k}": a for k, a in self.contact_set.arrays().items()})
        return out

    # ----------------------------------------------------------------------------------------------------- setup
    def update_material(self) -> None:
        """Re-read ``model.material`` and ``model.lock_rotation`` (e.g. between deposition stages). Invalidates a
        captured graph (the contact constants are baked into it)."""
        mat = self.model.material
        eff = mat.effective()
        onset = mat.curvature_radius_update == "onset"
        if onset != self._radius_at_onset:
            # the kernels keep hist_rs only under the onset rule (and it is allocated only then): start it clean
            # whenever the rule changes
            self.contacts.set_onset_radius(onset)
            self.walls.set_onset_radius(onset)
        self._radius_at_onset = onset
        self.law_pp: ContactLaw = make_contact_law(
            eff["E_star"],
            eff["G_star"],
            eff["damping"],
            mat.friction,
            mat.curvature_radius_min,
            mat.curvature_radius_max,
            mat.clamp_tension,
            mat.rolling_friction,
            onset,
        )
        self.law_pw: ContactLaw = make_contact_law(
            eff["E_star_wall"],
            eff["G_star_wall"],
            eff["damping_wall"],
            mat.wall_friction,
            mat.curvature_radius_min,
            mat.curvature_radius_max,
            mat.clamp_tension,
            mat.rolling_friction,
            onset,
        )
        self._graph = None

    def set_narrowphase_settings(
        self,
        settings: NarrowphaseSettings,
        compact: bool | None = None,
        defer_fallback: bool | None = None,
        contact_block_dim: int | None = None,
        contact_max_registers: int | None | str = "keep",
    ) -> None:
        """Use other narrow-phase settings from the next step on (host side, between blocks; e.g. to compare
        variants on one bed); ``compact``, ``defer_fallback``, ``contact_block_dim`` switch the compacted contact
        stage, its deferred fallback and its block size where not None, ``contact_max_registers`` its register
        cap where not ``"keep"`` (``"auto"``, an int or None, as in the constructor). The contact geometry mode follows
        ``settings.common_normal``; the warm starts and histories are kept. Invalidates a captured graph."""
        # validated first, so that a bad value changes nothing
        if contact_max_registers == "keep":
            contact_max_registers = self.contact_max_registers
        elif contact_max_registers == "auto":
            contact_max_registers = self._auto_registers(self.model, self.precision)
        block_dim, max_registers = _launch_tuning(
            self.contact_block_dim if contact_block_dim is None else contact_block_dim, contact_max_registers
        )
        self.settings = settings
        """The narrow-phase settings in use."""
        self.geometry_mode = "common_normal" if settings.common_normal else "deepest_point"
        """The particle-particle contact geometry, ``"deepest_point"`` or ``"common_normal"``."""
        spheres = self.closed_form_spheres
        cls = self.model.exponent_class
        self._narrow = make_narrowphase_kernel(cls, settings, self.precision, spheres)
        if compact is not None:
            self._compact_asked = bool(compact)
        if defer_fallback is not None:
            self.defer_fallback = bool(defer_fallback)
        self.contact_block_dim, self.contact_max_registers = block_dim, max_registers
        self.compact = self._compact_asked and self.fused and not spheres and not self.deterministic
        """Whether the compacted contact stage is in use (asked for, fused, iterative geometry, not
        deterministic)."""
        # only the kernels this configuration launches are made (each one made joins its module's next build)
        self._compact_kernels = (
            make_compacted_contact_kernels(
                cls, settings, self.precision, self.defer_fallback, self.contact_block_dim, self.contact_max_registers
            )
            if self.compact
            else None
        )
        self._contact_kernel = (
            make_contact_kernel(cls, settings, self.precision, self.deterministic, spheres)
            if self.fused and not self.compact
            else None
        )
        self._graph = None

    @staticmethod
    def _auto_registers(model: Model, precision: str) -> int | None:
        # the measured cap where it was measured: kernels specialised for one exponent class, float32 solves
        return ACTIVE_MAX_REGISTERS if model.exponent_class is not None and precision == "float32" else None

    def set_wall_active(self, index: int, active: bool) -> None:
        """Switch a wall on or off (host side, between blocks): ``self.control.set_wall_active``."""
        self.control.set_wall_active(index, active)

    def set_wall_velocity(self, index: int, velocity) -> None:
        """Prescribe a wall's velocity [m/s] from now on: ``self.control.set_wall_velocity``."""
        self.control.set_wall_velocity(index, velocity)

    # ------------------------------------------------------------------------------------------------- the step
    def _new_pairs(self, capacity: int) -> PairList:
        return PairList(
            self.model.particle_count, capacity, self.skin, self.device, box_filter=self.pair_filter == "box"
        )

    def rebuild_pairs(self, state: State, outputs: bool = False) -> None:
        """Rebuild the pair list and carry each surviving pair's warm start and tangential history over (with
        ``outputs``, also the last evaluation's status, overlap, forces: for a rebuild between steps)."""
        m = self.model
        self.pairs.build(state.x, m.bounding_radius, self.r_max, state.q, m.semi_axes)
        self.contacts.carry_over(self.pairs, outputs)

    def step(self, state: State, control: Control | None = None, contacts: Contacts | None = None) -> None:
        """Advance ``state`` by one time step ``dt`` (launches only; capturable), with ``control`` and ``contacts``
        where given (else the ones in use, :attr:`control` and :attr:`contact_set`; see :meth:`use`)."""
        if control is not None or contacts is not None:
            self.use(control, contacts)
        model, dt = self.model, self.dt
        self.pairs.check_displacement(state.x, state.q, model.bounding_radius)
        wp.capture_if(self.pairs.need_rebuild, on_true=lambda: self.rebuild_pairs(state))
        self._pair_contacts(state, dt)
        launch_wall_forces(self._wall_kernel, model, state, self.walls, self.law_pw, dt)
        launch_move_walls(self.walls, dt)
        integrate_particles(model, state, dt)

    def _pair_contacts(self, state: State, dt: float) -> None:
        """Narrow phase and contact law of every candidate pair (fused kernel or the two-kernel path)."""
        if self.compact:
            launch_compacted_contact_step(
                self._compact_kernels, self.model, state, self.pairs, self.contacts, self.law_pp, dt, self._active_count
            )
        elif self.fused:
            launch_contact_step(self._contact_kernel, self.model, state, self.pairs, self.contacts, self.law_pp, dt)
        else:
            launch_narrowphase(self._narrow, self.model, state, self.pairs, self.contacts)
            launch_pair_forces(self.model, state, self.pairs, self.contacts, self.law_pp, dt, self.deterministic)

    def contact_geometry(self, state: State) -> ContactData:
        """The full narrow-phase output (normal, both points, radii, flags, iterations) of every slot for the
        current ``state``, in a new :class:`ContactData`, starting from the pairs' warm starts; the solver's own
        arrays (warm starts, histories, counters) are left untouched, so calling it does not change a run.
        Allocates; for diagnostics between steps."""
        self._ensure_built(state)
        out = ContactData(self.pairs.capacity, self.device, geometry=True)
        for name in ("warm_a", "warm_b", "warm_flag"):
            wp.copy(getattr(out, name), getattr(self.contacts, name))
        launch_narrowphase(self._narrow, self.model, state, self.pairs, out)
        return out

    def evaluate_contacts(self, state: State) -> None:
        """Evaluate the contact geometry and forces of the current state without advancing it (for output at
        t = 0): the pair list is built if needed, the contact law runs with a zero time increment (tangential
        history and dissipation unchanged), and the force accumulators are cleared again."""
        self._ensure_built(state)
        model = self.model
        self._pair_contacts(state, 0.0)
        launch_wall_forces(self._wall_kernel, model, state, self.walls, self.law_pw, 0.0)
        state.f.zero_()
        state.t.zero_()

    def pair_elastic_energy(self) -> wp.array:
        """Elastic energy [J] stored in each pair-list slot's contact at the last force evaluation (float32,
        shape (capacity,), 0 where not touching): the contact arrays' own ``elastic``, valid until the next
        step."""
        return self.contacts.elastic

    # ------------------------------------------------------------------------------------------------- run loop
    def particle_loads(self, state: State) -> tuple[np.ndarray, np.ndarray]:
        """Net contact + wall force [N] and torque about the centre [N m] on each particle in the current state,
        float32 (N, 3), world frame, gravity excluded (for the VTK frames).

        The accumulators ``state.f``/``state.t`` are cleared by the integrator at the end of every step, so after
        a step they hold nothing: the loads are evaluated here as the next step would (the contact stage and the
        wall kernel with a zero time increment: tangential springs as stored, damping from the current
        velocities), and every array of the state, the contacts and the walls that the evaluation writes is
        restored afterwards, so the run continues bitwise as without it (``tests/test_vtk_shapes.py``)."""
        arrays = {a.ptr: a for a in self.persistent_arrays(state).values() if a.size}
        for obj in (state, self.contacts, self.walls):
            arrays.update({a.ptr: a for a in vars(obj).values() if isinstance(a, wp.array) and a.size})
        saved = [(a, wp.clone(a)) for a in arrays.values()]
        state.f.zero_()
        state.t.zero_()
        self._pair_contacts(state, 0.0)
        launch_wall_forces(self._wall_kernel, self.model, state, self.walls, self.law_pw, 0.0)
        f, t = state.f.numpy().copy(), state.t.numpy().copy()  # copies: on the CPU numpy() is a view of the array
        for a, s in saved:
            wp.copy(a, s)
        return f, t

    def _snapshot(self, state: State) -> tuple[list[wp.array], list[wp.array]]:
        # block-start copies for rollback; buffers are allocated once per (state, capacity)
        arrs = list(self.persistent_arrays(state).values())
        # hist_rs exists under the onset rule only
        key = (id(state), id(self.contact_set), self.pairs.capacity, self._radius_at_onset, self.walls.slots)
        if getattr(self, "_snap_key", None) != key:
            if self.snapshot == "host" and wp.get_device(self.device).is_cuda:
                self._snap = [wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=True) for a in arrs]
            else:
                self._snap = [wp.empty_like(a) for a in arrs]
            self._snap_key = key
        for a, s in zip(arrs, self._snap):
            wp.copy(s, a)
        return arrs, self._snap

    def memory_report(self, state: State | None = None) -> dict[str, int]:
        """Device bytes held, by part: ``model``, ``state`` (if given), ``walls``, ``grid`` (cell grid and scan
        scratch), ``pairs`` (pair list and remap), ``contacts`` (per-slot arrays), ``snapshot`` (rollback copies,
        0 when they live on the host)."""

        def flat(v):
            # arrays held directly, in dicts, or in (nested) lists and tuples such as the scan scratch levels
            if isinstance(v, dict):
                v = list(v.values())
            if isinstance(v, (list, tuple)):
                for u in v:
                    yield from flat(u)
            elif isinstance(v, wp.array):
                yield v

        def owned(obj, seen):
            total = 0
            for a in flat(list(vars(obj).values())):
                if a.deleter is not None and id(a) not in seen and a.device == wp.get_device(self.device):
                    seen.add(id(a))
                    total += a.capacity
            return total

        seen: set[int] = set()
        grid = owned(self.pairs.grid, seen)
        rep = {
            "model": owned(self.model, seen),
            "walls": owned(self.walls, seen),
            "grid": grid,
            "pairs": owned(self.pairs, seen),
            "contacts": owned(self.contacts, seen),
            "snapshot": sum(a.capacity for a in getattr(self, "_snap", []) if a.device == wp.get_device(self.device)),
        }
        if state is not None:
            rep["state"] = owned(state, seen)
        return rep

    def _run_block(self, state: State, steps: int) -> None:
        if self.use_graph and steps == self.check_interval:
            if self._graph is None or self._graph_state is not state:
                # compile and load every module outside the capture (a first launch may not be captured)
                self.step(state)
                steps -= 1
                try:
                    with wp.ScopedCapture(device=self.device, force_module_load=False) as cap:
                        for _ in range(self.check_interval):
                            self.step(state)
                except Exception as exc:  # keep running uncaptured rather than fail the run
                    self.use_graph = False
                    self.graph_error = repr(exc)
                    for _ in range(steps):
                        self.step(state)
                    return
                self._graph = cap.graph
                self._graph_state = state
                # the first graph replay does this block's remaining steps exactly: run the graph only for full
                # blocks, finish this one with direct launches
                for _ in range(steps):
                    self.step(state)
                return
            wp.capture_launch(self._graph)
        else:
            for _ in range(steps):
                self.step(state)

    def _ensure_built(self, state: State) -> None:
        if not self.contact_set.built:
            self.rebuild_pairs(state)
            self.contact_set.built = True
            if self.pairs.overflowed():
                self._grow()
                self.rebuild_pairs(state)
            elif self._auto_capacity:
                # size the list to the first build (no history exists yet): 1.5 x the pairs found, so a pack
                # that compacts grows it a few times (block rerun) rather than holding 8 slots per particle
                count = int(self.pairs.pair_count.numpy()[0])
                cap = max(64, int(1.5 * count) + 16)
                if cap < self.pairs.capacity:
                    self.pairs = self._new_pairs(cap)
                    self.contacts = ContactData(
                        cap, self.device, geometry=not self.fused, onset_radius=self._radius_at_onset
                    )
                    self._graph = None
                    self.rebuild_pairs(state)

    def _grow(self) -> None:
        count = int(self.pairs.pair_count.numpy()[0])
        steps = self.diagnostics.steps
        recent = self._last_grow_step is not None and steps - self._last_grow_step < PAIR_FAST_STEPS
        factor = PAIR_HEADROOM_FAST if recent else PAIR_HEADROOM
        new_cap = max(int(factor * count) + 16, int(1.1 * self.pairs.capacity))
        self.pairs.grow(new_cap, factor=factor)
        self.contacts.grow(self.pairs.capacity)
        self.diagnostics.pair_list_grows += 1
        self._last_grow_step = steps
        self._graph = None

    def _maybe_shrink(self, count: int) -> None:
        # a list grown fast (a compacting pack) returns to the normal headroom once its count is steady
        if self._last_grow_step is None or self.diagnostics.steps - self._last_grow_step < PAIR_FAST_STEPS:
            return
        target = int(PAIR_HEADROOM * count) + 16
        if self.pairs.capacity > PAIR_SHRINK_AT * target:
            self.pairs.shrink(target)
            self.contacts.grow(self.pairs.capacity)
            self.diagnostics.pair_list_shrinks += 1
            self._last_grow_step = None
            self._graph = None

    def simulate(
        self, state: State, steps: int, control: Control | None = None, contacts: Contacts | None = None
    ) -> None:
        """Advance ``state`` by ``steps`` steps in blocks of ``check_interval``, checking between blocks, with
        ``control`` and ``contacts`` where given (else the ones in use; see :meth:`use`).

        Raises:
            SimulationError: the state became NaN/Inf; ``state`` holds the start of the failing block.
        """
        self.use(control, contacts)
        self._ensure_built(state)
        done = 0
        while done < steps:
            k = min(self.check_interval, steps - done)
            arrs, snap = self._snapshot(state)
            stats0 = self.contacts.stats.numpy().copy()
            self._run_block(state, k)
            self._bad.zero_()
            wp.launch(
                _check_finite,
                dim=state.particle_count,
                inputs=[state.x, state.v, state.w, state.q],
                outputs=[self._bad],
                device=self.device,
            )
            bad = int(self._bad.numpy()[0])
            pairs_over = self.pairs.overflowed()
            walls_over = self.walls.overflowed()
            if (pairs_over or walls_over) and not bad:
                # pairs were dropped, or a wall contact found no slot, during the block: restore its start, make
                # room, and run it again
                for a, s in zip(arrs, snap):
                    wp.copy(a, s)
                self.contacts.stats.assign(stats0)
                self.diagnostics.rollbacks += 1
                if walls_over:
                    self.walls.set_slots(self.walls.slots + 1)
                    self.diagnostics.wall_slot_grows += 1
                    self._graph = None
                if pairs_over:
                    self._grow()
                    self.rebuild_pairs(state)
                continue
            if bad:
                for a, s in zip(arrs, snap):
                    wp.copy(a, s)
                raise SimulationError(
                    f"non-finite particle state within steps {self.diagnostics.steps}..{self.diagnostics.steps + k} "
                    f"(t = {state.time:.6g} s); the state at the start of that block was restored"
                )
            stats = self.contacts.stats.numpy()
            self.diagnostics.narrow_failures += int(stats[0] - stats0[0])
            self.diagnostics.narrow_fallbacks += int(stats[1] - stats0[1])
            self.diagnostics.common_normal_unconverged += int(stats[2] - stats0[2])
            # pre-emptive growth keeps overflows (and their reruns) rare
            count = int(self.pairs.pair_count.numpy()[0])
            if count > PAIR_GROW_AT * self.pairs.capacity:
                self._grow()
                # the block's last evaluation stays readable (output samples, rest criterion) for the new list
                self.rebuild_pairs(state, outputs=True)
            else:
                self._maybe_shrink(count)  # keeps the slots (and their outputs) in place: no rebuild
            done += k
            state.time += k * self.dt
            self.diagnostics.steps += k
            self.diagnostics.blocks += 1


def _launch_tuning(block_dim: int, max_registers: int | None) -> tuple[int, int | None]:
    """Validated CUDA launch options of the compacted stage's solve kernels (``Solver``)."""
    if int(block_dim) not in (32, 64, 128, 256, 512, 1024):
        raise ValueError(f"contact_block_dim must be a power of two in [32, 1024], got {block_dim}")
    is_int = isinstance(max_registers, (int, np.integer)) and not isinstance(max_registers, bool)
    if max_registers is not None and not is_int:
        raise ValueError(f"contact_max_registers must be an int in [32, 255], None or 'auto', got {max_registers!r}")
    if max_registers is not None and not 32 <= int(max_registers) <= 255:
        raise ValueError(f"contact_max_registers must be in [32, 255] or None, got {max_registers}")
    return int(block_dim), None if max_registers is None else int(max_registers)
