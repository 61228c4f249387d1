"""A stop signal inside lazrs's decode is the interruption, not corrupt data (issue 32, item 18).

lazrs reads the file through the Python file object it is given; a signal handler that raises while lazrs
is in such a read comes out of lazrs as its own error (``LazrsError``: "SIGTERM" in the attack, "IoError:
Failed to use readinto to read bytes" with this lazrs), which the reader reported as "corrupt point data
after 0 points: ...". A command cannot be timed to land there: its file object is C code, in which the
handler runs only when a read is interrupted (EINTR), which a regular file on a local disk never is; so
the handler runs once lazrs has returned. Here the file object itself raises the signal from inside a read
lazrs makes while it decompresses points (``read_n_points`` on the stack), so the handler runs inside
lazrs every time; a run in which lazrs never made such a read fails the test.
"""

from __future__ import annotations

import io
import signal
import sys

import laspy
import pytest

from fgcloud import signals
from fgcloud.io import open_cloud
from fgcloud.io import reader as fg_reader
from tests.conftest import REPO

LAZ = REPO / "data" / "test_data_77055_627760_LA93_IGN69.laz"


class SignalInsideDecode(io.FileIO):
    """A file whose first read made by lazrs while decompressing points raises SIGTERM in this process."""

    sent = False

    def readinto(self, buffer):
        caller = sys._getframe(1)  # the Python frame that called into lazrs (Rust frames do not show)
        if not SignalInsideDecode.sent and caller.f_code.co_name == "read_n_points":
            SignalInsideDecode.sent = True
            signal.raise_signal(signal.SIGTERM)  # the handler runs at this line's end, inside lazrs's read
        return super().readinto(buffer)


def decode_with_a_signal_inside(path=LAZ) -> BaseException:
    """Read every chunk of ``path`` with fgcloud's handlers installed and SIGTERM raised inside lazrs's
    decode; what came out (signal state, handlers and ``laspy.open`` restored after)."""
    saved_state = {name: getattr(signals, name) for name in ("received", "_pending", "_depth", "_finishing")}
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    real_open = laspy.open
    cloud = open_cloud(path)
    SignalInsideDecode.sent = False
    signals.received, signals._pending, signals._depth, signals._finishing = None, None, 0, False
    signals.install_signal_handlers()
    fg_reader.laspy.open = lambda p, *a, **k: real_open(SignalInsideDecode(str(p)), *a, **k)
    try:
        for _ in cloud.chunks(5_000):
            pass
    except BaseException as exc:  # noqa: BLE001 - what came out is the result
        caught = exc
    else:
        pytest.fail("the file was read to its end: no signal came")
    finally:
        fg_reader.laspy.open = real_open
        cloud.close()
        for sig, handler in saved.items():
            signal.signal(sig, handler)
        for name, value in saved_state.items():
            setattr(signals, name, value)
    if not SignalInsideDecode.sent:
        pytest.fail("lazrs never read while decompressing points: the signal did not land inside the decode")
    return caught


def test_a_signal_inside_lazrs_decode_is_the_interruption():
    stopped = decode_with_a_signal_inside()
    assert isinstance(stopped, signals.Interrupted), f"{type(stopped).__name__}: {stopped}"
    assert stopped.signum == signal.SIGTERM
    assert type(stopped.__context__).__name__ == "LazrsError"  # it did come out of lazrs
