"""Property: every format pair (LAS, LAZ, COPC, PLY, in both directions) keeps every point record, scaled
extra dimension and CRS (issue 32: items 3, 4 and 14 as one invariant instead of one file each).

A drawn cloud (point format 6-8, 1-60 points, 0-3 scaled extra dimensions of any integer type, intensities
over the whole u2 range with 0 and 65535 always present, a CRS without an EPSG code or none) is written as
LAS, copied by fgcloud's writer into format A, then A into format B, then B back into LAS, with odd chunk
sizes so chunk borders fall inside the cloud. The last LAS must hold the first one's records (as a multiset:
COPC stores its points in octree order), its extra dimensions' types, scales and offsets, and its CRS.
A second property sends PLY intensities that LAS cannot hold (floats, negatives, > 65535, NaN, inf) through
every format: they stay an extra dimension, bit for bit.

Slow suite (16 pairs x 12 drawn clouds and 4 formats x 15 intensity lists: ~3.5 min on a loaded 2-core VM): ``pytest -m slow tests/io/test_roundtrip_matrix.py``.
"""

from __future__ import annotations

import itertools
import tempfile
from pathlib import Path

import laspy
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.io.test_ply import copy_file, extra_layout, scales, write_ply

pytestmark = pytest.mark.slow
FORMATS = {"las": ".las", "laz": ".laz", "copc": ".copc.laz", "ply": ".ply"}
PAIRS = list(itertools.product(FORMATS, FORMATS))
TYPES = ["u1", "i1", "u2", "i2", "u4", "i4"]


def tmerc(lon_0: float, k: float):
    from pyproj import CRS

    return CRS.from_proj4(f"+proj=tmerc +lat_0=0 +lon_0={lon_0} +k={k} +x_0=500000 +y_0=0 +ellps=GRS80 +units=m "
                          "+no_defs +type=crs")


def crs_without_epsg(lon_0: float, k: float):
    """A transverse Mercator on GRS80 that no EPSG code names (pyproj finds none)."""
    crs = tmerc(lon_0, k)
    assert crs.to_epsg() is None
    return crs


@st.composite
def clouds(draw):
    n = draw(st.integers(1, 60))
    fmt = draw(st.sampled_from([6, 7, 8]))
    dims = [(f"d{i}", draw(st.sampled_from(TYPES)), draw(scales),
             draw(st.one_of(st.just(0.0), st.integers(-10**6, 10**6).map(lambda v: v / 1000))))
            for i in range(draw(st.integers(0, 3)))]
    # (a UTM central meridian with k = 0.9996 is an EPSG code on GRS80: lon_0 33, 0.9996 is EPSG:7805)
    crs = draw(st.one_of(st.none(), st.tuples(st.integers(-1790, 1790).map(lambda v: v / 10),
                                              st.sampled_from([0.9996, 1.0, 0.99987]))
                         .filter(lambda c: tmerc(*c).to_epsg() is None)))
    return n, fmt, dims, crs, draw(st.integers(0, 2**32 - 1)), draw(st.sampled_from([7, 11, 42, 51]))


def build(path: Path, n: int, fmt: int, dims, crs, seed: int) -> laspy.LasData:
    rng = np.random.default_rng(seed)
    header = laspy.LasHeader(point_format=fmt, version="1.4")
    header.scales, header.offsets = np.array([0.01, 0.01, 0.001]), np.array([500000.0, 6e6, 0.0])
    if dims:
        header.add_extra_dims([laspy.ExtraBytesParams(d, t, scales=np.array([s]), offsets=np.array([o]))
                               for d, t, s, o in dims])
    if crs is not None:
        header.add_crs(crs_without_epsg(*crs))
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    a = las.points.array
    for axis in "XYZ":  # within 10 km of the offset: every format's coordinates (PLY: float64) stay exact
        a[axis] = rng.integers(-10**6, 10**6, n)
    a["intensity"] = rng.integers(0, 65536, n)
    a["intensity"][: min(n, 2)] = [0, 65535][: min(n, 2)]  # the ends of the range, always
    a["classification"] = rng.integers(0, 256, n)
    a["gps_time"] = rng.uniform(0, 1e6, n)
    for name in ("red", "green", "blue", "nir"):
        if name in a.dtype.names:
            a[name] = rng.integers(0, 65536, n)
    for d, t, _, _ in dims:
        info = np.iinfo(t)
        a[d] = rng.integers(info.min, int(info.max) + 1, n)
    las.write(path)
    return laspy.read(path)


def rows(las: laspy.LasData) -> list[bytes]:
    """The point records as a sorted list of byte strings (order-free)."""
    a = las.points.array
    return sorted(a[i].tobytes() for i in range(len(a)))


def through(src: Path, work: Path, a: str, b: str, chunk: int) -> Path:
    """``src`` (LAS) -> format ``a`` -> format ``b`` -> LAS, each copy by fgcloud's reader and writer."""
    first, second, last = work / f"a{FORMATS[a]}", work / f"b{FORMATS[b]}", work / "back.las"
    copy_file(src, first, a, chunk=chunk)
    copy_file(first, second, b, chunk=chunk + 2)
    copy_file(second, last, "las", chunk=chunk + 4)
    return last


@pytest.mark.parametrize("a,b", PAIRS, ids=[f"{a}-{b}" for a, b in PAIRS])
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(cloud=clouds())
def test_every_format_pair_keeps_records_extra_dims_and_crs(a, b, cloud):
    n, fmt, dims, crs, seed, chunk = cloud
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        src = build(work / "src.las", n, fmt, dims, crs, seed)
        back = laspy.read(through(work / "src.las", work, a, b, chunk))
    assert back.header.point_format.id == fmt
    assert extra_layout(back.header) == extra_layout(src.header)
    assert rows(back) == rows(src)
    np.testing.assert_array_equal(back.header.scales, src.header.scales)
    np.testing.assert_array_equal(back.header.offsets, src.header.offsets)
    want, got = src.header.parse_crs(), back.header.parse_crs()
    if want is None:
        assert got is None, got
    else:
        assert got is not None and got.equals(want, ignore_axis_order=True), (got, want)
        assert got.to_epsg() is None


def test_a_one_point_copc_reads_back(tmp_path):
    """A COPC's chunk table ends with an empty chunk (lazrs): one point is 2 chunks, which the reader refused."""
    build(tmp_path / "one.las", 1, 6, [], None, 0)
    copy_file(tmp_path / "one.las", tmp_path / "one.copc.laz", "copc")
    copy_file(tmp_path / "one.copc.laz", tmp_path / "back.las", "las")
    assert rows(laspy.read(tmp_path / "back.las")) == rows(laspy.read(tmp_path / "one.las"))


odd = st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                         st.integers(-2**31, 2**31 - 1).map(float)), min_size=1, max_size=30)


@pytest.mark.parametrize("a", list(FORMATS))
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(values=odd)
def test_odd_ply_intensity_survives_every_format(a, values):
    values = np.array(values * (2 if a == "copc" and len(values) == 1 else 1))  # one point: the COPC xfail above
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        xyz = {"x": np.arange(len(values), dtype=float), "y": np.zeros(len(values)), "z": np.ones(len(values))}
        ply = write_ply(work / "i.ply", {**xyz, "intensity": values})
        first, last = work / f"a{FORMATS[a]}", work / "back.las"
        copy_file(ply, first, a, chunk=7)
        copy_file(first, last, "las", chunk=11)
        back = laspy.read(last)
    names = list(back.point_format.extra_dimension_names)
    if names:  # not an intensity LAS can hold: kept, bit for bit, intensity left 0
        assert names == ["ply_intensity"] and not back.intensity.any()
        got = np.asarray(back["ply_intensity"])
        assert got.dtype == values.dtype and got.tobytes() == values.tobytes()
    else:  # float intensities in [0, 1]: the documented x 65535 (docs/io.md)
        assert ((values >= 0) & (values <= 1)).all(), values
        np.testing.assert_array_equal(back.intensity, np.round(values * 65535))
