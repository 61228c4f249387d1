"""An independent LAS/LAZ reader for tests: numpy on the raw bytes, lazrs for decompression.

It shares no code with fgcloud (or laspy's record interpretation): the header fields are read
at their offsets in the LAS 1.4 R15 specification, VLRs are split by their own length fields,
records are viewed as ``(n, record_length)`` bytes, and an extra dimension is read at the byte
offset its Extra Bytes struct implies (every Extra Bytes VLR in order, as IGN files lay them out).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

STANDARD = (20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67)
EB_TYPES = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<u8", 8: "<i8", 9: "<f4", 10: "<f8"}


@dataclass
class RawFile:
    header: bytes
    vlrs: list[bytes]  # each VLR's full bytes (54-byte header + payload)
    evlrs: list[bytes]
    records: np.ndarray  # (n, record_length) uint8

    @property
    def version(self) -> tuple[int, int]:
        return self.header[24], self.header[25]

    @property
    def point_format(self) -> int:
        return self.header[104] & 0x3F

    @property
    def record_length(self) -> int:
        return struct.unpack_from("<H", self.header, 105)[0]

    @property
    def point_count(self) -> int:
        if self.version[1] >= 4:
            return struct.unpack_from("<Q", self.header, 247)[0]
        return struct.unpack_from("<I", self.header, 107)[0]

    @property
    def scales(self) -> tuple[float, float, float]:
        return struct.unpack_from("<3d", self.header, 131)

    @property
    def offsets(self) -> tuple[float, float, float]:
        return struct.unpack_from("<3d", self.header, 155)

    @property
    def bounds(self) -> tuple[float, ...]:
        """max x, min x, max y, min y, max z, min z."""
        return struct.unpack_from("<6d", self.header, 179)

    def vlr_ids(self) -> list[tuple[bytes, int]]:
        return [(v[2:18].rstrip(b"\0"), struct.unpack_from("<H", v, 18)[0]) for v in self.vlrs]

    def extra_layout(self) -> dict[str, tuple[int, str, int]]:
        """name -> (byte offset, numpy type or '' for undocumented bytes, size), over every EB VLR."""
        out, offset = {}, STANDARD[self.point_format]
        for v in self.vlrs:
            if v[2:18].rstrip(b"\0") != b"LASF_Spec" or struct.unpack_from("<H", v, 18)[0] != 4:
                continue
            data = v[54:]
            for k in range(len(data) // 192):
                s = data[k * 192 : (k + 1) * 192]
                dtype, options, name = s[2], s[3], s[4:36].split(b"\0")[0].decode("latin-1")
                if dtype == 0:
                    out[name] = (offset, "", options)
                    offset += options
                else:
                    base = np.dtype(EB_TYPES[(dtype - 1) % 10 + 1])
                    size = base.itemsize * ((dtype - 1) // 10 + 1)
                    out[name] = (offset, base.str, size)
                    offset += size
        return out

    def extra(self, name: str) -> np.ndarray:
        offset, dtype, size = self.extra_layout()[name]
        return np.ascontiguousarray(self.records[:, offset : offset + size]).view(dtype).reshape(len(self.records), -1)[:, 0]

    def xyz_int(self) -> np.ndarray:
        return np.ascontiguousarray(self.records[:, :12]).view("<i4").reshape(-1, 3)


def read_raw(path: str | Path) -> RawFile:
    data = Path(path).read_bytes()
    header_size = struct.unpack_from("<H", data, 94)[0]
    offset, n_vlrs = struct.unpack_from("<II", data, 96)
    header = data[:header_size]
    vlrs, pos = [], header_size
    for _ in range(n_vlrs):
        length = struct.unpack_from("<H", data, pos + 20)[0]
        vlrs.append(data[pos : pos + 54 + length])
        pos += 54 + length
    minor = data[25]
    rl = struct.unpack_from("<H", data, 105)[0]
    count = struct.unpack_from("<Q", data, 247)[0] if minor >= 4 else struct.unpack_from("<I", data, 107)[0]
    evlrs = []
    if minor >= 4:
        start, n_evlrs = struct.unpack_from("<QI", data, 235)
        p = start
        for _ in range(n_evlrs):
            length = struct.unpack_from("<Q", data, p + 20)[0]
            evlrs.append(data[p : p + 60 + length])
            p += 60 + length
    if data[104] & 0xC0:
        import lazrs

        laz = next(v for v in vlrs if v[2:18].rstrip(b"\0") == b"laszip encoded")
        import io

        source = io.BytesIO(data)
        source.seek(offset)  # the point data starts with the chunk table's offset
        out = np.zeros(count * rl, dtype=np.uint8)
        lazrs.LasZipDecompressor(source, laz[54:]).decompress_many(out)
        records = out.reshape(count, rl)
    else:
        records = np.frombuffer(data[offset : offset + count * rl], dtype=np.uint8).reshape(count, rl)
    return RawFile(header, vlrs, evlrs, records)


def is_subsequence(rows: np.ndarray, of: np.ndarray) -> bool:
    """Whether the byte rows ``rows`` appear in ``of`` in the same order (records kept, order kept)."""
    if len(rows) == 0:
        return True
    if rows.shape[1] != of.shape[1] or len(rows) > len(of):
        return False
    keys_of = [bytes(r) for r in of]
    keys = [bytes(r) for r in rows]
    j = 0
    for k in keys:
        while j < len(keys_of) and keys_of[j] != k:
            j += 1
        if j == len(keys_of):
            return False
        j += 1
    return True


def without_provenance(path: str | Path) -> tuple:
    """A LAS/LAZ file as (header, VLRs, EVLRs, records) without fgcloud's provenance VLR (io/provenance.py),
    the header fields that place the VLRs and points blanked: two outputs that differ only in what they
    say about the command that wrote them compare equal."""
    raw = read_raw(path)
    header = bytearray(raw.header)
    header[96:104] = bytes(8)  # offset to the points, VLR count
    if len(header) >= 243:
        header[235:243] = bytes(8)  # start of the EVLRs
    vlrs = [v for v in raw.vlrs if v[2:18].rstrip(b"\0") != b"fgcloud"]
    return bytes(header), vlrs, raw.evlrs, raw.records.tobytes()
