"""Old spellings of options, kept hidden for one release: each is folded into the current option, with a
deprecation note on stderr (docs/cli.md, "Parallelism")."""

from __future__ import annotations

from fgcloud.cli.progress import say


def deprecated(command: str, old: str, instead: str) -> None:
    say(f"fgcloud {command}: warning: {old} is deprecated and goes in the next release: {instead}")


def network_threads(command: str, jobs: int, threads: int | None) -> int:
    """The network's CPU threads from ``--jobs`` (-1 and 0: torch's default), or from the old ``--threads``."""
    from fgcloud.limits import JOBS, Range, check_value

    if threads is not None:
        check_value("--threads", threads, Range(0, 1024))  # a refusal is the one line
        deprecated(command, "--threads", "use --jobs (-j)")
        return threads
    check_value("--jobs", jobs, JOBS)
    return max(jobs, 0)


def old_spellings(command: str, params: dict, said_by: str | None = None) -> dict:
    """``params`` with the hidden old spellings of options (kept for one release) folded into the current
    ones, each noted on stderr: ``filter -m`` (``--sigma``), ``segment --threads`` (``--jobs``) and
    ``segment --workers`` (tile preparation threads: one, the default, overlaps the network)."""
    said_by = said_by or command
    if command == "filter" and "sigma_m" in params:
        m = params.pop("sigma_m")
        if m is not None:
            deprecated(said_by, "-m", "use --sigma")
            params["sigma"] = m
    if command == "segment":
        params["threads"] = network_threads(said_by, params.get("jobs", 0), params.get("threads"))
        if params.get("workers") is None:
            params["workers"] = 1
        else:
            deprecated(said_by, "--workers", "one thread prepares the next tiles while the network runs")
    return params
