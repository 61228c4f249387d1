"""A catalog's index: each file's box in metres and how its coordinates are measured, read from the headers.

The catalog (``fgcloud.runner.catalog``) and the stages that must refuse files of different CRS or units
(``fgcloud.raster``) use it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fgcloud.errors import OptionError
from fgcloud.io.reader import PointCloud
from fgcloud.tiling.tiled import metric_factors


@dataclass(frozen=True)
class Entry:
    """One file of a catalog: where its points lie (metres) and how its coordinates are measured."""

    name: str
    lo: tuple[float, float]
    hi: tuple[float, float]
    points: int
    factors: tuple[float, float]

    def gap(self, other: Entry) -> float:
        """Distance in xy between the two files' boxes (0 when they touch or overlap)."""
        dx = max(other.lo[0] - self.hi[0], self.lo[0] - other.hi[0], 0.0)
        dy = max(other.lo[1] - self.hi[1], self.lo[1] - other.hi[1], 0.0)
        return math.hypot(dx, dy)

    @property
    def area(self) -> float:
        return max((self.hi[0] - self.lo[0]) * (self.hi[1] - self.lo[1]), 1.0)


def crs_key(cloud: PointCloud) -> tuple:
    return cloud.crs.key


def index(clouds: Sequence[PointCloud], metric: bool = True) -> list[Entry]:
    """The catalog's index; refuses files that cannot be neighbours (another CRS or unit), and files in degrees
    unless no stage measures (``metric`` False: translate)."""
    entries = []
    for c in clouds:
        f = metric_factors(c, metric)
        lo = np.asarray(c.header.mins[:2], float) * f[0]
        hi = np.asarray(c.header.maxs[:2], float) * f[0]
        entries.append(Entry(c.name, (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])), c.point_count, f))
    first = clouds[0]
    for c in clouds[1:]:
        if crs_key(c) != crs_key(first):
            raise OptionError(f"{c.name}: its CRS ({c.crs.name or 'none'}, {c.crs.unit or 'unit unknown'}) differs from "
                              f"{first.name}'s ({first.crs.name or 'none'}, {first.crs.unit or 'unit unknown'}); a "
                              "catalog's files must share one: run them separately or reproject")
    return entries
