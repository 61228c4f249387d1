"""Run many fgcloud command lines in one process and record what each did.

    python -m tests.fuzz.driver RUNS.json RESULTS.json [--start K]

(run from the repository root). ``RUNS.json`` is ``{"runs": [...]}`` where each run has ``index``,
``argv`` (the arguments after ``fgcloud``), ``dir`` (a scratch folder of its own; the run's
``out/`` and ``tmp/`` are made in it), ``out`` (the ``-o`` target or null) and ``cmd``.

``fgcloud.cli.main`` is imported once; each run calls ``main()`` with ``sys.argv`` patched and
records: the exit code (``SystemExit``; any other exception escaping ``main()`` is recorded as a
traceback), what went to ``sys.stderr`` and ``sys.stdout`` (redirected to memory, ``.buffer``
included), the bytes written straight to file descriptors 1 and 2 (Rust panics and C libraries
bypass ``sys.stderr``: both descriptors are ``dup2``-ed onto files during the run), what is left in
``out/`` and ``tmp/`` (``tempfile.tempdir`` and ``$TMPDIR`` point at ``tmp/`` during the run, so
``stats``' own temporary folder lands there too), the run's peak RSS (the kernel's high-water mark
is reset before each run through ``/proc/self/clear_refs``, so ``ru_maxrss`` is the run's own peak)
and, for a successful filter/sample, whether fgcloud can read its own output back.

The address space is capped (``RLIMIT_AS``, default 4 GiB, ``FGCLOUD_FUZZ_AS_GB``) so that a memory
bomb raises ``MemoryError`` instead of taking the machine down; torch/numba/LLVM need well under
1 GiB of address space for these commands. Results are appended to ``RESULTS.json.partial`` (JSON
lines) as each run ends, and ``RESULTS.json`` (a list) is written at the end; before a run starts,
its index is written to ``RESULTS.json.current``, so that a supervisor (``tests/fuzz/harness.py``)
can tell which run killed the process, record it, and restart with ``--start``.
"""

from __future__ import annotations

import gc
import io
import json
import os
import resource
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

MAX_TEXT = 20_000
DEFAULT_AS_GB = 4


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_kib() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _listing(folder: Path) -> list[str]:
    if not folder.exists():
        return []
    return sorted(str(p.relative_to(folder)) + ("/" if p.is_dir() else "") for p in folder.iterdir())


class Capture:
    """sys.stdout/sys.stderr into memory and file descriptors 1/2 into files, for a ``with`` block."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.stdout = ""
        self.stderr = ""
        self.fd1 = b""
        self.fd2 = b""

    def __enter__(self) -> Capture:
        sys.stdout.flush()
        sys.stderr.flush()
        self._files = [open(self.folder / "fd1", "wb"), open(self.folder / "fd2", "wb")]
        self._saved = [os.dup(1), os.dup(2)]
        os.dup2(self._files[0].fileno(), 1)
        os.dup2(self._files[1].fileno(), 2)
        self._buffer = io.BytesIO()
        self._out = io.TextIOWrapper(self._buffer, encoding="utf-8", write_through=True)
        self._err = io.StringIO()
        self._old = sys.stdout, sys.stderr
        sys.stdout, sys.stderr = self._out, self._err
        return self

    def __exit__(self, *exc) -> None:
        try:
            self._out.flush()
        except Exception:  # noqa: BLE001 - a closed or broken stream is recorded as empty
            pass
        sys.stdout, sys.stderr = self._old
        os.dup2(self._saved[0], 1)
        os.dup2(self._saved[1], 2)
        for fd in self._saved:
            os.close(fd)
        for f in self._files:
            f.close()
        self.stdout = self._buffer.getvalue()[:MAX_TEXT].decode("utf-8", "replace")
        self.stderr = self._err.getvalue()[:MAX_TEXT]
        self.fd1 = (self.folder / "fd1").read_bytes()
        self.fd2 = (self.folder / "fd2").read_bytes()


def _exit_code(code) -> int:
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    return 1  # sys.exit("message"): Python prints it and exits 1


def run_one(cli, run: dict) -> dict:
    folder = Path(run["dir"])
    shutil.rmtree(folder, ignore_errors=True)
    out_dir, tmp = folder / "out", folder / "tmp"
    out_dir.mkdir(parents=True)
    tmp.mkdir()
    saved_tempdir, saved_env = tempfile.tempdir, os.environ.get("TMPDIR")
    tempfile.tempdir = str(tmp)
    os.environ["TMPDIR"] = str(tmp)
    from fgcloud import signals

    signals.received = None
    saved_argv = sys.argv
    sys.argv = ["fgcloud", *run["argv"]]
    exc_text = None
    code = None
    gc.collect()
    reset = _reset_peak()
    t0 = time.perf_counter()
    cap = Capture(folder)
    try:
        with cap, warnings.catch_warnings():  # a fresh warning registry, as in a new process
            try:
                cli.main()
                code = 0
                exc_text = "main() returned instead of calling sys.exit"
            except SystemExit as exc:
                code = _exit_code(exc.code)
            except BaseException:  # noqa: BLE001 - exactly what the fuzz test looks for
                exc_text = traceback.format_exc()[-MAX_TEXT:]
    finally:
        wall = time.perf_counter() - t0
        peak = _peak_kib()
        sys.argv = saved_argv
        tempfile.tempdir = saved_tempdir
        if saved_env is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = saved_env
    out = Path(run["out"]) if run.get("out") else None
    result = {
        "index": run["index"],
        "exit": code,
        "exception": exc_text,
        "stdout": cap.stdout,
        "stderr": cap.stderr,
        "fd1": cap.fd1[:MAX_TEXT].decode("utf-8", "replace"),
        "fd2": cap.fd2[:MAX_TEXT].decode("utf-8", "replace"),
        "out_exists": bool(out and out.exists()),
        "out_dir": [n for n in _listing(out_dir) if not out or n != out.name],
        "tmp": _listing(tmp),
        "peak_rss_kib": peak,
        "peak_is_per_run": reset,
        "wall_s": round(wall, 4),
    }
    if code == 0 and out is not None and out.exists():
        result["readback"] = _read_back(out, folder)
    shutil.rmtree(folder, ignore_errors=True)
    return result


def _read_back(path: Path, folder: Path) -> dict:
    """Whether fgcloud opens its own output and reads every point it declares."""
    from fgcloud.io import open_cloud

    with Capture(folder):
        try:
            cloud = open_cloud(path)
            try:
                n = sum(len(c) for c in cloud.chunks())
            finally:
                cloud.close()
            return {"ok": True, "points": n}
        except BaseException as exc:  # noqa: BLE001
            line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            return {"ok": False, "error": f"{type(exc).__name__}: {line}"}


def main(argv: list[str]) -> int:
    args = [a for a in argv if not a.startswith("--start")]
    start = 0
    for i, a in enumerate(argv):
        if a == "--start":
            start = int(argv[i + 1])
            args.remove(argv[i + 1])
        elif a.startswith("--start="):
            start = int(a.split("=", 1)[1])
    if len(args) != 2:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 64
    runs_path, results_path = Path(args[0]), Path(args[1])
    spec = json.loads(runs_path.read_text())
    limit = int(float(os.environ.get("FGCLOUD_FUZZ_AS_GB", spec.get("as_limit_gb", DEFAULT_AS_GB))) * (1 << 30))
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    resource.setrlimit(resource.RLIMIT_CORE, (0, resource.getrlimit(resource.RLIMIT_CORE)[1]))
    import fgcloud.cli.main as cli

    partial = results_path.with_name(results_path.name + ".partial")
    current = results_path.with_name(results_path.name + ".current")
    runs = spec["runs"]
    so_far = 0
    with open(partial, "a", encoding="utf-8") as sink:
        for run in runs[start:]:
            current.write_text(str(run["index"]))
            result = run_one(cli, run)
            so_far = max(so_far, result["peak_rss_kib"])
            result["peak_so_far_kib"] = so_far  # this driver process's peak over its runs until now
            sink.write(json.dumps(result) + "\n")
            sink.flush()
    current.write_text("done")
    results = [json.loads(line) for line in partial.read_text(encoding="utf-8").splitlines() if line.strip()]
    results_path.write_text(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
