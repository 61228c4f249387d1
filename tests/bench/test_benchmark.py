"""``fgcloud benchmark``: one unit per stage, said in the output; an absent peer reported; total vs its parts."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from fgcloud.bench import common
from fgcloud.cli.main import app
from tests.conftest import SAMPLE

runner = CliRunner()


def bench(*args: str) -> dict:
    res = runner.invoke(app, ["benchmark", *args, "--input", str(SAMPLE), "--repeat", "1", "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_filter_benchmark_reports_an_absent_peer(monkeypatch):
    monkeypatch.setattr(common, "open3d_problem", lambda: "OSError: libusb-1.0.so.0: cannot open shared object file")
    doc = bench("--stage", "filter", "--points", "20000")
    assert doc["unit"] == "s per 1e6 points"
    assert doc["peer"]["status"] == "absent" and "libusb" in doc["peer"]["reason"]
    row = doc["rows"][0]
    assert "open3d_s" not in row and "speedup_vs_open3d" not in row
    assert row["fgcloud_s_per_1e6"] == pytest.approx(row["fgcloud_s"] / row["points"] * 1e6)
    text = runner.invoke(app, ["benchmark", "--stage", "filter", "--points", "20000", "--input", str(SAMPLE),
                               "--repeat", "1"], terminal_width=200)
    assert "peer open3d: absent" in text.output and "s/1e6" in text.output


def test_filter_benchmark_times_the_peer_when_it_imports():
    if not common.have_open3d():
        pytest.skip(f"open3d cannot be imported here: {common.open3d_problem()}")
    doc = bench("--stage", "filter", "--points", "20000")
    row = doc["rows"][0]
    assert doc["peer"]["status"] == "timed"
    assert row["speedup_vs_open3d"] == pytest.approx(row["open3d_s"] / row["fgcloud_s"])
    assert bench("--stage", "filter", "--points", "20000", "--no-peer")["peer"]["status"] == "skipped"


def test_pipeline_benchmark_unit_and_total_against_its_parts():
    doc = bench("--no-peer")
    assert doc["unit"] == "s per 1e5 points" and doc["points"] == 60_653
    for stage, seconds in doc["seconds"].items():
        assert doc["seconds_per_1e5"][stage] == pytest.approx(seconds / doc["points"] * 1e5)
    check = doc["total_check"]
    assert check["parts"] == ["read", "prepare", "network", "write"]
    assert check["sum_s"] == pytest.approx(sum(doc["seconds"][k] for k in check["parts"]))
    assert check["total_s"] == doc["seconds"]["total"]
    expected = "beyond their sum" if check["total_s"] >= check["sum_s"] else "overlap"
    assert expected in check["note"]


def test_memory_sampling_sees_children_started_by_any_thread():
    # Dask's LocalCluster starts its worker processes from the client's event-loop thread
    import os
    import signal
    import subprocess
    import sys
    import time

    from fgcloud.bench.memory import children

    # the child lives until it is killed, so a slow start cannot make it come and go between two looks
    code = ("import subprocess, threading\n"
            "t = threading.Thread(target=lambda: subprocess.run(['sleep', '600'])); t.start(); t.join()")
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.monotonic() + 120  # a guard against a hang, not a bound on the start-up
        while not children(proc.pid) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert len(children(proc.pid)) == 1
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the python process and its sleep
        proc.wait()


def test_every_stage_runs_more_than_once():
    """The default run (all stages, --repeat 3) used to stop at the second write: its file was already there."""
    res = runner.invoke(app, ["benchmark", "--input", str(SAMPLE), "--repeat", "2", "--json", "--compile", "off"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert all(len(doc["runs"][stage]) == 2 for stage in ("read", "prepare", "network", "write", "total"))
