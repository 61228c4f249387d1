"""Sanity checks on a raw LAS/LAZ header before laspy parses it.

laspy trusts the header: a file that claims a billion VLRs makes it allocate until the machine
runs out of memory (``bad/garbage_nVariableLength.las``), and a zeroed header size makes it fail
with an unrelated ``ValueError``. These checks read the fixed part of the header (at most 375
bytes) and compare every size it declares with the size of the file, so a broken file is
rejected with a message that says what is wrong before any large allocation happens.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from fgcloud.errors import InputError

_VLR_HEADER_BYTES = 54
_EVLR_HEADER_BYTES = 60
_MIN_HEADER_BYTES = 227  # LAS 1.0-1.2 header size; 1.3 adds 8, 1.4 adds 148 more
# Minimal record size of each point format 0..10 (LAS 1.4 R15, Table 7 onwards).
_RECORD_BYTES = (20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67)


@dataclass(frozen=True)
class RawLasHeader:
    """The fields of a LAS header that decide how much data the file must hold."""

    version: tuple[int, int]
    header_size: int
    offset_to_points: int
    n_vlrs: int
    point_format: int
    compressed: bool
    record_length: int
    point_count: int
    n_evlrs: int
    start_of_first_evlr: int


def read_raw_header(path: Path, file_size: int) -> RawLasHeader:
    """Parse and validate the fixed header of ``path``; raise InputError on any inconsistency."""
    with open(path, "rb") as f:
        raw = f.read(375)
    if len(raw) < _MIN_HEADER_BYTES:
        raise InputError(f"{path}: {len(raw)} bytes is too short for a LAS header (needs 227)")
    if raw[:4] != b"LASF":
        raise InputError(f"{path}: not a LAS/LAZ file (no 'LASF' signature)")
    major, minor = raw[24], raw[25]
    if major != 1 or minor > 4:
        raise InputError(f"{path}: LAS version {major}.{minor} is not supported (1.0 to 1.4 are)")
    (header_size,) = struct.unpack_from("<H", raw, 94)
    offset, n_vlrs = struct.unpack_from("<II", raw, 96)
    fmt_byte = raw[104]
    (record_length,) = struct.unpack_from("<H", raw, 105)
    (count,) = struct.unpack_from("<I", raw, 107)
    n_evlrs = start_evlr = 0
    if minor >= 4 and len(raw) >= 375:
        start_evlr, n_evlrs, count14 = struct.unpack_from("<QIQ", raw, 235)
        count = count14 or count
    if header_size < _MIN_HEADER_BYTES or header_size > file_size:
        raise InputError(f"{path}: corrupt header: header size {header_size} bytes (file has {file_size})")
    if offset < header_size or offset > file_size:
        raise InputError(
            f"{path}: corrupt header: points start at byte {offset}, outside the file ({file_size} bytes)"
        )
    room = offset - header_size
    if n_vlrs * _VLR_HEADER_BYTES > room:
        raise InputError(
            f"{path}: corrupt header: claims {n_vlrs} VLRs but only {room} bytes lie between header and points"
        )
    compressed = bool(fmt_byte & 0x80 or fmt_byte & 0x40)
    point_format = fmt_byte & 0x3F
    if point_format > 10:
        raise InputError(f"{path}: point format {point_format} is not supported (0 to 10 are)")
    if record_length < _RECORD_BYTES[point_format]:
        raise InputError(
            f"{path}: corrupt header: record length {record_length} is below the "
            f"{_RECORD_BYTES[point_format]} bytes of point format {point_format}"
        )
    if not compressed:
        needed = offset + count * record_length
        if needed > file_size:
            held = (file_size - offset) // record_length
            raise InputError(f"{path}: truncated: header declares {count} points, the file holds {held}")
    if n_evlrs and start_evlr + n_evlrs * _EVLR_HEADER_BYTES > file_size:
        raise InputError(f"{path}: corrupt header: {n_evlrs} EVLRs declared past the end of the file")
    return RawLasHeader(
        version=(major, minor),
        header_size=header_size,
        offset_to_points=offset,
        n_vlrs=n_vlrs,
        point_format=point_format,
        compressed=compressed,
        record_length=record_length,
        point_count=count,
        n_evlrs=n_evlrs,
        start_of_first_evlr=start_evlr,
    )
