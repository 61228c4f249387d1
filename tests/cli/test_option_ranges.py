"""Every numeric option is range-checked when it is parsed, on the command line and in a pipeline
TOML alike; pipeline TOML of the wrong shape is a one-line error (issue 32, items 15, 16, 21)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.limits import RANGES, Range, check_value
from tests.conftest import FIXTURES

runner = CliRunner()
SRC = FIXTURES / "warsaw_small.las"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def shown(text: str) -> str:
    """A value as the error line shows it: as typed for integers and text, ``:g`` for floats."""
    try:
        return str(int(text))
    except ValueError:
        return f"{float(text):g}"


def one_line_error(res, *words):
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("args, option", [
    (["filter", "--radius", "1e308"], "--radius"),
    (["filter", "--sigma", "1e308"], "--sigma"),
    (["filter", "--k", "1000000000"], "--k"),
    (["sample", "--ratio", "0.5", "--radius", "1e308"], "--radius"),
    (["sample", "--method", "voxel", "--voxel-size", "1e308"], "--voxel-size"),
    (["sample", "--ratio", "0.5", "--seed", "-1"], "--seed"),
    (["ground", "--window", "1e12"], "--window"),
    (["ground", "--threshold", "nan"], "--threshold"),
    (["segment", "--halo", "1e308"], "--halo"),
    (["segment", "--prefetch", "-3"], "--prefetch"),
    (["filter", "--tile-points", "0"], "--tile-points"),
])
def test_command_line_values_out_of_range(tmp_path, args, option):
    command, *opts = args
    res = invoke(command, SRC, "-o", tmp_path / "o.las", *opts)
    line = one_line_error(res, option, shown(opts[-1]), "valid:")
    assert not (tmp_path / "o.las").exists(), line


@pytest.mark.parametrize("args, option", [
    (["filter", "--radius", "1e308"], "--radius"),
    (["segment", "--halo", "1e308"], "--halo"),
])
def test_stage_values_out_of_range(tmp_path, args, option):
    res = invoke("run", SRC, "-o", tmp_path / "o.las", *args)
    one_line_error(res, option, shown(args[-1]))


@pytest.mark.parametrize("args, option", [
    (["benchmark", "--stage", "read", "--input", SRC, "--points", "1000", "--points", "-5"], "--points"),
    (["benchmark", "--stage", "read", "--input", SRC, "--threads", "-3"], "--threads"),
    (["benchmark", "--stage", "read", "--input", SRC, "--jobs", "-3"], "--jobs"),
    (["segment", SRC, "-o", "-", "--jobs", "2000"], "--jobs"),
    (["benchmark", "--stage", "read", "--input", SRC, "--repeat", "0"], "--repeat"),
    (["evaluate", SRC, "--tile-points", "0"], "--tile-points"),
    (["preview", SRC, "-o", "p.png", "--size", "5"], "--size"),
    (["raster", SRC, "-o", "p.tif", "--resolution", "1e308"], "--resolution"),
    (["raster", SRC, "-o", "p.tif", "--kind", "dtm", "--window", "1e12"], "--window"),
    (["translate", SRC, "-o", "p.las", "--retries", "1000"], "--retries"),
])
def test_other_commands_values_out_of_range(tmp_path, monkeypatch, args, option):
    monkeypatch.chdir(tmp_path)
    one_line_error(invoke(*args), option, shown(args[-1]), "valid:")
    assert not any(tmp_path.iterdir())


def test_run_options_out_of_range(tmp_path):
    res = invoke("run", SRC, "-o", tmp_path / "o.las", "--tile-points", "-5", "filter")
    one_line_error(res, "--tile-points", "-5")


def test_toml_values_out_of_range(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('[[stage]]\nname = "filter"\nradius = 1e308\n')
    one_line_error(invoke("run", "--pipeline", toml, SRC, "-o", tmp_path / "o.las"), "--radius", "1e+308", "valid:")
    toml.write_text('[[stage]]\nname = "ground"\nwindow = 1e12\n')
    one_line_error(invoke("run", "--pipeline", toml, SRC, "-o", tmp_path / "o.las"), "--window")


@pytest.mark.parametrize("body", ['stage = "filter"\n', "stage = [1, 2]\n", 'stage = ["filter"]\n',
                                  "stage = 3\n", '[stage]\nname = "filter"\n'])
def test_pipeline_toml_of_the_wrong_shape(tmp_path, body):
    toml = tmp_path / "p.toml"
    toml.write_text(body)
    one_line_error(invoke("run", "--pipeline", toml, SRC, "-o", tmp_path / "o.las"), str(toml),
                   '[[stage]]', 'name = "filter"')


def test_preview_in_a_pipeline_stage_is_an_error(tmp_path, tiny_weights):
    toml = tmp_path / "p.toml"
    toml.write_text(f'[[stage]]\nname = "segment"\nweights = "{tiny_weights}"\npreview = "{tmp_path / "p.png"}"\n')
    one_line_error(invoke("run", "--pipeline", toml, SRC, "-o", tmp_path / "o.las"), "--preview", "fgcloud preview")
    res = invoke("run", SRC, "-o", tmp_path / "o.las", "segment", "--weights", tiny_weights, "--preview",
                 tmp_path / "p.png")
    one_line_error(res, "--preview")
    assert not (tmp_path / "o.las").exists() and not (tmp_path / "p.png").exists()


def test_every_range_message_names_option_value_and_range():
    with pytest.raises(Exception, match=r"--radius 1e\+308: out of range; valid: > 0 and <= 1000 metres"):
        check_value("--radius", 1e308, RANGES["filter"]["radius"])
    check_value("--radius", "auto", RANGES["filter"]["radius"])  # not a number: its parser's business
    assert Range(0, 1).holds(1) and not Range(0, 1, open_lo=True).holds(0) and not Range(0, 1).holds(float("nan"))


def test_defaults_are_inside_their_ranges():
    """Each command's own defaults pass its ranges (a range that refused a default would break every run)."""
    import typer

    commands = typer.main.get_command(app).commands
    from dataclasses import fields

    from fgcloud.training.trainer import TrainConfig

    for command, ranges in RANGES.items():
        if command == "run":
            continue
        if command == "train":  # a training config's [train] table: TrainConfig's defaults
            params = {f.name: f.default for f in fields(TrainConfig)}
        else:
            params = {p.name: p.default for p in commands[command].params}
        for name, valid in ranges.items():
            assert name in params, (command, name)
            check_value(name, params[name], valid)


def test_every_numeric_option_of_every_command_has_a_range():
    """A new numeric option without a range here is unchecked: this test names it."""
    import typer

    # train's --label-fraction and --epochs are checked with the config they override (training.load_config)
    elsewhere = {("train", "label_fraction"), ("train", "epochs")}
    # the network's --jobs is checked where it becomes the thread count (cli.main.network_threads), against
    # limits.JOBS; filter's hidden -m becomes --sigma before the ranges are checked
    elsewhere |= {("segment", "jobs"), ("benchmark", "jobs"), ("filter", "sigma_m")}
    commands = typer.main.get_command(app).commands
    unchecked = []
    for command, cmd in commands.items():
        for param in cmd.params:
            kind = getattr(param, "type_descriptor", None)
            annotation = repr(getattr(kind, "validation_annotation", None))
            if ("int" in annotation or "float" in annotation) and (command, param.name) not in elsewhere:
                if param.name not in RANGES.get(command, {}):
                    unchecked.append(f"{command} {param.name}")
    assert not unchecked, unchecked


@pytest.mark.parametrize("value, words", [
    ("[0.5]", "one value, not a list"),
    ("[0.2, 0.9]", "one value, not a list"),  # the last one was taken, silently
    ('"0.5"', "a number"),
    ("true", "a number"),
    ("nan", "a number"),
    ("inf", "a number"),
    ("2.0", "out of range; valid: 0 to 1"),
    ("-0.5", "out of range; valid: 0 to 1"),
])
def test_pipeline_forest_weight_that_is_not_a_number_in_0_1(tmp_path, tiny_weights, value, words):
    """``forest_weight = [0.5]`` (or "0.5", or [0.2, 0.9]) in a pipeline TOML ran as --forest-weight 0.5 (0.9);
    true, nan and 2.0 were refused without the file's name. Each is one line naming the file and the key."""
    toml = tmp_path / "p.toml"
    toml.write_text(f'[[stage]]\nname = "segment"\nweights = "{tiny_weights}"\nforest_weight = {value}\n')
    one_line_error(invoke("run", "--pipeline", toml, SRC, "-o", tmp_path / "o.las"), str(toml), "forest_weight",
                   words)


def test_pipeline_values_of_the_right_type_still_run(tmp_path, tiny_weights):
    """Numbers where a text option takes them (noise_class = 18, radius = 1.5) and integers for floats are
    still taken as the command line would take them."""
    toml = tmp_path / "p.toml"
    toml.write_text('[[stage]]\nname = "filter"\nradius = 1.5\nnoise_class = 18\nsigma = 3\n'
                    f'[[stage]]\nname = "segment"\nweights = "{tiny_weights}"\nforest_weight = 0\n')
    res = invoke("run", "--pipeline", toml, SRC, "-o", tmp_path / "o.las", "-q")
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("stage, value", [("segment", '"64-300"'), ("ground", '","'), ("translate", '"7,,18"')])
def test_pipeline_class_codes_name_the_file_and_the_stage(tmp_path, tiny_weights, stage, value):
    """A bad ``keep_classes`` was read when the stage was built, after the file's checks: its line named neither
    the file nor the stage (with a ground and a segment stage, which one?)."""
    toml = tmp_path / "p.toml"
    toml.write_text(f'[[stage]]\nname = "{stage}"\nkeep_classes = {value}\n')
    res = invoke("run", "--pipeline", toml, SRC, "-o", tmp_path / "o.las")
    one_line_error(res, str(toml), f"({stage})", "--keep-classes")
