"""The valid range of every numeric option, checked when the options are parsed.

A command's options (the CLI's, a ``fgcloud run`` stage's, a ``--pipeline`` TOML table's) go
through ``check(command, params)`` before any config is built, so ``--radius 1e308`` is a
one-line error naming the option, the value and the range, never an ``OverflowError`` deep in
the tiling. The bounds are generous: far beyond any survey's sensible values, well inside what
the arithmetic downstream (cells, tile margins, int64 grid indices) can hold. A light module (no
numpy, no torch), imported by every command while it parses. Some options have further rules their
configs check (``--jobs 0``, ``--min-neighbors`` below ``--k``); this table is the outer bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fgcloud.errors import OptionError


@dataclass(frozen=True)
class Range:
    """``lo <= value <= hi`` (``lo < value`` where ``open_lo``), finite."""

    lo: float
    hi: float
    open_lo: bool = False
    unit: str = ""

    def describe(self) -> str:
        text = f"> {_num(self.lo)} and <= {_num(self.hi)}" if self.open_lo else f"{_num(self.lo)} to {_num(self.hi)}"
        return f"{text} {self.unit}".rstrip()

    def holds(self, value: float) -> bool:
        # NaN fails every comparison, so it is out of every range
        ok_lo = value > self.lo if self.open_lo else value >= self.lo
        return bool(ok_lo and value <= self.hi and math.isfinite(value))


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


#: metres: a neighbourhood, a cell or a margin larger than 10 km is no survey's
METRES = 10_000.0
TILE_POINTS = Range(1, 1_000_000_000, unit="points")
JOBS = Range(-1, 1024)
RETRIES = Range(0, 100)

RANGES: dict[str, dict[str, Range]] = {
    "filter": {
        "radius": Range(0, 1000, open_lo=True, unit="metres"),
        "min_neighbors": Range(0, 1023),
        "sigma": Range(0, 1000, open_lo=True, unit="standard deviations"),
        "k": Range(1, 1024),
        "jobs": JOBS,
        "tile_points": TILE_POINTS,
        "retries": RETRIES,
    },
    "sample": {
        "count": Range(0, 10**12, unit="points"),
        "ratio": Range(0, 1),
        "voxel_size": Range(0, METRES, open_lo=True, unit="metres"),
        "radius": Range(0, 1000, open_lo=True, unit="metres"),
        "k": Range(1, 1024),
        "seed": Range(0, 2**63 - 1),
        "jobs": JOBS,
        "tile_points": TILE_POINTS,
        "retries": RETRIES,
    },
    "ground": {
        "cell": Range(0, 1000, open_lo=True, unit="metres"),
        "slope": Range(0, 100, unit="(rise over run)"),
        # the window is walked one raster cell at a time: 1 km is a building 2 km across
        "window": Range(0, 1000, unit="metres"),
        "threshold": Range(0, 1000, unit="metres"),
        "scalar": Range(0, 1000, unit="metres"),
        "dtm_resolution": Range(0, METRES, open_lo=True, unit="metres"),  # --dtm's GeoTIFF cell, as raster's
        "retries": RETRIES,
    },
    "segment": {
        "threads": Range(0, 1024),
        "min_confidence": Range(0, 1),
        "forest_weight": Range(0, 1),
        "halo": Range(0, 1000, unit="metres"),
        "workers": Range(0, 256),
        "prefetch": Range(0, 256, unit="tiles"),
        "batch_points": Range(-1, 1_000_000_000, unit="points"),
        "tile_points": TILE_POINTS,
        "retries": RETRIES,
    },
    "run": {"tile_points": TILE_POINTS, "retries": RETRIES},
    "benchmark": {"repeat": Range(1, 1000, unit="runs"), "points": Range(1, 10**10, unit="points"),
                  "threads": Range(0, 1024), "tile_points": TILE_POINTS},
    "evaluate": {"tile_points": TILE_POINTS, "forest_weight": Range(0, 1)},
    "preview": {"size": Range(16, 16384, unit="pixels")},
    "raster": {"resolution": Range(0, METRES, open_lo=True, unit="metres"), "cell": Range(0, 1000, open_lo=True,
               unit="metres"), "slope": Range(0, 100, unit="(rise over run)"), "window": Range(0, 1000, unit="metres")},
    "translate": {"retries": RETRIES},
    "convert": {"chunk_points": Range(1, 1_000_000_000, unit="points")},
    # [train] of a training config (``training.trainer.TrainConfig``); the integers among them are INTEGERS
    "train": {
        "epochs": Range(1, 100_000),
        "steps_per_epoch": Range(1, 10_000_000),
        "crop_points": Range(16, 10_000_000, unit="points"),
        "batch_crops": Range(1, 1024),
        "lr": Range(0, 10, open_lo=True),
        "lr_final": Range(0, 10),
        "weight_decay": Range(0, 10),
        "jitter": Range(0, 100, unit="metres"),
        "swa_epochs": Range(0, 100_000),
        "centres_power": Range(0, 10),
        "progress_s": Range(0, 1_000_000, open_lo=True, unit="seconds"),
        "val_every": Range(1, 100_000),
        "seed": Range(0, 2**63 - 1),
        "threads": Range(0, 1024),
    },
}
#: options that take whole numbers (a TOML ``1e6`` is a float: refused there, as click refuses it)
INTEGERS = frozenset({"epochs", "steps_per_epoch", "crop_points", "batch_crops", "swa_epochs", "val_every", "seed",
                      "threads"})


def option_name(name: str) -> str:
    """``min_neighbors`` -> ``--min-neighbors`` (``compile_`` -> ``--compile``)."""
    return "--" + name.rstrip("_").replace("_", "-")


def check_value(option: str, value, valid: Range) -> None:
    """One option against its range: an OptionError naming the option, the value and the range."""
    if value is None or isinstance(value, bool):
        return
    try:
        number = float(value)
    except (TypeError, ValueError):
        return  # not a number: the option's own parser says what it takes
    except OverflowError:
        number = math.inf
    if not valid.holds(number):
        shown = str(value) if isinstance(value, int) else f"{number:.10g}"
        raise OptionError(f"{option} {shown}: out of range; valid: {valid.describe()}")


def check(command: str, params: dict) -> None:
    """Every numeric option of ``command`` in ``params`` (by parameter name) against its range."""
    for name, valid in RANGES.get(command, {}).items():
        values = params.get(name)
        for value in values if isinstance(values, (list, tuple)) else [values]:  # a repeatable option: each
            check_value(option_name(name), value, valid)
