"""Opening point-cloud files: one interface over LAS, LAZ, COPC and PLY, read in chunks.

``open_cloud(path)`` sniffs the format from the file's first bytes (not its extension), checks the
header against the file size, and returns a :class:`PointCloud` whose ``chunks()`` iterate over
laspy point records of bounded size. Every failure, including the Rust panics lazrs raises on some
old LAZ files (a ``BaseException``, not an ``Exception``), becomes an :class:`InputError` that
names the file.
"""

from __future__ import annotations

import contextlib
import copy
import os
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import laspy
import numpy as np

from fgcloud.errors import InputError
from fgcloud.io.crs import CrsInfo, crs_info, crs_warnings
from fgcloud.io.layout import Layout, layout_from_laspy, read_layout
from fgcloud.io.ply import read_ply
from fgcloud.signals import Interrupted, stop_signal

STDIO = "-"
DEFAULT_CHUNK = 1_000_000


@contextlib.contextmanager
def native_stderr() -> Iterator[None]:
    """Keep what native code writes on file descriptor 2 (Rust's panic hook prints three lines
    there before lazrs raises) off the terminal; anything else it wrote is passed on."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield
        return
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            text = captured.read().decode("utf-8", "replace")
            if text and "panicked at" not in text and "RUST_BACKTRACE" not in text:
                sys.stderr.write(text)


@contextlib.contextmanager
def reraise_as_input_error(name: str, what: str = "cannot read") -> Iterator[None]:
    """Turn any failure of a decoder into an InputError naming the file.

    ``BaseException`` is caught on purpose: lazrs raises ``pyo3_runtime.PanicException``, which
    derives from it. Interrupts and exits pass through untouched.
    """
    try:
        with native_stderr():
            yield
    except (KeyboardInterrupt, SystemExit, GeneratorExit, InputError, Interrupted):
        raise
    except MemoryError:
        raise InputError(f"{name}: {what}: out of memory while decoding (corrupt header?)") from None
    except BaseException as exc:  # noqa: BLE001 - see docstring
        if stop_signal() is not None:  # lazrs turned the interruption into its own error: it is the interruption
            raise Interrupted(stop_signal()) from None
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{name}: {what}: {message}") from None


@dataclass
class PointCloud:
    """One opened input file.

    Attributes
    ----------
    name : str
        What messages call the file (its path, or ``<stdin>``).
    path : Path
        Where the bytes are (a temporary copy for stdin).
    format : str
        ``las``, ``laz`` or ``ply`` (COPC is read as LAZ).
    header : laspy.LasHeader
        The file's header as laspy parses it (point format, scales, offsets, CRS); a PLY file gets
        a synthetic LAS 1.4 header.
    layout : Layout
        The header, VLRs and EVLRs as stored, validated (what outputs are written from).
    warnings : list[str]
        One-line notes about the file that a user should see (the CLI prints them).
    """

    name: str
    path: Path
    format: str
    header: laspy.LasHeader
    layout: Layout
    warnings: list[str] = field(default_factory=list)
    #: (device, inode) of the file the points come from (for stdin: the file behind it, if any)
    identity: tuple[int, int] | None = None
    #: the format an output of unknown extension (or ``-o -``) gets: this file's, or that of the
    #: file a pipeline's intermediate stands for
    output_format: str = ""
    _ply_points: laspy.ScaleAwarePointRecord | None = field(default=None, repr=False)
    _temp: object | None = field(default=None, repr=False)  # the WorkFolder holding a copy of stdin

    def __post_init__(self) -> None:
        self.output_format = self.output_format or self.format

    @property
    def point_count(self) -> int:
        return int(self.header.point_count)

    @property
    def crs(self) -> CrsInfo:
        return crs_info(self.header)

    @property
    def is_copc(self) -> bool:
        return any(v.user_id == "copc" for v in self.header.vlrs)

    @property
    def direct_records(self) -> bool:
        """True if the file's point records can be read in place (uncompressed, standard layout)."""
        return self.format == "las" and self.layout.record_length == self.header.point_format.size

    @property
    def in_memory(self) -> bool:
        """True if the points are held in memory (PLY), so passes over them never read the file again."""
        return self._ply_points is not None

    def chunks(self, chunk_size: int = DEFAULT_CHUNK) -> Iterator[laspy.ScaleAwarePointRecord]:
        """Yield the points in file order, ``chunk_size`` at a time."""
        if chunk_size < 1:
            raise ValueError("chunk_size must be positive")
        if self._ply_points is not None:
            for start in range(0, len(self._ply_points), chunk_size):
                yield self._ply_points[start : start + chunk_size]
            return
        if self.point_count == 0:
            return
        with reraise_as_input_error(self.name):
            reader = laspy.open(self.path)
        with reader:
            iterator = reader.chunk_iterator(chunk_size)
            seen = 0
            while True:
                with reraise_as_input_error(self.name, f"corrupt point data after {seen} points"):
                    chunk = next(iterator, None)
                if chunk is None or len(chunk) == 0:
                    break
                seen += len(chunk)
                yield chunk
        if seen != self.point_count:
            raise InputError(f"{self.name}: truncated: header declares {self.point_count} points, read {seen}")

    def read_records(self, start: int, count: int) -> np.ndarray:
        """Raw point records ``[start, start+count)`` of an uncompressed file, read in place."""
        assert self.direct_records
        dtype = self.header.point_format.dtype()
        with open(self.path, "rb") as f:
            f.seek(self.layout.offset_to_points + start * dtype.itemsize)
            return np.fromfile(f, dtype=dtype, count=count)

    def record(self, array: np.ndarray) -> laspy.ScaleAwarePointRecord:
        """Wrap a raw structured array of this file's point format as a laspy record."""
        return laspy.ScaleAwarePointRecord(array, self.header.point_format, self.header.scales, self.header.offsets)

    def close(self) -> None:
        if self._temp is not None:
            self._temp.__exit__()
            self._temp = None


def _sniff(path: Path, name: str) -> str:
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic == b"LASF":
        return "las"
    if magic[:3] == b"ply" and (len(magic) < 4 or magic[3:4] in b" \t\r\n"):
        return "ply"
    raise InputError(f"{name}: not a LAS, LAZ or PLY file (starts with {magic!r})")


def _stdin_to_temp(tmp_dir: str | None = None):
    """stdin copied into a locked work folder (removed with it, or reclaimed after a SIGKILL).

    The first bytes are checked before the copy: ``fgcloud stats - < /dev/zero`` must not fill the
    disk before it says that this is not a point cloud.
    """
    from fgcloud.workdir import WorkFolder

    head = sys.stdin.buffer.read(4)
    if not head:
        raise InputError("<stdin>: empty (no data on standard input)")
    if head != b"LASF" and head[:3] != b"ply":
        raise InputError(f"<stdin>: not a LAS, LAZ or PLY stream (starts with {head!r})")
    if head == b"LASF":  # the fixed header, before a byte is copied (LASF and then zeros filled the disk)
        from fgcloud.io.layout import HEADER_BYTES, check_stream_header

        head += sys.stdin.buffer.read(HEADER_BYTES[0] - len(head))
        if len(head) > 25 and head[24] == 1 and head[25] == 4:
            head += sys.stdin.buffer.read(HEADER_BYTES[4] - len(head))
        check_stream_header(head, "<stdin>")
    else:  # a PLY stream: its header (at most 1 MiB, up to end_header) is read and checked before the copy
        from fgcloud.io.ply import check_stream_header as check_ply_header

        head = check_ply_header(head, sys.stdin.buffer, "<stdin>")
    folder = WorkFolder(tmp_dir)
    try:
        path = folder.__enter__() / "stdin.las"
        with open(path, "wb") as out:
            try:
                out.write(head)
                shutil.copyfileobj(sys.stdin.buffer, out, 1 << 20)
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror, f"{path} (the copy of stdin)") from None
    except BaseException:
        folder.__exit__()
        raise
    return folder, path


def _chunks_past_count(path: Path, layout: Layout, name: str) -> list[str]:
    """LAZ's form of records past the header's count (``io.layout`` says the LAS one): the chunk table may list
    one chunk more than a count in fixed-size chunks needs (an empty last one, from some writers); one that
    holds at least its raw first point holds points that are not read."""
    import struct

    laszip = next((v for v in layout.vlrs if v.is_laszip), None)
    count = layout.point_count
    if not layout.compressed or laszip is None or not count:
        return []
    (chunk_size,) = struct.unpack_from("<I", laszip.data, 12)
    if chunk_size == 0xFFFFFFFF:  # variable chunks (COPC): the table says each chunk's count, io.layout checks it
        return []
    import lazrs

    with reraise_as_input_error(name, "cannot read its LAZ chunk table"), open(path, "rb") as f:
        f.seek(layout.offset_to_points)
        table = lazrs.read_chunk_table(f, lazrs.LazVlr(laszip.data))  # [(points, bytes)] per chunk
    declared = -(-count // chunk_size)  # chunks the count needs
    past = [size for _, size in table[declared:] if size >= layout.record_length]
    if not past:
        return []
    more = declared * chunk_size - count + len(past) * chunk_size  # the last declared chunk's rest, and the others
    return [f"{name}: its LAZ chunk table holds points past the {count:,} the header declares (up to {more:,} "
            "more); they are not read"]


def open_cloud(source: str | Path, tmp_dir: str | None = None) -> PointCloud:
    """Open and validate one input; ``-`` reads a LAS/LAZ/PLY stream from stdin (copied into a work
    folder under ``tmp_dir``)."""
    temp = None
    identity = None
    if str(source) == STDIO:
        st = os.fstat(0)
        identity = (st.st_dev, st.st_ino) if stat.S_ISREG(st.st_mode) else None
        temp, path = _stdin_to_temp(tmp_dir)
        name = "<stdin>"
    else:
        path = Path(source)
        name = str(source)
        if not path.exists():
            raise InputError(f"{name}: no such file")
        if path.is_dir():
            raise InputError(f"{name}: is a directory, not a point-cloud file")
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"{name}: not a regular file (a FIFO, socket or device): give a file, or '-' and "
                             "redirect it to stdin")
        identity = (st.st_dev, st.st_ino)
    try:
        size = path.stat().st_size
        if size == 0:
            raise InputError(f"{name}: empty file (0 bytes)")
        kind = _sniff(path, name)
        if kind == "ply":
            header, points, notes = read_ply(path, name)
            header.point_count = len(points)
            return PointCloud(name, path, "ply", header, layout_from_laspy(header), notes, identity,
                              _ply_points=points, _temp=temp)
        layout = read_layout(path, size, name)
        with reraise_as_input_error(name, "cannot read header"):
            with laspy.open(path) as reader:
                header = copy.deepcopy(reader.header)
        fmt = "laz" if layout.compressed else "las"
        notes = list(layout.warnings) + _chunks_past_count(path, layout, name)
        cloud = PointCloud(name, path, fmt, header, layout, notes, identity, _temp=temp)
        cloud.warnings.extend(crs_warnings(cloud))
        return cloud
    except BaseException:
        if temp is not None:
            temp.__exit__()
        raise


@contextlib.contextmanager
def open_clouds(sources: list[str | Path], tmp_dir: str | None = None, crop=None,
                skip_outside: bool = False) -> Iterator[list[PointCloud]]:
    """Open several inputs at once (all validated before any work starts) and close them after.

    With ``crop`` (``fgcloud.io.crop.Crop``) the clouds given are the inputs cropped to it
    (``crop_cloud``: copies of the points inside, named and identified as their inputs); with
    ``skip_outside`` the inputs whose header box misses the crop are left out, unread (one at least
    stays, so that an empty crop is reported on it)."""
    if sum(str(s) == STDIO for s in sources) > 1:
        raise InputError("-: standard input can be given only once")
    opened: list[PointCloud] = []
    cropped: list[PointCloud] = []
    try:
        for s in sources:
            opened.append(open_cloud(s, tmp_dir))
        if crop is not None:
            from fgcloud.io.crop import crop_cloud, meets

            chosen = [c for c in opened if meets(c, crop)] if skip_outside else opened
            if not chosen and len(opened) > 1:
                raise InputError(f"no input's header box meets {crop.describe()} ({len(opened)} files)")
            for cloud in chosen or opened[:1]:
                cropped.append(crop_cloud(cloud, crop, tmp_dir))
        yield cropped if crop is not None else opened
    finally:
        for cloud in cropped + opened:
            cloud.close()
