"""Writing point clouds: atomic outputs, and one writer interface over LAS, LAZ and PLY.

An output is first written to a temporary file in the target's folder and renamed over the
target only when the whole run succeeded, so a failed or interrupted run leaves no partial file.
Writing to ``-`` goes through the same temporary file, copied to stdout at the end.
"""

from __future__ import annotations

import contextlib
import copy
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import BinaryIO, Protocol

import laspy
from laspy.vlrs.vlrlist import VLRList

from fgcloud.errors import OutputError
from fgcloud.io.ply import PlyWriter
from fgcloud.io.reader import STDIO, PointCloud

FORMATS = ("las", "laz", "ply")
_COPC_USER_ID = "copc"


class PointSink(Protocol):
    def write_points(self, points: laspy.ScaleAwarePointRecord) -> None: ...

    def close(self) -> None: ...


def format_for(target: str | Path, default: str) -> str:
    """Output format from the target's extension (``.las``/``.laz``/``.ply``), else ``default``."""
    if str(target) == STDIO:
        return "laz" if default == "laz" else "las"  # streams carry LAS/LAZ only
    suffix = Path(str(target)).suffix.lower().lstrip(".")
    return suffix if suffix in FORMATS else default


_UNREGISTERED = "Un-registered ExtraBytes"  # laspy's description of bytes no ExtraBytes VLR describes


class _FaithfulHeader(laspy.LasHeader):
    """A LasHeader whose ExtraBytes VLR leaves un-registered extra bytes un-registered.

    laspy names the bytes of a record that no ExtraBytes struct describes ``ExtraBytes`` and, on
    writing, describes them as data type 0 with the byte count in the ``options`` field; on
    reading it takes those bits for the scale/offset flags and fails (IGN's
    ``test_pdalfail_*.laz`` has 13 such bytes). Leaving them undescribed, as in the input,
    round-trips exactly.
    """

    def _sync_extra_bytes_vlr(self) -> None:
        super()._sync_extra_bytes_vlr()
        for vlr in self._vlrs.get("ExtraBytesVlr"):
            vlr.extra_bytes_structs = [
                s for s in vlr.extra_bytes_structs if s.description.rstrip(b"\0").decode() != _UNREGISTERED
            ]
            if not vlr.extra_bytes_structs:
                self._vlrs.extract("ExtraBytesVlr")


def output_header(header: laspy.LasHeader) -> laspy.LasHeader:
    """A copy of an input header fit for writing a new file with the same points.

    COPC's info VLR and hierarchy EVLR describe the input's byte layout, which a rewritten file
    does not have, so they are dropped (the output is plain LAZ); every other VLR/EVLR stays.
    """
    out = copy.deepcopy(header)
    out.__class__ = _FaithfulHeader
    out.vlrs = VLRList([v for v in out.vlrs if v.user_id != _COPC_USER_ID])
    if out.evlrs is not None:
        out.evlrs = VLRList([v for v in out.evlrs if v.user_id != _COPC_USER_ID])
    return out


class _LasSink:
    def __init__(self, dest, header: laspy.LasHeader, compress: bool) -> None:
        self._dest = dest
        self._evlrs = header.evlrs if header.evlrs is not None and header.version.minor >= 4 else None
        # laspy cannot write LAS 1.0; its 227-byte header is laid out exactly like 1.1's, so the
        # file is written as 1.1 and the minor version byte (offset 25) is set back on close.
        self._as_1_0 = header.version.major == 1 and header.version.minor == 0
        if self._as_1_0:
            header = copy.deepcopy(header)
            header.version = laspy.header.Version(1, 1)
        self._writer = laspy.LasWriter(dest, header=header, do_compress=compress, closefd=False)

    def write_points(self, points: laspy.ScaleAwarePointRecord) -> None:
        self._writer.write_points(points)

    def close(self) -> None:
        if self._evlrs:
            self._writer.write_evlrs(self._evlrs)
        self._writer.close()
        if self._as_1_0:
            end = self._dest.tell()
            self._dest.seek(25)
            self._dest.write(b"\x00")
            self._dest.seek(end)


def open_sink(dest, header: laspy.LasHeader, fmt: str) -> PointSink:
    """A writer for ``fmt`` (las/laz/ply) on the open binary file ``dest``."""
    if fmt == "ply":
        return PlyWriter(dest, header)
    return _LasSink(dest, header, compress=fmt == "laz")


def check_target(target: str | Path, inputs: Sequence[PointCloud], force: bool) -> None:
    """Refuse to overwrite an input, or an existing output without ``force``."""
    if str(target) == STDIO:
        return
    path = Path(target)
    for cloud in inputs:
        if cloud.name != "<stdin>" and path.exists() and os.path.samefile(path, cloud.path):
            raise OutputError(f"{target}: refusing to overwrite an input file")
    if path.is_dir():
        raise OutputError(f"{target}: is a directory; give a file name")
    if path.exists() and not force:
        raise OutputError(f"{target}: exists; use --force to overwrite it")
    if not path.parent.exists():
        raise OutputError(f"{target}: folder {path.parent} does not exist")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class OutputSet:
    """Several outputs written together and committed together.

    ``open`` returns a sink on a temporary file beside each target; leaving the ``with`` block
    normally closes every sink and renames every temporary file over its target (or copies it to
    stdout); leaving it by an exception, KeyboardInterrupt included, deletes them all, so a failed
    run leaves no output at all.
    """

    def __init__(self) -> None:
        self._open: list[tuple[str, Path, BinaryIO, PointSink]] = []

    def open(self, target: str | Path, header: laspy.LasHeader, fmt: str) -> PointSink:
        folder = None if str(target) == STDIO else Path(target).resolve().parent
        fd, tmp_name = tempfile.mkstemp(prefix=".fgcloud-", suffix=".part", dir=folder)
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600 files; outputs get the usual mode
        dest = os.fdopen(fd, "w+b")
        tmp = Path(tmp_name)
        try:
            sink = open_sink(dest, header, fmt)
        except BaseException:
            dest.close()
            tmp.unlink(missing_ok=True)
            raise
        self._open.append((str(target), tmp, dest, sink))
        return sink

    def __enter__(self) -> OutputSet:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                for _, _, dest, sink in self._open:
                    sink.close()
                    dest.close()
                for target, tmp, _, _ in self._open:
                    if target == STDIO:
                        with open(tmp, "rb") as src:
                            shutil.copyfileobj(src, sys.stdout.buffer, 1 << 20)
                        sys.stdout.buffer.flush()
                    else:
                        os.replace(tmp, target)
        finally:
            for _, tmp, dest, _ in self._open:
                dest.close()
                tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def write_cloud(target: str | Path, header: laspy.LasHeader, fmt: str) -> Iterator[PointSink]:
    """Open one atomic point writer on ``target``; the file appears only if the block succeeds."""
    with OutputSet() as outputs:
        yield outputs.open(target, header, fmt)
