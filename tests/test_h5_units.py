# SPDX-License-Identifier: Apache-2.0
"""Every HDF5 dataset of a run is documented: a ``units`` and a one-line ``description`` attribute on each dataset
of ``result.h5``, ``checkpoint.h5`` and ``prepared.h5`` of a tiny run, and ``docs/hdf5.md`` generated from the
same tables.

References: the tables ``RESULT_DATASETS``, ``CHECKPOINT_DATASETS``, ``PREPARED_DATASETS`` of ``sqwarp.io.h5``
(the single source) and the datasets the run actually wrote.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sqwarp.io.h5 import RESULT_DATASETS, ResultWriter, dataset_doc, schema_markdown

h5py = pytest.importorskip("h5py")
DOCS = Path(__file__).resolve().parent.parent / "docs" / "hdf5.md"


def _datasets(path: Path) -> dict[str, dict]:
    """``{dataset path: attributes}`` of every dataset in an HDF5 file."""
    out = {}

    def visit(name, obj):  # returns None: visititems stops at the first non-None return
        if isinstance(obj, h5py.Dataset):
            out[name] = dict(obj.attrs)

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return out


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """test_run.TINY (a 75-sphere column collapse, CPU, ~8 s)."""
    from test_run import TINY

    from sqwarp.runner import run

    return run(TINY, out=tmp_path_factory.mktemp("runs") / "tiny_h5", device="cpu", progress=False)


@pytest.mark.parametrize("name", ["result.h5", "checkpoint.h5", "prepared.h5"])
def test_every_dataset_has_units_and_description(tiny_run, name):
    """Each dataset of the file has non-empty string attributes ``units`` and ``description``; result.h5 has
    every group of the schema (particles, frames, series, orientation, velocity_field)."""
    ds = _datasets(tiny_run.out / name)
    assert ds
    for path, attrs in ds.items():
        for key in ("units", "description"):
            value = attrs.get(key)
            value = value.decode() if isinstance(value, bytes) else value
            assert isinstance(value, str) and value.strip(), f"{name}:/{path} has no {key}"
    if name == "result.h5":
        groups = {p.split("/")[0] for p in ds}
        assert groups == {"particles", "frames", "series", "orientation", "velocity_field"}
        assert all(dataset_doc(p) is not None for p in ds)  # every dataset is in the table
        with h5py.File(tiny_run.out / name, "r") as f:
            assert f["frames/position"].attrs["units"] == "m" and f["series/contact_count"].attrs["units"] == "1"


def test_appended_file_of_an_older_version_gets_documented(tmp_path):
    """A result.h5 without the attributes (written before they existed) gets them when a ResultWriter appends to
    it (resume); group arrays written later are documented as they are created."""
    parts = {
        "semi_axes": np.ones((3, 3)),
        "exponents": np.full((3, 2), 2.0),
        "mass": np.ones(3),
        "inertia": np.ones((3, 3)),
    }
    attrs = {"sqwarp_version": "0", "warp_version": "0", "device": "cpu", "config": ""}
    path = tmp_path / "result.h5"
    with ResultWriter(path, particles=parts, attrs=attrs):
        pass
    with h5py.File(path, "r+") as f:
        for name in list(_datasets(path)):
            del f[name].attrs["units"], f[name].attrs["description"]
    with ResultWriter(path, mode="a") as w:
        w.write_group_arrays("velocity_field", {"t_0.2500": np.zeros((2, 3)), "x_edges": np.arange(4.0)})
    ds = _datasets(path)
    assert all(a.get("units") for a in ds.values()), ds
    assert ds["velocity_field/t_0.2500"]["units"] == "m/s"


def test_docs_hdf5_md_up_to_date():
    """docs/hdf5.md holds exactly the tables generated from the schema (regenerate with
    ``python -c "from sqwarp.io.h5 import write_schema_docs as w; w('docs/hdf5.md')"``)."""
    assert schema_markdown() in DOCS.read_text(), "docs/hdf5.md is out of date: run sqwarp.io.h5.write_schema_docs"
    assert all(f"`/{k}`" in DOCS.read_text() for k in RESULT_DATASETS)
