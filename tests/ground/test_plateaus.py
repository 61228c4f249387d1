"""Roofs wider than SMRF's window (``ground/plateaus.py``, issue #28 item 7): objects, with the DTM under them at
the terrain round them; hills, terraces and cliffs stay terrain."""

from __future__ import annotations

import json
from dataclasses import replace

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.ground import GroundConfig
from fgcloud.ground.dtm import dtm_of_points, occupied_density, smrf
from fgcloud.ground.plateaus import is_roof
from tests.conftest import shared

runner = CliRunner()
ON = GroundConfig()
OFF = replace(ON, plateaus=False)


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def metres(las: laspy.LasData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z of a projected file in metres (the files used here are in metres: checked by their CRS)."""
    return np.asarray(las.x, float), np.asarray(las.y, float), np.asarray(las.z, float)


def flat_roof(las: laspy.LasData, side: float = 150.0, rise: float = 20.0, seed: int = 0,
              at_edge: bool = False) -> np.ndarray:
    """Put a flat roof ``side`` metres square at the tile's centre (or centred on its west edge: half of it
    cut off), ``rise`` metres above its ground, in place: the points inside the square move to random places on
    the roof (the tile's own density), class 6, one return each. Returns the roof's points. (n,) bool."""
    x, y, z = metres(las)
    cx, cy = (x.min() if at_edge else (x.min() + x.max()) / 2), (y.min() + y.max()) / 2
    roof = (np.abs(x - cx) < side / 2) & (np.abs(y - cy) < side / 2)
    base = np.median(z[roof & (np.asarray(las.classification) == 2)])
    rng = np.random.default_rng(seed)
    n = int(roof.sum())
    x[roof] = rng.uniform(max(cx - side / 2, x.min()), cx + side / 2, n)
    y[roof] = cy + rng.uniform(-side / 2, side / 2, n)
    z[roof] = base + rise + rng.normal(0.0, 0.03, n)
    las.x, las.y, las.z = x, y, z
    cls = np.asarray(las.classification).copy()
    cls[roof] = 6
    las.classification = cls
    las.return_number = np.where(roof, 1, np.asarray(las.return_number))
    las.number_of_returns = np.where(roof, 1, np.asarray(las.number_of_returns))
    return roof


def dtm(x, y, z, cfg: GroundConfig = ON):
    return dtm_of_points(x, y, z, cfg, density=occupied_density(x, y))


# -- rasters ------------------------------------------------------------------------------------------


def sloped_raster(n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return ii, jj


def test_a_roof_wider_than_the_window_is_an_object_with_terrain_under_it():
    """A 100 m x 100 m roof 12 m up on a plane rising 5%: SMRF's opening alone (radius 18 m) keeps it as terrain."""
    ii, jj = sloped_raster()
    terrain = 0.05 * ii + 0.02 * jj
    roof = (ii >= 50) & (ii < 150) & (jj >= 50) & (jj < 150)
    zmin = np.where(roof, 12.0 + 0.05 * 100, terrain)
    ground, objects, plateaus = smrf(zmin, 1.0, GroundConfig())
    assert objects[roof].all() and plateaus[roof].mean() > 0.95 and objects[~roof & (ii > 2)].mean() < 0.01
    np.testing.assert_allclose(ground[roof], terrain[roof], atol=0.3)
    ground, objects, _ = smrf(zmin, 1.0, OFF)  # the failure this rule fixes
    assert objects[roof].mean() < 0.05 and np.abs(ground[roof] - terrain[roof]).min() > 5


def test_a_terrace_joined_by_a_slope_a_hill_and_a_cut_roof_stay_terrain():
    ii, jj = sloped_raster()
    # a 100 m plateau 12 m up with a steep wall on three sides and a 20% ramp down to the east
    plateau = (ii >= 50) & (ii < 150) & (jj >= 40) & (jj < 140)
    ramp = (ii >= 50) & (ii < 150) & (jj >= 140) & (jj < 200)
    z = np.zeros(ii.shape)
    z[plateau] = 12.0
    z[ramp] = np.maximum(12.0 - 0.2 * (jj[ramp] - 139), 0.0)
    assert not smrf(z, 1.0, GroundConfig())[2].any()
    # a hill 40 m high, 30% at its steepest, on 1 m and on 4 m cells (the step grows with the cell)
    for cell in (1.0, 4.0):
        r2 = ((ii - 100) ** 2 + (jj - 100) ** 2) * cell**2
        hill = 40.0 * np.exp(-r2 / (2 * 80.0**2))
        assert not smrf(hill, cell, GroundConfig())[2].any()
    # a roof across the whole raster, cut by three edges (60% of its outline): nothing is known there, so it
    # stays terrain (a bound, docs/ground.md; a catalog's neighbouring files widen the raster)
    across = ii < 60
    assert not smrf(np.where(across, 12.0, 0.0), 1.0, GroundConfig())[2].any()
    # ... while one cut by one edge (a third of its outline) or in a corner (half) is a roof
    for cut in ((ii < 60) & (jj >= 50) & (jj < 150), (ii < 60) & (jj < 60)):
        assert smrf(np.where(cut, 12.0, 0.0), 1.0, GroundConfig())[2][cut].all()


def test_the_decision_on_outline_counts():
    assert is_roof({"down": 80, "up": 0, "other": 0, "void": 100, "edge": 100})
    assert not is_roof({"down": 70, "up": 20, "other": 10, "void": 0, "edge": 0})  # joins higher ground
    assert not is_roof({"down": 80, "up": 0, "other": 0, "void": 0, "edge": 100})  # mostly the tile's edge
    assert not is_roof({"down": 0, "up": 0, "other": 0, "void": 10, "edge": 0})  # nothing known


# -- real files ---------------------------------------------------------------------------------------


def test_sample_c_roof_is_not_ground(tmp_path):
    """pdal/sample_c.las: a 50 m x 60 m roof 26 m up over 87% of the file; SMRF alone called it ground (IoU 0.10)."""
    src = shared("als/pdal/sample_c.las")
    res = invoke("ground", "-q", src, "-o", tmp_path / "g.las", "--hag", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    truth = np.asarray(laspy.read(src).classification)
    out = laspy.read(tmp_path / "g.las")
    pred, hag = np.asarray(out.classification), np.asarray(out["height_above_ground"])
    scored = np.isin(truth, (2, 3, 4, 5, 6))
    iou = ((truth == 2) & (pred == 2) & scored).sum() / (((truth == 2) | (pred == 2)) & scored).sum()
    assert iou > 0.9
    assert np.median(hag[truth == 6]) > 20 and np.abs(np.median(hag[truth == 2])) < 0.3
    assert json.loads((tmp_path / "r.json").read_text())["plateau_cells"] > 2000


@pytest.mark.parametrize("rel,at_edge", [("als/de/nrw/3dm_32_291_5744_1_nw_potree-merged_sw400m.laz", False),  # 1 m
                                         ("als/ign/extra/test_semis_2023_0300_6802_LA93_IGN69.laz", False),  # 3.5 m
                                         ("als/de/nrw/3dm_32_291_5744_1_nw_potree-merged_sw400m.laz", True)])
def test_a_150_m_roof_in_a_real_tile(rel, at_edge):
    """The points of a 150 m square of a real tile moved onto a flat roof 20 m above its ground (or of the half of
    one that the tile's edge cuts: a third of its outline on the edge): no roof point is ground, and the DTM under
    the roof is the tile's own DTM; without the rule the roof is ground."""
    las = laspy.read(shared(rel))
    before = dtm(*metres(las))
    roof = flat_roof(las, at_edge=at_edge)
    x, y, z = metres(las)
    after = dtm(x, y, z)
    assert after.is_ground(x[roof], y[roof], z[roof], GroundConfig()).mean() < 0.01
    under = after.at(x[roof], y[roof])[0] - before.at(x[roof], y[roof])[0]
    # at the edge the fill has terrain on three sides only (NRW: 95th percentile 1.9 m, 0.6 m in the centre)
    assert abs(np.median(under)) < 0.5 and np.percentile(np.abs(under), 95) < (2.5 if at_edge else 1.5)
    assert dtm(x, y, z, OFF).is_ground(x[roof], y[roof], z[roof], OFF).mean() > 0.9


def test_ign_warehouses_are_not_ground():
    """IGN test_semis_2023_0292: three warehouse roofs SMRF kept as terrain; most of their points were ground."""
    las = laspy.read(shared("als/ign/test_semis_2023_0292_6833_LA93_IGN69.laz"))
    x, y, z = metres(las)
    cls = np.asarray(las.classification)
    on, off = dtm(x, y, z), dtm(x, y, z, OFF)
    building = cls == 6
    share_on = on.is_ground(x[building], y[building], z[building], GroundConfig()).mean()
    share_off = off.is_ground(x[building], y[building], z[building], OFF).mean()
    assert on.plateaus > 1500 and share_off - share_on > 0.05, (on.plateaus, share_off, share_on)
    ground = cls == 2
    assert on.is_ground(x[ground], y[ground], z[ground], GroundConfig()).mean() > 0.95


@pytest.mark.parametrize("rel", ["als/forest/Topography.laz", "als/ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz",
                                 "als/de/isprs/samp53-utm.laz", "als/de/isprs/samp61-utm.laz"])
def test_hills_cliffs_and_terraces_stay_terrain(rel):
    """Steep forest terrain, a volcanic island's slopes, ISPRS's terrain discontinuities (a terrace above a
    cliff, its other sides at the file's edge: 51 m of relief) and its ridges and embankments: no roof."""
    x, y, z = metres(laspy.read(shared(rel)))
    on = dtm(x, y, z)
    assert on.plateaus == 0
    np.testing.assert_array_equal(on.z, dtm(x, y, z, OFF).z)


@pytest.mark.slow
def test_the_default_model_calls_the_roofs_building(tmp_path):
    """``fgcloud segment`` with the default model (feature set v3: height above the DTM): sample_c's roof share
    within 10 points of the truth (it was 4.5% building, 95% ground), and the synthetic roof building."""
    src = shared("als/pdal/sample_c.las")
    res = invoke("segment", src, "-o", tmp_path / "s.las", "--report", tmp_path / "r.json")
    assert res.exit_code == 0, res.output
    truth = np.asarray(laspy.read(src).classification)
    pred = np.asarray(laspy.read(tmp_path / "s.las").classification)
    assert abs((pred == 6).mean() - (truth == 6).mean()) < 0.10
    las = laspy.read(shared("als/ign/extra/test_semis_2023_0300_6802_LA93_IGN69.laz"))
    roof = flat_roof(las)
    las.write(tmp_path / "roof.laz")
    res = invoke("segment", tmp_path / "roof.laz", "-o", tmp_path / "roof_s.laz")
    assert res.exit_code == 0, res.output
    pred = np.asarray(laspy.read(tmp_path / "roof_s.laz").classification)
    assert (pred[roof] == 6).mean() > 0.8 and (pred[roof] == 2).mean() < 0.05
