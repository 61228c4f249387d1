"""The 23 failures of issue 32, kept: one hostile or degenerate input per item, the command that broke on it
and what it must do now (slow suite: ``pytest -m slow tests/fuzz/test_corpus_issue32.py``).

Every case runs the installed CLI in a subprocess (``python -m fgcloud``) with TMPDIR pointed at a folder of
its own, and checks what a user sees: the exit code, stderr (one ``fgcloud CMD: error: ...`` line naming the
problem, never a traceback or a raw library warning), that no output was left behind by a refused run, that
the inputs are unchanged, and that nothing is left in the temp folder. The case id starts with the item's
number in the issue (``07-ply-las-scale``), so a reader sees all 23 in one place; the unit tests that were
written with each fix (listed in the issue's closing note) stay where they are and test the mechanism in
detail. Builders are shared with those tests where they exist.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np
import pytest

from tests.conftest import FIXTURES, REPO, SHARED
from tests.fuzz import dask_runs

pytestmark = pytest.mark.slow
GRID = SHARED / "als" / "ign" / "tiles_770500_6277500"
SMALL = FIXTURES / "warsaw_small.las"  # point format 3, 1,838 points
PANIC = re.compile(r"Traceback|Error:|Warning:|panicked|Segmentation fault|core dumped")


@dataclass
class Run:
    rc: int
    stdout: str
    stderr: str
    seconds: float

    @property
    def lines(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if ln.strip()]


def fgcloud(tmp_path: Path, *args, stdin: bytes | None = None, timeout: float = 300.0) -> Run:
    """``python -m fgcloud ARGS`` with TMPDIR = ``tmp_path/tmp`` (created empty)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir(exist_ok=True)
    t = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "fgcloud", *map(str, args)], cwd=REPO, capture_output=True,
                          input=stdin if stdin is not None else b"", timeout=timeout,
                          env=dict(os.environ, TMPDIR=str(tmp), OMP_NUM_THREADS="1"))
    return Run(done.returncode, done.stdout.decode(errors="replace"), done.stderr.decode(errors="replace"),
               time.monotonic() - t)


def sha(*paths: Path) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def nothing_left(tmp_path: Path, *outputs: Path) -> None:
    """No output of a refused run, no ``.fgcloud-*`` part file beside one, nothing in the temp folder."""
    for out in outputs:
        assert not out.exists() and not out.is_symlink(), f"{out} was written"
        if out.parent.exists():
            parts = [q.name for q in out.parent.iterdir() if q.name.startswith(".fgcloud-")]
            assert not parts, f"part files left beside {out}: {parts}"
    left = sorted(q.name for q in (tmp_path / "tmp").iterdir()) if (tmp_path / "tmp").exists() else []
    assert left == [], f"left in the temp folder: {left}"


def refused(run: Run, command: str, *words: str, rc: int = 2) -> str:
    """Exit ``rc`` and one stderr line ``fgcloud COMMAND: error: ...`` holding ``words``; nothing on stdout."""
    assert run.rc == rc, f"exit {run.rc}, not {rc}:\n{run.stderr[-3000:]}"
    assert len(run.lines) == 1 and run.lines[0].startswith(f"fgcloud {command}: error: "), run.stderr[-3000:]
    for word in words:
        assert word in run.lines[0], f"{word!r} not in: {run.lines[0]}"
    assert not PANIC.search(run.stderr.replace(run.lines[0], "")), run.stderr
    return run.lines[0]


def worked(run: Run, command: str | None = None) -> None:
    """Exit 0 and only fgcloud's own warning or progress lines on stderr."""
    assert run.rc == 0, f"exit {run.rc}:\n{run.stderr[-3000:]}"
    raw = [ln for ln in run.lines if not ln.startswith("fgcloud") or "Traceback" in ln]
    assert not raw, run.stderr[-3000:]


#: case id -> the check; ids start with the item's number in the issue
CASES: dict[str, Callable[[Path], None]] = {}


def case(cid: str):
    def register(fn):
        assert cid not in CASES
        CASES[cid] = fn
        return fn

    return register


def copy(src: Path, dst: Path) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(src, dst)
    return dst


# -- 1-2: every path a command writes, checked before any work --------------------------------------------
def _plot_args(command: str, plot, *extra):
    from tests.cli.test_outputs import PLOTS

    return PLOTS[command](plot, *extra)


for _command in ("evaluate", "benchmark"):
    def _plot_cases(command=_command):
        @case(f"01-{command}-plot-through-a-symlink")
        def _(tmp_path):  # ln -s victim.las v.png; fgcloud evaluate lab.las --plot v.png made victim.las a PNG
            victim = copy(SMALL, tmp_path / "victim.las")
            link = tmp_path / "v.png"
            link.symlink_to(victim)
            before = sha(victim)
            refused(fgcloud(tmp_path, *_plot_args(command, link)), command, "symbolic link")
            assert sha(victim) == before and link.is_symlink()
            nothing_left(tmp_path)

        @case(f"01-{command}-plot-over-an-existing-file")
        def _(tmp_path):
            plot = tmp_path / "cm.png"
            plot.write_bytes(b"old")
            refused(fgcloud(tmp_path, *_plot_args(command, plot)), command, str(plot), "--force")
            assert plot.read_bytes() == b"old"
            nothing_left(tmp_path)

        @case(f"01-{command}-plot-a-folder-or-a-las-name")
        def _(tmp_path):  # --plot DIR wrote DIR.png; --plot out.las was a traceback
            (tmp_path / "dir").mkdir()
            refused(fgcloud(tmp_path, *_plot_args(command, tmp_path / "dir")), command, "dir")
            refused(fgcloud(tmp_path, *_plot_args(command, tmp_path / "out.las")), command, "out.las")
            nothing_left(tmp_path, tmp_path / "dir.png", tmp_path / "out.las")

    _plot_cases()


@case("01-evaluate-plot-over-its-input")
def _(tmp_path):  # evaluate lab.png --plot lab.png
    lab = copy(SMALL, tmp_path / "lab.png")
    refused(fgcloud(tmp_path, "evaluate", lab, "--device", "cpu", "--plot", lab, "--force"), "evaluate", "input")
    assert lab.read_bytes() == SMALL.read_bytes()
    nothing_left(tmp_path)


@case("02-segment-preview-over-its-input")
def _(tmp_path):  # segment cloud.png -o o.las --preview cloud.png --force replaced the input
    cloud = copy(SMALL, tmp_path / "cloud.png")
    res = fgcloud(tmp_path, "segment", cloud, "-o", tmp_path / "o.las", "--preview", cloud, "--force")
    refused(res, "segment", "--preview", "input")
    assert cloud.read_bytes() == SMALL.read_bytes()
    nothing_left(tmp_path, tmp_path / "o.las")


@case("02-segment-report-and-preview-on-one-file")
def _(tmp_path):  # both outputs were committed, then exit 2
    out, rep = tmp_path / "o.las", tmp_path / "r.png"
    refused(fgcloud(tmp_path, "segment", SMALL, "-o", out, "--report", rep, "--preview", rep), "segment", str(rep))
    nothing_left(tmp_path, out, rep)


# -- 3, 4, 7, 12, 13, 14, 22a: PLY and LAS <-> PLY ------------------------------------------------------------
#: a copy of every point into another format (``sample`` at ratio 1, as the reports ran it; ``translate`` came later)
COPY = ("sample", "-q", "--method", "random", "--ratio", "1")


def _ply(path: Path, fields: dict, comments=()) -> Path:
    from tests.io.test_ply import write_ply

    xyz = {"x": np.array([1.0, 2.0, 3.0, 4.0]), "y": np.array([5.0, 6.0, 7.0, 8.0]),
           "z": np.array([0.5, 0.25, 0.125, 1.0])}
    return write_ply(path, {**xyz, **fields}, tuple(comments))


def _extra_values(path: Path) -> list[np.ndarray]:
    las = laspy.read(path)
    return [np.asarray(las[d.name], dtype=np.float64) for d in las.point_format.extra_dimensions]


def _kept(path: Path, values: np.ndarray) -> bool:
    """Some extra dimension of the LAS file ``path`` holds ``values`` exactly (NaN as NaN)."""
    return any(v.shape == values.shape and np.array_equal(v, values, equal_nan=True) for v in _extra_values(path))


@case("03-ply-intensity-float-or-out-of-range")
def _(tmp_path):  # "kept as an extra dimension", but intensity was written as [1234, 4464, 65531], NaN as 0
    values = np.array([1234.5, 70000.0, -5.0, np.nan])
    src = _ply(tmp_path / "i.ply", {"intensity": values})
    res = fgcloud(tmp_path, *COPY, src, "-o", tmp_path / "o.las")
    worked(res)
    assert _kept(tmp_path / "o.las", values), _extra_values(tmp_path / "o.las")
    assert not np.isin(laspy.read(tmp_path / "o.las").intensity, [1234, 4464, 65531]).any()
    nothing_left(tmp_path)


@case("04-las-ply-las-scaled-extra-dims")
def _(tmp_path):  # u2 at 0.01 + 100: 657.45 -> 657; i4 -884.674 -> -884
    from tests.io.test_ply import with_scaled_dims

    src = with_scaled_dims(SMALL, tmp_path / "s.las")
    worked(fgcloud(tmp_path, *COPY, tmp_path / "s.las", "-o", tmp_path / "s.ply"))
    worked(fgcloud(tmp_path, *COPY, tmp_path / "s.ply", "-o", tmp_path / "b.las"))
    back = laspy.read(tmp_path / "b.las")
    for name in ("u2_scaled", "i4_scaled"):
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(src[name]))
    nothing_left(tmp_path)


@case("07-ply-las-scale-comment-rounds-every-coordinate")
def _(tmp_path):
    src = _ply(tmp_path / "s.ply", {}, ["fgcloud las_scale 1000 1000 1000"])
    refused(fgcloud(tmp_path, "stats", src), "stats", "s.ply", "las_scale")
    refused(fgcloud(tmp_path, *COPY, src, "-o", tmp_path / "o.las"), "sample", "s.ply", "las_scale")
    nothing_left(tmp_path, tmp_path / "o.las")


@case("12-ply-standard-name-that-does-not-fit")
def _(tmp_path):  # "field 'gps_time' occurs more than once", a traceback
    gps = np.array([1.5, np.nan, 3.0, 4.0])
    scan = np.array([0.5, -1.25, 2.0, 3.75])
    src = _ply(tmp_path / "g.ply", {"gps_time": gps, "scan_angle": scan})
    worked(fgcloud(tmp_path, *COPY, src, "-o", tmp_path / "o.las"))
    assert _kept(tmp_path / "o.las", gps) and _kept(tmp_path / "o.las", scan)
    nothing_left(tmp_path)


@case("13-ply-point-format-0-comment-with-rgb")
def _(tmp_path):  # "no field of name red", a traceback
    rgb = {c: np.array([1, 2, 3, 65535], dtype="u2") for c in ("red", "green", "blue")}
    src = _ply(tmp_path / "c.ply", rgb, ["fgcloud point_format 0"])
    worked(fgcloud(tmp_path, *COPY, src, "-o", tmp_path / "o.las"))
    np.testing.assert_array_equal(laspy.read(tmp_path / "o.las").red, rgb["red"])
    nothing_left(tmp_path)


for _rel in ("io/autzen_trim.laz", "als/de/isprs/samp21-utm.laz"):
    def _crs_case(rel=_rel):
        @case(f"14-las-ply-las-crs-{Path(rel).stem}")
        def _(tmp_path):  # no EPSG code: every later read crashed; UTM WKT with a degree sign: PLY refused
            src = SHARED / rel
            if not src.exists():
                pytest.skip(f"../shared/data is absent: needs {rel}")
            crs = laspy.open(src).header.parse_crs()
            ply, back = tmp_path / "a.ply", tmp_path / "b.las"
            worked(fgcloud(tmp_path, *COPY, src, "-o", ply))
            for path in (ply, back):
                if path is back:
                    worked(fgcloud(tmp_path, *COPY, ply, "-o", back))
                res = fgcloud(tmp_path, "stats", "--json", "--no-duplicates", path)
                worked(res)
                assert json.loads(res.stdout)[0]["crs"]["name"] == crs.name
            assert laspy.open(back).header.parse_crs().equals(crs, ignore_axis_order=True)
            nothing_left(tmp_path)

    _crs_case()


@case("22-ply-64-bit-integers-name-the-file")
def _(tmp_path):
    las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    las.add_extra_dims([laspy.ExtraBytesParams("big", "i8")])
    las.x, las.y, las.z = [1.0], [2.0], [3.0]
    las.write(tmp_path / "in.las")
    refused(fgcloud(tmp_path, *COPY, tmp_path / "in.las", "-o", tmp_path / "out.ply"), "sample",
            "out.ply", "64-bit")
    nothing_left(tmp_path, tmp_path / "out.ply")


# -- 5, 9: a COPC index that lies ----------------------------------------------------------------------------
def _lone_star():
    from tests.io.test_copc_index import LONE_STAR, Copc

    path = SHARED / LONE_STAR
    if not path.exists():
        pytest.skip(f"../shared/data is absent: needs {LONE_STAR}")
    return Copc(path.read_bytes())


def _copc_crop(tmp_path, path: Path) -> Run:
    from tests.io.test_copc_index import BOX

    return fgcloud(tmp_path, "translate", path, "-o", tmp_path / "o.las", "--bounds", BOX, timeout=120)


@case("05-copc-shifted-centre")
def _(tmp_path):  # 103,334 points instead of 245,015, exit 0
    copc = _lone_star()
    copc.set_centre([c + 0.3 * copc.half for c in copc.centre])
    refused(_copc_crop(tmp_path, copc.write(tmp_path / "c.copc.laz")), "translate", "c.copc.laz")
    nothing_left(tmp_path, tmp_path / "o.las")


@case("05-copc-halved-counts")
def _(tmp_path):  # 116,037 points, exit 0
    copc = _lone_star()
    copc.set_entries([[*e[:6], e[6] // 2 if e[6] > 0 else e[6]] for e in copc.entries()])
    refused(_copc_crop(tmp_path, copc.write(tmp_path / "c.copc.laz")), "translate", "c.copc.laz")
    nothing_left(tmp_path, tmp_path / "o.las")


@case("09-copc-page-pointing-at-itself")
def _(tmp_path):  # looped forever
    copc = _lone_star()
    entries = copc.entries()
    entries[0][4:] = [copc.root, copc.root_size, -1]
    copc.set_entries(entries)
    res = _copc_crop(tmp_path, copc.write(tmp_path / "c.copc.laz"))
    refused(res, "translate", "c.copc.laz", "referred to twice")
    nothing_left(tmp_path, tmp_path / "o.las")


# -- 6: an input replaced mid-run by a file of the same size and mtime (library level: the swap needs the
#       moment between two passes) -------------------------------------------------------------------------
@case("06-input-replaced-same-size-and-mtime")
def _(tmp_path):
    from tests.tiling.test_spill import test_a_file_replaced_by_one_of_the_same_size_and_mtime_is_an_error as t

    for in_place in (False, True):
        (tmp_path / str(in_place)).mkdir()
        t(tmp_path / str(in_place), in_place)


# -- 8, 18: signals during long native work -------------------------------------------------------------------
@case("08-sigterm-filter-on-identical-points")
def _(tmp_path):  # quadratic, TERM and INT ignored for >= 60 s
    from tests.runner.test_watchdog import check_stopped, identical_las

    check_stopped(tmp_path, ["filter", identical_las(tmp_path / "stack.las", 2_000_000), "--method", "paper"])


@case("08-sigterm-sample-fps-inside-the-fpsample-call")
def _(tmp_path):  # fpsample holds the GIL: the signal waited for the call (7.4 s on 400,000 points)
    from tests.sampling.test_fps_signal import stopped_in_fps_call

    rc, lines, out, work = stopped_in_fps_call(tmp_path, signal.SIGTERM)
    assert rc == 143 and lines == ["fgcloud: interrupted (signal SIGTERM); no output was written"], lines
    assert list(work.iterdir()) == []
    nothing_left(tmp_path, out / "o.las")


@case("18-sigterm-during-laz-decode")
def _(tmp_path):  # "corrupt point data after 0 points: SIGTERM" before "interrupted"
    from tests.runner.test_watchdog import check_stopped, identical_las

    las = laspy.read(identical_las(tmp_path / "stack.las", 3_000_000))
    las.points.array["X"] += np.arange(len(las.points)) % 997  # points that compress less well: a longer decode
    las.write(tmp_path / "stack.laz")
    check_stopped(tmp_path, ["filter", tmp_path / "stack.laz"], delay=0.2)
    # the command's signal lands between lazrs calls (it cannot be timed into one: see the module below); the
    # bug needs the handler to run inside lazrs's read, where this check puts it every time
    from tests.io.test_decode_interrupted import test_a_signal_inside_lazrs_decode_is_the_interruption

    test_a_signal_inside_lazrs_decode_is_the_interruption()


# -- 10, 15, 16, 21: options and pipeline files -----------------------------------------------------------------
@case("10-ground-window-1e12-and-cell-1e-5")
def _(tmp_path):  # both ran past 120 s (the cell at 0.75 GB)
    src = SHARED / "io" / "sample_nc.las"  # the 14,408-point file of the report
    if not src.exists():
        pytest.skip("../shared/data is absent: needs io/sample_nc.las")
    for option in (["--window", "1e12"], ["--cell", "1e-5"]):
        refused(fgcloud(tmp_path, "ground", "-q", src, "-o", tmp_path / "g.las", *option, timeout=60), "ground",
                option[0])
    nothing_left(tmp_path, tmp_path / "g.las")


@case("15-radius-and-halo-1e308")
def _(tmp_path):  # OverflowError
    out = tmp_path / "o.las"
    refused(fgcloud(tmp_path, "filter", SMALL, "-o", out, "--radius", "1e308"), "filter", "--radius")
    refused(fgcloud(tmp_path, "segment", SMALL, "-o", out, "--halo", "1e308"), "segment", "--halo")
    toml = tmp_path / "p.toml"
    toml.write_text('[[stage]]\nname = "filter"\nradius = 1e308\n')
    refused(fgcloud(tmp_path, "run", "--pipeline", toml, SMALL, "-o", out), "run", "--radius")
    nothing_left(tmp_path, out)


@case("16-pipeline-stage-of-the-wrong-shape")
def _(tmp_path):  # AttributeError
    toml = tmp_path / "p.toml"
    for body in ('stage = "filter"\n', "stage = [1, 2]\n"):
        toml.write_text(body)
        refused(fgcloud(tmp_path, "run", "--pipeline", toml, SMALL, "-o", tmp_path / "o.las"), "run", "[[stage]]")
    nothing_left(tmp_path, tmp_path / "o.las")


@case("21-pipeline-segment-preview")
def _(tmp_path):  # ignored silently
    toml = tmp_path / "p.toml"
    toml.write_text(f'[[stage]]\nname = "segment"\npreview = "{tmp_path / "p.png"}"\n')
    refused(fgcloud(tmp_path, "run", "--pipeline", toml, SMALL, "-o", tmp_path / "o.las"), "run", "--preview")
    nothing_left(tmp_path, tmp_path / "o.las", tmp_path / "p.png")


# -- 11: stdin ---------------------------------------------------------------------------------------------
@case("11-stdin-lasf-then-zeros")
def _(tmp_path):  # copied until the temp disk was full, then ENOSPC with no path
    from tests.io.test_stdin_header import feed

    (tmp_path / "tmp").mkdir()
    rc, err, _, sent = feed(b"LASF", 400 << 20, tmp_path / "tmp")
    refused(Run(rc, "", err, 0.0), "stats", "<stdin>: not a LAS header")
    assert sent < 64 << 20, f"{sent >> 20} MB were read before the refusal"
    nothing_left(tmp_path)


# -- 17, 19: models -----------------------------------------------------------------------------------------
@case("17-class-codes-past-31-on-point-format-3")
def _(tmp_path):  # OverflowError after all the inference work
    from tests.inference.test_class_codes import wide_code_weights

    weights = wide_code_weights.__wrapped__(_Factory(tmp_path))  # the unit test's builder, outside pytest's fixtures
    res = fgcloud(tmp_path, "segment", SMALL, "-o", tmp_path / "o.las", "--weights", weights, "-q")
    refused(res, "segment", str(SMALL), "0-31", "64", "67", "--write extra-dim")
    nothing_left(tmp_path, tmp_path / "o.las")


@case("19-onnx-run-leaves-nothing-in-tmp")
def _(tmp_path):  # $TMPDIR/.ses after every ONNX run
    pytest.importorskip("onnxruntime")
    weights = copy(_tiny_weights(tmp_path), tmp_path / "w" / "tiny.pt")
    worked(fgcloud(tmp_path, "segment", SMALL, "-o", tmp_path / "o.las", "--weights", weights, "--backend", "onnx",
                   "-q"))
    assert (tmp_path / "o.las").exists()
    nothing_left(tmp_path)


class _Factory:
    """What a session fixture's builder asks of ``tmp_path_factory``."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def mktemp(self, name: str) -> Path:
        (self.root / name).mkdir(exist_ok=True)
        return self.root / name


def _tiny_weights(tmp_path: Path) -> Path:
    from tests.conftest import tiny_weights

    return tiny_weights.__wrapped__(_Factory(tmp_path))


# -- 20: convert ---------------------------------------------------------------------------------------------
@case("20-convert-semantic3d-x-1e30")
def _(tmp_path):  # wrote a LAZ every other command refused
    from tests.convert.test_coordinates import scan

    txt = scan(tmp_path, [(1e30, 2.0, 3.0)])
    res = fgcloud(tmp_path, "convert", "--from", "semantic3d", txt, "-o", tmp_path / "o.laz")
    refused(res, "convert", "x")
    nothing_left(tmp_path, tmp_path / "o.laz")


# -- 22b: a disk shortfall in a unit that shows it (in-process: the free space is faked) ---------------------
@case("22-disk-shortfall-not-rounded-to-zero")
def _(tmp_path):
    from tests.tiling.test_spill_units import test_a_small_spill_shortfall_is_not_zero as t

    with pytest.MonkeyPatch.context() as mp:
        t(tmp_path, mp)


@pytest.mark.parametrize("cid", sorted(CASES))
def test_corpus(cid, tmp_path):
    CASES[cid](tmp_path)


def test_every_item_has_a_case():
    items = {int(cid[:2]) for cid in CASES} | {23}  # 23: the test_23_* tests below
    assert items == set(range(1, 24)), sorted(set(range(1, 24)) - items)


# -- 23: a Dask-backed run stopped by a signal, its resource tracker killed, port 8787 taken -----------------
@pytest.fixture(scope="module")
def dask_catalog(tmp_path_factory):
    pytest.importorskip("dask.distributed")
    if not GRID.exists():
        pytest.skip("../shared/data is absent: needs als/ign/tiles_770500_6277500")
    return dask_runs.catalog(tmp_path_factory.mktemp("catalog"), sorted(GRID.glob("*.laz")), copies=2)


def _clean(run: dask_runs.DaskRun) -> None:
    """What every Dask run must leave: fgcloud's own lines only, no process, nothing in the temp folder."""
    raw = [ln for ln in run.lines if not ln.startswith("fgcloud") or any(r in ln for r in dask_runs.RAW)]
    assert not raw, f"raw lines on stderr (rc {run.rc}):\n{run.stderr}"
    assert run.leftovers() == [], f"left in the temp folder: {run.leftovers()}\n{run.stderr}"
    assert dask_runs.survivors(run.tmp) == []


@pytest.mark.parametrize("how,expect", [
    ("ctrl-c", 130),           # the terminal's Ctrl-C: SIGINT to the whole process group
    ("hangup", 129),           # the terminal closed: SIGHUP to the group
    ("term-group", 143),       # kill -TERM -PGID
    ("term-client", 143),      # kill PID
], ids=lambda v: f"23-{v}" if isinstance(v, str) else str(v))
def test_23_dask_run_interrupted(dask_catalog, tmp_path, how, expect):
    action = {"ctrl-c": dask_runs.to_group(signal.SIGINT), "hangup": dask_runs.to_group(signal.SIGHUP),
              "term-group": dask_runs.to_group(signal.SIGTERM),
              "term-client": dask_runs.to_client(signal.SIGTERM)}[how]
    run = dask_runs.run_dask(dask_catalog, tmp_path, action)
    assert run.signalled and run.rc == expect, f"rc {run.rc} (signalled: {run.signalled})\n{run.stderr}" + run.worker_logs()
    interrupted = [ln for ln in run.lines if "interrupted" in ln]
    assert len(interrupted) == 1 and interrupted == [run.lines[-1]], run.stderr
    _says_what_it_wrote(run)
    _clean(run)


def _says_what_it_wrote(run: dask_runs.DaskRun) -> None:
    """The interrupted line's count is the number of outputs in the folder, and the manifest has each."""
    written = sorted(p.name for p in run.out.glob("*.laz"))
    said = re.search(r"; (\d+) files? (?:was|were) written before it", run.lines[-1])
    assert (int(said.group(1)) if said else 0) == len(written), f"{run.lines[-1]!r}, but in the folder: {written}"
    assert said or run.lines[-1].endswith("; no output was written"), run.lines[-1]
    if written:
        manifest = json.loads((run.out / ".fgcloud-manifest.json").read_text())
        assert sorted(manifest["files"]) == written


def test_23_dask_run_interrupted_just_after_a_worker_commits(dask_catalog, tmp_path):
    """Ctrl-C as soon as a worker has renamed its first output into place, before its result reaches the
    client: the line said "no output was written" with the file in the folder."""
    run = dask_runs.run_dask(dask_catalog, tmp_path, dask_runs.to_group(signal.SIGINT), ready=dask_runs.first_output)
    assert run.signalled and run.rc == 130, f"rc {run.rc} (signalled: {run.signalled})\n{run.stderr}"
    assert list(run.out.glob("*.laz")), "no output in the folder: the signal came before the first commit"
    _says_what_it_wrote(run)
    _clean(run)


def test_23_dask_resource_tracker_killed(dask_catalog, tmp_path):
    run = dask_runs.run_dask(dask_catalog, tmp_path, dask_runs.kill_resource_trackers)
    assert run.signalled and run.rc == 0, run.stderr + run.worker_logs()
    assert len(list(run.out.glob("*.laz"))) == len(list(dask_catalog.glob("*.laz")))
    _clean(run)


def test_23_dask_port_8787_taken(dask_catalog, tmp_path):
    """Another Dask cluster (or anything) on the dashboard's port: Dask's 'Port 8787 is already in use' warning
    reached stderr although fgcloud starts no dashboard."""
    import socket

    sock = socket.socket()
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("", 8787))
        sock.listen()
    except OSError:
        pass  # already taken by something else: the case holds as well
    try:
        run = dask_runs.run_dask(dask_catalog, tmp_path)
    finally:
        sock.close()
    assert run.rc == 0, run.stderr
    _clean(run)


def test_23_dask_every_worker_killed(dask_catalog, tmp_path):
    """The local workers are processes of their own: if all of them die, the run is an error, not a client
    waiting for a worker forever."""
    def kill_workers(proc):
        for p in dask_runs.descendants(proc.pid):
            if "distributed.cli.dask_spec" in dask_runs.cmdline(p):
                dask_runs.os.kill(p, signal.SIGKILL)

    run = dask_runs.run_dask(dask_catalog, tmp_path, kill_workers, timeout=120)
    assert run.signalled and run.rc == 2, run.stderr
    assert len(run.lines) >= 1 and "every worker process exited" in run.lines[-1], run.stderr
    # the killed workers' own work folders stay, stale (their lock died with them): the next run takes them back
    from fgcloud.runner.workdir import reclaim_stale_workdirs

    reclaim_stale_workdirs(run.tmp)
    _clean(run)
