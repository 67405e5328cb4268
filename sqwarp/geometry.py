# SPDX-License-Identifier: Apache-2.0
"""Host-side geometry queries that run the device code (no second implementation): on the CPU, or, where Warp
has no CPU compiler (a GPU-only copy of Warp without its CPU compiler), on the first CUDA
device (:func:`host_query_device`, defined in :mod:`sqwarp._warp`)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from sqwarp._warp import host_query_device


def pair_overlaps(
    x: np.ndarray,
    q: np.ndarray,
    shapes: list,
    pair_i: np.ndarray,
    pair_j: np.ndarray,
    device: str | None = None,
) -> np.ndarray:
    """Deepest-point overlap [m] of each listed pair (> 0: overlapping, <= 0: apart), float64 (K,).

    Args:
        x: Centres (N, 3) [m]. q: Quaternions (N, 4), (x, y, z, w). shapes: N Superquadric objects.
        pair_i, pair_j: Particle indices (K,) of the pairs to test.
        device: Warp device (default :func:`host_query_device`).
    """
    import warp as wp

    from sqwarp.contact_data import ContactData
    from sqwarp.kernels.narrowphase import launch_narrowphase, make_narrowphase_kernel
    from sqwarp.model import Model
    from sqwarp.state import State

    device = device or host_query_device()
    K = len(pair_i)
    if K == 0:
        return np.zeros(0)
    model = Model.from_shapes(shapes, device=device)
    st = State(len(shapes), device)
    st.set_from_numpy(x, q)
    pairs = SimpleNamespace(
        pair_i=wp.array(np.asarray(pair_i, np.int32), device=device),
        pair_j=wp.array(np.asarray(pair_j, np.int32), device=device),
        pair_count=wp.array([K], dtype=wp.int32, device=device),
        capacity=K,
    )
    c = ContactData(K, device)
    launch_narrowphase(make_narrowphase_kernel(model.exponent_class), model, st, pairs, c)
    ov = c.overlap.numpy().astype(np.float64)
    return np.where(c.status.numpy() == 1, ov, np.minimum(ov, 0.0))


__all__ = ["host_query_device", "pair_overlaps"]
