"""Per-point columns on disk, written and read window by window so that memory does not grow with the file.

A leaf module (numpy only): the tiling engine's ``PointColumns``, the stages and the sampling kernels use it.
"""

from __future__ import annotations

import numpy as np

#: bytes of one column that ``scatter`` writes before it releases them
SCATTER_WINDOW_BYTES = 32 << 20


def scatter(index: np.ndarray, *pairs: tuple[np.ndarray, np.ndarray]) -> None:
    """``column[index] = values`` for each (column, values) pair, window by window of the global index.

    A tile's points come from all over its file (a scanner writes flight lines, a tile is a square), so one
    fancy assignment touches nearly every page of a disk-backed column before the release after the tile: the
    resident set peaked at the column's size (8 bytes a point: 730 MB of the filter's mean distances at 10^8).
    Here the points are grouped by window (a stable radix sort of small window numbers), and each window's pages
    are released once written, so a tile costs at most one window per column.
    """
    if len(index) == 0 or not pairs:
        return
    width = max(column.itemsize for column, _ in pairs)
    n = len(pairs[0][0])
    per = max(SCATTER_WINDOW_BYTES // width, 1)
    if n <= per or getattr(pairs[0][0], "_mmap", None) is None:
        for column, values in pairs:
            column[index] = values
        return
    for w, sel in _windows(index, per, n):
        rows = index[sel]
        for column, values in pairs:
            column[rows] = values[sel]
            release_range(column, w * per, min((w + 1) * per, n))


def gather(column: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``column[index]`` as a new array, window by window with each window's pages released (see ``scatter``)."""
    n = len(column)
    per = max(SCATTER_WINDOW_BYTES // column.itemsize, 1)
    if n <= per or len(index) == 0 or getattr(column, "_mmap", None) is None:
        return np.asarray(column[index])
    out = np.empty(len(index), dtype=column.dtype)
    for w, sel in _windows(index, per, n):
        out[sel] = column[index[sel]]
        release_range(column, w * per, min((w + 1) * per, n))
    return out


def _windows(index: np.ndarray, per: int, n: int):
    """(window number, positions in ``index`` of its rows) for every window of ``per`` rows that ``index`` hits,
    in window order; positions keep their order within a window (a stable radix sort of the window numbers)."""
    window = index // per
    order = np.argsort(window.astype(np.uint16 if n // per < 1 << 16 else np.int64), kind="stable")
    ends = np.cumsum(np.bincount(window, minlength=n // per + 1))
    starts = ends - np.diff(ends, prepend=0)
    for w in np.flatnonzero(ends > starts):
        yield int(w), order[starts[w] : ends[w]]


def release_range(array: np.ndarray, lo: int, hi: int) -> None:
    """``release_pages`` for the rows ``lo:hi`` of a 1-D disk-backed column only."""
    import mmap

    m = getattr(array, "_mmap", None)
    if m is None or not hasattr(m, "madvise") or hi <= lo:
        return
    base = array.offset % mmap.ALLOCATIONGRANULARITY  # where the rows start inside the map
    first = (base + lo * array.itemsize) // mmap.PAGESIZE * mmap.PAGESIZE
    last = min(len(m), -(-(base + hi * array.itemsize) // mmap.PAGESIZE) * mmap.PAGESIZE)
    if last > first:
        m.madvise(mmap.MADV_DONTNEED, first, last - first)


def release_pages(array: np.ndarray) -> None:
    """Let the kernel drop a disk-backed column's pages from this process's memory.

    A memory map's touched pages count in the resident set until unmapped, so a column of one value
    per point grows with the file (24 bytes a point for the filter: 2.4 GB at 10^8). The columns are
    shared file mappings: ``MADV_DONTNEED`` drops the pages from the process and keeps the data (in
    the page cache, then on disk); the next access reads them back.
    """
    import mmap

    m = getattr(array, "_mmap", None)
    if m is not None and hasattr(m, "madvise"):
        m.madvise(mmap.MADV_DONTNEED)
