"""Catalogs: one output per input with the neighbouring files as context; a manifest and --resume;
--catalog merge; files that cannot be neighbours are refused."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import REPO, SHARED, shared
from tests.lasraw import read_raw

runner = CliRunner()
GRID = "als/ign/tiles_770500_6277500"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def grid_tiles() -> list[Path]:
    shared(GRID)
    return sorted((SHARED / GRID).glob("*.laz"))


def test_per_file_outputs_get_context_from_their_neighbours(tmp_path):
    tiles = grid_tiles()
    paper = ("--method", "paper", "--action", "remove")  # the paper's border decisions, removed as before
    res = invoke("filter", "-q", f"{SHARED / GRID}/*.laz", "-o", tmp_path / "cat", "--report", tmp_path / "r.json",
                 *paper)
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["strips"]["files"] == 6 and report["strips"]["points"] > 0
    assert sorted(p.name for p in (tmp_path / "cat").glob("*.laz")) == [t.name for t in tiles]
    # a file alone (no neighbours) keeps points at its border that its neighbours show to be noise, or
    # loses points that have neighbours across the border: the context changes the border decisions
    alone = tmp_path / "alone.laz"
    assert invoke("filter", "-q", tiles[2], "-o", alone, *paper).exit_code == 0
    with_ctx = read_raw(tmp_path / "cat" / tiles[2].name)
    assert not np.array_equal(read_raw(alone).records, with_ctx.records)
    # every output keeps exactly its own input's points (no context point written into it)
    for t in tiles:
        out = read_raw(tmp_path / "cat" / t.name)
        a = read_raw(t)
        keys = {bytes(r) for r in a.records}
        assert all(bytes(r) in keys for r in out.records[: min(len(out.records), 2000)])


def test_resume_redoes_only_unfinished_files_and_gives_the_same_bytes(tmp_path):
    grid_tiles()
    out = tmp_path / "cat"
    assert invoke("ground", "-q", SHARED / GRID, "-o", out, "--hag").exit_code == 0
    first = {p.name: p.read_bytes() for p in out.glob("*.laz")}
    victim = sorted(first)[3]
    (out / victim).unlink()
    res = invoke("ground", "-q", SHARED / GRID, "-o", out, "--hag", "--resume", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert [Path(f["output"]).name for f in report["files"]] == [victim] and len(report["skipped"]) == 5
    assert {p.name: p.read_bytes() for p in out.glob("*.laz")} == first
    # other options: every file is redone; without --resume or --force an existing output is refused
    res = invoke("ground", "-q", SHARED / GRID, "-o", out, "--resume", "--report", tmp_path / "r2.json")
    assert res.exit_code == 0 and len(json.loads((tmp_path / "r2.json").read_text())["files"]) == 6
    res = invoke("ground", "-q", SHARED / GRID, "-o", out)
    assert res.exit_code == 2 and "exists" in res.stderr


def test_resume_after_sigkill_halfway_through_twenty_files(tmp_path):
    """20 files (the six grid tiles and shifted copies); SIGKILL while the catalog runs; --resume redoes
    only the files the manifest does not hold, and the outputs equal an undisturbed run's."""
    src = tmp_path / "src"
    src.mkdir()
    tiles = grid_tiles()
    for k in range(20):
        las = laspy.read(tiles[k % 6])
        las.X = las.X + (k // 6) * 20_000  # 200 m (scale 0.01) east per copy set: a 4 x 6 grid of tiles
        las.write(src / f"t{k:02d}.laz")
    reference = tmp_path / "ref"
    assert invoke("filter", "-q", src, "-o", reference).exit_code == 0
    out = tmp_path / "cat"
    proc = subprocess.Popen([sys.executable, "-m", "fgcloud", "filter", "-q", str(src), "-o", str(out)], cwd=REPO,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(out.glob("*.laz"))) < 8 and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(json.loads((out / ".fgcloud-manifest.json").read_text())["files"])
    assert 0 < done < 20, f"the kill came at {done} of 20 files"
    res = invoke("filter", "-q", src, "-o", out, "--resume", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert len(report["files"]) == 20 - done and len(report["skipped"]) == done
    for p in reference.glob("*.laz"):
        assert (out / p.name).read_bytes() == p.read_bytes(), p.name
    assert not [p for p in out.iterdir() if p.name.startswith(".fgcloud-") and p.suffix == ".part"]


def test_merge_and_refusals(tmp_path):
    tiles = grid_tiles()
    merged = tmp_path / "m.laz"
    res = invoke("sample", "-q", *tiles[:2], "-o", merged, "--catalog", "merge", "--method", "random", "--ratio", "1")
    assert res.exit_code == 0, res.output
    a, b, m = (read_raw(p) for p in (tiles[0], tiles[1], merged))
    assert len(m.records) == len(a.records) + len(b.records)
    assert (m.records[: len(a.records)] == a.records).all()
    # feet next to metres: refused with one line naming both files
    res = invoke("filter", "-q", tiles[0], shared("als/pdal/autzen_class.las"), "-o", tmp_path / "x")
    assert res.exit_code == 2 and "autzen_class.las" in res.stderr and tiles[0].name in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    # two inputs of one name into one folder
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(tiles[0], other / tiles[0].name)
    res = invoke("filter", "-q", tiles[0], other / tiles[0].name, "-o", tmp_path / "y")
    assert res.exit_code == 2 and "would both be written" in res.stderr
    assert not (tmp_path / "y" / tiles[0].name).exists()
    res = invoke("filter", "-q", tmp_path / "nothing-*.laz", "-o", tmp_path / "z")
    assert res.exit_code == 2 and "no file matches" in res.stderr
    os.makedirs(tmp_path / "empty")
    res = invoke("filter", "-q", tmp_path / "empty", "-o", tmp_path / "z")
    assert res.exit_code == 2 and "no .las, .laz or .ply" in res.stderr


def test_neighbour_lists_equal_comparing_every_pair():
    # a 30 x 30 grid of 1 km tiles with gaps and overlaps, plus long thin strips (flight-line files)
    from fgcloud.runner.catalog import Entry, neighbour_lists

    rng = np.random.default_rng(3)
    entries = []
    for k in range(900):
        x0, y0 = (k % 30) * 1000 + rng.uniform(-20, 20), (k // 30) * 1000 + rng.uniform(-20, 20)
        entries.append(Entry(f"t{k}", (x0, y0), (x0 + 1000 + rng.uniform(-30, 30), y0 + 1000), 10, (1.0, 1.0)))
    for k in range(20):
        y0 = rng.uniform(0, 30_000)
        entries.append(Entry(f"s{k}", (0.0, y0), (30_000.0, y0 + 50), 10, (1.0, 1.0)))
    for width in (0.0, 15.0, 40.0, 2500.0):
        brute = [[j for j, o in enumerate(entries) if j != i and width > 0 and e.gap(o) <= width]
                 for i, e in enumerate(entries)]
        assert neighbour_lists(entries, width) == brute


def test_resume_never_replaces_a_file_the_folder_did_not_get_from_fgcloud(tmp_path):
    """--resume redoes this folder's own unfinished outputs; an existing file it did not write is refused."""
    out = tmp_path / "cat"
    out.mkdir()
    tiles = grid_tiles()
    precious = out / tiles[0].name
    precious.write_bytes(b"precious")
    res = invoke("ground", "-q", f"{SHARED / GRID}/*.laz", "-o", out, "--resume")
    assert res.exit_code != 0 and tiles[0].name in res.output and "--force" in res.output
    assert precious.read_bytes() == b"precious"
    assert not (out / tiles[1].name).exists() and not (out / ".fgcloud-manifest.json").exists()
    # a file the folder's last run set out to write (pending in its manifest) is its own: --resume replaces it
    precious.unlink()
    assert invoke("ground", "-q", f"{SHARED / GRID}/*.laz", "-o", out).exit_code == 0
    manifest = json.loads((out / ".fgcloud-manifest.json").read_text())
    assert manifest["pending"] == [] and len(manifest["files"]) == len(tiles)


def test_a_one_file_run_into_a_catalog_folder_keeps_the_other_records(tmp_path):
    out = tmp_path / "cat"
    tiles = grid_tiles()
    assert invoke("ground", "-q", f"{SHARED / GRID}/*.laz", "-o", out).exit_code == 0
    one = tmp_path / "extra.laz"
    shutil.copy(tiles[0], one)
    assert invoke("ground", "-q", one, "-o", f"{out}/").exit_code == 0
    manifest = json.loads((out / ".fgcloud-manifest.json").read_text())
    assert set(manifest["files"]) == {t.name for t in tiles} | {"extra.laz"}
    res = invoke("ground", f"{SHARED / GRID}/*.laz", "-o", out, "--resume", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    assert len(json.loads((tmp_path / "r.json").read_text())["skipped"]) == len(tiles)  # nothing redone


def test_resume_redoes_an_input_rewritten_with_its_size_and_mtime_kept(tmp_path):
    """The reviewer's case (issue 32, change detection): a tile rewritten in place (z - 50 m, every class 1), its
    size the same and its mtime put back with ``touch -r``: --resume skipped it and kept the stale output."""
    src = tmp_path / "in"
    src.mkdir()
    for t in grid_tiles()[:3]:
        las = laspy.read(t)
        las.write(src / (t.stem + ".las"))
    out = tmp_path / "out"
    assert invoke("filter", "-q", src, "-o", out).exit_code == 0
    victim = sorted(src.glob("*.las"))[1]
    before = os.stat(victim)
    las = laspy.read(victim)
    las.z = las.z - 50
    las.classification = np.ones(len(las.points), np.uint8)
    las.write(victim)
    os.utime(victim, ns=(before.st_atime_ns, before.st_mtime_ns))
    after = os.stat(victim)
    assert (after.st_size, after.st_mtime_ns) == (before.st_size, before.st_mtime_ns)
    res = invoke("filter", "-q", src, "-o", out, "--resume", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert [Path(f["output"]).name for f in report["files"]] == [victim.name]
    assert (np.asarray(laspy.read(out / victim.name).classification) != 0).any()


def test_a_catalog_that_fails_before_its_first_file_leaves_no_folder_or_manifest(tmp_path):
    """A corrupt file among good ones fails in the strips, before any file job: the new output folder held a
    manifest of 'pending' entries only (reviewer finding)."""
    src = tmp_path / "mix"
    src.mkdir()
    tiles = grid_tiles()[:2]
    for t in tiles:
        shutil.copy(t, src / t.name)
    data = bytearray(tiles[0].read_bytes())
    data[len(data) // 2:] = bytes(len(data) - len(data) // 2)  # the second half of its chunks zeroed
    (src / "zz_corrupt.laz").write_bytes(data)
    res = invoke("filter", "-q", src, "-o", tmp_path / "new" / "out")
    assert res.exit_code == 2, res.output
    assert not (tmp_path / "new").exists()
