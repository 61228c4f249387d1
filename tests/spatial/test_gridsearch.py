"""The compiled column-grid radius search against a brute-force answer on real points."""

from __future__ import annotations

import numpy as np
import pytest

from fgcloud.spatial import grid, gridsearch
from tests.conftest import FIXTURES, SAMPLE, read_xyz


def brute_force(data: np.ndarray, n: int, k: int, r: float):
    """Every pair in float32 with the kernel's formula; k smallest by (d2, z); self excluded."""
    q = data[:n]
    ex = data[None, :, 0] - q[:, None, 0]
    ey = data[None, :, 1] - q[:, None, 1]
    ez = data[None, :, 2] - q[:, None, 2]
    d2 = (ex * ex + ey * ey) + ez * ez
    r2 = np.float32(r) * np.float32(r)
    count, s1, s2, sz = (np.zeros(n, np.int32), np.zeros(n), np.zeros(n), np.zeros(n))
    for i in range(n):
        ok = d2[i] <= r2
        ok[i] = False
        j = np.nonzero(ok)[0]
        j = j[np.lexsort((data[j, 2], d2[i, j]))][:k]
        d = np.sqrt(d2[i, j]).astype(np.float64)
        count[i], s1[i], s2[i], sz[i] = len(j), d.sum(), (d * d).sum(), data[j, 2].astype(np.float64).sum()
    return count, s1, s2, sz


def _points(path, m, seed=0):
    xyz = read_xyz(path)
    xyz = xyz - np.floor(xyz.min(axis=0))
    # a compact block of the tile, so that points have many neighbours
    c = xyz[np.random.default_rng(seed).integers(len(xyz))]
    order = np.argsort(np.abs(xyz[:, 0] - c[0]) + np.abs(xyz[:, 1] - c[1]))[:m]
    return np.ascontiguousarray(xyz[order], dtype=np.float32)


@pytest.mark.parametrize("k,r", [(1, 0.5), (4, 1.0), (16, 1.5), (64, 3.0)])
def test_stats_match_brute_force_on_real_points(k, r):
    data = _points(SAMPLE, 1500)
    n = 1000  # the rest is halo: searched, never queried
    got = gridsearch.radius_stats(data, n, k, r)
    want = brute_force(data, n, k, r)
    assert np.array_equal(got[0], want[0])
    for g, w in zip(got[1:], want[1:], strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-9)
    assert got[0].max() <= k and (got[0] > 0).any()


def test_duplicates_and_ties_give_the_same_sums_in_any_input_order():
    data = _points(FIXTURES / "crop_duplicate.laz", 800)
    data = np.concatenate([data, data[:200], data[:50]])  # exact duplicates at distance 0
    rng = np.random.default_rng(1)
    base = gridsearch.radius_stats(data, len(data), 8, 1.0)
    want = brute_force(data, len(data), 8, 1.0)
    assert np.array_equal(base[0], want[0])
    perm = rng.permutation(len(data))
    shuffled = gridsearch.radius_stats(data[perm], len(data), 8, 1.0)
    for b, s in zip(base, shuffled, strict=True):
        assert np.array_equal(b[perm], s)  # bit-identical, not just close


def test_sparse_extent_widens_columns_and_stays_exact():
    data = _points(SAMPLE, 600)
    far = data[:5] + np.float32(5000.0)  # a few points far away: a huge, nearly empty extent
    data = np.concatenate([data, far])
    got = gridsearch.radius_stats(data, len(data), 6, 0.8)
    want = brute_force(data, len(data), 6, 0.8)
    assert np.array_equal(got[0], want[0])
    np.testing.assert_allclose(got[1], want[1], rtol=1e-12)
    cell = gridsearch._grid(data, 0.8)[0]
    assert cell > 0.8  # the grid did widen


def test_count_is_capped_and_matches_stats():
    data = _points(SAMPLE, 2000)
    for k in (1, 5, 30):
        c = gridsearch.radius_count(data, k, 1.2)
        assert np.array_equal(c, gridsearch.radius_stats(data, len(data), k, 1.2)[0])
        assert c.max() <= k
    assert np.array_equal(gridsearch.radius_count(data, 5, 1.2, n=100), gridsearch.radius_count(data, 5, 1.2)[:100])


def test_empty_and_single_point():
    assert gridsearch.radius_stats(np.zeros((0, 3), np.float32), 0, 4, 1.0)[0].shape == (0,)
    one = np.zeros((1, 3), np.float32)
    assert gridsearch.radius_stats(one, 1, 4, 1.0)[0].tolist() == [0]
    assert gridsearch.radius_count(one, 4, 1.0).tolist() == [0]


@pytest.mark.parametrize("k,r", [(1, 1.1), (5, 1.1), (16, 1.1), (16, 4.0)])
def test_vector_kernel_is_bit_identical_to_the_scalar_kernel(k, r):
    data = _points(FIXTURES / "crop_duplicate.laz", 3000, seed=3)
    data = np.concatenate([data, data[:100]])  # duplicates at distance 0
    data[:, 2] -= np.float32(20.0)  # negative z: the z keys must order them too
    n = 2500  # the rest is halo
    grid = gridsearch._grid(data, r)
    vec = np.zeros(n, np.int32), np.zeros(n), np.zeros(n), np.zeros(n)
    ref = np.zeros(n, np.int32), np.zeros(n), np.zeros(n), np.zeros(n)
    gridsearch._stats_kernel_vec(0, len(data), *vec, n, k, r, *grid)
    gridsearch._stats_kernel(0, len(data), *ref, n, k, r, *grid)
    for a, b in zip(vec, ref, strict=True):
        assert np.array_equal(a, b)
    assert vec[0].max() == k
    if r > 2:  # wide columns: the dense-column path (nearest in z first) runs
        assert np.diff(grid[4]).max() > gridsearch._DENSE_COLUMN


def test_z_keys_order_like_the_floats_and_invert():
    z = np.array([-np.inf, -3.5, -1e-30, -0.0, 0.0, 1e-30, 2.0, 7e5, np.inf], np.float32)
    keys = np.array([grid.zkey(v) for v in z], np.uint64)
    assert np.all(np.diff(keys.astype(np.int64)) >= 0) and keys[3] < keys[4]  # -0 just below +0
    back = np.array([grid.zkey_inverse(np.uint32(k)) for k in keys], np.float32)
    assert np.array_equal(back.view(np.uint32), z.view(np.uint32))


def test_search_coords_is_one_rounding_of_the_shifted_values():
    rng = np.random.default_rng(0)
    core = rng.uniform(0, 1, (500, 3)) * [1e3, 1e3, 50] + [6.5e5, 6.8e6, 120.0]
    halo = core[:40] + 0.5
    origin = gridsearch.floor_origin(np.concatenate([core, halo]))
    assert np.array_equal(origin, np.floor(np.concatenate([core, halo]).min(axis=0)))
    got = gridsearch.search_coords(core, halo, origin)
    want = (np.concatenate([core, halo]) - origin).astype(np.float32)
    assert got.dtype == np.float32 and got.flags.c_contiguous and np.array_equal(got, want)
    assert gridsearch.search_coords(core[:0]).shape == (0, 3)
