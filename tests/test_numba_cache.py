"""Numba's kernel cache from a read-only install (a wheel in a read-only image, no writable home)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fgcloud import _numba_cache
from tests.conftest import REPO, SAMPLE

SCRIPT = """
mount --bind "$1" "$1" && mount -o remount,ro,bind "$1" || exit 99
export PYTHONPATH="$1" HOME="$1" TMPDIR="$2"
unset NUMBA_CACHE_DIR XDG_CACHE_HOME
shift 2
exec "$@"
"""


def _read_only_run(pkg: Path, tmp: Path, *args) -> subprocess.CompletedProcess:
    return subprocess.run(["unshare", "-m", "sh", "-c", SCRIPT, "sh", str(pkg), str(tmp), sys.executable, "-m",
                           "fgcloud", *map(str, args)], capture_output=True, text=True, timeout=600, cwd=REPO)


def test_commands_run_from_a_read_only_package_and_cache_their_kernels(tmp_path):
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare(1) to mount the package read-only")
    pkg, tmp = tmp_path / "site", tmp_path / "tmp"
    tmp.mkdir()
    shutil.copytree(REPO / "src" / "fgcloud", pkg / "fgcloud", ignore=shutil.ignore_patterns("__pycache__"))
    first = _read_only_run(pkg, tmp, "filter", SAMPLE, "-o", tmp / "a.laz", "-q")
    if first.returncode == 99:
        pytest.skip("no permission for a private read-only bind mount here (unshare -m needs CAP_SYS_ADMIN)")
    assert first.returncode == 0, first.stderr  # before the fix: RuntimeError: cannot cache function '_ranges'
    cache = tmp / f"fgcloud-numba-{os.getuid()}"
    index = sorted(p.relative_to(cache) for p in cache.rglob("*.nbi"))
    assert index, "no kernel was cached"
    assert not list(pkg.rglob("__pycache__"))  # nothing written into the read-only package
    stamps = {p: p.stat().st_mtime_ns for p in cache.rglob("*")}
    second = _read_only_run(pkg, tmp, "filter", SAMPLE, "-o", tmp / "b.laz", "-q")
    assert second.returncode == 0, second.stderr
    assert {p: p.stat().st_mtime_ns for p in cache.rglob("*")} == stamps  # loaded, not compiled again
    assert (tmp / "a.laz").read_bytes() == (tmp / "b.laz").read_bytes()


def test_a_cache_folder_others_can_write_is_never_used(tmp_path, monkeypatch):
    shared_dir = tmp_path / "fgcloud-numba-x"
    shared_dir.mkdir()
    shared_dir.chmod(0o777)  # as another user's pre-made folder in /tmp would be: its pickles could be anyone's
    assert not _numba_cache._own_private_folder(shared_dir)
    mine = tmp_path / "mine" / "numba"
    assert _numba_cache._own_private_folder(mine)
    assert (mine.stat().st_mode & 0o777) == 0o700


def test_a_writable_package_or_a_given_cache_dir_is_left_alone(tmp_path, monkeypatch):
    monkeypatch.setattr(_numba_cache, "PACKAGE", tmp_path)  # a writable package folder
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/somewhere")
    assert _numba_cache.configure() is None and os.environ["NUMBA_CACHE_DIR"] == "/somewhere"
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    assert _numba_cache.configure() is None and "NUMBA_CACHE_DIR" not in os.environ
