"""The small defects of issue #31 (its "Why" list), each with the test that failed before its fix.

Model runs use the shipped sample (60,653 points) or small files of ../shared/data (skipped, with the
reason, when it is absent).
"""

from __future__ import annotations

import json
import shutil

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import FIXTURES, SAMPLE, shared

runner = CliRunner()
SMALL = FIXTURES / "warsaw_small.las"
NO_POINTS = FIXTURES / "no-points.las"
DK_SPARSE = "als/dk/1km_6171_727_decimated.las"  # 16,133 points over 1 km²
FOREST_TILE = "als/ign/Semis_2022_0906_6665_LA93_IGN69_ok.laz"  # fgnet-v0-ign-dtm writes it 95.6% building
HAWAII = "als/us/hawaii_5QKB020880_crop300m.laz"  # 1.5e6 points: more than one chunk
WARNING_WIDTH = 160


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def stderr_lines(res) -> list[str]:
    return [line for line in res.stderr.splitlines() if line.strip()]


# -- a. stats takes folders and quoted globs, as every other command ----------------------------
def test_a_stats_takes_a_folder_and_a_quoted_glob(tmp_path):
    for name in ("one.las", "two.las"):
        shutil.copy(SMALL, tmp_path / name)
    (tmp_path / "notes.txt").write_text("not a point file")
    for arg in (tmp_path, f"{tmp_path}/*.las"):
        res = invoke("stats", "--json", "--no-duplicates", arg)
        assert res.exit_code == 0, res.output
        docs = json.loads(res.stdout)
        assert [d["file"] for d in docs] == [str(tmp_path / "one.las"), str(tmp_path / "two.las")]
    res = invoke("stats", f"{tmp_path}/*.laz")
    assert res.exit_code == 2 and "no file matches" in res.stderr, res.output


# -- b. one density: stats, segment's report and its warning ------------------------------------
def _stats_density(path) -> float:
    res = invoke("stats", "--json", "--no-duplicates", path)
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)[0]["density"]


def test_b_stats_density_is_the_tilers(sample):
    """stats' figure is the one the tiler, the trainer's domain and segment's warning use."""
    from fgcloud.io import open_cloud
    from fgcloud.tiling.tiled import TiledCloud, workdir_for

    for path in (sample, SMALL):
        cloud = open_cloud(path)
        with TiledCloud.build([cloud], workdir_for(None), tile_points=500_000, halo=0.0) as tiled:
            expected = tiled.surface_density()
        assert _stats_density(path) == pytest.approx(expected, rel=1e-9), path


def test_b_sparse_survey_one_density_in_stats_and_segment(tmp_path):
    """The Danish 1 km tile: stats said 1.00 pt/m², segment's warning 0.017."""
    path = shared(DK_SPARSE)
    density = _stats_density(path)
    assert density == pytest.approx(16_133 / 1e6, rel=0.2)  # a sparse survey: ~0.016 points per m² of its km²
    report = tmp_path / "r.json"
    res = invoke("segment", path, "-o", tmp_path / "o.laz", "-w", "fgnet-v0-ign", "--report", report, "-q")
    assert res.exit_code == 0, res.output
    assert json.loads(report.read_text())["domain"]["density"] == pytest.approx(density, rel=1e-9)
    warned = [line for line in stderr_lines(res) if "outside the model's training data" in line]
    assert len(warned) == 1 and f"density {density:.2g} pt/m2" in warned[0], res.stderr


# -- d. one name for parallelism ----------------------------------------------------------------
def test_d_jobs_everywhere_old_names_hidden_and_deprecated(monkeypatch):
    import typer

    commands = typer.main.get_command(app).commands
    for name in ("filter", "sample", "segment", "benchmark"):
        params = {o: p for p in commands[name].params for o in p.opts}
        assert "--jobs" in params and "-j" in params and not params["--jobs"].hidden, name
        for old in ("--threads", "--workers"):
            assert old not in params or params[old].hidden, (name, old)
        res = invoke(name, "--help")
        assert "--threads" not in res.output and "--workers" not in res.output, name
    # the old names still work for a release, with a note on stderr
    seen = {}
    import fgcloud.inference.segment as seg

    def fake_run_segment(clouds, output, run, **kwargs):
        seen["run"] = run
        raise SystemExit(0)

    monkeypatch.setattr(seg, "run_segment", fake_run_segment)
    for args, threads, workers in ((["--jobs", "3"], 3, 1), (["-j", "2"], 2, 1), (["--threads", "4"], 4, 1),
                                   (["--workers", "0"], 0, 0)):
        res = invoke("segment", SMALL, "-o", "-", *args)
        assert seen["run"].threads == threads and seen["run"].workers == workers, (args, seen["run"])
        deprecated = [line for line in stderr_lines(res) if "deprecated" in line]
        old = args[0] in ("--threads", "--workers")
        assert len(deprecated) == int(old), res.stderr
        if old:
            assert deprecated[0].startswith(f"fgcloud segment: warning: {args[0]} is deprecated"), deprecated
            assert len(deprecated[0]) <= WARNING_WIDTH


def test_d_run_stage_takes_jobs_and_the_old_name():
    from fgcloud.cli.main import _stage_params

    assert _stage_params("segment", ["--jobs", "2"])["threads"] == 2
    assert _stage_params("segment", ["--threads", "3"])["threads"] == 3


# -- e. --sigma has no short form -m --------------------------------------------------------------
def test_e_sigma_has_no_short_m(tmp_path):
    import typer

    params = {o: p for p in typer.main.get_command(app).commands["filter"].params for o in p.opts}
    assert params["--sigma"].opts == ["--sigma"]
    assert "-m," not in invoke("filter", "--help").output
    # the old -m still parses, with a deprecation note, and means --sigma
    from fgcloud.cli.main import _stage_params

    assert _stage_params("filter", ["-m", "2.5"])["sigma"] == 2.5
    out = tmp_path / "o.las"
    res = invoke("filter", SMALL, "-o", out, "--method", "paper", "-m", "3", "-q", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "r.json").read_text())["config"]["sigma"] == 3.0
    assert any("-m is deprecated" in line for line in stderr_lines(res)), res.stderr


# -- f. -o newdir/ with one input ----------------------------------------------------------------
def test_f_trailing_slash_is_a_folder_with_one_input(tmp_path):
    out = tmp_path / "newdir"
    res = invoke("filter", SMALL, "-o", f"{out}/", "-q")
    assert res.exit_code == 0, res.output
    assert "suffix" not in res.output
    written = out / SMALL.name
    assert written.exists()
    assert len(laspy.read(written).points) == len(laspy.read(SMALL).points)


# -- g. a 0-point file: no division by zero, model load apart -----------------------------------------
def test_g_no_points_no_per_point_timing(tmp_path, tiny_weights):
    report = tmp_path / "r.json"
    res = invoke("segment", NO_POINTS, "-o", tmp_path / "o.las", "-w", tiny_weights, "--report", report)
    assert res.exit_code == 0, res.output
    line = [x for x in stderr_lines(res) if x.startswith("fgcloud segment:")][-1]
    assert "per 1e5" not in line and "0 points" in line, line
    doc = json.loads(report.read_text())
    assert all(v is None for v in doc["seconds_per_1e5"].values()), doc["seconds_per_1e5"]


def test_g_model_load_is_reported_apart(tmp_path, tiny_weights):
    report = tmp_path / "r.json"
    res = invoke("segment", SMALL, "-o", tmp_path / "o.las", "-w", tiny_weights, "--report", report)
    assert res.exit_code == 0, res.output
    line = [x for x in stderr_lines(res) if x.startswith("fgcloud segment:")][-1]
    assert "model load" in line and "per 1e5 points" in line, line
    doc = json.loads(report.read_text())
    assert "load_model" in doc["timings_s"] and "load_model" not in doc["seconds_per_1e5"]
    assert doc["timings_s"]["total"] >= doc["timings_s"]["load_model"]  # the model loads inside the run's time


# -- h. an unwritable folder names the target -------------------------------------------------------
def test_h_unwritable_folder_names_the_target(tmp_path):
    res = invoke("filter", SMALL, "-o", "/proc/x.laz", "-q")
    assert res.exit_code == 2, res.output
    lines = stderr_lines(res)
    assert len(lines) == 1 and "/proc/x.laz" in lines[0] and ".part" not in lines[0], lines


# -- i. the open3d hint keeps its extra -------------------------------------------------------------
def test_i_open3d_hint_keeps_the_extra(capsys):
    from fgcloud.bench.common import peer_status
    from fgcloud.cli.render import render_benchmark

    peer = peer_status(True)
    if peer["status"] == "timed":
        peer = {"name": "open3d", "status": "absent", "reason": "cannot import open3d (x); pip install 'fgcloud[open3d]'"}
    render_benchmark({"stage": "filter", "rows": [], "peer": peer})
    assert "pip install 'fgcloud[open3d]'" in capsys.readouterr().out


def test_i_crs_unit_in_brackets_is_shown(capsys):
    from fgcloud.cli.render import render_stats

    res = invoke("stats", "--json", "--no-duplicates", SAMPLE)
    render_stats(json.loads(res.stdout)[0])
    assert "[metre]" in capsys.readouterr().out


# -- j, l. --strict still writes the report; warnings are one short line ------------------------------------
def test_j_strict_writes_the_report_with_the_remedy(tmp_path):
    src = shared(FOREST_TILE)
    out, report = tmp_path / "s.laz", tmp_path / "r.json"
    res = invoke("segment", src, "-o", out, "-w", "fgnet-v0-ign-dtm", "--strict", "--report", report, "-q")
    assert res.exit_code == 3 and "nothing written (--strict)" in res.stderr, res.output
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
    doc = json.loads(report.read_text())
    assert doc["written"] is False and doc["outputs"] == []
    p = doc["plausibility"]
    assert not p["plausible"] and p["shares"]["building"] > 0.9 and p["failed"]
    assert "--weights" in doc["remedy"]
    assert all(len(line) <= WARNING_WIDTH for line in stderr_lines(res)), res.stderr


def test_l_warnings_are_one_short_line_with_the_details_in_the_report(tmp_path):
    src = shared(FOREST_TILE)
    report = tmp_path / "r.json"
    res = invoke("segment", src, "-o", tmp_path / "o.laz", "-w", "fgnet-v0-ign-dtm", "--report", report, "-q")
    assert res.exit_code == 0, res.output
    warnings = [line for line in stderr_lines(res) if ": warning: " in line]
    assert any("implausible labels" in w for w in warnings), res.stderr
    assert all(len(w) <= WARNING_WIDTH for w in warnings), [len(w) for w in warnings]
    doc = json.loads(report.read_text())
    # the report keeps every figure the line leaves out
    assert doc["plausibility"]["warning"] and doc["plausibility"]["failed"]
    assert any(len(w) > WARNING_WIDTH for w in doc["warnings"] + [doc["plausibility"]["warning"]])
    assert "(whole in r.json)" in " ".join(warnings)


def test_l_long_warnings_are_shortened_to_one_line():
    from fgcloud.cli.lines import short_line

    long = "x.laz: implausible labels: " + "; ".join(f"figure {i} of the tally is {i / 7:.1%}" for i in range(30))
    short = short_line("fgcloud segment: warning: ", long, report=None)
    assert "\n" not in short and len(short) <= WARNING_WIDTH and short.startswith("fgcloud segment: warning: x.laz")
    assert len(short_line("fgcloud segment: warning: ", "short", report=None)) < WARNING_WIDTH


# -- k. the report names the model, its sha256 and a package-relative path ----------------------------
def test_k_report_records_model_name_and_sha256(tmp_path):
    import hashlib

    from fgcloud.models.pretrained import DEFAULT, PRETRAINED

    report = tmp_path / "r.json"
    res = invoke("segment", SAMPLE, "-o", tmp_path / "o.laz", "--report", report, "-q")
    assert res.exit_code == 0, res.output
    doc = json.loads(report.read_text())
    w = doc["weights"]
    path = PRETRAINED[DEFAULT].path()
    assert w["name"] == DEFAULT and w["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert w["path"] == f"fgcloud/weights/{path.name}" and not w["path"].startswith("/")
    # b on the shipped sample: the report's density is stats' density
    assert doc["domain"]["density"] == pytest.approx(_stats_density(SAMPLE), rel=1e-9)


def test_k_own_checkpoint_keeps_its_path(tmp_path, tiny_weights):
    import hashlib

    report = tmp_path / "r.json"
    res = invoke("segment", SMALL, "-o", tmp_path / "o.las", "-w", tiny_weights, "--report", report, "-q")
    assert res.exit_code == 0, res.output
    w = json.loads(report.read_text())["weights"]
    assert w["path"] == str(tiny_weights) and w["name"] == tiny_weights.stem
    assert w["sha256"] == hashlib.sha256(tiny_weights.read_bytes()).hexdigest()


# -- m. preview draws the classes stats reads ----------------------------------------------------------
def test_m_preview_of_a_file_of_several_chunks(tmp_path):
    src = shared(HAWAII)
    res = invoke("preview", src, "-o", tmp_path / "h.png", "-q")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "h.png").read_bytes()[:4] == b"\x89PNG"


def test_m_preview_reads_classes_past_the_first_chunk(tmp_path, monkeypatch):
    """The same on the repo's own file: chunks of 1,000 points."""
    from fgcloud.io import reader

    real = reader.PointCloud.chunks

    def small_chunks(self, chunk_size=1000):
        return real(self, min(chunk_size, 1000))

    monkeypatch.setattr(reader.PointCloud, "chunks", small_chunks)
    res = invoke("preview", SMALL, "-o", tmp_path / "w.png", "-q")
    assert res.exit_code == 0, res.output


# -- n. benchmark's total is the real command's, every stage in it ------------------------------------------
def test_n_benchmark_reports_every_stage_of_the_command(tiny_weights):
    res = invoke("benchmark", "--input", SMALL, "--repeat", "1", "--no-peer", "--json", "-w", tiny_weights)
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    cmd = doc["command"]
    stages = cmd["stages_s"]
    for stage in ("read", "filter", "load_model", "segment_ground", "network", "write"):
        assert stage in stages, stages
    top = sum(v for k, v in stages.items() if k not in cmd["within_segment"])
    assert cmd["total_s"] == pytest.approx(top + cmd["other_s"], abs=1e-6)
    assert cmd["total_s"] >= stages["load_model"] + stages["filter"]
    assert doc["seconds"]["total"] == cmd["total_s"]
    assert np.isfinite(doc["seconds_per_1e5"]["total"])


def test_l_a_shortened_warning_keeps_what_to_do():
    """The reviewer's case: the line kept the figure and lost the remedy ("labels may be poor: try ...")."""
    from fgcloud.cli.lines import short_line

    text = ("/data/a/1km_6171_727_decimated.las: outside the model's training data: density 0.017 pt/m2 (trained on "
            "0.1-39); labels may be poor: fine-tune on a few labelled tiles (fgcloud train --init)")
    short = short_line("fgcloud segment: warning: ", text, report=None)
    assert len(short) <= WARNING_WIDTH and "density 0.017 pt/m2" in short, short
    assert short.endswith("fine-tune on a few labelled tiles") and " … " in short, short
