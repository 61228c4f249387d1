"""``nohup fgcloud ...`` outlives the terminal it was started from: a SIGHUP the command was started ignoring
stays ignored (``signals.install_signal_handlers``); started without it, a hangup stops the command as before
(exit 129, one line). Until session 25 fgcloud put its own handler on SIGHUP over nohup's, and a logout stopped
the run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from tests.conftest import SAMPLE

CLI = [sys.executable, "-c", "from fgcloud.cli.main import main; main()"]


def _catches(pid: int, signum: int) -> bool:
    """Whether the process has a handler on ``signum`` (its /proc status's SigCgt mask)."""
    try:
        status = open(f"/proc/{pid}/status").read()
    except OSError:
        return False
    mask = int(next(ln for ln in status.splitlines() if ln.startswith("SigCgt:")).split()[1], 16)
    return bool(mask >> (signum - 1) & 1)


def started(tmp_path, nohup: bool) -> subprocess.Popen:
    """``fgcloud stats --json -`` waiting for its input on stdin, once fgcloud's handlers are on (SIGTERM's is
    there: a hangup now reaches fgcloud, not the interpreter's start)."""

    def ignore_hangup() -> None:  # what nohup does before it runs the command
        signal.signal(signal.SIGHUP, signal.SIG_IGN)

    proc = subprocess.Popen([*CLI, "stats", "--json", "-"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={**os.environ, "TMPDIR": str(tmp_path)},
                            preexec_fn=ignore_hangup if nohup else None)
    end = time.monotonic() + 60
    while not _catches(proc.pid, signal.SIGTERM):
        assert proc.poll() is None and time.monotonic() < end, "fgcloud did not start"
        time.sleep(0.01)
    return proc


def test_a_hangup_does_not_stop_a_command_started_under_nohup(tmp_path):
    proc = started(tmp_path, nohup=True)
    assert not _catches(proc.pid, signal.SIGHUP)
    os.kill(proc.pid, signal.SIGHUP)
    time.sleep(0.5)
    out, err = proc.communicate(SAMPLE.read_bytes(), timeout=120)
    assert proc.returncode == 0, err
    assert json.loads(out)[0]["points"] == 60653 and not err.strip(), err
    assert list(tmp_path.iterdir()) == []


def test_a_hangup_stops_a_command_started_without_nohup(tmp_path):
    proc = started(tmp_path, nohup=False)
    assert _catches(proc.pid, signal.SIGHUP)
    os.kill(proc.pid, signal.SIGHUP)
    time.sleep(0.5)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 129, err
    assert err.decode().strip().splitlines() == ["fgcloud: interrupted (signal SIGHUP); no output was written"], err
    assert out == b"" and list(tmp_path.iterdir()) == []
