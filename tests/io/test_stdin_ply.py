"""A PLY stream on stdin: its header is read (at most 1 MiB) and checked before the stream is copied to disk
(issue #32: `ply` and then zeros must not fill the disk; LAS streams had that check, PLY streams did not)."""

from __future__ import annotations

import subprocess
import sys

import pytest


def stats_of(data: bytes, tmp_path):
    env = {"TMPDIR": str(tmp_path)}
    import os

    res = subprocess.run([sys.executable, "-m", "fgcloud", "stats", "--no-duplicates", "-"], input=data,
                         capture_output=True, timeout=120, env={**os.environ, **env})
    return res.returncode, res.stderr.decode()


def test_ply_then_zeros_without_end_is_refused_at_once(tmp_path):
    """`ply` and then an endless stream: refused after 1 MiB, instead of copying until the disk is full."""
    import os
    import shlex

    cmd = f"(printf 'ply\\n'; cat /dev/zero) | {shlex.quote(sys.executable)} -m fgcloud stats --no-duplicates -"
    res = subprocess.run(["bash", "-c", cmd], capture_output=True, timeout=60, env={**os.environ, "TMPDIR": str(tmp_path)})
    assert res.returncode == 2 and "PLY header larger than 1 MiB" in res.stderr.decode()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("data,words", [
    (b"plyx\nformat ascii 1.0\nend_header\n", "not a valid PLY header"),
    (b"ply\nformat ascii 1.0\nelement face 1\nproperty float x\nend_header\n1\n", "no 'element vertex' line"),
])
def test_a_bad_ply_stream_is_refused_before_it_is_copied(tmp_path, data, words):
    code, err = stats_of(data, tmp_path)
    assert code == 2 and words in err and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []  # no copy of the stream left (and none made for the first case)


def test_a_ply_stream_still_reads(tmp_path):
    ply = (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
           b"end_header\n1 2 3\n4 5 6\n")
    code, err = stats_of(ply, tmp_path)
    assert code == 0, err
