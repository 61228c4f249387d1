"""Checkpoints: weights + model config + class map + metadata in one file.

Loading is strict: the architecture is rebuilt from the config stored in the file, and every
tensor must match. When fine-tuning to a different class count (``strict_head=False``), the
classification layers (per-stage heads, fusion, scene head) are left freshly initialised and
every other tensor must match.
"""

from __future__ import annotations

from pathlib import Path

import torch

from fgcloud.errors import InputError
from fgcloud.inference.predict import ClassMap
from fgcloud.models.fgnet import FGNet, FGNetConfig

HEAD_PREFIXES = ("heads.", "fuse.", "scene_head.")
FORMAT = "fgcloud-fgnet-1"


def save_checkpoint(path: Path, model: FGNet, class_map: ClassMap, meta: dict, optimizer=None) -> None:
    state = {"format": FORMAT, "model": model.state_dict(), "config": model.cfg.to_dict(),
             "class_map": class_map.to_dict(), **meta}
    if optimizer is not None:
        state["optimizer"] = optimizer.state_dict()
    tmp = Path(path).with_suffix(".part")
    torch.save(state, tmp)
    tmp.replace(path)


def read_checkpoint(path: str | Path) -> dict:
    p = Path(path)
    if not p.exists():
        raise InputError(f"{path}: no such weights file")
    try:
        state = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise InputError(f"{path}: not a readable fgcloud weights file ({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise InputError(f"{path}: not an fgcloud FG-Net weights file (format {state.get('format') if isinstance(state, dict) else '?'})")
    return state


def load_model(path: str | Path, device: str = "cpu") -> tuple[FGNet, ClassMap, dict]:
    """Rebuild the model stored in ``path`` (strict), in eval mode on ``device``."""
    state = read_checkpoint(path)
    model = FGNet(FGNetConfig.from_dict(state["config"]))
    model.load_state_dict(state["model"], strict=True)
    model.eval().to(device)
    return model, ClassMap.from_dict(state["class_map"]), state


def load_checkpoint(path: str | Path, model: FGNet, strict_head: bool = True) -> None:
    """Load weights into an existing model; with ``strict_head=False`` heads may differ in size."""
    state = read_checkpoint(path)
    weights = state["model"]
    if not strict_head:
        own = model.state_dict()
        weights = {k: v for k, v in weights.items()
                   if not (k.startswith(HEAD_PREFIXES) and own.get(k, v).shape != v.shape)}
        missing, unexpected = model.load_state_dict(weights, strict=False)
        bad = [k for k in missing if not k.startswith(HEAD_PREFIXES)] + list(unexpected)
        if bad:
            raise InputError(f"{path}: weights do not fit the model: {', '.join(bad[:5])}")
    else:
        model.load_state_dict(weights, strict=True)
