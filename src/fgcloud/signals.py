"""SIGINT, SIGTERM and SIGHUP stop a run the same way: an exception that unwinds every ``finally``.

The exception carries the signal, so the CLI can exit 128 + signal number (130 for Ctrl-C, 143
for SIGTERM) with one line. Some native code turns an exception raised inside it into its own
error (numba's dispatcher into ``SystemError``, lazrs into ``LazrsError``); ``received`` remembers
the signal so that whatever comes out of such a call is still reported as the interruption.

Python runs a signal handler only on the main thread, between bytecodes: during one long compiled
call it waits for the call to return. So long native work is cut in blocks: numba kernels run a
block of rows per call, with ``checkpoint()`` between calls (a signal that came during the block
stops the run there) and worker threads look at ``cancelled()`` before each block; a call that
cannot be cut but releases the GIL (onnxruntime's ``run``) runs on a thread of its own while the main
thread waits, handling signals (``interruptible``), and is told to stop (``RunOptions.terminate``) or
abandoned; one that holds the GIL (fpsample, the cloth simulation filter) runs in a child process that
a signal kills (``fgcloud.childcall``).
"""

from __future__ import annotations

import contextlib
import functools
import signal
import threading

#: the last stop signal this process received, or None
received: int | None = None
#: how deep the main thread is in native sections, and a signal that arrived in one
_depth = 0
_pending: int | None = None
#: set while outputs are being committed: too late to stop them, a signal then waits (``committing``)
_finishing = False
#: a signal that arrived while committing; raised after the commit when more work follows (a catalog)
_deferred: int | None = None
#: depth of ``more_work`` blocks: a catalog's files each commit, and the catalog goes on after each
_more_work = 0
#: outputs committed inside ``more_work`` (what an interrupted catalog did write)
files_committed = 0
#: set by ``outputs_may_grow``: files_committed is a lower bound (tasks elsewhere may still commit)
outputs_unknown = False
#: callables that tell native work on another thread to stop (``interruptible``'s ``stop``), run by the handler
_stoppers: list = []
#: seconds ``interruptible`` gives a call, after a stop signal, to return before it is abandoned
GRACE_S = 2.0


class Interrupted(BaseException):
    """A stop signal arrived. A BaseException, so that ``except Exception`` does not swallow it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def _handler(signum, frame) -> None:
    global received, _pending, _deferred
    if _finishing:
        _deferred = signum
        return
    received = signum
    if _depth:
        _pending = signum  # raised at the next checkpoint, or when the native section returns
        for stop in list(_stoppers):
            stop()
        return
    _raise(signum)


def _raise(signum: int) -> None:
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Interrupted(signum)


@contextlib.contextmanager
def native_section():
    """Defer a stop signal until the block ends: an exception raised by the handler while parallel
    numba code runs came out as ``SystemError`` and, now and then, as a segmentation fault."""
    global _depth, _pending
    main = threading.current_thread() is threading.main_thread()
    if main:
        _depth += 1
    try:
        yield
    finally:
        if main:
            _depth -= 1
    if main and _depth == 0 and _pending is not None:
        signum, _pending = _pending, None
        _raise(signum)


@contextlib.contextmanager
def temp_file(folder, prefix: str, suffix: str = ".part"):
    """``(fd, name)`` of a new ``mkstemp`` file in ``folder``, removed if the block raises, a stop signal
    included. A signal that comes while the file is being made waits until its name is known: raised
    between ``mkstemp``'s open and its return, it left the file behind."""
    import os
    import tempfile

    name = None
    try:
        with native_section():
            fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=folder)
        yield fd, name
    except BaseException:
        if name is not None:
            with contextlib.suppress(OSError):
                os.unlink(name)
        raise


def cancelled() -> bool:
    """True once a stop signal has come (the run is stopping): long native work on any thread looks at
    it between blocks and takes no new one."""
    return _pending is not None or received is not None


def checkpoint() -> None:
    """Between two blocks of native work: on the main thread, raise a stop signal that came during the
    last block; on another (segment's prefetch workers), raise ``Interrupted`` once the run is stopping,
    so that the thread leaves its native work instead of running on, while the process exits, into
    C++ thread pools being torn down."""
    global _pending
    if threading.current_thread() is threading.main_thread():
        if _pending is not None:
            signum, _pending = _pending, None
            _raise(signum)
    elif received is not None:
        raise Interrupted(received)


def interruptible(fn, *args, stop=None, **kwargs):
    """``fn(*args, **kwargs)`` for a native call that cannot be cut in blocks but releases the GIL
    (onnxruntime's ``run``), on a thread of its own while the main thread waits and handles signals.

    On a stop signal ``stop()`` (if given) is called from the handler, e.g. to set onnxruntime's
    ``RunOptions.terminate``; the call then has ``GRACE_S`` seconds to return before the signal is
    raised anyway and the call abandoned (its daemon thread ends with the process). Off the main
    thread (which handles no signals) ``fn`` is just called.
    """
    if threading.current_thread() is not threading.main_thread():
        return fn(*args, **kwargs)
    result: dict = {}
    done = threading.Event()

    def target() -> None:
        try:
            result["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            result["error"] = exc
        finally:
            done.set()

    with native_section():
        if stop is not None:
            _stoppers.append(stop)
        try:
            threading.Thread(target=target, name="fgcloud-native", daemon=True).start()
            while not done.wait(0.05):
                if _pending is not None:
                    done.wait(GRACE_S)
                    break
            checkpoint()
        finally:
            if stop is not None:
                _stoppers.remove(stop)
    if "error" in result:
        raise result["error"]
    return result["value"]


def finishing() -> None:
    """From now on stop signals wait: the outputs are being committed (renamed into place), and stopping
    half-way would leave some committed and not others, or report "no output" for outputs that exist.
    Ends with ``committed()``."""
    global _finishing
    _finishing = True


def committed() -> None:
    """The commit is over. Inside ``more_work`` (a catalog, whose next file would start) a signal that
    came during the commit now stops the run; otherwise the run is done and it stays ignored."""
    global _finishing, _deferred, received, files_committed
    if not _more_work:
        return
    files_committed += 1
    _finishing = False
    if _deferred is not None:
        signum, _deferred = _deferred, None
        received = signum
        _raise(signum)


def outputs_may_grow() -> None:
    """A stopped run's tasks may still be running where this process cannot stop them (a remote Dask
    cluster): outputs may appear after the count, which is then a lower bound."""
    global outputs_unknown
    outputs_unknown = True


def committed_elsewhere(n: int) -> None:
    """``n`` outputs of this run committed but not counted by ``committed`` (Dask workers' whose results did
    not come back before the run stopped), added to ``files_committed``."""
    global files_committed
    files_committed += n


@contextlib.contextmanager
def more_work():
    """A block in which each commit is followed by more work (a catalog's files): signals stop it
    between commits, never inside one."""
    global _more_work, _finishing
    _more_work += 1
    try:
        yield
    finally:
        _more_work -= 1


def native(fn):
    """Decorator: run ``fn`` (which calls compiled kernels) as a ``native_section``."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with native_section():
            return fn(*args, **kwargs)

    return wrapper


def install_signal_handlers() -> None:
    """Route SIGINT, SIGTERM and SIGHUP through ``_handler`` (main thread only). A SIGHUP that the process was
    started ignoring stays ignored: ``nohup fgcloud ...`` must outlive the terminal it was started from."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        if sig == signal.SIGHUP and signal.getsignal(sig) == signal.SIG_IGN:
            continue
        signal.signal(sig, _handler)


def stop_signal() -> int | None:
    """The signal that stopped this process, if one did."""
    return received
