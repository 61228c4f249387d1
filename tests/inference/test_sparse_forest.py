"""Rule R (docs/model-selection.md): a cloud sparser than half the lowest density the network was trained on is
labelled by the checkpoint's forest alone, unless --forest-weight is given. The real case is the Danish file at
0.017 pt/m² (the shipped network trained down to 0.10): a LOCO fold's network was confidently wrong there with one
seed (0.457 against the forest's 0.644)."""

from __future__ import annotations

import json

import laspy
import numpy as np
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import SAMPLE, shared

runner = CliRunner()


def _segment(src, out, *extra):
    res = runner.invoke(app, ["segment", "-q", str(src), "-o", str(out), "--report", str(out) + ".json", *extra])
    assert res.exit_code == 0, res.output
    return laspy.read(out), json.loads((out.parent / (out.name + ".json")).read_text())


def test_a_cloud_sparser_than_the_network_has_seen_goes_to_the_forest(tmp_path):
    src = shared("als/dk/1km_6171_727_decimated.las")
    las, rep = _segment(src, tmp_path / "r.las")
    forest = rep["forest"]
    assert forest["weight"] == 1.0 and forest["network_run"] is False
    assert forest["sparse"]["density"] < forest["sparse"]["trained_from"] / 2
    assert rep["timings_s"]["network"] == 0.0
    assert any("labelled by the forest alone" in w for w in rep["warnings"])
    same, rep1 = _segment(src, tmp_path / "f.las", "--forest-weight", "1")  # what R writes is --forest-weight 1's
    np.testing.assert_array_equal(np.asarray(las.classification), np.asarray(same.classification))
    mixed, rep5 = _segment(src, tmp_path / "m.las", "--forest-weight", "0.5")  # asked for: as asked
    assert rep5["forest"]["weight"] == 0.5 and rep5["forest"]["network_run"] and rep5["forest"]["sparse"] is None
    assert (np.asarray(mixed.classification) != np.asarray(las.classification)).any()


def test_a_cloud_in_the_networks_range_keeps_the_mix(tmp_path):
    _, rep = _segment(SAMPLE, tmp_path / "s.laz")
    assert rep["forest"]["weight"] == 0.5 and rep["forest"]["network_run"] and rep["forest"]["sparse"] is None
    assert not any("forest alone" in w for w in rep["warnings"])


def test_evaluate_scores_what_segment_writes_on_a_sparse_cloud():
    src = str(shared("als/dk/1km_6171_727_decimated.las"))

    def score(*extra):
        res = runner.invoke(app, ["evaluate", src, "--json", *extra])
        assert res.exit_code == 0, res.output
        return json.loads(res.stdout)

    auto, alone, mixed = score(), score("--forest-weight", "1"), score("--forest-weight", "0.5")
    assert auto["files"][0]["forest_alone"]["trained_from"] > 0.1 and "forest_alone" not in mixed["files"][0]
    assert auto["miou"] == alone["miou"] != mixed["miou"]
