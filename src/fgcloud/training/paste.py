"""Bridge copy-paste: the few labelled decks of the training files, pasted into other files' crops.

The training files hold a few thousand bridge points in a handful of decks (issue #28: ~4k, most of them
in three files), so the network sees the same few decks, in the same places, in every epoch. With
``[train] bridge_paste = p`` a crop gets, with probability p, one deck **with its surroundings** (what lies
under and around it: water, ground, the banks) taken from another place of the training data:

- ``find_patches``: a deck is a connected set of bridge points (8-connected cells of ``deck_cell``); its patch is
  every point within ``MARGIN`` m of the deck's box, with xy about the deck's centre, z about the patch's median
  DTM height, and each point's height above its file's DTM (``hag``) as it was. SMRF's DTM passes over most
  decks (on six of the seven training files with bridges, the decks' median height above it is 0.02-0.60 m;
  NRW's 2.82 m): the pasted points keep those heights, which is what the DTM gives a real bridge at inference.
- ``paste``: the patch is turned by a random angle about z, placed on a random labelled point of the crop, set
  on the crop's DTM there (z = the crop's DTM at that point + the patch's z), thinned to the crop's density when
  it is denser, cut to the crop's box; the crop's points in the patch's cells (``deck_cell`` of the crop's
  density) are removed. Its intensities are scaled to the crop's file (the ratio of the two files'
  ``intensity_scale``).

Only crops of files whose source labels bridges receive a deck (a source that does not label them would teach
nothing about the deck and hide what it covers), and only with the height above the DTM (feature set v3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: cell of the grid that joins bridge points into decks, m (wider in a sparse file: ``deck_cell``)
CELL = 2.0
#: surroundings kept around a deck's box, m
MARGIN = 5.0
#: the fewest bridge points a deck needs to be pasted (a 0.3 pt/m2 IGN tile's small bridges hold 20-50)
MIN_DECK = 20
#: offset of a pasted point's ``index`` (+ its row in the patch; the chain's random keys hash it: never a crop
#: point's)
PASTED_INDEX = 1 << 48


def deck_cell(density: float) -> float:
    """The grid cell that joins a file's bridge points into decks: ``CELL``, or 3 point spacings in a sparse file."""
    return max(CELL, 3.0 / math.sqrt(density)) if density > 0 else CELL


@dataclass(frozen=True)
class Patch:
    """One deck and its surroundings: xy about the deck's centre, z about the patch's median DTM height."""

    file: int
    bridge: int  # the bridge class
    block: np.ndarray  # BLOCK_DTYPE
    labels: np.ndarray
    hag: np.ndarray  # each point's height above its file's DTM
    deck_points: int
    density: float  # the file's points per m2
    intensity_scale: float


def find_patches(clouds, bridge: int) -> list[Patch]:
    """Every deck of ``clouds`` (``LabelledCloud`` with ``hag``) with at least ``MIN_DECK`` points of class
    ``bridge``, as patches."""
    from scipy import ndimage

    out = []
    for f, c in enumerate(clouds):
        deck = np.flatnonzero(c.labels == bridge)
        if len(deck) < MIN_DECK or c.hag is None:
            continue
        x, y = c.block["x"][deck], c.block["y"][deck]
        cell = deck_cell(float(c.stats.get("density") or 0.0))
        ix = np.floor((x - x.min()) / cell).astype(np.int64)
        iy = np.floor((y - y.min()) / cell).astype(np.int64)
        grid = np.zeros((ix.max() + 1, iy.max() + 1), bool)
        grid[ix, iy] = True
        parts, count = ndimage.label(grid, structure=np.ones((3, 3), bool))
        which = parts[ix, iy]
        for k in range(1, count + 1):
            mine = deck[which == k]
            if len(mine) < MIN_DECK:
                continue
            mx, my = c.block["x"][mine], c.block["y"][mine]
            inside = np.flatnonzero((c.block["x"] >= mx.min() - MARGIN) & (c.block["x"] <= mx.max() + MARGIN)
                                    & (c.block["y"] >= my.min() - MARGIN) & (c.block["y"] <= my.max() + MARGIN))
            block = c.block[inside].copy()
            block["x"] -= 0.5 * (mx.min() + mx.max())
            block["y"] -= 0.5 * (my.min() + my.max())
            hag = np.asarray(c.hag[inside]).copy()
            block["z"] -= np.median(block["z"] - hag)
            out.append(Patch(f, bridge, block, c.labels[inside].copy(), hag, len(mine),
                             float(c.stats.get("density") or 0.0), float(c.intensity_scale)))
    return out


def paste(block: np.ndarray, labels: np.ndarray, hag: np.ndarray, patch: Patch, rng: np.random.Generator,
          density: float, intensity_scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    hag = np.asarray(hag)
    """A crop (``block``, ``labels``, ``hag``, in its file's coordinates) with ``patch`` pasted in (the module's
    docstring). ``density``: the crop's points per m2; ``intensity_scale``: its file's."""
    valid = np.flatnonzero(labels >= 0)
    if len(block) == 0 or len(valid) == 0:
        return block, labels, hag
    at = int(valid[rng.integers(len(valid))])
    a = rng.uniform(0.0, 2.0 * math.pi)
    cos, sin = math.cos(a), math.sin(a)
    p = patch.block
    keep = np.ones(len(p), bool)
    if patch.density > density > 0:  # a denser deck is thinned to the crop's density
        keep = rng.random(len(p)) < density / patch.density
    row = np.flatnonzero(keep)
    p, lab, p_hag = p[keep].copy(), patch.labels[keep], patch.hag[keep]
    px = block["x"][at] + cos * p["x"] - sin * p["y"]
    py = block["y"][at] + sin * p["x"] + cos * p["y"]
    inside = ((px >= block["x"].min()) & (px <= block["x"].max()) & (py >= block["y"].min())
              & (py <= block["y"].max()))
    p, lab, p_hag, px, py, row = p[inside], lab[inside], p_hag[inside], px[inside], py[inside], row[inside]
    if (lab == patch.bridge).sum() < MIN_DECK // 5:  # the deck fell outside the crop
        return block, labels, hag
    # the crop's points under the patch's cells make way for it
    x0, y0, cell = px.min(), py.min(), deck_cell(density)
    cx = np.floor((block["x"] - x0) / cell).astype(np.int64)
    cy = np.floor((block["y"] - y0) / cell).astype(np.int64)
    qx = np.floor((px - x0) / cell).astype(np.int64)
    qy = np.floor((py - y0) / cell).astype(np.int64)
    nx, ny = int(qx.max()) + 1, int(qy.max()) + 1
    covered = np.zeros((nx, ny), bool)
    covered[qx, qy] = True
    on = (cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny)
    under = np.zeros(len(block), bool)
    under[on] = covered[cx[on], cy[on]]
    ground = block["z"][at] - hag[at]  # the crop's DTM where the deck's centre lands
    p["x"], p["y"], p["z"] = px, py, ground + p["z"]
    ratio = intensity_scale / max(patch.intensity_scale, 1e-9)
    p["intensity"] = np.clip(np.round(p["intensity"] * ratio), 0, 65535).astype(np.uint16)
    p["index"] = PASTED_INDEX + row  # the patch's row: unique, never a crop point's
    stay = ~under
    return (np.concatenate([block[stay], p]), np.concatenate([labels[stay], lab]),
            np.concatenate([hag[stay], p_hag.astype(hag.dtype)]))
