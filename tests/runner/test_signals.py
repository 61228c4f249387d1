"""Stop signals during long native work (issue 32, items 8, 18, 19): compiled kernels in blocks with a
checkpoint between them, onnxruntime's run on a thread of its own with its terminate flag, decoders'
errors that are the interruption. The whole commands are in ``test_watchdog.py``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from fgcloud import signals
from fgcloud._threads import split
from fgcloud.spatial import gridsearch
from tests.conftest import REPO


@pytest.fixture
def clean_signals(monkeypatch):
    monkeypatch.setattr(signals, "received", None)
    monkeypatch.setattr(signals, "_pending", None)
    monkeypatch.setattr(signals, "_depth", 0)
    monkeypatch.setattr(signals, "_finishing", False)


def _signal_during(block: int):
    """A kernel that, on its ``block``-th call, does what the handler does for a signal in a native section."""
    calls = []

    def kernel(lo, hi, *args):
        calls.append((lo, hi))
        if len(calls) == block:
            signals._handler(signal.SIGTERM, None)

    return kernel, calls


@pytest.mark.parametrize("threads", [1, 2])
def test_split_stops_between_blocks(clean_signals, threads):
    """A signal used to wait for the whole kernel (10^6 identical points: minutes); now for the blocks in
    progress."""
    import numba

    kernel, calls = _signal_during(2)
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        with pytest.raises(signals.Interrupted):
            split(kernel, 100 * 16384)
    finally:
        numba.set_num_threads(old)
    assert len(calls) <= 2 + threads, f"{len(calls)} of 100 blocks ran after the signal"
    assert signals._pending is None  # raised once, not again at the next native section


def test_radius_search_stops_between_blocks(clean_signals, monkeypatch):
    kernel, calls = _signal_during(1)
    monkeypatch.setattr(gridsearch, "_count_kernel", kernel)
    pts = np.random.default_rng(0).random((50_000, 3)).astype(np.float32)
    with pytest.raises(signals.Interrupted):
        gridsearch.radius_count(pts, 16, 0.1)
    assert len(calls) == 1
    lo, hi = calls[0]
    assert isinstance(lo, int) and hi - lo < len(pts), "one call searched every query"


def test_without_a_signal_every_block_runs(clean_signals):
    seen = np.zeros(100_003, np.int64)

    def kernel(lo, hi):
        seen[lo:hi] += 1

    split(kernel, len(seen))
    assert (seen == 1).all()


def test_an_interruption_during_decode_is_not_corrupt_data(clean_signals):
    """Item 18: the reader turned the interruption into "corrupt point data after 0 points: SIGTERM"."""
    from fgcloud.io.reader import reraise_as_input_error

    with pytest.raises(signals.Interrupted):
        with reraise_as_input_error("a.laz", "corrupt point data after 0 points"):
            raise signals.Interrupted(signal.SIGTERM)

    class LazrsError(Exception):
        pass

    signals.received = signal.SIGTERM  # lazrs made its own error of it
    with pytest.raises(signals.Interrupted):
        with reraise_as_input_error("a.laz", "corrupt point data after 0 points"):
            raise LazrsError("SIGTERM")


def _python(script: str, timeout: float, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=env)


LOOP_MODEL = """
    import numpy as np
    from onnx import TensorProto, helper

    def loop_model(iterations):
        '''y = x + iterations, one Add per iteration of a Loop (10^15: never ends).'''
        body = helper.make_graph(
            [helper.make_node("Identity", ["cond_in"], ["cond_out"]),
             helper.make_node("Add", ["v_in", "one"], ["v_out"])], "body",
            [helper.make_tensor_value_info("i", TensorProto.INT64, []),
             helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
             helper.make_tensor_value_info("v_in", TensorProto.FLOAT, [1])],
            [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
             helper.make_tensor_value_info("v_out", TensorProto.FLOAT, [1])],
            [helper.make_tensor("one", TensorProto.FLOAT, [1], [1.0])])
        nodes = [helper.make_node("Loop", ["n", "cond", "x"], ["logits"], body=body)]
        graph = helper.make_graph(nodes, "spin", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                                  [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1])],
                                  [helper.make_tensor("n", TensorProto.INT64, [], [iterations]),
                                   helper.make_tensor("cond", TensorProto.BOOL, [], [True])])
        return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()
"""


@pytest.mark.parametrize("timed", [pytest.param(False, id="stops"), pytest.param(True, id="timed",
                                                                                  marks=pytest.mark.slow)])
def test_sigterm_ends_an_onnx_run_that_never_returns(timed):
    """Item 8: a crafted ONNX Loop of 10^15 iterations spun 11 min and only SIGKILL stopped it. The run now
    goes on a thread of its own; the handler sets RunOptions.terminate and the run ends."""
    pytest.importorskip("onnxruntime")
    script = LOOP_MODEL + """
    import os, signal, sys, threading, time
    from types import SimpleNamespace
    import fgcloud.models.export as export
    from fgcloud.inference.backends import OnnxNetwork, onnx_session
    from fgcloud import signals

    signals.install_signal_handlers()
    export.flat_inputs = lambda prepared, stages: {"x": np.zeros(1, np.float32)}
    net = OnnxNetwork.__new__(OnnxNetwork)
    net.session = onnx_session(loop_model(10**15), "cpu", source="spin.onnx")
    net.cfg, net.source = SimpleNamespace(stages=1, num_classes=1), "spin.onnx"
    threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGTERM)).start()
    start = time.monotonic()
    try:
        net.logits(SimpleNamespace(n_points=1))
    except signals.Interrupted as exc:
        took = time.monotonic() - start
        time.sleep(0.5)
        left = [t.name for t in threading.enumerate() if t.name == "fgcloud-native"]
        print(f"interrupted {exc.signum} after {took:.1f} s, still running: {left}")
        sys.exit(0)
    print("the run returned")
    """
    try:
        done = _python(script, timeout=120)
    except subprocess.TimeoutExpired:
        pytest.fail("SIGTERM did not stop the ONNX run in 120 s")
    assert done.returncode == 0, done.stderr
    line = done.stdout.strip()
    assert line.startswith("interrupted 15 after ") and line.endswith("still running: []"), line
    if timed:  # within the grace period (a wall-clock bound: the slow suite only)
        assert float(line.split()[3]) < 1.0 + signals.GRACE_S + 5.0, line


def test_onnxruntime_leaves_nothing_in_the_temporary_folder(tmp_path):
    """Item 19: importing onnxruntime wrote its telemetry's ``.ses`` into $TMPDIR and left it there."""
    pytest.importorskip("onnxruntime")
    script = LOOP_MODEL + """
    from fgcloud.inference.backends import onnx_session, onnxruntime
    onnxruntime()
    session = onnx_session(loop_model(3), "cpu")
    print(session.run(None, {"x": np.zeros(1, np.float32)})[0][0])
    """
    done = _python(script, timeout=120, env={**os.environ, "TMPDIR": str(tmp_path)})
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "3.0"
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def _signal_after(monkeypatch, target, name: str):
    """``target.name`` that does its work and then takes a SIGTERM as the handler would (the CI run that found
    this: Ctrl-C sent the instant the work folder existed, inside ``mkdtemp``, left it behind)."""
    real = getattr(target, name)

    def wrapped(*args, **kwargs):
        out = real(*args, **kwargs)
        signals._handler(signal.SIGTERM, None)
        return out

    monkeypatch.setattr(target, name, wrapped)


def test_a_signal_while_the_work_folder_is_made_leaves_no_folder(clean_signals, monkeypatch, tmp_path):
    import tempfile

    from fgcloud.workdir import WorkFolder

    _signal_after(monkeypatch, tempfile, "mkdtemp")
    folder = WorkFolder(tmp_path)
    with pytest.raises(signals.Interrupted):
        with folder:
            pytest.fail("the block ran after the signal")
    assert list(tmp_path.iterdir()) == [] and folder.path is None


def test_a_signal_between_a_runs_work_folder_and_its_outputs_leaves_no_folder(clean_signals, monkeypatch, tmp_path):
    from fgcloud.runner.outputs import OutputSet, Run

    _signal_after(monkeypatch, OutputSet, "__enter__")
    run = Run([], [str(tmp_path / "o.las")], tmp_dir=str(tmp_path))
    with pytest.raises(signals.Interrupted):
        with run:
            pytest.fail("the block ran after the signal")
    assert list(tmp_path.iterdir()) == []
