"""Bridge copy-paste (``training.paste``): real decks of ../shared/data pasted into a real tile's crop."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from fgcloud.classes import ClassMap
from fgcloud.cli.main import app
from fgcloud.training.data import crop_indices
from fgcloud.training.paste import MIN_DECK, PASTED_INDEX, find_patches, paste
from fgcloud.training.trainer import load_config, load_labelled
from tests.conftest import REPO, SAMPLE, shared

runner = CliRunner()
RECIPE = REPO / "configs" / "multi-country.toml"


def loaded(path, source):
    cfg = load_config(RECIPE)
    cmap = ClassMap.from_dict(cfg.class_map)
    return load_labelled(str(path), cmap, source=source, feature_set="v3", ground=cfg.ground), cmap


def test_a_real_deck_is_pasted_with_its_surroundings_on_the_crops_dtm():
    bridge_file = shared("als/ign/test_semis_2023_0292_6833_LA93_IGN69.laz")  # 267 IGN bridge (17) points
    deck_cloud, cmap = loaded(bridge_file, "ign")
    target, _ = loaded(SAMPLE, "ign")  # a real 60,653-point IGN tile, no bridge
    bridge = cmap.names.index("bridge")
    patches = find_patches([target, deck_cloud], bridge)
    assert patches and {p.file for p in patches} == {1}  # decks only where bridges are labelled
    assert all(p.deck_points >= MIN_DECK and (p.labels == bridge).sum() == p.deck_points for p in patches)
    assert sum(p.deck_points for p in patches) <= (deck_cloud.labels == bridge).sum()
    patch = max(patches, key=lambda p: p.deck_points)
    # the patch holds what surrounds the deck too; SMRF's DTM passes over the deck, and the patch keeps that
    assert (patch.labels != bridge).sum() > 0
    assert abs(np.median(patch.hag[patch.labels == bridge])) < 1.0
    assert abs(np.median(patch.block["z"] - patch.hag)) < 1e-6  # z about the patch's DTM

    rng = np.random.default_rng(0)
    sel = crop_indices(target, 8192, rng)
    block, labels, hag = target.block[sel].copy(), target.labels[sel], target.hag[sel]
    density = target.stats["density"]
    out, out_labels, out_hag = paste(block, labels, hag, patch, np.random.default_rng(1), density,
                                     target.intensity_scale)
    pasted = out["index"] >= PASTED_INDEX
    assert (out_labels[pasted] == bridge).sum() >= MIN_DECK // 5
    assert not (out_labels[~pasted] == bridge).any()
    # every crop point kept is untouched, in order; the ones removed lay where the patch now is
    kept = np.isin(block["index"], out["index"][~pasted])
    assert np.array_equal(out[~pasted], block[kept]) and np.array_equal(out_labels[~pasted], labels[kept])
    assert np.array_equal(out_hag[~pasted], hag[kept])
    assert 0 < (~kept).sum() < len(block)
    gone = block[~kept]
    near = np.hypot(gone["x"][:, None] - out["x"][pasted][None, :], gone["y"][:, None] - out["y"][pasted][None, :])
    assert near.min(axis=1).max() <= 2.0 * np.sqrt(2)  # in a footprint cell (2 m at this density) of a pasted point
    # placed on the crop's DTM: a pasted point's z is the crop's DTM where the deck's centre lands plus its z in
    # the patch, and it keeps its height above its own file's DTM (what the DTM gives a real bridge)
    row = out["index"][pasted] - PASTED_INDEX
    assert np.array_equal(out_hag[pasted], patch.hag[row])
    assert np.ptp(out["z"][pasted] - patch.block["z"][row]) < 1e-6
    assert np.array_equal(out_labels[pasted], patch.labels[row])
    ratio = target.intensity_scale / patch.intensity_scale
    assert np.allclose(out["intensity"][pasted], np.clip(np.round(patch.block["intensity"][row] * ratio), 0, 65535))
    # inside the crop's box, thinned to the crop's density at most, unique ids, intensities rescaled
    assert out["x"][pasted].min() >= block["x"].min() and out["x"][pasted].max() <= block["x"].max()
    assert pasted.sum() <= len(patch.block) and len(np.unique(row)) == len(row)
    assert len(np.unique(out["index"])) == len(out)


def test_training_with_bridge_paste_runs_on_real_decks(tmp_path):
    bridge_file = shared("als/ign/test_semis_2023_0292_6833_LA93_IGN69.laz")
    cfg = tmp_path / "paste.toml"
    cfg.write_text(f"""
[data]
train = [{{ path = "{SAMPLE}", source = "ign" }}, {{ path = "{bridge_file}", source = "ign" }}]
[model]
name = "fgnet-v0-small"
feature_set = "v3"
[train]
epochs = 1
steps_per_epoch = 3
crop_points = 2048
bridge_paste = 1.0
out_dir = "run"
""")
    result = runner.invoke(app, ["train", "--config", str(cfg)])
    assert result.exit_code == 0, result.output
    assert "bridge_paste 1: " in result.output and " decks (" in result.output
    assert (tmp_path / "run" / "final.pt").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text(cfg.read_text().replace("bridge_paste = 1.0", "bridge_paste = 1.5"))
    result = runner.invoke(app, ["train", "--config", str(bad)])
    assert result.exit_code != 0 and "bridge_paste" in result.output
