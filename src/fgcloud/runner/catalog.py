"""Catalogs: many files, one output each, with context from the neighbouring files; resumable.

``--catalog per-file`` (the default with several inputs): every input is processed as its own
cloud (its own statistics, tiles, DTM, thresholds), and its tiles get halo points from the
neighbouring files, read as context and never written. So a file's result depends on its own
points and on its neighbours' points near its border, not on which other files are in the run.

1. **Index**: the header of every file (bounds in metres, CRS, units, point format); files whose
   CRS or units differ are refused, as are inputs that would write the same output name.
2. **Strips**: one pass over every needed file writes the points within ``width`` of its box's edges
   (metres, relative to the catalog origin) to a strip file; ``width`` is the largest halo the
   stages may ask for (auto radii bounded from the header densities).
3. **Files**, one after the other: the file's neighbours' strip points within ``width`` of its box
   become its cloud's context; the pipeline runs and its outputs are committed at once, and the
   file is recorded in the manifest ``.fgcloud-manifest.json`` beside the outputs (input size and
   time, options, output size and SHA-256). ``--resume`` skips files the manifest says are done
   with the same options and an unchanged input and output; the rest are redone.

``--catalog merge`` runs every input as one cloud into one output (same CRS, point format and
scales required; the first file's header).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgcloud.errors import OptionError
from fgcloud.io.reader import PointCloud
from fgcloud.runner.report import strict_json
from fgcloud.tiling.index import Entry, crs_key, index  # noqa: F401 (the catalog's index, re-exported)
from fgcloud.tiling.records import stamp
from fgcloud.tiling.tiled import BLOCK_DTYPE, Progress, to_block

MANIFEST = ".fgcloud-manifest.json"


def check_names(clouds: Sequence[PointCloud], folder: str) -> list[str]:
    """One output per input in ``folder``, by file name; two inputs of one name are refused."""
    seen: dict[str, str] = {}
    out = []
    for c in clouds:
        name = Path(c.name).name
        if name in seen:
            raise OptionError(f"{c.name} and {seen[name]} would both be written to {Path(folder) / name}: give inputs "
                              "with different file names, or run them into different folders")
        seen[name] = c.name
        out.append(str(Path(folder) / name))
    return out


def strip_width(stages, entries: Sequence[Entry]) -> float:
    """The largest halo any stage may need on any file (auto radii from the sparsest header density)."""
    density = min((e.points / e.area for e in entries if e.points), default=1.0)
    widths = [s.max_halo(density) for s in stages]
    return max([w for w in widths if w is not None], default=0.0)


def write_strip(cloud: PointCloud, entry: Entry, width: float, origin: np.ndarray, path: Path,
                progress: Progress | None = None) -> Path:
    """A file's points within ``width`` of its box's edges (BLOCK_DTYPE, metres relative to ``origin``),
    in one pass over it."""
    with open(path, "wb") as f:
        for records in cloud.chunks():
            block = to_block(records, entry.factors, origin, 0)
            x, y = block["x"] + origin[0], block["y"] + origin[1]
            edge = ((x - entry.lo[0] < width) | (entry.hi[0] - x < width) | (y - entry.lo[1] < width)
                    | (entry.hi[1] - y < width))
            f.write(block[edge].tobytes())
            if progress:
                progress("strips", len(records))
    return path


def neighbour_lists(entries: Sequence[Entry], width: float) -> list[list[int]]:
    """For each file, the other files whose boxes lie within ``width`` of its box (ascending index).

    Through a grid of cells as large as the largest file plus ``width``, so a catalog of 10^5 tiles costs
    O(files), not the 10^10 box pairs of comparing every file with every other.
    """
    if not entries or width <= 0:
        return [[] for _ in entries]
    size = max(max(e.hi[0] - e.lo[0], e.hi[1] - e.lo[1]) for e in entries) + width
    size = max(size, 1e-9)
    cells: dict[tuple[int, int], list[int]] = {}
    for j, e in enumerate(entries):
        for cx in range(math.floor(e.lo[0] / size), math.floor(e.hi[0] / size) + 1):
            for cy in range(math.floor(e.lo[1] / size), math.floor(e.hi[1] / size) + 1):
                cells.setdefault((cx, cy), []).append(j)
    out = []
    for i, e in enumerate(entries):
        found: set[int] = set()
        for cx in range(math.floor((e.lo[0] - width) / size), math.floor((e.hi[0] + width) / size) + 1):
            for cy in range(math.floor((e.lo[1] - width) / size), math.floor((e.hi[1] + width) / size) + 1):
                found.update(cells.get((cx, cy), ()))
        out.append(sorted(j for j in found if j != i and e.gap(entries[j]) <= width))
    return out


def context_for(entry: Entry, neighbours: Sequence[tuple[int, Entry, str]], width: float,
                catalog_origin: np.ndarray, cloud_origin: np.ndarray) -> list[np.ndarray]:
    """Points of a file's neighbours (index, box, strip file; in index order) within ``width`` of its box, in
    its cloud's block coordinates."""
    e = entry
    out = []
    for _, other, strip in neighbours:
        if e.gap(other) > width:
            continue
        block = np.fromfile(strip, dtype=BLOCK_DTYPE)
        x, y = block["x"] + catalog_origin[0], block["y"] + catalog_origin[1]
        near = (x > e.lo[0] - width) & (x < e.hi[0] + width) & (y > e.lo[1] - width) & (y < e.hi[1] + width)
        block = block[near]
        shift = catalog_origin - cloud_origin
        block["x"] += shift[0]
        block["y"] += shift[1]
        block["z"] += shift[2]
        out.append(block)
    return out


# -- the manifest -----------------------------------------------------------------------------------
def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _identity(path: str) -> tuple | None:
    """What tells a file committed now from the one that was there (an output is renamed into place: a new
    inode), or None when there is none."""
    try:
        st = os.stat(path, follow_symlinks=False)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns


def _input_facts(cloud: PointCloud) -> dict:
    """What tells an input from another or from itself rewritten, for ``--resume``: size and modification time
    (which ``touch -r`` sets back), and the device, inode, status-change time and a hash of the first 64 KiB
    (header, VLRs, first points) that the passes of a run check (``tiling.records.stamp``)."""
    st = os.stat(cloud.path)
    facts = {"input": os.path.abspath(cloud.name), "input_size": st.st_size, "input_mtime_ns": st.st_mtime_ns}
    if (now := stamp(cloud)) is not None:
        dev, ino, _, _, ctime_ns, digest = now
        facts.update(input_device=dev, input_inode=ino, input_ctime_ns=ctime_ns, input_head_blake2b=digest.hex())
    return facts


@dataclass
class Manifest:
    """Finished outputs of a catalog run, beside them (written atomically after each file)."""

    folder: Path
    options: str
    files: dict = field(default_factory=dict)
    #: outputs a run set out to write (flushed before its work): a later ``--resume`` may replace one of them
    #: even if the run was killed before recording it, and refuses any other existing file without ``--force``
    pending: list = field(default_factory=list)
    _written_at: float = field(default=-math.inf, repr=False)
    _write_seconds: float = field(default=0.0, repr=False)

    @classmethod
    def load(cls, folder: Path, options: str) -> Manifest:
        path = folder / MANIFEST
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError):
            doc = {}
        doc = doc if isinstance(doc, dict) else {}
        files, pending = doc.get("files", {}), doc.get("pending", [])
        files = {k: v for k, v in files.items() if isinstance(v, dict)} if isinstance(files, dict) else {}
        return cls(folder, options, files,
                   [p for p in pending if isinstance(p, str)] if isinstance(pending, list) else [])

    def ours(self, target: str) -> bool:
        """Whether ``target`` is an output of a run into this folder (recorded, or set out to be written)."""
        name = Path(target).name
        return name in self.files or name in self.pending

    def done(self, cloud: PointCloud, target: str) -> bool:
        rec = self.files.get(Path(target).name)
        if not rec or rec.get("options") != self.options or not os.path.exists(target):
            return False
        facts = _input_facts(cloud)
        if any(rec.get(k) != v for k, v in facts.items()):
            return False
        return os.path.getsize(target) == rec.get("size") and _sha256(target) == rec.get("sha256")

    def record(self, cloud: PointCloud, target: str, size: int, sha256: str) -> None:
        """Note a committed output; the file is rewritten when ``flush`` finds it due."""
        name = Path(target).name
        self.files[name] = {**_input_facts(cloud), "options": self.options, "size": size,
                            "sha256": sha256, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
        if name in self.pending:
            self.pending.remove(name)
        self.flush(due_only=True)

    def flush(self, due_only: bool = False) -> None:
        """Write the manifest atomically. With ``due_only``, only when at least 1 s and 10 times the last
        write's duration have passed since it: rewriting the whole file after each of 10^5 files would be
        O(files^2) bytes. A run killed in between loses those few records, and ``--resume`` redoes their files."""
        now = time.perf_counter()
        if due_only and now - self._written_at < max(1.0, 10 * self._write_seconds):
            return
        from fgcloud.signals import temp_file

        with temp_file(self.folder, ".fgcloud-") as (fd, tmp):  # a stop signal here leaves no .part file
            mask = os.umask(0)
            os.umask(mask)
            os.fchmod(fd, 0o666 & ~mask)
            with os.fdopen(fd, "w") as f:
                f.write(strict_json({"options": self.options, "files": self.files, "pending": self.pending}))
            os.replace(tmp, self.folder / MANIFEST)
        self._written_at = time.perf_counter()
        self._write_seconds = self._written_at - now


#: options that cannot change a file's output (how, where and how verbosely a run goes)
NEUTRAL_OPTIONS = frozenset({"inputs", "output", "force", "tmp_dir", "report", "quiet", "catalog", "resume", "jobs",
                             "workers", "prefetch", "threads", "executor", "scheduler", "retries", "bounds",
                             "polygon"})


def options_key(stage_args, crop=None) -> str:
    """What decides a catalog file's output: the stages and their options, and the crop's region (its
    bounds and polygon, not the polygon file's name) (for ``--resume``)."""
    from fgcloud import __version__

    plain = [(name, {k: getattr(v, "value", v) for k, v in params.items() if k not in NEUTRAL_OPTIONS
                     and not callable(v) and not k.startswith("_")}) for name, params in stage_args]
    blob = json.dumps([__version__, plain] + ([crop.key()] if crop is not None else []), sort_keys=True,
                      default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class CatalogReport:
    files: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    #: inputs with no point inside ``--bounds``/``--polygon`` (no output written)
    empty: list = field(default_factory=list)
    strips: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    executor: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"files": self.files, "skipped": self.skipped, "empty": self.empty, "strips": self.strips,
                "timings_s": self.timings,
                "warnings": self.warnings, "executor": self.executor}


@dataclass(frozen=True)
class FileJob:
    """One file of a catalog run: everything a worker process needs (plain data: it is pickled)."""

    index: int
    input: str
    output: str
    stage_args: list
    width: float
    origin: tuple[float, float, float]
    entry: Entry
    #: (file index, box, strip path) of the neighbours within ``width``, ascending; strips on a filesystem the
    #: workers share. Only the neighbours: a job of a 10^5-file catalog does not carry the whole index
    neighbours: tuple
    tile_points: int
    force: bool
    tmp_dir: str | None
    chunk_points: int = 500_000
    #: ``--bounds``/``--polygon``: the file (and its neighbours' strips) cropped first
    crop: object | None = None
    #: the command line the outputs record (io/provenance.py): the client's, also on a Dask worker
    command: str | None = None


#: one model per worker process, whatever the number of files it runs (keyed by the segment options)
_PREDICTORS: dict = {}


def _stages_for(stage_args: list) -> list:
    from fgcloud.runner.stages import make_stage

    stages = [make_stage(name, params) for name, params in stage_args]
    for stage in stages:
        if stage.name == "segment":
            key = (stage.run_opts.weights, stage.run_opts.device, stage.run_opts.seed, stage.run_opts.batch_points,
                   stage.run_opts.forest_weight)
            if key in _PREDICTORS:
                stage._predictor, stage.weights, stage.domain = _PREDICTORS[key]
            else:
                _PREDICTORS[key] = (stage.predictor, stage.weights, stage.domain)
    return stages


def _open(path: str, crop, tmp_dir: str | None) -> PointCloud:
    from fgcloud.io.crop import crop_cloud
    from fgcloud.io.reader import open_cloud

    cloud = open_cloud(path)
    if crop is None:
        return cloud
    try:
        return crop_cloud(cloud, crop, tmp_dir)
    finally:
        cloud.close()


def strip_job(path: str, entry: Entry, width: float, origin: tuple, folder: str, index: int, crop=None,
              tmp_dir: str | None = None) -> str:
    """One file's border strip (``write_strip``), in any process; of the cropped file with ``crop``."""
    cloud = _open(path, crop, tmp_dir)
    try:
        return str(write_strip(cloud, entry, width, np.asarray(origin), Path(folder) / f"strip_{index:05d}.bin"))
    finally:
        cloud.close()


def file_job(job: FileJob, progress: Progress | None = None) -> dict:
    """Run one file of a catalog (in this process or a worker's): open it, take its neighbours' strips
    as context, run the stages, commit its output. Returns what the manifest and report need."""
    from fgcloud.io import provenance
    from fgcloud.runner.pipeline import PipelineOptions, run_pipeline

    provenance.use_command(job.command)
    t = time.perf_counter()
    cloud = _open(job.input, job.crop, job.tmp_dir)
    try:
        if job.crop is not None and cloud.point_count == 0:  # its box met the crop's, but no point is inside
            return {"index": job.index, "input": cloud.name, "empty": True, "warnings": []}
        stages = _stages_for(job.stage_args)
        origin = np.asarray(job.origin)

        def context(cloud_origin: np.ndarray) -> list[np.ndarray]:
            return context_for(job.entry, job.neighbours, job.width, origin, cloud_origin)

        opts = PipelineOptions(tile_points=job.tile_points, force=job.force, tmp_dir=job.tmp_dir,
                               chunk_points=job.chunk_points)
        pipe = run_pipeline([cloud], job.output, stages, opts, progress, context=context, context_margin=job.width)
        # the output's digest for the manifest, where the output was just written (not by the client)
        return {"index": job.index, "input": cloud.name, "output": job.output, "size": os.path.getsize(job.output),
                "sha256": _sha256(job.output), "points_in": pipe.points_in,
                "points_out": pipe.points_out, "seconds": time.perf_counter() - t, "stages": pipe.stages,
                "warnings": list(cloud.warnings), "host": os.uname().nodename, "pid": os.getpid()}
    finally:
        cloud.close()


def run_catalog(clouds: list[PointCloud], folder: str, stage_args: list, options, *, key: str, resume: bool = False,
                progress: Progress | None = None, executor=None, crop=None) -> CatalogReport:
    """Each of ``clouds`` through the stages of ``stage_args`` (fresh per file), into ``folder``, with its
    neighbours as context (see the module docstring). ``executor`` runs the strip and file jobs (default:
    in this process, in order; ``fgcloud.runner.executor.DaskExecutor`` on a cluster). A run stopped by an
    error or a signal closes ``executor`` (its workers stop), then records the outputs its workers committed
    and counts them in ``fgcloud.signals.files_committed``."""
    from fgcloud.runner.executor import LocalExecutor

    executor = executor or LocalExecutor()
    out_dir = Path(folder)
    created = [p for p in (out_dir, *out_dir.parents) if not p.exists()]
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        return _run_catalog(clouds, folder, out_dir, stage_args, options, key=key, resume=resume,
                            progress=progress, executor=executor, crop=crop)
    except BaseException:  # a run stopped before it wrote anything leaves no folder it made behind
        for p in created:  # the output folder first, then the parents it made
            try:
                p.rmdir()  # only when empty
            except OSError:
                break
        raise


def _run_catalog(clouds, folder, out_dir, stage_args, options, *, key, resume, progress, executor, crop):
    from fgcloud.io.writer import check_target

    targets = check_names(clouds, folder)
    from fgcloud.runner.stages import make_stage

    entries = index(clouds, metric=any(make_stage(name, params).metric for name, params in stage_args))
    # the folder's records of other files are kept whatever this run does (a one-file run into a catalog's
    # folder replaced them all, and the next --resume redid every file); only --resume trusts them
    manifest = Manifest.load(out_dir, key)
    had_manifest = (out_dir / MANIFEST).exists()
    report = CatalogReport()
    t0 = time.perf_counter()
    todo = []
    for i, (cloud, target) in enumerate(zip(clouds, targets, strict=True)):
        if resume and manifest.done(cloud, target):
            report.skipped.append(target)
        else:
            todo.append(i)
    for i in todo:  # every output is checked before any work, not when its turn comes; --resume replaces only
        # this folder's own outputs (recorded or pending), never a file it did not write
        check_target(targets[i], clouds, options.force or (resume and manifest.ours(targets[i])))
    def tidy() -> None:  # every committed output is in the manifest, also when the run stops on an error or signal
        if manifest.files or had_manifest:
            manifest.flush()
        else:  # nothing committed into a folder that had no manifest: leave none behind
            (out_dir / MANIFEST).unlink(missing_ok=True)

    if todo:
        manifest.pending = sorted(set(manifest.pending) | {Path(targets[i]).name for i in todo})
        manifest.flush()
    try:
        return _catalog_work(clouds, out_dir, stage_args, options, todo, targets, entries, manifest, report,
                             t0, progress, executor, crop)
    finally:
        tidy()


def _catalog_work(clouds, out_dir, stage_args, options, todo, targets, entries, manifest, report, t0, progress,
                  executor, crop):
    """The strips, then the file jobs, of ``_run_catalog``; a stop records what the workers committed."""
    from fgcloud import signals
    from fgcloud.io import provenance
    from fgcloud.signals import committed, committed_elsewhere, more_work
    from fgcloud.workdir import WorkFolder

    width = strip_width(_stages_for(stage_args), entries)
    origin = tuple(float(v) for v in np.floor([min(e.lo[0] for e in entries), min(e.lo[1] for e in entries), 0.0]))
    report.strips["width_m"] = width
    with WorkFolder(options.tmp_dir) as work:
        near = neighbour_lists(entries, width)
        needed = sorted({j for i in todo for j in near[i]})
        t = time.perf_counter()
        strips = executor.strips(strip_job, [(str(clouds[j].path), entries[j], width, origin, str(work), j, crop,
                                   options.tmp_dir) for j in needed])
        report.strips.update({"files": len(strips), "seconds": time.perf_counter() - t,
                              "points": sum(os.path.getsize(p) // BLOCK_DTYPE.itemsize for p in strips.values())})
        jobs = []
        for i in todo:
            neighbours = tuple((j, entries[j], str(strips[j])) for j in near[i])
            jobs.append(FileJob(i, str(clouds[i].path), targets[i], stage_args, width, origin, entries[i],
                                # force: every target was checked above; one that exists now was written by an
                                # earlier attempt of this job (a worker killed after its commit, then retried)
                                neighbours, options.tile_points, True, options.tmp_dir,
                                options.chunk_points, crop, provenance.command_line()))
        by_index = {i: c for i, c in enumerate(clouds)}
        before = {i: _identity(targets[i]) for i in todo}  # what is at each target before any work
        recorded: set[int] = set()
        counted = signals.files_committed
        try:
            with more_work():  # a file's commit defers a stop signal; it stops the catalog once recorded
                for result in executor.files(file_job, jobs, progress):
                    cloud = by_index[result["index"]]
                    if result.get("empty"):  # no output for a file with no point inside the crop
                        report.empty.append(result["input"])
                        continue
                    manifest.record(cloud, result["output"], result.pop("size"), result.pop("sha256"))
                    recorded.add(result["index"])
                    cloud.warnings.extend(w for w in result.pop("warnings") if w not in cloud.warnings)
                    report.files.append(result)
                    committed()
        except BaseException:
            # workers elsewhere (Dask) may have committed outputs whose results never came back, and a signal
            # may have come between a record and its count: once the workers are stopped, every output this
            # run committed is recorded and counted, so that what the run says it wrote is what it wrote
            executor.close()
            written = [i for i in todo if _identity(targets[i]) not in (None, before[i])]
            for i in written:
                if i not in recorded:
                    manifest.record(clouds[i], targets[i], os.path.getsize(targets[i]), _sha256(targets[i]))
            committed_elsewhere(len(written) - (signals.files_committed - counted))
            if getattr(executor, "remote", False):  # its running tasks go on: more outputs may land
                signals.outputs_may_grow()
            raise
    report.files.sort(key=lambda r: r["index"])
    report.timings["total"] = time.perf_counter() - t0
    report.warnings = [w for c in clouds for w in c.warnings]
    report.executor = executor.describe()
    return report
