"""stdin's LAS header is checked before the stream is copied to disk (issue 32, item 11): ``LASF`` and
then zeros was copied until the temp disk was full, then ENOSPC with no path."""

from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import threading
import time

import pytest

from fgcloud.errors import InputError
from fgcloud.io.layout import check_stream_header
from tests.conftest import FIXTURES, shared

CLI = [sys.executable, "-c", "from fgcloud.cli.main import main; main()"]


def feed(stream: bytes, tail: int, tmp_path, command=("stats", "--json", "-")):
    """Run ``fgcloud command`` on ``stream`` then up to ``tail`` zero bytes: (exit code, stderr, seconds, zero
    bytes written before fgcloud stopped reading)."""
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    proc = subprocess.Popen([*CLI, *command], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env=env)
    sent = [0]

    def write():
        try:
            proc.stdin.write(stream)
            block = bytes(1 << 20)
            while sent[0] < tail:
                proc.stdin.write(block)
                sent[0] += len(block)
            proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass

    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    t = time.perf_counter()
    err = proc.stderr.read()
    proc.wait(timeout=120)
    writer.join(10)
    return proc.returncode, err.decode(), time.perf_counter() - t, sent[0]


def test_lasf_and_zeros_is_refused_before_any_copy(tmp_path):
    rc, err, seconds, sent = feed(b"LASF", 400 << 20, tmp_path)
    assert rc == 2 and "<stdin>: not a LAS header" in err and len(err.strip().splitlines()) == 1, err
    assert sent < 64 << 20, f"{sent >> 20} MB of zeros were read before the refusal"
    assert not any(p.name.startswith("fgcloud") for p in tmp_path.iterdir())


def header(minor=2, header_size=None, offset=None, n_vlrs=0, fmt=3, record_length=34, count=10, count14=0):
    size = {4: 375, 3: 235}.get(minor, 227)
    head = bytearray(size)
    head[:4] = b"LASF"
    head[24:26] = bytes((1, minor))
    struct.pack_into("<HIIBHI", head, 94, header_size or size, size if offset is None else offset, n_vlrs, fmt,
                     record_length, count)
    struct.pack_into("<3d", head, 131, 0.01, 0.01, 0.01)
    if minor == 4:
        struct.pack_into("<Q", head, 247, count14)
    return bytes(head)


@pytest.mark.parametrize("head, words", [
    (header(header_size=12), "header size 12"),
    (header(minor=7), "version 1.7"),
    (header(offset=100), "points start at byte 100"),
    (header(n_vlrs=1000), "1000 VLRs"),
    (header(fmt=31), "point format 31"),
    (header(record_length=3), "records of 3 bytes"),
    (header(minor=4, fmt=6, record_length=30, count14=1 << 50), "1,125,899,906,842,624 points"),
    (header()[:100], "records of 0 bytes"),  # the zeros that follow are read as the rest of the header
])
def test_corrupt_stream_headers(head, words):
    # the zeros that follow a stream's first bytes are what fgcloud reads as the rest of its header
    with pytest.raises(InputError, match=re.escape(words)):
        check_stream_header(head + bytes(375 - len(head)), "<stdin>")


def test_a_corrupt_header_on_stdin_is_refused_before_the_copy(tmp_path):
    rc, err, _, sent = feed(header(offset=100), 64 << 20, tmp_path)
    assert rc == 2 and "<stdin>: corrupt header: points start at byte 100" in err, err
    assert len(err.strip().splitlines()) == 1 and sent < 32 << 20


def test_a_stream_shorter_than_a_header(tmp_path):
    rc, err, _, _ = feed(header()[:100], 0, tmp_path)
    assert rc == 2 and "<stdin>: not a LAS header: 100 bytes, needs 227" in err, err


@pytest.mark.parametrize("path", [FIXTURES / "warsaw_small.las", FIXTURES / "1.0_0.las", "io/test1_4.las",
                                  FIXTURES / "test_noepsg_043500_629205_IGN69.laz"], ids=str)
def test_real_streams_still_read(tmp_path, path):
    path = shared(path) if isinstance(path, str) else path
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    res = subprocess.run([*CLI, "stats", "--json", "--no-duplicates", "-"], input=path.read_bytes(),
                         capture_output=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr.decode()
    assert json.loads(res.stdout)[0]["points"] > 0
