"""Private work folders for spill files, and taking back the ones a killed run left behind.

A work folder is ``fgcloud-XXXXXXXX`` (``mkdtemp``: mode 0700, a fresh name) under ``--tmp-dir``
or the system temp folder. The run that made it holds an ``flock`` on its ``.fgcloud-lock`` file for
as long as it lives: the kernel drops the lock when the process dies, however it dies. So a later
run can tell a stale folder (its lock is free) from a live one and remove it. It only removes
folders of its own user whose name is exactly fgcloud's pattern and that hold that lock file: a
folder a user happened to name ``fgcloud-results`` is never touched.

A stop signal that comes while a folder is being made waits until the folder is known to the
``WorkFolder`` that removes it (``signals.native_section``): raised inside ``mkdtemp`` (after its
``mkdir``, before its return), it left the folder behind, found by a Ctrl-C sent as a run started.
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
import stat
import tempfile
from pathlib import Path

from fgcloud.errors import OptionError
from fgcloud.signals import native_section

PREFIX = "fgcloud-"
LOCK = ".fgcloud-lock"
#: mkdtemp's names: the prefix and 8 characters of [a-z0-9_]
_NAME = re.compile(r"^fgcloud-[a-z0-9_]{8}$")


def make_workdir(base: str | os.PathLike[str] | None = None) -> tuple[Path, int]:
    """A fresh locked work folder and the descriptor holding its lock (close it to release)."""
    if base is not None and not str(base).strip():  # "" is the current folder: --tmp-dir "$T" with T unset
        raise OptionError("--tmp-dir '': empty; give a folder (or leave it out for the system temp folder)")
    folder = Path(tempfile.mkdtemp(prefix=PREFIX, dir=base))
    try:
        fd = os.open(folder / LOCK, os.O_CREAT | os.O_EXCL | os.O_WRONLY | os.O_NOFOLLOW, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return folder, fd


def reclaim_stale_workdirs(base: str | os.PathLike[str] | None = None) -> list[Path]:
    """Remove this user's work folders under ``base`` whose run is gone; the folders removed."""
    root = Path(base) if base is not None else Path(tempfile.gettempdir())
    removed: list[Path] = []
    try:
        entries = list(os.scandir(root))
    except OSError:
        return removed
    uid = os.getuid()
    for entry in entries:
        if not _NAME.match(entry.name):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
        except OSError:
            continue
        if not stat.S_ISDIR(st.st_mode) or st.st_uid != uid:
            continue
        if _is_stale(Path(entry.path), st):
            shutil.rmtree(entry.path, ignore_errors=True)
            removed.append(Path(entry.path))
    return removed


def _is_stale(folder: Path, st: os.stat_result) -> bool:
    try:
        fd = os.open(folder / LOCK, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:  # no lock file: not provably a folder of fgcloud's (or one being made this instant)
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False  # a live run holds it
    finally:
        os.close(fd)
    return True


class WorkFolder:
    """A locked work folder for the length of a ``with`` block (removed at its end)."""

    def __init__(self, base: str | os.PathLike[str] | None = None) -> None:
        self.base = base
        self.path: Path | None = None
        self._fd: int | None = None

    def __enter__(self) -> Path:
        reclaim_stale_workdirs(self.base)
        try:
            with native_section():  # a signal meanwhile is raised once self.path is set, and caught below
                self.path, self._fd = make_workdir(self.base)
        except BaseException:
            self.__exit__()
            raise
        return self.path

    def __exit__(self, *exc) -> None:
        path, fd, self.path, self._fd = self.path, self._fd, None, None
        if path is not None:
            shutil.rmtree(path, ignore_errors=True)
        if fd is not None:
            os.close(fd)
