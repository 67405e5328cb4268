# SPDX-License-Identifier: Apache-2.0
"""Quaternions on the host (numpy, float64), convention (x, y, z, w), body-to-world. The one host conversion
from quaternions to rotation matrices; device code uses Warp's ``wp.quat_to_matrix`` (same (x, y, z, w)
convention, ``wp.quat`` stores x, y, z, w, and the same body-to-world matrix; checked in tests/test_layering.py)."""

from __future__ import annotations

import numpy as np


def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions (x, y, z, w), body-to-world: ``x_world = R @ x_body``.

    Args:
        q: Quaternions, shape (N, 4) or (4,), (x, y, z, w) order; normalised here.

    Returns:
        ``numpy.ndarray`` float64 of shape (N, 3, 3) (or (3, 3) for a single quaternion). Column ``k`` of
        ``R`` is body axis ``k`` in world coordinates; row ``k`` is world axis ``k`` in body coordinates.
    """
    qq = np.asarray(q, dtype=np.float64)
    single = qq.ndim == 1
    qq = qq.reshape(-1, 4)
    qq = qq / np.linalg.norm(qq, axis=1)[:, None]
    x, y, z, w = qq.T
    R = np.empty((qq.shape[0], 3, 3))
    R[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[:, 0, 1] = 2.0 * (x * y - z * w)
    R[:, 0, 2] = 2.0 * (x * z + y * w)
    R[:, 1, 0] = 2.0 * (x * y + z * w)
    R[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[:, 1, 2] = 2.0 * (y * z - x * w)
    R[:, 2, 0] = 2.0 * (x * z - y * w)
    R[:, 2, 1] = 2.0 * (y * z + x * w)
    R[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R[0] if single else R


__all__ = ["rotation_matrices"]
