"""Progress bars and messages on stderr (stdout is for data)."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from fgcloud.cli.lines import short_line

err = Console(stderr=True, highlight=False)


#: control characters a message may carry from a file name or a file's bytes: escaped, so a line stays one line
_CONTROL = {c: f"\\x{c:02x}" for c in range(32)} | {ord("\n"): "\\n", ord("\r"): "\\r", ord("\t"): "\\t", 127: "\\x7f"}


def say(message: str) -> None:
    """One unwrapped line on stderr (errors and summaries must stay one line for logs and grep); a newline or
    terminal escape inside it (a file named ``a\\nb``) is written escaped."""
    sys.stderr.write(message.rstrip("\n").translate(_CONTROL) + "\n")
    sys.stderr.flush()


STAGE_LABELS = {"read": "read", "tile": "tile", "filter": "filter", "sample": "sample", "write": "write",
                "prepare": "prepare", "network": "network"}


#: seconds between progress lines when stderr is not a terminal (a log file, a batch system)
LINE_EVERY_S = 30.0


@contextlib.contextmanager
def stage_progress(total_points: int, quiet: bool = False, every: float = LINE_EVERY_S) -> Iterator:
    """Yield a ``progress(stage, n_points)`` callback: one bar per stage with its ETA on a terminal,
    else a line at most every ``every`` seconds (``fgcloud: network 1,200,000/5,000,000 points (24%),
    1 min, ETA 3 min``)."""
    if quiet:
        yield None
        return
    if not err.is_terminal:
        yield _lines(total_points, every)
        return
    bars = Progress(
        TextColumn("{task.description:>8}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("points"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=False,
    )
    tasks: dict[str, int] = {}
    with bars:
        def progress(stage: str, n: int) -> None:
            if stage not in tasks:
                tasks[stage] = bars.add_task(STAGE_LABELS.get(stage, stage), total=total_points)
            bars.advance(tasks[stage], n)

        yield progress


def _lines(total: int, every: float):
    import time

    start = last = time.monotonic()
    done: dict[str, int] = {}
    since: dict[str, float] = {}

    def minutes(s: float) -> str:
        return f"{s / 60:.0f} min" if s >= 90 else f"{s:.0f} s"

    def progress(stage: str, n: int) -> None:
        nonlocal last
        now = time.monotonic()
        since.setdefault(stage, now)
        done[stage] = done.get(stage, 0) + n
        if now - last < every or not total:
            return
        last = now
        d = done[stage]
        rate = d / max(now - since[stage], 1e-9)
        eta = (total - d) / rate if rate > 0 else float("inf")
        say(f"fgcloud: {STAGE_LABELS.get(stage, stage)} {d:,}/{total:,} points ({100 * d / total:.0f}%), "
            f"{minutes(now - start)}, ETA {minutes(eta) if eta != float('inf') else '?'}")

    return progress


def warn(clouds, command: str, report=None, whole: str | None = None) -> None:
    """Print each input's warnings on stderr, one line each: ``fgcloud CMD: warning: FILE: ...``, at most
    LINE_WIDTH characters; the whole text is in ``report`` (the run's --report) or where ``whole`` says."""
    for cloud in clouds:
        for line in cloud.warnings:
            say(short_line(f"fgcloud {command}: warning: ", line, report, whole=whole))
