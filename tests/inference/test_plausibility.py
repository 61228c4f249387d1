"""The collapse guard: implausible labels are named on stderr and in the report, and are an error under --strict."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.inference.plausibility import GuardBounds, Tally, judge
from tests.conftest import shared

NAMES = ("ground", "vegetation", "building", "water", "bridge")
FOREST_TILE = "als/ign/Semis_2022_0906_6665_LA93_IGN69_ok.laz"  # 89% high vegetation, 0.07 pt/m2


def _tally(pred: np.ndarray, hag: np.ndarray, last: np.ndarray) -> Tally:
    t = Tally(NAMES)
    t.add(pred, hag, last)
    return t


def _scene(rng, n=10_000):
    """40% terrain (ground), 30% canopy 5-20 m up (vegetation; half early returns), 30% roofs 6 m up (building)."""
    kind = rng.choice(3, n, p=[0.4, 0.3, 0.3])
    hag = np.where(kind == 0, rng.normal(0, 0.1, n), np.where(kind == 1, rng.uniform(5, 20, n), 6.0))
    last = np.where(kind == 1, rng.random(n) < 0.5, True)
    pred = np.array([0, 1, 2])[kind]
    return pred, hag, last


def test_sane_labels_pass_and_each_collapse_is_named():
    rng = np.random.default_rng(0)
    pred, hag, last = _scene(rng)
    assert judge(_tally(pred, hag, last))["plausible"]
    cases = {
        "labelled building": np.full_like(pred, 2),  # one class (and the terrain with it)
        "labelled ground or water": np.where(pred == 0, 1, pred),  # terrain written vegetation
        "above the DTM": np.where((pred == 2) | (hag > 10), 0, pred),  # roofs and tall trees written ground
        "canopy": np.where(pred == 1, 2, pred),  # trees written building
    }
    for words, bad in cases.items():
        verdict = judge(_tally(bad, hag, last))
        assert not verdict["plausible"] and words in verdict["warning"], (words, verdict["failed"])
    # a flat field is allowed to be all ground; a tally is checked against its bounds, not fixed numbers
    flat = judge(_tally(np.zeros(1000, int), np.zeros(1000), np.ones(1000, bool)))
    assert flat["plausible"] and flat["shares"]["ground"] == 1.0
    assert not judge(_tally(pred, hag, last), replace(GuardBounds(), one_class=0.3))["plausible"]


def test_a_collapsed_output_warns_and_reports_its_figures(tmp_path):
    """fgnet-v0-ign-dtm writes this forest tile 95.6% building (measured in session 12): the guard names it."""
    src = shared(FOREST_TILE)
    out, report = tmp_path / "o.laz", tmp_path / "r.json"
    res = CliRunner().invoke(app, ["segment", str(src), "-o", str(out), "-w", "fgnet-v0-ign-dtm", "--report", str(report)])
    assert res.exit_code == 0, res.output
    lines = [x for x in res.stderr.splitlines() if "implausible labels" in x]
    assert len(lines) == 1 and "labelled building" in lines[0] and src.name in lines[0], res.stderr
    p = json.loads(report.read_text())["plausibility"]
    assert not p["plausible"] and p["shares"]["building"] > 0.9 and p["evidence"]["dtm_bands"]["elevated"] > 0.5
    # --strict: exit 3, nothing written, nothing left beside the target
    strict = tmp_path / "s.laz"
    res = CliRunner().invoke(app, ["segment", str(src), "-o", str(strict), "-w", "fgnet-v0-ign-dtm", "--strict"])
    assert res.exit_code == 3 and "nothing written (--strict)" in res.stderr, res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.laz", "r.json"]


def test_the_shipped_sample_is_plausible(tmp_path):
    from fgcloud.inference.segment import SegmentRun, run_segment
    from fgcloud.io import open_cloud
    from tests.conftest import SAMPLE

    rep = run_segment([open_cloud(SAMPLE)], str(tmp_path / "o.laz"), SegmentRun(device="cpu", strict=True))
    assert rep.plausibility["plausible"] and rep.plausibility["points"] == rep.points


NORMAL = ["als/ign/tiles_770500_6277500/test_data_77060_627760_LA93_IGN69.laz", "als/nl/ahn3_cropped_2.laz",
          "als/au/house.laz", "als/dk/1km_6171_727_decimated.las", "als/forest/Megaplot.laz", "als/us/lake.laz",
          "als/pdal/warsaw_small.las", "als/ign/test_semis_2023_0292_6833_LA93_IGN69.laz",
          "als/de/nrw/3dm_32_291_5744_1_nw_potree-merged_sw400m.laz", "als/us/hawaii_5QKB020880_crop300m.laz",
          "als/ign/extra/test_semis_2024_0751_6690_LA93_IGN69.laz"]


@pytest.mark.slow
@pytest.mark.parametrize("rel", NORMAL)
def test_no_false_alarm_on_normal_files_with_the_default(rel, tmp_path):
    """Eleven labelled surveys from seven countries: the default model's labels pass the guard."""
    from fgcloud.inference.segment import SegmentRun, run_segment
    from fgcloud.io import open_cloud

    rep = run_segment([open_cloud(shared(rel))], str(tmp_path / "o.las"), SegmentRun(device="cpu"))
    assert rep.plausibility["plausible"], rep.plausibility["failed"]
    assert rep.fallback is None  # the first labels passed: nothing was run again
