"""``fgcloud train``: crops of labelled files, augmentation, Adam, per-epoch validation, checkpoints.

A step takes one crop (the ``crop_points`` points nearest in xy to a random centre of a random
training file, as RandLA-Net/KPConv do), augments it (rotation about z, or all axes; scaling in
[0.85, 1.15]; jitter), prepares the network input on the CPU and takes one Adam step. The
Gumbel temperature anneals from tau_start to tau_end over the run. Validation runs every
epoch through the same tiled inference path as ``segment`` and ``evaluate``.

Checkpoints (``last.pt``, ``best.pt``) hold the weights, the model config, the class map, the
resolved training config, the optimiser state and the metrics: training resumes from
``last.pt`` and a checkpoint is a complete, self-describing model file.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import tomllib

from fgcloud.classes import DEFAULT_CLASS_MAP, ClassMap
from fgcloud.errors import InputError, OptionError
from fgcloud.io import open_cloud
from fgcloud.models.inputs import intensity_scale
from fgcloud.tiling.tiled import BLOCK_DTYPE, metric_factors, to_block


@dataclass(frozen=True)
class TrainConfig:
    train: tuple[str, ...]
    val: tuple[str, ...] = ()
    #: file -> class source (``fgcloud.classes.SOURCE_CODES``: asprs, ign, ahn, ground); others: asprs
    sources: dict = field(default_factory=dict)
    model: str = "fgnet-v0"
    model_overrides: dict = field(default_factory=dict)
    class_map: dict = field(default_factory=lambda: DEFAULT_CLASS_MAP.to_dict())
    epochs: int = 10
    steps_per_epoch: int = 100
    crop_points: int = 16_384
    batch_crops: int = 1  # crops merged into one step (BatchNorm statistics over several places)
    lr: float = 2e-3
    lr_final: float = 1e-4
    weight_decay: float = 0.0
    rotation: str = "z"  # or "all" (the paper's all-axes rotation)
    scale: tuple[float, float] = (0.85, 1.15)
    jitter: float = 0.01
    label_fraction: float = 1.0
    #: share of crops thinned to a lower density: such a crop keeps a random fraction f of its points,
    #: f log-uniform in [decimate_min, 1], over an area 1/f times larger (same crop_points)
    decimate: float = 0.0
    decimate_min: float = 0.02
    #: average the weights (and BatchNorm statistics) of the last this many epochs into swa.pt
    #: (0: off); the averaged model is validated like an epoch
    swa_epochs: int = 0
    file_sampling: str = "uniform"  # or "size": pick training files in proportion to their points
    #: per training file (path -> factor, from ``{path = ..., weight = 4}``): how much more often its crops
    #: are drawn, in either file sampling and with ``centres = "class"`` (default 1)
    weights: dict = field(default_factory=dict)
    #: crop centres: "point" (a random labelled point of the chosen file) or "class" (a class first,
    #: by ``centres_power``, then one of its points: rare classes such as bridges and water are seen
    #: far more often than their share of points)
    centres: str = "point"
    #: with centres = "class": a class is drawn with probability proportional to its point count to
    #: this power (0: uniform over the classes, 1: as often as its points)
    centres_power: float = 0.5
    class_weights: str = "sqrt_inv"  # CE weights ~ 1/sqrt(class share), capped; or "none"
    #: input-channel dropout, per crop: returns set to a single return (a single-return sensor),
    #: intensity zeroed (a sensor without it), intensity scaled by a log-uniform factor in [1/2, 2]
    single_return: float = 0.0
    intensity_drop: float = 0.0
    intensity_jitter: float = 0.0
    #: SMRF parameters of the DTM behind the "hag" feature of feature set v3 (GroundConfig fields)
    ground: dict = field(default_factory=dict)
    #: files with no low-vegetation class (no ASPRS 3; AHN, ground-filter sources): their ground labels
    #: more than this many metres above the DTM are ignored, not taught as ground. A ground filter's
    #: "ground" holds the low vegetation such a file cannot label (0: off)
    ambiguous_ground_hag: float = 0.0
    progress_s: float = 30.0  # a progress line at least this often, terminal or not
    val_every: int = 1  # validate every this many epochs (and after the last)
    seed: int = 0
    threads: int = 0  # torch threads; 0 = torch's default
    out_dir: str = "runs/train"

    def to_dict(self) -> dict:
        return asdict(self)

    def source(self, path: str) -> str:
        return self.sources.get(path, "asprs")


def load_config(path: Path, overrides: dict | None = None) -> TrainConfig:
    """Read a TOML training config; relative data paths are relative to the config file."""
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise OptionError(f"{path}: cannot read training config ({exc})") from None
    _check_keys(raw, path)
    data = raw.get("data", {})
    base = path.parent

    sources: dict[str, str] = {}
    weights: dict[str, float] = {}

    def paths(key):
        """Entries are paths, or tables {path = ..., source = "ahn"} (the file's own class codes)."""
        out = []
        for entry in data.get(key, []):
            p = entry.get("path") if isinstance(entry, dict) else entry
            if not isinstance(p, str):
                raise OptionError(f"{path}: [data] {key}: each entry is a path or {{path = ..., source = ...}}")
            full = str((base / p).resolve()) if not Path(p).is_absolute() else p
            if isinstance(entry, dict) and "source" in entry:
                sources[full] = str(entry["source"])
            if isinstance(entry, dict) and "weight" in entry:
                w = entry["weight"]
                if key != "train" or not isinstance(w, (int, float)) or isinstance(w, bool) or not 0 < w <= 1000:
                    raise OptionError(f"{path}: [data] {key}: {p}: weight must be a number in (0, 1000] on a train "
                                      f"file (got {w!r})")
                weights[full] = float(w)
            out.append(full)
        return tuple(out)

    kw = dict(raw.get("train", {}))
    if "scale" in kw:
        kw["scale"] = tuple(kw["scale"])
    model = raw.get("model", {})
    classes = raw.get("classes")
    try:
        train_paths, val_paths = paths("train"), paths("val")
        cfg = TrainConfig(train=train_paths, val=val_paths, sources=sources, weights=weights,
                          model=model.get("name", "fgnet-v0"),
                          model_overrides={k: (tuple(v) if isinstance(v, list) else v)
                                           for k, v in model.items() if k != "name"},
                          class_map=classes or DEFAULT_CLASS_MAP.to_dict(), **kw)
    except TypeError as exc:
        raise OptionError(f"{path}: unknown training option ({exc})") from None
    if not Path(cfg.out_dir).is_absolute():  # like the data paths: relative to the config file
        cfg = replace(cfg, out_dir=str((base / cfg.out_dir).resolve()))
    if overrides:
        cfg = replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    if not cfg.train:
        raise OptionError(f"{path}: [data] train lists no files")
    overlap = set(cfg.train) & set(cfg.val)
    if overlap and not raw.get("data", {}).get("allow_overlap", False):
        raise OptionError(f"{path}: {sorted(overlap)[0]} is in both train and val (set [data] allow_overlap = true "
                          "for a smoke test)")
    from fgcloud.classes import class_sources
    from fgcloud.ground.dtm import GroundConfig

    known = class_sources()
    for file, source in cfg.sources.items():
        if source not in known:
            raise OptionError(f"{path}: {file}: unknown class source {source!r} (use {', '.join(known)})")
    _check_model(cfg, path, len(checked_class_map(cfg, f"{path}: ").names))
    _check_numbers(cfg, path)
    if cfg.centres not in ("point", "class"):
        raise OptionError(f"{path}: centres must be 'point' or 'class' (got {cfg.centres!r})")
    for name in ("single_return", "intensity_drop", "intensity_jitter"):
        if not 0 <= getattr(cfg, name) <= 1:
            raise OptionError(f"{path}: {name} is a probability in [0, 1] (got {getattr(cfg, name)})")
    try:
        GroundConfig(**cfg.ground)
    except TypeError as exc:
        raise OptionError(f"{path}: [train] ground: {exc}") from None
    if (isinstance(cfg.ambiguous_ground_hag, bool) or not isinstance(cfg.ambiguous_ground_hag, (int, float))
            or not 0 <= cfg.ambiguous_ground_hag <= 100):
        raise OptionError(f"{path}: ambiguous_ground_hag is a height in metres in [0, 100] (0: off; got "
                          f"{cfg.ambiguous_ground_hag!r})")
    if not 0 < cfg.label_fraction <= 1:
        raise OptionError(f"--label-fraction must be in (0, 1] (got {cfg.label_fraction})")
    if not (0 <= cfg.decimate <= 1 and 0 < cfg.decimate_min <= 1):
        raise OptionError(f"{path}: decimate must be in [0, 1] and decimate_min in (0, 1] "
                          f"(got {cfg.decimate}, {cfg.decimate_min})")
    return cfg


#: the tables of a training config; [data]'s keys and those of one of its file entries
TABLES = ("data", "train", "model", "classes")
DATA_KEYS = ("train", "val", "allow_overlap")
ENTRY_KEYS = ("path", "source", "weight")
CLASSES_KEYS = ("names", "codes", "write_codes")
#: TrainConfig fields that [train] does not set: they come from [data], [model] and [classes]
_NOT_TRAIN = frozenset({"train", "val", "sources", "weights", "model", "model_overrides", "class_map"})
#: [train] options that take one of a few words
CHOICES = {"rotation": ("z", "all"), "file_sampling": ("uniform", "size"), "centres": ("point", "class"),
           "class_weights": ("sqrt_inv", "none")}


def _unknown(where: str, key: str, valid) -> OptionError:
    """An unknown key, with the nearest valid one when it looks like a typo, and the valid ones."""
    import difflib

    near = difflib.get_close_matches(key, list(valid), n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    return OptionError(f"{where} {key}: unknown key{hint}; valid: {', '.join(valid)}")


def _kind(value) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            dict: "a table"}.get(type(value), type(value).__name__)


def _check_keys(raw: dict, path: Path) -> None:
    """Every table and key of a training config is known and of the right type, before anything is built:
    a typo (``epochz``, ``[trian]``) or a wrong type (``scale = 3``, ``out_dir = 5``) is one line naming the
    file and the key, not a silently ignored option or a traceback. [model]'s keys are checked against the
    model's fields (``_check_model``) and [train]'s numbers against their ranges (``_check_numbers``)."""
    from dataclasses import MISSING, fields

    from fgcloud.limits import RANGES

    for key, value in raw.items():
        if key not in TABLES:
            raise _unknown(f"{path}:", f"[{key}]" if isinstance(value, dict) else key, [f"[{t}]" for t in TABLES])
        if not isinstance(value, dict):
            raise OptionError(f"{path}: {key} = {value!r}: a table ([{key}]) is needed, not {_kind(value)}")
    data = raw.get("data", {})
    for key in data:
        if key not in DATA_KEYS:
            raise _unknown(f"{path}: [data]", key, DATA_KEYS)
    for key in ("train", "val"):
        if key in data and not isinstance(data[key], list):
            raise OptionError(f"{path}: [data] {key} = {data[key]!r}: a list of paths is needed, not {_kind(data[key])}")
        for entry in data.get(key, []):
            for k in entry if isinstance(entry, dict) else ():
                if k not in ENTRY_KEYS:
                    raise _unknown(f"{path}: [data] {key}: {entry.get('path', entry)!r}:", k, ENTRY_KEYS)
    for key in raw.get("classes", {}):
        if key not in CLASSES_KEYS:
            raise _unknown(f"{path}: [classes]", key, CLASSES_KEYS)
    if not isinstance(data.get("allow_overlap", False), bool):
        raise OptionError(f"{path}: [data] allow_overlap = {data['allow_overlap']!r}: true or false is needed")
    defaults = {f.name: (f.default if f.default is not MISSING else f.default_factory())  # type: ignore[misc]
                for f in fields(TrainConfig) if f.name not in _NOT_TRAIN}
    for key, value in raw.get("train", {}).items():
        if key not in defaults:
            raise _unknown(f"{path}: [train]", key, sorted(defaults))
        default, where = defaults[key], f"{path}: [train] {key} = {value!r}:"
        if isinstance(default, str):
            if not isinstance(value, str):
                raise OptionError(f"{where} a string is needed, not {_kind(value)}")
            if key in CHOICES and value not in CHOICES[key]:
                raise OptionError(f"{where} unknown; valid: {', '.join(CHOICES[key])}")
        elif isinstance(default, tuple):
            if (not isinstance(value, list) or len(value) != len(default)
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
                raise OptionError(f"{where} a list of {len(default)} numbers is needed (default {list(default)})")
        elif isinstance(default, dict):
            if not isinstance(value, dict):
                raise OptionError(f"{where} a table is needed, not {_kind(value)}")
        elif key in RANGES["train"]:
            pass  # type and range together, with the range in the message (_check_numbers)
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise OptionError(f"{where} {'an integer' if isinstance(default, int) else 'a number'} is needed, "
                              f"not {_kind(value)}")


def _check_model(cfg: TrainConfig, path: Path, num_classes: int) -> None:
    """[model] builds a model: the name is registered, its fields exist and are in their ranges."""
    from dataclasses import fields

    from fgcloud.models.fgnet import MODELS, FGNetConfig

    if cfg.model not in MODELS:
        raise OptionError(f"{path}: [model] name = {cfg.model!r}: unknown; valid: {', '.join(sorted(MODELS))}")
    known = {f.name for f in fields(FGNetConfig)} - {"in_features", "num_classes"}
    defaults = {f.name: f.default for f in fields(FGNetConfig)}
    for key, value in cfg.model_overrides.items():
        if key not in known:
            raise OptionError(f"{path}: [model] {key}: no such model field (fields: {', '.join(sorted(known))})")
        default, shown = defaults[key], list(value) if isinstance(value, tuple) else value
        if isinstance(default, tuple) and not isinstance(value, tuple):  # lists were made tuples above
            raise OptionError(f"{path}: [model] {key} = {shown!r}: a list is needed, not {_kind(value)}")
        if isinstance(default, (bool, str)) and type(value) is not type(default):
            raise OptionError(f"{path}: [model] {key} = {shown!r}: {_kind(default)} is needed, not {_kind(value)}")
    try:
        replace(MODELS[cfg.model].config, num_classes=num_classes, **cfg.model_overrides)
    except (TypeError, ValueError) as exc:
        raise OptionError(f"{path}: [model] {exc}") from None


def _check_numbers(cfg: TrainConfig, path: Path) -> None:
    """Every number of [train] in its range (``fgcloud.limits``), whole where it counts something."""
    from fgcloud.limits import INTEGERS, RANGES, check_value

    for name, valid in RANGES["train"].items():
        value = getattr(cfg, name)
        whole = isinstance(value, int) and not isinstance(value, bool)
        if not (whole or (isinstance(value, float) and name not in INTEGERS)):
            kind = "an integer" if name in INTEGERS else "a number"
            raise OptionError(f"{path}: [train] {name} = {value!r}: {kind} is needed; valid: {valid.describe()}")
        check_value(f"{path}: [train] {name} =", value, valid)


@dataclass
class LabelledCloud:
    """A whole labelled file in memory (training files are small), as BLOCK_DTYPE + model labels."""

    name: str
    block: np.ndarray
    labels: np.ndarray
    intensity_scale: float = 1.0  # the file's, as segment computes it (feature set v2)
    hag: np.ndarray | None = None  # height above the file's DTM, metres (feature set v3)
    source: str = "asprs"
    stats: dict = field(default_factory=dict)  # what the file looks like to the model (``domain_stats``)
    ignored_ground: int = 0  # ground labels ignored by ``ambiguous_ground_hag``


def domain_stats(block: np.ndarray, density: float, intensity_scale: float) -> dict:
    """What a file looks like to the model: density, intensity, returns (stored per training file in
    checkpoints; ``segment`` compares every input with them)."""
    nr = block["number_of_returns"]
    return {"points": int(len(block)), "density": float(density), "intensity_scale": float(intensity_scale),
            "intensity_present": bool((block["intensity"] > 0).any()),
            "multi_return": float((nr > 1).mean()) if len(block) else 0.0}


#: ASPRS low vegetation (IGN too): a file holding it tells low plants from ground
LOW_VEGETATION = 3


def checked_class_map(cfg: TrainConfig, where: str = "") -> ClassMap:
    """The config's class map, checked: a valid ``[classes]`` table, and every train and validation file's
    source labelling at least one of its classes (else that file would train or score nothing, silently)."""
    try:
        class_map = ClassMap.from_dict(cfg.class_map)
    except KeyError as exc:
        raise OptionError(f"{where}[classes]: {exc} is missing") from None
    except (ValueError, TypeError, AttributeError) as exc:
        raise OptionError(f"{where}[classes]: {exc}") from None
    for file in cfg.train + cfg.val:
        try:
            class_map.for_source(cfg.source(file))
        except OptionError as exc:
            raise OptionError(f"{where}{file}: {exc}") from None
    return class_map


def load_labelled(path: str, class_map: ClassMap, label_fraction: float = 1.0, seed: int = 0, *,
                  source: str = "asprs", feature_set: str = "v2", ground: dict | None = None,
                  ambiguous_ground_hag: float = 0.0) -> LabelledCloud:
    """A labelled file as training reads it. With ``ambiguous_ground_hag`` > 0, a file without low
    vegetation labels (``LOW_VEGETATION``, or a source whose codes have none: ahn, ground) keeps
    its ground labels only up to that height above its DTM; the ones above are ignored."""
    from fgcloud.ground.dtm import GroundConfig, dtm_of_points, occupied_density
    from fgcloud.models.inputs import DTM_FEATURE_SETS

    cloud = open_cloud(path)
    factors = metric_factors(cloud)
    parts, labels = [], []
    low_vegetation = False
    origin = np.floor(np.asarray(cloud.header.mins) * np.array([factors[0], factors[0], factors[1]]))
    start = 0
    cmap = class_map.for_source(source)
    for rec in cloud.chunks():
        parts.append(to_block(rec, factors, origin, start))
        labels.append(cmap.to_model(np.asarray(rec.classification)))
        low_vegetation |= bool((np.asarray(rec.classification) == LOW_VEGETATION).any())
        start += len(rec)
    block = np.concatenate(parts) if parts else np.empty(0, BLOCK_DTYPE)
    lab = np.concatenate(labels) if labels else np.empty(0, np.int64)
    if label_fraction < 1.0:  # weak supervision: only a random fraction of the labels is seen
        rng = np.random.default_rng(seed)
        hidden = rng.random(len(lab)) >= label_fraction
        lab = np.where(hidden, -1, lab)
    density = occupied_density(block["x"], block["y"]) if len(block) else 0.0
    hag, ignored = None, 0
    ambiguous = (ambiguous_ground_hag > 0 and "ground" in class_map.names
                 and (source in ("ahn", "ground") or not low_vegetation))
    if (feature_set in DTM_FEATURE_SETS or ambiguous) and len(block):
        dtm = dtm_of_points(block["x"], block["y"], block["z"], GroundConfig(**(ground or {})), density=density)
        hag = dtm.height(block["x"], block["y"], block["z"])
        if ambiguous:
            above = (lab == class_map.names.index("ground")) & (hag > ambiguous_ground_hag)
            ignored = int(above.sum())
            lab = np.where(above, -1, lab)
        if feature_set not in DTM_FEATURE_SETS:
            hag = None
    scale = intensity_scale(block["intensity"])
    return LabelledCloud(cloud.name, block, lab, scale, hag, source, domain_stats(block, density, scale), ignored)


def crop_indices(cloud: LabelledCloud, n: int, rng: np.random.Generator, keep: float = 1.0,
                 centre: int | None = None) -> np.ndarray:
    """Indices of the ``n / keep`` points nearest in xy to a centre point (``centre``, else a random
    labelled point; all points if fewer), of which a random ``n`` are kept when ``keep < 1`` (the same
    place at a lower density). Sorted."""
    m = min(len(cloud.block), math.ceil(n / keep))
    if len(cloud.block) <= m:
        sel = np.arange(len(cloud.block))
    else:
        if centre is None:
            valid = np.flatnonzero(cloud.labels >= 0)
            centre = int(rng.choice(valid)) if len(valid) else int(rng.integers(len(cloud.block)))
        c = cloud.block[centre]
        d2 = (cloud.block["x"] - c["x"]) ** 2 + (cloud.block["y"] - c["y"]) ** 2
        sel = np.argpartition(d2, m)[:m]
    if keep < 1.0 and len(sel) > n:
        sel = rng.choice(sel, n, replace=False)
    return np.sort(sel)


def random_crop(cloud: LabelledCloud, n: int, rng: np.random.Generator,
                keep: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A crop's points and labels (``crop_indices``)."""
    sel = crop_indices(cloud, n, rng, keep)
    return cloud.block[sel].copy(), cloud.labels[sel].copy()


class CropSampler:
    """Where the next training crop comes from: a file (uniform or by size) and a centre point, or
    with ``centres = "class"`` a class first (uniform over the classes present in training), then
    a file holding it (by its count there) and one of its points."""

    def __init__(self, clouds: list[LabelledCloud], cfg: TrainConfig, n_classes: int,
                 factors: list[float] | None = None) -> None:
        self.clouds = clouds
        self.cfg = cfg
        self.factors = np.asarray(factors if factors is not None else [1.0] * len(clouds), np.float64)
        weights = np.array([len(c.block) if cfg.file_sampling == "size" else 1.0 for c in clouds], np.float64)
        weights = weights * self.factors
        self.file_weights = weights / weights.sum()
        self.by_class = [[np.flatnonzero(c.labels == k) for c in clouds] for k in range(n_classes)]
        self.present = [k for k in range(n_classes) if any(len(ix) for ix in self.by_class[k])]
        counts = np.array([sum(len(ix) for ix in self.by_class[k]) for k in self.present], np.float64)
        weights = counts ** cfg.centres_power
        self.class_p = weights / weights.sum() if len(weights) else weights

    def draw(self, rng: np.random.Generator) -> tuple[int, int | None]:
        """(file index, centre point index or None for a random labelled point)."""
        if self.cfg.centres == "class" and self.present:
            k = self.present[int(rng.choice(len(self.present), p=self.class_p))]
            counts = np.array([len(ix) for ix in self.by_class[k]], np.float64) * self.factors
            f = int(rng.choice(len(self.clouds), p=counts / counts.sum()))
            ix = self.by_class[k][f]
            return f, int(ix[int(rng.integers(len(ix)))])
        return int(rng.choice(len(self.clouds), p=self.file_weights)), None


def drop_channels(block: np.ndarray, cfg: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """Input-channel dropout (in place on a crop's copy): what other sensors do not give."""
    if cfg.single_return and rng.random() < cfg.single_return:
        block["return_number"] = 1
        block["number_of_returns"] = 1
    if cfg.intensity_drop and rng.random() < cfg.intensity_drop:
        block["intensity"] = 0
    elif cfg.intensity_jitter and rng.random() < cfg.intensity_jitter:
        factor = math.exp(rng.uniform(math.log(0.5), math.log(2.0)))
        block["intensity"] = np.clip(np.round(block["intensity"] * factor), 0, 65535).astype(np.uint16)
    return block


def crop_keep(cfg: TrainConfig, rng: np.random.Generator) -> float:
    """The kept fraction of the next training crop: 1, or with probability ``cfg.decimate`` a
    log-uniform draw in [decimate_min, 1]."""
    if cfg.decimate <= 0 or rng.random() >= cfg.decimate:
        return 1.0
    return float(math.exp(rng.uniform(math.log(cfg.decimate_min), 0.0)))


def augment(block: np.ndarray, cfg: TrainConfig, rng: np.random.Generator,
            hag: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Rotation, scaling and jitter of a crop; heights above ground scale with z."""
    xyz = np.stack([block["x"], block["y"], block["z"]], axis=1)
    xyz -= xyz.mean(axis=0)
    if cfg.rotation == "all":
        q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        rot = q * np.sign(np.linalg.det(q))
    else:
        a = rng.uniform(0, 2 * math.pi)
        rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    scale = rng.uniform(*cfg.scale)
    xyz = xyz @ rot.T * scale + rng.normal(0, cfg.jitter, size=xyz.shape)
    out = block.copy()
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return out, (hag * scale if hag is not None else None)


class ProgressLog:
    """A progress line at least every ``every`` seconds (epoch, step, loss, points/s, ETA), whether or
    not stderr is a terminal: long CPU runs are watched through log files."""

    def __init__(self, log: Callable[[str], None], every: float, total_steps: int, done_steps: int) -> None:
        self.log, self.every = log, every
        self.total, self.start_done = total_steps, done_steps
        self.t0 = self.last = time.perf_counter()
        self.points = 0

    def step(self, epoch: int, epochs: int, step: int, steps: int, loss: float, points: int, done: int) -> None:
        self.points += points
        now = time.perf_counter()
        if now - self.last < self.every:
            return
        self.last = now
        rate = (done - self.start_done) / max(now - self.t0, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        self.log(f"epoch {epoch + 1}/{epochs} step {step + 1}/{steps} loss {loss:.4f} "
                 f"{self.points / (now - self.t0):,.0f} points/s elapsed {_minutes(now - self.t0)} ETA {_minutes(eta)}")


def _minutes(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    return f"{seconds / 60:.0f} min" if seconds >= 90 else f"{seconds:.0f} s"


def _rng_state(rng: np.random.Generator, gen) -> dict:
    import torch

    return {"numpy": rng.bit_generator.state, "torch_generator": gen.get_state(), "torch_global": torch.get_rng_state()}


def _set_rng_state(rng: np.random.Generator, gen, state: dict) -> None:
    import torch

    rng.bit_generator.state = state["numpy"]
    gen.set_state(state["torch_generator"])
    torch.set_rng_state(state["torch_global"])


def validate(model, class_map: ClassMap, cfg: TrainConfig, device: str = "cpu") -> dict:
    """Scores on the validation files, each through its own class source, per file and pooled."""
    from fgcloud.evaluation.metrics import evaluate_clouds

    clouds = [open_cloud(p) for p in cfg.val]
    try:
        return evaluate_clouds(model, class_map, clouds, sources=[cfg.source(p) for p in cfg.val], ground=cfg.ground,
                               device=device)
    finally:
        for c in clouds:
            c.close()


def _val_metrics(res: dict) -> dict:
    per_file = {f["file"]: round(f["miou"], 4) if f["miou"] == f["miou"] else None for f in res.get("files", [])}
    miou = [f["miou"] for f in res.get("files", []) if f["miou"] == f["miou"]]
    return {"val_miou": res["miou"], "val_oa": res["oa"], "val_per_class": res["per_class"],
            "val_file_miou": per_file, "val_mean_file_miou": float(np.mean(miou)) if miou else float("nan")}


def domain_summary(stats: list[dict]) -> dict:
    """The range of what the training files looked like (``segment`` warns outside it)."""
    if not stats:
        return {}
    return {"density": [min(s["density"] for s in stats), max(s["density"] for s in stats)],
            "intensity_present": any(s["intensity_present"] for s in stats),
            "multi_return": [min(s["multi_return"] for s in stats), max(s["multi_return"] for s in stats)]}


def train(cfg: TrainConfig, *, init: str | None = None, resume: bool = False, force: bool = False,
          device: str = "cpu", log: Callable[[str], None] = print) -> dict:
    """Run a training; returns the final metrics. Writes checkpoints to ``cfg.out_dir``.

    ``last.pt`` is written after every epoch with the optimiser, the random generators' states
    and the SWA sums, so ``resume`` continues exactly where the run stopped.
    """
    import torch

    from fgcloud.models.fgnet import create_model
    from fgcloud.models.inputs import merge, prepare, to_tensors
    from fgcloud.models.losses import fgnet_loss
    from fgcloud.models.weights import load_checkpoint, save_checkpoint

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    class_map = checked_class_map(cfg)
    out_dir = Path(cfg.out_dir)
    if not resume and not force and any((out_dir / n).exists() for n in ("last.pt", "final.pt")):
        raise OptionError(f"{out_dir}: holds a training run already; use --resume to continue it or --force to start "
                          "again over it")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = create_model(cfg.model, num_classes=len(class_map.names), **cfg.model_overrides)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_epoch, best, history, swa = 0, -1.0, [], None
    if resume and (out_dir / "last.pt").exists():
        from fgcloud.models.weights import read_checkpoint

        state = read_checkpoint(out_dir / "last.pt")
        if "optimizer" not in state or "epoch" not in state:
            raise InputError(f"{out_dir / 'last.pt'}: not a training checkpoint (no optimiser state); cannot resume")
        load_checkpoint(out_dir / "last.pt", model)
        try:
            opt.load_state_dict(state["optimizer"])
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            raise InputError(f"{out_dir / 'last.pt'}: its optimiser state does not fit this model ({exc})") from None
        start_epoch, best, history = state["epoch"] + 1, state.get("best", -1.0), state.get("history", [])
        if "rng" in state:
            _set_rng_state(rng, gen, state["rng"])
        else:  # checkpoints from before the generators' states were kept
            rng = np.random.default_rng(cfg.seed + start_epoch)
        swa = state.get("swa_sum")
        log(f"resumed from {out_dir / 'last.pt'} at epoch {start_epoch}")
    elif init is not None:  # `--init ""` is an error, not a run from scratch
        from fgcloud.models.pretrained import resolve_weights
        from fgcloud.models.weights import read_checkpoint

        init = resolve_weights(init, "--init")
        theirs = (read_checkpoint(init).get("config") or {}).get("feature_set", "v1")
        if theirs != model.cfg.feature_set:  # same shapes, another meaning of the inputs: refuse
            raise OptionError(f"--init {init}: its weights read feature set {theirs}, the config's model "
                              f"{model.cfg.feature_set}; set [model] feature_set = \"{theirs}\" in the config")
        load_checkpoint(init, model, strict_head=False)
        log(f"initialised from {init}")
    out_dir.mkdir(parents=True, exist_ok=True)  # only once the weights it starts from are known to fit
    model.to(device)
    if resume and (out_dir / "last.pt").exists():  # the optimiser's moments follow the weights
        for st in opt.state.values():
            for k, v in st.items():
                if isinstance(v, torch.Tensor):
                    st[k] = v.to(device)
    t_load = time.perf_counter()
    clouds = [load_labelled(p, class_map, cfg.label_fraction, cfg.seed, source=cfg.source(p),
                            feature_set=model.cfg.feature_set, ground=cfg.ground,
                            ambiguous_ground_hag=cfg.ambiguous_ground_hag) for p in cfg.train]
    log(f"loaded {len(clouds)} training files ({sum(len(c.block) for c in clouds):,} points) in "
        f"{time.perf_counter() - t_load:.0f} s")
    if cfg.ambiguous_ground_hag > 0:
        files = [c for c in clouds if c.ignored_ground]
        log(f"ambiguous_ground_hag {cfg.ambiguous_ground_hag:g} m: {sum(c.ignored_ground for c in files):,} ground "
            f"labels ignored in {len(files)} files without low vegetation labels")
    sampler = CropSampler(clouds, cfg, len(class_map.names), [cfg.weights.get(p, 1.0) for p in cfg.train])
    # the classes each source labels at all (the scene loss must not learn "absent" from silence)
    source_known = {c.source: np.isin(np.arange(len(class_map.names)),
                                      list(class_map.for_source(c.source).codes.values())) for c in clouds}
    class_w = None
    if cfg.class_weights == "sqrt_inv":
        freq = np.bincount(np.concatenate([c.labels[c.labels >= 0] for c in clouds]),
                           minlength=len(class_map.names)).astype(np.float64)
        # 1/sqrt(share), softened (+1%) and capped at 3x the smallest: rare classes (bridge: 0.03% of
        # the points) must not dominate the loss
        share = freq / max(freq.sum(), 1)
        w = 1.0 / np.sqrt(share + 0.01)
        w = np.where(freq > 0, np.minimum(w, 3 * w[freq > 0].min()), 0.0)
        class_w = torch.tensor(w / (w[freq > 0].mean()), dtype=torch.float32, device=device)
        log("class weights: " + ", ".join(f"{n} {v:.2f}" for n, v in zip(class_map.names, class_w.tolist(), strict=True)))
    training_data = [{"file": c.name, "source": c.source, **c.stats} for c in clouds]
    inputs = {"feature_set": model.cfg.feature_set, "ground": cfg.ground, "domain": domain_summary(
        [c.stats for c in clouds])}
    total_steps = cfg.epochs * cfg.steps_per_epoch
    progress = ProgressLog(log, cfg.progress_s, total_steps, start_epoch * cfg.steps_per_epoch)
    t0 = time.perf_counter()
    lr = tau = float("nan")
    for epoch in range(start_epoch, cfg.epochs):
        model.train()
        losses, skipped = [], 0
        for step in range(cfg.steps_per_epoch):
            g = epoch * cfg.steps_per_epoch + step
            frac = g / max(total_steps - 1, 1)
            lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))  # cosine
            for group in opt.param_groups:
                group["lr"] = lr
            tau = model.cfg.tau_start * (model.cfg.tau_end / model.cfg.tau_start) ** frac  # 1.0 -> 0.05
            crops, points = [], 0
            known = np.ones(len(class_map.names), dtype=bool)
            for _ in range(cfg.batch_crops):
                f, centre = sampler.draw(rng)
                cloud = clouds[f]
                sel = crop_indices(cloud, cfg.crop_points, rng, crop_keep(cfg, rng), centre)
                labels = cloud.labels[sel]
                if (labels >= 0).sum() == 0:
                    continue
                block = drop_channels(cloud.block[sel].copy(), cfg, rng)
                block, hag = augment(block, cfg, rng, cloud.hag[sel] if cloud.hag is not None else None)
                crops.append(prepare(block, model.cfg.stages, model.cfg.k, model.cfg.ratio, labels,
                                     seed=int(rng.integers(1 << 31)), feature_set=model.cfg.feature_set,
                                     scale=cloud.intensity_scale, hag=hag))
                points += len(block)
                known &= source_known[cloud.source]
            if not crops:
                continue
            batch = to_tensors(merge(crops), device)
            out = model(batch, tau=tau, generator=gen)
            loss, parts = fgnet_loss(out, batch["labels"], model.cfg, class_w, torch.from_numpy(known).to(device))
            if not torch.isfinite(loss):  # never let one bad crop poison the weights
                skipped += 1
                continue
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            losses.append(parts["total"])
            progress.step(epoch, cfg.epochs, step, cfg.steps_per_epoch, float(np.mean(losses[-10:])), points, g + 1)
        metrics = {"epoch": epoch, "loss": float(np.mean(losses)) if losses else float("nan"),
                   "lr": lr, "tau": tau, "seconds": time.perf_counter() - t0, "skipped_steps": skipped}
        if cfg.val and ((epoch + 1) % max(cfg.val_every, 1) == 0 or epoch == cfg.epochs - 1):
            model.eval()
            metrics.update(_val_metrics(validate(model, class_map, cfg, device)))
        if cfg.swa_epochs and epoch >= cfg.epochs - cfg.swa_epochs:
            swa = _accumulate(swa if epoch > cfg.epochs - cfg.swa_epochs else None, model)
        history.append(metrics)
        # best.pt: the best validated epoch (for inspection; the shipped rule uses final.pt), or the
        # lowest loss when there are no validation files
        score = metrics.get("val_miou", -metrics["loss"] if not cfg.val else None)
        improved = score is not None and score == score and score > best
        meta = {"train_config": cfg.to_dict(), "history": history, "epoch": epoch,
                "best": max(best, score) if improved else best, "inputs": inputs, "training_data": training_data}
        save_checkpoint(out_dir / "last.pt", model, class_map, meta, optimizer=opt,
                        extra={"rng": _rng_state(rng, gen), "swa_sum": swa})
        if improved:
            best = score
            save_checkpoint(out_dir / "best.pt", model, class_map, meta)
        log(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in metrics.items()
                        if k not in ("val_per_class", "val_file_miou")}))
        if "val_file_miou" in metrics:
            log("val mIoU per file: " + ", ".join(f"{Path(k).name} {v}" for k, v in metrics["val_file_miou"].items()))
    meta = {"train_config": cfg.to_dict(), "history": history, "epoch": cfg.epochs - 1, "best": best,
            "inputs": inputs, "training_data": training_data}
    save_checkpoint(out_dir / "final.pt", model, class_map, meta)
    if cfg.swa_epochs and swa is not None:
        _save_average(model, swa, cfg, class_map, history, out_dir / "swa.pt", log, meta)
    (out_dir / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    return {"history": history, "best": best}


def _accumulate(acc: dict | None, model) -> dict:
    """Running sums of the model's floating-point state (weights and BatchNorm statistics)."""
    state = model.state_dict()
    if acc is None:
        return {"n": 1, "sum": {k: v.detach().clone().double() for k, v in state.items() if v.is_floating_point()}}
    for k, v in acc["sum"].items():
        v += state[k].detach().double()
    acc["n"] += 1
    return acc


def _save_average(model, swa: dict, cfg: TrainConfig, class_map: ClassMap, history: list, path: Path,
                  log: Callable[[str], None], meta: dict) -> None:
    """Write the average of the accumulated epochs to ``path`` (the model itself is restored)."""
    import copy

    from fgcloud.models.weights import save_checkpoint

    avg = copy.deepcopy(model)
    state = avg.state_dict()
    for k, v in swa["sum"].items():
        state[k].copy_((v / swa["n"]).to(state[k].dtype))
    avg.eval()
    info = {"epochs_averaged": swa["n"]}
    if cfg.val:
        info.update(_val_metrics(validate(avg, class_map, cfg)))
    save_checkpoint(path, avg, class_map, {**meta, "swa": info})
    log(json.dumps({"swa": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in info.items()
                            if k not in ("val_per_class", "val_file_miou")}}))
