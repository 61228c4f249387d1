"""A catalog stopped while workers elsewhere (Dask) had committed outputs the client had not heard of yet
(issue 32): the run said "no output was written" although those files were in the output folder. Now
the executor is closed (the workers stop), then every output the run committed is in the manifest and
counted in ``signals.files_committed``, from which the CLI's line says how many were written."""

from __future__ import annotations

import hashlib
import json

import pytest

from fgcloud import signals
from fgcloud.io import open_clouds
from fgcloud.runner.catalog import MANIFEST, options_key, run_catalog
from fgcloud.runner.executor import LocalExecutor
from fgcloud.runner.pipeline import PipelineOptions
from tests.conftest import shared

GRID = "als/ign/tiles_770500_6277500"
SAMPLE = {"method": "random", "count": None, "ratio": 0.1, "voxel_size": None, "radius": None, "k": 16, "seed": 0,
          "voxel_mode": "nearest", "density_dim": None, "jobs": 1}


class CommitsThenStops(LocalExecutor):
    """What the client of a Dask run sees: the first file's job commits its output on a worker, then Ctrl-C
    comes before its result does."""

    closed = False

    def files(self, file_job, jobs, progress=None):
        file_job(jobs[0], progress)  # (here: the output is renamed into place, the result is lost)
        raise KeyboardInterrupt
        yield  # a generator, as the real executors' are

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def fresh_signals(monkeypatch):
    monkeypatch.setattr(signals, "files_committed", 0)
    monkeypatch.setattr(signals, "_finishing", False)  # the commit sets it, for the rest of the process
    monkeypatch.setattr(signals, "_deferred", None)


def _catalog(tmp_path, executor, force=False):
    tiles = sorted(shared(GRID).glob("*.laz"))[:3]
    stage_args = [("sample", SAMPLE)]
    with open_clouds([str(p) for p in tiles]) as clouds:
        with pytest.raises(KeyboardInterrupt):
            run_catalog(clouds, str(tmp_path / "out"), stage_args, PipelineOptions(force=force),
                        key=options_key(stage_args), executor=executor)
    return tiles


def test_outputs_committed_elsewhere_are_recorded_and_counted(tmp_path, fresh_signals):
    executor = CommitsThenStops()
    tiles = _catalog(tmp_path, executor)
    out = tmp_path / "out"
    written = sorted(p.name for p in out.glob("*.laz"))
    assert written == [tiles[0].name]
    assert executor.closed  # before the folder is looked at: the workers commit nothing more
    assert signals.files_committed == 1
    manifest = json.loads((out / MANIFEST).read_text())
    assert sorted(manifest["files"]) == written
    rec = manifest["files"][written[0]]
    assert rec["sha256"] == hashlib.sha256((out / written[0]).read_bytes()).hexdigest()
    assert sorted(manifest["pending"]) == sorted(p.name for p in tiles[1:])  # --resume redoes those


def test_a_file_that_was_there_before_is_not_counted(tmp_path, fresh_signals):
    """With --force, an output of an earlier run at a target the stopped run did not reach is not its own."""
    tiles = sorted(shared(GRID).glob("*.laz"))[:3]
    out = tmp_path / "out"
    out.mkdir()
    old = out / tiles[1].name
    old.write_bytes(b"an earlier run's output")
    _catalog(tmp_path, CommitsThenStops(), force=True)
    assert signals.files_committed == 1
    assert sorted(json.loads((out / MANIFEST).read_text())["files"]) == [tiles[0].name]
    assert old.read_bytes() == b"an earlier run's output"


class StopsAtOnce(LocalExecutor):
    def files(self, file_job, jobs, progress=None):
        raise KeyboardInterrupt
        yield


def test_a_run_stopped_before_any_output_leaves_no_folder_it_made(tmp_path, fresh_signals):
    """The reviewer's case: an interrupted catalog left an empty output folder (and its parents) behind."""
    tiles = sorted(shared(GRID).glob("*.laz"))[:2]
    stage_args = [("sample", SAMPLE)]
    target = tmp_path / "made" / "out"
    with open_clouds([str(p) for p in tiles]) as clouds:
        with pytest.raises(KeyboardInterrupt):
            run_catalog(clouds, str(target), stage_args, PipelineOptions(), key=options_key(stage_args),
                        executor=StopsAtOnce())
    assert not (tmp_path / "made").exists()
    (tmp_path / "mine").mkdir()  # a folder the user made stays, empty or not
    with open_clouds([str(p) for p in tiles]) as clouds:
        with pytest.raises(KeyboardInterrupt):
            run_catalog(clouds, str(tmp_path / "mine"), stage_args, PipelineOptions(), key=options_key(stage_args),
                        executor=StopsAtOnce())
    assert (tmp_path / "mine").is_dir() and not any((tmp_path / "mine").iterdir())


def test_a_remote_cluster_makes_the_count_a_lower_bound(tmp_path, fresh_signals, monkeypatch, capsys):
    """Closing the client of a remote scheduler does not stop its running tasks: the line must not say that
    nothing (or only N files) was written, but that more may come."""
    from fgcloud.cli import app

    monkeypatch.setattr(signals, "outputs_unknown", False)
    executor = CommitsThenStops()
    executor.remote = True
    _catalog(tmp_path, executor)
    assert signals.outputs_unknown and signals.files_committed == 1
    monkeypatch.setattr(app, "_done", lambda: None)
    with pytest.raises(SystemExit) as stop:
        app._interrupted(2, "Ctrl-C")
    assert stop.value.code == 130
    line = capsys.readouterr().err.strip()
    assert "1 file was written before it" in line and "may write more" in line and "\n" not in line
