"""Why whole files came out one class (issue #28), reproduced on real tiles.

Isolated noise (multipath returns metres below the ground, birds, IGN's class-65 artefacts) is the sparsest
thing in a tile, so inverse-density sampling kept all of it: 1% of such points became 54% of level 3 and 78%
of the network's bottleneck, and every shipped model then labelled the whole tile building (or, for
fgnet-v0-multi, vegetation). The sampling chain now keeps such points at level 0 only.
"""

from __future__ import annotations

import laspy
import numpy as np

from fgcloud.io import open_cloud
from fgcloud.models.chain import build_chain, isolated_points
from fgcloud.spatial.gridknn import knn_self
from tests.conftest import shared

IGN_TILE = "als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz"


def far_outliers(las: laspy.LasData, share: float = 0.01, seed: int = 0) -> np.ndarray:
    """Move ``share`` of the points 5-22 m down or 20-58 m up (the IGN bridge tile's class-65 range), in place.
    Returns the moved points' mask."""
    rng = np.random.default_rng(seed)
    n = len(las.points)
    idx = rng.choice(n, int(n * share), replace=False)
    z = np.asarray(las.z).copy()
    half = len(idx) // 2
    z[idx[:half]] -= rng.uniform(5, 22, half)
    z[idx[half:]] += rng.uniform(20, 58, len(idx) - half)
    las.z = z
    moved = np.zeros(n, dtype=bool)
    moved[idx] = True
    return moved


def _bottleneck_share(xyz: np.ndarray, moved: np.ndarray, drop_isolated: bool) -> float:
    chain = build_chain(xyz, ratios=(4, 4, 4, 4), k=16, seed=0, drop_isolated=drop_isolated)
    ids = np.arange(len(xyz))
    for sub in chain.sub:
        ids = ids[sub]
    return float(moved[ids].mean())


def test_isolated_noise_never_reaches_the_coarse_levels():
    las = laspy.read(shared(IGN_TILE))
    moved = far_outliers(las)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    xyz = (xyz - xyz.min(axis=0)).astype(np.float32)
    # the cause, kept as a check that the comparison can fail: plain IDS concentrates the noise
    assert _bottleneck_share(xyz, moved, drop_isolated=False) > 0.5
    assert _bottleneck_share(xyz, moved, drop_isolated=True) < 0.02
    # and the test finds the noise, not the tile: 0.1% of the clean points are flagged
    flagged = isolated_points(knn_self(xyz, 16)[0])
    assert flagged[moved].mean() > 0.99 and flagged[~moved].mean() < 0.002


def test_a_tile_with_one_percent_far_outliers_keeps_its_labels(tmp_path):
    """Before the fix the default model wrote this tile 100% building (truth: 40% ground, 28% building)."""
    from fgcloud.inference.segment import SegmentRun, run_segment

    src = shared(IGN_TILE)
    las = laspy.read(src)
    moved = far_outliers(las)
    noisy = tmp_path / "noisy.las"
    las.write(noisy)
    shares = {}
    for name, path in (("clean", src), ("noisy", noisy)):
        run_segment([open_cloud(path)], str(tmp_path / f"{name}_out.las"), SegmentRun(device="cpu"))
        pred = np.asarray(laspy.read(tmp_path / f"{name}_out.las").classification)[~moved]
        shares[name] = np.bincount(pred, minlength=32)[:32] / len(pred)
    assert np.abs(shares["noisy"] - shares["clean"]).max() < 0.03, shares
    assert shares["noisy"][2] > 0.3 and shares["noisy"][6] < 0.4  # ground and building where the truth has them
