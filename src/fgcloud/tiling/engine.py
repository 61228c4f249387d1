"""Running tile jobs and collecting per-point results (the pipeline's building blocks).

``map_tiles`` runs a plain function over tiles, in joblib worker processes when ``n_jobs != 1``,
and yields the results in tile order (so a run is deterministic whatever the number of
workers). ``PointColumns`` holds per-point results in disk-backed arrays indexed by the global
point index (``fgcloud.columns``), so memory does not grow with the file. Writing is
``fgcloud.runner.pipeline``'s.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TypeVar

import laspy
import numpy as np

from fgcloud.columns import SCATTER_WINDOW_BYTES, gather, release_pages, release_range, scatter  # noqa: F401 (re-exported)
from fgcloud.io.writer import convert_records  # noqa: F401 (re-exported)
from fgcloud.tiling.tiled import Tile

R = TypeVar("R")


def resolve_jobs(n_jobs: int) -> int:
    """``-1`` means one worker per core; anything below 1 is invalid."""
    if n_jobs == -1:
        return os.cpu_count() or 1
    if n_jobs < 1:
        from fgcloud.errors import OptionError

        raise OptionError(f"--jobs must be >= 1 or -1 for all cores (got {n_jobs})")
    return n_jobs


def map_tiles(job: Callable[[Tile], R], tiles: Sequence[Tile], n_jobs: int = 1) -> Iterator[R]:
    """Yield ``job(tile)`` for every tile, in tile order, on ``n_jobs`` processes."""
    n_jobs = resolve_jobs(n_jobs)
    if n_jobs == 1 or len(tiles) <= 1:
        for tile in tiles:
            yield job(tile)
        return
    from joblib import Parallel, delayed

    workers = min(n_jobs, len(tiles))
    threads = max(1, (os.cpu_count() or 1) // workers)
    parallel = Parallel(n_jobs=workers, return_as="generator", backend="loky")
    yield from parallel(delayed(_in_worker)(job, tile, threads) for tile in tiles)


def _in_worker(job: Callable[[Tile], R], tile: Tile, threads: int) -> R:
    """Run ``job`` in a worker process with its share of the cores for the compiled kernels."""
    import numba

    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    return job(tile)


class PointColumns:
    """Per-point result columns on disk, indexed by global point index."""

    def __init__(self, workdir: Path, n_points: int) -> None:
        self.workdir = Path(workdir)
        self.n_points = n_points
        self._columns: dict[str, np.ndarray] = {}

    def add(self, name: str, dtype: np.dtype | type, fill: float | int = 0) -> np.ndarray:
        path = self.workdir / f"column_{name}.bin"
        if self.n_points == 0:
            column = np.zeros(0, dtype=dtype)
        else:
            # reserve the blocks first: a memory map over a sparse file on a full disk dies of SIGBUS
            # at the first page it cannot write; a failed reservation is a clean ENOSPC instead
            size = self.n_points * np.dtype(dtype).itemsize + 4096
            try:
                with open(path, "wb") as f:
                    os.posix_fallocate(f.fileno(), 0, size)
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror, str(path)) from None
            column = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=(self.n_points,))
            if fill != 0:  # reserved blocks read as zeros; other fills go in windows, each released (at 10^8
                # points a whole-column fill made 800 MB of a float64 column resident at once)
                per = max(SCATTER_WINDOW_BYTES // column.itemsize, 1)
                for a in range(0, self.n_points, per):
                    column[a : a + per] = fill
                    release_range(column, a, min(a + per, self.n_points))
            release_pages(column)
        self._columns[name] = column
        return column

    def __getitem__(self, name: str) -> np.ndarray:
        return self._columns[name]

    def release(self) -> None:
        """Drop every column's pages from this process (``release_pages``)."""
        for column in self._columns.values():
            release_pages(column)


ChunkFn = Callable[[int, laspy.ScaleAwarePointRecord], "laspy.ScaleAwarePointRecord | None"]
