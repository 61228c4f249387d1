"""``fgcloud run``: chained stages give the bytes of the standalone commands run one after the other
(what a shell pipe does), with one decode and one write."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import FIXTURES, SAMPLE, shared
from tests.lasraw import without_provenance

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def chain(tmp_path, src, stages: list[list[str]], suffix: str) -> tuple:
    """The standalone commands one after the other, each reading the previous one's output."""
    current = src
    for k, (name, *opts) in enumerate(stages):
        out = tmp_path / f"step{k}{suffix if k == len(stages) - 1 else src.suffix}"
        res = invoke(name, "-q", current, "-o", out, *opts)
        assert res.exit_code == 0, (name, res.output)
        current = out
    return without_provenance(current)


CHAINS = {
    "classify+segment": [["filter", "--action", "classify"], ["segment", "--keep-classes", "7,18"]],
    "remove+segment": [["filter"], ["segment", "--write", "extra-dim", "--probabilities"]],
    "ground+filter+segment": [["ground", "--hag"], ["filter", "--action", "withhold", "--density-dim", "nr"],
                              ["segment"]],
    "density+ids": [["filter", "--action", "classify", "--density-dim", "nr"],
                    ["sample", "--density-dim", "nr", "--ratio", "0.5"]],
    "sample+ground": [["sample", "--method", "voxel", "--voxel-size", "0.5"], ["ground", "--hag"]],
}


@pytest.mark.parametrize("name", list(CHAINS))
def test_run_gives_the_bytes_of_the_piped_commands(tmp_path, name, tiny_weights):
    src = shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz")
    stages = [[s[0], *s[1:], *(["--weights", str(tiny_weights)] if s[0] == "segment" else [])] for s in CHAINS[name]]
    expected = chain(tmp_path, src, stages, ".laz")
    args = [a for s in stages for a in s]
    res = invoke("run", src, "-o", tmp_path / "run.laz", "-q", "--report", tmp_path / "r.json", *args)
    assert res.exit_code == 0, res.output
    # the same bytes but the provenance VLR, which names the command that wrote the file (io/provenance.py)
    assert without_provenance(tmp_path / "run.laz") == expected
    report = json.loads((tmp_path / "r.json").read_text())
    assert [s["stage"] for s in report["stages"]] == [s[0] for s in stages]


def test_las_in_laz_out_and_pipeline_file(tmp_path, tiny_weights):
    src = FIXTURES / "warsaw_small.las"
    stages = [["filter", "--action", "classify", "--noise-class", "18"], ["segment", "--weights", str(tiny_weights),
                                                                          "--no-split-vegetation"]]
    expected = chain(tmp_path, src, stages, ".laz")
    toml = tmp_path / "p.toml"
    toml.write_text(f'[[stage]]\nname = "filter"\naction = "classify"\nnoise_class = "18"\n'
                    f'[[stage]]\nname = "segment"\nweights = "{tiny_weights}"\nsplit_vegetation = false\n')
    res = invoke("run", "--pipeline", toml, src, "-o", tmp_path / "p.laz", "-q")
    assert res.exit_code == 0, res.output
    # the same bytes but the provenance VLR, which names the command that wrote the file (io/provenance.py)
    assert without_provenance(tmp_path / "p.laz") == expected


def test_run_option_errors_are_one_line(tmp_path):
    for args, message in [
        (["run", SAMPLE, "-o", tmp_path / "o.laz"], "no stage given"),
        (["run", SAMPLE, "filter"], "-o/--output is needed"),
        (["run", SAMPLE, "-o", tmp_path / "o.laz", "filter", "--force"], "a run option"),
        (["run", SAMPLE, "-o", tmp_path / "o.laz", "--sigma", "3", "filter"], "not a run option"),
        (["run", SAMPLE, "-o", tmp_path / "o.laz", "filter", "--bogus"], "No such option"),
        (["run", SAMPLE, "-o", tmp_path / "o.laz", "filter", "--action", "explode"], "filter:"),
    ]:
        res = invoke(*args)
        assert res.exit_code == 2, (args, res.output)
        assert message in res.stderr and len(res.stderr.strip().splitlines()) == 1, (args, res.stderr)
    assert not (tmp_path / "o.laz").exists()
