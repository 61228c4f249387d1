"""Writing COPC (``.copc.laz``): LAZ 1.4 whose points are stored by octree node, with the hierarchy.

laspy reads COPC but does not write it, and the ``copclib`` wheel can only describe extra bytes as
unnamed single bytes, so the file is laid out here, on laspy's header writer and lazrs' compressor
(variable-size chunks: one LAZ chunk per octree node), as the COPC 1.0 specification says:

* header (LAS 1.4, point format 6, 7 or 8), then the ``copc`` info VLR (first), the LASzip VLR
  (variable chunks), the input's other VLRs (CRS as WKT, extra bytes);
* point data: one chunk per node; the chunk table; then the hierarchy EVLR (``copc``/1000, one page:
  every node's key, offset, size and point count) and the input's other EVLRs.

The octree (``CopcSink``): the cube's minimum corner is the points' minimum and its side their box's
longest side (untwine's cube, which copc-lib's validation assumes; the info VLR's centre and half size say
the same). A node keeps at most one point per cell of a RESOLUTION³ grid over its cube (the first in input
order), which is its level of detail; the other points go down to its eight children. A node with at most
LEAF_POINTS points keeps them all. Nodes of more than MEMORY_POINTS points are streamed through files (one
chunk in memory at a time); smaller ones are built in memory. So memory is bounded by MEMORY_POINTS
records whatever the file, at the cost of one disk pass per streamed level.

Points are stored node by node (the format requires it); inside a node they keep their input order.
Input point formats 0-3 are converted to 6/7 (laspy's field copy: the same values in the 1.4 fields);
formats with waveform packets (4, 5, 9, 10) are refused: their wave data would be lost.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import laspy
import numpy as np
from laspy.vlrs.vlrlist import VLRList

from fgcloud.errors import OutputError

RESOLUTION = 128
LEAF_POINTS = 100_000
MEMORY_POINTS = 1_000_000
MAX_DEPTH = 24
CHUNK = 1 << 20
#: the 1.4 point format of each input format (formats with wave packets have none here)
COPC_FORMAT = {0: 6, 1: 6, 2: 7, 3: 7, 6: 6, 7: 7, 8: 8}


def copc_point_format(pf: laspy.PointFormat) -> laspy.PointFormat:
    """The COPC point format for records of ``pf`` (its extra dimensions kept)."""
    if pf.id not in COPC_FORMAT:
        raise OutputError(f"point format {pf.id} has waveform packets, which COPC cannot hold: write .laz instead")
    out = laspy.PointFormat(COPC_FORMAT[pf.id])
    for dim in pf.extra_dimensions:
        out.add_extra_dimension(laspy.ExtraBytesParams(name=dim.name, type=dim.dtype, description=dim.description,
                                                       offsets=dim.offsets, scales=dim.scales))
    return out


@dataclass
class _Node:
    key: tuple[int, int, int, int]
    offset: int = 0
    size: int = 0
    count: int = 0


@dataclass
class _Build:
    """What the octree build shares: the cube, the output, and the nodes written."""

    dest: BinaryIO
    compressor: object
    dtype: np.dtype
    scales: np.ndarray
    offsets: np.ndarray
    lo: np.ndarray  # the cube's minimum corner
    size: float  # the cube's side
    work: Path
    nodes: list = field(default_factory=list)
    files: int = 0

    def xyz(self, records: np.ndarray) -> np.ndarray:
        return np.stack([records[d].astype(np.float64) * self.scales[i] + self.offsets[i]
                         for i, d in enumerate(("X", "Y", "Z"))], axis=1)


class CopcSink:
    """A ``PointSink`` writing COPC: records are spooled to disk as they come, the octree is built and
    the file written on ``close``."""

    def __init__(self, dest: BinaryIO, out, tmp_dir: str | None = None) -> None:
        """``out``: the output's ``OutputHeader`` (the input's raw layout, laspy header, added dimensions)."""
        from fgcloud.io.laswriter import extra_bytes_vlrs
        from fgcloud.workdir import WorkFolder

        header = out.header
        self._format = copc_point_format(header.point_format)  # refuses waveform formats before any work
        # the input's VLRs as stored (extra-bytes structs byte for byte, the added ones appended)
        self._vlrs = [v for v in extra_bytes_vlrs(out.layout, out.added) if not v.is_laszip]
        self._crs_vlrs = _wkt_vlrs(self._vlrs, header)
        self._folder = WorkFolder(tmp_dir)
        try:
            work = self._folder.__enter__()
            self._spool_path = work / "copc_spool.bin"
            self._spool = open(self._spool_path, "wb")
        except BaseException:  # no close() will come for a writer that was never made
            self._folder.__exit__()
            raise
        self._dest = dest
        self._header = header
        self._evlrs = list(out.layout.evlrs)
        self._work = work
        self._count = 0
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)
        self._gps = [np.inf, -np.inf]
        self._returns = np.zeros(15, dtype=np.int64)

    def write_points(self, points: laspy.ScaleAwarePointRecord) -> None:
        if not len(points):
            return
        records = self._convert(points)
        self._spool.write(records.tobytes())
        self._count += len(records)
        xyz = np.stack([np.asarray(points.x), np.asarray(points.y), np.asarray(points.z)], axis=1)
        self._lo = np.minimum(self._lo, xyz.min(axis=0))
        self._hi = np.maximum(self._hi, xyz.max(axis=0))
        gps = records["gps_time"]
        gps = gps[np.isfinite(gps)]
        if len(gps):
            self._gps = [min(self._gps[0], float(gps.min())), max(self._gps[1], float(gps.max()))]
        rn = np.asarray(laspy.ScaleAwarePointRecord(records, self._format, self._header.scales,
                                                    self._header.offsets).return_number)
        self._returns += np.bincount(np.clip(rn, 0, 15), minlength=16)[1:16]

    def _convert(self, points: laspy.ScaleAwarePointRecord) -> np.ndarray:
        if points.point_format.id == self._format.id:
            return points.array
        out = laspy.ScaleAwarePointRecord.zeros(len(points), point_format=self._format, scales=self._header.scales,
                                                offsets=self._header.offsets)
        out.copy_fields_from(points)
        # the legacy scan angle rank (whole degrees) is the 1.4 scan angle in its 0.006 degree unit;
        # copy_fields_from matches fields by name and leaves it 0
        rank = np.asarray(points["scan_angle_rank"]).astype(np.float64)
        out.array["scan_angle"] = np.round(rank / 0.006).astype(np.int16)
        return out.array

    def discard(self) -> None:
        """Remove the spool and octree work files (after close, or after a failed run)."""
        self._spool.close()
        if self._folder is not None:
            self._folder.__exit__()
            self._folder = None

    def close(self) -> None:
        self._spool.close()
        header = self._copc_header()
        dtype = self._format.dtype()
        if self._count:
            # the cube: corner at the points' minimum, side their box's longest side, exactly (copc-lib
            # computes node boxes as min + span * key / 2^depth from the header: the same doubles)
            span = float((self._hi - self._lo).max())
            size = span if span > 0 else 1.0
            lo = self._lo.copy()
        else:
            size, lo = 1.0, np.zeros(3)
        info_at = self._write_head(header, lo, size)
        lazvlr = self._lazvlr
        import lazrs

        compressor = lazrs.LasZipCompressor(self._dest, lazvlr)
        compressor.reserve_offset_to_chunk_table()  # now, so that the first node's offset is where it starts
        build = _Build(self._dest, compressor, dtype, np.asarray(header.scales), np.asarray(header.offsets), lo,
                       size, self._work)
        if self._count:
            _node_from_file(build, (0, 0, 0, 0), self._spool_path, self._count)
        compressor.done()
        self._spool_path.unlink(missing_ok=True)
        self._finish(header, build, info_at, lo, size)

    # -- file layout ----------------------------------------------------------------------------
    def _copc_header(self) -> laspy.LasHeader:
        src = self._header
        header = laspy.LasHeader(version="1.4", point_format=self._format)
        header.scales, header.offsets = np.asarray(src.scales), np.asarray(src.offsets)
        header.file_source_id = src.file_source_id
        header.uuid = src.uuid
        header.system_identifier = src.system_identifier
        header.generating_software = src.generating_software  # "fgcloud X.Y.Z" (io/provenance.py)
        header.creation_date = src.creation_date
        header.global_encoding.gps_time_type = src.global_encoding.gps_time_type  # week or adjusted standard time
        header.global_encoding.wkt = True  # COPC requires WKT (bit 4), whether or not a CRS is known
        # ``_vlrs``, not the ``vlrs`` setter: the setter appends laspy's own extra-bytes VLR (rebuilt from the
        # point format: names of a second VLR, min/max and no-data lost) beside the stored ones
        header._vlrs = VLRList([_as_laspy(v) for v in self._crs_vlrs])
        header.are_points_compressed = True
        return header

    def _write_head(self, header: laspy.LasHeader, lo: np.ndarray, size: float) -> int:
        import lazrs

        self._lazvlr = lazrs.LazVlr.new_for_compression(self._format.id, self._format.num_extra_bytes, True)
        info = laspy.VLR("copc", 1, "COPC info VLR", b"\0" * 160)
        laszip = laspy.VLR("laszip encoded", 22204, "lazrs", self._lazvlr.record_data())
        header._vlrs = VLRList([info, laszip] + list(header.vlrs))  # (not the setter: see _copc_header)
        header.point_count = self._count
        header.mins = self._lo if self._count else np.zeros(3)
        header.maxs = self._hi if self._count else np.zeros(3)
        header.number_of_points_by_return = self._returns
        self._head_start = self._dest.tell()
        header.write_to(self._dest)
        # the copc info VLR's payload comes right after the header and its 54-byte VLR header
        return self._head_start + 375 + 54  # the LAS 1.4 header is 375 bytes

    def _finish(self, header: laspy.LasHeader, build: _Build, info_at: int, lo: np.ndarray, size: float) -> None:
        dest = self._dest
        end = dest.seek(0, os.SEEK_END)
        entries = b"".join(struct.pack("<4iQii", *n.key, n.offset, n.size, n.count) for n in build.nodes)
        others = [v for v in self._evlrs if not v.is_copc and v.extended]
        hier_data = end + 60  # the EVLR header is 60 bytes
        dest.write(struct.pack("<H16sHQ32s", 0, b"copc", 1000, len(entries), b"EPT hierarchy"))
        dest.write(entries)
        for evlr in others:  # the input's EVLRs, every byte as stored
            dest.write(evlr.head + evlr.data)
        evlrs = [None] + others
        header.start_of_first_evlr = end
        header.number_of_evlrs = len(evlrs)
        dest.seek(self._head_start)
        header.write_to(dest, ensure_same_size=True)
        gps = self._gps if self._count else [0.0, 0.0]
        centre = lo + size / 2
        payload = struct.pack("<5d2Q2d11Q", *centre, size / 2, size / RESOLUTION, hier_data, len(entries),
                              gps[0], gps[1], *([0] * 11))
        dest.seek(info_at)
        dest.write(payload)
        dest.seek(0, os.SEEK_END)


def _as_laspy(v) -> laspy.VLR:
    """A stored VLR (``layout.RawVlr``) as laspy writes it: user id, record id, description, payload."""
    description = v.head[22:54].split(b"\0")[0].decode("latin-1")
    return laspy.VLR(v.user_id, v.record_id, description, v.data)


_GEOTIFF = (34735, 34736, 34737)


def _wkt_vlrs(vlrs: list, header: laspy.LasHeader) -> list:
    """``vlrs`` with the CRS as WKT (COPC allows no GeoTIFF keys): a WKT VLR is kept as stored; GeoTIFF keys
    alone are converted through pyproj, or refused if they cannot be."""
    from fgcloud.errors import OutputError

    geokeys = [v for v in vlrs if v.user_id == "LASF_Projection" and v.record_id in _GEOTIFF]
    others = [v for v in vlrs if v not in geokeys]
    if any(v.user_id == "LASF_Projection" and v.record_id == 2112 for v in others) or not geokeys:
        return others
    try:
        crs = header.parse_crs()
    except Exception as exc:  # pyproj's CRSError and laspy's own: the keys cannot be read
        raise OutputError(f"its GeoTIFF CRS keys cannot be turned into WKT, which COPC needs ({type(exc).__name__}); "
                          "write .laz instead") from None
    if crs is None:
        return others
    from fgcloud.io.layout import RawVlr

    wkt = crs.to_wkt().encode() + b"\0"
    return others + [RawVlr.new("LASF_Projection", 2112, "OGC WKT from the GeoTIFF keys", wkt)]


# -- the octree -------------------------------------------------------------------------------------
def _write_node(build: _Build, key: tuple, records: np.ndarray) -> None:
    if not len(records):
        return
    offset = build.dest.tell()
    build.compressor.compress_many(records.tobytes())
    build.compressor.finish_current_chunk()
    build.dest.flush()
    end = build.dest.tell()
    build.nodes.append(_Node(key, offset, end - offset, len(records)))


def _cells(build: _Build, key: tuple, xyz: np.ndarray, grid: int) -> np.ndarray:
    """Each point's cell of a ``grid``³ division of node ``key``'s cube (ravelled index)."""
    d, x, y, z = key
    side = build.size / (1 << d)
    corner = build.lo + side * np.array([x, y, z], dtype=np.float64)
    ijk = np.clip(((xyz - corner) / (side / grid)).astype(np.int64), 0, grid - 1)
    return (ijk[:, 0] * grid + ijk[:, 1]) * grid + ijk[:, 2]


def _child(build: _Build, key: tuple, xyz: np.ndarray) -> np.ndarray:
    """Each point's child of node ``key``, (ix * 2 + iy) * 2 + iz as ``_child_keys``: a point on a split
    plane goes up, the plane computed as copc-lib computes node boxes (min + side * k / 2^depth)."""
    d, x, y, z = key
    half = build.size / (1 << (d + 1))
    mid = build.lo + half * np.array([2 * x + 1, 2 * y + 1, 2 * z + 1], dtype=np.float64)
    up = xyz >= mid
    return (up[:, 0].astype(np.int64) * 2 + up[:, 1]) * 2 + up[:, 2]


def _child_keys(key: tuple) -> list[tuple]:
    d, x, y, z = key
    return [(d + 1, 2 * x + (c >> 2 & 1), 2 * y + (c >> 1 & 1), 2 * z + (c & 1)) for c in range(8)]


def _node_in_memory(build: _Build, key: tuple, records: np.ndarray) -> None:
    if len(records) <= LEAF_POINTS or key[0] >= MAX_DEPTH:
        _write_node(build, key, records)
        return
    xyz = build.xyz(records)
    cells = _cells(build, key, xyz, RESOLUTION)
    _, first = np.unique(cells, return_index=True)
    mine = np.zeros(len(records), dtype=bool)
    mine[first] = True
    _write_node(build, key, records[np.sort(first)])
    rest, rest_xyz = records[~mine], xyz[~mine]
    child = _child(build, key, rest_xyz)
    order = np.argsort(child, kind="stable")
    bounds = np.searchsorted(child[order], np.arange(9))
    for c, ck in enumerate(_child_keys(key)):
        part = order[bounds[c]:bounds[c + 1]]
        if len(part):
            _node_in_memory(build, ck, rest[part])


def _node_from_file(build: _Build, key: tuple, path: Path, count: int) -> None:
    """Node ``key`` over the ``count`` records in ``path``: in memory if small, else streamed."""
    if count <= max(MEMORY_POINTS, LEAF_POINTS) or key[0] >= MAX_DEPTH:
        records = np.fromfile(path, dtype=build.dtype, count=count)
        if len(records) != count:
            raise OutputError(f"{path}: COPC work file truncated ({len(records)} of {count} records)")
        _node_in_memory(build, key, records)
        return
    taken = np.zeros(RESOLUTION ** 3, dtype=bool)
    mine: list[np.ndarray] = []
    build.files += 1
    stem = build.work / f"copc_{build.files}"
    paths = [Path(f"{stem}_{c}.bin") for c in range(8)]
    counts = [0] * 8
    outs = [open(p, "wb") for p in paths]
    try:
        with open(path, "rb") as f:
            while len(records := np.fromfile(f, dtype=build.dtype, count=CHUNK)):
                xyz = build.xyz(records)
                cells = _cells(build, key, xyz, RESOLUTION)
                fresh, first = np.unique(cells, return_index=True)
                new = ~taken[fresh]
                taken[fresh[new]] = True
                pick = np.zeros(len(records), dtype=bool)
                pick[first[new]] = True
                mine.append(records[pick])
                rest = ~pick
                child = _child(build, key, xyz[rest])
                rest_records = records[rest]
                for c in range(8):
                    part = rest_records[child == c]
                    if len(part):
                        outs[c].write(part.tobytes())
                        counts[c] += len(part)
    finally:
        for o in outs:
            o.close()
    _write_node(build, key, np.concatenate(mine) if mine else np.empty(0, dtype=build.dtype))
    for c, ck in enumerate(_child_keys(key)):
        if counts[c]:
            _node_from_file(build, ck, paths[c], counts[c])
        paths[c].unlink(missing_ok=True)
