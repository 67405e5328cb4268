# SPDX-License-Identifier: Apache-2.0
"""The contact state of a run (Newton's ``Contacts`` pattern): the pair list, the per-pair contact data and
history, and each particle's wall-contact slots. It owns those arrays; :class:`~sqwarp.solver.Solver` reads and
writes them (``solver.step(state, contacts=...)``, ``solver.simulate(state, steps, contacts=...)``; without the
argument, the solver's own, ``solver.contact_set``). :meth:`Contacts.state_dict` names every array a resume needs,
so a checkpoint is a dictionary of named arrays.

Names of :meth:`Contacts.state_dict` (all device arrays copied to numpy):

- ``pairs/<name>``: the pair list (:meth:`sqwarp.pairlist.PairList.persistent_dict`: ``pair_i``, ``pair_j``,
  ``row_start``, ``counts``, ``pair_count``, ``valid_count``, ``x_ref``, and ``q_ref`` with the box filter);
- ``data/<name>``: the per-pair history and warm starts (:meth:`sqwarp.contact_data.ContactData.persistent_names`);
- ``walls/<name>``: the wall-contact slot table and its histories (``slot_wall``, ``hist_xi``, ``hist_es``,
  ``hist_rs``) and the work of moving walls on each particle (``work``).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

WALL_SLOT_ARRAYS = ("hist_xi", "hist_es", "hist_rs", "slot_wall", "work")
"""The wall arrays a :class:`Contacts` carries (the wall kernel clears a slot only when its contact ends)."""


class Contacts:
    """Pair list, per-pair contact data and history, and wall-contact slots of one system.

    Args:
        pairs: the :class:`~sqwarp.pairlist.PairList`.
        data: the :class:`~sqwarp.contact_data.ContactData` of its slots (same capacity).
        walls: the ``WallArrays`` (``kernels/walls.py``) whose slot table this object carries (the arrays of the
            wall kernel's ``Walls`` bundle; its motion arrays are the :class:`~sqwarp.control.Control`'s).

    Made by :meth:`sqwarp.solver.Solver.new_contacts` (or the solver's own, ``solver.contact_set``).
    """

    def __init__(self, pairs, data, walls) -> None:
        self.pairs = pairs
        self.data = data
        self.walls = walls
        self.built = False
        """Whether the pair list was built for the current state (the solver builds it on first use)."""

    def arrays(self) -> dict[str, object]:
        """The live device arrays of :meth:`state_dict`, by the same names (for snapshots; not copies)."""
        out = {f"pairs/{k}": a for k, a in self.pairs.persistent_dict().items()}
        out.update({f"data/{k}": getattr(self.data, k) for k in self.data.persistent_names()})
        out.update({f"walls/{k}": getattr(self.walls, k) for k in WALL_SLOT_ARRAYS})
        return out

    def state_dict(self) -> dict[str, np.ndarray]:
        """Every array a resume needs, copied to the host, by name (see the module docstring)."""
        return {k: a.numpy().copy() for k, a in self.arrays().items()}

    def load_state_dict(self, d: Mapping[str, np.ndarray]) -> None:
        """Restore :meth:`state_dict`'s arrays (host side, between steps). The wall slots per particle follow the
        saved table; the pair-list capacity must be the saved one (build the solver with it).

        Raises:
            ValueError: a name is missing, or an array has another shape or dtype than this object's.
        """
        n = self.walls.particle_count
        sw = d.get("walls/slot_wall")
        if sw is not None and n and sw.size % n == 0 and sw.size // n != self.walls.slots:
            self.walls.set_slots(sw.size // n)
        assign_arrays(self.arrays(), d, "contacts")
        self.built = True


def assign_arrays(arrays: Mapping[str, object], d: Mapping[str, np.ndarray], what: str) -> None:
    """Check every array of ``d`` against ``arrays`` (names, shapes, dtypes), then assign them all."""
    bad = []
    for k, a in arrays.items():
        s = d.get(k)
        ref = a.numpy()
        if s is None:
            bad.append(f"{k} missing")
        elif s.shape != ref.shape or s.dtype != ref.dtype:
            bad.append(f"{k}: {s.dtype}{list(s.shape)} for {ref.dtype}{list(ref.shape)}")
    if bad:
        raise ValueError(f"{what} state does not match: " + "; ".join(bad))
    for k, a in arrays.items():
        a.assign(d[k])


__all__ = ["WALL_SLOT_ARRAYS", "Contacts", "assign_arrays"]
