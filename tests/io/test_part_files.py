"""A stop signal that arrives just as a temporary output is made leaves nothing behind.

``test_signal_stops_cleanly[15-143-writing]`` once left a ``.fgcloud-*.part`` in the output folder: SIGTERM came
between ``mkstemp``'s open and the moment the file was listed for removal. Here ``mkstemp`` is made to receive
the signal right after it opened its file (the handler called as Python would call it), in each place that makes
one."""

from __future__ import annotations

import signal
import tempfile

import pytest

from fgcloud import signals
from fgcloud.io.writer import OutputSet


@pytest.fixture
def signal_after_mkstemp(monkeypatch):
    """``tempfile.mkstemp`` whose ``when``-th call is followed by SIGTERM, as the handler would see it."""
    monkeypatch.setattr(signals, "received", None)
    monkeypatch.setattr(signals, "_pending", None)
    monkeypatch.setattr(signals, "_depth", 0)
    monkeypatch.setattr(signals, "_finishing", False)
    real = tempfile.mkstemp
    calls = []

    def arm(when: int):
        def mkstemp(*args, **kwargs):
            made = real(*args, **kwargs)
            calls.append(made[1])
            if len(calls) == when:
                signals._handler(signal.SIGTERM, None)  # raises here unless signals are held
            return made

        monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
        return calls

    return arm


def _parts(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("when", [1, 2, 3])
def test_output_set_removes_a_part_made_as_the_signal_came(tmp_path, signal_after_mkstemp, when):
    """Three outputs (two files and a report), the signal after the first, second or third temporary file."""
    calls = signal_after_mkstemp(when)
    with pytest.raises(signals.Interrupted), OutputSet() as outputs:
        outputs.add_bytes(tmp_path / "a.bin", b"a")
        outputs.add_bytes(tmp_path / "b.bin", b"b")
        outputs.add_text(tmp_path / "r.json", "{}")
    assert len(calls) >= when  # the signal did come, after a file was made
    assert _parts(tmp_path) == []


def test_a_manifest_write_removes_its_part(tmp_path, signal_after_mkstemp):
    from fgcloud.runner.catalog import Manifest

    signal_after_mkstemp(1)
    with pytest.raises(signals.Interrupted):
        Manifest(tmp_path, "key").flush()
    assert _parts(tmp_path) == []


def test_a_probe_of_the_output_folder_leaves_nothing(tmp_path, signal_after_mkstemp):
    from fgcloud.io.writer import _probe

    signal_after_mkstemp(1)
    with pytest.raises(signals.Interrupted):
        _probe(tmp_path, "-o")
    assert _parts(tmp_path) == []


def test_a_checkpoint_save_removes_its_part(tmp_path, signal_after_mkstemp):
    from fgcloud.classes import DEFAULT_CLASS_MAP
    from fgcloud.models.fgnet import create_model
    from fgcloud.models.weights import save_checkpoint

    model = create_model("fgnet-v0-small")
    signal_after_mkstemp(1)
    with pytest.raises(signals.Interrupted):
        save_checkpoint(tmp_path / "w.pt", model, DEFAULT_CLASS_MAP, {})
    assert _parts(tmp_path) == []
