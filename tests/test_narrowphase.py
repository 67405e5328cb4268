# SPDX-License-Identifier: Apache-2.0
"""Narrow phase (deepest-point Newton with warm start and homotopy fallback) against an independent float64
oracle (``narrowphase_reference.py``: dense surface sampling, a pattern search and a polish by quadratic fits
to objective values; no analytic derivatives and no Lagrange system) on random overlapping pose pairs of every
shape class of the study."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp
from narrowphase_reference import contact_geometry, random_overlapping_pairs
from sqwarp.kernels.narrowphase import FLAG_FALLBACK, launch_narrowphase, make_narrowphase_kernel

from sqwarp.contact_data import ContactData
from sqwarp.model import Model
from sqwarp.shapes import Superquadric
from sqwarp.state import State

CLASSES = [(A, B) for A in (1.0 / 3.0, 1.0, 3.0) for B in (2.0, 3.0, 5.0, 8.0)]
PAIRS_PER_CLASS = 1000


def _run(shape_a: Superquadric, shape_b: Superquadric, xa, qa, xb, qb, device, contacts=None, exps=None):
    K = len(xa)
    model = Model.from_shapes([shape_a] * K + [shape_b] * K, device=device)
    st = State(2 * K, device)
    st.set_from_numpy(np.concatenate([xa, xb]), np.concatenate([qa, qb]))
    pairs = SimpleNamespace(
        pair_i=wp.array(np.arange(K, dtype=np.int32), device=device),
        pair_j=wp.array(np.arange(K, 2 * K, dtype=np.int32), device=device),
        pair_count=wp.array([K], dtype=wp.int32, device=device),
        capacity=K,
    )
    c = contacts or ContactData(K, device)
    kernel = make_narrowphase_kernel(model.exponent_class if exps is None else exps)
    launch_narrowphase(kernel, model, st, pairs, c)
    return c


def _errors(c: ContactData, ref: dict, amin: float):
    ov = c.overlap.numpy().astype(np.float64)
    nr = c.normal.numpy().astype(np.float64)
    d_ov = np.abs(ov - ref["overlap"])
    ok_ov = (d_ov < 1e-2 * np.abs(ref["overlap"])) | (d_ov < 1e-3 * amin)
    cosang = np.clip(np.sum(nr * ref["normal"], axis=1), -1.0, 1.0)
    ang = np.degrees(np.arccos(cosang))
    return ok_ov, ang, d_ov


@pytest.mark.parametrize("A,B", CLASSES, ids=[f"A{A:.3g}-B{B:g}" for A, B in CLASSES])
def test_narrowphase_against_oracle(device, A, B):
    """1,000 random overlapping pose pairs (overlap 0.5-15 % of the smallest semi-axis, random orientations) per
    class A in {1/3, 1, 3} x B in {2, 3, 5, 8}: overlap within 1 % of the oracle's or 1e-3 of the smallest
    semi-axis, normal within 1 degree, no failure after the fallback (the issue's < 1e-4 of pairs is < 0.1 pair
    per class). The oracle is float64 and converged to ~1e-9; the device code is float32, whose round-off on
    the overlap (~1e-6 a) is far inside these bounds. Run twice: cold (centre-line start and homotopy) and warm
    (the stored solution of a slightly moved pose: the same check after a small rigid motion)."""
    rng = np.random.default_rng(int(100 * A + B))
    s = Superquadric.from_aspect(A, B, 1.0)
    abc, mn = np.array([s.a, s.b, s.c]), np.array([s.m, s.n])
    xa, qa, xb, qb = random_overlapping_pairs(rng, PAIRS_PER_CLASS, abc, mn, abc, mn)
    ref = contact_geometry(xa, qa, abc, mn, xb, qb, abc, mn)
    amin = min(s.a, s.b, s.c)
    assert np.all(ref["in_contact"])
    c = _run(s, s, xa, qa, xb, qb, device)
    ok_ov, ang, d_ov = _errors(c, ref, amin)
    stats = c.stats.numpy()
    assert stats[0] == 0, f"{stats[0]} failures after fallback"
    assert ok_ov.all(), f"overlap errors: worst {d_ov.max():.3e} (n bad {np.sum(~ok_ov)})"
    assert ang.max() < 1.0, f"normal error {ang.max():.3f} deg"
    assert np.all(c.status.numpy() == 1)

    # warm start: move B by a small rigid motion (as between two steps), reuse the stored points
    xb2 = xb + rng.normal(scale=2e-3 * amin, size=xb.shape)
    ref2 = contact_geometry(xa, qa, abc, mn, xb2, qb, abc, mn)
    keep = ref2["in_contact"]
    c2 = _run(s, s, xa, qa, xb2, qb, device, contacts=c)
    ok2, ang2, _ = _errors(c2, ref2, amin)
    assert c2.stats.numpy()[0] == 0
    assert ok2[keep].all() and ang2[keep].max() < 1.0
    # a warm start needs few iterations (quadratic convergence from a nearby point)
    it = c2.iterations_numpy()[keep]
    assert np.mean(it) < 6.0


def test_sphere_limit_exact(device):
    """Sphere pairs (A = 1, B = 2, different radii): overlap r_a + r_b - |d| and normal d/|d| exactly, to 1e-6
    relative to the radius (float32 round-off of positions of order 1 is 6e-8; the solve is exact for spheres,
    the centre-line start is already the solution)."""
    rng = np.random.default_rng(7)
    K = 500
    ra, rb = 1.0, 0.6
    u = rng.normal(size=(K, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dist = (ra + rb) - rng.uniform(1e-3, 0.3, K)
    q = rng.normal(size=(2 * K, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    c = _run(
        Superquadric(ra, ra, ra, 2, 2),
        Superquadric(rb, rb, rb, 2, 2),
        np.zeros((K, 3)),
        q[:K],
        u * dist[:, None],
        q[K:],
        device,
        exps=(2.0, 2.0),
    )
    assert np.abs(c.overlap.numpy() - (ra + rb - dist)).max() < 1e-6 * ra
    assert np.abs(c.normal.numpy() - u).max() < 1e-6
    pa = c.point_a.numpy()
    assert np.abs(pa - u * ra).max() < 1e-6 * ra
    assert np.all((c.flags_numpy() & FLAG_FALLBACK) == 0)


def test_mixed_exponent_class(device):
    """Mixed shapes in one model use the run-time (general) exponent class: an A = 3, B = 2 ellipsoid against an
    A = 1, B = 5 superball, against the same float64 oracle and tolerances as above."""
    rng = np.random.default_rng(11)
    sa = Superquadric.from_aspect(3.0, 2.0, 1.0)
    sb = Superquadric.from_aspect(1.0, 5.0, 1.0)
    abca, mna = np.array([sa.a, sa.b, sa.c]), np.array([sa.m, sa.n])
    abcb, mnb = np.array([sb.a, sb.b, sb.c]), np.array([sb.m, sb.n])
    xa, qa, xb, qb = random_overlapping_pairs(rng, 300, abca, mna, abcb, mnb)
    ref = contact_geometry(xa, qa, abca, mna, xb, qb, abcb, mnb)
    c = _run(sa, sb, xa, qa, xb, qb, device)
    ok_ov, ang, d_ov = _errors(c, ref, min(sa.a, sb.a, sa.c, sb.c))
    assert c.stats.numpy()[0] == 0
    assert ok_ov.all() and ang.max() < 1.0


def test_never_nan_on_degenerate_input(device):
    """Coincident centres and exactly face-to-face blocky pairs are degenerate for the Newton solve (no
    centre-line direction, a flat objective); outputs must stay finite and failures be counted, never NaN."""
    s = Superquadric.from_aspect(1.0, 8.0, 1.0)
    K = 4
    q = np.tile([0.0, 0.0, 0.0, 1.0], (K, 1))
    xa = np.zeros((K, 3))
    xb = np.array([[0.0, 0.0, 0.0], [2 * s.a * 0.95, 0, 0], [0, 2 * s.a * 0.99, 0], [0, 0, 1e-6]])
    c = _run(s, s, xa, q, xb, q, device)
    for name in ("overlap", "normal", "point_a", "point_b", "radii"):
        assert np.all(np.isfinite(c.__getattribute__(name).numpy())), name
