"""configs/paper/*.toml: the splits and class maps agree with the tables, and the SemanticKITTI recipe trains
(one step of a tiny model) on the real scan converted."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import pytest
import tomllib
from typer.testing import CliRunner

from fgcloud.convert import convert
from fgcloud.datasets import table
from fgcloud.models.fgnet import MODELS
from fgcloud.training.trainer import TrainConfig, load_config
from tests.conftest import REPO, shared

PAPER = REPO / "configs" / "paper"
CONFIGS = sorted(PAPER.glob("*.toml"))
SPLITS = {  # config -> (dataset, train patterns, val patterns), as docs/datasets.md states them
    "semantickitti": ("semantickitti", [f"semantickitti/sequences/{s:02d}/*.laz" for s in (0, 1, 2, 3, 4, 5, 6, 7, 9, 10)],
                      ["semantickitti/sequences/08/*.laz"]),
    "s3dis-area5": ("s3dis", [f"s3dis/Area_{a}/*.laz" for a in (1, 2, 3, 4, 6)], ["s3dis/Area_5/*.laz"]),
    "npm3d": ("npm3d", ["npm3d/Lille1_1.laz", "npm3d/Lille2.laz", "npm3d/Paris.laz"], ["npm3d/Lille1_2.laz"]),
    "toronto3d": ("toronto3d", ["toronto3d/L001.laz", "toronto3d/L003.laz", "toronto3d/L004.laz"],
                  ["toronto3d/L002.laz"]),
    "dales": ("dales", ["dales/train/*.laz"], ["dales/test/*.laz"]),
}


def entries(raw, key):
    return [(e["path"], e["source"]) for e in raw["data"][key]]


def test_every_config_is_checked():
    assert {p.stem for p in CONFIGS} == set(SPLITS) | {"semantic3d"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_split_classes_and_options(path):
    raw = tomllib.loads(path.read_text())
    train, val = entries(raw, "train"), entries(raw, "val")
    sources = {s for _, s in train + val}
    assert len(sources) == 1
    (dataset,) = sources
    assert raw["classes"] == table(dataset).class_map()  # the tables are the one place
    assert raw["model"]["name"] in MODELS
    names = {f.name for f in fields(TrainConfig)}
    assert set(raw["train"]) <= names
    assert all(p.startswith("../../data/") for p, _ in train + val)
    assert not {p for p, _ in train} & {p for p, _ in val}
    assert raw["train"]["lr"] == 1e-4 and raw["train"]["rotation"] == "all" and raw["train"]["scale"] == [0.85, 1.15]
    if path.stem in SPLITS:
        expected = SPLITS[path.stem]
        assert dataset == expected[0]
        assert [p.removeprefix("../../data/") for p, _ in train] == expected[1]
        assert [p.removeprefix("../../data/") for p, _ in val] == expected[2]
    else:  # semantic3d: the 15 training scans, two of them for validation
        assert len(train) == 13 and len(val) == 2 and "bildstein_station3" in val[0][0]


@pytest.mark.parametrize("name", ["npm3d", "toronto3d", "semantic3d"])
def test_configs_without_globs_load(name):
    cfg = load_config(PAPER / f"{name}.toml")
    assert all(cfg.source(p) == table(cfg.source(cfg.train[0])).name for p in cfg.train + cfg.val)
    assert cfg.class_map == table(cfg.source(cfg.train[0])).class_map() and cfg.batch_crops == 8


def toml(d: dict) -> str:
    """Enough TOML for these configs: tables of scalars, lists and inline tables."""

    def value(v):
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{json.dumps(str(k))} = {value(x)}" for k, x in v.items()) + " }"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, bool):
            return "true" if v else "false"
        return json.dumps(v)

    return "".join(f"[{section}]\n" + "".join(f"{json.dumps(k)} = {value(v)}\n" for k, v in body.items()) + "\n"
                   for section, body in d.items())


def test_semantickitti_recipe_trains_one_step_on_the_converted_scan(tmp_path):
    from fgcloud.cli.main import app
    from fgcloud.models.weights import load_model

    report = convert("semantickitti", [shared("io/kitti")], tmp_path / "data" / "semantickitti")
    (scan,) = [Path(f["output"]) for f in report.files]
    raw = tomllib.loads((PAPER / "semantickitti.toml").read_text())
    raw["data"] = {"train": [{"path": str(scan), "source": "semantickitti"}],
                   "val": [{"path": str(scan), "source": "semantickitti"}], "allow_overlap": True}
    raw["model"] = {"name": "fgnet-v0-small"}
    raw["train"].update(epochs=1, steps_per_epoch=1, crop_points=64, batch_crops=1, val_every=1, threads=1,
                        out_dir=str(tmp_path / "run"))
    config = tmp_path / "semantickitti-smoke.toml"
    config.write_text(toml(raw))
    res = CliRunner().invoke(app, ["train", "--config", str(config), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    model, cmap, state = load_model(tmp_path / "run" / "final.pt")
    assert cmap.names == tuple(c.name for c in table("semantickitti").scored)
    assert cmap.codes == {c.code: k for k, c in enumerate(table("semantickitti").scored)}
    (epoch,) = state["history"]
    assert epoch["skipped_steps"] == 0 and "val_miou" in epoch
    assert state["train_config"]["lr"] == 1e-4 and state["train_config"]["rotation"] == "all"
