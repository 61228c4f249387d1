"""The kinds of raster ``fgcloud raster`` writes (docs/raster.md)."""

from __future__ import annotations

from enum import Enum


class Kind(str, Enum):
    dtm = "dtm"
    dsm = "dsm"
    chm = "chm"
    density = "density"
    class_ = "class"


DESCRIPTIONS = {"dtm": "ground elevation (SMRF)", "dsm": "highest non-noise point",
                "chm": "DSM minus DTM", "density": "points per square metre", "class": "class of the highest point"}
