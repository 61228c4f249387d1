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


def write(tmp_path, data: str = "", model: str = "", train: str = "", top: str = "", tail: str = ""):
    """A small valid config with a line added to one of its tables (``top``: before the first table;
    ``tail``: a table of its own at the end)."""
    path = tmp_path / "bad.toml"
    path.write_text(f'{top}[data]\ntrain = ["{SAMPLE}"]\n{data}\n[model]\nname = "fgnet-v0-small"\n{model}\n'
                    f'[train]\nepochs = 1\nsteps_per_epoch = 1\nout_dir = "run"\n{train}\n{tail}')
    return path


@pytest.mark.parametrize("where, line, words", [
    # an unknown table or key, anywhere: named, with the nearest valid one (they used to be ignored silently)
    ("tail", "[trian]\nepochs = 3", ["[trian]", "did you mean '[train]'"]),
    ("train", "epochz = 3", ["[train] epochz", "did you mean 'epochs'"]),
    ("data", "vall = []", ["[data] vall", "did you mean 'val'"]),
    ("tail", "[classes]\nnmes = []", ["[classes] nmes", "names"]),
    ("top", "epochs = 3", ["epochs", "[train]"]),
    # a wrong type: named with what is needed (these were tracebacks, or ran with a wrong value)
    ("train", "scale = 3", ["[train] scale = 3", "list of 2 numbers"]),
    ("train", "file_sampling = 5", ["[train] file_sampling = 5", "string"]),
    ("train", 'label_fraction = "half"', ["[train] label_fraction", "number"]),
    ("train", 'rotation = "xyz"', ["[train] rotation", "z, all"]),
    ("train", "ground = 3", ["[train] ground = 3", "table"]),
    ("model", "dims = 5", ["[model] dims = 5", "list"]),
    ("model", "use_pfm = 1", ["[model] use_pfm = 1", "boolean"]),
    ("data", 'val = "a.laz"', ["[data] val", "list of paths"]),
    ("data", "allow_overlap = 1", ["[data] allow_overlap", "true or false"]),
])
def test_unknown_keys_and_wrong_types_are_one_line_errors(tmp_path, where, line, words):
    path = write(tmp_path, **{where: line + "\n"})
    with pytest.raises(OptionError) as err:
        load_config(path)
    for word in [str(path), *words]:
        assert word in str(err.value), str(err.value)
    res = runner.invoke(app, ["train", "--config", str(path)])
    assert res.exit_code == 2, (res.output, res.exception)
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.output, res.output
    assert not (tmp_path / "run").exists()


def test_a_bad_config_is_one_line_from_the_real_command(tmp_path):
    """The installed entry point, in its own process: main()'s error mapping, not CliRunner's."""
    import subprocess
    import sys

    path = write(tmp_path, train='feature_set = "v9"\n')  # a [model] field put in [train]
    res = subprocess.run([sys.executable, "-m", "fgcloud", "train", "--config", str(path)], capture_output=True,
                         text=True, cwd=tmp_path, timeout=300)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"fgcloud train: error: {path}: [train] feature_set: unknown key"), lines
    assert not (tmp_path / "run").exists()


def test_the_shipped_configs_still_load():
    from tests.conftest import REPO

    for path in sorted((REPO / "configs").glob("*.toml")) + sorted((REPO / "experiments" / "configs").glob("*.toml")):
        try:
            load_config(path)
        except OptionError as exc:  # data files absent on this machine are not what this test checks
            assert "[model]" not in str(exc) and "[train]" not in str(exc), (path, exc)
