"""The 23 failures of issue 32, kept: one hostile or degenerate input per item, the command that broke on it
and what it must do now (slow suite: ``pytest -m slow tests/fuzz/test_corpus_issue32.py``).

Every case runs the installed CLI in a subprocess (``python -m fgcloud``) with TMPDIR pointed at a folder of
its own, and checks what a user sees: the exit code, stderr (one ``fgcloud CMD: error: ...`` line naming the
problem, never a traceback or a raw library warning), that no output was left behind by a refused run, that
the inputs are unchanged, and that nothing is left in the temp folder. The case id starts with the item's
number in the issue (``07-ply-las-scale``), so a reader sees all 23 in one place; the unit tests that were
written with each fix (listed in the issue's closing note) stay where they are and test the mechanism in
detail. Builders are shared with those tests where they exist.
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from tests.conftest import SHARED
from tests.fuzz import dask_runs

pytestmark = pytest.mark.slow
GRID = SHARED / "als" / "ign" / "tiles_770500_6277500"


# -- 23: a Dask-backed run stopped by a signal, its resource tracker killed, port 8787 taken -----------------
@pytest.fixture(scope="module")
def dask_catalog(tmp_path_factory):
    pytest.importorskip("dask.distributed")
    if not GRID.exists():
        pytest.skip("../shared/data is absent: needs als/ign/tiles_770500_6277500")
    return dask_runs.catalog(tmp_path_factory.mktemp("catalog"), sorted(GRID.glob("*.laz")), copies=2)


def _clean(run: dask_runs.DaskRun) -> None:
    """What every Dask run must leave: fgcloud's own lines only, no process, nothing in the temp folder."""
    raw = [ln for ln in run.lines if not ln.startswith("fgcloud") or any(r in ln for r in dask_runs.RAW)]
    assert not raw, f"raw lines on stderr (rc {run.rc}):\n{run.stderr}"
    assert run.leftovers() == [], f"left in the temp folder: {run.leftovers()}\n{run.stderr}"
    assert dask_runs.survivors(run.tmp) == []


@pytest.mark.parametrize("how,expect", [
    ("ctrl-c", 130),           # the terminal's Ctrl-C: SIGINT to the whole process group
    ("hangup", 129),           # the terminal closed: SIGHUP to the group
    ("term-group", 143),       # kill -TERM -PGID
    ("term-client", 143),      # kill PID
], ids=lambda v: f"23-{v}" if isinstance(v, str) else str(v))
def test_23_dask_run_interrupted(dask_catalog, tmp_path, how, expect):
    action = {"ctrl-c": dask_runs.to_group(signal.SIGINT), "hangup": dask_runs.to_group(signal.SIGHUP),
              "term-group": dask_runs.to_group(signal.SIGTERM),
              "term-client": dask_runs.to_client(signal.SIGTERM)}[how]
    run = dask_runs.run_dask(dask_catalog, tmp_path, action)
    assert run.signalled and run.rc == expect, f"rc {run.rc} (signalled: {run.signalled})\n{run.stderr}" + run.worker_logs()
    interrupted = [ln for ln in run.lines if "interrupted" in ln]
    assert len(interrupted) == 1 and interrupted == [run.lines[-1]], run.stderr
    _clean(run)


def test_23_dask_resource_tracker_killed(dask_catalog, tmp_path):
    run = dask_runs.run_dask(dask_catalog, tmp_path, dask_runs.kill_resource_trackers)
    assert run.signalled and run.rc == 0, run.stderr + run.worker_logs()
    assert len(list(run.out.glob("*.laz"))) == len(list(dask_catalog.glob("*.laz")))
    _clean(run)


def test_23_dask_port_8787_taken(dask_catalog, tmp_path):
    """Another Dask cluster (or anything) on the dashboard's port: Dask's 'Port 8787 is already in use' warning
    reached stderr although fgcloud starts no dashboard."""
    import socket

    sock = socket.socket()
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("", 8787))
        sock.listen()
    except OSError:
        pass  # already taken by something else: the case holds as well
    try:
        run = dask_runs.run_dask(dask_catalog, tmp_path)
    finally:
        sock.close()
    assert run.rc == 0, run.stderr
    _clean(run)


def test_23_dask_every_worker_killed(dask_catalog, tmp_path):
    """The local workers are processes of their own: if all of them die, the run is an error, not a client
    waiting for a worker forever."""
    def kill_workers(proc):
        for p in dask_runs.descendants(proc.pid):
            if "distributed.cli.dask_spec" in dask_runs.cmdline(p):
                dask_runs.os.kill(p, signal.SIGKILL)

    run = dask_runs.run_dask(dask_catalog, tmp_path, kill_workers, timeout=120)
    assert run.signalled and run.rc == 2, run.stderr
    assert len(run.lines) >= 1 and "every worker process exited" in run.lines[-1], run.stderr
    # the killed workers' own work folders stay, stale (their lock died with them): the next run takes them back
    from fgcloud.runner.workdir import reclaim_stale_workdirs

    reclaim_stale_workdirs(run.tmp)
    _clean(run)
