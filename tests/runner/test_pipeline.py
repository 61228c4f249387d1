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


#: the run's part of every stage command's report (``StageReport``); the rest are the stage's figures
RUN_KEYS = {"warnings", "timings_s", "inputs", "outputs"}
#: each command's ``--report`` keys, in their order, as before the one stage contract (``run_stage``, issue 30)
REPORT_KEYS = {
    "filter": ["points_in", "kept", "rejected", "rejected_isolated", "rejected_gaussian", "rejected_by",
               "input_noise_kept", "methods", "noise", "action", "config", "radius_auto", "density_per_m2", "model", "tiles", "jobs", "tile_points",
               "run", "added_dims", "warnings", "timings_s", "inputs", "outputs"],
    "sample": ["points_in", "kept", "config", "radius", "density_source", "tiles", "tile_independent", "jobs",
               "tile_points", "warnings", "timings_s", "inputs", "outputs"],
    "ground": ["points", "ground", "reclassified_ground_to_unclassified", "cell", "raster", "object_cells",
               "plateau_cells", "density_per_m2", "config", "run", "timings", "inputs", "outputs", "added_dims",
               "warnings"],
    "segment": ["points", "tiles", "device", "backend", "threads", "weights", "tile_points", "halo", "class_counts",
                "autocast_fallbacks", "added_dims", "domain", "plausibility", "fallback", "forest", "bridges", "timings_s", "seconds_per_1e5",
                "warnings", "inputs", "outputs"],
    "translate": ["points_in", "points_out", "config", "crs", "timings_s", "inputs", "outputs", "warnings"],
}
OPTIONS = {"sample": ["--ratio", "0.5"], "ground": ["--hag"], "segment": ["--device", "cpu", "--no-split-vegetation"]}


@pytest.mark.parametrize("command", list(REPORT_KEYS))
def test_a_stage_command_reports_its_figures_and_the_run(tmp_path, command, tiny_weights):
    """One ``run_stage`` for every stage command: its report keeps its keys and their order, carries the run's
    inputs, outputs and timings, and its figures are the stage's entry in ``fgcloud run``'s report."""
    src = FIXTURES / "warsaw_small.las"
    opts = OPTIONS.get(command, []) + (["--weights", str(tiny_weights)] if command == "segment" else [])
    res = invoke(command, src, "-o", tmp_path / "out.las", "-q", "--report", tmp_path / "r.json", *opts)
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert list(report) == REPORT_KEYS[command]
    assert report["inputs"] == [str(src)] and report["outputs"] == [str(tmp_path / "out.las")]
    assert {"read", "write", "total"} <= set(report.get("timings_s", report.get("timings")))
    res = invoke("run", src, "-o", tmp_path / "run.las", "-q", "--report", tmp_path / "run.json", command, *opts)
    assert res.exit_code == 0, res.output
    (entry,) = json.loads((tmp_path / "run.json").read_text())["stages"]
    own = {k: v for k, v in entry.items() if k not in ("stage", "timings_s", "seconds_per_1e5")}
    assert own and all(report[k] == v for k, v in own.items() if k not in RUN_KEYS), command
