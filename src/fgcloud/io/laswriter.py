"""Writing LAS/LAZ outputs from an input's raw layout: every header byte, VLR and EVLR kept.

The output header is the input's header bytes with only the fields that describe the written
points patched (offset to the points, VLR count, point format and record length, point counts,
counts by return, bounds, EVLR start and count). The VLRs are the input's, byte for byte and in
order, with three exceptions, all about how the points are stored:

- COPC's info VLR and hierarchy EVLR are dropped: the output is plain LAZ, not COPC;
- the LASzip VLR is the new compressor's (at the input's LASzip VLR's place, else appended), and
  there is none in a LAS output;
- when dimensions are added, their extra-bytes structs are appended to the last Extra Bytes VLR
  (or a new Extra Bytes VLR is appended to the list). Records keep every input byte as a prefix
  and carry the new dimensions after them; bytes no input VLR described are first described as
  "undocumented extra bytes" (type 0) so that every struct still points at its own bytes.

LAZ is written by lazrs (chunked, parallel), as laspy does.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import BinaryIO

import laspy
import numpy as np

from fgcloud.errors import OutputError
from fgcloud.io.layout import (
    Layout,
    RawVlr,
    new_extra_bytes_struct,
    undescribed_structs,
)

_U32_MAX = 2**32 - 1


@dataclass(frozen=True)
class AddedDimension:
    """An extra dimension a stage adds to its outputs."""

    name: str
    dtype: str  # numpy type: u1, u2, f4, ...
    description: str = ""


def extra_bytes_vlrs(layout: Layout, added: Sequence[AddedDimension]) -> list[RawVlr]:
    """The input's VLRs (minus COPC's) with the structs of ``added`` appended to the extra bytes."""
    if not added:
        return [v for v in layout.vlrs if not v.is_copc]
    vlrs = list(layout.vlrs)
    taken = {n.lower() for n in layout.extra_names()} | {d.name.lower() for d in added}
    filler = undescribed_structs(layout.extra_bytes - layout.described_extra_bytes, taken)
    new = b"".join(filler) + b"".join(new_extra_bytes_struct(d.name, d.dtype, d.description) for d in added)
    at = layout.extra_vlr
    if at is None:
        vlrs.append(RawVlr.new("LASF_Spec", 4, "fgcloud extra bytes", new))
    else:
        vlrs[at] = vlrs[at].with_data(vlrs[at].data + new)
    return [v for v in vlrs if not v.is_copc]


class LasSink:
    """Streams point records into a LAS or LAZ file laid out like its input (see the module docstring).

    ``dest`` must be seekable (the header is patched on close); fgcloud always writes a temporary
    file first.
    """

    def __init__(self, dest: BinaryIO, layout: Layout, point_format: laspy.PointFormat,
                 added: Sequence[AddedDimension], compress: bool, keep_laszip: bool = False) -> None:
        self._dest = dest
        self._layout = layout
        self._pf = point_format
        self._minor = layout.version[1]
        vlrs = extra_bytes_vlrs(layout, added)
        self._compressor = None
        if compress:
            import lazrs

            lazvlr = lazrs.LazVlr.new_for_compression(point_format.id, point_format.num_extra_bytes)
            new = RawVlr.new("laszip encoded", 22204, "lazrs", lazvlr.record_data())
            at = next((i for i, v in enumerate(vlrs) if v.is_laszip), None)
            if at is None:
                vlrs.append(new)
            else:
                vlrs[at] = new
        elif not keep_laszip:  # (an intermediate file keeps it in place for the LAZ output made from it)
            vlrs = [v for v in vlrs if not v.is_laszip]
        self._evlrs = [v for v in layout.evlrs if not v.is_copc] if self._minor >= 4 else []
        head = bytearray(layout.header)
        body = b"".join(v.to_bytes() for v in vlrs) + layout.vlr_tail
        struct.pack_into("<II", head, 96, len(head) + len(body), len(vlrs))
        head[104] = point_format.id | (0x80 if compress else 0)
        struct.pack_into("<H", head, 105, point_format.size)
        self._head = head
        dest.write(head)
        dest.write(body)
        if compress:
            self._compressor = lazrs.ParLasZipCompressor(dest, lazvlr)
        self._count = 0
        self._by_return = np.zeros(16, dtype=np.int64)
        self._lo = np.full(3, np.iinfo(np.int64).max, dtype=np.int64)
        self._hi = np.full(3, np.iinfo(np.int64).min, dtype=np.int64)

    def write_points(self, points: laspy.ScaleAwarePointRecord) -> None:
        array = points.array
        if array.dtype.itemsize != self._pf.size:
            raise OutputError(f"internal error: records of {array.dtype.itemsize} bytes for a format of {self._pf.size}")
        if len(array) == 0:
            return
        for axis, dim in enumerate(("X", "Y", "Z")):
            values = array[dim]
            self._lo[axis] = min(self._lo[axis], int(values.min()))
            self._hi[axis] = max(self._hi[axis], int(values.max()))
        self._by_return += np.bincount(np.asarray(points.return_number, dtype=np.int64), minlength=16)[:16]
        self._count += len(array)
        data = np.ascontiguousarray(array).view(np.uint8)
        if self._compressor is not None:
            self._compressor.compress_many(data)
        else:
            self._dest.write(memoryview(data))

    def close(self) -> None:
        if self._compressor is not None:
            self._compressor.done()
        head = self._head
        count, minor = self._count, self._minor
        if minor < 4 and count > _U32_MAX:
            raise OutputError(f"LAS 1.{minor} cannot hold {count} points (at most {_U32_MAX}); write LAS 1.4")
        waves = False  # whether this file holds a waveform data packet record
        if self._layout.waveform is not None:  # LAS 1.3: the waveform record follows the points
            import shutil

            source, start, length = self._layout.waveform
            struct.pack_into("<Q", head, 227, self._dest.tell())  # packet offsets are relative to it
            with open(source, "rb") as f:
                f.seek(start)
                shutil.copyfileobj(f, self._dest, 1 << 20)
            waves = True
        if self._evlrs:
            struct.pack_into("<Q", head, 235, self._dest.tell())
            for v in self._evlrs:
                if v.user_id == "LASF_Spec" and v.record_id == 65535:  # LAS 1.4 waveform data packet record
                    struct.pack_into("<Q", head, 227, self._dest.tell())
                    waves = True
                self._dest.write(v.to_bytes())
        if minor >= 3 and not waves:  # none copied: the input's field 227 and "internal" bit would point into points
            struct.pack_into("<Q", head, 227, 0)
            struct.pack_into("<H", head, 6, struct.unpack_from("<H", head, 6)[0] & ~0x2)
        elif minor >= 4:
            struct.pack_into("<Q", head, 235, 0)
        if minor >= 4:
            struct.pack_into("<I", head, 243, len(self._evlrs))
        legacy = minor < 4 or (self._pf.id < 6 and count <= _U32_MAX)
        struct.pack_into("<I", head, 107, count if legacy else 0)
        struct.pack_into("<5I", head, 111, *((int(c) for c in self._by_return[1:6]) if legacy else (0,) * 5))
        if minor >= 4:
            struct.pack_into("<Q", head, 247, count)
            struct.pack_into("<15Q", head, 255, *(int(c) for c in self._by_return[1:16]))
        scales = np.array(struct.unpack_from("<3d", head, 131))
        offsets = np.array(struct.unpack_from("<3d", head, 155))
        if count:
            a, b = self._lo * scales + offsets, self._hi * scales + offsets
            lo, hi = np.minimum(a, b), np.maximum(a, b)  # a negative scale swaps them
        else:  # no points: bounds at the offset, a coordinate the integers can express
            lo = hi = offsets
        struct.pack_into("<6d", head, 179, hi[0], lo[0], hi[1], lo[1], hi[2], lo[2])
        end = self._dest.tell()
        self._dest.seek(0)
        self._dest.write(head)
        self._dest.seek(end)
