"""Checkpoints: weights + model config + class map + metadata in one file.

A checkpoint is read with ``torch.load(weights_only=True)``: only tensors and plain data (dicts,
lists, strings, numbers) are unpickled, so a crafted file cannot run code; anything else is
refused with one line. Loading is strict: the architecture is rebuilt from the config stored in the file, and every
tensor must match. A checkpoint is first opened as a memory map, so that its keys, the place of every tensor and
the tensors' total size (``tensor_budget``) are checked before any tensor's bytes are read: junk of any size is
refused, not loaded and then ignored. When fine-tuning to a different class count (``strict_head=False``), the
classification layers (per-stage heads, fusion, scene head) are left freshly initialised and
every other tensor must match.
"""

from __future__ import annotations

from pathlib import Path

import torch

from fgcloud.classes import ClassMap
from fgcloud.errors import InputError
from fgcloud.models.fgnet import FGNet, FGNetConfig

HEAD_PREFIXES = ("heads.", "fuse.", "scene_head.")
FORMAT = "fgcloud-fgnet-1"
#: the keys of a checkpoint: save_checkpoint's own, the training loop's metadata and resume state, the forest
CHECKPOINT_KEYS = frozenset({"format", "model", "config", "class_map", "optimizer", "rng", "swa_sum", "forest",
                             "train_config", "history", "epoch", "best", "inputs", "training_data", "swa", "note"})
#: tensors (storages) in a checkpoint: a training run's last.pt has 576 (weights, Adam's two moments and step,
#: SWA's sums); many tiny ones cost memory and time that their bytes do not show
MAX_TENSORS = 4096
#: the keys whose tables hold tensors; a tensor anywhere else is junk
TENSOR_KEYS = frozenset({"model", "optimizer", "rng", "swa_sum", "forest"})


def save_checkpoint(path: Path, model: FGNet, class_map: ClassMap, meta: dict, optimizer=None,
                    extra: dict | None = None) -> None:
    """Write a checkpoint atomically (a fresh temporary file beside ``path``, then a rename).

    ``meta`` is stored as plain data (JSON types); ``extra`` as it is (tensors and plain data only:
    random generator states, running sums), for resuming.
    """
    import json
    import os

    from fgcloud.signals import temp_file

    # plain data only, so that weights_only loading accepts it (tuples become lists)
    meta = json.loads(json.dumps(meta, default=str))
    unknown = sorted((set(meta) | set(extra or {})) - CHECKPOINT_KEYS)
    if unknown:  # read_checkpoint refuses keys it does not know: a file written here must read back
        raise ValueError(f"internal error: checkpoint key {unknown[0]!r} is not one read_checkpoint takes")
    state = {"format": FORMAT, "model": model.state_dict(), "config": json.loads(json.dumps(model.cfg.to_dict())),
             "class_map": class_map.to_dict(), **meta}
    if optimizer is not None:
        state["optimizer"] = optimizer.state_dict()
    state.update(extra or {})
    path = Path(path)
    with temp_file(path.parent, f".{path.name}.") as (fd, tmp):  # removed if saving fails or is stopped
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
        os.replace(tmp, path)


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint's contents, unpickled with ``weights_only=True`` (no code can run), refused with one line
    when its keys, the place of its tensors or their size are not those of an fgcloud checkpoint."""
    import zipfile

    p = Path(path)
    if not p.exists():
        raise InputError(f"{path}: no such weights file")
    if p.is_dir():
        raise InputError(f"{path}: is a directory, not a weights file")
    if not p.is_file():  # /dev/zero reads without end, a pipe blocks: neither is a checkpoint
        raise InputError(f"{path}: not a regular file (a device, a pipe or a socket): weights are read from a file")
    _check_archive(p)
    mapped = zipfile.is_zipfile(p)
    # a zip checkpoint (every torch.save since 1.6) first as a memory map: its keys, the place of its tensors and
    # their sizes are checked without reading their bytes; a legacy file is read whole (no larger than the file)
    state = _load(p, path, mmap=mapped)
    _check_state(state, path)
    if mapped:
        # then read for real: torch checks each tensor's record against its size only when it reads the record
        # (a record cut short maps the bytes that follow it); checked again, as the file may have changed
        state = _load(p, path, mmap=False)
        _check_state(state, path)
    return state


def _load(p: Path, path, mmap: bool) -> dict:
    import pickle

    try:
        return torch.load(p, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError:
        raise InputError(f"{path}: refused: the file holds Python objects other than tensors and plain data "
                         "(fgcloud never runs code from a weights file)") from None
    except Exception as exc:
        raise InputError(f"{path}: not a readable fgcloud weights file ({type(exc).__name__})") from None


def _check_state(state, path) -> None:
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise InputError(f"{path}: not an fgcloud FG-Net weights file (format {found!r}, expected {FORMAT!r})")
    for key in ("model", "config", "class_map"):
        if not isinstance(state.get(key), dict):
            raise InputError(f"{path}: not an fgcloud FG-Net weights file (no {key!r} table)")
    why = junk(state)
    if why:
        raise InputError(f"{path}: refused: {why}")


def _walk(obj):
    """Every (container, key, value) in nested dicts, lists and tuples, without recursion (a hostile file may
    nest deeper than Python's stack)."""
    stack = [obj]
    while stack:
        node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for key, value in items:
            yield node, key, value
            if isinstance(value, (dict, list, tuple)):
                stack.append(value)


def _tensors(obj) -> list[torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        return [obj]
    return [v for _, _, v in _walk(obj) if isinstance(v, torch.Tensor)] if isinstance(obj, (dict, list, tuple)) else []


def tensor_budget(model_bytes: int, forest_nodes: int, classes: int) -> int:
    """The most tensor bytes a checkpoint of a model with ``model_bytes`` of weights and buffers may hold: the
    weights (1x), Adam's two moments (2x) and SWA's float64 running sums (2x) of a training run's last.pt, 1x
    spare; a forest of ``forest_nodes`` nodes (its node arrays: int8 feature, float32 threshold, int32 child,
    at most a row of uint8 class probabilities a node, int64 tree roots); 1 MiB for the random generators'
    states and Adam's step counters."""
    from fgcloud.models.forest import MAX_NODES, MAX_TREES

    nodes = min(forest_nodes, MAX_NODES)
    return 6 * model_bytes + nodes * (1 + 4 + 4 + classes) + MAX_TREES * 8 + (1 << 20)


def junk(state: dict) -> str | None:
    """Why ``state`` (tensors on a memory map: only their sizes are looked at) is not an fgcloud checkpoint's
    contents, or None: a key it does not have, a tensor outside the tables that hold them, weights that are not
    exactly those of its stored model config, or more tensor bytes than ``tensor_budget``."""
    from fgcloud.models.forest import ARRAYS

    unknown = sorted(str(k) for k in set(state) - CHECKPOINT_KEYS)
    if unknown:
        return f"key {unknown[0]!r} is not one an fgcloud checkpoint has ({len(unknown)} unknown)"
    for key in sorted(set(state) - TENSOR_KEYS):
        if _tensors(state[key]):
            return f"a tensor under {key!r}, which holds plain data in an fgcloud checkpoint"
    forest = state.get("forest")
    if isinstance(forest, dict):
        odd = sorted(str(k) for k, v in forest.items() if k not in dict(ARRAYS) and _tensors(v))
        if odd:
            return f"a tensor under 'forest' {odd[0]!r}, not one of the forest's arrays"
    try:
        cfg = FGNetConfig.from_dict(state["config"])
        with torch.device("meta"):  # shapes only: nothing is allocated, whatever the config says
            expected = FGNet(cfg).state_dict()
    except Exception as exc:
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return f"weights do not fit their stored model config ({message[:200]})"
    weights = state["model"]
    unknown = [str(k) for k in weights if k not in expected]
    missing = [k for k in expected if k not in weights]
    wrong = [k for k in expected if k in weights and (not isinstance(weights[k], torch.Tensor)
                                                      or weights[k].shape != expected[k].shape)]
    if unknown or missing or wrong:
        what = (f"{len(unknown)} unknown (e.g. {unknown[0]!r})" if unknown else f"{len(missing)} missing (e.g. "
                f"{missing[0]!r})" if missing else f"{len(wrong)} not a tensor of the config's shape (e.g. {wrong[0]!r})")
        return f"weights do not fit their stored model config: {what}"
    tensors = _tensors(state)
    if len(tensors) > MAX_TENSORS:
        return f"{len(tensors):,} tensors, more than the {MAX_TENSORS:,} an fgcloud checkpoint may hold"
    storages = {}  # tensors sharing a storage count once; a view counts its whole storage (torch.save writes it)
    for t in tensors:
        s = t.untyped_storage()
        storages[(s.data_ptr(), s.nbytes())] = s.nbytes()
    total = sum(storages.values())
    model_bytes = sum(t.numel() * t.element_size() for t in expected.values())
    feature = forest.get("feature") if isinstance(forest, dict) else None
    budget = tensor_budget(model_bytes, feature.numel() if isinstance(feature, torch.Tensor) else 0, cfg.num_classes)
    if total > budget:
        return (f"{total:,} bytes of tensors, more than the {budget:,} its model config allows (6 x its "
                f"{model_bytes:,} bytes of weights, its forest's arrays and 1 MiB)")
    return None


def _check_archive(path: Path) -> None:
    """A torch checkpoint is a zip of stored (uncompressed) entries: a compressed entry could inflate
    to any size (a 3 MB file holding a 1 GB tensor), so it is refused, as is an archive whose
    entries claim more bytes than the file has."""
    import zipfile

    if not zipfile.is_zipfile(path):
        return  # a legacy (non-zip) file: torch.load's weights_only unpickler refuses what it cannot trust
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable fgcloud weights file ({exc})") from None
    if any("/code/__torch__/" in i.filename for i in infos):
        raise InputError(f"{path}: refused: a TorchScript archive (it holds code); --weights takes fgcloud checkpoints "
                         "and .onnx exports (torch.jit.load a TorchScript export in your own runtime)")
    if any(i.compress_type != zipfile.ZIP_STORED for i in infos):
        raise InputError(f"{path}: refused: compressed entries in the archive (torch.save stores them uncompressed; "
                         "a compressed entry can inflate without bound)")
    if sum(i.file_size for i in infos) > path.stat().st_size:
        raise InputError(f"{path}: refused: its entries claim more bytes than the file holds")
    records = sum("/data/" in i.filename for i in infos)
    if records > MAX_TENSORS:  # each a tensor storage torch.load would build: refused before it does
        raise InputError(f"{path}: refused: {records:,} tensor records, more than the {MAX_TENSORS:,} an fgcloud "
                         "checkpoint may hold")


def load_model(path: str | Path, device: str = "cpu") -> tuple[FGNet, ClassMap, dict]:
    """Rebuild the model stored in ``path`` (strict), in eval mode on ``device``."""
    state = read_checkpoint(path)
    try:
        model = FGNet(FGNetConfig.from_dict(state["config"]))
        model.load_state_dict(state["model"], strict=True)
        class_map = ClassMap.from_dict(state["class_map"])
    except Exception as exc:
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: weights do not fit their stored model config ({message[:200]})") from None
    model.eval().to(device)
    return model, class_map, state


def load_checkpoint(path: str | Path, model: FGNet, strict_head: bool = True) -> None:
    """Load weights into an existing model; with ``strict_head=False`` heads may differ in size."""
    state = read_checkpoint(path)
    weights = state["model"]
    own = model.state_dict()
    if any(not isinstance(v, torch.Tensor) for v in weights.values()):
        raise InputError(f"{path}: not an fgcloud FG-Net weights file (a weight that is not a tensor)")
    if not strict_head:
        weights = {k: v for k, v in weights.items()
                   if not (k.startswith(HEAD_PREFIXES) and own.get(k, v).shape != v.shape)}
    wrong = [k for k, v in weights.items() if k in own and own[k].shape != v.shape]
    missing = [k for k in own if k not in weights and not (not strict_head and k.startswith(HEAD_PREFIXES))]
    unexpected = [k for k in weights if k not in own]
    if wrong or missing or unexpected:
        what = (f"{len(wrong)} tensors of another shape (e.g. {wrong[0]})" if wrong else
                f"{len(missing)} missing (e.g. {missing[0]})" if missing else f"{len(unexpected)} unknown ({unexpected[0]})")
        raise InputError(f"{path}: weights do not fit this model's architecture: {what}; the [model] section of "
                         "the config must match the weights' (see the checkpoint's config)")
    model.load_state_dict(weights, strict=strict_head)
