"""A ``--executor dask`` run of the CLI in a subprocess, signalled while its workers compute (issue 32 item 23).

The run is started in a session of its own, so that ``os.killpg`` does what a terminal does on Ctrl-C or
hangup (the signal goes to every process of the foreground group: the client and, unless they are kept
apart, the Dask worker processes and their nannies). The signal is sent when the client reports its first
finished file, so it lands while the other files are being computed; a run that finished anyway fails the
check (``rc 0``) instead of passing without testing anything.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import laspy

from tests.conftest import REPO

#: a line of stderr that no fgcloud run may print, whatever stopped it
RAW = ("Traceback", "Warning:", "warnings.warn", "KeyError", "Error:", "distributed.", "Port 8787")


@dataclass
class DaskRun:
    rc: int
    stderr: str
    tmp: Path
    out: Path
    signalled: bool

    @property
    def lines(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if ln.strip()]

    def worker_logs(self) -> str:
        """The local workers' log files still in the temp folder (a run that was killed leaves them)."""
        return "".join(f"--- {p}\n{p.read_text(errors='replace')[-3000:]}" for p in self.tmp.rglob("workers.log"))

    def leftovers(self) -> list[str]:
        """Whatever the run left in its temp folder (a work folder, Dask's scratch space, a .part file)."""
        return sorted(p.name for p in self.tmp.iterdir())


def catalog(folder: Path, tiles: list[Path], copies: int = 2) -> Path:
    """``copies`` x the tiles side by side (X shifted by 200 m per copy): enough files that the signal lands
    while the workers are busy."""
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(copies * len(tiles)):
        las = laspy.read(tiles[k % len(tiles)])
        las.X = las.X + (k // len(tiles)) * 20_000
        las.write(folder / f"t{k:02d}.laz")
    return folder


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (Linux /proc)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for t in tasks:
            try:
                kids = Path(f"/proc/{p}/task/{t}/children").read_text().split()
            except OSError:
                continue
            for k in map(int, kids):
                out.append(k)
                todo.append(k)
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def run_dask(src: Path, work: Path, action=None, timeout: float = 300.0, args=(), ready=None) -> DaskRun:
    """``fgcloud filter SRC -o OUT --executor dask --scheduler local:2`` with TMPDIR = ``work/tmp``;
    ``action(proc)`` is called once, when the first file is reported done (or, with ``ready``, as soon as
    ``ready(OUT)`` is true)."""
    tmp, out = work / "tmp", work / "out"
    tmp.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, TMPDIR=str(tmp), OMP_NUM_THREADS="1", PYTHONWARNINGS="default",
               PYTHONFAULTHANDLER="1")
    proc = subprocess.Popen([sys.executable, "-m", "fgcloud", "filter", str(src), "-o", str(out), "--executor", "dask",
                             "--scheduler", "local:2", *args], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    lines: list[str] = []
    first = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)
            if "files done" in line:
                first.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    signalled = False
    try:
        deadline = time.monotonic() + timeout
        while proc.poll() is None and not (first.wait(0.05) if ready is None else ready(out)):
            if time.monotonic() > deadline:
                raise TimeoutError("no file done")
            if ready is not None:
                time.sleep(0.002)
        if action is not None and proc.poll() is None:
            action(proc)
            signalled = True
        try:
            proc.wait(timeout=max(deadline - time.monotonic(), 1))
        except subprocess.TimeoutExpired:  # where the client is stuck: faulthandler's dump on SIGABRT
            lines.append(f"(test: no exit after {timeout:g} s; SIGABRT, then SIGKILL)\n")
            os.kill(proc.pid, signal.SIGABRT)
            time.sleep(3)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        reader.join(10)
    # the workers are gone with the client (nothing of the run outlives it)
    return DaskRun(proc.returncode, "".join(lines), tmp, out, signalled)


def first_output(out: Path) -> bool:
    """A worker has renamed its first output into place (the client may not have heard of it yet)."""
    return out.is_dir() and any(p.suffix == ".laz" for p in out.iterdir())


def to_group(signum: int):
    """A terminal's Ctrl-C (SIGINT) or hangup: the signal to the run's whole process group."""
    return lambda proc: os.killpg(proc.pid, signum)


def to_client(signum: int):
    """``kill PID``: the signal to the client alone."""
    return lambda proc: os.kill(proc.pid, signum)


def kill_resource_trackers(proc) -> None:
    """SIGKILL every multiprocessing resource tracker the run started (the client's or a worker's)."""
    found = [p for p in descendants(proc.pid) if "from multiprocessing.resource_tracker import" in cmdline(p)]
    assert found, f"no resource tracker under the run: {[cmdline(p) for p in descendants(proc.pid)]}"
    for p in found:
        os.kill(p, signal.SIGKILL)


def survivors(tmp: Path, wait_s: float = 15.0) -> list[str]:
    """Processes still alive that run with TMPDIR = ``tmp`` (the run's workers, nannies, trackers), after
    giving them ``wait_s`` to go."""
    key = f"TMPDIR={tmp}".encode()
    deadline = time.monotonic() + wait_s
    while True:
        alive = []
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                env = Path(f"/proc/{entry}/environ").read_bytes().split(b"\0")
                state = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if key in env and state != "Z":
                alive.append(f"{entry}: {cmdline(int(entry))[:120]}")
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.2)
