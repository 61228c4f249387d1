"""A training config is checked whole when it is read: model fields and numbers out of range are one-line
errors naming the file, the field and the value, exit 2, never a traceback at model build (issue 32, item 15)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.errors import OptionError
from fgcloud.training.trainer import load_config
from tests.conftest import SAMPLE

runner = CliRunner()


def config(tmp_path, model: str = "", train: str = ""):
    path = tmp_path / "c.toml"
    name = "" if model.startswith("name =") else 'name = "fgnet-v0-small"'
    path.write_text(f'[data]\ntrain = ["{SAMPLE}"]\n[model]\n{name}\n{model}\n'
                    f'[train]\nepochs = 1\nsteps_per_epoch = 1\ncrop_points = 2048\nout_dir = "run"\n{train}\n')
    return path


@pytest.mark.parametrize("model, words", [
    ('feature_set = "v9"', ["[model]", "feature_set", "v9", "v2"]),
    ('name = "fgnet-v9"', ["[model]", "fgnet-v9", "fgnet-v0"]),
    ("stages = 0", ["[model]", "stages", "0", "2..8"]),
    ("dims = [0, 1]", ["[model]", "dims"]),
    ("bogus = 1", ["[model]", "bogus"]),
])
def test_bad_model_fields_are_one_line_errors(tmp_path, model, words):
    path = config(tmp_path, model=model)
    with pytest.raises(OptionError) as err:
        load_config(path)
    for word in [str(path), *words]:
        assert word in str(err.value), str(err.value)
    res = runner.invoke(app, ["train", "--config", str(path)])
    assert res.exit_code == 2, (res.output, res.exception)
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.output
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("train, field", [("epochs = 0", "epochs"), ("lr = 1e308", "lr"), ("lr = -1", "lr"),
                                          ("crop_points = 1e12", "crop_points"), ("jitter = nan", "jitter"),
                                          ('steps_per_epoch = "many"', "steps_per_epoch"),
                                          ("batch_crops = 0", "batch_crops"), ("seed = -1", "seed")])
def test_train_numbers_out_of_range(tmp_path, train, field):
    path = config(tmp_path, train=train)
    text = path.read_text()
    if field in ("epochs", "steps_per_epoch", "crop_points"):  # replace the default line, not a duplicate key
        lines = [line for line in text.splitlines() if not line.startswith(f"{field} =")] + [train]
        path.write_text("\n".join(lines) + "\n")
    with pytest.raises(OptionError, match=rf"{path}: \[train\] {field} = .*valid|{path}: \[train\] {field} .*number"):
        load_config(path)


def test_the_shipped_configs_still_load():
    from tests.conftest import REPO

    for path in sorted((REPO / "configs").glob("*.toml")):
        try:
            load_config(path)
        except OptionError as exc:  # data files absent on this machine are not what this test checks
            assert "[model]" not in str(exc) and "[train]" not in str(exc), (path, exc)
