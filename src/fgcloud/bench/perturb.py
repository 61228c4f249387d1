"""A labelled survey as other sensors and producers would have recorded it (issue #28's robustness matrix).

Each perturbation takes a ``laspy.LasData`` and a seed and returns a new one (the input is never changed)
with the same labels wherever they are still the truth:

============  ==========================================================================================
``z500``      z + 500 m; the header's z offset moves by the same amount, so the stored integers (and the
              precision) are unchanged
``feet``      coordinates in US survey feet, with a CRS that says so (EPSG:2263, ftUS on all three axes);
              scales and offsets are converted, so the stored integers are unchanged
``thin10``    one point in ten kept (seeded, file order kept)
``dense3``    three times the density: the points and two copies jittered in x/y (sigma 0.15 m)
``single``    every return 1 of 1 (a single-return sensor, or an export that lost the returns)
``int8``      intensity // 256 (8-bit intensities in the 16-bit field)
``noint``     intensity 0 (a sensor or export without it)
``overlap25`` a quarter of the points flagged overlap: the flag bit on point formats 6-10, class 12
              ("overlap") on 0-5, where those points lose their label
``low1``      1% of the points moved 20-25 m below the lowest point of their 10 m cell (multipath
              returns), classified 7 (low noise)
``high01``    0.1% of the points moved 60-70 m up (birds, clouds), classified 18 (high noise)
============  ==========================================================================================

``Perturbed.scored`` marks the points whose classification is still the truth: the moved noise points
and the class-12 overlap points are not. A point's code outside ``scored`` is one that every class
source ignores (7, 12, 18), so a scorer that reads the file's classification skips them by itself.
Distances are in metres, converted to the file's units through its CRS (``fgcloud.io.crs``).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import laspy
import numpy as np

from fgcloud.errors import OptionError
from fgcloud.io.crs import crs_info

#: metres per US survey foot (1200/3937 m, the unit of EPSG:2263)
US_SURVEY_FOOT = 1200 / 3937
FEET_EPSG = 2263  # NAD83 / New York Long Island (ftUS): a projected CRS in US survey feet on every axis
JITTER_M = 0.15
LOW_CELL_M = 10.0  # "the ground" for low noise: the lowest point of a 10 m cell, so it lies under roofs too
LOW_NOISE, HIGH_NOISE, OVERLAP = 7, 18, 12  # ASPRS codes: no class map scores them


@dataclass(frozen=True)
class Perturbed:
    """A perturbed cloud.

    las : the new LasData (n points)
    scored : (n,) bool, points whose classification is still the truth
    source_index : (n,) int64, the input point each output point was made from
    """

    las: laspy.LasData
    scored: np.ndarray
    source_index: np.ndarray


def _rebuild(las: laspy.LasData, array: np.ndarray, *, scales=None, offsets=None) -> laspy.LasData:
    """A new LasData over ``array`` (structured point records) with a copy of ``las``'s header."""
    header = copy.deepcopy(las.header)
    if scales is not None:
        header.scales = np.asarray(scales, dtype=np.float64)
    if offsets is not None:
        header.offsets = np.asarray(offsets, dtype=np.float64)
    out = laspy.LasData(header, laspy.PackedPointRecord(array, header.point_format))
    out.update_header()  # point count and bounds
    return out


def _same(las: laspy.LasData) -> tuple[laspy.LasData, np.ndarray]:
    """A copy, and the identity index."""
    return _rebuild(las, las.points.array.copy()), np.arange(len(las.points), dtype=np.int64)


def _metres_per_unit(las: laspy.LasData) -> tuple[float, float]:
    """Metres per horizontal and per vertical coordinate unit (1 for a file without a CRS)."""
    info = crs_info(las.header)
    if info.metres_per_unit is None:
        raise OptionError(f"cannot perturb a cloud in angular units ({info.name}): distances need a projected CRS")
    return info.metres_per_unit, info.z_metres_per_unit or info.metres_per_unit


def _pick(rng: np.random.Generator, n: int, share: float) -> np.ndarray:
    """``round(n * share)`` distinct indices, sorted."""
    return np.sort(rng.choice(n, int(round(n * share)), replace=False))


def z500(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    out, idx = _same(las)
    _, zf = _metres_per_unit(las)
    offsets = np.array(las.header.offsets, dtype=np.float64)
    offsets[2] += 500.0 / zf
    out = _rebuild(las, out.points.array, offsets=offsets)  # same integers, shifted by the offset
    return Perturbed(out, np.ones(len(idx), bool), idx)


def feet(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    import pyproj

    xy, zf = _metres_per_unit(las)
    factor = np.array([xy, xy, zf]) / US_SURVEY_FOOT  # file units -> US survey feet
    out, idx = _same(las)
    out = _rebuild(las, out.points.array, scales=np.asarray(las.header.scales) * factor,
                   offsets=np.asarray(las.header.offsets) * factor)
    out.header.add_crs(pyproj.CRS.from_epsg(FEET_EPSG))  # replaces any CRS record the file had
    return Perturbed(out, np.ones(len(idx), bool), idx)


def thin10(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    n = len(las.points)
    idx = _pick(rng, n, 0.1) if n >= 10 else np.arange(min(n, 1), dtype=np.int64)
    return Perturbed(_rebuild(las, las.points.array[idx].copy()), np.ones(len(idx), bool), idx.astype(np.int64))


def dense3(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    n = len(las.points)
    xy, _ = _metres_per_unit(las)
    copies = [las.points.array.copy()]
    for _ in range(2):
        c = las.points.array.copy()
        for axis, scale in zip("XY", las.header.scales[:2], strict=True):
            step = rng.normal(0.0, JITTER_M / xy, n) / scale  # metres -> file units -> stored integers
            c[axis] = (c[axis].astype(np.int64) + np.round(step).astype(np.int64)).astype(c[axis].dtype)
        copies.append(c)
    idx = np.tile(np.arange(n, dtype=np.int64), 3)
    return Perturbed(_rebuild(las, np.concatenate(copies)), np.ones(3 * n, bool), idx)


def single(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    out, idx = _same(las)
    out.return_number = np.ones(len(idx), np.uint8)
    out.number_of_returns = np.ones(len(idx), np.uint8)
    return Perturbed(out, np.ones(len(idx), bool), idx)


def int8(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    out, idx = _same(las)
    out.intensity = (np.asarray(las.intensity) // 256).astype(np.uint16)
    return Perturbed(out, np.ones(len(idx), bool), idx)


def noint(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    out, idx = _same(las)
    out.intensity = np.zeros(len(idx), np.uint16)
    return Perturbed(out, np.ones(len(idx), bool), idx)


def overlap25(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    out, idx = _same(las)
    chosen = _pick(rng, len(idx), 0.25)
    scored = np.ones(len(idx), bool)
    if las.point_format.id >= 6:  # LAS 1.4 R15: the overlap bit of the classification flags
        flag = np.asarray(out.overlap).copy()
        flag[chosen] = 1
        out.overlap = flag
    else:  # formats 0-5 have no overlap bit: producers (the Swiss tile of issue #28) write class 12
        cls = np.asarray(out.classification).copy()
        cls[chosen] = OVERLAP
        out.classification = cls
        scored[chosen] = False
    return Perturbed(out, scored, idx)


def _move(las: laspy.LasData, rng: np.random.Generator, share: float, code: int,
          new_z: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> Perturbed:
    """Move ``share`` of the points to ``new_z(z, chosen)`` (metres) and classify them ``code``."""
    out, idx = _same(las)
    chosen = _pick(rng, len(idx), share)
    _, zf = _metres_per_unit(las)
    z = np.asarray(las.z, dtype=np.float64) * zf
    moved = z.copy()
    moved[chosen] = new_z(z, chosen)
    out.z = moved / zf
    cls = np.asarray(out.classification).copy()
    cls[chosen] = code
    out.classification = cls
    scored = np.ones(len(idx), bool)
    scored[chosen] = False  # noise now: its old label is not the truth
    return Perturbed(out, scored, idx)


def _cell_min_z(las: laspy.LasData) -> np.ndarray:
    """(n,) metres: the lowest z of each point's 10 m cell."""
    xy, zf = _metres_per_unit(las)
    x, y = np.asarray(las.x) * xy, np.asarray(las.y) * xy
    z = np.asarray(las.z, dtype=np.float64) * zf
    if len(z) == 0:
        return z
    ix = np.floor((x - x.min()) / LOW_CELL_M).astype(np.int64)
    iy = np.floor((y - y.min()) / LOW_CELL_M).astype(np.int64)
    cell = ix * (iy.max() + 1) + iy
    _, inverse = np.unique(cell, return_inverse=True)
    low = np.full(inverse.max() + 1, np.inf)
    np.minimum.at(low, inverse, z)
    return low[inverse]


def low1(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    ground = _cell_min_z(las)
    return _move(las, rng, 0.01, LOW_NOISE, lambda z, i: ground[i] - 20.0 - rng.uniform(0.0, 5.0, len(i)))


def high01(las: laspy.LasData, rng: np.random.Generator) -> Perturbed:
    return _move(las, rng, 0.001, HIGH_NOISE, lambda z, i: z[i] + 60.0 + rng.uniform(0.0, 10.0, len(i)))


PERTURBATIONS: dict[str, Callable[[laspy.LasData, np.random.Generator], Perturbed]] = {
    "z500": z500, "feet": feet, "thin10": thin10, "dense3": dense3, "single": single, "int8": int8,
    "noint": noint, "overlap25": overlap25, "low1": low1, "high01": high01,
}


def perturb(las: laspy.LasData, name: str, seed: int = 0) -> Perturbed:
    """``las`` as perturbation ``name`` records it; the same seed gives the same points."""
    if name not in PERTURBATIONS:
        raise OptionError(f"unknown perturbation {name!r}: use one of {', '.join(PERTURBATIONS)}")
    return PERTURBATIONS[name](las, np.random.default_rng(seed))
