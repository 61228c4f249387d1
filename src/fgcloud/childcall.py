"""A native call that holds the GIL for a long time, run in a child process that a stop signal kills.

Python handles a signal on the main thread between bytecodes, so during one long compiled call that holds
the GIL (the cloth simulation filter, fpsample's FPS) a stop signal waits for the call to return, and a
thread does not help: the waiting main thread needs the GIL too. So the call runs as ``python -I SCRIPT
FOLDER ARGS...`` (a script that imports numpy and the library, not fgcloud), started through this file,
with its arrays in and out as .npy files in FOLDER, a folder of the run's work folder. The parent waits,
handling signals, and kills the child when one comes; the child dies with its parent (Linux's parent-death
signal), so a parent killed by SIGKILL (or a joblib worker terminated) leaves no child computing for
minutes. The child's stderr goes to a file of FOLDER (a terminal's Ctrl-C reaches the whole process group,
and a child interrupted in Python code would print a traceback on the terminal); its last line is in the
error when the child fails.

This file is the child's entry point as well (``python -I childcall.py PARENT_PID SCRIPT FOLDER ARGS...``),
so it imports no fgcloud module at its top.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

#: seconds between two looks at a pending stop signal while the child works
POLL_S = 0.1
#: the child's stderr, in its folder
STDERR = "stderr.txt"


@contextlib.contextmanager
def call_folder(workdir: str | os.PathLike[str] | None, prefix: str) -> Iterator[Path]:
    """A fresh folder for one child's arrays: in ``workdir`` (the run's work folder, under ``--tmp-dir``)
    when given, else a work folder of its own; removed at the end of the block."""
    from fgcloud.workdir import WorkFolder

    if workdir is None:
        with WorkFolder() as folder:
            yield folder
        return
    path = Path(tempfile.mkdtemp(prefix=prefix, dir=workdir))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def run_script(script: str | os.PathLike[str], folder: Path, *args: str, what: str,
               env: dict[str, str] | None = None) -> None:
    """Run ``script`` as ``python -I script folder *args`` (through this file) to its end, its stdout dropped
    and its stderr in ``folder``.

    A stop signal kills the child at once (within ``POLL_S``) and comes out of this call. A child that fails
    is an ``FgcloudError`` naming ``what``, its exit code and the last line it printed. ``env`` is added to
    this process's environment for the child."""
    from fgcloud.errors import FgcloudError
    from fgcloud.signals import checkpoint

    with open(folder / STDERR, "wb") as err:
        child = subprocess.Popen([sys.executable, "-I", __file__, str(os.getpid()), os.fspath(script), str(folder),
                                  *args],
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                                 env={**os.environ, **(env or {})})
    try:
        while child.poll() is None:
            try:
                child.wait(POLL_S)
            except subprocess.TimeoutExpired:
                pass
            checkpoint()
    finally:
        if child.poll() is None:  # interrupted: the call stops with us
            child.kill()
            child.wait()
    checkpoint()  # a signal deferred by a native section around this call (a group's Ctrl-C kills the child too)
    if child.returncode != 0:
        lines = (folder / STDERR).read_text(errors="replace").strip().splitlines()
        raise FgcloudError(f"{what} failed (exit {child.returncode})" + (f": {lines[-1].strip()}" if lines else ""))


def _die_with_parent(parent: int) -> None:
    """Have the kernel kill this process when its parent goes (Linux; elsewhere a no-op)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it went before the line above
        os._exit(1)


if __name__ == "__main__":
    import runpy

    _die_with_parent(int(sys.argv[1]))
    sys.argv = sys.argv[2:]  # the script sees: SCRIPT FOLDER ARGS...
    runpy.run_path(sys.argv[0], run_name="__main__")
