# SPDX-License-Identifier: Apache-2.0
"""Random sequential insertion (``sqwarp.scene.insertion``, ``deposition.insertion = "random"``): the inserted
particles overlap neither each other nor the region's walls, checked against the float64 oracle of
``tests/narrowphase_reference.py``; the count, the determinism, the orientations and the config switch."""

from __future__ import annotations

import copy

import narrowphase_reference as nr
import numpy as np
import pytest

from sqwarp.metrics import axis_extents, support_function
from sqwarp.quat import rotation_matrices
from sqwarp.scene.insertion import InsertionRegion, _sequential_keep, insertion_height, random_insertion
from sqwarp.scene.packing import overlapping_pairs, tilt_quaternion
from sqwarp.shapes import Superquadric

GAP = 0.01


def _tiles(shape: Superquadric, n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.tile([shape.a, shape.b, shape.c], (n, 1)), np.tile([shape.m, shape.n], (n, 1))


def _min_gauge(shape: Superquadric, x: np.ndarray, q: np.ndarray) -> float:
    """The smallest ``N_B(p_A)`` (the oracle's deepest point of A's surface in B) over both orders of every pair
    whose bounding spheres intersect: >= 1 means no two particles overlap."""
    pairs = overlapping_pairs(x, shape.bounding_radius)
    assert len(pairs) > 0, "the test needs close pairs"
    abc, mn = [shape.a, shape.b, shape.c], [shape.m, shape.n]
    i, j = pairs[:, 0], pairs[:, 1]
    A = nr.Body.make(np.concatenate([x[i], x[j]]), np.concatenate([q[i], q[j]]), abc, mn)
    B = nr.Body.make(np.concatenate([x[j], x[i]]), np.concatenate([q[j], q[i]]), abc, mn)
    return float(nr.deepest_point(A, B).value.min())


@pytest.mark.parametrize(
    "A, B, orientation",
    [(3.0, 2.0, "random"), (1.0 / 3.0, 2.0, "random"), (1.0, 5.0, "random"), (3.0, 2.0, 45.0)],
)
def test_inserted_particles_do_not_overlap(A, B, orientation):
    """No overlap between inserted particles, by an independent float64 reference: the oracle's deepest point of
    each particle's surface inside each neighbour (``narrowphase_reference.deepest_point``, accurate to ~1e-9).
    The insertion tests particles enlarged by 1 + gap, so a kept pair has ``N_B(p_A) >= 1 + gap`` exactly (the
    gauge of the enlarged body is N_B / (1 + gap)); the bound allows 1e-4 for the float32 deepest-point solve
    that made the decision (it resolves the gauge to about 1e-6). The region is small and starts overfull
    (packing 0.35), so the insertion runs into its jammed regime and grows the region."""
    s = Superquadric.from_aspect(A, B, 3.17e-3)
    n = 160
    region = InsertionRegion((0.0, 0.0, 0.0), (0.02, 0.02, insertion_height(n, s, 0.02 * 0.02, 0.35)))
    ins = random_insertion(s, n, region, rng=4, orientation=orientation, device="cpu", gap=GAP)
    assert len(ins.x) == n and ins.report["count"] == n
    assert ins.report["growths"] >= 1
    assert _min_gauge(s, ins.x, ins.q) >= 1.0 + GAP - 1e-4
    # inside the region: each particle's exact half-extents (closed-form support function) within the box
    e = axis_extents(ins.q, *_tiles(s, n))
    assert np.all(ins.x - e >= np.array(region.lo) - 1e-12)
    assert np.all(ins.x[:, :2] + e[:, :2] <= np.array(region.hi[:2]) + 1e-12)
    assert np.all(ins.x[:, 2] + e[:, 2] <= ins.report["region_top"] + 1e-12)
    assert ins.report["top"] == pytest.approx(float(np.max(ins.x[:, 2] + e[:, 2])), rel=1e-12)
    expected = n * s.volume / (0.02 * 0.02 * ins.report["top"])
    assert ins.report["packing_fraction"] == pytest.approx(expected, rel=1e-12)
    if orientation != "random":
        assert np.allclose(ins.q, tilt_quaternion(orientation), atol=0.0)


def test_insertion_in_a_cylinder_stays_inside_it():
    """Tube runs insert into the tube's disc: every particle's exact support along its radial direction
    (closed form, ``metrics.support_function``) ends inside the radius (round-off 1e-12 m), and the set is
    overlap-free by the oracle as above."""
    s = Superquadric.from_aspect(1.0, 8.0, 6.2e-3)
    R, n = 0.025, 90
    h = insertion_height(n, s, np.pi * R * R, 0.3)
    region = InsertionRegion((0.05 - R, 0.05 - R, 0.0), (0.05 + R, 0.05 + R, h), radius=R, centre=(0.05, 0.05))
    ins = random_insertion(s, n, region, rng=1, device="cpu")
    d = ins.x[:, :2] - 0.05
    r = np.hypot(d[:, 0], d[:, 1])
    u = np.stack([d[:, 0] / r, d[:, 1] / r, np.zeros(n)], axis=1)
    reach = r + support_function(np.einsum("nji,nj->ni", rotation_matrices(ins.q), u), *_tiles(s, n))
    assert np.all(reach <= R + 1e-12)
    assert _min_gauge(s, ins.x, ins.q) >= 1.0 + GAP - 1e-4


def test_insertion_is_deterministic_and_orientations_stay_uniform():
    """Same seed, same particles, bitwise (CPU). Orientations: the insertion keeps or rejects candidates drawn
    uniformly on SO(3), and a rejection depends on the orientation only through the neighbours, so the long axes
    stay close to uniform: |e_z . axis| averages 1/2 for a uniform axis, with a standard error of
    1/sqrt(12 n); 5 standard errors bound it (the walls and the floor favour lying particles slightly)."""
    s = Superquadric.from_aspect(3.0, 2.0, 3.17e-3)
    n = 400
    region = InsertionRegion((0.0, 0.0, 0.0), (0.03, 0.03, insertion_height(n, s, 0.03 * 0.03, 0.15)))
    a = random_insertion(s, n, region, rng=7, device="cpu")
    b = random_insertion(s, n, region, rng=7, device="cpu")
    assert np.array_equal(a.x, b.x) and np.array_equal(a.q, b.q)
    cz = np.abs(rotation_matrices(a.q)[:, 2, 2])
    assert abs(cz.mean() - 0.5) < 5.0 / np.sqrt(12 * n)


def test_sequential_keep_follows_the_order_of_the_batch():
    """Sequential addition in index order, by hand: placed particles 0-1, candidates 2-6. 2 touches placed 1
    (out); 3 is free (in); 4 touches 3 (out); 5 touches only 4, which is out (in); 6 touches 2, which is out, and
    5 (out)."""
    pairs = np.array([[1, 2], [3, 4], [4, 5], [2, 6], [5, 6]])
    keep = _sequential_keep(pairs, 2, 5)
    assert keep.tolist() == [False, True, False, True, False]


def test_random_insertion_config_switch(tmp_path):
    """``deposition.insertion = "random"``: the deposition reports the insertion (method, packing over the
    footprint, top), the generated top matches the particles, the column is denser at its start than the
    lattice's of the same config (bounding spheres of A3-B2 ellipsoids fill 6 % of their cube), and a wrong
    value is refused naming the key."""
    from test_run import TINY

    from sqwarp.config import ConfigError, load_config
    from sqwarp.scene.column import _generate, column_shape

    cfg = copy.deepcopy(TINY)
    cfg["shape"] = {"aspect_ratio": 3.0, "blockiness": 2.0, "d_eq": 0.009}
    cfg["deposition"]["max_time"] = 0.6
    lat = load_config(cfg)
    cfg["deposition"]["insertion"] = "random"
    rnd = load_config(cfg)
    shape = column_shape(rnd)
    xl, ql, rep_l = _generate(lat, shape, "cpu")
    xr, qr, rep_r = _generate(rnd, shape, "cpu")
    assert len(xr) == len(xl) == rep_r["count"]
    assert rep_l["method"] == "lattice" and rep_r["method"] == "random"
    assert rep_r["top"] < 0.5 * rep_l["top"]
    assert rep_r["packing_fraction"] > 2.0 * rep_l["packing_fraction"]
    cfg["deposition"]["insertion"] = "dense"
    with pytest.raises(ConfigError, match="deposition.insertion"):
        load_config(cfg)
