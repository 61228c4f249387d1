"""The streaming segment engine: every point kept in order with its attributes, deterministic,
tile-size agreement, options, and no partial output."""

from __future__ import annotations

import json

import laspy
import numpy as np
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.inference.segment import SegmentRun, run_segment
from fgcloud.io import open_cloud
from tests.conftest import SAMPLE, shared

runner = CliRunner()


def segment(tmp_path, weights, name="o.laz", src=SAMPLE, **kw):
    out = tmp_path / name
    run = SegmentRun(weights=str(weights), device="cpu", force=True, **kw)
    rep = run_segment([open_cloud(src)], str(out), run)
    return rep, laspy.read(out)


def test_points_order_and_attributes_kept(tmp_path, tiny_weights):
    rep, las = segment(tmp_path, tiny_weights, tile_points=20_011)
    src = laspy.read(SAMPLE)
    assert len(las.points) == len(src.points) == rep.points
    a, b = las.points.array, src.points.array
    for name in a.dtype.names:
        if name not in ("raw_classification", "classification"):
            assert np.array_equal(a[name], b[name]), name
    assert las.header.parse_crs() == src.header.parse_crs()
    assert set(np.unique(las.classification)) <= {2, 3, 4, 5, 6, 9, 17}
    assert rep.tiles >= 3 and set(rep.timings) >= {"read", "prepare", "network", "write", "total"}


def test_deterministic_byte_identical(tmp_path, tiny_weights):
    segment(tmp_path, tiny_weights, "a.laz", tile_points=30_000)
    segment(tmp_path, tiny_weights, "b.laz", tile_points=30_000, workers=0)
    assert (tmp_path / "a.laz").read_bytes() == (tmp_path / "b.laz").read_bytes()


def test_batched_tiles_give_the_labels_of_tile_by_tile(tmp_path, tiny_weights):
    """The GPU path's multi-tile batching (``--batch-points``), exercised on the CPU."""
    rep_a, a = segment(tmp_path, tiny_weights, "a.laz", tile_points=15_000, batch_points=0, probabilities=True)
    rep_b, b = segment(tmp_path, tiny_weights, "b.laz", tile_points=15_000, batch_points=10**7, probabilities=True)
    assert rep_a.tiles >= 4
    assert np.array_equal(np.asarray(a.classification), np.asarray(b.classification))
    pa = np.stack([np.asarray(a[n]) for n in a.point_format.extra_dimension_names if n.startswith("prob")], 1)
    pb = np.stack([np.asarray(b[n]) for n in b.point_format.extra_dimension_names if n.startswith("prob")], 1)
    assert pa.shape[1] >= 2
    np.testing.assert_allclose(pa, pb, atol=2e-3)  # float16 columns; the forward passes differ in rounding only


def test_compiled_first_layer_gives_the_labels_of_eager(tmp_path, tiny_weights):
    """``--compile on`` (torch.compile of the level-0 FG-Conv) vs ``off``: the same points labelled."""
    _, a = segment(tmp_path, tiny_weights, "a.laz", compile="off", write="extra-dim", probabilities=True)
    rep, b = segment(tmp_path, tiny_weights, "b.laz", compile="on", write="extra-dim", probabilities=True)
    assert "compile" in rep.timings
    assert (np.asarray(a["pred_class"]) == np.asarray(b["pred_class"])).mean() > 0.999
    np.testing.assert_allclose(np.asarray(a["confidence"]), np.asarray(b["confidence"]), atol=2e-3)


def test_two_tile_sizes_agree(tmp_path, tiny_weights):
    _, a = segment(tmp_path, tiny_weights, "a.laz", tile_points=20_000, write="extra-dim")
    _, b = segment(tmp_path, tiny_weights, "b.laz", tile_points=70_000, write="extra-dim")
    agree = (np.asarray(a["pred_class"]) == np.asarray(b["pred_class"])).mean()
    # a random network is far more sensitive than a trained one; the trained model's figure is in docs
    assert agree > 0.6


def test_write_modes_and_options(tmp_path, tiny_weights):
    src = laspy.read(SAMPLE)
    _, ext = segment(tmp_path, tiny_weights, "e.laz", write="extra-dim", probabilities=True)
    assert np.array_equal(ext.classification, src.classification)
    names = list(ext.point_format.extra_dimension_names)
    assert names[:2] == ["pred_class", "confidence"] and "prob_ground" in names
    probs = np.stack([np.asarray(ext[f"prob_{n}"]) for n in ("ground", "vegetation", "building", "water", "bridge")])
    assert np.allclose(probs.sum(axis=0), 1, atol=0.01)
    _, kept = segment(tmp_path, tiny_weights, "k.laz", keep_classes=(6,))
    six = np.asarray(src.classification) == 6
    assert (np.asarray(kept.classification)[six] == 6).all()
    _, conf = segment(tmp_path, tiny_weights, "c.laz", min_confidence=1.0)
    assert np.array_equal(conf.classification, src.classification)  # nothing is that confident


def test_cli_segment_and_no_partial_output(tmp_path, tiny_weights):
    out, rep = tmp_path / "s.laz", tmp_path / "r.json"
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "-w", str(tiny_weights), "--device", "cpu",
                              "--report", str(rep), "-q"])
    assert res.exit_code == 0, res.output
    report = json.loads(rep.read_text())
    assert set(report["seconds_per_1e5"]) >= {"read", "prepare", "network", "write", "total"}
    bad = tmp_path / "bad.laz"
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(bad), "-w", str(tmp_path / "nope.pt"), "-q"])
    assert res.exit_code == 2 and "nope.pt" in res.stderr and not bad.exists()
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "-w", str(tiny_weights), "-q"])
    assert res.exit_code == 2 and "--force" in res.stderr
    res = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(bad), "-w", str(tiny_weights), "--device", "cuda"])
    import torch

    if not torch.cuda.is_available():
        assert res.exit_code == 2 and "CUDA" in res.stderr and not bad.exists()


def test_feet_file_is_segmented_in_metres(tmp_path, tiny_weights):
    src = shared("als/pdal/autzen_class.las")
    rep, las = segment(tmp_path, tiny_weights, "autzen.las", src=src)
    assert len(las.points) == 110_000 and rep.tiles == 1


def test_autocast_path_and_its_float32_fallback_on_the_cpu(tiny_weights):
    """The CUDA path's reduced-precision logic, run on the CPU with bfloat16 autocast."""
    import torch

    from fgcloud.inference.predict import Predictor, default_autocast
    from fgcloud.models.weights import load_model
    from fgcloud.tiling.tiled import TiledCloud, workdir_for

    assert default_autocast("cuda") == ("cuda", "float16") and default_autocast("cpu") is None
    model, cmap, _ = load_model(tiny_weights)
    with TiledCloud.build([open_cloud(SAMPLE)], workdir_for(None), tile_points=10**7, halo=10.0) as tiled:
        core, halo = tiled.tiles[0].load()
        exact = Predictor(model, cmap)
        low = Predictor(model, cmap, autocast=("cpu", "bfloat16"))
        prepared, n = exact.prepare_tile(core, halo)
        p32, p16 = exact.run(prepared, n), low.run(prepared, n)
    assert (p32.argmax(1) == p16.argmax(1)).mean() > 0.95  # bfloat16 keeps 8 bits of mantissa
    assert low.timings.get("autocast_fallbacks", 0) == 0

    real_forward = model.forward

    def overflowing(batch, **kw):  # what a float16 overflow looks like: inf logits under autocast
        out = real_forward(batch, **kw)
        if torch.is_autocast_enabled("cpu"):
            out["logits"] = out["logits"] * float("inf")
        return out

    model.forward = overflowing
    try:
        again = low.run(prepared, n)
    finally:
        model.forward = real_forward
    assert low.timings["autocast_fallbacks"] == 1
    np.testing.assert_allclose(again, p32, atol=1e-6)  # the float32 re-run, not NaNs


def test_out_of_domain_input_warns_once_and_reports_it(tmp_path):
    """A model trained on 8-40 pt/m2 with intensity, on a decimated 0.3 pt/m2 IGN tile: one warning line."""
    import torch

    from fgcloud.classes import DEFAULT_CLASS_MAP
    from fgcloud.models.fgnet import FGNet, FGNetConfig
    from fgcloud.models.weights import save_checkpoint
    from tests.conftest import shared

    torch.manual_seed(0)
    model = FGNet(FGNetConfig(dims=(8, 16, 16, 32, 32), stem=8, k=8, kernel_points=5, num_classes=5)).eval()
    weights = tmp_path / "domain.pt"
    save_checkpoint(weights, model, DEFAULT_CLASS_MAP, {"inputs": {"domain": {
        "density": [8.0, 40.0], "intensity_present": True, "multi_return": [0.1, 0.4]}}})
    src = shared("als/ign/extra/test_semis_2024_0751_6690_LA93_IGN69.laz")
    res = runner.invoke(app, ["segment", "-q", str(src), "-o", str(tmp_path / "o.laz"), "--weights", str(weights),
                              "--report", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    # a random-init model's labels may also be implausible (the collapse guard's line): only the domain line counts
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and "implausible labels" not in ln]
    assert len(lines) == 1 and "outside the model's training data" in lines[0] and "density" in lines[0]
    assert "multi-return" in lines[0]  # 84% of this forest tile's points are in multi-return pulses
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["domain"]["density"] < 1 and any("outside" in w for w in report["warnings"])
    # inside the domain: no warning
    res = runner.invoke(app, ["segment", "-q", str(SAMPLE), "-o", str(tmp_path / "s.laz"), "--weights", str(weights)])
    assert res.exit_code == 0 and "outside the model's training data" not in res.stderr


def _classes_written(src, tmp_path, weights, runs: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """The classification ``segment`` writes for ``src`` with each run's extra options."""
    out = {}
    for name, extra in runs.items():
        path = tmp_path / f"{name}.laz"
        res = runner.invoke(app, ["segment", str(src), "-o", str(path), "-w", str(weights), "--device", "cpu",
                                  "-q", *extra])
        assert res.exit_code == 0, res.output
        out[name] = np.asarray(laspy.read(path).classification)
    return out


def test_noise_keeps_its_class_by_default(tmp_path, tiny_weights):
    """The network has no noise class: the 7 / 18 that ``fgcloud filter`` (or a producer) wrote survive a
    ``segment`` unless the user says ``--keep-classes none``."""
    las = laspy.read(SAMPLE)
    cls = np.asarray(las.classification).copy()
    noise = np.zeros(len(cls), dtype=bool)
    noise[::97] = True
    cls[noise] = np.where(np.arange(noise.sum()) % 2, 7, 18)
    las.classification = cls
    src = tmp_path / "noisy.laz"
    las.write(src)
    out = _classes_written(src, tmp_path, tiny_weights, {"default": [], "none": ["--keep-classes", "none"]})
    assert np.array_equal(out["default"][noise], cls[noise])
    assert not np.isin(out["none"][noise], (7, 18)).any()  # the network's classes only
    assert np.array_equal(out["default"][~noise], out["none"][~noise])


def test_a_producers_own_codes_keep_their_class_by_default(tmp_path, tiny_weights):
    """IGN's artefacts (65) and other user-definable codes (64-255) mean what the producer says: ``segment``
    leaves them, as it leaves noise, unless a ``--keep-classes`` list leaves them out."""
    src = shared("als/ign/test_semis_2021_0382_6565_LA93_IGN69_cropped.laz")  # 89 points of 65, 7 of 67
    cls = np.asarray(laspy.read(src).classification)
    own = cls >= 64
    assert own.sum() == 96
    out = _classes_written(src, tmp_path, tiny_weights, {"default": [], "noise": ["--keep-classes", "7,18"]})
    assert np.array_equal(out["default"][own], cls[own])
    assert (out["noise"][own] < 64).all()
    assert np.array_equal(out["default"][~own], out["noise"][~own])
