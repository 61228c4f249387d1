"""``spatial.gridknn.knn_self``: the k-d tree's neighbours (distances equal, sets equal up to ties) on real and
awkward point sets, on both kernels (vector for k <= 16, scalar above)."""

from __future__ import annotations

import laspy
import numpy as np
import pytest

from fgcloud.spatial import gridknn
from fgcloud.spatial.gridknn import knn_self
from fgcloud.spatial.knn import knn
from tests.conftest import SAMPLE, shared


def xyz_of(path, n=None) -> np.ndarray:
    las = laspy.read(path)
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)[:n]
    return (xyz - xyz.min(axis=0)).astype(np.float32)


def assert_same_as_kdtree(pts: np.ndarray, k: int) -> None:
    d, i = knn_self(pts, k)
    want_d, want_i = knn(pts, pts, k)
    assert d.shape == i.shape == (len(pts), k) and i.dtype == np.int64
    np.testing.assert_array_equal(d, want_d)  # the same float32 distances, column by column
    assert (np.diff(d, axis=1) >= 0).all()
    # the distances are the true ones of the indices returned
    true = np.sqrt(((pts[i] - pts[:, None, :]) ** 2).sum(-1))
    assert np.abs(true - d).max() <= 1e-5 * (1 + d.max())
    # the same sets, except among points tied at the k-th distance
    kth = d[:, -1:]
    inside = np.where(d < kth, i, -1)
    inside_want = np.where(want_d < kth, want_i, -1)
    np.testing.assert_array_equal(np.sort(inside, axis=1), np.sort(inside_want, axis=1))
    assert (i < len(pts)).all() and (i >= 0).all()


def test_the_sample_at_several_k():
    pts = xyz_of(SAMPLE)
    for k in (1, 4, 16, 20):  # 20: the scalar kernel
        assert_same_as_kdtree(pts, k)


@pytest.mark.parametrize("rel", ("bench/bcts/bcts_1.laz", "als/us/hawaii_5QKB020880_crop300m.laz",
                                 "als/ign/test_semis_2023_0292_6833_LA93_IGN69.laz"))
def test_real_files(rel):
    assert_same_as_kdtree(xyz_of(shared(rel), 300_000), 16)


def test_awkward_sets():
    rng = np.random.default_rng(3)
    line = np.zeros((5000, 3), np.float32)
    line[:, 0] = rng.random(5000) * 100  # all on one x-line: a grid one column wide
    tower = np.zeros((4000, 3), np.float32)
    tower[:, 2] = rng.random(4000) * 1000  # one x-y position, 1 km of z: one tall column
    clusters = np.concatenate([rng.random((3000, 3)), rng.random((3000, 3)) + 5000]).astype(np.float32)
    grid = np.stack(np.meshgrid(np.arange(60), np.arange(60), [0.0], indexing="ij"), -1).reshape(-1, 3)
    grid = grid.astype(np.float32)  # exact ties everywhere
    for pts in (line, tower, clusters, grid, np.concatenate([grid, grid])):  # last: every point twice
        assert_same_as_kdtree(pts, 16)
        assert_same_as_kdtree(pts, 24)


def test_duplicates_keep_a_fixed_choice():
    rng = np.random.default_rng(4)
    pts = np.repeat(rng.random((500, 3)).astype(np.float32), 40, axis=0)  # 40 copies of each point
    d1, i1 = knn_self(pts, 16)
    d2, i2 = knn_self(pts.copy(), 16)
    np.testing.assert_array_equal(i1, i2)
    assert (d1 == 0).all()


def test_small_or_non_finite_sets_take_the_kdtree(monkeypatch):
    calls = []
    monkeypatch.setattr(gridknn, "_knn_kernel_vec", lambda *a: calls.append(a))
    pts = np.random.default_rng(5).random((100, 3)).astype(np.float32)
    d, i = knn_self(pts, 16)
    np.testing.assert_array_equal(d, knn(pts, pts, 16)[0])
    few = pts[:5]
    d, i = knn_self(few, 16)  # fewer points than k: the farthest repeated
    assert (i[:, 5:] == i[:, 4:5]).all()
    big = np.random.default_rng(6).random((5000, 3)).astype(np.float32)
    big[7, 2] = np.nan
    knn_self(big, 16)
    assert calls == []


def test_a_dense_patch_in_an_empty_box_gets_a_grid_that_fits_it(monkeypatch):
    """A review found 80k points of a flat 1 m2 patch plus 4 points over 10 km in one column: 9.7 s vs pykdtree's
    0.09. The kernel must only ever run on a grid whose columns are about as full as planned."""
    rng = np.random.default_rng(1)
    seen = []
    real_split = gridknn.split

    def spy(kernel, n, k, cell, order, start, *rest):
        seen.append(float((np.diff(start).astype(np.float64) ** 2).sum()) / n)
        return real_split(kernel, n, k, cell, order, start, *rest)

    monkeypatch.setattr(gridknn, "split", spy)
    patch = np.c_[rng.random((80_000, 2)), np.zeros(80_000)]
    far = np.c_[rng.random((4, 2)) * 10_000, np.zeros(4)]
    roof = np.c_[rng.random((50_000, 2)) * 10, np.full(50_000, 12.0)]
    ground = np.c_[rng.random((500, 2)) * 2000, rng.random(500)]
    for pts in (np.r_[patch, far], np.r_[roof, ground]):
        assert_same_as_kdtree(pts.astype(np.float32), 16)
    assert all(s <= gridknn.CROWDED * gridknn.POINTS_PER_COLUMN for s in seen), seen
    huge = np.random.default_rng(2).random((5000, 3)).astype(np.float32) * 3e38  # differences overflow float32
    np.testing.assert_array_equal(knn_self(huge, 16)[0], knn(huge, huge, 16)[0])
