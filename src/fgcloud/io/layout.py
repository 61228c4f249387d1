"""A LAS/LAZ file's on-disk layout, read and checked byte by byte before laspy parses anything.

laspy trusts the header: a file that claims a billion VLRs makes it allocate until the machine
runs out of memory (``bad/garbage_nVariableLength.las``), a NaN scale reaches ``int(nan)``, an
extra-bytes type 0 of length 0 divides by zero, and lazrs panics on inconsistent LASzip items. And
laspy's writer re-creates VLRs rather than copying them: it keeps only the first Extra Bytes VLR,
truncates 16-character user ids, and rewrites descriptions as ASCII. So fgcloud reads the fixed
header, every VLR and EVLR as raw bytes (:class:`Layout`), validates every size and number that
decides how the file is read, and writes outputs from these bytes (``io/laswriter.py``).

Extra bytes: LAS 1.4 allows one Extra Bytes VLR (LASF_Spec, 4). Real files have several, with
two meanings: IGN/TerraScan pipelines write each VLR for the bytes that follow the previous one's
(``als/ign/las_with_several_extra_byte_bloc.laz``: Deviation, then confidence), and merged files
repeat the same VLR (``als/us/hawaii_*.laz``: OriginId twice over 4 bytes). So the record's extra
bytes are read as the concatenation of every Extra Bytes VLR's structs when that fits the
records, else as the first VLR's alone (what laspy and PDAL read), with a warning; bytes no
struct describes follow the described ones.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgcloud.errors import InputError

VLR_HEADER_BYTES = 54
EVLR_HEADER_BYTES = 60
EB_STRUCT_BYTES = 192
#: header size by minor version (LAS 1.4 R15 Table 3 and its predecessors)
HEADER_BYTES = {0: 227, 1: 227, 2: 227, 3: 235, 4: 375}
#: size of a record of each point format 0..10 without extra bytes
RECORD_BYTES = (20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67)
#: the first LAS minor version that defines each point format
FORMAT_SINCE = (0, 0, 2, 2, 3, 3, 4, 4, 4, 4, 4)
#: numpy type of extra-bytes data types 1..10 (0 = undocumented bytes; 11..30 = deprecated arrays)
EB_TYPES = ("", "u1", "i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f4", "<f8")
EB_TYPE_OF = {np.dtype(t): i for i, t in enumerate(EB_TYPES) if t}
_LASZIP_USER = "laszip encoded"
_LASZIP_RECORD = 22204


@dataclass(frozen=True)
class RawVlr:
    """One VLR (or EVLR) exactly as stored: its header bytes (reserved, user id, record id,
    length, description) and its payload."""

    head: bytes
    data: bytes
    extended: bool = False

    @property
    def user_id(self) -> str:
        return self.head[2:18].split(b"\0")[0].decode("latin-1")

    @property
    def record_id(self) -> int:
        return struct.unpack_from("<H", self.head, 18)[0]

    @property
    def is_extra_bytes(self) -> bool:
        return self.user_id == "LASF_Spec" and self.record_id == 4

    @property
    def is_laszip(self) -> bool:
        return self.user_id == _LASZIP_USER and self.record_id == _LASZIP_RECORD

    @property
    def is_copc(self) -> bool:
        return self.user_id == "copc"

    def with_data(self, data: bytes) -> RawVlr:
        """The same VLR header (every byte but the length) over a new payload."""
        return RawVlr(self.head, data, self.extended)

    def to_bytes(self) -> bytes:
        """The VLR as written: its own header bytes with the length field set to the payload's."""
        head = bytearray(self.head)
        if self.extended:
            struct.pack_into("<Q", head, 20, len(self.data))
        else:
            if len(self.data) > 0xFFFF:
                raise InputError(f"VLR {self.user_id!r} {self.record_id}: {len(self.data)} bytes do not fit a VLR")
            struct.pack_into("<H", head, 20, len(self.data))
        return bytes(head) + self.data

    @classmethod
    def new(cls, user_id: str, record_id: int, description: str, data: bytes, extended: bool = False) -> RawVlr:
        uid = user_id.encode("ascii")[:16].ljust(16, b"\0")
        desc = description.encode("ascii")[:32].ljust(32, b"\0")
        size = struct.pack("<Q", len(data)) if extended else struct.pack("<H", len(data))
        return cls(b"\0\0" + uid + struct.pack("<H", record_id) + size + desc, data, extended)


@dataclass(frozen=True)
class ExtraDimension:
    """One extra-bytes struct: where its bytes lie in the record and how to read them."""

    name: str
    data_type: int
    options: int
    offset: int  # byte offset in the record
    size: int  # bytes
    struct_bytes: bytes  # the 192-byte struct as stored

    @property
    def dtype(self) -> np.dtype | None:
        """numpy type of the values (an array type for the deprecated types 11..30); None for type 0."""
        if self.data_type == 0:
            return None
        base = np.dtype(EB_TYPES[(self.data_type - 1) % 10 + 1])
        count = (self.data_type - 1) // 10 + 1
        return base if count == 1 else np.dtype((base, count))


def eb_struct_size(data_type: int, options: int) -> int:
    """Bytes of one extra-bytes struct's value; 0 for an invalid type."""
    if data_type == 0:
        return options
    if 1 <= data_type <= 30:
        base = np.dtype(EB_TYPES[(data_type - 1) % 10 + 1]).itemsize
        return base * ((data_type - 1) // 10 + 1)
    return 0


def parse_extra_dimensions(vlrs: list[RawVlr] | tuple[RawVlr, ...], first_offset: int, name: str
                           ) -> list[ExtraDimension]:
    """Every extra-bytes struct of every Extra Bytes VLR, in order, from ``first_offset``."""
    dims: list[ExtraDimension] = []
    offset = first_offset
    for vlr in vlrs:
        if not vlr.is_extra_bytes:
            continue
        if len(vlr.data) % EB_STRUCT_BYTES:
            raise InputError(f"{name}: corrupt Extra Bytes VLR: {len(vlr.data)} bytes is not a multiple of 192")
        for k in range(len(vlr.data) // EB_STRUCT_BYTES):
            raw = vlr.data[k * EB_STRUCT_BYTES : (k + 1) * EB_STRUCT_BYTES]
            data_type, options = raw[2], raw[3]
            label = raw[4:36].split(b"\0")[0].decode("latin-1")
            size = eb_struct_size(data_type, options)
            if size == 0:
                what = "type 0 with a length of 0 bytes" if data_type == 0 else f"unknown data type {data_type}"
                raise InputError(f"{name}: corrupt Extra Bytes VLR: dimension {label!r} has {what}")
            dims.append(ExtraDimension(label, data_type, options, offset, size, raw))
            offset += size
    return dims


def new_extra_bytes_struct(label: str, dtype: np.dtype | str, description: str = "") -> bytes:
    """A 192-byte extra-bytes struct for a plain numeric dimension added by fgcloud."""
    dtype = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).itemsize > 1 else np.dtype(dtype)
    data_type = EB_TYPE_OF[dtype]
    raw = bytearray(EB_STRUCT_BYTES)
    raw[2] = data_type
    raw[4:36] = label.encode("ascii").ljust(32, b"\0")
    raw[160:192] = description.encode("ascii")[:31].ljust(32, b"\0")
    return bytes(raw)


def undescribed_structs(n: int, taken: set[str]) -> list[bytes]:
    """Type-0 ("undocumented extra bytes") structs covering ``n`` bytes, 7 at most each, named
    ``undescribed_K`` with K chosen so that no name in ``taken`` (lower case) repeats.

    The byte count lives in ``options`` (LAS 1.4 R15); laspy reads options bits 3 and 4 as the
    scale/offset flags even for type 0, so runs longer than 7 bytes are split.
    """
    out = []
    k = 0
    while n > 0:
        size = min(n, 7)
        while f"undescribed_{k}" in taken:
            k += 1
        taken.add(f"undescribed_{k}")
        raw = bytearray(EB_STRUCT_BYTES)
        raw[3] = size
        raw[4:36] = f"undescribed_{k}".encode().ljust(32, b"\0")
        raw[160:192] = b"bytes no input VLR described".ljust(32, b"\0")
        out.append(bytes(raw))
        n -= size
        k += 1
    return out


@dataclass(frozen=True)
class Layout:
    """The raw header, VLRs and EVLRs of a LAS/LAZ file, and the fields that decide its reading."""

    header: bytes  # header_size bytes, as stored
    vlrs: tuple[RawVlr, ...]
    vlr_tail: bytes  # bytes between the last VLR and the point data (LAS 1.0's 0xDDCC signature)
    evlrs: tuple[RawVlr, ...]
    point_count: int
    extra: tuple[ExtraDimension, ...] = ()
    #: why the Extra Bytes VLRs do not describe the records (they describe more bytes than exist)
    extra_problem: str | None = None
    #: index (in ``vlrs``) of the last Extra Bytes VLR whose structs are read: added dimensions go there
    extra_vlr: int | None = None
    #: LAS 1.3 waveform data packet record stored after the points: (file, start, length), copied
    #: into outputs (LAS 1.4 stores it as an EVLR, kept with the EVLRs)
    waveform: tuple[str, int, int] | None = None
    warnings: tuple[str, ...] = field(default=())

    @property
    def version(self) -> tuple[int, int]:
        return self.header[24], self.header[25]

    @property
    def header_size(self) -> int:
        return struct.unpack_from("<H", self.header, 94)[0]

    @property
    def offset_to_points(self) -> int:
        return struct.unpack_from("<I", self.header, 96)[0]

    @property
    def point_format(self) -> int:
        return self.header[104] & 0x3F

    @property
    def compressed(self) -> bool:
        return bool(self.header[104] & 0xC0)

    @property
    def record_length(self) -> int:
        return struct.unpack_from("<H", self.header, 105)[0]

    @property
    def extra_bytes(self) -> int:
        """Bytes per record after the point format's standard fields."""
        return self.record_length - RECORD_BYTES[self.point_format]

    @property
    def described_extra_bytes(self) -> int:
        return sum(d.size for d in self.extra)

    def extra_names(self) -> list[str]:
        return [d.name for d in self.extra]

    def extra_values(self, records, name: str) -> np.ndarray | None:
        """Extra dimension ``name`` of ``records`` (laspy records of this layout), from their bytes: laspy names
        only the first Extra Bytes VLR's dimensions (IGN writes two; fgcloud adds its own to the last). Scaled
        where the struct says so, as laspy gives them. (n,), or (n, k) for an array type; None when no struct
        of a known type has that name."""
        dim = next((d for d in self.extra if d.name == name and d.dtype is not None), None)
        if dim is None:
            return None
        raw = np.ascontiguousarray(records.array).view(np.uint8).reshape(len(records), -1)
        k = max(1, dim.dtype.shape[0] if dim.dtype.shape else 1)
        values = raw[:, dim.offset : dim.offset + dim.size].copy().view(dim.dtype.base).reshape(len(records), k)
        if dim.options & 0x18:  # bits 3 and 4: scale and offset (3 doubles each, one per element)
            scale = np.frombuffer(dim.struct_bytes, "<f8", 3, 112)[:k] if dim.options & 0x08 else 1.0
            offset = np.frombuffer(dim.struct_bytes, "<f8", 3, 136)[:k] if dim.options & 0x10 else 0.0
            values = values * scale + offset
        return values[:, 0] if k == 1 else values


def _check_number(name: str, what: str, values) -> None:
    for v in values:
        if not math.isfinite(v):
            raise InputError(f"{name}: corrupt header: {what} is {v}")


#: no coordinate of a real survey is this large in any unit (the Earth's circumference is 4e7 m)
MAX_COORDINATE = 1e12
_INT32 = 2**31


def _check_range(name: str, scales, offsets, bounds=None) -> None:
    """Scales and offsets must give plausible coordinates, and the bounds must be coordinates the
    scaled 32-bit integers can express (a bound of 1e300 once sized a 15 TiB raster)."""
    for axis, (s, o) in enumerate(zip(scales, offsets, strict=True)):
        reach = abs(o) + abs(s) * _INT32
        if reach > MAX_COORDINATE or abs(s) < 1e-12:
            raise InputError(f"{name}: corrupt header: scale {s:g} and offset {o:g} of {'xyz'[axis]} give implausible "
                             "coordinates")
        for b in (bounds[2 * axis], bounds[2 * axis + 1]) if bounds else ():  # max, min (files without
            # points carry any bounds: other writers put zeros there)
            if abs(b - o) > abs(s) * _INT32 * 1.001 + 1.0:
                raise InputError(f"{name}: corrupt header: the {'xyz'[axis]} bound {b:g} cannot be expressed with scale "
                                 f"{s:g} and offset {o:g}")


def _read_vlrs(data: bytes, start: int, end: int, declared: int, name: str) -> tuple[list[RawVlr], int, list[str]]:
    """VLRs between ``start`` and ``end`` (the point data). A declared count larger than what fits is
    tolerated with a warning (PDAL's ``bad_vlr_count.las``); a VLR running into the points is not."""
    vlrs, pos, warnings = [], start, []
    for k in range(declared):
        if pos + VLR_HEADER_BYTES > end:
            warnings.append(f"{name}: header declares {declared} VLRs but only {k} fit before the points; "
                            f"the {k} are kept")
            break
        head = data[pos : pos + VLR_HEADER_BYTES]
        (length,) = struct.unpack_from("<H", head, 20)
        if pos + VLR_HEADER_BYTES + length > end:
            raise InputError(f"{name}: corrupt header: VLR {k + 1} of {declared} ({length} bytes) runs past the "
                             f"start of the points at byte {end}")
        vlrs.append(RawVlr(head, data[pos + VLR_HEADER_BYTES : pos + VLR_HEADER_BYTES + length]))
        pos += VLR_HEADER_BYTES + length
    return vlrs, pos, warnings


def _read_evlrs(path: Path, start: int, count: int, file_size: int, name: str) -> list[RawVlr]:
    out: list[RawVlr] = []
    if count == 0:
        return out
    if start < 0 or start + EVLR_HEADER_BYTES > file_size:
        raise InputError(f"{name}: corrupt header: EVLRs start at byte {start}, past the end of the file")
    if count * EVLR_HEADER_BYTES > file_size - start:
        raise InputError(f"{name}: corrupt header: {count} EVLRs declared past the end of the file")
    with open(path, "rb") as f:
        pos = start
        for k in range(count):
            f.seek(pos)
            head = f.read(EVLR_HEADER_BYTES)
            if len(head) < EVLR_HEADER_BYTES:
                raise InputError(f"{name}: truncated: EVLR {k + 1} of {count} is past the end of the file")
            (length,) = struct.unpack_from("<Q", head, 20)
            if pos + EVLR_HEADER_BYTES + length > file_size:
                raise InputError(f"{name}: truncated: EVLR {k + 1} of {count} ({length} bytes) runs past the end "
                                 "of the file")
            out.append(RawVlr(head, f.read(length), extended=True))
            pos += EVLR_HEADER_BYTES + length
    return out


def _check_laszip(vlrs: list[RawVlr], layout_pf: int, record_length: int, name: str) -> None:
    """The LASzip VLR must describe this file's records, or lazrs panics on them."""
    laz = [v for v in vlrs if v.is_laszip]
    if not laz:
        raise InputError(f"{name}: LAZ file without a LASzip VLR: cannot decompress it")
    data = laz[0].data
    if len(data) < 34:
        raise InputError(f"{name}: corrupt LASzip VLR ({len(data)} bytes)")
    compressor, coder = struct.unpack_from("<HH", data, 0)
    if compressor not in (2, 3):
        raise InputError(
            f"{name}: unsupported LAZ: written by an old LASzip without chunks (compressor {compressor}); "
            "re-compress it with a current LASzip, PDAL or laspy"
        )
    if coder != 0:
        raise InputError(f"{name}: corrupt LASzip VLR: unknown coder {coder}")
    (chunk_size,) = struct.unpack_from("<I", data, 12)
    (n_items,) = struct.unpack_from("<H", data, 32)
    if len(data) != 34 + 6 * n_items or n_items == 0:
        raise InputError(f"{name}: corrupt LASzip VLR: {n_items} items in {len(data)} bytes")
    if chunk_size == 0:
        raise InputError(f"{name}: corrupt LASzip VLR: chunk size 0")
    items = [struct.unpack_from("<HHH", data, 34 + 6 * i) for i in range(n_items)]
    if sum(size for _, size, _ in items) != record_length:
        raise InputError(f"{name}: corrupt LASzip VLR: its items hold {sum(s for _, s, _ in items)} bytes per point, "
                         f"the header says {record_length}")
    # item types: 6 POINT10, 7 GPSTIME11, 8 RGB12, 9 WAVEPACKET13, 10 POINT14, 11 RGB14, 12 RGBNIR14,
    # 13 WAVEPACKET14, 14 BYTE14, 0 BYTE; sizes are fixed per type
    fixed = {6: 20, 7: 8, 8: 6, 9: 29, 10: 30, 11: 6, 12: 8, 13: 29}
    for item_type, size, _version in items:
        if item_type in fixed and size != fixed[item_type]:
            raise InputError(f"{name}: corrupt LASzip VLR: item type {item_type} of {size} bytes")
        if item_type not in fixed and item_type not in (0, 14):
            raise InputError(f"{name}: corrupt LASzip VLR: unknown item type {item_type}")
    first = items[0][0]
    if (layout_pf >= 6) != (first == 10):
        raise InputError(f"{name}: corrupt LASzip VLR: its items do not fit point format {layout_pf}")


#: the largest fixed LAZ chunk fgcloud decodes (LASzip, PDAL and laspy write 50,000 points per chunk)
MAX_CHUNK_POINTS = 5_000_000


def _check_chunk_table(path: Path, laszip: RawVlr, offset: int, record_length: int, count: int, file_size: int,
                       name: str) -> int | None:
    """The LAZ chunk table must fit the file and the declared points before lazrs reads it: lazrs
    allocates 16 bytes per declared chunk up front, and aborts the process (not an exception) when
    that fails, or panics on a chunk size that does not match the table. Returns the table's offset (the
    compressed points lie before it), None without points."""
    if count == 0:
        return None
    (chunk_size,) = struct.unpack_from("<I", laszip.data, 12)
    variable = chunk_size == 0xFFFFFFFF
    if not variable and chunk_size > MAX_CHUNK_POINTS:
        # lazrs allocates a whole chunk at once: 2^31 points aborts the process
        raise InputError(f"{name}: corrupt LAZ: chunks of {chunk_size:,} points (LASzip writes 50,000; at most "
                         f"{MAX_CHUNK_POINTS:,} are read)")
    start = offset + 8
    with open(path, "rb") as f:
        f.seek(offset)
        head = f.read(8)
        if len(head) < 8:
            raise InputError(f"{name}: truncated: no compressed point data")
        (table,) = struct.unpack("<q", head)
        if table == -1:  # written by a streaming writer: the offset is in the file's last 8 bytes
            f.seek(max(file_size - 8, 0))
            (table,) = struct.unpack("<q", f.read(8))
        if not start <= table <= file_size - 8:
            raise InputError(f"{name}: corrupt LAZ: the chunk table offset {table} is outside the point data "
                             f"({start}..{file_size - 8}); the file is truncated or damaged")
        f.seek(table)
        version, n_chunks = struct.unpack("<II", f.read(8))
    if version != 0:
        raise InputError(f"{name}: corrupt LAZ: unknown chunk table version {version}")
    # every chunk stores its first point raw, so it takes at least one record's bytes
    room = (table - start) // max(record_length, 1)
    if n_chunks == 0 or n_chunks > room:
        raise InputError(f"{name}: corrupt LAZ: the chunk table lists {n_chunks:,} chunks; the point data has room "
                         f"for at most {room:,}")
    if variable:  # at most one chunk a point, and an empty last one (lazrs's ``done`` after the last node of a COPC)
        if n_chunks > count + 1:
            raise InputError(f"{name}: corrupt LAZ: {n_chunks:,} chunks for {count:,} points")
        return table
    expected = -(-count // chunk_size)
    if n_chunks < expected:
        raise InputError(f"{name}: truncated: header declares {count:,} points, its {n_chunks:,} LAZ chunks of "
                         f"{chunk_size:,} hold at most {n_chunks * chunk_size:,}")
    if n_chunks > expected + 1:
        raise InputError(f"{name}: corrupt LAZ: {n_chunks:,} chunks of {chunk_size:,} points for {count:,} points")
    return table


#: points a LAS stream on stdin may declare: more than any survey's file (10^12 points is 20 TB of records)
MAX_STREAM_POINTS = 10**12


def _check_format_byte(fmt_byte: int, name: str) -> None:
    """The header's point format byte names one of formats 0 to 10, plus LAZ's compression bit 7 (or bit 6, of
    early LAZ writers). The refusal gives the byte as the header holds it: the format less those bits (99 read
    as 35) names a number the file never held."""
    if fmt_byte & 0x3F > 10:
        raise InputError(f"{name}: point format {fmt_byte} in its header is not supported (0 to 10 are; a LAZ "
                         "file adds 128 to them)")


def check_stream_header(head: bytes, name: str) -> None:
    """The fixed header of a LAS stream (``head``: its first 227 bytes, 375 for LAS 1.4) checked before
    the stream is copied to disk, so that ``LASF`` and then anything (zeros) is refused at once instead
    of filling the disk. ``read_layout`` checks the same fields and the rest against the copy after it."""
    if len(head) < HEADER_BYTES[0] or head[:4] != b"LASF":
        raise InputError(f"{name}: not a LAS header: {len(head)} bytes, needs 227 starting with 'LASF'")
    major, minor = head[24], head[25]
    if major != 1 or minor > 4:
        raise InputError(f"{name}: not a LAS header: version {major}.{minor} (1.0 to 1.4 are LAS)")
    if len(head) < HEADER_BYTES[minor]:
        raise InputError(f"{name}: not a LAS header: {len(head)} bytes, LAS 1.{minor} needs {HEADER_BYTES[minor]}")
    (header_size,) = struct.unpack_from("<H", head, 94)
    offset, n_vlrs = struct.unpack_from("<II", head, 96)
    point_format, (record_length,) = head[104] & 0x3F, struct.unpack_from("<H", head, 105)
    (count,) = struct.unpack_from("<I", head, 107)
    if minor >= 4:
        count = struct.unpack_from("<Q", head, 247)[0] or count
    if header_size < HEADER_BYTES[minor]:
        raise InputError(f"{name}: not a LAS header: header size {header_size} bytes (LAS 1.{minor} needs "
                         f"{HEADER_BYTES[minor]})")
    if offset < header_size + n_vlrs * VLR_HEADER_BYTES:
        raise InputError(f"{name}: corrupt header: points start at byte {offset}, before the end of the header "
                         f"({header_size} bytes) and its {n_vlrs} VLRs")
    _check_format_byte(head[104], name)
    if record_length < RECORD_BYTES[point_format]:
        raise InputError(f"{name}: corrupt header: point format {point_format} with records of {record_length} "
                         "bytes (each format at least its standard size)")
    if count > MAX_STREAM_POINTS:
        raise InputError(f"{name}: corrupt header: declares {count:,} points (at most {MAX_STREAM_POINTS:,} are read)")


def read_layout(path: Path, file_size: int, name: str | None = None) -> Layout:
    """Read and validate the header, VLRs and EVLRs of ``path``; raise InputError on any inconsistency."""
    name = name or str(path)
    with open(path, "rb") as f:
        head = f.read(375)
    if len(head) < HEADER_BYTES[0]:
        raise InputError(f"{name}: {len(head)} bytes is too short for a LAS header (needs 227)")
    if head[:4] != b"LASF":
        raise InputError(f"{name}: not a LAS/LAZ file (no 'LASF' signature)")
    major, minor = head[24], head[25]
    if major != 1 or minor > 4:
        raise InputError(f"{name}: LAS version {major}.{minor} is not supported (1.0 to 1.4 are)")
    (header_size,) = struct.unpack_from("<H", head, 94)
    offset, n_vlrs = struct.unpack_from("<II", head, 96)
    fmt_byte = head[104]
    (record_length,) = struct.unpack_from("<H", head, 105)
    (count,) = struct.unpack_from("<I", head, 107)
    if header_size < HEADER_BYTES[minor] or header_size > file_size:
        raise InputError(f"{name}: corrupt header: header size {header_size} bytes (LAS 1.{minor} needs "
                         f"{HEADER_BYTES[minor]}, the file has {file_size})")
    n_evlrs = start_evlr = 0
    if minor >= 4:
        start_evlr, n_evlrs, count14 = struct.unpack_from("<QIQ", head, 235)
        count = count14 or count
    if offset < header_size or offset > file_size:
        raise InputError(f"{name}: corrupt header: points start at byte {offset}, outside the file ({file_size} bytes)")
    room = offset - header_size
    if n_vlrs * VLR_HEADER_BYTES > room:
        raise InputError(f"{name}: corrupt header: claims {n_vlrs} VLRs but only {room} bytes lie between header "
                         "and points")
    _check_format_byte(fmt_byte, name)
    compressed = bool(fmt_byte & 0xC0)
    point_format = fmt_byte & 0x3F
    if FORMAT_SINCE[point_format] > minor:
        raise InputError(f"{name}: corrupt header: point format {point_format} needs LAS 1.{FORMAT_SINCE[point_format]} "
                         f"or later, the header says 1.{minor}")
    if record_length < RECORD_BYTES[point_format]:
        raise InputError(f"{name}: corrupt header: record length {record_length} is below the "
                         f"{RECORD_BYTES[point_format]} bytes of point format {point_format}")
    scales = struct.unpack_from("<3d", head, 131)
    offsets = struct.unpack_from("<3d", head, 155)
    bounds = struct.unpack_from("<6d", head, 179)
    _check_number(name, "a coordinate scale", scales)
    if any(s == 0 for s in scales):
        raise InputError(f"{name}: corrupt header: a coordinate scale is 0 ({', '.join(f'{s:g}' for s in scales)})")
    _check_number(name, "a coordinate offset", offsets)
    _check_number(name, "a bound in the header", bounds)
    _check_range(name, scales, offsets, bounds if count else None)
    if not compressed:
        held = (file_size - offset) // record_length
        if count > held:
            raise InputError(f"{name}: truncated: header declares {count} points, the file holds {held}")
    elif count and file_size - offset < 8:
        raise InputError(f"{name}: truncated: header declares {count} compressed points, the file has none")
    with open(path, "rb") as f:
        block = f.read(offset)
    vlrs, end, warnings = _read_vlrs(block, header_size, offset, n_vlrs, name)
    if minor >= 4 and n_evlrs:  # EVLRs come after the point data: an offset into the header read it as EVLRs
        points_end = offset if compressed else offset + count * record_length
        if start_evlr < points_end:
            raise InputError(f"{name}: corrupt header: EVLRs start at byte {start_evlr}, before the end of the "
                             + (f"header and VLRs (byte {offset})" if start_evlr < offset else
                                f"point records (byte {points_end})"))
    evlrs = _read_evlrs(path, start_evlr, n_evlrs, file_size, name) if minor >= 4 else []
    table = None
    if compressed:
        _check_laszip(vlrs, point_format, record_length, name)
        table = _check_chunk_table(path, [v for v in vlrs if v.is_laszip][0], offset, record_length, count,
                                   file_size, name)
    first = RECORD_BYTES[point_format]
    actual = record_length - first
    eb_index = [i for i, v in enumerate(vlrs) if v.is_extra_bytes]
    extra = parse_extra_dimensions(vlrs, first, name)
    used = eb_index[-1] if eb_index else None
    problem = None
    if sum(d.size for d in extra) > actual and len(eb_index) > 1:
        alone = parse_extra_dimensions([vlrs[eb_index[0]]], first, name)
        if sum(d.size for d in alone) <= actual:
            warnings.append(f"{name}: its {len(eb_index)} Extra Bytes VLRs together describe "
                            f"{sum(d.size for d in extra)} bytes per point, the records carry {actual}: "
                            "the first one alone is read")
            extra, used = alone, eb_index[0]
    described = sum(d.size for d in extra)
    if described > actual:
        problem = f"its Extra Bytes VLRs describe {described} bytes per point, the records carry {actual}"
        if actual > 0:  # laspy ignores the VLR only when there are no extra bytes at all
            raise InputError(f"{name}: corrupt header: {problem}")
        warnings.append(f"{name}: {problem}; its extra dimensions are not read (kept as stored)")
        extra, used = [], None
    waveform = None
    (encoding,) = struct.unpack_from("<H", head, 6)
    if minor == 3 and encoding & 0x2:  # internal waveform data packets, after the points
        (wstart,) = struct.unpack_from("<Q", head, 227)
        # compressed points end before their chunk table (fgcloud's LAZ puts the waveforms after it)
        points_end = (table + 8 if table is not None else offset) if compressed else offset + count * record_length
        if points_end <= wstart < file_size:
            waveform = (str(path), int(wstart), int(file_size - wstart))
        elif wstart:
            warnings.append(f"{name}: its waveform data packet record (byte {wstart}) is not after the points; "
                            "it is not copied")
    if not compressed:  # whole records between the declared points and what follows them (EVLRs, waveforms)
        ends = [file_size, start_evlr if minor >= 4 and n_evlrs else file_size, waveform[1] if waveform else file_size]
        unread = (min(ends) - offset - count * record_length) // record_length
        if unread > 0:
            # (a writer that did not update the count): read as laspy and PDAL read them, but said
            warnings.append(f"{name}: {unread:,} point records past the {count:,} the header declares are not read")
    return Layout(header=block[:header_size], vlrs=tuple(vlrs), vlr_tail=block[end:offset], evlrs=tuple(evlrs),
                  point_count=int(count), extra=tuple(extra), extra_problem=problem, extra_vlr=used,
                  waveform=waveform, warnings=tuple(warnings))


def layout_from_laspy(header) -> Layout:
    """The layout laspy would write for ``header`` (a PLY input's synthetic LAS header)."""
    import io

    buffer = io.BytesIO()
    header.write_to(buffer)
    block = buffer.getvalue()
    size = struct.unpack_from("<H", block, 94)[0]
    n_vlrs = struct.unpack_from("<I", block, 100)[0]
    vlrs, end, _ = _read_vlrs(block, size, len(block), n_vlrs, "<header>")
    fmt = block[104] & 0x3F
    eb = [i for i, v in enumerate(vlrs) if v.is_extra_bytes]
    return Layout(header=block[:size], vlrs=tuple(vlrs), vlr_tail=block[end:], evlrs=(),
                  point_count=int(header.point_count),
                  extra=tuple(parse_extra_dimensions(vlrs, RECORD_BYTES[fmt], "<header>")),
                  extra_vlr=eb[-1] if eb else None)
