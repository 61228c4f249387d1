"""``convert``: a dataset's files to LAS/LAZ 1.4, one output per scan, room or file, each committed atomically.

Everything that can be checked without reading points is checked before the first output is opened:
the dataset name, the inputs' layout (``Source.find``), that no two inputs write the same output, and
that no output exists (without ``force``). Then each input is converted on its own: a bad input (a
truncated scan, a label file of the wrong length, an unknown class id) is reported, leaves no output,
and the batch goes on; the report lists what was written and what failed.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from fgcloud.convert.points import file_date, write_las
from fgcloud.convert.source import Source, finders
from fgcloud.datasets import table
from fgcloud.errors import FgcloudError, InputError, OptionError
from fgcloud.io.writer import check_distinct, check_target

DEFAULT_CHUNK = 1_000_000
POINT_SUFFIXES = (".las", ".laz")


@dataclass
class ConvertReport:
    dataset: str
    output: str
    files: list[dict] = field(default_factory=list)  # input, output, points, labelled, classes, seconds
    failed: list[dict] = field(default_factory=list)  # input, error
    seconds: float = 0.0

    @property
    def points(self) -> int:
        return sum(f["points"] for f in self.files)

    def to_dict(self) -> dict:
        return {**asdict(self), "points": self.points}


#: suffixes of files, never of the output folder they would otherwise name
NOT_A_FOLDER = {".ply", ".txt", ".bin", ".label", ".labels", ".csv", ".xyz", ".pts", ".json", ".copc"}


def plan(dataset: str, inputs: Sequence[str | Path], output: str | Path) -> list[tuple[Source, str]]:
    """(source, output file) for every input; raises before anything is written."""
    table(dataset)  # an unknown name lists the valid ones
    if not inputs:
        raise OptionError("no inputs given")
    sources = finders()[dataset]([Path(p) for p in inputs])
    if not sources:
        raise InputError(f"{', '.join(map(str, inputs))}: nothing to convert")
    out = Path(output)
    if str(output) == "-":
        raise OptionError("-o -: convert writes files (one per scan, room or file); give a .las/.laz file or a folder")
    if out.suffix.lower() in NOT_A_FOLDER:
        raise OptionError(f"-o {output}: a {out.suffix} file is not an output of convert; give a .las/.laz file or a "
                          "folder")
    if out.suffix.lower() in POINT_SUFFIXES:
        if len(sources) > 1:
            raise OptionError(f"-o {output}: {len(sources)} inputs make {len(sources)} outputs; give a folder")
        targets = [str(out)]
    else:
        targets = [str(out / f"{s.relative}.laz") for s in sources]
    check_distinct(targets)
    return list(zip(sources, targets, strict=True))


def convert(dataset: str, inputs: Sequence[str | Path], output: str | Path, *, force: bool = False,
            chunk_points: int = DEFAULT_CHUNK, log: Callable[[str], None] | None = None) -> ConvertReport:
    """Convert ``inputs`` (files or folders in ``dataset``'s layout) to LAS/LAZ under ``output`` (a .las/.laz
    file for one input, else a folder, created if missing); failed inputs are in the report (and passed
    to ``log``), never half-written."""
    if chunk_points < 1:
        raise OptionError(f"--chunk-points must be positive (got {chunk_points})")
    t0 = time.perf_counter()
    jobs = plan(dataset, inputs, output)
    folder = Path(output).suffix.lower() not in POINT_SUFFIXES
    for _, target in jobs:
        if not folder or Path(target).parent.is_dir():  # a folder still to be made holds no output yet
            check_target(target, [], force)
    report = ConvertReport(dataset, str(output))
    for source, target in jobs:
        t1 = time.perf_counter()
        made = _make_folders(Path(target).parent) if folder else []
        try:
            schema = source.schema()
            written = write_las(target, schema, source.chunks(chunk_points), name=source.name,
                                sources=[p.name for p in source.files], created=file_date(source.files[0]),
                                force=force, notes={"relative": str(source.relative)})
        except (FgcloudError, OSError) as exc:
            _remove_empty(made)  # a failed input leaves nothing behind, not even its folder
            message = str(exc) if isinstance(exc, FgcloudError) else _os_error(exc, source.name)
            report.failed.append({"input": source.name, "error": message})
            if log is not None:
                log(message)
            continue
        except BaseException:  # an interrupt: the output is gone (OutputSet), its new folders go too
            _remove_empty(made)
            raise
        report.files.append({"input": source.name, "output": target, "points": written.points,
                             "labelled": schema.labelled, "classes": written.classes,
                             "seconds": round(time.perf_counter() - t1, 3)})
    report.seconds = round(time.perf_counter() - t0, 3)
    return report


def _make_folders(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; the ones created, deepest first."""
    missing = [f for f in (folder, *folder.parents) if not f.exists()]
    folder.mkdir(parents=True, exist_ok=True)
    return missing


def _remove_empty(folders: list[Path]) -> None:
    for f in folders:  # deepest first: a parent is empty only once its children are gone
        with contextlib.suppress(OSError):
            f.rmdir()


def _os_error(exc: OSError, name: str) -> str:
    return f"{exc.filename or name}: {exc.strerror or type(exc).__name__}"
