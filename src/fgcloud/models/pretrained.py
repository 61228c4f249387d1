"""Shipped weights, by name, beside the architecture they are for (timm-style: model -> default
weights with their card's facts). ``--weights`` takes one of these names or a file."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path


@dataclass(frozen=True)
class Pretrained:
    """What a shipped weights file is, without opening it."""

    name: str
    arch: str  # a name of fgcloud.models.fgnet.MODELS
    file: str  # inside the fgcloud.weights package
    feature_set: str
    classes: tuple[str, ...]
    trained_on: str
    card: str = "weights/README.md"

    def path(self) -> Path:
        return Path(str(resources.files("fgcloud.weights").joinpath(self.file)))


PRETRAINED = {
    "fgnet-v0-ign": Pretrained("fgnet-v0-ign", "fgnet-v0", "fgnet-v0-ign.pt", "v2",
                               ("ground", "vegetation", "building", "water", "bridge"),
                               "IGN LiDAR HD tiles (France), 8-39 pt/m2"),
    "fgnet-v0-ign-dtm": Pretrained("fgnet-v0-ign-dtm", "fgnet-v0", "fgnet-v0-ign-dtm.pt", "v3",
                                   ("ground", "vegetation", "building", "water", "bridge"),
                                   "IGN LiDAR HD tiles (France), 8-39 pt/m2, with the height above the SMRF DTM"),
    "fgnet-v0-multi": Pretrained("fgnet-v0-multi", "fgnet-v0", "fgnet-v0-multi.pt", "v3",
                                 ("ground", "vegetation", "building", "water", "bridge"),
                                 "29 labelled ALS files from eight countries (France, the Netherlands, the US, "
                                 "Denmark, Canada, Australia, Poland, Afghanistan), 0.1-39 pt/m2"),
    "fgnet-v0-multi-rf": Pretrained("fgnet-v0-multi-rf", "fgnet-v0", "fgnet-v0-multi-rf.pt", "v3",
                                    ("ground", "vegetation", "building", "water", "bridge"),
                                    "fgnet-v0-multi's network and a random forest on its inputs, fitted on the same "
                                    "29 files; each point's probabilities are their mean"),
}
#: chosen by transfer: the leave-one-country-out folds (docs/model-selection.md, benchmarks/results/loco_forest.json)
DEFAULT = "fgnet-v0-multi-rf"


def is_default(path: str | Path) -> bool:
    """Whether ``path`` holds the shipped default's checkpoint or its shipped ONNX export, byte for byte (what turns
    the deck rule on by default: docs/model-selection.md, "B2"): the file itself, a link to it or a copy."""
    from fgcloud.io.provenance import sha256_of

    try:
        size = Path(path).stat().st_size
    except OSError:
        return False
    pt = PRETRAINED[DEFAULT].path()
    for shipped in (pt, pt.with_suffix(".onnx")):
        try:
            if shipped.stat().st_size != size:
                continue
            if sha256_of(path) == sha256_of(shipped):
                return True
        except OSError:
            continue
    return False


def resolve_weights(name_or_path: str | None, option: str = "--weights") -> str:
    """A registered name (or None: the default) as its file in the installed package; else the path.
    ``option`` names the option the value came from, in errors."""
    if name_or_path is None:
        return str(PRETRAINED[DEFAULT].path())
    if name_or_path in PRETRAINED:
        return str(PRETRAINED[name_or_path].path())
    if not name_or_path.strip():  # `-w ""`, `-w "$UNSET"`: not the current folder
        from fgcloud.errors import OptionError

        raise OptionError(f"{option} is empty: give a weights file or a shipped model's name ({', '.join(PRETRAINED)})")
    if name_or_path and not Path(name_or_path).suffix and "/" not in name_or_path and not Path(name_or_path).exists():
        from fgcloud.errors import InputError

        raise InputError(f"{name_or_path}: no such weights file, and not a shipped model's name "
                         f"({', '.join(PRETRAINED)})")
    return name_or_path
