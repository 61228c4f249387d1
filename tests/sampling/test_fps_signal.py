"""``sample --method fps`` stops on a signal that comes during the fpsample call (issue 32: every run killable).

fpsample holds the GIL for the whole call (seconds on a 500,000-point tile), so a signal waited for it; the
call now runs in a child process that the signal kills. The test catches the command inside the call: it
waits for the child to have fpsample loaded, then freezes it (SIGSTOP), so the call cannot end before the
signal, however fast the machine; a command that waited for the call to return would wait forever (the test
gives it 60 s). A command that gets past the call before the test sees it (no child, as before the fix, or
a call too short) fails the test instead of passing it untested.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest

from tests.conftest import REPO
from tests.fuzz.dask_runs import cmdline, descendants

pytestmark = pytest.mark.slow
#: 400,000 uniform points, half of them kept: 10 s of fpsample on a loaded 2-core machine
N_POINTS, RATIO = 400_000, 0.5


def uniform_las(path: Path, n: int = N_POINTS) -> Path:
    header = laspy.LasHeader(point_format=1, version="1.4")
    header.scales, header.offsets = [0.001] * 3, [1000.0, 2000.0, 0.0]
    las = laspy.LasData(header)
    xyz = np.random.default_rng(0).random((n, 3)) * [100.0, 100.0, 20.0]
    las.x, las.y, las.z = xyz[:, 0] + 1000.0, xyz[:, 1] + 2000.0, xyz[:, 2]
    las.write(path)
    return path


def _state(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return None


def _in_fpsample(pid: int) -> bool:
    try:
        return "_fpsample" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def stopped_in_fps_call(tmp_path: Path, signum: int, src: Path | None = None) -> tuple[int, list[str], Path, Path]:
    """Run ``fgcloud sample --method fps`` (a session of its own), freeze its FPS child inside the fpsample call,
    send ``signum`` to the whole group (a terminal's Ctrl-C or hangup; SIGTERM as ``kill -TERM -PGID``);
    (exit code, stderr lines, output folder, work folder)."""
    src = src or uniform_las(tmp_path / "cloud.las")
    out, work, tmp = tmp_path / "out", tmp_path / "work", tmp_path / "tmp"
    for folder in (out, work, tmp):
        folder.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "fgcloud", "sample", "-q", str(src), "-o", str(out / "o.las"),
                             "--method", "fps", "--ratio", str(RATIO), "--tmp-dir", str(work)], cwd=REPO,
                            env=dict(os.environ, TMPDIR=str(tmp)), stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    child = None
    try:
        end = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < end:
            found = [p for p in descendants(proc.pid) if "spatial/fps.py" in cmdline(p) and _in_fpsample(p)]
            if found:
                child = found[0]
                break
            time.sleep(0.005)
        if child is None:
            pytest.fail(f"no FPS child in the fpsample call was seen (exit {proc.poll()}): the call ran in the "
                        f"command itself, or ended first (make the input larger) {proc.stderr.read()[-300:] if proc.poll() is not None else ''}")
        os.kill(child, signal.SIGSTOP)
        while _state(child) not in ("T", "Z", None):
            time.sleep(0.005)
        assert _state(child) == "T", "the FPS child ended before it could be frozen: make the input larger"
        # frozen with fpsample loaded and no result written: inside the call (or in its final sort, a few ms)
        assert not list(work.rglob("indices.npy")), "the FPS call had returned"
        os.killpg(proc.pid, signum)
        try:
            _, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{signal.Signals(signum).name} was not handled in 60 s: it waits for the FPS call")
        assert _state(child) is None, "the FPS child outlived the command"
        return proc.returncode, [ln for ln in err.splitlines() if ln.strip()], out, work
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        if child is not None and _state(child) not in (None, "Z"):
            os.kill(child, signal.SIGKILL)


@pytest.mark.parametrize("signum,code,name", [(signal.SIGINT, 130, "Ctrl-C"), (signal.SIGHUP, 129, "signal SIGHUP")],
                         ids=["ctrl-c", "hangup"])
def test_a_signal_during_the_fps_call_stops_the_command(tmp_path, signum, code, name):
    rc, lines, out, work = stopped_in_fps_call(tmp_path, signum)
    assert rc == code, lines
    assert lines == [f"fgcloud: interrupted ({name}); no output was written"]
    assert list(out.iterdir()) == [] and list(work.iterdir()) == [] and list((tmp_path / "tmp").iterdir()) == []
