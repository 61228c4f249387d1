"""Samplers: counts, determinism, attributes kept, tile independence, and IDS's density property."""

from __future__ import annotations

import laspy
import numpy as np
import pytest

from fgcloud.errors import OptionError
from fgcloud.io import open_cloud
from fgcloud.models.chain import build_chain
from fgcloud.sampling import SampleConfig, run_sample, top_m_threshold
from fgcloud.sampling.stage import share_out
from fgcloud.spatial.sampling import fps_indices, hash_uniform, local_density, voxel_winners
from tests.conftest import FIXTURES, SAMPLE, shared

FIXTURE = FIXTURES / "test_noepsg_043500_629205_IGN69.laz"
N = 17_845


def sample(tmp_path, cfg, tile_points=500_000, jobs=1, src=FIXTURE, name="o.laz"):
    out = tmp_path / name
    rep = run_sample([open_cloud(src)], str(out), cfg, tile_points=tile_points, jobs=jobs, force=True,
                     tmp_dir=str(tmp_path))
    return rep, laspy.read(out)


@pytest.mark.parametrize("cfg", [SampleConfig("ids", ratio=0.25), SampleConfig("random", count=3_000),
                                 SampleConfig("voxel", voxel_size=0.8), SampleConfig("voxel", voxel_size=1.3, voxel_mode="first")],
                         ids=lambda c: f"{c.method}-{c.voxel_mode}")
def test_tile_and_worker_independence(tmp_path, cfg):
    results = [sample(tmp_path, cfg, tp, jobs, name=f"o{tp}.laz")[1].points.array
               for tp, jobs in [(1_003, 1), (4_999, 2), (1_000_000, 1)]]
    assert all(r.tobytes() == results[0].tobytes() for r in results)


def test_counts_and_attributes(tmp_path):
    original = laspy.read(FIXTURE)
    rows = {r.tobytes(): i for i, r in enumerate(original.points.array)}
    for cfg, expected in [(SampleConfig("ids", count=1234), 1234), (SampleConfig("random", ratio=0.1), round(N * 0.1)),
                          (SampleConfig("fps", count=777), 777), (SampleConfig("random", count=10**9), N),
                          (SampleConfig("ids", ratio=0.0), 0)]:
        rep, las = sample(tmp_path, cfg, tile_points=4_001)
        assert len(las.points) == rep.kept == expected, cfg
        # kept points are original records, unchanged, in the original order
        pos = [rows[r.tobytes()] for r in las.points.array]
        assert pos == sorted(pos) and len(set(pos)) == len(pos)


def test_determinism_and_seed(tmp_path):
    a = sample(tmp_path, SampleConfig("ids", ratio=0.2, seed=7), name="a.laz")[1].points.array
    b = sample(tmp_path, SampleConfig("ids", ratio=0.2, seed=7), name="b.laz")[1].points.array
    c = sample(tmp_path, SampleConfig("ids", ratio=0.2, seed=8), name="c.laz")[1].points.array
    assert a.tobytes() == b.tobytes() and a.tobytes() != c.tobytes()


def test_ids_keeps_sparse_regions_on_a_real_tile():
    """On a real IGN tile, points in sparse neighbourhoods survive IDS far more often than dense ones."""
    path = shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz")
    las = laspy.read(path)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    xyz -= np.floor(xyz.min(axis=0))
    density = local_density(xyz, np.empty((0, 3)), 0.5, 32)
    from fgcloud.spatial.sampling import ids_keys, select_top

    kept = np.zeros(len(xyz), bool)
    kept[select_top(ids_keys(np.arange(len(xyz)), density, 0), len(xyz) // 4)] = True
    sparse, dense = density <= np.percentile(density, 20), density >= np.percentile(density, 80)
    assert kept[sparse].mean() > 1.5 * kept[dense].mean()
    rand = hash_uniform(np.arange(len(xyz)), 0) > 0.75  # random keeps ~25% everywhere
    assert abs(rand[sparse].mean() - rand[dense].mean()) < 0.05


def test_ids_from_filter_density_dim(tmp_path):
    from fgcloud.filtering import Action, FilterConfig, FilterRun, run_filter

    dens_file = tmp_path / "d.laz"
    run_filter([open_cloud(FIXTURE)], str(dens_file), FilterConfig(radius=1.0, k=16, min_neighbors=0),
               FilterRun(action=Action.classify, density_dim="nr", force=True))
    rep, las = sample(tmp_path, SampleConfig("ids", ratio=0.3, density_dim="nr"), src=dens_file)
    assert rep.density_source == "extra dimension nr" and len(las.points) == round(N * 0.3)
    # the same density computed in-process gives the same selection
    rep2, las2 = sample(tmp_path, SampleConfig("ids", ratio=0.3, radius=1.0), src=dens_file, name="p.laz")
    assert las.points.array.tobytes() == las2.points.array.tobytes()


def test_top_m_threshold_exact_with_ties():
    rng = np.random.default_rng(0)
    keys = np.round(rng.normal(size=50_000), 2)  # many ties
    for m in (0, 1, 17, 25_000, 49_999, 50_000):
        t = top_m_threshold(keys, m, chunk=4_096, bins=64)
        mask, left = t.select(keys.copy(), t.ties)
        assert mask.sum() == m and left == 0
        if 0 < m < len(keys):
            assert keys[mask].min() >= keys[~mask].max()


def test_voxel_one_point_per_voxel_nearest_centre():
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 10, size=(5_000, 3))
    win = voxel_winners(xyz, np.arange(len(xyz)), 2.0, "nearest")
    cells = np.floor(xyz / 2.0).astype(int)
    assert len(win) == len(np.unique(cells, axis=0))
    d = ((xyz - (cells + 0.5) * 2.0) ** 2).sum(axis=1)
    for w in win[:50]:
        same = (cells == cells[w]).all(axis=1)
        assert d[w] == d[same].min()


def test_fps_spreads_points():
    rng = np.random.default_rng(2)
    xyz = np.concatenate([rng.normal(0, 0.1, (5_000, 3)), rng.normal(10, 0.1, (50, 3))])
    idx = fps_indices(xyz, 20)
    assert len(idx) == 20 and (idx >= 5_000).any()  # the small far cluster is reached


def test_share_out():
    assert share_out(10, [1, 1, 1]) == [4, 3, 3]
    assert sum(share_out(1001, [5, 900, 77, 0])) == 1001


def test_bad_configs():
    for kw in [dict(method="ids"), dict(method="ids", ratio=0.5, count=3), dict(method="voxel"),
               dict(method="voxel", voxel_size=1.0, count=5), dict(method="nope", ratio=0.5),
               dict(method="random", ratio=1.5)]:
        with pytest.raises(OptionError):
            SampleConfig(**kw)


def test_chain_shapes_and_indices():
    las = laspy.read(FIXTURE)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    xyz -= xyz.min(axis=0)
    for method in ("ids", "random", "fps"):
        chain = build_chain(xyz, ratios=(4, 4, 4, 4, 2), k=16, method=method, seed=3)
        sizes = chain.sizes
        assert sizes[0] == N and all(sizes[i + 1] == max(1, sizes[i] // r) for i, r in enumerate((4, 4, 4, 4, 2)))
        for lvl in range(5):
            assert chain.neighbors[lvl].shape == (sizes[lvl], 16)
            assert chain.pool[lvl].shape == (sizes[lvl + 1], 16) and chain.pool[lvl].max() < sizes[lvl]
            assert chain.up[lvl].shape == (sizes[lvl],) and chain.up[lvl].max() < sizes[lvl + 1]
            np.testing.assert_array_equal(chain.xyz[lvl + 1], chain.xyz[lvl][chain.sub[lvl]])
            assert (chain.neighbors[lvl][:, 0] == np.arange(sizes[lvl])).mean() > 0.99  # self first
        again = build_chain(xyz, ratios=(4, 4, 4, 4, 2), k=16, method=method, seed=3)
        assert all(np.array_equal(a, b) for a, b in zip(chain.sub, again.sub, strict=True))


def test_chain_pool_and_up_equal_direct_queries():
    """pool/up derived from the level's k-NN are what direct k-NN queries give (up to distance ties)."""
    from pykdtree.kdtree import KDTree

    las = laspy.read(FIXTURE)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    xyz = (xyz - xyz.min(axis=0)).astype(np.float32)
    chain = build_chain(xyz, ratios=(4, 4, 4), k=16, method="ids", seed=1)
    for lvl in range(3):
        pts, nxt = chain.xyz[lvl], chain.xyz[lvl + 1]
        d_pool, _ = KDTree(pts).query(nxt, k=16)
        got = np.linalg.norm(pts[chain.pool[lvl]] - nxt[:, None, :], axis=2)
        np.testing.assert_allclose(got, d_pool, rtol=1e-5, atol=1e-5)
        d_up, _ = KDTree(nxt).query(pts, k=1)
        np.testing.assert_allclose(np.linalg.norm(nxt[chain.up[lvl]] - pts, axis=1), d_up, rtol=1e-5, atol=1e-5)


def test_select_top_matches_streaming_threshold():
    from fgcloud.sampling import select_top

    rng = np.random.default_rng(5)
    keys = np.round(rng.normal(size=20_000), 1)
    for m in (0, 5, 10_000, 19_999, 20_000):
        t = top_m_threshold(keys, m, chunk=999)
        mask, _ = t.select(keys, t.ties)
        assert np.array_equal(select_top(keys, m), np.flatnonzero(mask))


def test_voxels_are_on_the_crs_grid_so_a_catalog_matches_its_merge(tmp_path):
    """A real tile cut in two files at a non-integer x: the two files sampled as a catalog (each with its neighbour's
    points as context) keep exactly the points the whole tile keeps. The grid used to start at each cloud's own
    floored minimum, so with a 0.7 m voxel the two files' grids were shifted against the whole tile's."""
    from typer.testing import CliRunner

    from fgcloud.cli.main import app

    las = laspy.read(SAMPLE)  # the shipped IGN tile
    x = np.asarray(las.x)
    cut = float(np.floor(np.median(x))) + 0.35
    parts = tmp_path / "parts"
    parts.mkdir()
    for name, mask in (("a", x < cut), ("b", x >= cut)):
        part = laspy.LasData(las.header)
        part.points = las.points[mask]
        part.write(parts / f"{name}.las")
    whole = tmp_path / "whole.las"
    las.write(whole)
    runner = CliRunner()
    res = runner.invoke(app, ["sample", str(whole), "-o", str(tmp_path / "whole_v.las"), "--method", "voxel",
                              "--voxel-size", "0.7", "-q"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["sample", str(parts / "a.las"), str(parts / "b.las"), "-o", str(tmp_path / "out"),
                              "--method", "voxel", "--voxel-size", "0.7", "-q"])
    assert res.exit_code == 0, res.output

    def keys(path):
        p = laspy.read(path)
        return set(zip(np.asarray(p.X).tolist(), np.asarray(p.Y).tolist(), np.asarray(p.Z).tolist(),
                       np.asarray(p.gps_time).tolist(), strict=True))

    merged = keys(tmp_path / "out" / "a.las") | keys(tmp_path / "out" / "b.las")
    assert len(merged) > 1000 and merged == keys(tmp_path / "whole_v.las")
