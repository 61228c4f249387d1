"""Writing point clouds: atomic outputs, and one writer interface over LAS, LAZ and PLY.

An output is first written to a temporary file in the target's folder (``mkstemp``: a fresh
name, ``O_EXCL``, never a planted symlink) and moved onto the target only when the whole run
succeeded, so a failed or interrupted run leaves no partial file. Without ``--force`` the move
refuses to replace a file that appeared during the run (a hard link, which fails if the name
exists), so two runs writing the same target cannot silently lose one result. Writing to ``-``
goes through the same temporary file, copied to stdout at the end.

While a run writes, it holds an ``flock`` on each of its temporary files; a later run removes
temporary files nobody holds (left by a SIGKILL) from the folders it writes into.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Protocol

import laspy
import numpy as np

from fgcloud.errors import InputError, OptionError, OutputError
from fgcloud.io.laswriter import AddedDimension, LasSink
from fgcloud.io.layout import Layout
from fgcloud.io.ply import PlyWriter
from fgcloud.io.provenance import stamp
from fgcloud.io.reader import STDIO, PointCloud

FORMATS = ("las", "laz", "ply")
PART_PREFIX = ".fgcloud-"
PART_SUFFIX = ".part"
#: mkstemp's names: the prefix, 8 characters of [a-z0-9_], the suffix (nothing else is ever removed)
_PART_NAME = re.compile(r"^\.fgcloud-[a-z0-9_]{8}\.part$")
#: name rules for added dimensions: what an Extra Bytes struct can hold
MAX_DIM_NAME = 32


class PointSink(Protocol):
    def write_points(self, points: laspy.ScaleAwarePointRecord) -> None: ...

    def close(self) -> None: ...


def format_for(target: str | Path, default: str) -> str:
    """Output format from the target's extension (``.las``/``.laz``/``.ply``), else ``default``."""
    if str(target) == STDIO:
        return "laz" if default == "laz" else "las"  # streams carry LAS/LAZ only
    if str(target).lower().endswith(".copc.laz"):
        return "copc"
    suffix = Path(str(target)).suffix.lower().lstrip(".")
    return suffix if suffix in FORMATS else default


def check_suffix(target: str | Path) -> None:
    """Point outputs are .las, .laz or .ply (or ``-``): another suffix is refused, not written as LAZ."""
    if str(target) == STDIO:
        return
    suffix = Path(str(target)).suffix.lower().lstrip(".")
    if suffix not in FORMATS:
        raise OutputError(f"{target}: the output's suffix says no point format: give it .las, .laz, .copc.laz or "
                          ".ply (or -o - for stdout)")


@dataclass(frozen=True)
class OutputHeader:
    """What an output file is written from.

    ``layout`` is the input's header and VLRs as stored; ``header`` the laspy header whose point
    format (the input's plus ``added``) the records carry.
    """

    layout: Layout
    header: laspy.LasHeader
    added: tuple[AddedDimension, ...] = ()

    @property
    def point_format(self) -> laspy.PointFormat:
        return self.header.point_format


def dimension_names(cloud: PointCloud) -> list[str]:
    """Every dimension the input has: the standard ones, and every extra-bytes struct of every
    Extra Bytes VLR (laspy sees only the first VLR's)."""
    names = list(cloud.header.point_format.dimension_names)
    try:
        packed = cloud.header.point_format.dtype().names
    except ValueError as exc:  # an Extra Bytes name repeating another, or a standard one's: laspy builds no dtype
        raise InputError(f"{cloud.name}: its Extra Bytes VLR repeats a dimension name ({exc}); its points cannot be "
                         "read as named fields") from None
    # laspy's packed fields (bit_fields, classification_flags, raw_classification) are names too
    names += [n for n in packed if n not in names]
    return names + [n for n in cloud.layout.extra_names() if n not in names]


def check_new_dimensions(cloud: PointCloud, added: Sequence[AddedDimension], hint: str = "") -> None:
    """Refuse to add a dimension whose name the input already uses, or that no reader could name."""
    taken = {n.lower() for n in dimension_names(cloud)}
    seen: set[str] = set()
    for dim in added:
        name = dim.name
        if not name or len(name.encode("ascii", "replace")) > MAX_DIM_NAME or not name.isascii() or not name.isprintable():
            raise OptionError(f"dimension name {name!r}: must be 1 to {MAX_DIM_NAME} printable ASCII characters")
        if name.lower() in taken:
            raise OptionError(f"{cloud.name}: already has a dimension {name!r}; fgcloud does not overwrite a "
                              f"dimension it was not asked to{hint}")
        if name.lower() in seen:
            raise OptionError(f"dimension {name!r} is added twice")
        seen.add(name.lower())
    if added and cloud.layout.extra_problem:
        raise OptionError(f"{cloud.name}: cannot add dimensions ({', '.join(d.name for d in added)}): "
                          f"{cloud.layout.extra_problem}, so new ones could not be described truthfully")


def output_header(cloud: PointCloud, added: Sequence[AddedDimension] = (), hint: str = "") -> OutputHeader:
    """The header of an output holding ``cloud``'s points plus the ``added`` dimensions."""
    import copy

    check_new_dimensions(cloud, added, hint)
    header = copy.deepcopy(cloud.header)
    if added:
        header.add_extra_dims([laspy.ExtraBytesParams(name=d.name, type=d.dtype, description=d.description[:31])
                               for d in added])
    return OutputHeader(cloud.layout, header, tuple(added))


def open_sink(dest: BinaryIO, out: OutputHeader, fmt: str) -> PointSink:
    """A writer for ``fmt`` (las/laz/ply/copc) on the open, seekable binary file ``dest``."""
    if fmt == "ply":
        return PlyWriter(dest, out.header)
    if fmt == "copc":
        from fgcloud.io.copc import CopcSink

        return CopcSink(dest, out)
    return LasSink(dest, out.layout, out.point_format, out.added, compress=fmt == "laz")


@dataclass(frozen=True)
class Target:
    """One path a command writes, and what kind of file it is.

    ``option`` is how the user named it (``--report``, ``--plot``; empty for ``-o``), so that an
    error reads as the command line did. ``kind`` decides the suffix: ``points`` (.las, .laz,
    .copc.laz, .ply), ``png`` (a plot or preview), ``report`` (JSON: any name but a point cloud's or
    an image's).
    """

    path: str
    option: str = ""
    kind: str = "points"

    @property
    def label(self) -> str:
        return f"{self.option} {self.path}" if self.option else self.path


IMAGE_SUFFIXES = (".png",)


def check_kind(target: Target) -> None:
    """Refuse a name whose suffix says another kind of file than the one written there."""
    if target.path == STDIO:
        return  # whether an option may go to stdout is the option's own rule
    name = target.path.lower()
    if target.kind == "points":
        check_suffix(target.path)
    elif target.kind == "png" and not name.endswith(".png"):
        raise OutputError(f"{target.label}: a PNG image: give a .png file name")
    elif target.kind == "report" and (Path(name).suffix.lstrip(".") in FORMATS or name.endswith(IMAGE_SUFFIXES)):
        raise OutputError(f"{target.label}: the report is JSON, the name says a point cloud or an image: give it "
                          "a .json name")


def check_outputs(targets: Sequence[Target], inputs: Sequence[PointCloud | str | os.PathLike], force: bool,
                  beside: Sequence[str | Path] = ()) -> None:
    """The one check of every path a run writes, before any work: each passes :func:`check_target`,
    no two (nor one and a ``beside`` output checked where it is written, such as a catalog's folder)
    are the same file, and each has its kind's suffix. ``inputs`` are opened clouds or paths."""
    for target in targets:
        check_target(target.path, inputs, force, target.option)
    check_distinct([t.path for t in targets] + [str(b) for b in beside])
    for target in targets:
        check_kind(target)


def _identities(inputs: Sequence[PointCloud | str | os.PathLike]) -> set[tuple[int, int]]:
    """(device, inode) of every input: an opened cloud's own, or a path's (through symlinks and ``..``)."""
    found = set()
    for source in inputs:
        if not isinstance(source, (str, os.PathLike)):
            if source.identity is not None:
                found.add(source.identity)
            continue
        try:
            st = os.fstat(0) if str(source) == STDIO else os.stat(source)
        except OSError:
            continue  # a missing input is the reader's error to report
        if stat.S_ISREG(st.st_mode):
            found.add((st.st_dev, st.st_ino))
    return found


def check_target(target: str | Path, inputs: Sequence[PointCloud | str | os.PathLike], force: bool,
                 what: str = "") -> None:
    """Refuse to overwrite an input (by device and inode, also through stdin/stdout redirections,
    symbolic links, ``..`` and hard links), a symbolic link, a node that is not a regular file, or
    an existing output without ``force``. ``inputs`` are opened clouds or paths."""
    identities = _identities(inputs)
    if str(target) == STDIO:
        st = os.fstat(1)
        if stat.S_ISREG(st.st_mode) and (st.st_dev, st.st_ino) in identities:
            raise OutputError("-: standard output is an input file; refusing to overwrite it")
        return
    label = f"{what} {target}" if what else str(target)
    if not str(target).strip():  # Path("") is the current folder
        raise OutputError(f"{label!r}: an empty output path; give a file, a folder, or - for stdout")
    path = Path(target)
    if path.is_symlink():
        # replacing the link would surprise whoever made it, and a plotting library writes through it
        raise OutputError(f"{label}: is a symbolic link; fgcloud neither writes through nor replaces one: give the "
                          "file's own path")
    if path.exists():
        st = path.stat()
        if (st.st_dev, st.st_ino) in identities:
            raise OutputError(f"{label}: refusing to overwrite an input file")
        if not stat.S_ISREG(st.st_mode) and not stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{label}: not a regular file (a device or FIFO); fgcloud writes files: use -o - and "
                              "redirect stdout instead")
    if path.is_dir():
        raise OutputError(f"{label}: is a directory; give a file name")
    if path.exists() and not force:
        raise OutputError(f"{label}: exists; use --force to overwrite it")
    if not path.parent.exists():
        raise OutputError(f"{label}: folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK | os.X_OK):
        raise OutputError(f"{label}: folder {path.parent} is not writable")
    _probe(path.parent, label)


def _probe(folder: Path, label: str) -> None:
    """Create and remove a file in ``folder``: ``os.access`` says yes to root everywhere (``/proc``, ``/sys``, a
    read-only mount), and a side output (``--preview``, ``--dtm``) that fails after the points were committed
    broke "all outputs or none"."""
    import tempfile

    from fgcloud.signals import native_section

    with native_section():  # a stop signal waits until the probe is gone
        try:
            fd, probe = tempfile.mkstemp(prefix=".fgcloud-", suffix=".part", dir=folder)
        except OSError as exc:
            raise OutputError(f"{label}: cannot write in folder {folder}: {exc.strerror or exc}") from None
        os.close(fd)
        os.unlink(probe)


def check_distinct(targets: Sequence[str | Path | None]) -> None:
    """Refuse two outputs of one run (points, rejected points, report, preview) on the same file."""
    seen: dict[str, str] = {}
    if sum(t is not None and str(t) == STDIO for t in targets) > 1:  # two files one after the other on stdout
        raise OptionError("-: given as two outputs of the same run (standard output holds one)")
    for t in targets:
        if t is None or str(t) == STDIO:
            continue
        key = os.path.realpath(t)
        if key in seen:
            raise OptionError(f"{t}: given as two outputs of the same run ({seen[key]} and {t})")
        seen[key] = str(t)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def reclaim_stale_parts(folder: str | Path) -> int:
    """Remove fgcloud temporary outputs in ``folder`` that no running fgcloud holds; their count."""
    removed = 0
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return 0
    for entry in entries:
        if not _PART_NAME.match(entry.name):
            continue
        try:
            fd = os.open(entry.path, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)  # held by a live run
            continue
        try:
            st = os.fstat(fd)
            if stat.S_ISREG(st.st_mode) and st.st_uid == os.getuid():
                os.unlink(entry.path)
                removed += 1
        except OSError:
            pass
        finally:
            os.close(fd)
    return removed


@contextlib.contextmanager
def naming_write_errors(target: str) -> Iterator[None]:
    """Failures while writing ``target`` (disk full, a lazrs I/O error) as errors naming it."""
    try:
        yield
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, "<stdout>" if target == STDIO else target) from None
    except (KeyboardInterrupt, SystemExit, GeneratorExit):
        raise
    except Exception as exc:  # lazrs.LazrsError wraps the I/O error it met
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise OutputError(f"{target}: cannot write: {message}") from None


@dataclass
class _Pending:
    target: str
    tmp: Path
    file: BinaryIO
    sink: PointSink | None


class OutputSet:
    """Several outputs written together and committed together.

    ``open`` returns a sink on a temporary file beside each target, ``add_text`` a small text
    output (the report); leaving the ``with`` block normally closes every sink and moves every
    temporary file onto its target (or copies it to stdout); leaving it by an exception,
    KeyboardInterrupt included, deletes them all, so a failed run leaves no output at all.
    """

    def __init__(self, force: bool = False) -> None:
        self.force = force
        self._pending: list[_Pending] = []
        self._reclaimed: set[str] = set()

    def _temp(self, target: str) -> _Pending:
        """A temporary file for ``target``, already in ``_pending`` (where ``__exit__`` removes it). A stop
        signal that arrives while it is made waits until it is listed: raised between ``mkstemp`` and the
        listing, it left a ``.part`` file behind (seen once in the signal tests)."""
        from fgcloud.signals import native_section

        folder = None if target == STDIO else str(Path(target).absolute().parent)
        if folder is not None and folder not in self._reclaimed:
            reclaim_stale_parts(folder)
            self._reclaimed.add(folder)
        with native_section():
            fd, name = tempfile.mkstemp(prefix=PART_PREFIX, suffix=PART_SUFFIX, dir=folder)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # before a run beside this one may reclaim it
                file = os.fdopen(fd, "w+b")
            except BaseException:
                os.close(fd)
                os.unlink(name)
                raise
            item = _Pending(target, Path(name), file, None)
            self._pending.append(item)
        mode = 0o666 & ~_umask()  # mkstemp makes 0600 files; outputs get the usual mode...
        if target != STDIO and self.force and os.path.exists(target):
            mode = stat.S_IMODE(os.stat(target).st_mode)  # ...or that of the file they replace
        os.fchmod(file.fileno(), mode)
        return item

    def open(self, target: str | Path, out: OutputHeader, fmt: str) -> PointSink:
        item = self._temp(str(target))
        try:
            item.sink = open_sink(item.file, stamp(out), fmt)  # provenance: what wrote it (io/provenance.py)
        except OutputError as exc:  # a format that cannot hold these points (COPC and waveforms): name the file
            raise OutputError(f"{target}: {exc}") from None
        return item.sink

    def add_text(self, target: str | Path, text: str) -> None:
        """A text output (a JSON report) committed with the point outputs."""
        self.add_bytes(target, text.encode())

    def add_bytes(self, target: str | Path, data: bytes) -> None:
        """A whole output given as bytes (a report, a PNG preview), committed with the others."""
        self._temp(str(target)).file.write(data)

    def __enter__(self) -> OutputSet:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                for item in self._pending:
                    with naming_write_errors(item.target):
                        if item.sink is not None:
                            item.sink.close()
                        item.file.flush()
                        os.fsync(item.file.fileno())
                self._commit()
        finally:
            from fgcloud.signals import native_section

            with native_section():  # a second stop signal waits until every temporary file is gone
                for item in self._pending:
                    discard = getattr(item.sink, "discard", None)
                    if discard is not None:  # a sink's own work files (COPC's spool), on success or failure
                        discard()
                    item.file.close()
                    item.tmp.unlink(missing_ok=True)

    def _commit(self) -> None:
        from fgcloud.signals import finishing

        finishing()  # the run is done: a Ctrl-C now must not leave half of the outputs committed
        done: list[str] = []
        try:
            for item in self._pending:
                if item.target == STDIO:
                    continue
                _move(item.tmp, item.target, self.force)
                done.append(item.target)
        except BaseException:
            if not self.force:  # every committed file is new: take them back
                for target in done:
                    Path(target).unlink(missing_ok=True)
            raise
        for item in self._pending:
            if item.target == STDIO:
                item.file.seek(0)
                with naming_write_errors(STDIO):
                    shutil.copyfileobj(item.file, sys.stdout.buffer, 1 << 20)
                    sys.stdout.buffer.flush()


def _move(tmp: Path, target: str, force: bool) -> None:
    """Put ``tmp`` at ``target``: replace it with ``force``, else only if the name is still free."""
    if force:
        os.replace(tmp, target)
        return
    try:
        os.link(tmp, target)
    except FileExistsError:
        raise OutputError(f"{target}: appeared while this run was writing it (another run?); "
                          "nothing was overwritten; use --force to replace it") from None
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
            raise
        # no hard links on this filesystem: reserve the name exclusively, then replace it
        try:
            os.close(os.open(target, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        except FileExistsError:
            raise OutputError(f"{target}: appeared while this run was writing it (another run?); "
                              "nothing was overwritten; use --force to replace it") from None
        os.replace(tmp, target)
        return
    tmp.unlink()


@contextlib.contextmanager
def write_cloud(target: str | Path, out: OutputHeader, fmt: str, force: bool = False) -> Iterator[PointSink]:
    """Open one atomic point writer on ``target``; the file appears only if the block succeeds."""
    with OutputSet(force) as outputs:
        yield outputs.open(target, out, fmt)


def convert_records(points: laspy.ScaleAwarePointRecord, header: OutputHeader) -> laspy.ScaleAwarePointRecord:
    """The same points in ``header``'s point format: every input byte kept as the record's prefix,
    the added dimensions (zero) after it."""
    pf = header.point_format
    if points.point_format == pf:
        return points
    out = laspy.ScaleAwarePointRecord.zeros(len(points), point_format=pf, scales=header.header.scales,
                                            offsets=header.header.offsets)
    width = points.array.dtype.itemsize
    out.array.view(np.uint8).reshape(len(points), -1)[:, :width] = \
        np.ascontiguousarray(points.array).view(np.uint8).reshape(len(points), width)
    return out
