"""Every path a command writes goes through one check before any work (issue 32, items 1 and 2).

Outputs, ``--report``, ``--preview`` and ``--plot`` alike: never an input (by device and inode, through
symbolic links, ``..`` and hard links), never written through a symbolic link, never over an existing
file without ``--force``, never a folder, always the suffix of its kind, never two of one run on the same
file. A refused path is one line, exit 2, nothing written, and the command's work never started.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import FIXTURES

runner = CliRunner()
SMALL = FIXTURES / "warsaw_small.las"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def one_error(res, command: str, *words: str) -> None:
    """Exit 2 and a single ``fgcloud <command>: error: ...`` line naming ``words``."""
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith(f"fgcloud {command}: error: "), res.output
    for word in words:
        assert word in lines[0], res.output


@pytest.fixture
def no_work(monkeypatch):
    """Make the commands' work fail loudly: a refusal must come before it."""
    def started(*args, **kwargs):
        raise AssertionError("the command's work started before its outputs were checked")

    import fgcloud.bench.sample
    import fgcloud.inference.backends
    import fgcloud.inference.segment

    monkeypatch.setattr(fgcloud.inference.backends, "load_network", started)
    monkeypatch.setattr(fgcloud.inference.segment, "run_segment", started)
    monkeypatch.setattr(fgcloud.bench.sample, "run", started)


@pytest.fixture
def victim(tmp_path) -> Path:
    path = tmp_path / "victim.las"
    shutil.copy(SMALL, path)
    return path


def unchanged(path: Path) -> bool:
    return path.read_bytes() == SMALL.read_bytes()


# -- evaluate --plot and benchmark --plot -----------------------------------------------------------------
PLOTS = {
    "evaluate": lambda plot, *extra: ("evaluate", SMALL, "--device", "cpu", "--plot", plot, *extra),
    "benchmark": lambda plot, *extra: ("benchmark", "--stage", "sample", "--input", SMALL, "--points", "100",
                                       "--repeat", "1", "--no-peer", "--plot", plot, *extra),
}


@pytest.mark.parametrize("command", PLOTS)
def test_a_plot_is_never_written_through_a_symlink(tmp_path, victim, no_work, command):
    link = tmp_path / "v.png"
    link.symlink_to(victim)
    for extra in ((), ("--force",)):
        res = invoke(*PLOTS[command](link, *extra))
        one_error(res, command, "--plot", str(link), "symbolic link")
        assert unchanged(victim) and link.is_symlink()


@pytest.mark.parametrize("command", PLOTS)
def test_an_existing_plot_needs_force(tmp_path, no_work, command):
    plot = tmp_path / "cm.png"
    plot.write_bytes(b"keep")
    res = invoke(*PLOTS[command](plot))
    one_error(res, command, "--plot", str(plot), "--force")
    assert plot.read_bytes() == b"keep"


@pytest.mark.parametrize("command", PLOTS)
def test_a_plot_over_an_input_is_refused(tmp_path, no_work, command):
    lab = tmp_path / "lab.png"  # a LAS file named .png: fgcloud reads it by its content
    shutil.copy(SMALL, lab)
    (tmp_path / "sub").mkdir()
    hard = tmp_path / "hard.png"
    os.link(lab, hard)
    for plot in (lab, tmp_path / "sub" / ".." / "lab.png", hard):
        args = list(PLOTS[command](plot, "--force"))
        args[args.index(SMALL)] = lab
        res = invoke(*args)
        one_error(res, command, "--plot", "input")
        assert lab.read_bytes() == SMALL.read_bytes()


@pytest.mark.parametrize("command", PLOTS)
def test_a_plot_names_a_png_file(tmp_path, no_work, command):
    folder = tmp_path / "plots"
    folder.mkdir()
    res = invoke(*PLOTS[command](folder))
    one_error(res, command, "--plot", "directory")
    assert not (tmp_path / "plots.png").exists() and not list(folder.iterdir())
    res = invoke(*PLOTS[command](tmp_path / "out.las"))
    one_error(res, command, "--plot", "out.las", ".png")
    assert not (tmp_path / "out.las").exists()
    res = invoke(*PLOTS[command](tmp_path / "missing" / "cm.png"))
    one_error(res, command, "--plot", "does not exist")


def test_evaluate_plot_with_force_replaces_the_file(tmp_path, tiny_weights):
    plot = tmp_path / "cm.png"
    plot.write_bytes(b"old")
    res = invoke("evaluate", SMALL, "--weights", tiny_weights, "--device", "cpu", "--json", "--plot", plot, "--force")
    assert res.exit_code == 0, res.output
    assert plot.read_bytes().startswith(PNG_MAGIC)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".fgcloud-")]


def test_the_reported_data_losses_without_stand_ins(tmp_path, victim, tiny_weights):
    """The issue's own reproductions, run to the end: through a symlink evaluate turned victim.las into a
    PNG; segment --preview over its input replaced the input."""
    link = tmp_path / "v.png"
    link.symlink_to(victim)
    res = invoke("evaluate", SMALL, "--weights", tiny_weights, "--device", "cpu", "--plot", link)
    one_error(res, "evaluate", "symbolic link")
    assert unchanged(victim)
    cloud = tmp_path / "cloud.png"
    shutil.copy(SMALL, cloud)
    res = invoke("segment", cloud, "-o", tmp_path / "o.las", "--weights", tiny_weights, "--preview", cloud, "--force")
    one_error(res, "segment", "input")
    assert cloud.read_bytes() == SMALL.read_bytes() and not (tmp_path / "o.las").exists()


# -- segment --preview ------------------------------------------------------------------------------------
def test_segment_preview_over_an_input_is_refused(tmp_path, no_work):
    cloud = tmp_path / "cloud.png"  # a LAS file named .png
    shutil.copy(SMALL, cloud)
    (tmp_path / "sub").mkdir()
    hard = tmp_path / "hard.png"
    os.link(cloud, hard)
    for preview in (cloud, tmp_path / "sub" / ".." / "cloud.png", hard):
        res = invoke("segment", cloud, "-o", tmp_path / "o.las", "--preview", preview, "--force")
        one_error(res, "segment", "--preview", "input")
        assert cloud.read_bytes() == SMALL.read_bytes() and not (tmp_path / "o.las").exists()


def test_segment_preview_through_a_symlink_is_refused(tmp_path, victim, no_work):
    link = tmp_path / "v.png"
    link.symlink_to(victim)
    res = invoke("segment", SMALL, "-o", tmp_path / "o.las", "--preview", link, "--force")
    one_error(res, "segment", "--preview", "symbolic link")
    assert unchanged(victim) and not (tmp_path / "o.las").exists()


def test_two_outputs_of_one_segment_run_on_one_file_are_refused_before_any_work(tmp_path, no_work):
    out, rep = tmp_path / "o.las", tmp_path / "r.png"
    res = invoke("segment", SMALL, "-o", out, "--report", rep, "--preview", rep)
    one_error(res, "segment", str(rep))
    assert not out.exists() and not rep.exists()
    res = invoke("segment", SMALL, "-o", out, "--report", tmp_path / "r.json", "--preview", tmp_path / "r.json")
    one_error(res, "segment", "r.json")
    assert not out.exists() and not (tmp_path / "r.json").exists()


# -- the same check for the point outputs and the report of every runner command --------------------------
@pytest.mark.parametrize("option", ["-o", "--report", "--rejected"])
def test_no_output_is_written_through_a_symlink(tmp_path, victim, option):
    link = tmp_path / ("link.json" if option == "--report" else "link.las")
    link.symlink_to(victim)
    args = {"-o": ["-o", link], "--report": ["-o", tmp_path / "o.las", "--report", link],
            "--rejected": ["-o", tmp_path / "o.las", "--rejected", link]}[option]
    res = invoke("filter", "-q", SMALL, *args, "--force")
    one_error(res, "filter", str(link), "symbolic link")
    assert unchanged(victim) and link.is_symlink() and not (tmp_path / "o.las").exists()


def test_a_report_with_a_point_or_image_suffix_is_refused(tmp_path):
    for name in ("r.las", "r.png"):
        res = invoke("sample", "-q", SMALL, "-o", tmp_path / "o.las", "--ratio", "0.5", "--report", tmp_path / name)
        one_error(res, "sample", "--report", name, ".json")
        assert not (tmp_path / "o.las").exists() and not (tmp_path / name).exists()


def test_benchmark_plot_with_force_replaces_the_file(tmp_path, monkeypatch):
    import fgcloud.bench.sample

    rows = [{"method": m, "points": n, "seconds": n / 1e6, "peak_mb_above_data": n / 1e5}
            for m in ("fps", "voxel") for n in (100, 1000)]
    monkeypatch.setattr(fgcloud.bench.sample, "run", lambda *a, **k: {"stage": "sample", "rows": rows})
    plot = tmp_path / "sweep.png"
    plot.write_bytes(b"old")
    res = invoke(*PLOTS["benchmark"](plot, "--force", "--json"))
    assert res.exit_code == 0, res.output
    assert plot.read_bytes().startswith(PNG_MAGIC)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".fgcloud-")]


def test_benchmark_plot_of_a_stage_that_draws_none_is_refused(tmp_path, no_work):
    res = invoke("benchmark", "--stage", "filter", "--input", SMALL, "--plot", tmp_path / "f.png")
    one_error(res, "benchmark", "--plot", "--stage sample")
    assert not (tmp_path / "f.png").exists()


@pytest.mark.parametrize("name", ["both.las", "both.LAZ", "both.copc.laz", "both.ply"])
def test_several_inputs_into_a_point_file_name_are_refused(tmp_path, name):
    """Several inputs are a catalog, one output each in the -o folder: '-o both.las' made a folder named
    'both.las' holding the two files, exit 0, where a merge was meant."""
    other = tmp_path / "other.las"
    shutil.copy(SMALL, other)
    res = invoke("translate", SMALL, other, "-o", tmp_path / name)
    one_error(res, "translate", name, "--catalog merge")
    assert not (tmp_path / name).exists()
    res = invoke("translate", "-q", SMALL, other, "-o", tmp_path / name, "--catalog", "merge")
    assert res.exit_code == 0, res.output
    assert (tmp_path / name).is_file()
    (tmp_path / "tiles.las").mkdir()  # an existing folder of that name is a folder: the catalog goes into it
    res = invoke("translate", "-q", SMALL, other, "-o", tmp_path / "tiles.las")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "tiles.las" / "other.las").is_file()
