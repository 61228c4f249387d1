"""Where numba's compiled-kernel cache goes when the package's own folder cannot take it.

fgcloud's kernels are ``@njit(cache=True)``. numba caches next to the source (``__pycache__``) and
falls back to ``~/.cache/numba``; when neither is writable (a wheel in a read-only image, a user whose
home is not writable) it raises ``RuntimeError: cannot cache function ...`` at import, and every
command would crash. So, before any kernel is defined, ``configure()`` checks the package folder and,
if it is not writable and ``NUMBA_CACHE_DIR`` is unset, points numba at the first usable folder of
``$XDG_CACHE_HOME/fgcloud/numba`` (``~/.cache/fgcloud/numba``) and ``$TMPDIR/fgcloud-numba-UID``.

A cache folder holds pickles that numba loads, so one is used only if it is this user's own and not
writable by anyone else (a folder another user made in /tmp is never used).
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent


def _writable(folder: Path) -> bool:
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".fgcloud-probe-")
    except OSError:
        return False
    os.close(fd)
    os.unlink(name)
    return True


def _own_private_folder(folder: Path) -> bool:
    """``folder`` exists or was made (0700), is a real folder of this user, not group/world-writable."""
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = os.lstat(folder)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o022 and _writable(folder)


def candidates() -> list[Path]:
    out = []
    base = os.environ.get("XDG_CACHE_HOME") or (Path.home() / ".cache" if os.environ.get("HOME") else None)
    if base:
        out.append(Path(base) / "fgcloud" / "numba")
    out.append(Path(tempfile.gettempdir()) / f"fgcloud-numba-{os.getuid()}")
    return out


def configure() -> str | None:
    """Set ``NUMBA_CACHE_DIR`` when the package folder is not writable; the folder chosen, or None."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    if os.access(PACKAGE, os.W_OK) and _writable(PACKAGE):
        return None
    for folder in candidates():
        if _own_private_folder(folder):
            os.environ["NUMBA_CACHE_DIR"] = str(folder)
            import sys

            if "numba" in sys.modules:  # imported before fgcloud: its config was read already
                sys.modules["numba"].config.CACHE_DIR = str(folder)
            return str(folder)
    return None
