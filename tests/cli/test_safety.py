"""Hostile files, signals and a hostile environment: one line, the right exit code, nothing left behind.

These run ``fgcloud`` as a real process (``python -m fgcloud``) where signals, resource limits or
``main()``'s own handling matter, and in-process (CliRunner) otherwise.
"""

from __future__ import annotations

import os
import pickle
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import FIXTURES, REPO, SAMPLE, mutated_checkpoint, shared

runner = CliRunner()
SHIPPED = REPO / "src" / "fgcloud" / "weights" / "fgnet-v0-ign.pt"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def fgcloud(*args, preexec=None, stdout=subprocess.PIPE, timeout=300, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fgcloud", *map(str, args)], stdout=stdout,
                          stderr=subprocess.PIPE, text=True, timeout=timeout, preexec_fn=preexec, cwd=REPO, **kw)


def leftovers(*folders: Path) -> list[str]:
    found = []
    for folder in folders:
        found += [p.name for p in folder.iterdir() if p.name.startswith((".fgcloud-", "fgcloud-"))]
    return found


# -- code execution through a weights file ---------------------------------------------------------------
class _Exploit:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture
def evil_weights(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    import torch

    torch.save({"format": "fgcloud-fgnet-1", "model": {}, "config": {}, "class_map": {}, "x": _Exploit(marker)}, path)
    with open(path.with_suffix(".pkl"), "wb") as f:  # a plain pickle, not a torch zip
        pickle.dump(_Exploit(marker), f)
    return path, path.with_suffix(".pkl"), marker


def test_malicious_weights_run_nothing(tmp_path, evil_weights):
    evil, plain, marker = evil_weights
    cfg = tmp_path / "train.toml"
    out = tmp_path / "run"
    cfg.write_text(f'[data]\ntrain = ["{FIXTURES / "warsaw_small.las"}"]\n[train]\nepochs = 1\nsteps_per_epoch = 1\n'
                   f'out_dir = "{out}"\n')
    out.mkdir()
    (out / "last.pt").write_bytes(evil.read_bytes())
    for weights in (evil, plain):
        for args in (["segment", FIXTURES / "warsaw_small.las", "-o", tmp_path / "o.las", "--weights", weights],
                     ["evaluate", FIXTURES / "warsaw_small.las", "--weights", weights],
                     ["train", "--config", cfg, "--init", weights, "--force"]):
            res = invoke(*args)
            assert res.exit_code == 2, (args, res.output)
            assert len(lines(res.stderr)) == 1 and "refused" in res.stderr, res.stderr
            assert not marker.exists(), "the pickle ran code"
    res = invoke("train", "--config", cfg, "--resume")
    assert res.exit_code == 2 and "refused" in res.stderr and not marker.exists()
    assert not (tmp_path / "o.las").exists()


# -- memory and spill bombs ------------------------------------------------------------------------------
def _cap_memory():
    resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))


def test_ply_face_bomb_is_refused_without_allocating(tmp_path):
    bomb = tmp_path / "bomb.ply"
    bomb.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 1000000000\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n3 0 0 0\n")
    assert bomb.stat().st_size < 300
    res = fgcloud("stats", "--json", bomb, preexec=_cap_memory)  # the cap, not a clock: allocating would fail
    assert res.returncode == 2 and "1,000,000,000 face" in res.stderr
    assert lines(res.stderr)[0].startswith("fgcloud stats: error: ")


def test_tiny_tiles_with_a_large_halo_are_refused_before_spilling(tmp_path, tiny_weights):
    src = shared("als/ign/tiles_770500_6277500/test_data_77060_627755_LA93_IGN69.laz")
    res = invoke("segment", "-q", src, "-o", tmp_path / "o.laz", "--weights", tiny_weights, "--tile-points", "10",
                 "--tmp-dir", tmp_path)
    # refused from the plan's count ("would copy N halo points"), so nothing of that size was written
    assert res.exit_code == 2 and "the limit is 4 times" in res.stderr and len(lines(res.stderr)) == 1
    import re

    assert re.search(r"would copy [\d,]{11,} halo points", res.stderr), res.stderr  # 10^8 or more
    res = invoke("filter", "-q", shared("io/lone-star.copc.laz"), "-o", tmp_path / "f.laz", "--tile-points", "2000",
                 "--radius", "10", "--tmp-dir", tmp_path)
    assert res.exit_code == 2 and "--tile-points" in res.stderr
    assert leftovers(tmp_path) == [] and not (tmp_path / "o.laz").exists()


# -- the environment: disk full, read-only folders --------------------------------------------------------
def _file_size_limit():
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))


def test_disk_full_is_one_line_and_leaves_nothing(tmp_path):
    big = SAMPLE  # 60,653 points: the LAS output and the spill outgrow 300 kB
    res = fgcloud("filter", "-q", big, "-o", tmp_path / "o.las", "--tmp-dir", tmp_path, preexec=_file_size_limit)
    assert res.returncode == 2, res.stderr
    assert len(lines(res.stderr)) == 1 and "File too large (EFBIG)" in res.stderr, res.stderr
    assert str(tmp_path) in res.stderr  # names the file it could not write
    assert leftovers(tmp_path) == [] and not (tmp_path / "o.las").exists()


def test_stdout_on_a_full_device(tmp_path):
    with open("/dev/full", "wb") as full:
        res = fgcloud("sample", "-q", SAMPLE, "-o", "-", "--ratio", "0.5", "--tmp-dir", tmp_path, stdout=full)
    assert res.returncode == 2 and len(lines(res.stderr)) == 1
    assert "<stdout>" in res.stderr and "ENOSPC" in res.stderr
    assert leftovers(tmp_path) == []


def test_unwritable_folder_is_refused_up_front(tmp_path):
    res = invoke("filter", "-q", SAMPLE, "-o", "/proc/o.laz")
    assert res.exit_code == 2 and len(lines(res.stderr)) == 1 and "/proc" in res.stderr


def test_early_error_leaves_no_work_folder(tmp_path):
    res = invoke("filter", "-q", shared("io/epsg_4326.las"), "-o", tmp_path / "o.las", "--tmp-dir", tmp_path)
    assert res.exit_code == 2 and "degrees" in res.stderr
    assert leftovers(tmp_path) == []


# -- signals ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def big_laz(tmp_path_factory) -> Path:
    """2e6 replicated points of the shipped sample: a run of several seconds."""
    from fgcloud.bench.replicate import replicate

    path = tmp_path_factory.mktemp("big") / "big.laz"
    replicate([SAMPLE], path, 2_000_000)
    return path


def _start(args, tmp: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "fgcloud", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)


def _wait_for(predicate, timeout=120.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def _names(folder: Path) -> list[str]:
    return [p.name for p in folder.rglob("*")] if folder.exists() else []


def _stop_when(proc: subprocess.Popen, predicate, timeout: float = 120.0) -> bool:
    """Freeze ``proc`` (SIGSTOP) at the first moment ``predicate()`` holds, checked while it is stopped: a signal
    sent next lands in exactly that state, whatever the machine's speed. False when the run ended first (then
    it is reaped here and its ``returncode`` set). The caller sends its signal, then SIGCONT."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        os.kill(proc.pid, signal.SIGSTOP)
        _, status = os.waitpid(proc.pid, os.WUNTRACED)
        if not os.WIFSTOPPED(status):  # it exited before the stop
            proc.returncode = os.waitstatus_to_exitcode(status)
            return False
        if predicate():
            return True
        os.kill(proc.pid, signal.SIGCONT)
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    pytest.fail(f"the run did not reach the state in {timeout:g} s")


def _signal_in(proc: subprocess.Popen, sig: int, predicate, what: str, seen) -> None:
    """Send ``sig`` while ``predicate()`` holds; FAIL (not skip) when the run never gets there: the test would
    otherwise pass having tested nothing. ``seen()`` says what the run had made, for that message."""
    if not _stop_when(proc, predicate):
        _, err = proc.communicate()
        pytest.fail(f"the run ended (exit {proc.returncode}) before {what}: nothing was tested; it had made "
                    f"{seen()}\n{err}")
    proc.send_signal(sig)
    os.kill(proc.pid, signal.SIGCONT)


#: filter's phases, by what its work folder (``work``) and output folder (``out``) hold: decoding the LAZ into the
#: record cache; spilling tiles; the detection's numba kernels (their result column exists); writing (part files
#: in the output folder, before the atomic rename)
PHASES = {
    "start": lambda work, out: bool(leftovers(work)),
    "decoding": lambda work, out: (any(n.startswith("records_") for n in _names(work))
                                   and not any(n.startswith("tile_") for n in _names(work))),
    "tiling": lambda work, out: (any(n.startswith("tile_") for n in _names(work))
                                 and not any(n.startswith("column_") for n in _names(work))),
    "kernel": lambda work, out: (any(n.startswith("column_") for n in _names(work))
                                 and not any(n.endswith(".part") for n in _names(out))),
    "writing": lambda work, out: (any(n.endswith(".part") for n in _names(out))
                                  and not (out / "o.laz").exists()),
}


@pytest.mark.parametrize("sig,code,phase", [(signal.SIGINT, 130, "start"), (signal.SIGINT, 130, "decoding"),
                                            (signal.SIGINT, 130, "tiling"), (signal.SIGINT, 130, "kernel"),
                                            (signal.SIGINT, 130, "writing"), (signal.SIGTERM, 143, "decoding"),
                                            (signal.SIGTERM, 143, "writing")])
def test_signal_stops_cleanly(tmp_path, big_laz, sig, code, phase):
    """Sent while starting, decoding (lazrs), tiling, in the numba kernel, or writing LAZ, each found by what
    the run has written (``PHASES``), with the run frozen while it is checked: one line, no output, no spill."""
    out = tmp_path / "out"
    out.mkdir()
    work = tmp_path / "work"
    work.mkdir()
    proc = _start(["filter", "-q", big_laz, "-o", out / "o.laz", "--rejected", out / "r.laz", "--tmp-dir", work,
                   "--report", out / "r.json"], work)
    _signal_in(proc, sig, lambda: PHASES[phase](work, out), f"its {phase} phase",
               lambda: {"work": sorted(_names(work)), "out": sorted(_names(out))})
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert lines(err) == [f"fgcloud: interrupted ({'Ctrl-C' if sig == signal.SIGINT else 'signal SIGTERM'}); "
                          "no output was written"], err
    assert list(out.iterdir()) == [] and leftovers(work) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_catalog_stops_on_a_signal_after_its_first_file(tmp_path, sig):
    """Each file's commit used to switch signals off for good: Ctrl-C after the first file was ignored
    and the catalog ran to the end. Now it stops after the file being committed, which is whole and in
    the manifest (so --resume goes on from it)."""
    import json

    tiles = shared("bench/bcts")
    total = len(list(tiles.glob("*.laz")))
    out = tmp_path / "out"
    proc = _start(["filter", "-q", tiles, "-o", out], tmp_path)
    _signal_in(proc, sig, lambda: 0 < len(list(out.glob("*.laz"))) < total, "its first file was committed",
               lambda: sorted(_names(out)))
    _, err = proc.communicate(timeout=120)
    written = sorted(p.name for p in out.glob("*.laz"))
    assert proc.returncode == 128 + sig, err
    assert 0 < len(written) < total, written
    said = f"{len(written)} files were written" if len(written) > 1 else "1 file was written"
    assert len(lines(err)) == 1 and said in err, err
    manifest = json.loads((out / ".fgcloud-manifest.json").read_text())
    assert sorted(Path(k).name for k in manifest["files"]) == written
    assert leftovers(out) == [".fgcloud-manifest.json"]  # no partial output beside the whole files


def test_a_signal_that_misses_its_window_fails_the_test(tmp_path):
    """The check above can fail: a run that ends before the state it waits for is a failure, not a skip."""
    proc = _start(["filter", "-q", FIXTURES / "warsaw_small.las", "-o", tmp_path / "o.las"], tmp_path)
    with pytest.raises(pytest.fail.Exception, match="before its never-reached phase: nothing was tested"):
        _signal_in(proc, signal.SIGINT, lambda: False, "its never-reached phase", lambda: sorted(_names(tmp_path)))
    assert proc.returncode == 0 and (tmp_path / "o.las").exists()


def test_a_ctrl_c_outside_the_command_body_still_gets_its_line(monkeypatch, capsys):
    """Typer turns a KeyboardInterrupt raised outside the command's body (here: as the command's context
    closes, as when Ctrl-C lands just after a catalog's last file) into a silent exit 130. CI caught the
    catalog test above getting exit 130 and an empty stderr."""
    from fgcloud import signals
    from fgcloud.cli import main as cli

    toy = typer.Typer()

    @toy.command()
    def run(ctx: typer.Context) -> None:
        ctx.call_on_close(lambda: signals._handler(signal.SIGINT, None))  # the real handler, as the signal would

    monkeypatch.setattr(cli, "app", toy)
    monkeypatch.setattr(signals, "received", None)
    monkeypatch.setattr(signals, "files_committed", 0)
    monkeypatch.setattr(signals, "_finishing", False)  # an earlier in-process run's commit leaves it set
    monkeypatch.setattr(signals, "_depth", 0)
    monkeypatch.setattr(sys, "argv", ["fgcloud"])
    with pytest.raises(SystemExit) as stop:
        cli.main()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # main() ignores them once it is done
        signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL)
    assert stop.value.code == 130
    assert lines(capsys.readouterr().err) == ["fgcloud: interrupted (Ctrl-C); no output was written"]


def test_after_sigkill_the_next_run_reclaims_what_was_left(tmp_path, big_laz):
    out = tmp_path / "out"
    out.mkdir()
    work = tmp_path / "work"
    work.mkdir()
    proc = _start(["filter", "-q", big_laz, "-o", out / "o.laz", "--tmp-dir", work], work)
    _signal_in(proc, signal.SIGKILL, lambda: PHASES["writing"](work, out), "its writing phase",
               lambda: {"work": sorted(_names(work)), "out": sorted(_names(out))})
    proc.wait()
    assert leftovers(out) and leftovers(work), "SIGKILL left nothing: the test did not hit the write phase"
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])  # a run that is still going:
    try:
        from fgcloud.workdir import make_workdir

        alive, fd = make_workdir(work)  # ...its folder is locked by this test process
        res = invoke("filter", "-q", FIXTURES / "warsaw_small.las", "-o", out / "small.las", "--tmp-dir", work)
        assert res.exit_code == 0, res.output
        assert leftovers(out) == [] and leftovers(work) == [alive.name]
        os.close(fd)
    finally:
        live.kill()


def test_torch_compile_cache_goes_under_fgcloud_cache(monkeypatch, tmp_path):
    from fgcloud.cli import main as cli

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cli._quiet_libraries()
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "fgcloud" / "inductor")


# -- found by probing the fixes as an attacker would ----------------------------------------------------
def test_only_provably_own_leftovers_are_reclaimed(tmp_path):
    """A user folder named fgcloud-* (no fgcloud lock inside) and a user file .fgcloud-notes.part survive."""
    mine = tmp_path / "fgcloud-results"
    mine.mkdir()
    (mine / "report.txt").write_text("precious")
    os.utime(mine, (time.time() - 7200, time.time() - 7200))
    notes = tmp_path / ".fgcloud-notes.part"
    notes.write_text("mine too")
    res = invoke("sample", "-q", FIXTURES / "warsaw_small.las", "-o", tmp_path / "o.las", "--ratio", "0.5",
                 "--tmp-dir", tmp_path)
    assert res.exit_code == 0, res.output
    assert (mine / "report.txt").read_text() == "precious" and notes.read_text() == "mine too"


def test_huge_laz_chunk_size_is_refused(tmp_path):
    import struct

    data = bytearray((FIXTURES / "crop_duplicate.laz").read_bytes())
    header_size, n_vlrs = struct.unpack_from("<H", data, 94)[0], struct.unpack_from("<I", data, 100)[0]
    pos = header_size
    for _ in range(n_vlrs):
        length = struct.unpack_from("<H", data, pos + 20)[0]
        if data[pos + 2 : pos + 16] == b"laszip encoded":
            struct.pack_into("<I", data, pos + 54 + 12, 2**31)
        pos += 54 + length
    bad = tmp_path / "chunk.laz"
    bad.write_bytes(bytes(data))
    res = fgcloud("stats", bad, preexec=_cap_memory)
    assert res.returncode == 2 and lines(res.stderr) == [lines(res.stderr)[0]] and "chunks of" in res.stderr


def test_ply_properties_that_differ_only_in_case_are_refused(tmp_path):
    ply = tmp_path / "x.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
                   "property float X\nend_header\n1 2 3 100\n4 5 6 200\n")
    res = invoke("sample", "-q", ply, "-o", tmp_path / "o.las", "--ratio", "1")
    assert res.exit_code == 2 and "differ only in case" in res.stderr and not (tmp_path / "o.las").exists()


def test_ply_with_more_properties_than_an_extra_bytes_vlr_holds(tmp_path):
    props = "".join(f"property float p{i}\n" for i in range(400))
    ply = tmp_path / "many.ply"
    ply.write_text(f"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
                   f"{props}end_header\n" + " ".join(["1"] * 403) + "\n")
    res = invoke("stats", ply)
    assert res.exit_code == 2 and len(lines(res.stderr)) == 1 and "at most 341" in res.stderr


def _with_extra_bytes(src: Path, dst: Path, described: list[tuple[str, str]], undescribed: int) -> None:
    """``src`` with an Extra Bytes VLR describing ``described`` (name, type) and ``undescribed`` more
    bytes per record that no struct describes (zeros)."""
    import struct

    import numpy as np

    from fgcloud.io.layout import RawVlr, new_extra_bytes_struct
    from tests.lasraw import read_raw

    r = read_raw(src)
    size = sum(np.dtype(t).itemsize for _, t in described) + undescribed
    records = np.concatenate([r.records, np.zeros((len(r.records), size), np.uint8)], axis=1)
    vlr = RawVlr.new("LASF_Spec", 4, "test", b"".join(new_extra_bytes_struct(n, t) for n, t in described))
    head = bytearray(r.header)
    body = b"".join(r.vlrs) + vlr.to_bytes()
    struct.pack_into("<II", head, 96, len(head) + len(body), len(r.vlrs) + 1)
    struct.pack_into("<H", head, 105, r.record_length + size)
    dst.write_bytes(bytes(head) + body + records.tobytes())


def test_added_names_never_collide(tmp_path):
    """Undescribed bytes get filler names no other dimension has; laspy's packed field names are taken."""
    import laspy

    from tests.lasraw import read_raw

    src = tmp_path / "in.las"
    _with_extra_bytes(FIXTURES / "warsaw_small.las", src, [("undescribed_0", "u1")], 3)
    res = invoke("filter", "-q", src, "-o", tmp_path / "o.las", "--density-dim", "dens")
    assert res.exit_code == 0, res.output
    names = list(read_raw(tmp_path / "o.las").extra_layout())
    assert len(names) == len(set(names)) and "dens" in names and "undescribed_0" in names
    assert len(laspy.read(tmp_path / "o.las").points) == len(read_raw(tmp_path / "o.las").records) > 2900
    for src, packed in ((FIXTURES / "warsaw_small.las", "bit_fields"), (FIXTURES / "warsaw_small.las",
                         "raw_classification"), (FIXTURES / "crop_duplicate.laz", "classification_flags")):
        res = invoke("filter", "-q", src, "-o", tmp_path / f"p{src.suffix}", "--density-dim", packed)
        assert res.exit_code == 2 and packed in res.stderr and len(lines(res.stderr)) == 1, res.output


def test_stdin_and_stdout_that_are_the_input_file_are_refused(tmp_path):
    src = tmp_path / "in.las"
    src.write_bytes((FIXTURES / "warsaw_small.las").read_bytes())
    before = src.read_bytes()
    with open(src, "rb") as stdin:
        res = fgcloud("filter", "-q", "-", "-o", src, "--force", stdin=stdin)
    assert res.returncode == 2 and "input" in res.stderr and src.read_bytes() == before
    with open(src, "ab") as stdout:
        res = fgcloud("sample", "-q", src, "-o", "-", "--ratio", "0.5", stdout=stdout)
    assert res.returncode == 2 and "standard output is an input" in res.stderr and src.read_bytes() == before


def test_devices_and_fifos_are_never_replaced(tmp_path):
    fifo = tmp_path / "fifo.las"
    os.mkfifo(fifo)
    res = invoke("sample", "-q", FIXTURES / "warsaw_small.las", "-o", fifo, "--ratio", "0.5", "--force")
    assert res.exit_code == 2 and "not a regular file" in res.stderr
    assert fifo.is_fifo()
    res = invoke("stats", fifo)
    assert res.exit_code == 2 and "not a regular file" in res.stderr


def test_stdin_that_is_not_a_point_cloud_is_refused_before_copying(tmp_path):
    from tests.io.test_stdin_header import feed

    rc, err, _, sent = feed(b"", 400 << 20, tmp_path)  # zeros: counted as they are written, not timed
    assert rc == 2 and "not a LAS, LAZ or PLY stream" in err, err
    assert sent < 64 << 20, f"{sent >> 20} MB of zeros were read before the refusal"
    assert not any(p.name.startswith("fgcloud") for p in tmp_path.iterdir())


def _checkpoint(tmp_path, name, mutate):
    return mutated_checkpoint(SHIPPED, tmp_path / name, mutate)


def test_weights_that_would_build_a_huge_model_or_misfit_are_one_line(tmp_path):
    cases = {
        "stages.pt": lambda s: s["config"].update(stages=200000),
        "kernel.pt": lambda s: s["config"].update(kernel_points=10**7),
        "codes.pt": lambda s: s["class_map"]["codes"].update({"2": 99}),
        "write.pt": lambda s: s["class_map"].update(write_codes=[2, 5, 6, 9, 10**6]),
    }
    for name, mutate in cases.items():
        path = _checkpoint(tmp_path, name, mutate)
        res = fgcloud("segment", "-q", FIXTURES / "warsaw_small.las", "-o", tmp_path / "o.las", "--weights", path,
                      preexec=_cap_memory)
        assert res.returncode == 2 and len(lines(res.stderr)) == 1, (name, res.stderr)
    cfg = tmp_path / "t.toml"
    cfg.write_text(f'[data]\ntrain = ["{FIXTURES / "warsaw_small.las"}"]\n[train]\nepochs = 1\nsteps_per_epoch = 1\n'
                   f'crop_points = 1024\nout_dir = "{tmp_path / "run"}"\n')
    res = invoke("train", "--config", cfg, "--init", SHIPPED)  # bottleneck_m differs
    assert res.exit_code == 2 and "do not fit this model" in res.stderr and len(lines(res.stderr)) == 1
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pt").write_bytes((SHIPPED).read_bytes())
    res = invoke("train", "--config", cfg, "--resume")
    assert res.exit_code == 2 and "not a training checkpoint" in res.stderr


def test_compressed_checkpoint_entries_are_refused(tmp_path):
    import zipfile

    src = SHIPPED
    bomb = tmp_path / "deflated.pt"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, zin.read(info.filename))
    res = invoke("evaluate", FIXTURES / "warsaw_small.las", "--weights", bomb)
    assert res.exit_code == 2 and "compressed entries" in res.stderr


def test_file_truncated_while_read_in_place_is_an_error(tmp_path):
    from fgcloud.errors import InputError
    from fgcloud.io import open_cloud
    from fgcloud.tiling.tiled import RecordStore

    src = tmp_path / "in.las"
    src.write_bytes((FIXTURES / "warsaw_small.las").read_bytes())
    cloud = open_cloud(src)
    store = RecordStore(cloud, None)
    with open(src, "r+b") as f:
        f.truncate(cloud.layout.offset_to_points + 100 * cloud.layout.record_length)
    with pytest.raises(InputError, match="changed while being read"):
        list(store.chunks(1000))


def test_ctrl_c_through_an_exec_leaves_no_kill_flag(monkeypatch):
    """A Ctrl-C that lands while a library runs ``exec`` of a string (scipy imports numpy's names that way: met by
    the random-moments test below, 4 runs in 30) sets CPython's "unhandled KeyboardInterrupt" flag even though
    fgcloud handles it; the run printed its line, then the interpreter killed itself with SIGINT (exit -2, which a
    shell reads as "killed", not 130). The one-line exit now clears the flag."""
    import ctypes

    from fgcloud.cli import app as cli_app

    try:
        flag = ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt")
    except (ValueError, AttributeError):
        pytest.skip("this Python does not export _Py_UnhandledKeyboardInterrupt (CPython 3.11 does)")
    monkeypatch.setattr(cli_app, "_done", lambda: None)  # leave this process's signal handlers alone
    try:
        with pytest.raises(KeyboardInterrupt):
            exec("raise KeyboardInterrupt")
        assert flag.value == 1  # what the interpreter would act on at exit
        with pytest.raises(SystemExit) as ended:
            cli_app._interrupted(signal.SIGINT, "Ctrl-C")
        cleared = flag.value == 0
    finally:
        exec("pass")  # this test process must not end by SIGINT either, whatever the outcome
    assert ended.value.code == 130 and cleared


@pytest.mark.slow
def test_signals_at_random_moments_never_crash(tmp_path):
    """Ctrl-C at 25 random moments of a filter run (decoding, the numba kernels, writing) or just after it."""
    import random

    src = shared("als/nl/ahn3_cropped_1.laz")
    rng = random.Random(7)
    interrupted = 0
    for _ in range(25):
        out, work = tmp_path / "o", tmp_path / "w"
        for d in (out, work):
            if d.exists():
                import shutil

                shutil.rmtree(d)
            d.mkdir()
        proc = _start(["filter", "-q", src, "-o", out / "f.laz", "--tmp-dir", work], work)
        assert _wait_for(lambda w=work, p=proc: leftovers(w) or p.poll() is not None)
        time.sleep(rng.uniform(0.2, 2.5))
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode in (0, 130), (proc.returncode, err)
        assert leftovers(out) == [] and leftovers(work) == []
        if proc.returncode == 130:
            interrupted += 1
            assert lines(err) == ["fgcloud: interrupted (Ctrl-C); no output was written"] and not (out / "f.laz").exists()
        else:
            assert (out / "f.laz").exists()
    assert interrupted, "every run ended before its Ctrl-C: no signal landed inside a run"
