"""Elevated plateaus bounded by step edges: roofs wider than SMRF's window (issue #28 item 7).

SMRF's opening removes an object only when a window fits across it: a flat roof more than about twice
``window`` across (36 m by default) survives every opening and becomes terrain, so its points are ground
and their height above the DTM is 0 m (``pdal/sample_c.las``: a 50 m roof over 87% of the file came out
90-95% ground; the warehouses of IGN's ``test_semis_2023_0292``). A wider window flattens hills instead.
What a roof has and a hill has not is a wall: the roof is a surface that is smooth inside and whose
outline is a step *down* nearly all round. A natural plateau (a terrace, a mesa on a slope) joins the
terrain smoothly on some side.

On SMRF's ground candidates (the minimum surface without the opening's objects; NaN = empty or object):

1. **Gaps bridged**: empty and object cells take the lowest of their filled neighbours, ``GAP`` metres deep
   from each side, so a wall's shadow (no points at all for ~10 m beside a 25 m roof in sample_c) becomes
   a step between the two sides that meet in it, a pond or a river joins its banks, and the terrain runs on
   under trees and small buildings (a row of trees along a wall no longer joins a roof to the ground);
   wider voids stay empty (unknown).
2. **Regions**: 8-neighbouring cells join when their heights differ by less than the step
   ``max(STEP, STEP_SLOPE * cell)`` (1.5 m at 1 m cells: a slope of 56 degrees; at coarse cells a 45
   degree slope, so that hills on 3-6 m rasters of sparse surveys do not break into steps).
3. **Candidates**: regions of at least ``(2 radius + 1)^2`` cells (``radius`` = SMRF's largest window in
   cells): anything smaller has no window-wide square in it and SMRF's opening already saw it.
4. **The outline**: of the region with its holes filled (what stands on a roof, a courtyard inside a
   terrain region, say nothing about its outline), each boundary cell is *down* (every neighbour outside
   lower by more than the step + ``DROP``), *up* (one higher by that much), *other*, *void* (only empty
   neighbours) or *edge* (on the raster's border: the tile's edge, where nothing is known).
5. **A roof**: a candidate whose known outline (down + up + other) is at least ``DOWN_SHARE`` down, with
   ``EDGE_SHARE`` or less of its outline on the raster's edge, and whose relief (2nd to 98th percentile of
   its heights) is at most ``RELIEF``: roofs are flat or gently pitched (3 m on sample_c, 0.2-7 m on the
   IGN warehouses), while a terrace cut by a cliff, its other sides at the file's edge, is not (ISPRS
   ``samp53``: 51 m inside, the one false roof before this bound). Its cells leave the ground set; the DTM
   under it is then filled from the terrain round it (``dtm.fill_empty``).

Bounds: a roof cut by the tile's edge over half its outline or more, one that joins the terrain smoothly
(an earth ramp, a car park deck reached by a road at the same height, trees as tall as the roof along
more than a fifth of its outline, ``pdal/autzen_class.las``) stays terrain. The other way round, a natural
plateau whose only known neighbours are lower on every side (an island mesa with sea round it, a butte
cut by no tile edge) is taken for a roof. Memory: three rasters (the bridged surface, the labels, the union-find parents), plus
per candidate its bounding box; time O(cells).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: metres: the smallest step between neighbouring cells that separates two regions
STEP = 1.5
#: rise over run: at coarse cells the step is this slope across one cell (natural slopes stay joined)
STEP_SLOPE = 1.0
#: metres beyond the step for a wall to count as a step down (or up)
DROP = 0.5
#: a roof's known outline is at least this share steps down
DOWN_SHARE = 0.8
#: a region with more than this share of its outline on the raster's edge is not judged
EDGE_SHARE = 0.5
#: metres into an empty area that its sides are extended (gap bridging, step 1)
GAP = 10.0
#: metres: the most a roof's heights spread (2nd to 98th percentile, step 5)
RELIEF = 10.0


def plateau_step(cell: float) -> float:
    """The height difference (metres) between neighbouring cells of ``cell`` metres that separates regions."""
    return max(STEP, STEP_SLOPE * cell)


def elevated_plateaus(surface: np.ndarray, cell: float, radius: int) -> np.ndarray:
    """The cells of regions of ``surface`` that are roofs by the module's rule. (nx, ny) bool.

    surface : (nx, ny) float64, SMRF's ground candidates, NaN = empty or object cell.
    cell : metres per cell; radius : SMRF's largest opening radius, in cells.
    """
    from scipy import ndimage

    out = np.zeros(surface.shape, dtype=bool)
    min_cells = (2 * radius + 1) ** 2
    if surface.size < min_cells:
        return out
    bridged = bridge_gaps(surface, int(math.ceil(GAP / cell)))
    step = plateau_step(cell)
    labels, n = _label_smooth(bridged, step)
    sizes = np.bincount(labels[labels >= 0], minlength=n)
    candidates = np.nonzero(sizes >= min_cells)[0]
    if len(candidates) == 0:
        return out
    boxes = ndimage.find_objects(labels + 1)  # label -1 (empty) becomes 0: no box
    for lab in candidates:
        box = _padded(boxes[lab], surface.shape)
        region = labels[box] == lab
        heights = surface[box][region]
        heights = heights[np.isfinite(heights)]
        if len(heights) == 0 or np.subtract(*np.percentile(heights, [98, 2])) > RELIEF:
            continue
        counts = outline(bridged[box], ndimage.binary_fill_holes(region), _on_edge(box, surface.shape), step + DROP)
        if is_roof(counts):
            out[box] |= region & np.isfinite(surface[box])  # bridged cells are empty or objects already
    return out


def is_roof(counts: dict[str, int]) -> bool:
    """The decision of step 5 on an outline's counts (``outline``)."""
    known = counts["down"] + counts["up"] + counts["other"]
    perimeter = known + counts["void"] + counts["edge"]
    return known > 0 and counts["down"] >= DOWN_SHARE * known and counts["edge"] <= EDGE_SHARE * perimeter


def outline(z: np.ndarray, mask: np.ndarray, edge: np.ndarray, drop: float) -> dict[str, int]:
    """Count a region's boundary cells by what lies beyond them (step 4).

    z : (a, b) the bridged surface (NaN = void) round the region; mask : (a, b) bool, the region with its
    holes filled; edge : (a, b) bool, cells on the raster's border; drop : metres for a step.
    """
    from scipy import ndimage

    eight = np.ones((3, 3), dtype=bool)
    outside = ~mask
    boundary = mask & ndimage.binary_dilation(outside, eight)
    on_edge = mask & edge
    known = outside & np.isfinite(z)
    highest = ndimage.maximum_filter(np.where(known, z, -np.inf), footprint=eight, mode="constant", cval=-np.inf)
    seen = boundary & np.isfinite(highest)
    down = seen & (z - highest > drop)
    up = seen & (highest - z > drop)
    return {"down": int(down.sum()), "up": int(up.sum()), "other": int((seen & ~down & ~up).sum()),
            "void": int((boundary & ~seen & ~on_edge).sum()), "edge": int(on_edge.sum())}


def bridge_gaps(surface: np.ndarray, cells: int) -> np.ndarray:
    """Empty cells (NaN) take the lowest filled 8-neighbour, ``cells`` rings deep (step 1). A copy."""
    from scipy import ndimage

    out = surface.copy()
    for _ in range(cells):
        hole = ~np.isfinite(out)
        if not hole.any():
            break
        lowest = ndimage.minimum_filter(np.where(hole, np.inf, out), size=3, mode="nearest")
        fill = hole & np.isfinite(lowest)
        if not fill.any():
            break
        out[fill] = lowest[fill]
    return out


def _padded(box: tuple[slice, slice], shape: tuple[int, int]) -> tuple[slice, slice]:
    """``box`` one cell wider on each side, within the raster: the outline's neighbours are in it."""
    return tuple(slice(max(s.start - 1, 0), min(s.stop + 1, n)) for s, n in zip(box, shape, strict=True))


def _on_edge(box: tuple[slice, slice], shape: tuple[int, int]) -> np.ndarray:
    """(a, b) bool over ``box``: the cells on the raster's border."""
    (r, c), (nx, ny) = box, shape
    edge = np.zeros((r.stop - r.start, c.stop - c.start), dtype=bool)
    edge[0, :] |= r.start == 0
    edge[-1, :] |= r.stop == nx
    edge[:, 0] |= c.start == 0
    edge[:, -1] |= c.stop == ny
    return edge


@njit(cache=True)
def _root(parent, a):  # pragma: no cover - compiled
    while parent[a] != a:
        parent[a] = parent[parent[a]]  # path halving
        a = parent[a]
    return a


@njit(cache=True)
def _label_smooth(z, step):  # pragma: no cover - compiled
    """Regions of 8-neighbouring finite cells within ``step`` of each other (union-find: edge-weighted
    connectivity, which ``ndimage.label`` cannot do). Returns ((nx, ny) int32 labels, -1 = empty; count),
    numbered in raster order."""
    nx, ny = z.shape
    parent = np.arange(nx * ny, dtype=np.int32)
    for i in range(nx):
        for j in range(ny):
            v = z[i, j]
            if not np.isfinite(v):
                continue
            for di, dj in ((1, -1), (1, 0), (1, 1), (0, 1)):  # each pair of neighbours once
                k, m = i + di, j + dj
                if k >= nx or m < 0 or m >= ny:
                    continue
                w = z[k, m]
                if np.isfinite(w) and abs(w - v) < step:
                    ra, rb = _root(parent, i * ny + j), _root(parent, k * ny + m)
                    if ra != rb:
                        parent[max(ra, rb)] = min(ra, rb)
    labels = np.full((nx, ny), -1, dtype=np.int32)
    ids = np.full(nx * ny, -1, dtype=np.int32)
    n = 0
    for i in range(nx):
        for j in range(ny):
            if np.isfinite(z[i, j]):
                r = _root(parent, i * ny + j)
                if ids[r] < 0:
                    ids[r] = n
                    n += 1
                labels[i, j] = ids[r]
    return labels, n
