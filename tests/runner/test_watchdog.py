"""Every run killable (issue 32, item 8): SIGTERM about 1 s into a command on a degenerate input ends it with
exit 143 and its one line within WITHIN_S, with no output and nothing left in the work folder.

Before the fix ``filter`` on identical points was quadratic and ignored TERM and INT for minutes (the
signal waited for the numba kernel to return), and ``segment`` spent 100 s in a k-d tree that could not
split the stack. The inputs are large enough that the commands are still at work when the signal comes,
on a fast machine too; a run that ends before it fails the test (it would have tested nothing).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest

from tests.conftest import REPO

#: seconds from the signal to the exit: a block of native work, the unwinding and the removal of the spill
WITHIN_S = 10.0
#: seconds after the work folder appears (the command has read its options and started) that the signal is sent
DELAY_S = 1.0


def identical_las(path: Path, n: int) -> Path:
    header = laspy.LasHeader(point_format=1, version="1.4")
    header.scales, header.offsets = [0.001] * 3, [1000.0, 2000.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.full(n, 1000.5), np.full(n, 2000.5), np.full(n, 10.0)
    las.write(path)
    return path


def leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir()]


def sigterm_during(args: list, work: Path, delay: float = DELAY_S) -> tuple[int, str, float]:
    """Run ``fgcloud *args``, send SIGTERM ``delay`` s after ``work`` gets its first entry; (code, stderr, seconds
    from the signal to the exit). Fails when the command ends before the signal."""
    proc = subprocess.Popen([sys.executable, "-m", "fgcloud", *map(str, args), "--tmp-dir", str(work)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        end = time.monotonic() + 120
        while not leftovers(work) and proc.poll() is None and time.monotonic() < end:
            time.sleep(0.02)
        time.sleep(delay)
        if proc.poll() is not None:
            pytest.fail(f"the command ended (exit {proc.returncode}) before the signal: make the input larger "
                        f"({proc.stderr.read()[-300:]})")
        proc.send_signal(signal.SIGTERM)
        sent = time.monotonic()
        try:
            _, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail("SIGTERM was ignored for 120 s")
        if proc.returncode == 0:  # the signal came while the output was committed: too late to stop, by design
            pytest.fail("the signal came during the commit (the run ended whole, exit 0): make the input larger")
        return proc.returncode, err, time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@pytest.fixture(scope="module")
def stack(tmp_path_factory) -> Path:
    """5 x 10^6 identical points: several seconds of work for filter, sample and ground after the fix."""
    return identical_las(tmp_path_factory.mktemp("stack") / "stack.las", 5_000_000)


def check_stopped(tmp_path, args, delay: float = DELAY_S):
    out = tmp_path / "out"
    out.mkdir()
    work = tmp_path / "work"
    work.mkdir()
    code, err, took = sigterm_during([*args[:1], "-q", *args[1:], "-o", out / "o.las"], work, delay)
    assert code == 143, err
    assert took < WITHIN_S, f"the command took {took:.1f} s to stop"
    assert [line for line in err.splitlines() if line.strip()] == [
        "fgcloud: interrupted (signal SIGTERM); no output was written"], err
    assert leftovers(out) == [] and leftovers(work) == []


@pytest.mark.slow
# 2.5 s: in the radius search, after reading and tiling (before the fix: ignored for minutes); at 4 s the run had
# ended on a quiet dev machine; a much faster machine needs a larger stack (the test then fails, saying so)
@pytest.mark.parametrize("delay", [DELAY_S, 2.5])
def test_sigterm_stops_filter_on_identical_points(tmp_path, stack, delay):
    check_stopped(tmp_path, ["filter", stack, "--method", "paper"], delay)


@pytest.mark.slow
@pytest.mark.parametrize("command", [["sample", "--ratio", "0.5"], ["sample", "--method", "fps", "--ratio", "0.1"],
                                     ["ground"]], ids=["ids", "fps", "ground"])
def test_sigterm_stops_a_command_on_identical_points(tmp_path, stack, command):
    if command == ["ground"]:  # 5 x 10^6 points: ground ends 1.3-1.5 s after its work folder, the signal landing
        stack = identical_las(tmp_path / "stack.las", 15_000_000)  # in its commit (exit 0) one run in three
    check_stopped(tmp_path, [command[0], stack, *command[1:]])


@pytest.mark.slow
def test_sigterm_stops_segment_on_identical_points(tmp_path):
    """Also: the prefetch workers stop their native work, so the exit does not abort ("terminate called
    without an active exception", exit -6) in C++ thread pools torn down under them."""
    check_stopped(tmp_path, ["segment", identical_las(tmp_path / "stack.las", 200_000)])
