"""``scatter`` / ``gather``: the same values as fancy indexing, and a column's resident pages bounded by a window."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fgcloud import columns
from fgcloud.tiling import engine
from fgcloud.tiling.engine import PointColumns, gather, scatter


def resident_kb(path: Path) -> int:
    """Resident kB of this process's mappings of ``path`` (``/proc/self/smaps``)."""
    kb, inside = 0, False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        if "-" in line.split(" ", 1)[0] and len(line.split()) >= 5:
            inside = line.rstrip().endswith(str(path))
        elif inside and line.startswith("Rss:"):
            kb += int(line.split()[1])
    return kb


@pytest.mark.parametrize("window", [4096, 1 << 20, 1 << 40])
def test_scatter_and_gather_equal_fancy_indexing(tmp_path, monkeypatch, window):
    monkeypatch.setattr(engine, "SCATTER_WINDOW_BYTES", window)
    n = 300_000
    rng = np.random.default_rng(1)
    index = rng.permutation(n)[:120_000]  # a tile's points, from all over the file
    cols = PointColumns(tmp_path, n)
    a, b = cols.add("a", np.float64, np.nan), cols.add("b", np.uint8)
    va, vb = rng.random(len(index)), rng.integers(0, 255, len(index), dtype=np.uint8)
    scatter(index, (a, va), (b, vb))
    ref_a, ref_b = np.full(n, np.nan), np.zeros(n, np.uint8)
    ref_a[index], ref_b[index] = va, vb
    np.testing.assert_array_equal(np.asarray(a), ref_a)
    np.testing.assert_array_equal(np.asarray(b), ref_b)
    probe = rng.integers(0, n, 50_000)
    np.testing.assert_array_equal(gather(a, probe), ref_a[probe])
    assert gather(b, np.zeros(0, np.int64)).dtype == np.uint8


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/smaps (Linux)")
def test_scatter_keeps_a_column_resident_set_within_a_window(tmp_path, monkeypatch):
    # 10^7 float64 = 80 MB; a scattered tile of 5*10^5 points touches nearly every page with plain indexing
    monkeypatch.setattr(columns, "SCATTER_WINDOW_BYTES", 4 << 20)
    n = 10_000_000
    cols = PointColumns(tmp_path, n)
    col = cols.add("mean", np.float64)
    index = np.random.default_rng(0).permutation(n)[:500_000]
    values = np.ones(len(index))
    path = tmp_path / "column_mean.bin"
    peak = 0
    real_release = columns.release_range

    def watched(array, lo, hi):  # the column's resident set just before each window is released
        nonlocal peak
        peak = max(peak, resident_kb(path))
        real_release(array, lo, hi)

    monkeypatch.setattr(columns, "release_range", watched)
    scatter(index, (col, values))
    # one window (4 MB) and its edges: the page cache may hold file pages in folios of up to 2 MB
    assert 0 < peak <= 4096 + 2 * 2048, peak
    assert resident_kb(path) <= 2 * 2048
    assert float(np.asarray(col).sum()) == len(index)
    col[index] = values  # plain fancy indexing touches the whole column: what the window avoids
    assert resident_kb(path) > 60_000


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/smaps (Linux)")
@pytest.mark.parametrize("fill", [0, np.nan])
def test_a_new_column_is_filled_without_becoming_resident(tmp_path, monkeypatch, fill):
    monkeypatch.setattr(engine, "SCATTER_WINDOW_BYTES", 4 << 20)
    path = tmp_path / "column_mean.bin"
    peak = 0
    real_release = engine.release_range

    def watched(array, lo, hi):
        nonlocal peak
        peak = max(peak, resident_kb(path))
        real_release(array, lo, hi)

    real_release_pages = engine.release_pages

    def watched_pages(array):  # add() ends with a release of the whole column: the fill's pages before it
        nonlocal peak
        peak = max(peak, resident_kb(path))
        real_release_pages(array)

    monkeypatch.setattr(engine, "release_range", watched)
    monkeypatch.setattr(engine, "release_pages", watched_pages)
    col = PointColumns(tmp_path, 10_000_000).add("mean", np.float64, fill)  # 80 MB
    assert peak <= 4096 + 2 * 2048 and resident_kb(path) <= 2 * 2048, peak
    head = np.asarray(col[:1000])
    assert (np.isnan(head).all() if fill != 0 else (head == 0).all()) and col.shape == (10_000_000,)
