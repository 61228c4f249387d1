"""An input's raw point records, readable by range (in place for LAS, from a record cache otherwise), and the
stamp that refuses a file replaced or rewritten between the passes that read it."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from pathlib import Path

import laspy
import numpy as np

from fgcloud.errors import InputError
from fgcloud.io.reader import PointCloud

#: bytes of an input hashed into its stamp (``_stamp``), read before and after every pass that reads it again:
#: the header, the VLRs and the first points or LAZ chunk, cheap next to a pass
STAMP_BYTES = 64 << 10



class RecordStore:
    """The raw point records of one input, readable by range: in place for LAS, cached otherwise.

    ``cache_path`` None on a compressed input means no cache: every pass decodes the file again (chosen
    when the work folder's disk cannot hold the cache beside the spill, see ``TiledCloud._decode``)."""

    def __init__(self, cloud: PointCloud, cache_path: Path | None) -> None:
        self.cloud = cloud
        self.cache_path = cache_path
        self.dtype = cloud.header.point_format.dtype()
        self._stamp = _stamp(cloud)

    @property
    def decodes(self) -> bool:
        """True if every pass decodes the input again (a compressed input without a record cache)."""
        return self.cache_path is None and not self.cloud.direct_records

    @property
    def rereads(self) -> bool:
        """True if every pass reads the input file again (LAS in place, or decoded again)."""
        return self.cache_path is None and not self.cloud.in_memory

    def _check_unchanged(self) -> None:
        if _stamp(self.cloud) != self._stamp:
            raise InputError(f"{self.cloud.name}: changed while being read (replaced or rewritten: its inode, size, "
                             "times or first bytes are not what they were when the run began)")

    def read(self, start: int, count: int) -> laspy.ScaleAwarePointRecord:
        if self.decodes:
            raise ValueError("a store that decodes its input is read in order, with chunks()")
        if self.cache_path is None:
            array = self.cloud.read_records(start, count)
        else:
            with open(self.cache_path, "rb") as f:
                f.seek(start * self.dtype.itemsize)
                array = np.fromfile(f, dtype=self.dtype, count=count)
        if len(array) != count:  # a LAS file read in place was truncated while the run went on
            raise InputError(f"{self.cloud.name}: changed while being read: {len(array)} of the {count} points from "
                             f"point {start} are there")
        return self.cloud.record(array)

    def chunks(self, chunk: int) -> Iterator[tuple[int, laspy.ScaleAwarePointRecord]]:
        """Yield ``(start, records)`` over the whole input, ``chunk`` records at a time.

        A pass that reads the input file again checks, before and after, that the file is the one the
        run began with (``_stamp``): a file replaced or rewritten between passes is refused, not mixed."""
        if self.rereads:
            self._check_unchanged()
        if self.decodes:
            start = 0
            try:
                for records in self.cloud.chunks(chunk):
                    yield start, records
                    start += len(records)
            except InputError:  # a file rewritten during the pass reads as corrupt: say what happened
                if self.rereads:
                    self._check_unchanged()
                raise
        else:
            for start in range(0, self.cloud.point_count, chunk):
                yield start, self.read(start, min(chunk, self.cloud.point_count - start))
        if self.rereads:
            self._check_unchanged()



def stamp(cloud: PointCloud) -> tuple | None:
    """What tells the input file from another or from itself rewritten, cheaply: its device and inode (a
    file renamed over it), size, modification and status-change times in ns (``os.utime`` can set the first
    back, not the second), and a hash of its first STAMP_BYTES (the header, the VLRs and the first points:
    what a filesystem with coarse timestamps could miss). None if it cannot be read."""
    try:
        with open(cloud.path, "rb") as f:
            st = os.fstat(f.fileno())
            head = f.read(STAMP_BYTES)
    except OSError:
        return None
    digest = hashlib.blake2b(head, digest_size=16).digest()
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns, digest


_stamp = stamp  # the name the tiler's passes (and their tests) use
