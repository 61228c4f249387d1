"""Network input features: feature set v2 does not depend on the tiling."""

from __future__ import annotations

import numpy as np
import pytest

from fgcloud.io import open_cloud
from fgcloud.models.chain import knn
from fgcloud.models.inputs import FEATURE_SETS, intensity_scale, point_features
from fgcloud.tiling.tiled import TiledCloud, workdir_for
from tests.conftest import SAMPLE


def _v2(block, scale):
    xyz = np.stack([block["x"], block["y"], block["z"]], axis=1).astype(np.float32)
    _, nbr = knn(xyz, xyz, 16)
    return point_features(block, "v2", nbr, scale)


def test_v2_features_of_core_points_do_not_depend_on_the_tiling(tmp_path):
    cloud = open_cloud(SAMPLE)
    with TiledCloud.build([cloud], workdir_for(tmp_path), tile_points=10_000_000, halo=10.0) as whole:
        scale = intensity_scale(histogram=whole.intensity_histogram)
        core, _ = whole.tiles[0].load()
        ref = np.empty((whole.n_points, len(FEATURE_SETS["v2"])), np.float32)
        ref[core["index"]] = _v2(core, scale)
    with TiledCloud.build([cloud], workdir_for(tmp_path), tile_points=7_001, halo=10.0) as tiled:
        assert len(tiled.tiles) > 3
        assert intensity_scale(histogram=tiled.intensity_histogram) == scale
        same = total = 0
        for tile in tiled.tiles:
            core, halo = tile.load()
            got = _v2(np.concatenate([core, halo]), scale)[: len(core)]
            close = np.isclose(got, ref[core["index"]], rtol=1e-5, atol=1e-5).all(axis=1)
            same, total = same + int(close.sum()), total + len(core)
    # the only differences are k-NN ties (two points at the same float32 distance at the k-th
    # place, either of which the tree may return): a handful of points in the file
    assert total == whole.n_points and same >= total - 5


def test_intensity_scale_from_histogram_matches_the_percentile():
    rng = np.random.default_rng(0)
    values = rng.integers(0, 4000, 100_000)
    hist = np.bincount(values, minlength=1 << 16)
    assert abs(intensity_scale(histogram=hist) - intensity_scale(values)) <= 1.0
    assert intensity_scale(histogram=np.zeros(1 << 16, np.int64)) == 1.0


def test_v2_needs_neighbours_and_v1_keeps_five_columns():
    cloud = open_cloud(SAMPLE)
    with TiledCloud.build([cloud], workdir_for(None), tile_points=10_000_000) as t:
        block = t.tiles[0].load()[0][:2000]
    assert point_features(block, "v1").shape == (2000, 5)
    with pytest.raises(ValueError, match="neighbours"):
        point_features(block, "v2")
    feats = _v2(block, 100.0)
    assert feats.shape == (2000, 10) and np.isfinite(feats).all()
    assert (feats[:, 4:8] >= -1e-6).all() and (feats[:, 4:8] <= 1 + 1e-6).all()  # eigen ratios in [0, 1]
