"""Checkpoints: weights + model config + class map + metadata in one file.

A checkpoint is read with ``torch.load(weights_only=True)``: only tensors and plain data (dicts,
lists, strings, numbers) are unpickled, so a crafted file cannot run code; anything else is
refused with one line. Loading is strict: the architecture is rebuilt from the config stored in the file, and every
tensor must match. When fine-tuning to a different class count (``strict_head=False``), the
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
    """The checkpoint's contents, unpickled with ``weights_only=True`` (no code can run)."""
    import pickle

    p = Path(path)
    if not p.exists():
        raise InputError(f"{path}: no such weights file")
    if p.is_dir():
        raise InputError(f"{path}: is a directory, not a weights file")
    _check_archive(p)
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise InputError(f"{path}: refused: the file holds Python objects other than tensors and plain data "
                         "(fgcloud never runs code from a weights file)") from None
    except Exception as exc:
        raise InputError(f"{path}: not a readable fgcloud weights file ({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise InputError(f"{path}: not an fgcloud FG-Net weights file (format {found!r}, expected {FORMAT!r})")
    for key in ("model", "config", "class_map"):
        if not isinstance(state.get(key), dict):
            raise InputError(f"{path}: not an fgcloud FG-Net weights file (no {key!r} table)")
    return state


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
