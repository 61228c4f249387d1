"""``ground --hag-as-z``: z becomes the height above the DTM (issue #31 item 3), every other byte kept."""

from __future__ import annotations

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import SAMPLE, shared
from tests.lasraw import read_raw

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def z_bytes(raw) -> list[int]:
    return [8, 9, 10, 11]  # X, Y, Z are the first three int32 of every point format (Z: bytes 8-11)


def test_hag_as_z_writes_the_height_above_ground_and_keeps_the_rest(tmp_path):
    res = invoke("ground", "-q", SAMPLE, "-o", tmp_path / "hag.laz", "--hag", "--no-classify")
    assert res.exit_code == 0, res.output
    res = invoke("ground", "-q", SAMPLE, "-o", tmp_path / "z.laz", "--hag-as-z", "--no-classify")
    assert res.exit_code == 0, res.output
    src, norm = read_raw(SAMPLE), read_raw(tmp_path / "z.laz")
    keep = [i for i in range(src.record_length) if i not in z_bytes(src)]
    assert (src.records[:, keep] == norm.records[:, keep]).all()  # x, y and every attribute, in order
    hag = read_raw(tmp_path / "hag.laz").extra("height_above_ground")
    z = laspy.read(tmp_path / "z.laz").z
    scale = laspy.read(SAMPLE).header.scales[2]
    assert np.abs(z - hag).max() <= scale / 2 + 1e-4  # float32 hag against the rounded integers
    assert abs(np.median(z[np.asarray(laspy.read(SAMPLE).classification) == 2])) < 0.2
    header = laspy.read(tmp_path / "z.laz").header
    assert np.isclose(header.maxs[2], z.max()) and np.isclose(header.mins[2], z.min())


def test_hag_as_z_on_a_file_in_feet_writes_feet(tmp_path):
    src = shared("als/pdal/autzen_class.las")  # international feet, x, y and z
    res = invoke("ground", "-q", src, "-o", tmp_path / "z.las", "--hag-as-z", "--hag", "--no-classify")
    assert res.exit_code == 0, res.output
    out = laspy.read(tmp_path / "z.las")
    hag_m = np.asarray(out["height_above_ground"], np.float64)
    assert np.abs(out.z * 0.3048 - hag_m).max() < 0.01
    tall = hag_m > 5  # a height of h metres is h / 0.3048 feet: z is in the file's unit, not in metres
    assert tall.sum() > 1000 and np.allclose(out.z[tall] / hag_m[tall], 1 / 0.3048, rtol=0.01)


def test_hag_as_z_in_a_run_is_what_the_pipe_gives(tmp_path):
    """A later stage sees the normalised z, as `ground --hag-as-z | sample` would give it."""
    res = invoke("ground", "-q", SAMPLE, "-o", tmp_path / "z.laz", "--hag-as-z")
    assert res.exit_code == 0, res.output
    res = invoke("sample", "-q", tmp_path / "z.laz", "-o", tmp_path / "piped.laz", "--method", "voxel", "--voxel-size", "2")
    assert res.exit_code == 0, res.output
    res = invoke("run", "-q", SAMPLE, "-o", tmp_path / "run.laz", "ground", "--hag-as-z", "sample", "--method", "voxel",
                 "--voxel-size", "2")
    assert res.exit_code == 0, res.output
    a, b = read_raw(tmp_path / "piped.laz"), read_raw(tmp_path / "run.laz")
    assert a.records.shape == b.records.shape and (a.records == b.records).all()


def test_no_plateaus_gives_the_plain_smrf_ground(tmp_path):
    src = shared("als/pdal/sample_c.las")  # an 80 m roof: terrain to SMRF's window, a roof to the plateau rule
    for flag, name in (("--plateaus", "on.las"), ("--no-plateaus", "off.las")):
        res = invoke("ground", src, "-o", tmp_path / name, flag)
        assert res.exit_code == 0, res.output
    truth = np.asarray(laspy.read(src).classification)
    on, off = (np.asarray(laspy.read(tmp_path / n).classification) for n in ("on.las", "off.las"))
    roof = truth == 6
    assert (on[roof] == 2).mean() < 0.05 and (off[roof] == 2).mean() > 0.5


def test_ground_dtm_writes_the_raster_dtm_and_checks_it_first(tmp_path):
    pytest.importorskip("rasterio", reason="the [raster] extra")
    import rasterio

    src = shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz")
    res = invoke("ground", "-q", src, "-o", tmp_path / "g.laz", "--dtm", tmp_path / "dtm.tif", "--dtm-resolution", "2")
    assert res.exit_code == 0, res.output
    res = invoke("raster", "-q", src, "-o", tmp_path / "raster.tif", "--kind", "dtm", "--resolution", "2")
    assert res.exit_code == 0, res.output
    with rasterio.open(tmp_path / "dtm.tif") as a, rasterio.open(tmp_path / "raster.tif") as b:
        assert a.crs == b.crs and a.transform == b.transform and a.res == (2.0, 2.0)
        np.testing.assert_array_equal(a.read(1), b.read(1))
    # an existing GeoTIFF without --force: refused before any work, no point output
    res = invoke("ground", "-q", src, "-o", tmp_path / "again.laz", "--dtm", tmp_path / "dtm.tif")
    assert res.exit_code != 0 and "dtm.tif" in res.output and not (tmp_path / "again.laz").exists()


def test_a_run_stage_refuses_dtm_instead_of_ignoring_it(tmp_path):
    res = invoke("run", "-q", SAMPLE, "-o", tmp_path / "r.laz", "ground", "--dtm", tmp_path / "r.tif")
    assert res.exit_code == 2 and "fgcloud raster --kind dtm" in res.output
    assert not (tmp_path / "r.laz").exists() and not (tmp_path / "r.tif").exists()
