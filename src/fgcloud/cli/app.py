"""The ``fgcloud`` command line: the Typer app, its help layout, the command table and ``main()``.

Each command lives in a module of its own (cli/filter.py, cli/run.py, ...) and is a thin layer over a library
function; this module registers them in the order ``fgcloud --help`` lists them. Errors raised as FgcloudError
become a one-line message on stderr and exit code 2 (cli/errors.py); ``main()`` turns interruptions, a closed
stdout and usage errors into their exit codes. Data goes to stdout (``-o -``, ``stats --json``), everything
else to stderr.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from pathlib import Path
from typing import Annotated

import typer
import typer.core

from fgcloud import __version__
from fgcloud.cli import helpformat, run
from fgcloud.cli.benchmark import benchmark_cmd
from fgcloud.cli.convert import convert_cmd
from fgcloud.cli.errors import StdoutClosed, cli_errors
from fgcloud.cli.evaluate import evaluate_cmd
from fgcloud.cli.export import export_cmd
from fgcloud.cli.filter import filter_cmd
from fgcloud.cli.ground import ground_cmd
from fgcloud.cli.preview import preview_cmd
from fgcloud.cli.progress import say
from fgcloud.cli.raster import raster_cmd
from fgcloud.cli.sample import sample_cmd
from fgcloud.cli.segment import segment_cmd
from fgcloud.cli.stats import stats_cmd
from fgcloud.cli.train import train_cmd
from fgcloud.cli.translate import translate_cmd
from fgcloud.signals import Interrupted, install_signal_handlers, stop_signal


def _flag_type(self, ctx):
    """No type column for flags: typer 0.29 shows ``<bool>``, which reads as if ``--force`` took a value."""
    return None if self.is_flag else _option_type(self, ctx)


_option_type = typer.core.TyperOption.display_type_rich
typer.core.TyperOption.display_type_rich = _flag_type
# arguments are named for what they take (IN, FILE): no ``<list[str]>`` beside the name
typer.core.TyperArgument.display_type_rich = lambda self, ctx: None if self.metavar else self.display_type(ctx)


helpformat.install()

# Plain (click) help, not rich panels: rich's table gives the names, types and help three columns of
# whatever width is left and cuts them with an ellipsis (``--min-confiden…``) on an 80-column terminal;
# click's layout puts a long name on its own line and wraps the help under it, whole words only.
app = typer.Typer(
    name="fgcloud",
    help="FG-Net noise filtering, inverse-density sampling and segmentation for huge LiDAR files.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _version(value: bool) -> None:
    if value:
        import importlib.metadata as md

        def version(dist: str) -> str:
            try:
                return md.version(dist)
            except md.PackageNotFoundError:
                return "not installed"

        import torch

        cuda = f"CUDA visible ({torch.cuda.get_device_name(0)})" if torch.cuda.is_available() else "no CUDA device"
        typer.echo(f"fgcloud {__version__} (torch {torch.__version__}, numba {version('numba')}, laspy "
                   f"{version('laspy')}, lazrs {version('lazrs')}; {cuda})")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")] = False,
) -> None:
    """fgcloud: batch processing of LAS/LAZ/PLY point clouds."""


#: the commands in ``fgcloud --help``'s order, each with its line there, whole (click would cut its first
#: sentence to the width left), and how it is registered
COMMANDS = (
    ("stats", stats_cmd, "Count, bounds, CRS, density, classes of each file.", {}),
    ("convert", cli_errors(convert_cmd), "Benchmark datasets (SemanticKITTI, S3DIS and others) to LAS/LAZ.", {}),
    ("raster", raster_cmd, "A DTM, DSM, CHM, density or class GeoTIFF.", {}),
    ("translate", translate_cmd, "Convert formats, select points, reproject.", {}),
    ("filter", filter_cmd, "Classify or remove noise (low points, birds, clusters).", {}),
    ("sample", sample_cmd, "Down-sample: inverse density, random, voxel, FPS.", {}),
    ("ground", ground_cmd, "Ground points (SMRF) and height above ground.", {}),
    ("run", run.run_cmd, "Chain stages in one pass (one decode, one write).", run.SETTINGS),
    ("benchmark", benchmark_cmd, "Time each stage, and the whole command.", {}),
    ("segment", segment_cmd, "Semantic segmentation with FG-Net.", {}),
    ("preview", preview_cmd, "A top-down PNG of a file or a catalog.", {}),
    ("train", train_cmd, "Train FG-Net on labelled files.", {}),
    ("export", export_cmd, "Export the network to ONNX or TorchScript.", {}),
    ("evaluate", evaluate_cmd, "OA, mIoU and the confusion matrix against labels.", {}),
)
for _name, _callback, _short, _settings in COMMANDS:
    app.command(_name, short_help=_short, **_settings)(_callback)


def _quiet_libraries() -> None:
    """Library log lines (laspy warns about its own repairs) would break the one-line rule."""
    import logging
    import warnings

    logging.getLogger("laspy").setLevel(logging.CRITICAL)
    # numpy's multi-line RuntimeWarnings (overflow in a cast of a corrupt file's values) are not
    # messages for a user; every problem fgcloud finds is reported as its own one-line error
    warnings.simplefilter("ignore", RuntimeWarning)
    # torch.compile's caches go under fgcloud's own cache folder, not into $TMPDIR
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fgcloud"
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(cache / "inductor"))
    os.environ.setdefault("TRITON_CACHE_DIR", str(cache / "triton"))


def main(cli: typer.Typer | None = None) -> None:
    """Console entry point (``cli``: the app to run, by default this one)."""
    os.environ["RUST_BACKTRACE"] = "0"  # a lazrs panic must not print a Rust backtrace
    _quiet_libraries()
    install_signal_handlers()
    try:
        code = (cli or app)(standalone_mode=False)
        if code == 130 and stop_signal() == signal.SIGINT:
            # Typer turns a KeyboardInterrupt raised outside the command's body (a Ctrl-C that lands
            # while it parses options, or just after a catalog's last file) into a silent 130
            _interrupted(signal.SIGINT, "Ctrl-C")
    except (KeyboardInterrupt, typer.Abort, Interrupted) as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else 2
        _interrupted(signum, "Ctrl-C" if signum == 2 else f"signal {exc}")
    except (BrokenPipeError, StdoutClosed):
        # the reader of stdout went away (``| head``): stop quietly, as other tools do
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(141)
    except Exception as exc:
        # usage errors (typer vendors click, so match on the interface, not the class)
        if hasattr(exc, "show") and isinstance(getattr(exc, "exit_code", None), int):
            exc.show(file=sys.stderr)
            _done()
            sys.exit(exc.exit_code)
        raise
    _done()
    sys.exit(code if isinstance(code, int) else 0)


def _interrupted(signum: int, name: str) -> None:
    """One line for a run stopped by a signal, saying what it left, and exit 128 + signal."""
    from fgcloud import signals

    done = signals.files_committed
    if signals.outputs_unknown:  # a remote cluster's running tasks were not stopped
        say(f"fgcloud: interrupted ({name}); {done} file{'s were' if done != 1 else ' was'} written before it, "
            "and tasks still running on the cluster may write more (--resume checks them)")
    else:
        say(f"fgcloud: interrupted ({name}); " + (f"{done} file{'s were' if done > 1 else ' was'} written before "
                                                  "it, each whole and in the output folder's manifest (--resume "
                                                  "goes on from there)" if done else "no output was written"))
    _done()
    # A KeyboardInterrupt that went through ``exec`` of a string (scipy's array_api_compat imports numpy that way)
    # sets CPython's "unhandled KeyboardInterrupt" flag, even when it is handled further up, and the interpreter
    # then ends by killing itself with SIGINT (exit -2, not 130). Each ``exec`` of a string starts by clearing it.
    exec("pass")  # noqa: S102 - a constant: no code from outside
    sys.exit(128 + signum)


def _done() -> None:
    """The run is over (its outputs committed or removed): a stop signal arriving while the
    interpreter shuts down must not turn the exit code into 130."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
