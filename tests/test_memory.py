"""Memory does not grow with the file (issue #19): peak anonymous and total RSS at 10^7 points within 20% of 10^6;
and the spill's memory does not grow with the halo (issue #29)."""

from __future__ import annotations

import pytest

from fgcloud.bench.memory import measure
from tests.conftest import REPO, shared

COMMANDS = {
    "filter": lambda src, out: ["filter", "-q", src, "-o", out],
    "sample": lambda src, out: ["sample", "-q", src, "-o", out, "--ratio", "0.25"],
    "stats": lambda src, out: ["stats", "--json", src],
}


def spill_peak(paths, tmp_path, halo: float, tile_points: int = 100_000) -> tuple[int, int]:
    """(traced peak of the spill's chunk loop, bytes of its candidate map): six IGN tiles (411,318 points), one
    chunk. The candidate map (block -> tiles) is built before tracing: it depends on the grid and the tiles, not
    on the points."""
    import tracemalloc

    from fgcloud.io import open_cloud
    from fgcloud.tiling import TiledCloud
    from fgcloud.tiling.plan import split_tiles

    tiled = TiledCloud([open_cloud(p) for p in paths], tmp_path)
    tiled.decode()
    tiled.halo = halo
    cand = tiled._halo_candidates(split_tiles(tiled.histogram, tile_points))
    tiled._halo_candidates = lambda rects: cand
    tracemalloc.start()
    try:
        tiled.spill(tile_points, halo, chunk_points=500_000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert sum(t.n_halo for t in tiled.tiles) > (1.5 * tiled.n_points if halo else -1)
    return peak, cand[0].nbytes + cand[1].nbytes


def test_the_spill_does_not_grow_with_the_halo(tmp_path):
    """The filter's default (dtm) asks a 28 m halo: about two halo copies a point here, seven around tiles of
    20,000 points. Every (point, candidate tile) pair of a chunk was tested at once, about 100 bytes a pair: the
    spill's peak grew with the halo and the tile count (the 10^7-point peak of the slow test below, 301 MB against
    232 at 10^6). Now the pairs go HALO_PAIRS at a time: a wide halo costs one slice of pairs more, whatever the
    chunk."""
    from fgcloud.tiling.tiled import HALO_PAIRS

    paths = sorted(shared("als/ign/tiles_770500_6277500").glob("*.laz"))
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    narrow, _ = spill_peak(paths, tmp_path / "a", 0.0)
    wide, cand = spill_peak(paths, tmp_path / "b", 28.0)
    assert wide - narrow <= cand + 150 * HALO_PAIRS, (narrow, wide, cand)


def test_the_spill_candidate_map_is_per_block_not_per_cell(tmp_path):
    """The map from the histogram's cells to the tiles whose halo reaches them held every cell of every tile's
    ring: with a 28 m halo on the IGN grid's 0.25 m cells around tiles of 20,000 points, 26 rings of 10^5 cells,
    78 MB while it was built, 15 MB kept. Per block of about a quarter of the halo it is a few hundred entries
    a tile."""
    paths = sorted(shared("als/ign/tiles_770500_6277500").glob("*.laz"))
    _, cand = spill_peak(paths, tmp_path, 28.0, tile_points=20_000)
    assert cand < 1_000_000, cand


@pytest.fixture(scope="module")
def replicated(tmp_path_factory):
    from fgcloud.bench.replicate import replicate

    bcts = sorted(shared("bench/bcts").glob("*.laz"))
    folder = tmp_path_factory.mktemp("memory")
    files = {}
    for n in (1_000_000, 10_000_000):
        files[n] = folder / f"bcts_{n}.laz"
        replicate(bcts, files[n], n)
    return folder, files


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_peak_anonymous_memory_is_flat_from_1e6_to_1e7_points(replicated, command):
    folder, files = replicated
    peaks, totals = {}, {}
    for n, src in files.items():
        out = folder / f"out_{command}_{n}.laz"
        got = measure(COMMANDS[command](src, out), cwd=REPO)
        peaks[n], totals[n] = got["peak_RssAnon_mb"], got["peak_VmRSS_mb"]
        out.unlink(missing_ok=True)
    assert peaks[10_000_000] <= 1.2 * peaks[1_000_000], peaks
    # and the total: memory-mapped result columns count as file-backed, and they must not grow either
    assert totals[10_000_000] <= 1.2 * totals[1_000_000], totals
