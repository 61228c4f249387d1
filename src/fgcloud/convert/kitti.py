"""SemanticKITTI scans: ``sequences/NN/velodyne/XXXXXX.bin`` and ``sequences/NN/labels/XXXXXX.label``.

``.bin``: per point four little-endian float32, x, y, z (metres, sensor frame) and remission (in [0, 1]).
``.label``: per point one little-endian uint32, the semantic id in its low 16 bits and the instance id
in its high 16 (semantic-kitti-api README). The output keeps both as ``label`` and ``instance`` (uint16
each: ``instance << 16 | label`` is the input word), and the remission as ``remission`` (float32) beside
the 16-bit intensity: KITTI's remissions are multiples of 0.01, which round(r x 65535) cannot give back.
Scans whose ``labels/`` file is absent (the test sequences 11-21) are converted unlabelled.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from fgcloud.convert.points import Chunk, IntensityMap, Schema
from fgcloud.convert.source import optional_labels
from fgcloud.datasets import table
from fgcloud.errors import InputError
from fgcloud.io.laswriter import AddedDimension

#: 0.1 mm: the float32 coordinates of a scan (|x| < 200 m) are kept to within 0.05 mm
SCALE = 1e-4
POINT_BYTES = 16
REMISSION = IntensityMap(0.0, 1.0)


@dataclass
class Scan:
    bin: Path
    label: Path | None
    relative: PurePosixPath
    name: str = ""
    files: list[Path] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.name = str(self.bin)
        self.files = [self.bin] + ([self.label] if self.label else [])

    def points(self) -> int:
        size = self.bin.stat().st_size
        if size == 0:
            raise InputError(f"{self.name}: empty scan (0 bytes)")
        if size % POINT_BYTES:
            raise InputError(f"{self.name}: truncated or not a KITTI scan: {size:,} bytes is not a multiple of 16 "
                             "(x, y, z, remission as float32)")
        return size // POINT_BYTES

    def schema(self) -> Schema:
        n = self.points()
        if self.label is not None:
            size = self.label.stat().st_size
            if size != 4 * n:
                held = f"{size / 4:,.2f}".rstrip("0").rstrip(".") if size % 4 else f"{size // 4:,}"
                raise InputError(f"{self.label}: {size:,} bytes hold {held} labels (4 bytes each), its scan "
                                 f"{self.bin.name} has {n:,} points")
        return Schema(table("semantickitti"), SCALE, intensity=True, labelled=self.label is not None,
                      instance_dtype="u2",
                      extra=(AddedDimension("remission", "f4", "KITTI remission, float32"),))

    def chunks(self, size: int) -> Iterator[Chunk]:
        with open(self.bin, "rb") as fb, (open(self.label, "rb") if self.label else contextlib.nullcontext()) as fl:
            start = 0
            while True:
                values = np.fromfile(fb, dtype="<f4", count=size * 4)
                if len(values) == 0:
                    return
                pts = values.reshape(-1, 4)  # [n, (x, y, z, remission)]
                chunk = Chunk(xyz=pts[:, :3].astype(np.float64), intensity=REMISSION.apply(pts[:, 3]),
                              extra={"remission": pts[:, 3].copy()}, first=start, label_file=str(self.label))
                if fl is not None:
                    word = np.fromfile(fl, dtype="<u4", count=len(pts))
                    if len(word) != len(pts):  # the file shrank since schema() looked
                        raise InputError(f"{self.label}: ends after {start + len(word):,} labels")
                    chunk.labels = (word & 0xFFFF).astype(np.uint16)
                    chunk.instance = (word >> 16).astype(np.uint16)
                yield chunk
                start += len(pts)


def _scan(path: Path) -> Scan:
    if path.parent.name == "velodyne":  # sequences/NN/velodyne/XXXXXX.bin -> sequences/NN/labels/XXXXXX.label
        label = path.parent.parent / "labels" / f"{path.stem}.label"
        relative = PurePosixPath("sequences", path.parent.parent.name, path.stem)
    else:
        label = path.with_suffix(".label")
        relative = PurePosixPath(path.stem)
    return Scan(path, optional_labels(label), relative)


def _scans_under(folder: Path) -> list[Path]:
    """The scans of a velodyne folder, a sequence folder, a ``sequences`` folder or the dataset root."""
    if folder.name == "velodyne":
        return sorted(folder.glob("*.bin"))
    found: list[Path] = []
    for pattern in ("velodyne/*.bin", "*/velodyne/*.bin", "sequences/*/velodyne/*.bin"):
        found += sorted(folder.glob(pattern))
    return found


def find(paths: list[Path]) -> list[Scan]:
    scans: list[Scan] = []
    for p in paths:
        if p.is_dir():
            bins = _scans_under(p)
            if not bins:
                raise InputError(f"{p}: no SemanticKITTI scans under it (velodyne/*.bin, */velodyne/*.bin or "
                                 "sequences/*/velodyne/*.bin)")
            scans += [_scan(b) for b in bins]
        elif p.is_file():
            if p.suffix.lower() != ".bin":
                raise InputError(f"{p}: not a SemanticKITTI scan (a .bin file, or a folder of them)")
            scans.append(_scan(p))
        else:
            raise InputError(f"{p}: no such file or folder")
    return scans
