"""A training run's settings (``TrainConfig``) and the TOML file they come from, checked: an unknown table or
key, a wrong type or an impossible value is one line naming the file and the key."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import tomllib

from fgcloud.classes import DEFAULT_CLASS_MAP, ClassMap
from fgcloud.errors import OptionError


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
    #: > 0: a thinned crop's *density* is drawn instead, log-uniform in [decimate_density_min,
    #: decimate_density_max] points per m2 (f = that density / the file's, at most 1), and a file with
    #: fewer than crop_points / f points is thinned whole to f (the crop then holds fewer points, at least
    #: ``data.THIN_FLOOR``): the fraction draw cannot thin a small dense file below crop_points of its points,
    #: so a recipe trained without sparse labelled surveys never saw one (docs/model-selection.md, "D")
    decimate_density_min: float = 0.0
    decimate_density_max: float = 40.0
    #: share of crops (of files whose source labels bridges) that get one deck of the training data pasted in,
    #: with its surroundings (``training.paste``; feature set v3); 0: off
    bridge_paste: float = 0.0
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
    #: sources whose unclassified code holds their vegetation (AHN): unclassified points at least this many
    #: metres above the DTM, in pulses of several returns, are taught as vegetation (0: off; ``load_labelled``)
    unlabelled_vegetation_hag: float = 0.0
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
    for key in ("ambiguous_ground_hag", "unlabelled_vegetation_hag"):
        value = getattr(cfg, key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 100:
            raise OptionError(f"{path}: {key} is a height in metres in [0, 100] (0: off; got {value!r})")
    if not 0 < cfg.label_fraction <= 1:
        raise OptionError(f"--label-fraction must be in (0, 1] (got {cfg.label_fraction})")
    if not (0 <= cfg.decimate <= 1 and 0 < cfg.decimate_min <= 1):
        raise OptionError(f"{path}: decimate must be in [0, 1] and decimate_min in (0, 1] "
                          f"(got {cfg.decimate}, {cfg.decimate_min})")
    if not 0 <= cfg.bridge_paste <= 1:
        raise OptionError(f"{path}: bridge_paste must be in [0, 1] (got {cfg.bridge_paste})")
    lo, hi = cfg.decimate_density_min, cfg.decimate_density_max
    if not (lo == 0 or 0 < lo < hi <= 10_000):
        raise OptionError(f"{path}: decimate_density_min must be 0 (off) or in (0, decimate_density_max), and "
                          f"decimate_density_max at most 10000 points per m2 (got {lo}, {hi})")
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
