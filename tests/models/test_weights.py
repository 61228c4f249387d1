"""Checkpoints are read strictly: only the keys an fgcloud checkpoint has, tensors only where it keeps them, and
no more tensor bytes than its model config implies, checked on a memory map before any tensor is read."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fgcloud.classes import DEFAULT_CLASS_MAP
from fgcloud.errors import InputError
from fgcloud.models.weights import load_model, read_checkpoint, save_checkpoint
from tests.conftest import mutated_checkpoint

WEIGHTS = Path(__file__).resolve().parents[2] / "src" / "fgcloud" / "weights"
SHIPPED = WEIGHTS / "fgnet-v0-ign.pt"
JUNK_MB = 256


@pytest.mark.parametrize("path", sorted(WEIGHTS.glob("*.pt")), ids=lambda p: p.name)
def test_every_shipped_checkpoint_still_loads(path):
    model, class_map, state = load_model(path)
    assert class_map.names and model.cfg.num_classes == len(class_map.names)
    if "forest" in state:
        from fgcloud.models.forest import Forest

        assert Forest.from_state(state["forest"], str(path)).n_trees > 0


def test_a_training_checkpoint_with_its_resume_state_loads(tmp_path):
    """last.pt holds Adam's two moments, the SWA running sums in float64 and the generators' states beside the
    weights: five times the weights' bytes, inside the bound."""
    from fgcloud.models.fgnet import create_model

    model = create_model("fgnet-v0-small")
    opt = torch.optim.Adam(model.parameters())
    sum(p.sum() for p in model.parameters()).backward()
    opt.step()
    swa = {"n": 2, "sum": {k: v.detach().double() for k, v in model.state_dict().items() if v.is_floating_point()}}
    gen = torch.Generator()
    rng = {"numpy": {"bit_generator": "PCG64", "state": {"state": 1, "inc": 3}}, "torch_generator": gen.get_state(),
           "torch_global": torch.get_rng_state()}
    path = tmp_path / "last.pt"
    save_checkpoint(path, model, DEFAULT_CLASS_MAP, {"epoch": 1, "history": [{"loss": 1.0}]}, optimizer=opt,
                    extra={"rng": rng, "swa_sum": swa})
    state = read_checkpoint(path)
    assert set(state["optimizer"]) == {"state", "param_groups"} and state["swa_sum"]["n"] == 2
    assert all(torch.equal(state["model"][k], v) for k, v in model.state_dict().items())


def _hostile(tmp_path, name, mutate):
    return mutated_checkpoint(SHIPPED, tmp_path / name, mutate)


def _big_view(state):
    """A weight of the right shape that is a view of a storage ten times the size of all the weights
    (torch.save writes the whole storage)."""
    key, w = next((k, v) for k, v in state["model"].items() if v.is_floating_point())
    size = 10 * sum(v.numel() for v in state["model"].values())
    state["model"][key] = torch.zeros(size, dtype=w.dtype)[: w.numel()].view(w.shape)


HOSTILE = {
    "top-level key": (lambda s: s.update(junk=torch.zeros(10)), "'junk'"),
    "plain key": (lambda s: s.update(payload="x"), "'payload'"),
    "tensor in metadata": (lambda s: s["history"].append({"loss": torch.zeros(10)}), "'history'"),
    "unknown weight": (lambda s: s["model"].update(extra=torch.zeros(10)), "'extra'"),
    "missing weight": (lambda s: s["model"].pop(next(iter(s["model"]))), "missing"),
    "weight of another shape": (lambda s: s["model"].update(
        {next(iter(s["model"])): torch.zeros(3, 3, 3)}), "shape"),
    "forest junk": (lambda s: s.update(forest={"format": "fgcloud-forest-1", "junk": torch.zeros(10)}),
                    "'forest'"),
    "huge optimizer state": (lambda s: s.update(optimizer={"state": {0: {"exp_avg": torch.zeros(4_000_000)}},
                                                           "param_groups": []}), "bytes of tensors"),
    "weight viewing a huge storage": (_big_view, "bytes of tensors"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_a_checkpoint_with_junk_is_one_line_naming_the_file(tmp_path, case):
    mutate, words = HOSTILE[case]
    path = _hostile(tmp_path, "junk.pt", mutate)
    with pytest.raises(InputError) as info:
        read_checkpoint(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and words in text and "\n" not in text, text


def test_junk_tensors_are_refused_before_they_are_read(tmp_path):
    """A checkpoint carrying a 256 MB junk tensor was read whole (and then kept, ignored): its size is now
    checked on a memory map, before any tensor's bytes are read."""
    path = _hostile(tmp_path, "big.pt", lambda s: s.update(junk=torch.zeros(JUNK_MB << 20, dtype=torch.uint8)))
    code = ("import resource, sys\n"
            "from fgcloud.errors import InputError\n"
            "from fgcloud.models.weights import read_checkpoint\n"
            "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            "try:\n"
            "    read_checkpoint(sys.argv[1])\n"
            "    print('accepted')\n"
            "except InputError as exc:\n"
            "    print(exc)\n"
            "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) >> 10)\n")
    res = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    message, grown_mb = res.stdout.strip().splitlines()
    assert message.startswith(f"{path}: refused") and "'junk'" in message, message
    assert int(grown_mb) < JUNK_MB // 4, f"{grown_mb} MB read for a {JUNK_MB} MB junk tensor"


def test_a_legacy_checkpoint_is_checked_the_same_way(tmp_path):
    """A pre-zip torch.save file cannot be memory-mapped: it is read whole (no more than the file) and checked."""
    state = torch.load(SHIPPED, weights_only=True)
    torch.save(state, tmp_path / "old.pt", _use_new_zipfile_serialization=False)
    assert set(read_checkpoint(tmp_path / "old.pt")["model"]) == set(state["model"])
    state["junk"] = torch.zeros(10)
    torch.save(state, tmp_path / "junk.pt", _use_new_zipfile_serialization=False)
    with pytest.raises(InputError, match="refused: key 'junk'"):
        read_checkpoint(tmp_path / "junk.pt")


def test_save_checkpoint_writes_only_keys_the_loader_takes(tmp_path):
    from fgcloud.models.fgnet import create_model

    with pytest.raises(ValueError, match="'payload'"):
        save_checkpoint(tmp_path / "w.pt", create_model("fgnet-v0-small"), DEFAULT_CLASS_MAP, {"payload": 1})


def test_a_tensor_record_cut_short_is_refused(tmp_path):
    """On a memory map torch does not check a record against its tensor's size: the bytes after a short record
    were read as the tensor (a reviewer's finding: the forest's thresholds, and 74 of 3,000 labels, changed)."""
    import zipfile

    src = WEIGHTS / "fgnet-v0-multi-rf.pt"
    with zipfile.ZipFile(src) as z:
        infos = [i for i in z.infolist() if "/data/" in i.filename]
        victim = max(infos[:-1], key=lambda i: i.file_size)  # not the last record: the file's end would catch it
        bad = tmp_path / "short.pt"
        with zipfile.ZipFile(bad, "w", zipfile.ZIP_STORED) as out:
            for i in z.infolist():
                data = z.read(i.filename)
                out.writestr(i.filename, data[:8] if i.filename == victim.filename else data)
    with pytest.raises(InputError, match="short.pt: not a readable"):
        read_checkpoint(bad)


@pytest.mark.parametrize("kind", ["device", "fifo"])
def test_a_device_or_a_pipe_is_not_a_weights_file(tmp_path, kind):
    """/dev/zero as --weights grew memory without end (21 GB, then killed); a FIFO blocked for ever."""
    import os

    path = tmp_path / "w.pt"
    if kind == "device":
        path.symlink_to("/dev/zero")
    else:
        os.mkfifo(path)
    with pytest.raises(InputError, match="not a regular file"):
        read_checkpoint(path)


def test_many_tiny_tensors_are_refused_before_they_are_built(tmp_path):
    """200,000 one-float tensors fit the byte budget but cost 300 MB and 36 s to unpickle."""
    state = read_checkpoint(SHIPPED)
    state["optimizer"] = {"state": [torch.zeros(1) for _ in range(5000)]}
    bad = tmp_path / "many.pt"
    torch.save(state, bad)
    with pytest.raises(InputError, match="5,184 tensor records, more than"):
        read_checkpoint(bad)
    torch.save(state, bad, _use_new_zipfile_serialization=False)  # a legacy file: counted after its read
    with pytest.raises(InputError, match="tensors, more than"):
        read_checkpoint(bad)
