"""Where an error becomes a one-line message and an exit code: ``cli_errors`` around every command's body.

An FgcloudError or an OSError is one line on stderr and exit code 2 (or the error's own code); anything
raised while a stop signal is being handled is the interruption, which ``main()`` (cli/app.py) reports.
"""

from __future__ import annotations

import contextlib
import functools
import signal
from collections.abc import Callable, Iterator

import typer

from fgcloud.cli.lines import os_error_line
from fgcloud.cli.progress import say
from fgcloud.errors import FgcloudError
from fgcloud.signals import Interrupted, stop_signal


class StdoutClosed(BaseException):
    """The reader of stdout went away (``| head``). Typer would exit 1; main() exits 141 quietly."""


#: the options that name a file a command writes
_OUTPUT_OPTIONS = ("output", "report", "preview", "plot", "rejected")


def _targets(kwargs: dict) -> tuple[str, ...]:
    """The files a command was asked to write (its -o, --report, ...), for error messages."""
    found = [str(kwargs[k]) for k in _OUTPUT_OPTIONS if kwargs.get(k) is not None]
    ctx = kwargs.get("ctx")
    args = list(getattr(ctx, "args", []) or [])  # fgcloud run parses its stages' arguments itself
    for i, a in enumerate(args):
        key, _, inline = a.partition("=")
        if key in ("-o", "--output", "--report", "--rejected"):
            value = inline or (args[i + 1] if i + 1 < len(args) else None)
            if value:
                found.append(value)
    return tuple(found)


def cli_errors(fn):
    """Turn an FgcloudError or an OSError into a one-line message on stderr and exit code 2.

    Anything raised while a stop signal is being handled is the interruption, whatever native
    code made of it (numba: SystemError, lazrs: LazrsError): exit 128 + signal, one line.
    """
    command = fn.__name__.removesuffix("_cmd")

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_line_errors(command, lambda: _targets(kwargs)):
            return fn(*args, **kwargs)

    return wrapper


@contextlib.contextmanager
def one_line_errors(command: str, targets: Callable[[], tuple[str, ...]] = tuple) -> Iterator[None]:
    """``cli_errors`` as a context manager, for work done outside a command's body (``fgcloud run`` parses
    its own options before its body runs). ``targets()``: the files the command writes, for OSError lines."""
    try:
        yield
    except KeyboardInterrupt:
        # Typer would turn it into a silent exit 130; main() prints the one line
        raise Interrupted(signal.SIGINT) from None
    except Interrupted:
        raise
    except FgcloudError as exc:
        if stop_signal() is not None:
            raise Interrupted(stop_signal()) from None
        say(f"fgcloud {command}: error: {exc}")
        raise typer.Exit(exc.exit_code) from None
    except OSError as exc:
        if stop_signal() is not None:
            raise Interrupted(stop_signal()) from None
        if isinstance(exc, BrokenPipeError):
            raise StdoutClosed from None
        say(f"fgcloud {command}: error: {os_error_line(exc, targets())}")
        raise typer.Exit(2) from None
    except Exception:
        if stop_signal() is not None:
            raise Interrupted(stop_signal()) from None
        raise
