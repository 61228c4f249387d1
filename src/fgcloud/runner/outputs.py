"""``Run``: what every command that writes files shares, in one place.

Before any work: every output (points, rejected points, the JSON report) is checked against the
inputs and the others by :func:`~fgcloud.io.writer.check_outputs`, the check every path a command
writes goes through (never an input, never a symbolic link, never two outputs on one file, an
existing file only with ``--force``, a writable folder, the suffix of its kind). During the run: a private, locked work folder for spill files
(stale ones of killed runs are taken back first), and an :class:`~fgcloud.io.writer.OutputSet`
collecting the outputs on temporary files. At the end: the report is written into the same
output set and everything is committed together; on any failure or signal nothing is committed,
and the work folder and temporary files are removed.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from fgcloud.errors import OptionError
from fgcloud.io.reader import PointCloud
from fgcloud.io.writer import OutputSet, Target, check_outputs
from fgcloud.runner.report import strict_json
from fgcloud.workdir import WorkFolder


class Run:
    """One command's run over ``clouds``; use as a context manager.

    Parameters
    ----------
    clouds : the opened inputs.
    targets : every point output the run will write (files or ``-``).
    report : where the JSON report goes (None: no report).
    force : replace existing outputs.
    tmp_dir : where the work folder goes (None: the system temp folder).
    """

    def __init__(self, clouds: Sequence[PointCloud], targets: Sequence[str], *, report: str | os.PathLike | None = None,
                 force: bool = False, tmp_dir: str | None = None) -> None:
        self.clouds = list(clouds)
        self.targets = [str(t) for t in targets]
        self.report_path = str(report) if report is not None else None
        self.force = force
        self.tmp_dir = tmp_dir
        self.report: dict | None = None
        self.outputs = OutputSet(force)
        self.workdir: Path | None = None
        self._folder = WorkFolder(tmp_dir)
        self.check()

    def check(self) -> None:
        """Refuse outputs that would destroy an input, clash with each other, or exist."""
        targets = [Target(t) for t in self.targets]
        if self.report_path is not None:
            if self.report_path == "-":
                raise OptionError("--report -: the report is a file; stdout carries the points")
            targets.append(Target(self.report_path, "--report", "report"))
        check_outputs(targets, self.clouds, self.force)
        if self.tmp_dir is not None and not Path(self.tmp_dir).is_dir():
            raise OptionError(f"--tmp-dir {self.tmp_dir}: no such folder")

    def __enter__(self) -> Run:
        try:
            self.workdir = self._folder.__enter__()
            self.outputs.__enter__()
        except BaseException:  # a stop signal between the two: no __exit__ would remove the folder
            self._folder.__exit__()
            raise
        return self

    def finish(self, report: dict) -> None:
        """Give the report to write (with the outputs, at the end of the ``with`` block)."""
        self.report = report

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None and self.report_path is not None:
                try:
                    self.outputs.add_text(self.report_path, strict_json(self.report or {}))
                except BaseException as failure:  # nothing may be committed without its report
                    self.outputs.__exit__(type(failure), failure, failure.__traceback__)
                    raise
            self.outputs.__exit__(exc_type, exc, tb)
        finally:
            self._folder.__exit__()
