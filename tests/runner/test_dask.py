"""--executor dask: the same jobs on a LocalCluster of two worker processes give byte-identical outputs;
a worker killed while it runs a job is survived (the job is run again by another process); --resume works
the same."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import laspy
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import SHARED, shared

pytest.importorskip("dask.distributed", reason="dask[distributed] is not installed (pip install 'fgcloud[dask]')")
runner = CliRunner()
GRID = "als/ign/tiles_770500_6277500"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def outputs(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.laz"))}


@pytest.mark.parametrize("stage", [["filter"], ["sample", "--ratio", "0.3"], ["ground", "--hag"], ["segment"]])
def test_dask_outputs_are_byte_identical_to_local(tmp_path, stage, tiny_weights):
    shared(GRID)
    extra = ["--weights", tiny_weights] if stage[0] == "segment" else []
    res = invoke(*stage, "-q", SHARED / GRID, "-o", tmp_path / "local", *extra)
    assert res.exit_code == 0, res.output
    res = invoke(*stage, "-q", SHARED / GRID, "-o", tmp_path / "dask", "--executor", "dask", "--scheduler", "local:2",
                 "--report", tmp_path / "r.json", *extra)
    assert res.exit_code == 0, res.output
    assert outputs(tmp_path / "dask") == outputs(tmp_path / "local")
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["executor"]["executor"] == "dask" and sum(report["executor"]["workers"].values()) == 6


def _kill_while_busy(executor, address: str, pid: int, killed: dict, timeout: float = 300.0) -> None:
    """Once the worker at ``address`` holds a file job, freeze it (SIGSTOP: it can neither finish nor report
    the job), check that the scheduler still counts the job as that worker's, then SIGKILL it. ``killed``
    gets the keys of the jobs it held; a job that ended between the looks lets it try again."""
    def file_jobs(keys) -> list[str]:
        return [str(k) for k in keys if str(k).startswith("file-")]

    def executing(dask_worker):
        return [str(ts.key) for ts in dask_worker.state.executing]

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            running = file_jobs(executor.client.run(executing, workers=[address]).get(address, ()))
        except Exception:  # the cluster is closing: the run is over
            return
        if running:
            os.kill(pid, signal.SIGSTOP)
            time.sleep(0.3)  # a completion already sent reaches the scheduler
            held = file_jobs(executor.client.processing(workers=[address]).get(address, ()))
            if set(running) & set(held):
                killed["keys"], killed["pid"] = held, pid
                os.kill(pid, signal.SIGKILL)
                return
            os.kill(pid, signal.SIGCONT)
        time.sleep(0.02)


def test_a_killed_worker_is_survived(tmp_path):
    """A worker killed while it runs a file job: the job is run again on another worker (its output comes
    from another process) and the outputs are the local executor's, byte for byte."""
    from fgcloud.io import open_clouds
    from fgcloud.runner.catalog import options_key, run_catalog
    from fgcloud.runner.executor import DaskExecutor
    from fgcloud.runner.pipeline import PipelineOptions

    src = tmp_path / "src"
    src.mkdir()
    tiles = sorted((Path(shared(GRID))).glob("*.laz"))
    for k in range(12):
        las = laspy.read(tiles[k % 6])
        las.X = las.X + (k // 6) * 20_000
        las.write(src / f"t{k:02d}.laz")
    params = {"radius": "auto", "min_neighbors": 2, "sigma": 4.0, "k": 16, "upper_only": False, "statistic": "point",
              "action": "remove", "noise_class": "auto", "rejected": None, "density_dim": None, "jobs": 1}
    stage_args = [("filter", params)]
    files = sorted(str(p) for p in src.glob("*.laz"))
    with open_clouds(files) as clouds:
        run_catalog(clouds, str(tmp_path / "ref"), stage_args, PipelineOptions(), key=options_key(stage_args))
        executor = DaskExecutor("local:2", retries=2)
        try:
            address, pid = sorted(executor.client.run(os.getpid).items())[0]
            killed: dict = {}
            threading.Thread(target=_kill_while_busy, args=(executor, address, pid, killed), daemon=True).start()
            report = run_catalog(clouds, str(tmp_path / "dask"), stage_args, PipelineOptions(),
                                 key=options_key(stage_args), executor=executor)
        finally:
            executor.close()
    assert killed.get("keys"), "no worker was killed while it held a file job: nothing was tested"
    assert len(report.files) == 12
    assert outputs(tmp_path / "dask") == outputs(tmp_path / "ref")
    # every job the killed worker held was run again, by another process: its output is not the dead one's
    made_by = {Path(out).name: int(where.rsplit(":", 1)[1]) for where, outs in executor.ran.items() for out in outs}
    assert sorted(made_by) == sorted(outputs(tmp_path / "dask")), made_by
    retried = [Path(files[int(key.split("-")[1])]).name for key in killed["keys"]]  # key: file-INDEX-NS
    assert all(made_by[name] != killed["pid"] for name in retried), (retried, made_by, killed)


def test_resume_on_dask_and_dask_missing(tmp_path, monkeypatch):
    shared(GRID)
    out = tmp_path / "cat"
    assert invoke("ground", "-q", SHARED / GRID, "-o", out, "--executor", "dask").exit_code == 0
    (out / sorted(outputs(out))[0]).unlink()
    res = invoke("ground", "-q", SHARED / GRID, "-o", out, "--executor", "dask", "--resume", "--report",
                 tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    assert len(json.loads((tmp_path / "r.json").read_text())["files"]) == 1
    import builtins

    real = builtins.__import__

    def no_dask(name, *a, **k):
        if name.startswith("dask"):
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_dask)
    res = invoke("ground", "-q", SHARED / GRID, "-o", tmp_path / "x", "--executor", "dask")
    assert res.exit_code == 2 and "pip install 'fgcloud[dask]'" in res.stderr


def test_a_local_cluster_leaves_no_scratch_space(tmp_path, monkeypatch):
    """Dask's dask-scratch-space/ used to stay in the temp folder after every local-cluster run."""
    import subprocess
    import sys

    from tests.conftest import REPO

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    r = subprocess.run([sys.executable, "-m", "fgcloud", "filter", "-q", SHARED / GRID, "-o", tmp_path / "out",
                        "--executor", "dask", "--scheduler", "local:2"], capture_output=True, text=True, cwd=REPO,
                       env=dict(os.environ, TMPDIR=str(tmp)), timeout=600)
    assert r.returncode == 0, r.stderr
    assert len(list((tmp_path / "out").glob("*.laz"))) == 6
    assert sorted(p.name for p in tmp.iterdir()) == []


def test_too_many_local_workers_are_refused_before_any_start():
    """``--scheduler local:999`` started ~145 workers on a 2-core machine, then left them orphaned on SIGTERM."""
    from fgcloud.errors import OptionError
    from fgcloud.runner.executor import DaskExecutor

    most = max(8, 4 * (os.cpu_count() or 1))
    with pytest.raises(OptionError, match=f"at most {most} local worker"):
        DaskExecutor(f"local:{most + 1}")
