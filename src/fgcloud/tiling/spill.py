"""The spill: a tile's points on disk as the input's raw integer coordinates (``SPILL_DTYPE``), ``SpillCodec``
to turn them back into ``BLOCK_DTYPE`` with the bits of ``to_block``, and ``Tile``, the picklable record a tile
job receives."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np

from fgcloud.tiling.block import BLOCK_DTYPE, _attributes, _metres

#: How a tile's points are stored on disk (the spill): the raw integer coordinates of the input records
#: instead of float64 metres (31 instead of 43 bytes a point); ``SpillCodec`` turns them back into
#: BLOCK_DTYPE with the same arithmetic as ``to_block``, so a tile job sees the same bits.
SPILL_DTYPE = np.dtype(
    [
        ("X", "<i4"),
        ("Y", "<i4"),
        ("Z", "<i4"),
        *[(name, BLOCK_DTYPE[name].str) for name in BLOCK_DTYPE.names[3:]],
    ]
)



#: records a tile load reads and decodes at a time
LOAD_CHUNK = 1 << 16



@dataclass(frozen=True)
class SpillCodec:
    """What turns SPILL_DTYPE records back into BLOCK_DTYPE: per input, its first global index, scales,
    offsets and metric factors, and the cloud origin. Small and picklable (it travels with every Tile)."""

    starts: tuple[int, ...]
    scales: tuple[tuple[float, float, float], ...]
    offsets: tuple[tuple[float, float, float], ...]
    factors: tuple[tuple[float, float], ...]
    origin: tuple[float, float, float]

    def encode(self, points: laspy.ScaleAwarePointRecord, first_index: int) -> np.ndarray:
        """The records as SPILL_DTYPE (raw coordinates, the attributes and global indices of ``to_block``)."""
        out = np.empty(len(points), dtype=SPILL_DTYPE)
        out["X"], out["Y"], out["Z"] = points.X, points.Y, points.Z
        _attributes(points, out, first_index)
        return out

    def xy(self, raw: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The metric x and y of SPILL_DTYPE records of input ``k`` (what ``decode`` gives them)."""
        return tuple(_metres(raw[axis], self.scales[k][d], self.offsets[k][d], self.factors[k][0], self.origin[d])
                     for d, axis in enumerate("XY"))

    def decode(self, raw: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """SPILL_DTYPE records (in global index order) as BLOCK_DTYPE, bit for bit what ``to_block`` gives;
        into ``out`` (a BLOCK_DTYPE array of the same length) when given."""
        if out is None:
            out = np.empty(len(raw), dtype=BLOCK_DTYPE)
        for name in BLOCK_DTYPE.names[3:]:
            out[name] = raw[name]
        # points keep their global order in a spill file, so each input's points are one slice
        bounds = np.searchsorted(raw["index"], np.asarray(self.starts[1:], dtype=np.int64))
        edges = [0, *bounds.tolist(), len(raw)]
        for k in range(len(self.starts)):
            a, b = edges[k], edges[k + 1]
            if b > a:
                for d, (axis, name) in enumerate(zip("XYZ", "xyz", strict=True)):
                    _metres(raw[axis][a:b], self.scales[k][d], self.offsets[k][d], self.factors[k][d // 2],
                            self.origin[d], out=out[name][a:b])
        return out



@dataclass(frozen=True)
class Tile:
    """One tile: its core rectangle (metres, relative to the cloud origin) and its spill files.

    Core and halo points are SPILL_DTYPE records (``codec`` decodes them); ``context_path`` holds the
    neighbouring files' points of the halo, already BLOCK_DTYPE (catalogs only)."""

    id: int
    bounds: tuple[float, float, float, float]
    core_path: str
    halo_path: str
    n_core: int
    n_halo: int
    codec: SpillCodec | None = None
    context_path: str = ""
    n_context: int = 0

    def load_core(self) -> np.ndarray:
        """The tile's core points alone (BLOCK_DTYPE, global input order)."""
        core = np.empty(self.n_core, dtype=BLOCK_DTYPE)
        self._read_spill(self.core_path, core)
        return core

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        """The tile's core and halo points, each a BLOCK_DTYPE array in global input order.

        Read and decoded LOAD_CHUNK records at a time into the result, so a load holds little more than
        the result (43 bytes a point)."""
        core = np.empty(self.n_core, dtype=BLOCK_DTYPE)
        self._read_spill(self.core_path, core)
        halo = np.empty(self.n_halo + self.n_context, dtype=BLOCK_DTYPE)
        self._read_spill(self.halo_path, halo[: self.n_halo])
        if self.n_context:  # context indices come after every point of the cloud: appended last
            with open(self.context_path, "rb") as f:
                got = f.readinto(halo[self.n_halo :].view(np.uint8))
            if got != self.n_context * BLOCK_DTYPE.itemsize:
                raise OSError(f"{self.context_path}: spill file holds {got // BLOCK_DTYPE.itemsize} of its "
                              f"{self.n_context} points (removed or truncated while the run went on)")
        return core, halo

    def _read_spill(self, path: str, out: np.ndarray) -> None:
        if not len(out):
            return
        assert self.codec is not None
        with open(path, "rb") as f:
            for a in range(0, len(out), LOAD_CHUNK):
                b = min(a + LOAD_CHUNK, len(out))
                raw = np.fromfile(f, dtype=SPILL_DTYPE, count=b - a)
                if len(raw) != b - a:
                    raise OSError(f"{path}: spill file holds {a + len(raw)} of its {len(out)} points (removed or "
                                  "truncated while the run went on)")
                self.codec.decode(raw, out[a:b])

    def remove(self) -> None:
        """Delete the tile's spill files (done with it: a long run gives its disk back tile by tile)."""
        for path in (self.core_path, self.halo_path, self.context_path):
            if path:
                Path(path).unlink(missing_ok=True)



def _append_grouped(block: np.ndarray, tile: np.ndarray, paths: list[Path], counts: np.ndarray) -> None:
    """Append each point of ``block`` to the file of its tile, keeping their order."""
    if len(block) == 0:
        return
    order = np.argsort(tile, kind="stable")
    tile_sorted = tile[order]
    grouped = block[order]  # one gather; each tile's points are then one contiguous slice
    starts = np.flatnonzero(np.r_[True, tile_sorted[1:] != tile_sorted[:-1]])
    ends = np.r_[starts[1:], len(order)]
    for s, e in zip(starts, ends, strict=True):
        t = int(tile_sorted[s])
        try:
            with open(paths[t], "ab") as f:
                f.write(memoryview(grouped[s:e]))
        except OSError as exc:  # disk full, file size limit: name the file
            raise OSError(exc.errno, exc.strerror, str(paths[t])) from None
        counts[t] += e - s
