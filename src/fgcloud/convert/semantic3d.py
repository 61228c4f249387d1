"""Semantic3D scans: ``<scan>.txt`` (``x y z intensity r g b`` a line) and ``<scan>.labels`` (one class id a
line, 0-8), from semantic3d.net.

Both files are streamed in lockstep, in blocks of lines (a scan is up to 5 x 10^8 points of text). The
intensity is the scanner's 12-bit signed integer (-2048..2047, as the dataset's authors describe it):
LAS intensity = (i + 2048) x 16, exact both ways, so no raw copy is kept; a value outside that range is an
error naming the file and line. Colour: 8-bit integers, x 257. A scan without ``.labels`` (the test and
reduced-8 scans) is converted unlabelled.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from fgcloud.convert.points import Chunk, IntensityMap, Schema, u16_rgb
from fgcloud.convert.source import optional_labels
from fgcloud.convert.text import TextColumns
from fgcloud.datasets import table
from fgcloud.errors import InputError

SCALE = 1e-4
#: (i + 2048) x 16: hi - lo = 65535 / 16
INTENSITY = IntensityMap(-2048.0, -2048.0 + 65535.0 / 16.0)
INTENSITY_RANGE = (-2048, 2047)


@dataclass
class Scan:
    txt: Path
    labels: Path | None
    relative: PurePosixPath = PurePosixPath()
    name: str = ""
    files: list[Path] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.name = str(self.txt)
        self.files = [self.txt] + ([self.labels] if self.labels else [])
        self.relative = PurePosixPath(self.txt.stem)

    def schema(self) -> Schema:
        for path in self.files:
            if path.stat().st_size == 0:
                raise InputError(f"{path}: empty file (0 bytes)")
        return Schema(table("semantic3d"), SCALE, rgb=True, intensity=True, labelled=self.labels is not None)

    def chunks(self, size: int) -> Iterator[Chunk]:
        with TextColumns(self.txt, 7, "x y z intensity r g b") as points, \
                (TextColumns(self.labels, 1, "class id") if self.labels else contextlib.nullcontext()) as labels:
            while len(block := points.read(size)):
                unit, first = points.block_start
                chunk = Chunk(xyz=block[:, :3], first=first, unit=unit)
                chunk.intensity = self._intensity(block[:, 3], chunk)
                chunk.rgb = u16_rgb(block[:, 4:7], self.name, chunk)
                if labels is not None:
                    ids = labels.read_rows(len(block))[:, 0]
                    if len(ids) < len(block):
                        raise InputError(f"{self.labels}: has {labels.rows:,} labels, its scan {self.txt.name} has more "
                                         f"points ({points.rows:,} read so far)")
                    chunk.labels, chunk.label_file = ids, str(self.labels)
                    chunk.label_at = labels.block_start  # a bad id is named by its line in .labels
                yield chunk
            if labels is not None and len(labels.read_rows(1)):
                raise InputError(f"{self.labels}: has more labels than its scan {self.txt.name} has points "
                                 f"({points.rows:,})")

    def _intensity(self, values: np.ndarray, chunk: Chunk) -> np.ndarray:
        lo, hi = INTENSITY_RANGE
        bad = np.flatnonzero((values < lo) | (values > hi) | (values != np.round(values)))
        if len(bad):
            raise InputError(f"{self.name}: {chunk.where(int(bad[0]))}: intensity {values[bad[0]]:g} is not a 12-bit "
                             f"integer ({lo}..{hi})")
        return INTENSITY.apply(values)


def _scan(txt: Path) -> Scan:
    labels = txt.with_suffix(".labels")
    return Scan(txt, optional_labels(labels))


def find(paths: list[Path]) -> list[Scan]:
    scans: list[Scan] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.glob("*.txt"))
            if not found:
                raise InputError(f"{p}: no Semantic3D scans (*.txt) in it")
            scans += [_scan(t) for t in found]
        elif p.is_file():
            if p.suffix.lower() == ".labels":
                raise InputError(f"{p}: give the scan ({p.with_suffix('.txt').name}); its .labels file is read with it")
            if p.suffix.lower() != ".txt":
                raise InputError(f"{p}: not a Semantic3D scan (.txt)")
            scans.append(_scan(p))
        else:
            raise InputError(f"{p}: no such file or folder")
    return scans
