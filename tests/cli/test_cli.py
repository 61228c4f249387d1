"""The command line: exit codes, one-line errors, no partial output, stdout pipelines."""

from __future__ import annotations

import json
import subprocess
import sys

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import FIXTURES, SHARED, shared, shared_files

runner = CliRunner()
FIXTURE = FIXTURES / "test_noepsg_043500_629205_IGN69.laz"
BAD_SHARED = [p for p in shared_files("bad/**/*") if p.is_file()]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_stats_json_agrees_with_laspy():
    res = invoke("stats", "--json", FIXTURE, FIXTURES / "warsaw_small.las")
    assert res.exit_code == 0, res.output
    docs = json.loads(res.stdout)
    for doc, path in zip(docs, [FIXTURE, FIXTURES / "warsaw_small.las"], strict=True):
        las = laspy.read(path)
        assert doc["points"] == len(las.points)
        codes, counts = np.unique(np.asarray(las.classification), return_counts=True)
        assert doc["classes"] == {str(c): int(n) for c, n in zip(codes, counts, strict=True)}
        assert {"points", "bounds", "classes", "crs", "density"} <= set(doc)


@pytest.mark.parametrize("path", shared_files("**/*.la[sz]"), ids=lambda p: str(p.relative_to(SHARED)))
def test_stats_on_every_shared_file(path):
    res = invoke("stats", "--json", "--no-duplicates", path)
    if res.exit_code == 0:
        doc = json.loads(res.stdout)[0]
        las = laspy.read(path)
        assert doc["points"] == len(las.points)
        codes, counts = np.unique(np.asarray(las.classification), return_counts=True)
        assert doc["classes"] == {str(c): int(n) for c, n in zip(codes, counts, strict=True)}
    else:
        assert res.exit_code == 2 and "bad/" in str(path)
        assert str(path) in res.stderr and "Traceback" not in res.output


def test_stats_density_and_duplicates_match_manifest():
    path = shared("als/ign/tiles_770500_6277500/test_data_77050_627755_LA93_IGN69.laz")
    doc = json.loads(invoke("stats", "--json", path).stdout)[0]
    assert doc["duplicates"] == 3  # MANIFEST: dup 3
    # the tiler's density (histogram_density: blocks of >= 16 points at the median); the MANIFEST's 34.88 counts
    # every occupied 1 m cell, which on a sparse survey measures the cell, not the survey (1.00 on the DK tile)
    assert doc["density"] == pytest.approx(39.0, abs=0.01)
    feet = json.loads(invoke("stats", "--json", shared("als/pdal/autzen_class.las")).stdout)[0]
    assert feet["density"] == pytest.approx(3.25, abs=0.01)  # converted from feet


@pytest.mark.parametrize("path", BAD_SHARED + [FIXTURES / "garbage_nVariableLength.las",
                                               FIXTURES / "simple-laszip-compressor-version-1.2r0.laz"],
                         ids=lambda p: p.name)
def test_bad_input_filter_exit_2_and_no_output(tmp_path, path):
    out = tmp_path / "out.laz"
    res = invoke("filter", path, "-o", out, "-q")
    if res.exit_code == 0:
        assert out.exists()  # readable edge cases give a correct result
        from fgcloud.io import open_cloud

        assert len(laspy.read(out).points) <= open_cloud(path).point_count
    else:
        assert res.exit_code == 2, res.output
        lines = [line for line in res.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and str(path) in lines[0] or "degrees" in lines[0]
        assert "Traceback" not in res.output
        assert not out.exists() and list(tmp_path.iterdir()) == []


def test_filter_refuses_existing_output_and_input(tmp_path):
    out = tmp_path / "o.laz"
    out.write_bytes(b"precious")
    res = invoke("filter", FIXTURE, "-o", out)
    assert res.exit_code == 2 and "--force" in res.stderr
    assert out.read_bytes() == b"precious"
    copy = tmp_path / "in.laz"
    copy.write_bytes(FIXTURE.read_bytes())
    res = invoke("filter", copy, "-o", copy, "--force")
    assert res.exit_code == 2 and "overwrite an input" in res.stderr
    assert invoke("filter", FIXTURE, "-o", out, "--force", "-q").exit_code == 0


def test_filter_options_and_report(tmp_path):
    out, rej, rep = tmp_path / "o.las", tmp_path / "r.laz", tmp_path / "rep.json"
    res = invoke("filter", FIXTURE, "-o", out, "--method", "paper", "--action", "remove", "--rejected", rej,
                 "--radius", "1.5", "--min-neighbors", "1",
                 "--sigma", "2.5", "--k", "12", "--upper-only", "--report", rep, "-j", "2", "--tile-points", "5001",
                 "--density-dim", "n_r", "-q")
    assert res.exit_code == 0, res.output
    report = json.loads(rep.read_text())
    assert report["config"] == {"radius": 1.5, "min_neighbors": 1, "sigma": 2.5, "k": 12, "two_sided": False,
                                "statistic": "point"}
    assert report["kept"] + report["rejected"] == report["points_in"] == 17_845
    assert len(laspy.read(out).points) == report["kept"]
    assert len(laspy.read(rej).points) == report["rejected"]
    assert "n_r" in laspy.read(out).point_format.extra_dimension_names
    assert laspy.read(out).header.version == laspy.read(FIXTURE).header.version


def test_filter_bad_option_values(tmp_path):
    for args, text in [(["--radius", "abc"], "--radius"), (["--noise-class", "3"], "noise-class"),
                       (["--jobs", "0"], "--jobs"), (["--tile-points", "0"], "--tile-points")]:
        res = invoke("filter", FIXTURE, "-o", tmp_path / "o.laz", *args)
        assert res.exit_code == 2 and text in res.stderr, (args, res.output)
        assert not (tmp_path / "o.laz").exists()


def test_model_commands_need_their_arguments():
    for cmd in ("segment", "train", "evaluate"):
        res = invoke(cmd)
        assert res.exit_code == 2 and "Missing" in res.output


def test_stdin_stdout_pipeline(tmp_path):
    """fgcloud filter - -o - | fgcloud stats --json -  (real processes, real pipes)."""
    exe = [sys.executable, "-m", "fgcloud"]
    with open(FIXTURE, "rb") as src:
        first = subprocess.run(exe + ["filter", "-", "-o", "-", "-q"], stdin=src, capture_output=True, check=True)
    assert first.stdout[:4] == b"LASF"
    second = subprocess.run(exe + ["stats", "--json", "-"], input=first.stdout, capture_output=True, check=True)
    doc = json.loads(second.stdout)[0]
    assert 0 < doc["points"] <= 17_845
    assert first.stderr == b""


def test_sample_cli(tmp_path):
    out, rep = tmp_path / "s.laz", tmp_path / "s.json"
    res = invoke("sample", FIXTURE, "-o", out, "--method", "ids", "--ratio", "0.2", "--seed", "3", "--report", rep,
                 "--tile-points", "3001", "-q")
    assert res.exit_code == 0, res.output
    report = json.loads(rep.read_text())
    assert report["kept"] == len(laspy.read(out).points) == round(17_845 * 0.2)
    assert report["tile_independent"] is True
    res = invoke("sample", FIXTURE, "-o", tmp_path / "v.las", "--method", "voxel", "--voxel-size", "2", "-q")
    assert res.exit_code == 0 and 0 < len(laspy.read(tmp_path / "v.las").points) < 17_845
    res = invoke("sample", FIXTURE, "-o", tmp_path / "x.laz", "--method", "voxel", "--ratio", "0.5")
    assert res.exit_code == 2 and "--voxel-size" in res.stderr and not (tmp_path / "x.laz").exists()
    res = invoke("sample", FIXTURE, "-o", tmp_path / "x.laz", "--method", "bogus", "--ratio", "0.5")
    assert res.exit_code == 2 and "ids" in res.output


def test_progress_in_a_log_file_is_lines_with_an_eta(capsys):
    from fgcloud.cli.progress import stage_progress

    with stage_progress(1000, every=0.0) as progress:  # stderr is captured: not a terminal
        progress("network", 250)
        progress("network", 250)
    out = capsys.readouterr()
    logged = out.err.splitlines()
    assert out.out == "" and len(logged) == 2
    assert logged[-1].startswith("fgcloud: network 500/1,000 points (50%)") and "ETA" in logged[-1]
    with stage_progress(1000, quiet=True) as progress:
        assert progress is None


def test_an_output_suffix_that_names_no_format_is_refused(tmp_path):
    out = tmp_path / "labels.txt"
    res = runner.invoke(app, ["sample", str(FIXTURES / "warsaw_small.las"), "-o", str(out), "--ratio", "0.5"])
    assert res.exit_code == 2 and "labels.txt" in res.stderr and "give it .las, .laz, .copc.laz or .ply" in res.stderr
    assert not out.exists() and len(res.stderr.splitlines()) == 1


@pytest.mark.parametrize("command", ["segment", "filter", "sample", "ground", "run", "stats", "train", "evaluate",
                                     "benchmark", "convert"])
def test_every_command_help_shows_examples(command):
    res = runner.invoke(app, [command, "--help"], terminal_width=200)
    assert res.exit_code == 0
    examples = [line for line in res.output.splitlines() if line.strip().startswith(f"fgcloud {command} ")]
    assert len(examples) >= 2, res.output


@pytest.mark.parametrize("command", [[], ["segment"], ["filter"], ["sample"], ["ground"], ["run"], ["stats"],
                                     ["train"], ["evaluate"], ["benchmark"], ["convert"]])
def test_flags_show_no_bool_metavar(command):
    res = runner.invoke(app, [*command, "--help"], terminal_width=200)
    assert res.exit_code == 0
    help_row = next(line.split() for line in res.output.splitlines() if "--help" in line.split())
    assert help_row[help_row.index("--help") + 1] in ("Show", "-h"), help_row  # no type column after the flag
    assert "<bool>" not in res.output and "BOOLEAN" not in res.output, res.output
    assert "<list[" not in res.output, res.output  # arguments show their name (IN, FILE), not a Python type


@pytest.mark.parametrize("bucket_points", [2**19, 5_000])
def test_stats_duplicates_do_not_depend_on_the_bucket_count(monkeypatch, tmp_path, bucket_points):
    # the IGN tile (73,355 points, 3 duplicates) with its first 30,000 appended again; 5,000 points per bucket gives it
    # 21 buckets
    import fgcloud.io.stats as stats_module

    monkeypatch.setattr(stats_module, "BUCKET_POINTS", bucket_points)
    las = laspy.read(shared("als/ign/tiles_770500_6277500/test_data_77050_627755_LA93_IGN69.laz"))
    las.points = laspy.ScaleAwarePointRecord(np.concatenate([las.points.array, las.points.array[:30_000]]),
                                             las.header.point_format, las.header.scales, las.header.offsets)
    path = tmp_path / "doubled.laz"
    las.write(path)
    doc = json.loads(invoke("stats", "--json", path).stdout)[0]
    assert doc["points"] == len(las.points) and doc["duplicates"] == 30_003


def test_stats_duplicates_under_a_low_open_file_limit(monkeypatch):
    # with a hard limit of 100 open files (64 kept spare) the count stays exact, in 36 buckets instead of 245
    import resource

    import fgcloud.io.stats as stats_module

    monkeypatch.setattr(stats_module, "BUCKET_POINTS", 300)  # the 73,355-point tile would want 245 buckets
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    monkeypatch.setattr(resource, "getrlimit", lambda which: (80, 100) if which == resource.RLIMIT_NOFILE else (soft, hard))
    monkeypatch.setattr(resource, "setrlimit", lambda which, limits: None)
    assert stats_module._open_files_allowed(245) == 36
    doc = json.loads(invoke("stats", "--json", shared("als/ign/tiles_770500_6277500/test_data_77050_627755_LA93_IGN69.laz")).stdout)[0]
    assert doc["duplicates"] == 3


def test_the_cli_starts_without_the_heavy_libraries():
    # `fgcloud --help` and the command table load no torch, open3d, numba, laspy or dask (start-up ~0.3 s)
    code = ("import sys, fgcloud.cli.main\n"
            "print(' '.join(m for m in ('torch', 'open3d', 'numba', 'laspy', 'dask', 'lazrs') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "", res.stdout


def test_a_file_name_with_a_newline_still_gives_one_line(tmp_path):
    # a name can carry a newline or a terminal escape; the error must stay one line (and not fake a second)
    name = tmp_path / "evil\nfgcloud stats: 1 file ok \x1b[2J.laz"
    res = subprocess.run([sys.executable, "-m", "fgcloud", "stats", str(name)], capture_output=True, text=True)
    assert res.returncode == 2
    assert len(res.stderr.splitlines()) == 1 and "\\n" in res.stderr and "\x1b" not in res.stderr, res.stderr
