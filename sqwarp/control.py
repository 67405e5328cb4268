# SPDX-License-Identifier: Apache-2.0
"""Prescribed inputs of a run (Newton's ``Control`` pattern): the walls' reference points, prescribed velocities
and on/off flags (the gate is removed by switching it off, or lifted by giving it a velocity). It owns those
device arrays; the solver's wall kernels read them (and move each point by its velocity every step).

Names of :meth:`Control.state_dict`: ``wall_point`` (W, 3) [m], ``wall_velocity`` (W, 3) [m/s], ``wall_active``
(W,) int32 (1: on).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from sqwarp.contacts import assign_arrays


class Control:
    """Wall motion and gate state of one system.

    Args:
        walls: the model's wall descriptions (:class:`~sqwarp.model.PlaneWall`), whose ``active`` and ``velocity``
            fields are kept equal to the device arrays (the host-side mirror, e.g. for output).
        point, velocity, active: device arrays (W,) vec3, vec3 and int32 (zero-length ``point`` without walls).

    Made by :meth:`sqwarp.solver.Solver.new_control` (or the solver's own, ``solver.control``).
    """

    def __init__(self, walls: Sequence, point, velocity, active) -> None:
        self.walls = walls
        self.point = point
        self.velocity = velocity
        self.active = active

    def set_wall_active(self, index: int, active: bool) -> None:
        """Switch a wall on or off (host side, between blocks): the gate is removed this way."""
        a = self.active.numpy()
        a[index] = 1 if active else 0
        self.active.assign(a)
        self.walls[index].active = bool(active)

    def set_wall_velocity(self, index: int, velocity) -> None:
        """Prescribe a wall's velocity [m/s] from now on (host side, between blocks)."""
        v = self.velocity.numpy()
        v[index] = np.asarray(velocity, np.float32)
        self.velocity.assign(v)
        self.walls[index].velocity = tuple(float(c) for c in velocity)

    def arrays(self) -> dict[str, object]:
        """The live device arrays of :meth:`state_dict`, by the same names (not copies)."""
        return {"wall_point": self.point, "wall_velocity": self.velocity, "wall_active": self.active}

    def state_dict(self) -> dict[str, np.ndarray]:
        """The wall points, velocities and on/off flags, copied to the host, by name."""
        return {k: a.numpy().copy() for k, a in self.arrays().items()}

    def load_state_dict(self, d: Mapping[str, np.ndarray]) -> None:
        """Restore :meth:`state_dict`'s arrays, and the host-side mirror in ``walls`` (``active``, ``velocity``).

        Raises:
            ValueError: a name is missing, or an array has another shape or dtype than this object's.
        """
        assign_arrays(self.arrays(), d, "control")
        act, vel = d["wall_active"], d["wall_velocity"]
        for k, w in enumerate(self.walls):
            w.active = bool(act[k])
            w.velocity = tuple(float(c) for c in vel[k])


__all__ = ["Control"]
