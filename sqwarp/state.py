# SPDX-License-Identifier: Apache-2.0
"""Time-varying particle state as struct-of-arrays ``wp.array``s (Newton's ``State`` pattern)."""

from __future__ import annotations

import numpy as np
import warp as wp


class State:
    """Kinematic state of N particles, all arrays of length N on one device, float32.

    Quaternions are (x, y, z, w), body-to-world. Forces and torques are accumulators that the contact and wall
    kernels add to and the integrator clears.
    """

    def __init__(self, particle_count: int, device: str | None = None) -> None:
        n = int(particle_count)
        self.particle_count = n
        self.device = wp.get_device(device)
        self.x = wp.zeros(n, dtype=wp.vec3, device=device)
        """Centre-of-mass position [m], shape (N,), vec3."""
        self.x_res = wp.zeros(n, dtype=wp.vec3, device=device)
        """Rounding residual of the compensated position update [m], shape (N,), vec3 (see integrate.py)."""
        self.q = wp.array(np.tile(np.array([0.0, 0.0, 0.0, 1.0], np.float32), (n, 1)), dtype=wp.quat, device=device)
        """Orientation, body-to-world unit quaternion (x, y, z, w), shape (N,), quat."""
        self.v = wp.zeros(n, dtype=wp.vec3, device=device)
        """Linear velocity [m/s], shape (N,), vec3."""
        self.w = wp.zeros(n, dtype=wp.vec3, device=device)
        """Angular velocity in the world frame [rad/s], shape (N,), vec3."""
        self.f = wp.zeros(n, dtype=wp.vec3, device=device)
        """Force accumulator [N], shape (N,), vec3 (cleared by the integrator)."""
        self.t = wp.zeros(n, dtype=wp.vec3, device=device)
        """Torque accumulator about the centre, world frame [N m], shape (N,), vec3."""
        self.dissipated = wp.zeros(n, dtype=wp.float64, device=device)
        """Energy dissipated by contact damping and friction, accumulated per particle since the start [J],
        shape (N,), float64 (half of each pair contact's loss goes to each partner, all of a wall contact's to
        the particle)."""
        self.time = 0.0
        """Simulated time [s] (host-side bookkeeping)."""

    ARRAYS = ("x", "x_res", "q", "v", "w", "f", "t", "dissipated")
    """Names of the state's arrays (those of :meth:`state_dict`)."""

    def assign(self, other: State) -> None:
        """Copy every array of ``other`` into this state (same N and device)."""
        for name in self.ARRAYS:
            wp.copy(getattr(self, name), getattr(other, name))
        self.time = other.time

    def arrays(self) -> dict[str, wp.array]:
        """The live device arrays of :meth:`state_dict`, by the same names (not copies)."""
        return {name: getattr(self, name) for name in self.ARRAYS}

    def state_dict(self) -> dict[str, np.ndarray]:
        """Every array (:attr:`ARRAYS`), copied to the host, by name; :attr:`time` is not included."""
        return {k: a.numpy().copy() for k, a in self.arrays().items()}

    def load_state_dict(self, d) -> None:
        """Restore :meth:`state_dict`'s arrays (same N).

        Raises:
            ValueError: a name is missing, or an array has another shape or dtype than this state's.
        """
        from sqwarp.contacts import assign_arrays

        assign_arrays(self.arrays(), d, "particle")

    def clone(self) -> State:
        """A deep copy on the same device."""
        s = State(self.particle_count, device=str(self.device))
        s.assign(self)
        return s

    def set_from_numpy(
        self,
        x: np.ndarray,
        q: np.ndarray | None = None,
        v: np.ndarray | None = None,
        w: np.ndarray | None = None,
    ) -> None:
        """Set positions (N, 3), quaternions (N, 4) xyzw, velocities (N, 3), angular velocities (N, 3) from host
        arrays (float64 accepted, stored as float32). Missing arrays are left as they are."""
        x64 = np.asarray(x, np.float64).reshape(-1, 3)
        x32 = x64.astype(np.float32)
        self.x.assign(x32)
        self.x_res.assign((x64 - x32.astype(np.float64)).astype(np.float32))
        if q is not None:
            qq = np.asarray(q, np.float64).reshape(-1, 4)
            qq = qq / np.linalg.norm(qq, axis=1, keepdims=True)
            self.q.assign(qq.astype(np.float32))
        if v is not None:
            self.v.assign(np.asarray(v, np.float32).reshape(-1, 3))
        if w is not None:
            self.w.assign(np.asarray(w, np.float32).reshape(-1, 3))
