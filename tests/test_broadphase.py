# SPDX-License-Identifier: Apache-2.0
"""Broad phase (``kernels/broadphase.py``, ``sqwarp.pairlist.PairList``) against float64 brute force.

Pair criterion: ``|x_i - x_j| < r_i + r_j + skin``, decided on the device in float32. The reference is the
exact O(N^2) test in float64 on the same float32 inputs. The two can disagree only for pairs whose distance
lies within float32 round-off of the cut-off (relative error a few 1e-7), so each comparison treats pairs with
``|d - cut| <= 1e-5 cut`` as "either way" (a band 30x wider than the round-off) and requires exact agreement
for all others; the random configurations below have at most a handful of such pairs, usually none.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from sqwarp.kernels.broadphase import OBB_EPS, launch_exclusive_scan, obb_overlap, scan_scratch

from sqwarp.pairlist import PairList, gather_pair_data

# Relative half-width of the band of borderline distances (see the module docstring).
BAND = 1.0e-5


# ---------------------------------------------------------------------------------------------- references


def brute_force_pairs(x: np.ndarray, r: np.ndarray, skin: float) -> tuple[set, ...]:
    """float64 O(N^2) reference: (pairs clearly inside the cut-off, pairs inside cut-off + band)."""
    x64 = x.astype(np.float64)
    r64 = r.astype(np.float64)
    d = np.linalg.norm(x64[:, None, :] - x64[None, :, :], axis=-1)
    cut = r64[:, None] + r64[None, :] + skin
    upper = np.triu(np.ones_like(d, dtype=bool), 1)
    strict = np.nonzero(upper & (d < cut * (1.0 - BAND)))
    loose = np.nonzero(upper & (d < cut * (1.0 + BAND)))
    return set(zip(*(a.tolist() for a in strict), strict=True)), set(zip(*(a.tolist() for a in loose), strict=True))


def assert_pairs_match(pairs: np.ndarray, strict: set, loose: set) -> None:
    got = set(map(tuple, pairs.tolist()))
    assert len(got) == len(pairs), "duplicate pairs"
    assert strict <= got, f"missing pairs: {sorted(strict - got)[:10]}"
    assert got <= loose, f"spurious pairs: {sorted(got - loose)[:10]}"


def assert_row_major(pairs: np.ndarray, n: int) -> None:
    """Stored order: increasing i, then increasing j, and i < j."""
    assert np.all(pairs[:, 0] < pairs[:, 1])
    key = pairs[:, 0].astype(np.int64) * n + pairs[:, 1]
    assert np.all(np.diff(key) > 0)


def make_pack(rng: np.random.Generator, n: int, offset=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Dense jittered-lattice pack (spacing 1 m) of mixed particles: bounding radii from three populations
    (0.3, 0.5 and 1.0 m, +-10 %), as for small spheres, elongated and large blocky superquadrics; ids shuffled
    so that they are not spatially ordered. Float32, shifted by ``offset`` (negative coordinates)."""
    k = int(np.ceil(n ** (1.0 / 3.0)))
    g = np.stack(np.meshgrid(*(np.arange(k),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)[:n]
    x = g + rng.uniform(-0.3, 0.3, g.shape) + np.asarray(offset)
    x = x[rng.permutation(n)]
    base = rng.choice([0.3, 0.5, 1.0], size=n, p=[0.5, 0.35, 0.15])
    r = base * rng.uniform(0.9, 1.1, n)
    return x.astype(np.float32), r.astype(np.float32)


def make_clusters(rng: np.random.Generator, n_clusters: int, per: int, spread: float, offset) -> tuple:
    """Clusters of particles scattered over a domain much larger than hash-table dims x cell width, so that
    distant cells alias onto the same table entries (tests the distance check behind the grid query)."""
    centres = rng.uniform(0.0, spread, (n_clusters, 3))
    x = (centres[:, None, :] + rng.normal(0.0, 1.0, (n_clusters, per, 3))).reshape(-1, 3) + np.asarray(offset)
    r = rng.uniform(0.2, 0.8, len(x))
    return x.astype(np.float32), r.astype(np.float32)


def build_list(x: np.ndarray, r: np.ndarray, skin: float, device: str, capacity: int) -> PairList:
    pl = PairList(len(x), capacity, skin, device)
    pl.build(
        wp.array(x, dtype=wp.vec3, device=device),
        wp.array(r, dtype=wp.float32, device=device),
        float(r.max()),
    )
    return pl


def expected_remap(old_pairs: np.ndarray, new_pairs: np.ndarray) -> np.ndarray:
    slot = {p: k for k, p in enumerate(map(tuple, old_pairs.tolist()))}
    return np.array([slot.get(p, -1) for p in map(tuple, new_pairs.tolist())], dtype=np.int64)


# ---------------------------------------------------------------------------------------------- pair list


@pytest.mark.parametrize("n", [1, 1000, 1024, 1025, 70_001, 1024 * 1024 + 5])
def test_exclusive_scan(device, n):
    """Reference: numpy's exclusive cumulative sum (int64, exact). The tiled scan is integer arithmetic, so
    agreement is exact; sizes cover one partial tile, exact tile multiples, and one, two and three levels of
    tile sums (three above 1024^2)."""
    rng = np.random.default_rng(n)
    counts = rng.integers(0, 40, n).astype(np.int32)
    src = wp.array(counts, dtype=wp.int32, device=device)
    dst = wp.full(n, -7, dtype=wp.int32, device=device)
    launch_exclusive_scan(src, dst, scan_scratch(n, device))
    ref = np.concatenate([[0], np.cumsum(counts.astype(np.int64))[:-1]])
    np.testing.assert_array_equal(dst.numpy(), ref)


@pytest.mark.parametrize("case", ["dense_pack", "aliased_clusters"])
def test_pairs_match_brute_force(device, case):
    """Reference: exact float64 O(N^2) pair set on the same float32 inputs. Tolerance: pairs within the
    1e-5 relative band of the cut-off may go either way (float32 round-off of the distance test is ~1e-7
    relative, see module docstring); all others must agree exactly. Also checks the stored order (row-major,
    j ascending) and the counts/row_start/pair_count bookkeeping, which are exact integers."""
    rng = np.random.default_rng(7)
    if case == "dense_pack":
        x, r = make_pack(rng, 1500, offset=(-7.3, 2.1, -40.0))
        skin = 0.1
    else:
        x, r = make_clusters(rng, 40, 20, 120.0, offset=(-300.0, 150.0, 7.0))
        skin = 0.25
    strict, loose = brute_force_pairs(x, r, skin)
    pl = build_list(x, r, skin, device, capacity=4 * len(loose) + 16)
    pairs = pl.pairs_numpy()
    assert int(pl.overflow.numpy()[0]) == 0 and not pl.overflowed()
    assert int(pl.pair_count.numpy()[0]) == len(pairs) == int(pl.counts.numpy().sum())
    assert_pairs_match(pairs, strict, loose)
    assert_row_major(pairs, len(x))
    counts = np.bincount(pairs[:, 0], minlength=len(x))
    np.testing.assert_array_equal(pl.counts.numpy(), counts)
    np.testing.assert_array_equal(pl.row_start.numpy(), np.concatenate([[0], np.cumsum(counts)[:-1]]))
    np.testing.assert_array_equal(pl.x_ref.numpy(), x)
    assert int(pl.rebuild_count.numpy()[0]) == 1
    np.testing.assert_array_equal(pl.remap.numpy(), -1)  # first build: nothing to carry over
    assert len(strict) > 500  # the configuration is not trivial


def test_overflow_grow_and_rollback(device):
    """Reference: the float64 brute-force pair set (band as in the module docstring) and exact integer
    bookkeeping. With capacity < pair count the overflow word must hold the true count (sticky across a
    later build that fits), the stored pairs must be a subset of the true ones; after grow() and a rebuild
    the list is exact. remap after grow refers to the list before it; after restoring persistent_arrays()
    (a solver's rollback) it refers to the restored list."""
    rng = np.random.default_rng(11)
    x0, r = make_pack(rng, 600)
    skin = 0.1
    strict, loose = brute_force_pairs(x0, r, skin)
    assert strict == loose  # no borderline pairs here, so the true count is exact
    true_count = len(strict)
    cap = true_count // 2
    xa = wp.array(x0, dtype=wp.vec3, device=device)
    ra = wp.array(r, dtype=wp.float32, device=device)
    r_max = float(r.max())
    pl = PairList(len(x0), cap, skin, device)
    pl.build(xa, ra, r_max)
    assert pl.overflowed()
    assert int(pl.overflow.numpy()[0]) == true_count
    assert int(pl.pair_count.numpy()[0]) == true_count
    stored = pl.pairs_numpy()
    assert len(stored) == cap
    assert set(map(tuple, stored.tolist())) <= strict

    # A later build that fits must not clear the flag (the solver checks once per block of steps).
    x_sparse = (x0 * 3.0).astype(np.float32)
    xa.assign(x_sparse)
    pl.build(xa, ra, r_max)
    assert int(pl.pair_count.numpy()[0]) < cap
    assert pl.overflowed()
    sparse_pairs = pl.pairs_numpy()

    pl.grow()
    assert pl.capacity >= int(np.ceil(1.25 * true_count))
    assert not pl.overflowed()
    assert pl.pair_i.shape[0] == pl.remap.shape[0] == pl.capacity
    np.testing.assert_array_equal(pl.pairs_numpy(), sparse_pairs)  # grow keeps the current list
    xa.assign(x0)
    pl.build(xa, ra, r_max)
    assert not pl.overflowed()
    pairs = pl.pairs_numpy()
    assert_pairs_match(pairs, strict, loose)
    assert_row_major(pairs, len(x0))
    np.testing.assert_array_equal(pl.remap.numpy()[: len(pairs)], expected_remap(sparse_pairs, pairs))

    # Rollback: snapshot, build elsewhere, restore, grow, rebuild -> remap against the snapshot's list.
    snap = [wp.clone(a) for a in pl.persistent_arrays()]
    xa.assign(x_sparse)
    pl.build(xa, ra, r_max)
    for a, s in zip(pl.persistent_arrays(), snap, strict=True):
        wp.copy(a, s)
    np.testing.assert_array_equal(pl.pairs_numpy(), pairs)
    pl.grow(min_capacity=2 * pl.capacity)
    x1 = (x0 + rng.uniform(-0.02, 0.02, x0.shape)).astype(np.float32)
    xa.assign(x1)
    pl.build(xa, ra, r_max)
    new_pairs = pl.pairs_numpy()
    remap = pl.remap.numpy()
    np.testing.assert_array_equal(remap[: len(new_pairs)], expected_remap(pairs, new_pairs))
    assert np.all(remap[len(new_pairs) :] == -1)
    assert int(pl.rebuild_count.numpy()[0]) == 5


def test_remap_and_gather(device):
    """Reference: pair identities. After moving particles and rebuilding, every pair present in both lists
    must map to its old slot and new pairs to -1 (checked against a dictionary of the old list), and
    gather_pair_data must carry vec3/float32/int32 data along (exact: it is a copy) and write zero for new
    pairs and unused slots."""
    rng = np.random.default_rng(5)
    x0, r = make_pack(rng, 600)
    skin = 0.1
    n = len(x0)
    xa = wp.array(x0, dtype=wp.vec3, device=device)
    ra = wp.array(r, dtype=wp.float32, device=device)
    pl = PairList(n, 8 * n, skin, device)
    pl.build(xa, ra, float(r.max()))
    old_pairs = pl.pairs_numpy()
    k_old = len(old_pairs)

    cap = pl.capacity
    key = np.zeros(cap, np.int32)
    key[:k_old] = old_pairs[:, 0] * n + old_pairs[:, 1]
    vec = np.zeros((cap, 3), np.float32)
    vec[:k_old] = np.column_stack([old_pairs, np.arange(k_old)])
    old_i = wp.array(key, dtype=wp.int32, device=device)
    old_f = wp.array(key.astype(np.float32), dtype=wp.float32, device=device)  # exact below 2^24
    old_v = wp.array(vec, dtype=wp.vec3, device=device)

    x1 = (x0 + rng.uniform(-0.15, 0.15, x0.shape)).astype(np.float32)
    xa.assign(x1)
    pl.build(xa, ra, float(r.max()))
    new_pairs = pl.pairs_numpy()
    k_new = len(new_pairs)
    remap = pl.remap.numpy()
    exp = expected_remap(old_pairs, new_pairs)
    np.testing.assert_array_equal(remap[:k_new], exp)
    assert np.all(remap[k_new:] == -1)
    kept = exp >= 0
    assert 0 < kept.sum() < k_new  # some pairs survive, some are new
    np.testing.assert_array_equal(old_pairs[remap[:k_new][kept]], new_pairs[kept])

    new_i = wp.full(cap, 7, dtype=wp.int32, device=device)
    new_f = wp.full(cap, 7.0, dtype=wp.float32, device=device)
    new_v = wp.full(cap, wp.vec3(7.0, 7.0, 7.0), dtype=wp.vec3, device=device)
    for old, new in ((old_i, new_i), (old_f, new_f), (old_v, new_v)):
        gather_pair_data(pl, old, new)
    gi, gf, gv = new_i.numpy(), new_f.numpy(), new_v.numpy()
    new_key = new_pairs[:, 0] * n + new_pairs[:, 1]
    np.testing.assert_array_equal(gi[:k_new], np.where(kept, new_key, 0))
    np.testing.assert_array_equal(gf[:k_new], np.where(kept, new_key, 0).astype(np.float32))
    exp_v = np.where(kept[:, None], np.column_stack([new_pairs, exp]), 0).astype(np.float32)
    np.testing.assert_array_equal(gv[:k_new], exp_v)
    assert not gi[k_new:].any() and not gf[k_new:].any() and not gv[k_new:].any()


@pytest.mark.parametrize("geometry", [False, True])
def test_contact_data_carry_over(device, geometry):
    """Reference: pair identities, as above. ``ContactData.carry_over`` re-indexes every persistent array (and
    with ``outputs`` the outputs and geometry) through the pair list's 4-byte scratch buffer (``PairList.scratch``,
    its copy of the previous rows, so no memory of its own), vec3 and vec2 arrays one component at a time: each
    array must equal the float64 numpy gather ``old[remap]`` (zero for new pairs and unused slots) exactly, since
    it is a copy, and no array may leak into another through the shared scratch. The build's own remap must be
    unaffected by what a previous carry-over left in the scratch (checked by a second build and carry-over)."""
    from sqwarp.contact_data import GEOMETRY, OUTPUTS, PERSISTENT, ContactData

    rng = np.random.default_rng(9)
    x0, r = make_pack(rng, 400)
    n = len(x0)
    xa = wp.array(x0, dtype=wp.vec3, device=device)
    ra = wp.array(r, dtype=wp.float32, device=device)
    pl = PairList(n, 8 * n, 0.1, device)
    pl.build(xa, ra, float(r.max()))
    # the two-kernel layout (geometry) with the onset-radius history, the fused one without it
    cd = ContactData(pl.capacity, device, geometry=geometry, onset_radius=geometry)
    assert cd.hist_rs.shape[0] == (pl.capacity if geometry else 0)
    assert cd.persistent_names() == (PERSISTENT if geometry else tuple(n for n in PERSISTENT if n != "hist_rs"))
    names = cd.persistent_names() + OUTPUTS + (GEOMETRY if geometry else ())
    assert cd.status.dtype == wp.int8 and cd.warm_flag.dtype == wp.int8 and cd.warm_a.dtype == wp.vec2
    for rnd in range(2):
        pairs_before = pl.pairs_numpy()
        old = {}
        for k, name in enumerate(names):
            a = getattr(cd, name)
            shape = a.numpy().shape
            # distinct values per array, slot and component (exact in float32 and int32; int8 arrays get distinct
            # values per array and a pattern over the slots that a wrong gather would break)
            if a.dtype == wp.int8:
                vals = (k + 1 + 7 * np.arange(np.prod(shape)).reshape(shape)) % 127 + 1
            else:
                vals = (k + 1) * 100000 + np.arange(np.prod(shape)).reshape(shape) % 99991 + rnd * 50000
            old[name] = vals.astype(a.numpy().dtype)
            a.assign(old[name])
        xa.assign((x0 + rng.uniform(-0.15, 0.15, x0.shape)).astype(np.float32))
        pl.build(xa, ra, float(r.max()))
        remap = pl.remap.numpy()
        new_pairs = pl.pairs_numpy()
        k_new = len(new_pairs)
        live = (np.arange(pl.capacity) < k_new) & (remap >= 0)
        assert 0 < live.sum() < k_new
        # the remap against the previous list's pairs (a dict lookup in numpy)
        slot_of = {(int(i), int(j)): s for s, (i, j) in enumerate(pairs_before)}
        exp_remap = np.array([slot_of.get((int(i), int(j)), -1) for i, j in new_pairs])
        np.testing.assert_array_equal(remap[:k_new], exp_remap)
        cd.carry_over(pl, outputs=True)
        for name in names:
            exp = np.where(live.reshape((-1,) + (1,) * (old[name].ndim - 1)), old[name][np.maximum(remap, 0)], 0)
            np.testing.assert_array_equal(getattr(cd, name).numpy(), exp, err_msg=name)


def test_displacement_check(device):
    """Reference: the rebuild criterion max_i |x_i - x_ref_i| > skin / 2. Displacements of 0.49 and 0.51 skin
    are 1e-3 m from the threshold (skin 0.1 m), far above float32 round-off of positions of order 10 m
    (~1e-6 m), so the decision is unambiguous."""
    rng = np.random.default_rng(3)
    x0, r = make_pack(rng, 300)
    skin = 0.1
    xa = wp.array(x0, dtype=wp.vec3, device=device)
    ra = wp.array(r, dtype=wp.float32, device=device)
    pl = PairList(len(x0), 16 * len(x0), skin, device)
    assert pl.needs_rebuild()  # before the first build
    pl.build(xa, ra, float(r.max()))

    def moved(frac: float, which) -> bool:
        d = rng.normal(size=x0.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        x = x0.astype(np.float64).copy()
        x[which] += frac * skin * d[which]
        xa.assign(x.astype(np.float32))
        pl.check_displacement(xa)
        return pl.needs_rebuild()

    assert not moved(0.0, slice(None))
    assert not moved(0.49, slice(None))  # every particle just below skin/2
    assert not moved(0.49, [123])
    assert moved(0.51, [123])  # one particle beyond
    assert moved(0.51, [len(x0) - 1])
    assert not moved(0.3, slice(None))  # the flag is reset by each check
    assert moved(5.0, slice(None))


def test_deterministic(device):
    """Reference: the list itself, and the sorted float64 brute-force list. Rebuilding (same object, and a
    fresh object) must give bit-identical pair_i, pair_j, row_start and counts. The stored order is
    canonical (row-major, j ascending; no atomics), so on every device the list must equal the sorted
    brute-force list, which makes CPU and GPU lists identical without running both in one process. The
    configuration is checked to have no pair in the borderline band, where float32 evaluation order (e.g.
    FMA contraction on the GPU) could legitimately differ."""
    rng = np.random.default_rng(2)
    x, r = make_pack(rng, 800, offset=(3.0, -1.0, 0.5))
    skin = 0.1
    strict, loose = brute_force_pairs(x, r, skin)
    assert strict == loose

    def arrays(pl):
        return [a.numpy().copy() for a in (pl.pair_i, pl.pair_j, pl.row_start, pl.counts, pl.pair_count)]

    pl = build_list(x, r, skin, device, capacity=4 * len(strict))
    first = arrays(pl)
    pl.build(
        wp.array(x, dtype=wp.vec3, device=device),
        wp.array(r, dtype=wp.float32, device=device),
        float(r.max()),
    )
    again = arrays(pl)
    fresh = arrays(build_list(x, r, skin, device, capacity=4 * len(strict)))
    for other in (again, fresh):
        for a, b in zip(first, other, strict=True):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pl.pairs_numpy(), np.array(sorted(strict), dtype=np.int32))
    np.testing.assert_array_equal(pl.remap.numpy()[: len(strict)], np.arange(len(strict)))


def test_build_in_captured_graph(device):
    """Reference: float64 brute force (band as in the module docstring) and the remap dictionary. The
    displacement check plus ``wp.capture_if(need_rebuild, build)`` is captured once and replayed after
    moving the particles in place: the graph must rebuild exactly when needed (device counter), and the
    replayed build must give the exact list and a correct remap (no Python-side buffer swap baked in)."""
    rng = np.random.default_rng(13)
    x0, r = make_pack(rng, 500)
    skin = 0.1
    r_max = float(r.max())
    xa = wp.array(x0, dtype=wp.vec3, device=device)
    ra = wp.array(r, dtype=wp.float32, device=device)
    pl = PairList(len(x0), 16 * len(x0), skin, device)
    pl.build(xa, ra, r_max)

    with wp.ScopedCapture(device=device) as cap:
        pl.check_displacement(xa)
        wp.capture_if(pl.need_rebuild, on_true=lambda: pl.build(xa, ra, r_max))
    assert int(pl.rebuild_count.numpy()[0]) == 1  # capturing does not execute

    xa.assign((x0 + 0.2 * skin).astype(np.float32))  # below skin/2: no rebuild
    wp.capture_launch(cap.graph)
    assert int(pl.rebuild_count.numpy()[0]) == 1
    prev = pl.pairs_numpy()
    for step in range(2):
        x = (x0 + rng.uniform(-0.2, 0.2, x0.shape)).astype(np.float32)
        xa.assign(x)
        wp.capture_launch(cap.graph)
        assert int(pl.rebuild_count.numpy()[0]) == 2 + step
        pairs = pl.pairs_numpy()
        assert_pairs_match(pairs, *brute_force_pairs(x, r, skin))
        np.testing.assert_array_equal(pl.remap.numpy()[: len(pairs)], expected_remap(prev, pairs))
        np.testing.assert_array_equal(pl.x_ref.numpy(), x)
        prev = pairs


# ---------------------------------------------------------------------------------------------- OBB test


@wp.kernel
def _obb_kernel(
    xa: wp.array(dtype=wp.vec3),
    qa: wp.array(dtype=wp.quat),
    ha: wp.array(dtype=wp.vec3),
    xb: wp.array(dtype=wp.vec3),
    qb: wp.array(dtype=wp.quat),
    hb: wp.array(dtype=wp.vec3),
    # outputs
    out: wp.array(dtype=wp.int32),
):
    t = wp.tid()
    out[t] = obb_overlap(xa[t], qa[t], ha[t], xb[t], qb[t], hb[t])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (x, y, z, w), body-to-world, in float64."""
    q = q.astype(np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions stored (x, y, z, w)."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + np.cross(av, bv)
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    return np.concatenate([v, w], axis=-1)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def sat_reference(xa, Ra, ha, xb, Rb, hb, tol_factor: float = 0.0) -> np.ndarray:
    """float64 separating-axis test over the 15 axes, written with explicit world-frame axis vectors (A_i,
    B_j, A_i x B_j, unnormalised). An axis separates if |d.L| > sum_k ha_k |A_k.L| + sum_k hb_k |B_k.L| + tol,
    tol = tol_factor * (sum ha + sum hb) (0 for the exact test). Zero-length cross products never separate."""
    d = xb - xa
    A = np.moveaxis(Ra, -1, 1)  # (P, 3 axes, 3 comps): A[:, i] = i-th column of Ra
    B = np.moveaxis(Rb, -1, 1)
    axes = [A[:, i] for i in range(3)] + [B[:, j] for j in range(3)]
    axes += [np.cross(A[:, i], B[:, j]) for i in range(3) for j in range(3)]
    tol = tol_factor * (ha.sum(1) + hb.sum(1))
    separated = np.zeros(len(d), dtype=bool)
    for L in axes:
        proj_a = np.sum(ha * np.abs(np.einsum("pkc,pc->pk", A, L)), axis=1)
        proj_b = np.sum(hb * np.abs(np.einsum("pkc,pc->pk", B, L)), axis=1)
        separated |= np.abs(np.sum(d * L, axis=1)) > proj_a + proj_b + tol
    return ~separated


def run_obb(device, xa, qa, ha, xb, qb, hb) -> np.ndarray:
    args = [
        wp.array(a.astype(np.float32), dtype=t, device=device)
        for a, t in ((xa, wp.vec3), (qa, wp.quat), (ha, wp.vec3), (xb, wp.vec3), (qb, wp.quat), (hb, wp.vec3))
    ]
    out = wp.zeros(len(xa), dtype=wp.int32, device=device)
    wp.launch(_obb_kernel, dim=len(xa), inputs=args, outputs=[out], device=device)
    return out.numpy()


def random_box_pairs(rng: np.random.Generator, p: int):
    """Box pairs biased to hard cases: log-uniform half extents (aspect up to 40), centre distances up to the
    sum of the circumradii, a quarter with B parallel to A (exactly, or within 1e-7..1e-3 rad, or turned by
    90 degrees), half of those shifted along A's first axis to within +-1e-3 m of face-to-face touching."""
    ha = np.exp(rng.uniform(np.log(0.05), np.log(2.0), (p, 3)))
    hb = np.exp(rng.uniform(np.log(0.05), np.log(2.0), (p, 3)))
    qa = random_quats(rng, p)
    qb = random_quats(rng, p)
    k = p // 4
    small = rng.normal(size=(k, 3))
    small /= np.linalg.norm(small, axis=1, keepdims=True)
    angle = np.where(rng.uniform(size=k) < 0.3, 0.0, 10.0 ** rng.uniform(-7, -3, k))
    angle = np.where(rng.uniform(size=k) < 0.2, np.pi / 2, angle)
    dq = np.column_stack([small * np.sin(angle / 2)[:, None], np.cos(angle / 2)])
    qb[:k] = quat_mul(qa[:k], dq)
    Ra = quat_to_matrix(qa)
    u = rng.normal(size=(p, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dist = rng.uniform(0.0, 1.0, p) * (np.linalg.norm(ha, axis=1) + np.linalg.norm(hb, axis=1))
    xa = rng.uniform(-5.0, 5.0, (p, 3))
    xb = xa + u * dist[:, None]
    # Face-to-face: B shifted along A's axis 0 to just touching +- 1e-3 (parallel pairs of the first quarter).
    m = k // 2
    gap = rng.uniform(-1e-3, 1e-3, m)
    shift = Ra[:m, :, 0] * (ha[:m, 0] + hb[:m, 0] + gap)[:, None]
    xb[:m] = xa[:m] + shift + Ra[:m, :, 1] * (rng.uniform(-0.5, 0.5, m) * ha[:m, 1])[:, None]
    return xa, qa, ha, xb, qb, hb


def sample_in_box(rng: np.random.Generator, h: np.ndarray, m: int) -> np.ndarray:
    """m uniform points in each box [-h, h] (body frame), shape (P, m, 3)."""
    return rng.uniform(-1.0, 1.0, (len(h), m, 3)) * h[:, None, :]


def test_obb_overlap_matches_sat_and_sampling(device):
    """References: (1) a float64 SAT over the 15 axes in explicit vector form: every pair that it calls
    overlapping must be reported overlapping (never a false separation), and every pair reported
    overlapping must overlap under the same SAT with radii inflated by 2 * OBB_EPS * (sum of half extents),
    the most the device's epsilon can add (the factor 2 covers float32 round-off, ~1e-7, with boxes at most
    one circumradius sum apart); (2) Monte-Carlo sampling, independent of SAT theory: if a sampled point of
    box A lies inside box B, the pair must be reported overlapping."""
    rng = np.random.default_rng(17)
    p = 4000
    xa, qa, ha, xb, qb, hb = random_box_pairs(rng, p)
    # The device sees float32 inputs; the references use exactly those values.
    xa, qa, ha, xb, qb, hb = (a.astype(np.float32).astype(np.float64) for a in (xa, qa, ha, xb, qb, hb))
    got = run_obb(device, xa, qa, ha, xb, qb, hb).astype(bool)
    Ra, Rb = quat_to_matrix(qa), quat_to_matrix(qb)
    exact = sat_reference(xa, Ra, ha, xb, Rb, hb)
    inflated = sat_reference(xa, Ra, ha, xb, Rb, hb, tol_factor=2.0 * OBB_EPS)
    assert not np.any(exact & ~got), f"false separations: {np.nonzero(exact & ~got)[0][:10]}"
    assert not np.any(got & ~inflated), f"overly conservative: {np.nonzero(got & ~inflated)[0][:10]}"
    assert 0.2 < exact.mean() < 0.8  # both outcomes well represented

    pts = sample_in_box(rng, ha, 256)
    world = xa[:, None, :] + np.einsum("pij,pmj->pmi", Ra, pts)
    in_b = np.einsum("pji,pmj->pmi", Rb, world - xb[:, None, :])
    hit = np.any(np.all(np.abs(in_b) <= hb[:, None, :], axis=-1), axis=1)
    assert not np.any(hit & ~got), f"sampled overlap reported separated: {np.nonzero(hit & ~got)[0][:10]}"
    assert not np.any(hit & ~exact)  # the float64 SAT reference is itself consistent with sampling
    assert hit.sum() > 0.5 * exact.sum()


def superquadric_F(p: np.ndarray, abc: np.ndarray, mn: np.ndarray) -> np.ndarray:
    """Inside-outside function F = ((|x|/a)^m + (|y|/b)^m)^(n/m) + (|z|/c)^n - 1 (body frame, <= 0 inside)."""
    q = np.abs(p) / abc[:, None, :]
    m, n = mn[:, 0:1], mn[:, 1:2]
    return (q[..., 0] ** m + q[..., 1] ** m) ** (n / m) + q[..., 2] ** n - 1.0


def test_obb_overlap_conservative_for_superquadrics(device):
    """Reference: Monte-Carlo overlap of two superquadrics (exponents 2..10, semi-axes 0.05..2 m): sampled
    points inside particle A (F_A <= 0) that are also inside particle B (F_B <= 0) prove an overlap, and
    then the OBB test on the semi-axes must report overlap (a superquadric lies inside its box). Exact:
    no tolerance, a single miss fails."""
    rng = np.random.default_rng(23)
    p = 3000
    ha = np.exp(rng.uniform(np.log(0.05), np.log(2.0), (p, 3)))
    hb = np.exp(rng.uniform(np.log(0.05), np.log(2.0), (p, 3)))
    mna = rng.uniform(2.0, 10.0, (p, 2))
    mnb = rng.uniform(2.0, 10.0, (p, 2))
    qa, qb = random_quats(rng, p), random_quats(rng, p)
    u = rng.normal(size=(p, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dist = rng.uniform(0.0, 0.9, p) * (np.linalg.norm(ha, axis=1) + np.linalg.norm(hb, axis=1))
    xa = rng.uniform(-5.0, 5.0, (p, 3))
    xb = xa + u * dist[:, None]
    xa, qa, ha, xb, qb, hb = (a.astype(np.float32).astype(np.float64) for a in (xa, qa, ha, xb, qb, hb))
    got = run_obb(device, xa, qa, ha, xb, qb, hb).astype(bool)
    Ra, Rb = quat_to_matrix(qa), quat_to_matrix(qb)
    pts = sample_in_box(rng, ha, 256)
    inside_a = superquadric_F(pts, ha, mna) <= 0.0
    world = xa[:, None, :] + np.einsum("pij,pmj->pmi", Ra, pts)
    in_b = np.einsum("pji,pmj->pmi", Rb, world - xb[:, None, :])
    hit = np.any(inside_a & (superquadric_F(in_b, hb, mnb) <= 0.0), axis=1)
    assert hit.sum() > 0.2 * p  # many overlapping pairs are exercised
    assert not np.any(hit & ~got), f"overlapping superquadrics culled: {np.nonzero(hit & ~got)[0][:10]}"
    assert (~got).sum() > 0.1 * p  # and the test does cull


# ---------------------------------------------------------------------------------------------- box filter


def elongated_pack(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """Jittered lattice (spacing 1 m) of randomly oriented boxes with half extents 0.15..0.6 m (aspect up to
    4), the bounding radius their circumradius |h| (a superquadric's bound lies below it). Float32."""
    k = int(np.ceil(n ** (1.0 / 3.0)))
    g = np.stack(np.meshgrid(*(np.arange(k),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)[:n]
    x = (g + rng.uniform(-0.2, 0.2, g.shape))[rng.permutation(n)]
    h = rng.uniform(0.15, 0.6, (n, 3))
    q = random_quats(rng, n)
    r = np.linalg.norm(h, axis=1)
    return tuple(a.astype(np.float32) for a in (x, q, h, r))


def box_pair_sets(x, q, h, r, skin: float) -> tuple[set, set]:
    """float64 references of the box-filtered list on the float32 inputs: (pairs that must be listed: inside the
    sphere cut-off band and overlapping under the exact SAT with half extents h + skin / 2; pairs that may be
    listed: inside the band's outer edge and overlapping under the SAT inflated by 2 OBB_EPS, see
    test_obb_overlap_matches_sat_and_sampling)."""
    strict, loose = brute_force_pairs(x, r, skin)
    x64, h64 = x.astype(np.float64), h.astype(np.float64) + 0.5 * skin
    R = quat_to_matrix(q)

    def sat(pairs, tol):
        if not pairs:
            return set()
        p = np.array(sorted(pairs))
        i, j = p[:, 0], p[:, 1]
        ok = sat_reference(x64[i], R[i], h64[i], x64[j], R[j], h64[j], tol_factor=tol)
        return set(map(tuple, p[ok].tolist()))

    return sat(strict, 0.0), sat(loose, 2.0 * OBB_EPS)


def test_box_filter_pairs_match_brute_force(device):
    """Reference: the float64 sphere test (band as in the module docstring) and the float64 15-axis SAT of the
    boxes inflated by skin / 2 (exact must be listed; listed must pass the SAT inflated by the device's
    epsilon, as for obb_overlap). The list keeps the row-major order, and for these elongated boxes it is much
    shorter than the sphere list (that is its purpose)."""
    rng = np.random.default_rng(29)
    x, q, h, r = elongated_pack(rng, 900)
    skin = 0.1
    must, may = box_pair_sets(x, q, h, r, skin)
    pl = PairList(len(x), 4 * len(may) + 16, skin, device, box_filter=True)
    pl.build(
        wp.array(x, dtype=wp.vec3, device=device),
        wp.array(r, dtype=wp.float32, device=device),
        float(r.max()),
        wp.array(q, dtype=wp.quat, device=device),
        wp.array(h, dtype=wp.vec3, device=device),
    )
    pairs = pl.pairs_numpy()
    assert_pairs_match(pairs, must, may)
    assert_row_major(pairs, len(x))
    np.testing.assert_array_equal(pl.q_ref.numpy(), q)
    sphere_strict, _ = brute_force_pairs(x, r, skin)
    assert len(must) > 300 and len(pairs) < 0.8 * len(sphere_strict), (len(pairs), len(sphere_strict))
    with pytest.raises(ValueError, match="box_filter"):
        pl.build(wp.array(x, dtype=wp.vec3, device=device), wp.array(r, dtype=wp.float32, device=device), 1.0)


def test_box_filter_trigger_keeps_list_complete(device):
    """Reference: the float64 SAT of the moved (uninflated) boxes. After random moves that rotate the elongated
    boxes and translate them, the rebuild trigger must fire exactly when the bound max(|dx| + 2 r sin(theta/2))
    exceeds skin / 2 (moves are drawn clear of the threshold by 1 %, far above float32 round-off), and while it
    does not, every pair whose current boxes overlap must already be in the list built before the moves. A pure
    rotation of one particle beyond the bound must fire (a displacement-only trigger would not)."""
    rng = np.random.default_rng(31)
    x, q, h, r = elongated_pack(rng, 600)
    skin = 0.12
    n = len(x)
    xa = wp.array(x, dtype=wp.vec3, device=device)
    ra = wp.array(r, dtype=wp.float32, device=device)
    pl = PairList(n, 64 * n, skin, device, box_filter=True)
    pl.build(
        xa, ra, float(r.max()), wp.array(q, dtype=wp.quat, device=device), wp.array(h, dtype=wp.vec3, device=device)
    )
    listed = set(map(tuple, pl.pairs_numpy().tolist()))
    R0 = quat_to_matrix(q)
    fired = 0
    for trial in range(6):
        # per particle a budget b_i (fraction of skin / 2) split between rotation and translation
        frac = 0.99 if trial % 2 == 0 else 1.01
        budget = 0.5 * skin * frac * rng.uniform(0.5, 1.0, n)
        budget[rng.integers(n)] = 0.5 * skin * frac  # the largest mover sits at the threshold +- 1 %
        split = rng.uniform(0.0, 1.0, n)
        theta = 2.0 * np.arcsin(np.minimum(1.0, split * budget / (2.0 * r)))
        axis = rng.normal(size=(n, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        dq = np.column_stack([axis * np.sin(theta / 2)[:, None], np.cos(theta / 2)])
        q1 = quat_mul(q.astype(np.float64), dq)
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        x1 = x + u * ((1.0 - split) * budget)[:, None]
        x1, q1 = x1.astype(np.float32), q1.astype(np.float32)
        pl.check_displacement(
            wp.array(x1, dtype=wp.vec3, device=device), wp.array(q1, dtype=wp.quat, device=device), ra
        )
        need = pl.needs_rebuild()
        assert need == (frac > 1.0), (trial, need)
        fired += need
        if not need:
            R1 = quat_to_matrix(q1)
            ii, jj = np.triu_indices(n, 1)
            close = np.linalg.norm(x1[ii] - x1[jj], axis=1) < r[ii] + r[jj]
            ii, jj = ii[close], jj[close]
            x64, h64 = x1.astype(np.float64), h.astype(np.float64)
            hit = sat_reference(x64[ii], R1[ii], h64[ii], x64[jj], R1[jj], h64[jj])
            touching = set(zip(ii[hit].tolist(), jj[hit].tolist(), strict=True))
            assert touching <= listed, sorted(touching - listed)[:10]
            assert len(touching) > 100
    assert fired == 3
    # one particle turned in place by more than the bound allows
    k = int(np.argmax(r))
    theta = 2.0 * np.arcsin(min(1.0, 1.05 * 0.5 * skin / (2.0 * r[k])))
    q2 = q.copy()
    q2[k] = quat_mul(q[k].astype(np.float64), np.array([0.0, 0.0, np.sin(theta / 2), np.cos(theta / 2)]))
    pl.check_displacement(xa, wp.array(q2, dtype=wp.quat, device=device), ra)
    assert pl.needs_rebuild()
    assert np.allclose(R0, quat_to_matrix(pl.q_ref.numpy()), atol=1e-6)


def test_shrink_keeps_list_and_remap(device):
    """PairList.shrink to the pair count keeps the stored list exactly (slots [0, capacity) are copied, nothing is
    rebuilt); a rebuild afterwards remaps against it like against the unshrunk list (reference: the (i, j) slot
    map of the list before the rebuild, exact integers); shrinking below the pair count is refused."""
    rng = np.random.default_rng(37)
    x0, r = make_pack(rng, 500)
    skin = 0.1
    pl = build_list(x0, r, skin, device, capacity=20 * len(x0))
    before = pl.pairs_numpy()
    count = len(before)
    with pytest.raises(ValueError, match="shrink"):
        pl.shrink(count - 1)
    pl.shrink(count + 3)
    assert pl.capacity == count + 3 and pl.pair_i.shape[0] == count + 3
    np.testing.assert_array_equal(pl.pairs_numpy(), before)
    x1 = (x0 + rng.normal(0.0, 0.02, x0.shape)).astype(np.float32)
    pl.build(wp.array(x1, dtype=wp.vec3, device=device), wp.array(r, dtype=wp.float32, device=device), float(r.max()))
    after = pl.pairs_numpy()
    assert not pl.overflowed() or int(pl.pair_count.numpy()[0]) > pl.capacity
    k = int(pl.valid_count.numpy()[0])
    np.testing.assert_array_equal(pl.remap.numpy()[:k], expected_remap(before, after))
