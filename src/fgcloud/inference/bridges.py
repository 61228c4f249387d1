"""Bridge decks among the points a model called building (issue #28: no model finds a bridge).

The network's bridge probability does not rank deck points, but what the network makes of a deck is
consistent: building (or ground, where the DTM runs over it). A building's roof meets the ground through
walls; a deck meets it level at both ends and stands above the terrain in between. ``deck_mask`` finds such
surfaces among the points predicted building, on a grid of cells (the rule and its constants were written
before they were scored: docs/model-selection.md, "Bridges by a deck rule"):

* **decks**: 8-connected components of building cells (a cell's surface: the median z of its building
  points), joined only where two surfaces differ by at most ``0.5 m + 0.2 d`` (d: the distance of the cell
  centres), so that a wall cuts a component; at least ``MIN_CELLS`` cells;
* **ends**: cells of a component with a 4-neighbour cell of predicted ground whose surface (median z of its
  ground points) differs by at most ``0.5 m + 0.2 c``; the two such cells farthest apart are the ends, at
  least ``max(3 c, 8 m)`` apart;
* **span**: the component's cells within ``1.5 c`` of the middle third of the segment between the ends; their
  median height above the DTM is at least 2 m, and 1.5 m above the lower end's (the DTM under an
  embankment road can lie metres below both ends: an end is where the deck meets predicted ground level).

* **seen whole**: a component with a building point within one cell of the edge of what the rule sees (the
  cloud's extent, a tile's context box) is not judged: beyond that edge lie walls or ground the data does not
  show (session 26, "B2": a roof that a file's edge cut was taken for a deck).

Not run below ``DeckRule.min_density`` (1 pt/m²): a deck must be several cells wide. The second form of the
rule; the first (the higher end, any density) made bridges of Danish buildings at 0.016 pt/m² and found
nothing on NRW (docs/model-selection.md).

It cannot find a deck that the network calls ground or vegetation, a deck level with the ground beside it,
or a bridge whose two ends are not both within ``CONTEXT_M`` of the tile (a longer one that a tile
border cuts).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_CELLS = 3


@dataclass(frozen=True)
class DeckRule:
    """The constants of the rule (metres), as written before it was scored."""

    step: float = 0.5  # surface difference allowed between neighbouring deck cells (+ slope * distance)
    slope: float = 0.2  # rise over run allowed between neighbouring cells (road grades and cambers, cell noise)
    min_span: float = 8.0  # the ends at least this far apart (and 3 cells)
    span_height: float = 2.0  # the middle of the deck this far above the DTM
    span_rise: float = 1.5  # ... and this far above its lower end
    #: below this (pt/m², cells above 2 m) a deck is too few cells wide to be told from a wall: not run
    min_density: float = 1.0

    def cell(self, density: float) -> float:
        """Cell size, metres: 1 m, or coarser where a 1 m cell would hold fewer than ~4 points."""
        return max(1.0, 2.0 / np.sqrt(density)) if density > 0 else 1.0


def _medians(keys: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct ``keys`` (sorted) and the median of ``values`` over each (the lower middle one)."""
    order = np.lexsort((values, keys))
    k = keys[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    counts = np.diff(np.r_[starts, len(k)])
    return k[starts], values[order][starts + (counts - 1) // 2]


def _lookup(table: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Index of each ``wanted`` key in the sorted ``table``, -1 where absent."""
    if not len(table):
        return np.full(len(wanted), -1, dtype=np.int64)
    pos = np.minimum(np.searchsorted(table, wanted), len(table) - 1)
    return np.where(table[pos] == wanted, pos, -1)


def deck_mask(x: np.ndarray, y: np.ndarray, z: np.ndarray, hag: np.ndarray, pred: np.ndarray,
              building: int, ground: int, cell: float, rule: DeckRule = DeckRule(),
              seen: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """Which points are bridge deck.

    x, y, z : (n,) float64 metres; hag : (n,) height above the DTM, metres; pred : (n,) int class index
    (-1: no prediction); building, ground : class indices; seen : (xmin, xmax, ymin, ymax) of what the points
    show, in the same metres (None: unbounded): a component within one cell of it is not judged.
    Returns (n,) bool: building points of a deck.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(x)
    out = np.zeros(n, dtype=bool)
    is_b = pred == building
    if is_b.sum() < MIN_CELLS:
        return out
    # cells on one lattice for the whole cloud (x, y are metres from its origin), whatever points a tile's
    # context holds: anchored at each context's minimum, the cells (and the decks) moved with the tiling
    ix = np.floor(x / cell).astype(np.int64)
    iy = np.floor(y / cell).astype(np.int64)
    ix -= ix.min() - 1  # +1: every neighbour index stays >= 0
    iy -= iy.min() - 1
    ny = int(iy.max()) + 2
    key = ix * ny + iy
    bkeys, bz = _medians(key[is_b], z[is_b])  # (m,) building cells and their surface
    _, bh = _medians(key[is_b], hag[is_b])
    is_g = pred == ground
    gkeys, gz = _medians(key[is_g], z[is_g]) if is_g.any() else (np.zeros(0, np.int64), np.zeros(0))
    bx, by = bkeys // ny, bkeys % ny
    m = len(bkeys)

    rows, cols = [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):  # each 8-neighbour pair once
        j = _lookup(bkeys, (bx + dx) * ny + (by + dy))
        i = np.flatnonzero(j >= 0)
        d = cell * np.hypot(dx, dy)
        smooth = np.abs(bz[i] - bz[j[i]]) <= rule.step + rule.slope * d
        rows.append(i[smooth])
        cols.append(j[i[smooth]])
    r, c = np.concatenate(rows), np.concatenate(cols)
    _, comp = connected_components(coo_matrix((np.ones(len(r)), (r, c)), shape=(m, m)), directed=False)

    end = np.zeros(m, dtype=bool)  # a cell that meets predicted ground level
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        j = _lookup(gkeys, (bx + dx) * ny + (by + dy))
        i = np.flatnonzero(j >= 0)
        end[i[np.abs(bz[i] - gz[j[i]]) <= rule.step + rule.slope * cell]] = True

    min_span = max(3 * cell, rule.min_span)
    deck = np.zeros(m, dtype=bool)
    sizes = np.bincount(comp)
    ends_per = np.bincount(comp[end], minlength=len(sizes))
    cut = np.zeros(len(sizes), dtype=bool)  # components that reach the edge of what is seen
    if seen is not None:
        xb, yb = x[is_b], y[is_b]
        near = (xb - seen[0] < cell) | (seen[1] - xb < cell) | (yb - seen[2] < cell) | (seen[3] - yb < cell)
        cut[comp[np.searchsorted(bkeys, key[is_b][near])]] = True
    for k in np.flatnonzero((sizes >= MIN_CELLS) & (ends_per >= 2) & ~cut):
        cells = np.flatnonzero(comp == k)
        e = cells[end[cells]]
        ex, ey = bx[e] * cell, by[e] * cell
        # the two ends: the farthest end from the first, then the farthest from that (deterministic)
        a = int(np.argmax(np.hypot(ex - ex[0], ey - ey[0])))
        b = int(np.argmax(np.hypot(ex - ex[a], ey - ey[a])))
        span = float(np.hypot(ex[b] - ex[a], ey[b] - ey[a]))
        if span < min_span:
            continue
        ux, uy = (ex[b] - ex[a]) / span, (ey[b] - ey[a]) / span
        px, py = bx[cells] * cell - ex[a], by[cells] * cell - ey[a]
        along, across = px * ux + py * uy, np.abs(px * uy - py * ux)
        mid = (along >= span / 3) & (along <= 2 * span / 3) & (across <= 1.5 * cell)
        if not mid.any():
            continue
        h_mid = float(np.median(bh[cells[mid]]))
        # the lower end: the DTM under an embankment road can lie metres below both ends
        h_end = float(min(bh[e[a]], bh[e[b]]))
        if h_mid >= rule.span_height and h_mid >= h_end + rule.span_rise:
            deck[cells] = True
    if deck.any():
        out[np.flatnonzero(is_b)[deck[np.searchsorted(bkeys, key[is_b])]]] = True
    return out


#: metres around a tile's core that the rule sees (the cores of the tiles there): a deck up to about this
#: long that a tile border cuts is still judged whole, with both its ends
CONTEXT_M = 60.0


def _context(tiled, tile, reach: float) -> np.ndarray:
    """The tile's core points, then those of the other tiles' cores within ``reach`` metres of it."""
    x0, x1, y0, y1 = tile.bounds  # (xmin, xmax, ymin, ymax); the outer tiles' are infinite
    parts = [tile.load_core()]
    for other in tiled.tiles:
        a0, a1, b0, b1 = other.bounds
        if other is tile or a0 > x1 + reach or a1 < x0 - reach or b0 > y1 + reach or b1 < y0 - reach:
            continue
        pts = other.load_core()
        near = (pts["x"] >= x0 - reach) & (pts["x"] <= x1 + reach) & (pts["y"] >= y0 - reach) & (pts["y"] <= y1 + reach)
        parts.append(pts[near])
    return np.concatenate(parts)


def mark_bridges(tiled, pred: np.ndarray, names: tuple[str, ...], dtm, rule: DeckRule = DeckRule(),
                 also: tuple[tuple[np.ndarray, int], ...] = ()) -> dict:
    """Set the deck points of every tile to the bridge class, in the per-point column ``pred``.

    Each tile is judged with the points of the cloud within ``CONTEXT_M`` of it (a deck's ends may lie
    beyond the core), but only its core points change; every tile reads the predictions as the model left
    them (the changes are written after the last tile), so the result does not depend on the tiling as
    long as a deck lies within a tile and its context. ``also``: (column, value) pairs set on the same
    points (segment's ASPRS code). Returns the report's figures.
    """
    from fgcloud.columns import gather, scatter

    need = ("bridge", "building", "ground")
    if not all(c in names for c in need) or dtm is None:
        return {"points": 0, "ran": False}
    bridge, building, ground = (names.index(c) for c in need)
    density = tiled.surface_density()
    if density < rule.min_density:
        return {"points": 0, "ran": False, "density": round(density, 3)}
    cell = rule.cell(density)
    lo, hi = tiled.extent  # the cloud's own points' box (a catalog's neighbours are never in a context)
    found = []
    for tile in tiled.tiles:
        if not tile.n_core:
            continue
        pts = _context(tiled, tile, CONTEXT_M)
        x0, x1, y0, y1 = tile.bounds  # the context's box: the core's ± CONTEXT_M (the outer tiles' are infinite)
        seen = (max(lo[0], x0 - CONTEXT_M), min(hi[0], x1 + CONTEXT_M), max(lo[1], y0 - CONTEXT_M),
                min(hi[1], y1 + CONTEXT_M))
        p = gather(pred, pts["index"]).astype(np.int64)
        if not (p[: tile.n_core] == building).any():
            continue
        hag = dtm.height(pts["x"], pts["y"], pts["z"]).astype(np.float64)
        deck = deck_mask(pts["x"].astype(np.float64), pts["y"].astype(np.float64), pts["z"].astype(np.float64),
                         hag, p, building, ground, cell, rule, seen)
        found.append(pts["index"][: tile.n_core][deck[: tile.n_core]])
    index = np.concatenate(found) if found else np.zeros(0, dtype=np.int64)
    scatter(index, (pred, np.full(len(index), bridge, dtype=pred.dtype)),
            *((col, np.full(len(index), value, dtype=col.dtype)) for col, value in also))
    return {"points": int(len(index)), "ran": True, "cell_m": round(cell, 2)}
