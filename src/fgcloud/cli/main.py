"""The command line's old home, kept so that ``fgcloud.cli.main:main`` and ``from fgcloud.cli.main import app``
go on working: the app and ``main()`` are in cli/app.py, each command in a module of its own."""

from __future__ import annotations

import typer

from fgcloud.cli import app as _app
from fgcloud.cli.app import _quiet_libraries, app  # noqa: F401 (re-exported)
from fgcloud.cli.run import stage_params


def main() -> None:
    """Console entry point: cli/app.py's ``main()`` over this module's ``app`` (a test may swap it)."""
    _app.main(app)


def _stage_params(name: str, args: list[str]) -> dict:
    """``fgcloud run``'s parse of one stage's arguments (cli/run.py ``stage_params``) against the app's commands."""
    return stage_params(name, args, typer.main.get_command(app).commands)
