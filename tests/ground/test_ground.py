"""fgcloud ground: SMRF ground points and heights above ground on real files; one DTM per cloud, so
results cannot depend on chunking; every other byte of every point kept."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.ground import GroundConfig
from fgcloud.ground.dtm import dtm_of_points, fill_empty, smrf
from tests.conftest import SAMPLE, shared
from tests.lasraw import read_raw

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def ground_iou(truth_cls: np.ndarray, pred_cls: np.ndarray) -> float:
    scored = np.isin(truth_cls, (2, 3, 4, 5, 6, 17))
    t, p = (truth_cls == 2) & scored, (pred_cls == 2) & scored
    return (t & p).sum() / max((t | p).sum(), 1)


def test_ground_on_real_tiles_keeps_every_other_byte(tmp_path):
    out = tmp_path / "g.laz"
    res = invoke("ground", "-q", SAMPLE, "-o", out, "--hag", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    a, b = read_raw(SAMPLE), read_raw(out)
    cls_byte = 16  # point format 8: classification is its own byte
    keep = [i for i in range(a.record_length) if i != cls_byte]
    assert (a.records[:, keep] == b.records[:, keep]).all()
    truth, pred = a.records[:, cls_byte], b.records[:, cls_byte]
    assert ground_iou(truth, pred) > 0.85
    changed = truth != pred
    assert set(np.unique(pred[changed])) <= {1, 2} and set(np.unique(truth[changed & (pred == 1)])) <= {2}
    hag = b.extra("height_above_ground")
    assert np.abs(hag[pred == 2]).max() < 2.0 and np.percentile(hag[truth == 6], 50) > 2.0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["ground"] == int((pred == 2).sum()) and report["added_dims"] == ["height_above_ground"]


@pytest.mark.parametrize("rel,minimum", [("als/nl/ahn_2386_9702.laz", 0.99), ("als/au/fusa.laz", 0.99),
                                         ("als/ign/extra/test_semis_2023_0300_6802_LA93_IGN69.laz", 0.93),
                                         ("als/dk/1km_6076_548.laz", 0.92)])
def test_ground_iou_on_other_countries(tmp_path, rel, minimum):
    src = shared(rel)
    res = invoke("ground", "-q", src, "-o", tmp_path / f"g{src.suffix}")
    assert res.exit_code == 0, res.output
    truth = np.asarray(laspy.read(src).classification)
    pred = np.asarray(laspy.read(tmp_path / f"g{src.suffix}").classification)
    assert ground_iou(truth, pred) >= minimum


def test_result_does_not_depend_on_chunking(tmp_path, monkeypatch):
    import fgcloud.tiling.tiled as tiled

    src = shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz")
    res = invoke("ground", "-q", src, "-o", tmp_path / "a.laz", "--hag")
    assert res.exit_code == 0
    # every pass over the records (the DTM's minimum surface, the writing) in odd chunks of 5,003
    original = tiled.RecordStore.chunks
    monkeypatch.setattr(tiled.RecordStore, "chunks", lambda self, chunk: original(self, 5_003))
    res = invoke("ground", "-q", src, "-o", tmp_path / "b.laz", "--hag")
    assert res.exit_code == 0
    assert (tmp_path / "a.laz").read_bytes() == (tmp_path / "b.laz").read_bytes()


def test_smrf_finds_a_building_on_a_slope():
    """A 30 m x 30 m box 8 m tall on a plane rising 10% is an object; the plane is ground."""
    cell = 1.0
    ii, jj = np.meshgrid(np.arange(100), np.arange(100), indexing="ij")
    terrain = 0.1 * ii
    zmin = terrain.copy().astype(np.float32)
    box = (ii >= 35) & (ii < 65) & (jj >= 35) & (jj < 65)
    zmin[box] += 8.0
    zmin[3, 3] = -20.0  # a low outlier
    dtm, objects, _ = smrf(zmin, cell, GroundConfig())
    assert objects[box].mean() > 0.95 and objects[~box & (ii > 5)].mean() < 0.01
    np.testing.assert_allclose(dtm[box], terrain[box], atol=0.5)
    assert dtm[3, 3] > -1.0


def test_fill_empty_and_degenerate_inputs():
    z = np.full((5, 5), np.nan)
    z[2, 2] = 3.0
    assert (fill_empty(z) == 3.0).all()
    assert (fill_empty(np.full((3, 3), np.nan)) == 0).all()
    one = dtm_of_points(np.array([1.0]), np.array([2.0]), np.array([5.0]), GroundConfig())
    assert one.height(np.array([1.0]), np.array([2.0]), np.array([6.0]))[0] == pytest.approx(1.0)


def test_bad_options(tmp_path):
    res = invoke("ground", "-q", SAMPLE, "-o", tmp_path / "g.laz", "--cell", "-1")
    assert res.exit_code == 2 and "--cell" in res.stderr
    res = invoke("ground", "-q", SAMPLE, "-o", tmp_path / "g.laz", "--no-classify")
    assert res.exit_code == 2 and "nothing to do" in res.stderr


@pytest.mark.slow
def test_ground_runs_on_every_labelled_file(tmp_path):
    from tests.conftest import shared_files

    files = [p for p in shared_files("als/**/*.la[sz]")]
    assert len(files) > 30
    for src in files:
        res = invoke("ground", "-q", src, "-o", tmp_path / f"g{src.suffix}", "--hag", "--force")
        assert res.exit_code == 0, (src, res.output)


def test_the_support_rule_applies_to_dense_rasters_only():
    """Dense cells: a lone point 20 m under the rest is noise (skipped). Sparse cells (a few points each, as
    cell_for makes them): a lone ground point under two canopy returns is the terrain (kept)."""
    from fgcloud.ground.dtm import supported_minimum

    inf = np.inf
    dense = np.tile(np.array([0.0, 0.1, 0.2]), (4, 4, 1))
    dense[1, 1] = [-20.0, 0.0, 0.1]
    assert supported_minimum(dense)[1, 1] == 0.0
    sparse = np.full((4, 4, 3), inf)
    sparse[..., 0] = 0.0  # every cell one point ...
    sparse[1, 1] = [0.0, 15.0, 15.3]  # ... and one ground point under a pair of canopy returns
    assert supported_minimum(sparse)[1, 1] == 0.0


def test_water_and_bridge_labels_are_never_made_ground_by_default(tmp_path):
    """A producer's water (9) and bridge deck (17) lie at terrain level: SMRF would call them ground. They keep
    their class by default, beside noise; ``--keep-classes none`` lets SMRF make any point ground."""
    las = laspy.read(SAMPLE)
    cls = np.asarray(las.classification).copy()
    marked = (cls == 2) & (np.arange(len(cls)) % 5 == 0)
    cls[marked] = np.where(np.arange(marked.sum()) % 2, 9, 17)
    las.classification = cls
    src = tmp_path / "wb.laz"
    las.write(src)
    res = invoke("ground", "-q", src, "-o", tmp_path / "d.laz")
    assert res.exit_code == 0, res.output
    assert np.array_equal(np.asarray(laspy.read(tmp_path / "d.laz").classification)[marked], cls[marked])
    res = invoke("ground", "-q", src, "-o", tmp_path / "n.laz", "--keep-classes", "none")
    assert res.exit_code == 0, res.output
    assert (np.asarray(laspy.read(tmp_path / "n.laz").classification)[marked] == 2).mean() > 0.9


def test_a_producers_own_codes_are_never_made_ground_by_default(tmp_path):
    """ASPRS LAS 1.4 leaves codes 64-255 to the producer (IGN LiDAR HD: 64 and 65 artefacts, 66 virtual points,
    67 buildings of other kinds): a ground filter cannot know what they mean, so by default it never overwrites
    them. SMRF made 79 of this real tile's 96 such points ground before. An explicit list means exactly its codes,
    and ``--keep-classes none`` lets SMRF make any of them ground."""
    src = shared("als/ign/test_semis_2021_0382_6565_LA93_IGN69_cropped.laz")
    before = np.asarray(laspy.read(src).classification)
    own = before >= 64
    assert own.sum() == 96  # 65: 89, 67: 7
    res = invoke("ground", "-q", src, "-o", tmp_path / "d.laz")
    assert res.exit_code == 0, res.output
    assert np.array_equal(np.asarray(laspy.read(tmp_path / "d.laz").classification)[own], before[own])
    for keep in ("none", "7,18"):
        res = invoke("ground", "-q", src, "-o", tmp_path / f"{keep}.laz", "--keep-classes", keep)
        assert res.exit_code == 0, res.output
        after = np.asarray(laspy.read(tmp_path / f"{keep}.laz").classification)
        assert (after[own] == 2).sum() > 40, keep
    from fgcloud.classes import parse_codes
    from fgcloud.ground.stage import GroundRun

    assert "7,9,17,18,64-255" in " ".join(invoke("ground", "--help").output.split())  # the CLI's default ...
    assert parse_codes("7,9,17,18,64-255") == GroundRun().keep_classes  # ... is the library's


def test_keep_classes_ranges():
    from fgcloud.classes import parse_codes
    from fgcloud.errors import OptionError

    assert parse_codes("7, 9,64-66") == (7, 9, 64, 65, 66)
    assert parse_codes("none") == ()
    for bad in ("66-64", "64-256", "64-", "-3"):
        with pytest.raises(OptionError, match="--keep-classes"):
            parse_codes(bad)
    # "$A,$B" with both unset is ",": it silently meant none (a reviewer's finding); non-ASCII digits were read
    for bad in (",", " , ", "7,,18", "7,", "\uff11\uff17", "\u0667"):
        with pytest.raises(OptionError, match="--keep-classes"):
            parse_codes(bad)
