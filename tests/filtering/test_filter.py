"""Algorithm 1: exact whatever the tiling and the workers, and every CLI-facing option."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest

from fgcloud.errors import OptionError
from fgcloud.filtering import Action, FilterConfig, FilterRun, filter_array, run_filter
from fgcloud.filtering.outlier import ISOLATED, KEPT
from fgcloud.io import open_cloud
from tests.conftest import FIXTURES, shared

FIXTURE = FIXTURES / "test_noepsg_043500_629205_IGN69.laz"


def reference_codes(paths, cfg):
    """Whole-cloud answer: all points in one array, in the coordinates the tiler uses."""
    clouds = [open_cloud(p) for p in paths]
    las = [laspy.read(p) for p in paths]
    mins = np.min([np.asarray(c.header.mins) for c in clouds], axis=0)
    origin = np.floor(mins)
    xyz = np.concatenate([np.stack([np.asarray(a.x) - origin[0], np.asarray(a.y) - origin[1],
                                    np.asarray(a.z) - origin[2]], axis=1) for a in las])
    return filter_array(xyz, cfg)


def classify_run(paths, out, cfg, tile_points, jobs, tmp_path):
    clouds = [open_cloud(p) for p in paths]
    target = out if len(paths) == 1 else str(out)
    run = FilterRun(action=Action.classify, noise_class="18", tile_points=tile_points, jobs=jobs,
                    density_dim="nr", force=True, tmp_dir=str(tmp_path))
    report = run_filter(clouds, target, cfg, run)
    return report


@pytest.mark.parametrize("tile_points,jobs", [(1_009, 1), (3_001, 2), (7_777, 1), (1_000_000, 1)])
def test_fixture_matches_whole_cloud_reference(tmp_path, tile_points, jobs):
    cfg = FilterConfig(radius=1.5, min_neighbors=2, sigma=2.0, k=8)
    codes, model, stats = reference_codes([FIXTURE], cfg)
    out = tmp_path / "o.laz"
    report = classify_run([FIXTURE], out, cfg, tile_points, jobs, tmp_path)
    las = laspy.read(out)
    noise = np.asarray(las.classification) == 18
    assert np.array_equal(noise, codes != KEPT)
    assert np.array_equal(np.asarray(las["nr"]), stats.count)
    assert report.model["mu"] == model.mu and report.model["sigma"] == model.sigma
    assert report.rejected_isolated == int((codes == ISOLATED).sum())
    assert 0 < report.rejected < report.points_in


def test_adjacent_real_tiles_invariant_to_tiling_and_workers(tmp_path):
    root = shared("als/ign/tiles_770500_6277500")
    paths = sorted(root.glob("*.laz"))
    cfg = FilterConfig(radius=1.0)
    codes, model, _ = reference_codes(paths, cfg)
    results = []
    for tile_points, jobs in [(12_347, 2), (77_777, 1)]:
        folder = tmp_path / f"o{tile_points}"
        folder.mkdir()
        classify_run(paths, folder, cfg, tile_points, jobs, tmp_path)
        outs = [laspy.read(folder / p.name) for p in paths]
        results.append(np.concatenate([np.asarray(o.classification) == 18 for o in outs]))
    assert np.array_equal(results[0], results[1])
    assert np.array_equal(results[0], codes != KEPT)


def run_action(tmp_path, action, **kw):
    out = tmp_path / "out.laz"
    run = FilterRun(action=action, force=True, **kw)
    rep = run_filter([open_cloud(FIXTURE)], str(out), FilterConfig(radius=1.5, sigma=2.0, k=8), run)
    return rep, laspy.read(out)


def test_remove_with_rejected_keeps_every_point(tmp_path):
    rejected = tmp_path / "rejected.las"
    rep, kept = run_action(tmp_path, Action.remove, rejected=str(rejected))
    rej = laspy.read(rejected)
    original = laspy.read(FIXTURE)
    assert len(kept.points) + len(rej.points) == len(original.points) == rep.points_in
    assert len(rej.points) == rep.rejected > 0
    both = np.concatenate([kept.points.array, rej.points.array])
    assert np.array_equal(np.sort(both, order=["gps_time", "X", "Y", "Z"]),
                          np.sort(original.points.array, order=["gps_time", "X", "Y", "Z"]))
    # kept points keep their order and every attribute
    assert np.all(np.diff(kept.gps_time) >= 0) == np.all(np.diff(original.gps_time) >= 0)


def test_classify_auto_noise_class(tmp_path):
    rep, las = run_action(tmp_path, Action.classify, noise_class="auto")
    original = laspy.read(FIXTURE)
    changed = np.asarray(las.classification) != np.asarray(original.classification)
    assert set(np.unique(np.asarray(las.classification)[changed])) <= {7, 18}
    assert changed.sum() == rep.rejected
    assert las.points.array[~changed].tobytes() == original.points.array[~changed].tobytes()


def test_withhold_sets_flag_only(tmp_path):
    rep, las = run_action(tmp_path, Action.withhold)
    original = laspy.read(FIXTURE)
    assert int(np.asarray(las.withheld).sum()) == rep.rejected
    assert np.array_equal(las.classification, original.classification)
    assert np.array_equal(las.X, original.X)


def test_upper_only_rejects_fewer(tmp_path):
    cfg2 = FilterConfig(radius=1.5, sigma=1.0, k=8)
    cfg1 = FilterConfig(radius=1.5, sigma=1.0, k=8, two_sided=False)
    xyz = np.stack([laspy.read(FIXTURE).x, laspy.read(FIXTURE).y, laspy.read(FIXTURE).z], axis=1)
    c2, m2, _ = filter_array(xyz, cfg2)
    c1, m1, _ = filter_array(xyz, cfg1)
    assert m1.lower == -np.inf and m2.lower > 0
    assert (c1 != KEPT).sum() < (c2 != KEPT).sum()


def test_pair_statistic_is_eq_1_2(tmp_path):
    xyz = np.stack([laspy.read(FIXTURE).x, laspy.read(FIXTURE).y, laspy.read(FIXTURE).z], axis=1)
    cfg = FilterConfig(radius=1.5, k=8, statistic="pair")
    _, model, stats = filter_array(xyz, cfg)
    ok = stats.count > cfg.min_neighbors
    # every pair distance of non-isolated points, straight from a tree
    from scipy.spatial import cKDTree
    pts = xyz - np.floor(xyz.min(axis=0))
    d, _ = cKDTree(pts.astype(np.float32)).query(pts.astype(np.float32), k=9, distance_upper_bound=1.5)
    pair = d[:, 1:][ok][np.isfinite(d[:, 1:][ok])]
    assert model.mu == pytest.approx(pair.mean(), rel=1e-5)
    assert model.sigma == pytest.approx(pair.std(), rel=1e-4)


def test_gross_outliers_are_found(tmp_path):
    """Real tile + injected isolated points far above it: all of them are rejected."""
    las = laspy.read(FIXTURE)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    rng = np.random.default_rng(3)
    fake = xyz[rng.integers(0, len(xyz), 40)] + np.c_[np.zeros((40, 2)), rng.uniform(10, 50, 40)]
    codes, _, _ = filter_array(np.concatenate([xyz, fake]), FilterConfig(radius=2.0))
    assert (codes[-40:] != KEPT).all()
    assert (codes[:-40] != KEPT).mean() < 0.02


def test_bad_options():
    with pytest.raises(OptionError, match="radius"):
        FilterConfig(radius=-1)
    with pytest.raises(OptionError, match="min-neighbors"):
        FilterConfig(min_neighbors=20, k=16)
    with pytest.raises(OptionError, match="noise-class"):
        FilterRun(noise_class="5").noise_code()


def test_report_fields(tmp_path):
    rep, _ = run_action(tmp_path, Action.remove)
    assert set(rep.timings) >= {"read", "tile", "filter", "write", "total"}
    assert rep.kept + rep.rejected == rep.points_in
    json.dumps(rep.model)


def test_the_auto_radius_does_not_rebind_the_parameters(tmp_path):
    """--radius auto: the radius of the cloud's density goes into ``cfg_``; ``cfg`` stays as given (None), so the
    same stage on another cloud derives its radius again (scikit-learn's rule: parameters stay as given)."""
    from fgcloud.filtering.stage import FilterStage
    from fgcloud.runner.pipeline import PipelineOptions, run_stage

    stage = FilterStage(None, FilterRun(), radius_auto=True, base_cfg={})  # the paper's method: a radius
    run_stage(stage, [open_cloud(FIXTURE)], str(tmp_path / "out.laz"), PipelineOptions(tmp_dir=str(tmp_path)))
    assert stage.cfg is None and stage.cfg_.radius > 0
    assert stage.rep.config["radius"] == stage.cfg_.radius
