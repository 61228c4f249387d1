"""Progress bars and messages on stderr (stdout is for data)."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

err = Console(stderr=True, highlight=False)


def say(message: str) -> None:
    """One unwrapped line on stderr (errors and summaries must stay one line for logs and grep)."""
    sys.stderr.write(message.rstrip("\n") + "\n")
    sys.stderr.flush()

STAGE_LABELS = {"read": "read", "tile": "tile", "filter": "filter", "sample": "sample", "write": "write",
                "prepare": "prepare", "network": "network"}


@contextlib.contextmanager
def stage_progress(total_points: int, quiet: bool = False) -> Iterator:
    """Yield a ``progress(stage, n_points)`` callback drawing one bar per stage on stderr."""
    if quiet or not err.is_terminal:
        yield None
        return
    bars = Progress(
        TextColumn("{task.description:>8}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("points"),
        TimeElapsedColumn(),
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
