"""Class codes in one place: ASPRS names, the model's class map, and per-source code tables.

A model predicts a few classes (``ClassMap.names``: ground, vegetation, building, water,
bridge); ``ClassMap.codes`` says which ASPRS code of a file is which class in training and
evaluation (codes not listed are ignored: never a negative), and ``write_codes`` what is written
back. Data producers use codes differently, so a training or evaluation file can name a source
table (``SOURCE_CODES``) instead of the ASPRS one:

- ``asprs``: the class map's own codes, which are ASPRS codes (LAS 1.4 R15: 2 ground; 3, 4, 5 vegetation;
  6 building; 9 water; 17 bridge deck; the default map also reads IGN's 67 as building).
- ``ign``: IGN LiDAR HD: the ASPRS codes plus 67 (*divers bâtis*) read as 6 (building); 64 (permanent
  above-ground structure), 65 (artefacts), 66 (virtual points) ignored.
- ``ahn``: AHN (the Netherlands): 1 holds vegetation *and* everything else, so it is ignored
  (never a negative); 26 (civil structure: bridges, viaducts) is read as 17 (bridge deck).
- ``ground``: files whose only reliable label is ground (2): everything else ignored.

Survey sources are read through the class map's ASPRS codes (``AS_ASPRS``), so a custom ``[classes]``
table works with each of them; benchmark datasets' tables (``fgcloud convert``) are matched by class name.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgcloud.errors import OptionError

ASPRS_CLASSES = {
    0: "never classified", 1: "unclassified", 2: "ground", 3: "low vegetation", 4: "medium vegetation",
    5: "high vegetation", 6: "building", 7: "low point (noise)", 8: "model key point / reserved", 9: "water",
    10: "rail", 11: "road surface", 12: "overlap / reserved", 13: "wire guard", 14: "wire conductor",
    15: "transmission tower", 16: "wire connector", 17: "bridge deck", 18: "high noise",
    64: "IGN: permanent above-ground structure", 65: "IGN: artefact / noise", 66: "IGN: virtual points",
    67: "IGN: miscellaneous built structures",
}


def class_name(code: int) -> str:
    """The ASPRS (or IGN user) name of a classification code."""
    if code in ASPRS_CLASSES:
        return ASPRS_CLASSES[code]
    return "reserved" if code < 64 else "user defined"


@dataclass(frozen=True)
class ClassMap:
    """ASPRS codes <-> model classes. Codes not in ``codes`` are ignored in training/evaluation."""

    names: tuple[str, ...]
    codes: dict[int, int]  # ASPRS code -> model class
    write_codes: tuple[int, ...]  # model class -> ASPRS code written on output

    def to_model(self, classification: np.ndarray) -> np.ndarray:
        lut = np.full(256, -1, dtype=np.int64)
        for code, cls in self.codes.items():
            lut[code] = cls
        return lut[np.asarray(classification, dtype=np.int64) & 0xFF]

    def to_asprs(self, model_class: np.ndarray) -> np.ndarray:
        return np.asarray(self.write_codes, dtype=np.uint8)[model_class]

    def to_dict(self) -> dict:
        return {"names": list(self.names), "codes": {str(k): v for k, v in self.codes.items()},
                "write_codes": list(self.write_codes)}

    @classmethod
    def from_dict(cls, d: dict) -> ClassMap:
        """A class map from plain data (a checkpoint, a config), checked: every code 0..255, every
        class index in range, one written code per class."""
        names = tuple(str(n) for n in d["names"])
        codes = {int(k): int(v) for k, v in d["codes"].items()}
        write_codes = tuple(int(c) for c in d["write_codes"])
        if not names:
            raise ValueError("a class map needs at least one class name")
        if len({n.lower() for n in names}) != len(names):
            raise ValueError(f"class names must differ (ignoring case): {', '.join(names)}")
        if len(write_codes) != len(names):
            raise ValueError(f"{len(names)} classes but {len(write_codes)} written codes")
        if any(not 0 <= c <= 255 for c in list(codes) + list(write_codes)):
            raise ValueError("class codes must be 0..255")
        if any(not 0 <= v < len(names) for v in codes.values()):
            raise ValueError(f"class indices must be 0..{len(names) - 1}")
        return cls(names, codes, write_codes)

    def for_source(self, source: str) -> ClassMap:
        """This map with a data source's own code table (``SOURCE_CODES``) for training/evaluation.

        ``asprs`` is the map itself: its ``codes`` are ASPRS codes (a ``[classes]`` table of a training
        config says which code is which of its classes). A survey source's codes (``AS_ASPRS``) are read
        as the ASPRS codes they stand for, through the map; a benchmark dataset's table is matched to the
        classes by name, ignoring case. A source that labels none of them is an error, not a file whose
        every point is silently ignored."""
        known = class_sources()
        if source not in known:
            raise OptionError(f"unknown class source {source!r}: use one of {', '.join(known)}")
        if source == "asprs":
            return self
        if source in AS_ASPRS:  # a survey's codes: read as the ASPRS codes they stand for, through this map
            codes = {code: self.codes[asprs] for code, asprs in AS_ASPRS[source].items() if asprs in self.codes}
        else:  # a benchmark dataset's table names its classes: matched to this map's by name
            index = {name.lower(): i for i, name in enumerate(self.names)}
            codes = {code: index[name.lower()] for code, name in known[source].items() if name.lower() in index}
        if not codes:
            raise OptionError(f"class source {source!r} labels {', '.join(sorted(set(known[source].values())))}: "
                              f"none of them is one of the model's classes ({', '.join(self.names)})")
        return ClassMap(self.names, codes, self.write_codes)


#: ground (2), vegetation (3, 4, 5), building (6, IGN 67), water (9), bridge deck (17)
DEFAULT_CLASS_MAP = ClassMap(
    names=("ground", "vegetation", "building", "water", "bridge"),
    codes={2: 0, 3: 1, 4: 1, 5: 1, 6: 2, 67: 2, 9: 3, 17: 4},
    write_codes=(2, 5, 6, 9, 17),
)

_ASPRS = {2: "ground", 3: "vegetation", 4: "vegetation", 5: "vegetation", 6: "building", 9: "water", 17: "bridge"}
SOURCE_CODES: dict[str, dict[int, str]] = {
    "asprs": _ASPRS,
    "ign": {**_ASPRS, 67: "building"},
    "ahn": {2: "ground", 6: "building", 9: "water", 26: "bridge"},
    "ground": {2: "ground"},
}


#: the survey sources' codes as the ASPRS codes they stand for (``ClassMap.for_source`` reads them through the
#: map's own ASPRS codes, so a custom ``[classes]`` table works with every source); a code not listed is ignored
AS_ASPRS: dict[str, dict[int, int]] = {
    "ign": {**{code: code for code in range(64)}, 67: 6},  # ASPRS, and 67 (divers bâtis) as building
    "ahn": {2: 2, 6: 6, 9: 9, 26: 17},
    "ground": {2: 2},
}


def class_sources() -> dict[str, dict[int, str]]:
    """Every class source: the survey ones above, then the benchmark datasets that ``fgcloud convert`` writes
    (``fgcloud.datasets``: semantickitti, s3dis, ...), imported only when asked for."""
    from fgcloud.datasets import source_codes

    return {**SOURCE_CODES, **source_codes()}


#: ASPRS LAS 1.4 leaves codes 64-255 "user definable": a producer's own classes (IGN LiDAR HD: 64-67, artefacts,
#: virtual points, other buildings), whose meaning no stage can know, so none overwrites them by default
USER_CODES = tuple(range(64, 256))


def parse_codes(text: str | None, option: str = "--keep-classes") -> tuple[int, ...]:
    """Class codes from an option's comma-separated text (``"2,6"``, with ranges: ``"7,18,64-255"``); () for None
    (not given) or ``"none"``. An empty text is refused: ``--keep-classes "$CODES"`` with CODES unset would drop a
    safeguard unseen."""
    if text is None or text.strip().lower() == "none":
        return ()
    if not text.strip():
        raise OptionError(f"{option} '': empty; give class codes (e.g. 7,18 or 64-255) or 'none'")
    out: list[int] = []
    try:
        for part in (c.strip() for c in text.split(",")):
            if not part:  # "$A,$B" with both unset, or a stray comma: a code missing, not "no code"
                raise OptionError(f"{option} {text!r}: an empty item between commas; give class codes (e.g. 7,18 "
                                  "or 64-255) or 'none'")
            low, dash, high = part.partition("-")
            if not all(p.strip().isascii() and p.strip().isdigit() for p in ((low, high) if dash else (part,))):
                raise ValueError(part)  # int() reads '١٧' and '１７' too: codes are ASCII digits
            first, last = (int(low), int(high)) if dash else (int(part), int(part))
            if first > last:
                raise OptionError(f"{option} {text!r}: range {part} runs backwards (write {last}-{first})")
            out += range(first, last + 1)
    except ValueError:
        raise OptionError(f"{option} must be comma-separated class codes or ranges such as 64-255 (got {text!r})") \
            from None
    if any(not 0 <= c <= 255 for c in out):
        raise OptionError(f"{option} codes must be 0-255 (got {text!r})")
    return tuple(out)
