"""S3DIS rooms: ``Area_N/<room>/Annotations/<class>_<k>.txt``, one file per object, ``x y z r g b`` a line.

Each room is one output (``Area_N/<room>.laz``): the room's annotation files merged in name order. The
class is the file name's prefix before the first underscore (``chair_3.txt``: chair), as PointNet's
``collect_point_label`` reads it; ``stairs`` (and its misspelling ``staris``), which a few rooms have
outside the 13 classes, is clutter there and here. Any other prefix is an error naming the file.
``instance`` is the object's 1-based index among the room's annotation files (name order), ``label`` the
class id (0-12). Coordinates stay in the area's frame (not shifted to the room's corner): rooms of one
area line up. Colour: 8-bit integers, x 257.

Given annotation files must all come from one room (one output); a room whose lines are not six numbers
(the known stray byte of ``Area_5/hallway_6/Annotations/ceiling_1.txt``, line 180389, included) fails with
the file and line, and writes nothing.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from fgcloud.convert.points import Chunk, Schema, u16_rgb
from fgcloud.convert.text import TextColumns
from fgcloud.datasets import table
from fgcloud.errors import InputError, OptionError

#: 0.1 mm: the text holds millimetres (three decimals), kept exactly
SCALE = 1e-4
#: file-name prefixes outside the 13 classes that the reference preprocessing files as clutter
AS_CLUTTER = ("stairs", "staris")


def class_of(path: Path) -> int:
    """The S3DIS class id of an annotation file, from its name."""
    names = [c.name for c in table("s3dis").classes]
    prefix = path.stem.split("_")[0]
    if prefix in AS_CLUTTER:
        prefix = "clutter"
    if prefix not in names:
        raise InputError(f"{path}: class {prefix!r} (from the file name) is not an S3DIS class "
                         f"({', '.join(names)}; stairs counts as clutter)")
    return names.index(prefix)


@dataclass
class Room:
    folder: Path  # the room folder (holding Annotations/)
    annotations: list[Path]
    relative: PurePosixPath = PurePosixPath()
    name: str = ""
    files: list[Path] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.name = str(self.folder)
        self.files = list(self.annotations)
        area = self.folder.parent.name
        self.relative = PurePosixPath(area, self.folder.name) if area.startswith("Area_") else \
            PurePosixPath(self.folder.name)

    def schema(self) -> Schema:
        if not self.annotations:
            raise InputError(f"{self.folder / 'Annotations'}: no annotation files (<class>_<k>.txt)")
        for path in self.annotations:
            class_of(path)
            if path.stat().st_size == 0:
                raise InputError(f"{path}: empty annotation file (0 bytes)")
        return Schema(table("s3dis"), SCALE, rgb=True, labelled=True,
                      instance_dtype="u2" if len(self.annotations) < 2**16 else "u4")

    def chunks(self, size: int) -> Iterator[Chunk]:
        for k, path in enumerate(self.annotations):
            cls = class_of(path)
            with TextColumns(path, 6, "x y z r g b") as text:
                while len(block := text.read(size)):
                    unit, first = text.block_start
                    chunk = Chunk(xyz=block[:, :3], first=first, unit=unit, label_file=str(path), points_file=str(path),
                                  labels=np.full(len(block), cls, np.uint8),
                                  instance=np.full(len(block), k + 1, np.uint32))
                    chunk.rgb = u16_rgb(block[:, 3:6], str(path), chunk)
                    yield chunk


def _room(folder: Path, only: list[Path] | None = None) -> Room:
    files = sorted(only) if only else sorted((folder / "Annotations").glob("*.txt"))
    return Room(folder, files)


def _rooms_under(folder: Path) -> list[Room]:
    """The rooms of an Annotations folder, a room, an area (Area_N) or the dataset root."""
    if folder.name == "Annotations":
        return [_room(folder.parent)]
    if (folder / "Annotations").is_dir():
        return [_room(folder)]
    for depth in ("*/Annotations", "*/*/Annotations"):
        found = sorted(p.parent for p in folder.glob(depth) if p.is_dir())
        if found:
            return [_room(f) for f in found]
    raise InputError(f"{folder}: no S3DIS rooms under it (<room>/Annotations/, Area_N/<room>/Annotations/)")


def find(paths: list[Path]) -> list[Room]:
    rooms: list[Room] = []
    loose: dict[Path, list[Path]] = {}  # room folder -> annotation files given one by one
    for p in paths:
        if p.is_dir():
            rooms += _rooms_under(p)
        elif p.is_file():
            if p.suffix.lower() != ".txt" or p.parent.name != "Annotations":
                raise InputError(f"{p}: not an S3DIS annotation file (<room>/Annotations/<class>_<k>.txt)")
            loose.setdefault(p.parent.parent, []).append(p)
        else:
            raise InputError(f"{p}: no such file or folder")
    if len(loose) > 1 or (loose and rooms):
        named = sorted({str(r) for r in loose} | {r.name for r in rooms})
        raise OptionError(f"mixed rooms: the annotation files given belong to {len(named)} rooms "
                          f"({', '.join(named[:3])}{', ...' if len(named) > 3 else ''}); annotation files make one "
                          "room's output: give room folders instead (one output each)")
    return rooms + [_room(folder, files) for folder, files in loose.items()]
