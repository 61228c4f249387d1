"""Reading a COPC file by octree node, with every number of its index checked against the file.

``--bounds`` and ``--polygon`` decode only the nodes whose cube meets the crop (``io/crop.py``). That
trusts the info VLR (the cube: centre and half size) and the hierarchy (each node's chunk offset, size and
point count), which a wrong or hostile file can get wrong: a centre shifted by 0.3 × the half size made a
crop keep 42% of its points, halved counts decoded half of every chunk, a page pointing at itself looped
forever (issue 32). So :class:`CopcIndex` reads the index itself (laspy's ``load_octree_for_query`` follows
pages without a visited set and reads what it is told) and refuses, with one line naming the file, any
lie it can see:

* the info VLR is first and its centre and half size are finite, the half size positive, and the header's
  box lies inside the cube;
* hierarchy pages lie inside the file, hold whole 32-byte entries, and are each read once (a page referred
  to twice is a cycle); their bytes add up to at most the file's size;
* every key is a real node (level 0..63, x, y, z in 0..2^level - 1), named once for its points and at most
  once for a page; a point count is -1 (a page), 0, or a chunk's count; chunks lie inside the point data
  (after the chunk-table offset, before the chunk table) and do not overlap; the counts add up to the
  header's point count;
* every chunk says, after its first point (stored raw, LASzip's layered format), how many points it
  holds: that must be the hierarchy's count, and that first point must lie in its node's cube. This costs
  one small read per node, decodes nothing, and covers the nodes a crop does not decode;
* every decoded point lies in its node's cube.

"In its cube" allows one scale step per axis: a writer computes node planes in doubles before rounding the
points to integers. A crop selects the nodes whose cube, grown by the same step, meets its box, so a point
it leaves out is outside the box whatever the rounding.
"""

from __future__ import annotations

import math
import os
import struct
from collections import deque
from dataclasses import dataclass
from typing import BinaryIO

import numpy as np

from fgcloud.errors import InputError

ENTRY_BYTES = 32  # key (level, x, y, z: int32), offset (u64), byte size (int32), point count (int32)
INFO_BYTES = 80  # centre x, y, z, half size, spacing, root page offset and size, GPS time min and max
MAX_LEVEL = 63
_ENTRY = struct.Struct("<4iQii")


@dataclass(frozen=True)
class CopcNode:
    """One octree node that holds points: its key and its LAZ chunk."""

    key: tuple[int, int, int, int]  # level, x, y, z
    offset: int
    size: int
    count: int


class CopcIndex:
    """The octree of one COPC file: its cube and every node with points, checked (see the module docstring).

    ``CopcIndex.open(cloud)`` reads and checks the index; ``nodes_meeting(box)`` selects nodes;
    ``decode(nodes)`` gives their raw records, each node's points checked against its cube.
    """

    def __init__(self, cloud, source: BinaryIO) -> None:
        self.name = cloud.name
        self._source = source
        self._size = os.fstat(source.fileno()).st_size
        header, layout = cloud.header, cloud.layout
        self._dtype = header.point_format.dtype()
        self._scales = np.asarray(header.scales, dtype=np.float64)
        self._offsets = np.asarray(header.offsets, dtype=np.float64)
        self._laszip = next(v.data for v in layout.vlrs if v.is_laszip)
        self._record = layout.record_length
        if layout.point_format < 6 or self._dtype.itemsize != self._record:
            raise InputError(f"{self.name}: not a COPC file: point format {layout.point_format} of "
                             f"{self._record} bytes (COPC 1.0 has formats 6, 7 and 8)")
        self._read_cube(cloud)
        self.nodes = self._read_hierarchy(layout.offset_to_points, int(header.point_count))
        self._check_chunks()

    @classmethod
    def open(cls, cloud) -> CopcIndex:
        """The checked index of ``cloud`` (a COPC ``PointCloud``), over its own open file: close it after use."""
        source = open(cloud.path, "rb")
        try:
            return cls(cloud, source)
        except BaseException:
            source.close()
            raise

    def close(self) -> None:
        self._source.close()

    def __enter__(self) -> CopcIndex:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the cube ---------------------------------------------------------------------------------------
    def _read_cube(self, cloud) -> None:
        vlrs = cloud.layout.vlrs
        if not vlrs or vlrs[0].user_id != "copc" or vlrs[0].record_id != 1:
            raise InputError(f"{self.name}: not a valid COPC file: its first VLR is not the COPC info VLR")
        data = vlrs[0].data
        if len(data) < INFO_BYTES:
            raise InputError(f"{self.name}: corrupt COPC info VLR: {len(data)} bytes (COPC 1.0 has 160)")
        *centre, half, _spacing, self._root_offset, self._root_size, _gps0, _gps1 = struct.unpack_from(
            "<5d2Q2d", data)
        if not (all(math.isfinite(c) for c in centre) and math.isfinite(half) and half > 0):
            raise InputError(f"{self.name}: corrupt COPC info VLR: centre {centre}, half size {half} (a finite "
                             "centre and a positive half size are needed)")
        centre = np.asarray(centre, dtype=np.float64)
        # laspy's and copc-lib's arithmetic: the root box from the centre, a node's from the root's minimum
        self._lo = centre - half
        self._side = float((centre + half)[0] - self._lo[0])
        self._tol = np.abs(self._scales)
        if cloud.header.point_count:
            mins, maxs = np.asarray(cloud.header.mins), np.asarray(cloud.header.maxs)
            if (mins < self._lo - self._tol).any() or (maxs > self._lo + self._side + self._tol).any():
                raise InputError(f"{self.name}: the COPC info VLR lies: its cube (centre "
                                 f"{_xyz(centre)}, half size {half:.6g}) does not hold the header's box "
                                 f"{_xyz(mins)} to {_xyz(maxs)}")

    def corners(self, keys: list[tuple[int, int, int, int]]) -> tuple[np.ndarray, np.ndarray]:
        """The min and max corners, ``(k, 3) float64`` each, of the cubes of ``keys``, as laspy and copc-lib
        compute them (root minimum + key × side / 2^level)."""
        k = np.array(keys, dtype=np.float64).reshape(-1, 4)  # (k, 4): level, x, y, z
        side = self._side / 2.0 ** k[:, :1]
        return self._lo + k[:, 1:] * side, self._lo + (k[:, 1:] + 1) * side

    # -- the hierarchy ---------------------------------------------------------------------------------
    def _read_hierarchy(self, points_at: int, point_count: int) -> list[CopcNode]:
        table = self._chunk_table_offset(points_at)
        pages: deque[tuple[int, int, str]] = deque([(self._root_offset, self._root_size, "the root page")])
        seen: set[int] = set()
        read = 0
        keys: set[tuple[int, int, int, int]] = set()
        pages_of: set[tuple[int, int, int, int]] = set()
        nodes: list[CopcNode] = []
        while pages:
            offset, size, what = pages.popleft()
            if offset in seen:
                raise InputError(f"{self.name}: corrupt COPC hierarchy: the page at byte {offset} is referred to "
                                 "twice (a cycle)")
            seen.add(offset)
            read += size
            if size <= 0 or size % ENTRY_BYTES or offset + size > self._size or read > self._size:
                raise InputError(f"{self.name}: corrupt COPC hierarchy: {what} ({size} bytes at byte {offset}) is "
                                 f"not whole 32-byte entries inside the file ({self._size} bytes)")
            self._source.seek(offset)
            raw = self._source.read(size)
            for e in _ENTRY.iter_unpack(raw):
                key, (entry_offset, entry_size, count) = e[:4], e[4:]
                # a key is named once for its points (or none) and at most once more for the page holding it
                self._check_key(key, pages_of if count == -1 else keys)
                if count == -1:
                    pages.append((entry_offset, entry_size, f"the page of node {key}"))
                elif count > 0:
                    # a chunk holds at least its raw first point and its point count
                    if entry_size < self._record + 4 or entry_offset < points_at + 8 or \
                            entry_offset + entry_size > table:
                        raise InputError(f"{self.name}: corrupt COPC hierarchy: node {key}'s chunk ({entry_size} "
                                         f"bytes at byte {entry_offset}) is not inside the point data "
                                         f"({points_at + 8}..{table})")
                    nodes.append(CopcNode(key, entry_offset, entry_size, count))
                elif count != 0:
                    raise InputError(f"{self.name}: corrupt COPC hierarchy: node {key} has {count} points")
        nodes.sort(key=lambda n: n.offset)
        for a, b in zip(nodes, nodes[1:], strict=False):
            if a.offset + a.size > b.offset:
                raise InputError(f"{self.name}: corrupt COPC hierarchy: the chunks of nodes {a.key} and {b.key} "
                                 "overlap")
        total = sum(n.count for n in nodes)
        if total != point_count:
            raise InputError(f"{self.name}: the COPC hierarchy lies: its nodes hold {total:,} points, the header "
                             f"declares {point_count:,}")
        return nodes

    def _check_key(self, key: tuple[int, int, int, int], keys: set) -> None:
        level, x, y, z = key
        if not (0 <= level <= MAX_LEVEL and all(0 <= v < 1 << level for v in (x, y, z))):
            raise InputError(f"{self.name}: corrupt COPC hierarchy: {key} is not an octree key (level 0..{MAX_LEVEL}, "
                             "x, y, z in 0..2^level - 1)")
        if key in keys:
            raise InputError(f"{self.name}: corrupt COPC hierarchy: node {key} is listed twice")
        keys.add(key)

    def _chunk_table_offset(self, points_at: int) -> int:
        """Where the LAZ chunk table starts (the point data's end); the layout checks made it valid."""
        self._source.seek(points_at)
        (table,) = struct.unpack("<q", self._source.read(8))
        if table == -1:  # a streaming writer's: the offset is in the file's last 8 bytes
            self._source.seek(self._size - 8)
            (table,) = struct.unpack("<q", self._source.read(8))
        return table

    def _check_chunks(self) -> None:
        """Each chunk's own point count (after its raw first point) is the hierarchy's, and that first
        point lies in the node's cube."""
        if not self.nodes:
            return
        starts = np.array([n.offset for n in self.nodes], dtype=np.int64)
        head = self._record + 4
        mapped = np.memmap(self._source, dtype=np.uint8, mode="r", shape=(self._size,))
        raw = np.ascontiguousarray(mapped[starts[:, None] + np.arange(head)])  # (nodes, record + 4) uint8
        del mapped
        counts = raw[:, self._record:].copy().view("<u4")[:, 0]
        for node, count in zip(self.nodes, counts, strict=True):
            if count != node.count:
                raise InputError(f"{self.name}: the COPC hierarchy lies: it says node {node.key} holds "
                                 f"{node.count:,} points, its chunk holds {int(count):,}")
        first = raw[:, :12].copy().view("<i4")  # (nodes, 3): X, Y, Z of each chunk's first point
        self._check_inside(first, np.arange(len(self.nodes)), self.nodes, "first point")

    def _check_inside(self, xyz_raw: np.ndarray, which: np.ndarray, nodes: list[CopcNode], what: str) -> None:
        """Raw coordinates ``xyz_raw`` ``(n, 3) int32`` of points of ``nodes[which]`` (``(n,)``): each must lie in
        its node's cube, give or take a scale step."""
        lo, hi = self.corners([n.key for n in nodes])
        outside = np.zeros(len(xyz_raw), dtype=bool)
        for d in range(3):  # an axis at a time: a decoded batch is 2^20 points
            v = xyz_raw[:, d] * self._scales[d] + self._offsets[d]
            outside |= (v < lo[which, d] - self._tol[d]) | (v > hi[which, d] + self._tol[d])
        bad = np.flatnonzero(outside)
        if len(bad):
            i, node = bad[0], nodes[which[bad[0]]]
            xyz = xyz_raw[i] * self._scales + self._offsets
            raise InputError(f"{self.name}: the COPC info VLR or hierarchy lies: node {node.key}'s {what} "
                             f"{_xyz(xyz)} is outside its cube {_xyz(lo[which[i]])} to {_xyz(hi[which[i]])}")

    # -- selecting and decoding -------------------------------------------------------------------------
    def nodes_meeting(self, box: tuple[float, float, float, float]) -> list[CopcNode]:
        """The nodes whose cube, grown by one scale step, meets ``box`` (xmin, ymin, xmax, ymax) in xy: every z,
        since a header's z bounds can be wrong. In file order."""
        if not self.nodes:
            return []
        x0, y0, x1, y1 = box
        lo, hi = self.corners([n.key for n in self.nodes])
        lo, hi = lo - self._tol, hi + self._tol
        meets = (lo[:, 0] <= x1) & (hi[:, 0] >= x0) & (lo[:, 1] <= y1) & (hi[:, 1] >= y0)
        return [n for n, m in zip(self.nodes, meets, strict=True) if m]

    def decode(self, nodes: list[CopcNode]) -> np.ndarray:
        """The raw records ``(n,)`` of the point format's dtype of ``nodes``, in file order; every point checked
        to lie in its node's cube."""
        import lazrs
        from laspy import DecompressionSelection

        nodes = sorted(nodes, key=lambda n: n.offset)
        compressed = bytearray(sum(n.size for n in nodes))
        at = 0
        for node in nodes:
            self._source.seek(node.offset)
            if self._source.readinto(memoryview(compressed)[at:at + node.size]) != node.size:
                raise InputError(f"{self.name}: truncated COPC chunk of node {node.key}")
            at += node.size
        out = np.zeros(sum(n.count for n in nodes), dtype=self._dtype)
        lazrs.decompress_points_with_chunk_table(compressed, self._laszip, out.view(np.uint8),
                                                 [(n.count, n.size) for n in nodes],
                                                 DecompressionSelection.all().to_lazrs())
        xyz_raw = np.stack([out["X"], out["Y"], out["Z"]], axis=1)  # (n, 3) int32
        which = np.repeat(np.arange(len(nodes)), [n.count for n in nodes])  # (n,) each point's node
        self._check_inside(xyz_raw, which, nodes, "point")
        return out


def _xyz(v) -> str:
    return "(" + ", ".join(f"{float(c):.3f}" for c in v) + ")"
