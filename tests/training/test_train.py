"""Training: a short real run writes self-describing, resumable checkpoints; fine-tuning remaps heads."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fgcloud.classes import DEFAULT_CLASS_MAP
from fgcloud.cli.main import app
from fgcloud.errors import InputError, OptionError
from fgcloud.models.fgnet import create_model
from fgcloud.models.weights import load_checkpoint, load_model
from fgcloud.training.trainer import crop_keep, load_config, load_labelled, random_crop
from tests.conftest import SAMPLE, shared

runner = CliRunner()


def write_config(tmp_path, epochs=2, extra=""):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(f"""
[data]
train = ["{SAMPLE}"]
val = ["{SAMPLE}"]
allow_overlap = true
[model]
name = "fgnet-v0-small"
[train]
epochs = {epochs}
steps_per_epoch = 2
crop_points = 2048
out_dir = "run"
{extra}
""")
    return cfg


def test_short_training_run_and_resume(tmp_path):
    cfg = write_config(tmp_path)
    res = runner.invoke(app, ["train", "--config", str(cfg)])
    assert res.exit_code == 0, res.output
    run = tmp_path / "run"
    model, cmap, state = load_model(run / "last.pt")
    assert cmap == DEFAULT_CLASS_MAP and state["epoch"] == 1 and len(state["history"]) == 2
    assert state["train_config"]["crop_points"] == 2048 and "val_miou" in state["history"][-1]
    assert model.cfg.dims == (8, 16, 32, 64, 128)
    # resume continues after the last epoch
    cfg3 = write_config(tmp_path, epochs=3)
    res = runner.invoke(app, ["train", "--config", str(cfg3), "--resume"])
    assert res.exit_code == 0 and "resumed" in res.stderr
    assert len(load_model(run / "last.pt")[2]["history"]) == 3
    # a second run into the same folder without --resume is refused, not written over it
    before = (run / "last.pt").read_bytes()
    res = runner.invoke(app, ["train", "--config", str(cfg3)])
    assert res.exit_code == 2 and "holds a training run already" in res.stderr
    assert (run / "last.pt").read_bytes() == before
    res = runner.invoke(app, ["train", "--config", str(cfg3), "--force", "--epochs", "1"])
    assert res.exit_code == 0, res.output
    assert len(load_model(run / "last.pt")[2]["history"]) == 1


def test_swa_averages_the_last_epochs(tmp_path):
    cfg = write_config(tmp_path, epochs=3, extra="swa_epochs = 2")
    res = runner.invoke(app, ["train", "--config", str(cfg)])
    assert res.exit_code == 0, res.output
    run = tmp_path / "run"
    swa, _, state = load_model(run / "swa.pt")
    last, _, _ = load_model(run / "last.pt")
    assert state["swa"]["epochs_averaged"] == 2 and "val_miou" in state["swa"]
    w_swa, w_last = swa.stem[0].weight, last.stem[0].weight
    assert not torch.equal(w_swa, w_last) and torch.isfinite(w_swa).all()


def test_label_fraction_hides_labels():
    full = load_labelled(str(SAMPLE), DEFAULT_CLASS_MAP)
    tenth = load_labelled(str(SAMPLE), DEFAULT_CLASS_MAP, label_fraction=0.1, seed=0)
    seen = (tenth.labels >= 0).sum() / (full.labels >= 0).sum()
    assert 0.08 < seen < 0.12
    assert np.array_equal(tenth.labels[tenth.labels >= 0], full.labels[tenth.labels >= 0])


def test_decimated_crops_cover_a_wider_area_at_lower_density(tmp_path):
    cloud = load_labelled(str(SAMPLE), DEFAULT_CLASS_MAP)  # a real 60,653-point IGN tile
    rng = np.random.default_rng(3)
    dense, dense_lab = random_crop(cloud, 2000, rng)
    thin, thin_lab = random_crop(cloud, 2000, rng, keep=0.1)
    assert len(dense) == len(thin) == 2000
    area = lambda b: np.ptp(b["x"]) * np.ptp(b["y"])  # noqa: E731
    assert area(thin) > 5 * area(dense)  # ~10x the area for the same number of points
    # labels stay with their points, and every point is a real point of the file, once
    rows = np.searchsorted(cloud.block["index"], thin["index"])
    assert np.array_equal(cloud.labels[rows], thin_lab) and len(np.unique(thin["index"])) == 2000
    # decimate = 0 never draws from the generator: old recipes reproduce exactly
    cfg = load_config(write_config(tmp_path))
    a, b = np.random.default_rng(0), np.random.default_rng(0)
    assert crop_keep(cfg, a) == 1.0 and a.random() == b.random()
    cfg = load_config(write_config(tmp_path, extra="decimate = 1.0\ndecimate_min = 0.05"))
    keeps = [crop_keep(cfg, rng) for _ in range(200)]
    assert 0.05 <= min(keeps) < 0.1 and max(keeps) <= 1.0
    with pytest.raises(OptionError, match="decimate"):
        load_config(write_config(tmp_path, extra="decimate = 2.0"))


def test_density_thinning_reaches_sparse_surveys_on_small_files(tmp_path):
    """The fraction draw keeps crop_points of a file smaller than crop_points / f, so a small dense tile was never
    thinned below crop_points of its points; the density draw (D, docs/model-selection.md) thins it whole."""
    from fgcloud.training.data import THIN_FLOOR, crop_indices

    cloud = load_labelled(str(SAMPLE), DEFAULT_CLASS_MAP)  # a real 60,653-point IGN tile
    density, n = cloud.stats["density"], len(cloud.block)
    assert density > 5
    rng = np.random.default_rng(0)
    keep = 0.3 / density  # a 0.3 pt/m2 survey
    fraction = crop_indices(cloud, 8192, rng, keep)
    whole = crop_indices(cloud, 8192, rng, keep, whole=True)
    assert len(fraction) == 8192  # 8192 / keep > n: the old draw keeps 8192 points, 14% of the file
    assert len(whole) == max(THIN_FLOOR, round(keep * n)) < 0.05 * n
    assert len(np.unique(cloud.block["index"][whole])) == len(whole)
    assert len(crop_indices(cloud, 8192, rng, 1e-6, whole=True)) == THIN_FLOOR  # never an empty crop
    assert len(crop_indices(cloud, 8192, rng, 1.0, whole=True)) == 8192  # unthinned crops as before
    cfg = load_config(write_config(tmp_path, extra="decimate = 1.0\ndecimate_density_min = 0.1"))
    keeps = np.array([crop_keep(cfg, rng, density) for _ in range(400)])
    assert keeps.max() <= 1.0 and keeps.min() >= 0.1 / density * 0.999
    assert (keeps * density < 0.5).mean() > 0.15  # log-uniform in [0.1, 40]: 27% below 0.5 pt/m2
    assert 0.02 < (keeps == 1.0).mean() < 0.2  # densities drawn above the file's (~27 pt/m2) keep it whole
    assert crop_keep(cfg, rng, None) == 1.0  # a file without a density is not thinned
    for bad in ("decimate_density_min = 50.0", "decimate_density_min = -1.0",
                "decimate_density_min = 0.1\ndecimate_density_max = 20000.0"):
        with pytest.raises(OptionError, match="decimate_density"):
            load_config(write_config(tmp_path, extra=bad))
    # the training loop reads the file's density: a short run with the density draw on every crop
    cfg_path = write_config(tmp_path, epochs=1, extra="decimate = 1.0\ndecimate_density_min = 0.1")
    result = runner.invoke(app, ["train", "--config", str(cfg_path)])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "run" / "final.pt").exists()


def test_fine_tune_to_other_class_count(tmp_path):
    from fgcloud.models.weights import save_checkpoint

    src = create_model("fgnet-v0-small", num_classes=5)
    save_checkpoint(tmp_path / "w.pt", src, DEFAULT_CLASS_MAP, {})
    dst = create_model("fgnet-v0-small", num_classes=3)
    load_checkpoint(tmp_path / "w.pt", dst, strict_head=False)
    assert torch.equal(dst.stem[0].weight, src.stem[0].weight)
    with pytest.raises(InputError, match="do not fit this model"):
        load_checkpoint(tmp_path / "w.pt", dst, strict_head=True)
    with pytest.raises(InputError, match="not a readable fgcloud weights file"):
        (tmp_path / "junk.pt").write_bytes(b"junk")
        load_model(tmp_path / "junk.pt")


def test_bad_config(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[data]\ntrain = []\n")
    with pytest.raises(OptionError, match="no files"):
        load_config(bad)
    bad.write_text("[data]\ntrain=['x']\n[train]\nbogus = 1\n")
    with pytest.raises(OptionError, match=r"\[train\] bogus: unknown key"):
        load_config(bad)
    res = runner.invoke(app, ["train", "--config", str(tmp_path / "none.toml")])
    assert res.exit_code == 2


def test_ambiguous_ground_is_ignored_only_where_low_vegetation_is_not_labelled():
    """au/house (LAStools classes 1/2/5/6: no low vegetation) loses its ground labels above 0.15 m over
    the DTM; an IGN tile, which labels low vegetation (3), keeps every label; off by default."""
    house = str(shared("als/au/house.laz"))
    plain = load_labelled(house, DEFAULT_CLASS_MAP, feature_set="v3")
    cut = load_labelled(house, DEFAULT_CLASS_MAP, feature_set="v3", ambiguous_ground_hag=0.15)
    ground = DEFAULT_CLASS_MAP.names.index("ground")
    was = plain.labels == ground
    high = was & (plain.hag > 0.15)
    assert plain.ignored_ground == 0 and high.sum() > 1000  # 36% of its ground is 0.15-0.5 m up
    assert cut.ignored_ground == high.sum()
    assert (cut.labels[high] == -1).all() and (cut.labels[~high] == plain.labels[~high]).all()
    # a feature set without the DTM still gets the cut (the DTM is computed for it) and no hag
    v2 = load_labelled(house, DEFAULT_CLASS_MAP, feature_set="v2", ambiguous_ground_hag=0.15)
    assert v2.hag is None and v2.ignored_ground == cut.ignored_ground
    ign = str(shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz"))
    a = load_labelled(ign, DEFAULT_CLASS_MAP, source="ign", feature_set="v3")
    b = load_labelled(ign, DEFAULT_CLASS_MAP, source="ign", feature_set="v3", ambiguous_ground_hag=0.15)
    assert b.ignored_ground == 0 and (a.labels == b.labels).all()
    # an AHN source has no low vegetation class by its codes
    ahn = str(shared("als/nl/geo1101/Delft_manually_classified.las"))
    assert load_labelled(ahn, DEFAULT_CLASS_MAP, source="ahn", feature_set="v3",
                         ambiguous_ground_hag=0.15).ignored_ground > 0


def test_ahn_trees_are_read_from_its_unclassified_points_only_when_asked():
    """AHN puts trees in class 1 with everything else: with unlabelled_vegetation_hag, the class-1 points of
    Delft at least 2 m above the DTM in pulses of several returns train as vegetation; single returns, low
    points and every other label stay as they were; an ASPRS source (which labels its trees) is unchanged."""
    ahn = str(shared("als/nl/geo1101/Delft_manually_classified.las"))
    plain = load_labelled(ahn, DEFAULT_CLASS_MAP, source="ahn", feature_set="v3")
    trees = load_labelled(ahn, DEFAULT_CLASS_MAP, source="ahn", feature_set="v3", unlabelled_vegetation_hag=2.0)
    import laspy

    las = laspy.read(ahn)
    code, nr = np.asarray(las.classification), np.asarray(las.number_of_returns)
    want = (code == 1) & (plain.hag >= 2.0) & (nr > 1)
    vegetation = DEFAULT_CLASS_MAP.names.index("vegetation")
    assert plain.read_vegetation == 0 and not (plain.labels == vegetation).any()
    assert trees.read_vegetation == want.sum() > 20_000  # 25,612 class-1 points of Delft are 2 m up, 99% multi-return
    assert (trees.labels[want] == vegetation).all() and (trees.labels[~want] == plain.labels[~want]).all()
    assert ((code == 1) & ~want & (trees.labels != -1)).sum() == 0  # single returns and low points: still ignored
    house = str(shared("als/au/house.laz"))
    a = load_labelled(house, DEFAULT_CLASS_MAP, feature_set="v3")
    b = load_labelled(house, DEFAULT_CLASS_MAP, feature_set="v3", unlabelled_vegetation_hag=2.0)
    assert b.read_vegetation == 0 and (a.labels == b.labels).all()


@pytest.mark.parametrize("key", ["ambiguous_ground_hag", "unlabelled_vegetation_hag"])
@pytest.mark.parametrize("value", ["-1", "true", '"0.2"', "1e9"])
def test_label_heights_are_checked(tmp_path, key, value):
    cfg = write_config(tmp_path, extra=f"{key} = {value}\n")
    with pytest.raises(OptionError, match=key):
        load_config(cfg)


def test_ambiguous_ground_needs_a_ground_class():
    """A class map without "ground": nothing to cut, and nothing reported as cut."""
    from fgcloud.classes import ClassMap

    house = str(shared("als/au/house.laz"))
    cmap = ClassMap.from_dict({"names": ["vegetation", "building"], "codes": {3: 0, 4: 0, 5: 0, 6: 1},
                               "write_codes": [5, 6]})
    plain = load_labelled(house, cmap, feature_set="v3")
    cut = load_labelled(house, cmap, feature_set="v3", ambiguous_ground_hag=0.15)
    assert cut.ignored_ground == 0 and (cut.labels == plain.labels).all()


def test_init_from_weights_of_another_feature_set_is_refused(tmp_path):
    """fgnet-v0-multi reads feature set v3; a config whose model reads v2 (the default) would fine-tune it on
    inputs of another meaning with matching shapes: a one-line error, nothing written."""
    cfg = write_config(tmp_path)
    res = runner.invoke(app, ["train", "--config", str(cfg), "--init", "fgnet-v0-multi"])
    assert res.exit_code == 2, res.output
    assert "feature set v3" in res.output and 'feature_set = "v3"' in res.output
    assert not (tmp_path / "run").exists()


def test_evaluate_cli_json(tmp_path):
    from fgcloud.models.weights import save_checkpoint

    torch.manual_seed(0)
    save_checkpoint(tmp_path / "w.pt", create_model("fgnet-v0-small"), DEFAULT_CLASS_MAP, {})
    res = runner.invoke(app, ["evaluate", str(SAMPLE), "-w", str(tmp_path / "w.pt"), "--device", "cpu", "--json",
                              "--plot", str(tmp_path / "cm.png")])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert {"oa", "miou", "per_class", "confusion"} <= set(doc)
    assert sum(map(sum, doc["confusion"])) == doc["points"] > 50_000
    assert (tmp_path / "cm.png").stat().st_size > 1000


def test_file_weights_draw_a_file_that_much_more_often(tmp_path):
    """``{path = ..., weight = 4}``: that file's crops come 4x as often, also with class-first centres."""
    from fgcloud.training.trainer import CropSampler

    second = tmp_path / "copy.laz"
    second.write_bytes(SAMPLE.read_bytes())
    cfg_path = tmp_path / "w.toml"
    cfg_path.write_text(f"""
[data]
train = [{{ path = "{SAMPLE}", weight = 4 }}, "{second}"]
val = ["{SAMPLE}"]
allow_overlap = true
[train]
centres = "class"
""")
    cfg = load_config(cfg_path)
    assert cfg.weights == {str(SAMPLE): 4.0}
    cloud = load_labelled(str(SAMPLE), DEFAULT_CLASS_MAP)
    clouds = [cloud, cloud]  # the same real file twice: any difference in draws is the weight
    factors = [cfg.weights.get(p, 1.0) for p in cfg.train]
    rng = np.random.default_rng(0)
    for centres in ("class", "point"):
        sampler = CropSampler(clouds, cfg.__class__(**{**cfg.to_dict(), "centres": centres}), 5, factors)
        first = sum(sampler.draw(rng)[0] == 0 for _ in range(4000)) / 4000
        assert 0.77 < first < 0.83, (centres, first)  # 4 / (4 + 1) = 0.8
    bad = tmp_path / "bad.toml"
    for w in ("0", "-1", "true", '"4"'):
        bad.write_text(f'[data]\ntrain = [{{ path = "{SAMPLE}", weight = {w} }}]\n')
        with pytest.raises(OptionError, match="weight must be"):
            load_config(bad)
    bad.write_text(f'[data]\ntrain = ["{SAMPLE}"]\nval = [{{ path = "{SAMPLE}", weight = 2 }}]\nallow_overlap = true\n')
    with pytest.raises(OptionError, match="weight must be"):
        load_config(bad)


def test_a_custom_class_map_trains_on_its_own_codes():
    """A [classes] table's codes are what training reads from asprs files. They used to be rebuilt from the
    fixed ASPRS names: "Tree" and "Roof" got no labels at all, "Ground" neither (a name's case)."""
    import laspy

    from fgcloud.classes import ClassMap

    house = str(shared("als/au/house.laz"))  # LAStools classes 1, 2, 5, 6
    cmap = ClassMap.from_dict({"names": ["Ground", "Tree", "Roof"], "codes": {2: 0, 5: 1, 6: 2},
                               "write_codes": [2, 5, 6]})
    labels = load_labelled(house, cmap, feature_set="v3").labels
    codes = np.asarray(laspy.read(house).classification)
    for code, cls in cmap.codes.items():
        assert ((labels == cls) == (codes == code)).all() and (codes == code).sum() > 1000
    assert (labels[codes == 1] == -1).all()
    # a survey source's codes are read as the ASPRS codes they stand for, through the map's own codes
    ign = load_labelled(house, cmap, source="ign", feature_set="v3").labels
    assert (ign == labels).all()
    assert cmap.for_source("ign").codes == {2: 0, 5: 1, 6: 2, 67: 2}  # IGN's 67 is a building
    assert cmap.for_source("ahn").codes == {2: 0, 6: 2}  # AHN's 1 holds vegetation: never read
    with pytest.raises(OptionError, match="none of them is one of the model's classes"):
        ClassMap.from_dict({"names": ["Tree"], "codes": {5: 0}, "write_codes": [5]}).for_source("ahn")
    with pytest.raises(ValueError, match="must differ"):
        ClassMap.from_dict({"names": ["Ground", "ground"], "codes": {2: 0}, "write_codes": [2, 2]})


def test_a_source_that_labels_none_of_the_classes_stops_the_config(tmp_path):
    """A validation file whose source labels none of the classes used to fail at the first validation, after
    hours of training; now the config is refused when it is read."""
    house = shared("als/au/house.laz")
    cfg = write_config(tmp_path, extra="")
    text = cfg.read_text().replace(f'val = ["{SAMPLE}"]', f'val = [{{ path = "{house}", source = "ahn" }}]')
    cfg.write_text(text + '[classes]\nnames = ["Tree"]\nwrite_codes = [5]\ncodes = { "5" = 0 }\n')
    with pytest.raises(OptionError, match="house.laz: class source 'ahn'.*none of them"):
        load_config(cfg)
    res = runner.invoke(app, ["train", "--config", str(cfg)])
    assert res.exit_code == 2 and not (tmp_path / "run").exists()


def test_an_empty_init_is_an_error_not_a_run_from_scratch(tmp_path):
    cfg = write_config(tmp_path)
    res = runner.invoke(app, ["train", "--config", str(cfg), "--init", ""])
    assert res.exit_code == 2 and "--init is empty" in res.output and not (tmp_path / "run").exists()
