"""``fgcloud.childcall``: a call in a child process, killed by a stop signal, its folder removed, its failure one line."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fgcloud import childcall
from fgcloud.childcall import call_folder, run_script
from fgcloud.errors import FgcloudError
from fgcloud.spatial import fps
from fgcloud.spatial.sampling import fps_indices

SLEEPER = '''
import sys, time
from pathlib import Path
(Path(sys.argv[1]) / "started").write_text("1")
time.sleep(600)
'''


def _script(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "script.py"
    path.write_text(text)
    return path


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_a_stop_signal_kills_the_child_and_removes_its_folder(tmp_path):
    script = _script(tmp_path, SLEEPER)
    (tmp_path / "work").mkdir()
    seen: dict = {}

    def interrupt_once_started() -> None:
        end = time.monotonic() + 60
        while time.monotonic() < end and not list((tmp_path / "work").glob("*/started")):
            time.sleep(0.01)
        seen["folders"] = list((tmp_path / "work").iterdir())
        kids = Path(f"/proc/{os.getpid()}/task/{threading.main_thread().native_id}/children").read_text().split()
        seen["children"] = [int(k) for k in kids if str(script).encode() in _cmdline(int(k))]  # (not joblib's)
        signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)

    threading.Thread(target=interrupt_once_started, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):  # pytest's own SIGINT handler: Python's default one
        with call_folder(tmp_path / "work", "t-") as folder:
            run_script(script, folder, what="the sleeper")
    assert len(seen["folders"]) == 1, "the child never started"  # (the signal then came after the call)
    assert len(seen["children"]) == 1 and not _alive(seen["children"][0])
    assert list((tmp_path / "work").iterdir()) == []


def test_a_failing_child_is_a_one_line_error_with_its_last_line(tmp_path):
    script = _script(tmp_path, "raise SystemExit('fpsample: bucket tree overflow')\n")
    with pytest.raises(FgcloudError, match=r"^the sleeper failed \(exit 1\): fpsample: bucket tree overflow$"):
        with call_folder(tmp_path, "t-") as folder:
            run_script(script, folder, what="the sleeper")
    assert [p.name for p in tmp_path.iterdir()] == ["script.py"]


def test_fps_in_a_child_is_the_sample_made_here(tmp_path, monkeypatch):
    """The child makes the same call on the same float32 array: the same indices (and a long call does go
    there: the work folder gets its folder)."""
    xyz = np.random.default_rng(3).random((20_000, 3)) * [100.0, 100.0, 20.0]
    m = 6_000
    assert len(xyz) * m > fps.IN_PROCESS_WORK
    made = []

    def spy(script, folder, *args, **kwargs):
        made.append(folder)
        return run_script(script, folder, *args, **kwargs)

    monkeypatch.setattr(childcall, "run_script", spy)  # (fps imports it when it needs it)
    here = fps_indices(xyz, m)
    there = fps_indices(xyz, m, workdir=tmp_path)
    assert len(made) == 1 and made[0].parent == tmp_path
    assert there.dtype == here.dtype == np.int64 and (there == here).all()
    assert list(tmp_path.iterdir()) == []


def test_the_child_dies_with_its_parent(tmp_path):
    """A parent killed by SIGKILL (or a joblib worker terminated) handles no signal: the child must not
    compute on, for minutes, into a folder nobody reads."""
    import subprocess
    import sys

    script = _script(tmp_path, SLEEPER)
    kids: list[int] = []
    parent = subprocess.Popen([sys.executable, "-c", "import sys; from pathlib import Path; "
                               "from fgcloud.childcall import run_script; "
                               f"run_script({str(script)!r}, Path({str(tmp_path)!r}), what='the sleeper')"])
    try:
        end = time.monotonic() + 60
        while not (tmp_path / "started").exists() and time.monotonic() < end:
            time.sleep(0.01)
        kids += [int(k) for t in os.listdir(f"/proc/{parent.pid}/task")
                 for k in Path(f"/proc/{parent.pid}/task/{t}/children").read_text().split()
                 if str(script).encode() in _cmdline(int(k))]
        assert len(kids) == 1, "the child never started"
        parent.kill()
        parent.wait()
        end = time.monotonic() + 10
        while _alive(kids[0]) and time.monotonic() < end:
            time.sleep(0.01)
        assert not _alive(kids[0])
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for kid in kids:
            if _alive(kid):
                os.kill(kid, signal.SIGKILL)
