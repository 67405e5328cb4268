# SPDX-License-Identifier: Apache-2.0
"""Run-directory I/O: ``result.h5`` (HDF5), checkpoints, prepared columns and VTK XML files for ParaView.

h5py is imported inside the functions that use it, so importing this package needs only NumPy.
"""

from __future__ import annotations

from sqwarp.io.h5 import (
    FRAME_FIELDS,
    REQUIRED_ATTRS,
    REQUIRED_SERIES,
    PreparedColumn,
    ResultWriter,
    open_result,
    read_checkpoint,
    read_prepared,
    write_checkpoint,
    write_prepared,
)
from sqwarp.io.vtk import VtkSeries, superquadric_mesh, write_mesh_vtp, write_pvd, write_vtp

__all__ = [
    "FRAME_FIELDS",
    "REQUIRED_ATTRS",
    "REQUIRED_SERIES",
    "PreparedColumn",
    "ResultWriter",
    "VtkSeries",
    "open_result",
    "read_checkpoint",
    "read_prepared",
    "superquadric_mesh",
    "write_checkpoint",
    "write_mesh_vtp",
    "write_prepared",
    "write_pvd",
    "write_vtp",
]
