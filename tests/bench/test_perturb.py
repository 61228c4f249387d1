"""Perturbations of a real labelled tile: each does what its name says, keeps the truth where it holds, leaves
its input alone and is the same for the same seed."""

from __future__ import annotations

import io

import laspy
import numpy as np
import pytest

from fgcloud.bench.perturb import PERTURBATIONS, US_SURVEY_FOOT, perturb
from fgcloud.classes import DEFAULT_CLASS_MAP
from fgcloud.errors import OptionError
from fgcloud.io.crs import crs_info
from tests.conftest import SAMPLE

RANDOM = ("thin10", "dense3", "overlap25", "low1", "high01")


@pytest.fixture(scope="module")
def pf8() -> laspy.LasData:
    """The repo's IGN sample: LAS 1.4 point format 8, EPSG:2154, 60,653 points."""
    return laspy.read(SAMPLE)


@pytest.fixture(scope="module")
def pf3(pf8) -> laspy.LasData:
    """The same points as LAS 1.2 point format 3 (no overlap bit, GeoTIFF CRS keys)."""
    return laspy.convert(pf8, point_format_id=3, file_version="1.2")


def roundtrip(las: laspy.LasData) -> laspy.LasData:
    buf = io.BytesIO()
    las.write(buf)
    buf.seek(0)
    return laspy.read(buf)


def xyz(las: laspy.LasData) -> np.ndarray:
    return np.stack([las.x, las.y, las.z], axis=1)


def test_z500_moves_z_by_500_m_through_the_offset(pf8):
    p = roundtrip(perturb(pf8, "z500").las)
    assert np.array_equal(p.Z, pf8.Z) and np.array_equal(p.X, pf8.X)  # the stored integers: no precision lost
    assert p.header.offsets[2] == pf8.header.offsets[2] + 500
    assert np.abs(np.asarray(p.z) - (np.asarray(pf8.z) + 500)).max() < 1e-9
    assert np.array_equal(p.x, pf8.x)


@pytest.mark.parametrize("fmt", ["pf8", "pf3"])
def test_feet_are_us_survey_feet_and_the_crs_says_so(fmt, request):
    las = request.getfixturevalue(fmt)
    p = roundtrip(perturb(las, "feet").las)
    info = crs_info(p.header)
    assert info.epsg == 2263 and info.unit == "US survey foot"
    assert info.metres_per_unit == pytest.approx(US_SURVEY_FOOT) and info.z_metres_per_unit == pytest.approx(US_SURVEY_FOOT)
    assert np.array_equal(p.X, las.X) and np.array_equal(p.Z, las.Z)
    assert np.abs(xyz(p) * US_SURVEY_FOOT - xyz(las)).max() < 1e-6
    assert np.asarray(p.x).mean() == pytest.approx(np.asarray(las.x).mean() * 3.2808, rel=1e-4)


def test_thin10_keeps_one_point_in_ten(pf8):
    p = perturb(pf8, "thin10")
    n = len(pf8.points)
    assert len(p.las.points) == round(n / 10) and p.scored.all()
    assert np.all(np.diff(p.source_index) > 0)  # distinct, file order kept
    assert np.array_equal(p.las.points.array, pf8.points.array[p.source_index])
    # spread over the file, not its first tenth
    assert p.source_index.max() > 0.9 * n and p.source_index.min() < 0.1 * n


def test_dense3_adds_two_copies_jittered_in_xy(pf8):
    p = perturb(pf8, "dense3")
    n = len(pf8.points)
    out = roundtrip(p.las)
    assert len(out.points) == 3 * n and p.scored.all()
    assert np.array_equal(p.source_index, np.tile(np.arange(n), 3))
    assert np.array_equal(out.points.array[:n], pf8.points.array)
    for k in (1, 2):
        part = out[k * n:(k + 1) * n]
        assert np.array_equal(part.classification, pf8.classification)
        assert np.array_equal(part.Z, pf8.Z) and np.array_equal(part.intensity, pf8.intensity)
        d = xyz(part)[:, :2] - xyz(pf8)[:, :2]
        assert np.abs(d.std(axis=0) - 0.15).max() < 0.005 and np.abs(d.mean(axis=0)).max() < 0.005
    assert not np.array_equal(out.X[n:2 * n], out.X[2 * n:])  # two different copies


def test_single_int8_noint_change_only_their_field(pf8):
    s = perturb(pf8, "single").las
    assert (np.asarray(s.return_number) == 1).all() and (np.asarray(s.number_of_returns) == 1).all()
    assert (np.asarray(pf8.number_of_returns) > 1).any()  # the sample had multiple returns
    i8 = perturb(pf8, "int8").las
    assert np.array_equal(i8.intensity, np.asarray(pf8.intensity) // 256) and np.asarray(i8.intensity).max() <= 255
    assert np.asarray(pf8.intensity).max() > 255
    assert (np.asarray(perturb(pf8, "noint").las.intensity) == 0).all()
    for las in (s, i8):
        assert np.array_equal(las.classification, pf8.classification) and np.array_equal(xyz(las), xyz(pf8))


def test_overlap25_sets_the_flag_on_pf6_and_class_12_below(pf8, pf3):
    n = len(pf8.points)
    p = perturb(pf8, "overlap25")
    out = roundtrip(p.las)
    assert np.asarray(out.overlap).sum() == round(n / 4) and p.scored.all()
    assert np.array_equal(out.classification, pf8.classification)
    q = perturb(pf3, "overlap25")
    cls = np.asarray(roundtrip(q.las).classification)
    assert (cls == 12).sum() == round(n / 4)
    assert np.array_equal(q.scored, cls != 12)  # those points lost their label
    assert np.array_equal(cls[q.scored], np.asarray(pf3.classification)[q.scored])


def _cell_floor(las: laspy.LasData, cell: float = 10.0) -> np.ndarray:
    """The lowest z of each point's ``cell`` (file units), computed here independently."""
    x, y, z = (np.asarray(v, dtype=np.float64) for v in (las.x, las.y, las.z))
    key = [(int(a), int(b)) for a, b in zip((x - x.min()) // cell, (y - y.min()) // cell, strict=True)]
    low: dict = {}
    for k, v in zip(key, z, strict=True):
        low[k] = min(low.get(k, np.inf), v)
    return np.array([low[k] for k in key])


def test_low1_moves_one_percent_20_to_25_m_below_the_ground(pf8):
    p = perturb(pf8, "low1")
    out = roundtrip(p.las)
    moved = ~p.scored
    assert moved.sum() == round(len(pf8.points) / 100)
    drop = _cell_floor(pf8)[moved] - np.asarray(out.z)[moved]
    assert drop.min() >= 20 - 0.01 and drop.max() <= 25 + 0.01
    ground = np.asarray(pf8.z)[np.asarray(pf8.classification) == 2]
    assert np.asarray(out.z)[moved].max() < ground.min() - 15  # under every ground point of this 50 m tile
    assert (np.asarray(out.classification)[moved] == 7).all()
    assert np.array_equal(out.points.array[~moved], pf8.points.array[~moved])


def test_high01_moves_a_thousandth_60_to_70_m_up(pf8):
    p = perturb(pf8, "high01")
    out = roundtrip(p.las)
    moved = ~p.scored
    assert moved.sum() == round(len(pf8.points) / 1000)
    up = np.asarray(out.z)[moved] - np.asarray(pf8.z)[moved]
    assert up.min() >= 60 - 0.01 and up.max() <= 70 + 0.01
    assert (np.asarray(out.classification)[moved] == 18).all()
    assert np.array_equal(out.points.array[~moved], pf8.points.array[~moved])


def test_distances_are_metres_in_a_feet_file(pf8):
    """A file in feet gets its jitter and its noise in metres, not in feet."""
    ft = perturb(pf8, "feet").las
    low = perturb(ft, "low1", seed=0)
    moved = ~low.scored
    drop_m = (_cell_floor(ft, 10 / US_SURVEY_FOOT)[moved] - np.asarray(low.las.z)[moved]) * US_SURVEY_FOOT
    assert drop_m.min() >= 20 - 0.01 and drop_m.max() <= 25 + 0.01
    dense = perturb(ft, "dense3").las
    n = len(ft.points)
    d_m = (np.asarray(dense.x)[n:2 * n] - np.asarray(ft.x)) * US_SURVEY_FOOT
    assert abs(d_m.std() - 0.15) < 0.005


@pytest.mark.parametrize("name", list(PERTURBATIONS))
def test_the_same_seed_gives_the_same_points_and_the_input_is_untouched(pf8, name):
    before = pf8.points.array.copy()
    a, b = perturb(pf8, name, seed=3), perturb(pf8, name, seed=3)
    assert np.array_equal(pf8.points.array, before)
    assert np.array_equal(a.las.points.array, b.las.points.array) and np.array_equal(a.scored, b.scored)
    assert np.array_equal(a.las.header.offsets, b.las.header.offsets)
    if name in RANDOM:  # and the seed matters
        assert not np.array_equal(a.las.points.array, perturb(pf8, name, seed=4).las.points.array)


@pytest.mark.parametrize("name", list(PERTURBATIONS))
@pytest.mark.parametrize("fmt", ["pf8", "pf3"])
def test_points_outside_the_truth_are_ignored_by_every_class_source(fmt, name, request):
    p = perturb(request.getfixturevalue(fmt), name)
    codes = np.asarray(p.las.classification)
    for source in ("asprs", "ign", "ahn", "ground"):
        cmap = DEFAULT_CLASS_MAP.for_source(source)
        assert (cmap.to_model(codes[~p.scored]) < 0).all(), source


@pytest.mark.parametrize("name", list(PERTURBATIONS))
@pytest.mark.parametrize("n", [0, 1])
def test_empty_and_one_point_clouds(pf8, name, n):
    las = laspy.LasData(pf8.header, pf8.points[:n])
    p = perturb(las, name)
    assert len(p.las.points) == len(p.scored) == len(p.source_index)
    assert len(roundtrip(p.las).points) == len(p.las.points) <= 3 * n


def test_an_unknown_name_lists_the_valid_ones(pf8):
    with pytest.raises(OptionError, match="z500, feet, thin10"):
        perturb(pf8, "z5000")
