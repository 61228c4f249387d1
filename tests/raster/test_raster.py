"""fgcloud raster against rasters computed here, independently, with numpy on laspy-read points, on real
IGN tiles: DSM, class and density cell by cell, CHM = DSM - DTM, the DTM against the producer's ground
points; a catalog's mosaic equals the raster of the merged cloud (no seam); chunk sizes change nothing."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest
import rasterio
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.io import open_cloud
from fgcloud.raster.rasterize import RasterConfig, raster_band
from tests.conftest import shared

runner = CliRunner()
TILES = "als/ign/tiles_770500_6277500"
IGN = f"{TILES}/test_data_77055_627755_LA93_IGN69.laz"  # EPSG:2154, 72,770 points, 50 m x 50 m
PAIR = [f"{TILES}/test_data_77055_627755_LA93_IGN69.laz", f"{TILES}/test_data_77060_627755_LA93_IGN69.laz"]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def raster(tmp_path, inputs, kind, *extra, name=None):
    out = tmp_path / f"{name or kind}.tif"
    res = invoke("raster", "-q", *inputs, "-o", out, "--kind", kind, *extra)
    assert res.exit_code == 0, res.output
    with rasterio.open(out) as r:
        return r.read(1), r.transform, r.nodata, r.crs


def cells(las_list, transform, shape):
    """Each point's (row, col) in the raster, computed here from the GeoTIFF's own transform."""
    x = np.concatenate([np.asarray(las.x) for las in las_list])
    y = np.concatenate([np.asarray(las.y) for las in las_list])
    pixel, x0, top = transform.a, transform.c, transform.f
    col = np.floor((x - x0) / pixel).astype(np.int64)
    row_from_south = np.floor((y - (top - shape[0] * pixel)) / pixel).astype(np.int64)
    return shape[0] - 1 - row_from_south, col


def highest(las_list, transform, shape):
    """numpy's DSM and class of the highest non-noise point (first in order among equal Z)."""
    row, col = cells(las_list, transform, shape)
    z = np.concatenate([np.asarray(las.z) for las in las_list])
    cls = np.concatenate([np.asarray(las.classification) for las in las_list]).astype(np.int64)
    keep = ~np.isin(cls, [7, 18])
    flat = (row * shape[1] + col)[keep]
    order = np.lexsort((np.arange(keep.sum()), -z[keep], flat))  # per cell: highest Z, then earliest
    first = np.ones(len(order), dtype=bool)
    first[1:] = flat[order][1:] != flat[order][:-1]
    dsm = np.full(shape[0] * shape[1], np.nan)
    top_class = np.full(shape[0] * shape[1], -1)
    dsm[flat[order][first]] = z[keep][order][first]
    top_class[flat[order][first]] = cls[keep][order][first]
    return dsm.reshape(shape), top_class.reshape(shape)


def test_dsm_and_class_are_the_highest_point_of_each_cell(tmp_path):
    las = laspy.read(shared(IGN))
    dsm, transform, nodata, crs = raster(tmp_path, [shared(IGN)], "dsm", "--resolution", "1")
    assert crs.to_epsg() == 2154 and nodata == -9999
    expected, top_class = highest([las], transform, dsm.shape)
    assert np.isfinite(expected).sum() > 0.8 * dsm.size
    np.testing.assert_array_equal(np.where(dsm == nodata, np.nan, dsm), expected.astype(np.float32))
    cls, _, cls_nodata, _ = raster(tmp_path, [shared(IGN)], "class", "--resolution", "1")
    assert cls_nodata == -1
    np.testing.assert_array_equal(cls, top_class)


def test_a_wrong_dsm_is_caught(tmp_path):
    """The comparison can fail: the lowest point instead of the highest differs."""
    las = laspy.read(shared(IGN))
    dsm, transform, nodata, _ = raster(tmp_path, [shared(IGN)], "dsm")
    row, col = cells([las], transform, dsm.shape)
    low = np.full(dsm.shape, np.inf)
    np.minimum.at(low, (row, col), np.asarray(las.z))
    assert not np.array_equal(np.where(np.isfinite(low), low, nodata).astype(np.float32), dsm)


def test_density_is_points_per_square_metre(tmp_path):
    las = laspy.read(shared(IGN))
    density, transform, _, _ = raster(tmp_path, [shared(IGN)], "density", "--resolution", "2")
    row, col = cells([las], transform, density.shape)
    count = np.zeros(density.shape)
    np.add.at(count, (row, col), 1)
    np.testing.assert_allclose(density, count / 4.0, rtol=1e-6)
    assert density.sum() * 4 == pytest.approx(len(las.points))


def test_dtm_lies_on_the_producers_ground_and_chm_is_dsm_minus_dtm(tmp_path):
    las = laspy.read(shared(IGN))
    dtm, transform, nodata, _ = raster(tmp_path, [shared(IGN)], "dtm")
    dsm, _, _, _ = raster(tmp_path, [shared(IGN)], "dsm")
    chm, _, _, _ = raster(tmp_path, [shared(IGN)], "chm")
    ground = np.asarray(las.classification) == 2  # IGN's own ground class, not fgcloud's
    row, col = cells([las], transform, dtm.shape)
    dz = np.asarray(las.z)[ground] - dtm[row[ground], col[ground]]
    assert np.median(np.abs(dz)) < 0.15 and np.quantile(np.abs(dz), 0.95) < 0.5, np.quantile(np.abs(dz), [0.5, 0.95])
    both = (dsm != nodata) & (dtm != nodata)
    assert (chm[~both] == nodata).all()
    np.testing.assert_allclose(chm[both], dsm[both] - dtm[both], atol=2e-5)
    buildings = np.zeros(dtm.shape, dtype=bool)
    buildings[row[np.asarray(las.classification) == 6], col[np.asarray(las.classification) == 6]] = True
    assert np.median(chm[buildings & both]) > 2.0  # roofs stand above the ground


def test_a_catalog_mosaic_equals_the_raster_of_the_merged_cloud(tmp_path):
    """One grid over both tiles and one SMRF over their union: the mosaic has no seam at the shared edge."""
    files = [shared(p) for p in PAIR]
    res = invoke("translate", "-q", *files, "-o", tmp_path / "merged.laz", "--catalog", "merge")
    assert res.exit_code == 0, res.output
    for kind in ("dtm", "dsm", "class", "density"):
        mosaic, t1, _, _ = raster(tmp_path, files, kind, name=f"mosaic_{kind}")
        merged, t2, _, _ = raster(tmp_path, [tmp_path / "merged.laz"], kind, name=f"merged_{kind}")
        assert t1 == t2
        np.testing.assert_array_equal(mosaic, merged, err_msg=kind)
    # and the DSM of the mosaic is numpy's over the points of both files, across the seam too
    las = [laspy.read(f) for f in files]
    dsm, transform, nodata, _ = raster(tmp_path, files, "dsm", name="again")
    expected, _ = highest(las, transform, dsm.shape)
    np.testing.assert_array_equal(np.where(dsm == nodata, np.nan, dsm), expected.astype(np.float32))


@pytest.mark.parametrize("kind", ["dtm", "dsm", "class", "density"])
def test_chunk_sizes_change_nothing(kind):
    cloud = open_cloud(shared(IGN))
    cfg = RasterConfig(kind=kind, resolution=1.5)
    whole, _, _ = raster_band([cloud], cfg)
    for chunk in (42, 51, 5_001):
        band, _, _ = raster_band([cloud], cfg, chunk_points=chunk)
        np.testing.assert_array_equal(band, whole)


def test_feet_files_have_metre_cells_and_density_per_square_metre(tmp_path):
    src = shared("als/pdal/autzen_class.las")
    density, transform, _, crs = raster(tmp_path, [src], "density", "--resolution", "3")
    assert transform.a == pytest.approx(3 / 0.3048)  # 3 m cells, in the file's feet
    assert density.sum() * 9 == pytest.approx(110_000)
    assert crs is not None


def test_report_and_errors(tmp_path):
    src = shared(IGN)
    res = invoke("raster", "-q", src, "-o", tmp_path / "d.tif", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["kind"] == "dsm" and report["points"] == 72_770 and report["crs"]
    for args, message in [
        (["-o", tmp_path / "d.laz"], "give it a .tif name"),
        (["-o", tmp_path / "d.tif"], "exists; use --force"),
        (["-o", tmp_path / "e.tif", "--resolution", "0"], "--resolution"),
        (["-o", "-"], "a GeoTIFF is written to a file"),
    ]:
        res = invoke("raster", src, *args)
        assert res.exit_code == 2, res.output
        lines = [line for line in res.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and message in lines[0], res.stderr
    res = invoke("raster", src, shared("als/pdal/autzen_class.las"), "-o", tmp_path / "mix.tif")
    assert res.exit_code == 2 and "CRS" in res.stderr and not (tmp_path / "mix.tif").exists()


def test_memory_is_the_rasters_not_the_points():
    """698k points (~40 MB of records) through 50k-point chunks: the peak is a few chunks and the rasters."""
    import tracemalloc

    cloud = open_cloud(shared("als/ign/las_with_several_extra_byte_bloc.laz"))
    record_bytes = cloud.point_count * cloud.header.point_format.size
    raster_band([open_cloud(shared(IGN))], RasterConfig(kind="dsm"))  # numba compiles first (not the points' memory)
    tracemalloc.start()
    try:
        band, grid, _ = raster_band([cloud], RasterConfig(kind="dsm"), chunk_points=50_000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    rasters = grid.ncols * grid.nrows * (8 + 2 + 8 + 4)  # top, class, count, the float32 band
    assert peak < rasters + 10e6 < record_bytes, (peak, rasters, record_bytes)
