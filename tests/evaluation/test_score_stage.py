"""``evaluate`` as a scoring stage over the runner (``metrics.ScoreStage``): the scores of the direct tile loop it
replaced, at odd tile sizes, and no point output."""

from __future__ import annotations

import numpy as np
import pytest

from fgcloud.evaluation.metrics import ScoreStage, confusion, evaluate_clouds
from fgcloud.inference.backends import load_network
from fgcloud.inference.predict import Predictor, predict_tiles
from fgcloud.io import open_cloud
from fgcloud.models.forest import forest_of
from fgcloud.models.pretrained import resolve_weights
from fgcloud.runner.pipeline import PipelineOptions, run_stage
from fgcloud.tiling.tiled import TiledCloud
from fgcloud.workdir import WorkFolder
from tests.conftest import FIXTURES, SAMPLE


def shipped():
    """The default model with its forest and SMRF parameters: trained, so its classes vary from point to point
    (a random network's argmax is one class everywhere, which no tiling could change)."""
    path = resolve_weights(None)
    model, class_map, state = load_network(path, "cpu", "torch")
    forest = forest_of(state, path, tuple(class_map.names), model.cfg.feature_set)
    return model, class_map, (state.get("inputs") or {}).get("ground") or {}, forest


def direct_confusion(model, class_map, ground, forest, path, tile_points: int, source: str):
    """The file's confusion matrix and density by the tile loop ``evaluate_clouds`` ran before the runner."""
    n = len(class_map.names)
    predictor = Predictor(model, class_map, "cpu", ground=dict(ground), forest=forest)
    with WorkFolder() as folder, TiledCloud.build([open_cloud(path)], folder, tile_points=tile_points,
                                                  halo=10.0) as tiled:
        predictor.attach(tiled)
        pred = np.full(tiled.n_points, -1, np.int64)
        for index, probs in predict_tiles(predictor, tiled.tiles):
            pred[index] = probs.argmax(axis=1)
        assert (pred >= 0).all() and len(tiled.tiles) > 1
        truth = np.concatenate([np.asarray(r.classification) for _, r in tiled.stores[0].chunks(1 << 20)])
        return confusion(class_map.for_source(source).to_model(truth), pred, n), tiled.surface_density()


@pytest.mark.parametrize("path,tile_points,source", [(SAMPLE, 20001, "ign"), (FIXTURES / "warsaw_small.las", 777,
                                                                              "asprs")])
def test_the_stage_scores_as_the_direct_tile_loop(path, tile_points, source):
    model, class_map, ground, forest = shipped()
    assert forest is not None  # the forest path (evaluate_clouds(forest=...)) is the one checked
    want, density = direct_confusion(model, class_map, ground, forest, path, tile_points, source)
    assert np.count_nonzero(want.sum(axis=0)) > 1  # several predicted classes: a wrong tiling would show
    got = evaluate_clouds(model, class_map, [open_cloud(path)], sources=[source], tile_points=tile_points,
                          ground=ground, forest=forest)
    assert got["confusion"] == want.tolist() and got["points"] == int(want.sum()) > 0
    assert got["files"][0]["confusion"] == want.tolist() and got["files"][0]["density"] == density
    assert got["files"][0]["source"] == source


def test_a_scoring_run_writes_its_report_and_no_points(tiny_weights, tmp_path):
    model, class_map, _ = load_network(tiny_weights, "cpu", "torch")
    stage = ScoreStage(Predictor(model, class_map, "cpu"))
    report = tmp_path / "report.json"
    pipe = run_stage(stage, [open_cloud(SAMPLE)], None, PipelineOptions(tile_points=3001, report=str(report)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]
    assert pipe.outputs == [] and pipe.points_out == pipe.points_in  # every point scored, none written
    assert '"confusion"' in report.read_text() and stage.rep.cm.sum() > 0
