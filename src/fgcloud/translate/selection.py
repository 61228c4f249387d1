"""Which points a translate keeps: classes, returns and value ranges, one boolean mask per chunk.

The three selections are ANDed. ``--range`` takes PDAL's ``filters.range`` syntax, so a PDAL user's
expression works as typed: ``Dim[lo:hi]`` (``[``/``]`` inclusive, ``(``/``)`` exclusive, an empty
bound is open), ``Dim![lo:hi]`` keeps the points outside, several ranges are separated by commas;
ranges of one dimension are ORed, of different dimensions ANDed (``Z[0:100],Classification[2:2]``).
A dimension is named as PDAL or laspy names it, in any case (``ReturnNumber``, ``return_number``,
``Z``, an extra dimension's own name); X, Y and Z are the scaled coordinates.

Returns: ``first`` is return number 1, ``last`` the return whose number equals the number of
returns, ``only`` a single-return pulse, ``N`` return number N. A return of unknown number (0, in
files that do not record returns) counts as first, last and only, as in ``ground``'s last-return
rule (ground/stage.py), so such a file is not emptied by ``--returns last``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import laspy
import numpy as np

from fgcloud.errors import OptionError

RETURN_WORDS = ("first", "last", "only")
_RANGE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_ ]*?)\s*(!?)\s*([\[(])\s*([^:\])]*)\s*:\s*([^\])]*)\s*([\])])\s*$")


@dataclass(frozen=True)
class Range:
    """One ``Dim[lo:hi]`` term."""

    dimension: str  # as the user wrote it
    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False
    negate: bool = False

    def mask(self, values: np.ndarray) -> np.ndarray:
        lo = values > self.lo if self.lo_open else values >= self.lo
        hi = values < self.hi if self.hi_open else values <= self.hi
        inside = lo & hi
        return ~inside if self.negate else inside


def _bound(text: str, default: float, expression: str) -> float:
    text = text.strip()
    if not text:
        return default
    try:
        value = float(text)
    except ValueError:
        raise OptionError(f"--range {expression!r}: {text!r} is not a number") from None
    if math.isnan(value):
        raise OptionError(f"--range {expression!r}: a bound is NaN")
    return value


def parse_ranges(text: str | None) -> tuple[Range, ...]:
    """``--range``'s terms (see the module docstring); an empty text selects nothing out."""
    if not text or not text.strip():
        return ()
    out = []
    for term in _split(text):
        m = _RANGE.match(term)
        if not m:
            raise OptionError(f"--range {term!r}: expected DIMENSION[MIN:MAX] (e.g. 'Z[0:100]', "
                              "'Classification![7:7]', 'Intensity(0:]'), several separated by commas")
        name, bang, left, lo, hi, right = m.groups()
        r = Range(name.strip(), _bound(lo, -math.inf, term), _bound(hi, math.inf, term), left == "(", right == ")",
                  bang == "!")
        if r.lo > r.hi:
            raise OptionError(f"--range {term!r}: the minimum {r.lo:g} is above the maximum {r.hi:g}")
        out.append(r)
    return tuple(out)


def _split(text: str) -> list[str]:
    """Commas between terms (a term's own brackets hold none)."""
    terms, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[(":
            depth += 1
        elif ch in "])":
            depth -= 1
        if ch == "," and depth == 0:
            terms.append(cur)
            cur = ""
        else:
            cur += ch
    terms.append(cur)
    return [t for t in terms if t.strip()]


def _snake(name: str) -> str:
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", name.strip()).lower().replace(" ", "_")


def resolve_dimension(name: str, point_format: laspy.PointFormat, source: str, layout=None) -> str:
    """The laspy name of a ``--range`` dimension in ``point_format``, or of one only ``layout`` (io.layout.Layout)
    describes (a later Extra Bytes VLR's: laspy reads the first's); an error lists the valid ones."""
    if name.strip().lower() in ("x", "y", "z"):
        return name.strip().lower()  # laspy's scaled coordinates (X/Y/Z are the stored integers)
    names = list(point_format.dimension_names)
    if layout is not None:
        names = [n for n in names if n != "ExtraBytes" or layout.extra_bytes > layout.described_extra_bytes]
        names += [d.name for d in layout.extra if d.dtype is not None and d.name not in names]
    lower = {n.lower(): n for n in names}
    for candidate in (name, name.lower(), _snake(name)):
        if candidate in names:
            return candidate
        if candidate.lower() in lower:
            return lower[candidate.lower()]
    raise OptionError(f"{source}: --range names {name!r}, which the file does not have: use one of "
                      f"{', '.join(n for n in names if n not in ('X', 'Y', 'Z'))}")


def parse_returns(text: str | None) -> str | int | None:
    if text is None or not str(text).strip():
        return None
    text = str(text).strip().lower()
    if text in RETURN_WORDS:
        return text
    try:
        n = int(text)
    except ValueError:
        raise OptionError(f"--returns {text!r}: use first, last, only or a return number 1-15") from None
    if not 1 <= n <= 15:
        raise OptionError(f"--returns {n}: a return number is 1 to 15")
    return n


@dataclass(frozen=True)
class Selection:
    """The points a translate keeps (every point when empty)."""

    keep_classes: tuple[int, ...] = ()
    drop_classes: tuple[int, ...] = ()
    returns: str | int | None = None
    ranges: tuple[Range, ...] = ()

    @property
    def empty(self) -> bool:
        return not (self.keep_classes or self.drop_classes or self.returns is not None or self.ranges)

    def check(self, point_format: laspy.PointFormat, source: str, layout=None) -> None:
        """Refuse, before any work, a range over a dimension the file does not have."""
        for r in self.ranges:
            resolve_dimension(r.dimension, point_format, source, layout)

    def mask(self, records: laspy.ScaleAwarePointRecord, source: str = "", layout=None) -> np.ndarray:
        """Which of ``records`` (of ``layout``, the file's io.layout.Layout) are kept. (n,) bool."""
        n = len(records)
        keep = np.ones(n, dtype=bool)
        if self.keep_classes or self.drop_classes:
            cls = np.asarray(records.classification, dtype=np.int64)
            if self.keep_classes:
                keep &= np.isin(cls, self.keep_classes)
            if self.drop_classes:
                keep &= ~np.isin(cls, self.drop_classes)
        if self.returns is not None:
            rn = np.asarray(records.return_number, dtype=np.int64)
            nr = np.asarray(records.number_of_returns, dtype=np.int64)
            if self.returns == "first":
                keep &= rn <= 1
            elif self.returns == "last":
                keep &= (rn >= nr) | (rn == 0) | (nr == 0)
            elif self.returns == "only":
                keep &= nr <= 1
            else:
                keep &= rn == self.returns
        by_dim: dict[str, np.ndarray] = {}
        for r in self.ranges:
            name = resolve_dimension(r.dimension, records.point_format, source, layout)
            known = name in ("x", "y", "z") or name in records.point_format.dimension_names
            values = np.asarray(records[name] if known else layout.extra_values(records, name), dtype=np.float64)
            if values.ndim > 1:
                raise OptionError(f"{source}: --range over {name!r}: an array dimension has no single value")
            hit = r.mask(values)
            by_dim[name] = by_dim[name] | hit if name in by_dim else hit
        for hit in by_dim.values():
            keep &= hit
        return keep

    def describe(self) -> dict:
        return {"keep_classes": list(self.keep_classes), "drop_classes": list(self.drop_classes),
                "returns": self.returns,
                "ranges": [f"{r.dimension}{'!' if r.negate else ''}{'(' if r.lo_open else '['}{r.lo:g}:{r.hi:g}"
                           f"{')' if r.hi_open else ']'}" for r in self.ranges]}
