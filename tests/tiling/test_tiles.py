"""Tiles: every point in exactly one core, halos complete, results independent of chunking."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fgcloud.io import open_cloud
from fgcloud.tiling import TiledCloud
from fgcloud.tiling.plan import Grid, split_tiles
from tests.conftest import FIXTURES, shared

IGN_GRID = "als/ign/tiles_770500_6277500"


def build(paths, tmp_path, tile_points, halo, chunk=500_000):
    clouds = [open_cloud(p) for p in paths]
    return TiledCloud.build(clouds, tmp_path, tile_points=tile_points, halo=halo, chunk_points=chunk)


def rect_distance(x, y, bounds):
    """xy distance from each point to a tile rectangle (0 inside). Shapes (n,)."""
    xmin, xmax, ymin, ymax = bounds
    dx = np.maximum(np.maximum(xmin - x, x - xmax), 0.0)
    dy = np.maximum(np.maximum(ymin - y, y - ymax), 0.0)
    return np.hypot(np.nan_to_num(dx), np.nan_to_num(dy))


def check_tiles(tiled: TiledCloud, halo: float) -> None:
    loaded = [t.load() for t in tiled.tiles]
    core_idx = np.concatenate([c["index"] for c, _ in loaded])
    # every point is in exactly one core
    assert len(core_idx) == tiled.n_points
    assert np.array_equal(np.sort(core_idx), np.arange(tiled.n_points))
    xy = np.empty((tiled.n_points, 2))
    for c, _ in loaded:
        xy[c["index"]] = np.c_[c["x"], c["y"]]
    for (core, halo_pts), tile in zip(loaded, tiled.tiles, strict=True):
        # the core lies in the tile's rectangle; indices keep the global input order
        assert (rect_distance(core["x"], core["y"], tile.bounds) == 0).all()
        assert np.all(np.diff(core["index"]) > 0) and np.all(np.diff(halo_pts["index"]) > 0)
        assert not np.intersect1d(core["index"], halo_pts["index"]).size
        # every point within `halo` of the rectangle (so of any core point) is in core or halo
        need = np.flatnonzero(rect_distance(xy[:, 0], xy[:, 1], tile.bounds) <= halo)
        have = np.zeros(tiled.n_points, bool)
        have[core["index"]] = True
        have[halo_pts["index"]] = True
        assert have[need].all(), f"tile {tile.id}: {int((~have[need]).sum())} points within the halo missing"


def test_halo_check_against_true_neighbours(tmp_path):
    """The rectangle test above is stricter than a neighbour search; check one case both ways."""
    tiled = build([FIXTURES / "test_noepsg_043500_629205_IGN69.laz"], tmp_path, 3_001, halo=1.0)
    check_tiles(tiled, 1.0)
    core, halo = tiled.tiles[0].load()
    allpts = np.concatenate([t.load()[0] for t in tiled.tiles])
    tree = cKDTree(np.c_[allpts["x"], allpts["y"]])
    near = tree.query_ball_point(np.c_[core["x"], core["y"]], 1.0)
    need = np.unique(allpts["index"][np.concatenate([np.asarray(n, dtype=np.int64) for n in near])])
    assert np.isin(need, np.r_[core["index"], halo["index"]]).all()


@pytest.mark.parametrize("tile_points", [1_001, 4_999, 7_777, 20_011])
def test_real_fixture_tiles(tmp_path, tile_points):
    tiled = build([FIXTURES / "test_noepsg_043500_629205_IGN69.laz"], tmp_path, tile_points, halo=1.5)
    assert len(tiled.tiles) >= 17_845 // tile_points
    assert max(t.n_core for t in tiled.tiles) <= tile_points
    check_tiles(tiled, 1.5)


@pytest.mark.parametrize("tile_points,halo", [(9_973, 2.0), (33_333, 0.7), (123_457, 5.0)])
def test_adjacent_files_as_one_cloud(tmp_path, tile_points, halo):
    root = shared(IGN_GRID)
    paths = sorted(root.glob("*.laz"))
    tiled = build(paths, tmp_path, tile_points, halo)
    assert tiled.n_points == sum(open_cloud(p).point_count for p in paths)
    check_tiles(tiled, halo)


def test_tile_contents_do_not_depend_on_chunk_size(tmp_path):
    path = FIXTURES / "test_noepsg_043500_629205_IGN69.laz"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = build([path], tmp_path / "a", 5_000, 1.0, chunk=1_000_000)
    b = build([path], tmp_path / "b", 5_000, 1.0, chunk=4_321)
    for ta, tb in zip(a.tiles, b.tiles, strict=True):
        for xa, xb in zip(ta.load(), tb.load(), strict=True):
            assert xa.tobytes() == xb.tobytes()


def test_oversized_cell_stays_one_tile():
    hist = np.zeros((4, 4), dtype=np.int64)
    hist[1, 2] = 100
    hist[3, 3] = 1
    rects = split_tiles(hist, 10)
    totals = sorted(int(hist[r.i0:r.i1, r.j0:r.j1].sum()) for r in rects)
    assert totals == [1, 100]


def test_points_outside_header_bounds_are_clamped():
    grid = Grid.covering(np.array([0.0, 0.0]), np.array([10.0, 10.0]))
    ix, iy = grid.cells(np.array([-5.0, 5.0, 50.0]), np.array([5.0, -1.0, 50.0]))
    assert ix.tolist() == [0, 20, grid.nx - 1] and iy.tolist() == [20, 0, grid.ny - 1]


def test_degrees_are_refused(tmp_path):
    from fgcloud.errors import OptionError

    with pytest.raises(OptionError, match="degrees"):
        build([shared("io/epsg_4326.las")], tmp_path, 1000, 1.0)
    # a file without points has nothing to measure: it tiles to nothing, whatever its CRS (degrees here)
    assert build([FIXTURES / "no-points.las"], tmp_path, 1000, 1.0).tiles == []


def test_zero_point_file(tmp_path):
    import laspy

    las = laspy.read(FIXTURES / "warsaw_small.las")
    empty = tmp_path / "empty.las"
    laspy.LasData(las.header, las.points[:0]).write(empty)
    tiled = build([empty], tmp_path, 1000, 1.0)
    assert tiled.n_points == 0 and tiled.tiles == []


def test_y_is_in_horizontal_units_when_z_has_its_own(tmp_path):
    """A compound CRS whose height is in another unit than its plane (Lambert-93 metres + NAVD88 height in US
    feet): tiles and chunk blocks give x and y in the plane's factor and z in the height's. Y took the height's
    factor (y * 0.3048 - origin: -4.27e6 m on this crop), so the network, the radii and the DTM saw a squashed
    Y and no tile held its own points."""
    import laspy
    import pyproj
    from laspy.vlrs.known import WktCoordinateSystemVlr
    from laspy.vlrs.vlrlist import VLRList

    from fgcloud.tiling.block import to_block

    las = laspy.read(shared("io/crop_duplicate.laz"))
    crs = pyproj.crs.CompoundCRS(name="RGF93 / Lambert-93 + NAVD88 height (ftUS)",
                                 components=[pyproj.CRS.from_epsg(2154), pyproj.CRS.from_epsg(6360)])
    las.header.vlrs = VLRList([v for v in las.header.vlrs if v.record_id not in (2112, 34735, 34736, 34737)]
                              + [WktCoordinateSystemVlr(crs.to_wkt("WKT1_GDAL"))])
    path = tmp_path / "mixed_units.laz"
    las.write(path)
    cloud = open_cloud(path)
    assert cloud.crs.metres_per_unit == 1.0 and cloud.crs.z_metres_per_unit == pytest.approx(0.3048006096)
    tiled = build([cloud.path], tmp_path, 200, 1.0)
    want = np.c_[las.x, las.y, np.asarray(las.z) * cloud.crs.z_metres_per_unit] - tiled.origin  # (n, 3) metres
    assert len(tiled.tiles) > 1
    for tile in tiled.tiles:
        core, halo = tile.load()
        for part in (core, halo):
            got = np.c_[part["x"], part["y"], part["z"]]
            np.testing.assert_allclose(got, want[part["index"]], atol=1e-6)
    block = to_block(las.points, tiled.factors[0], tiled.origin, 0)
    np.testing.assert_allclose(np.c_[block["x"], block["y"], block["z"]], want, atol=1e-6)
    check_tiles(tiled, 1.0)
