"""The deck rule (``inference.bridges``, ``segment --bridges``): synthetic decks and buildings, each condition
of the rule shown to matter, and the real Dutch file where it finds the civil structures."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.inference.bridges import DeckRule, deck_mask
from tests.conftest import shared

GROUND, BUILDING = 0, 2
runner = CliRunner()


def scene(*, deck_z: float = 0.0, valley: float = -5.0, road_z: float = 0.0, spacing: float = 0.5):
    """A 100 m x 40 m field at z 0 with a 20 m valley (x 40-60) at ``valley``, a road (y 16-24) on the field
    at ``road_z``, and a deck of predicted building across the valley (x 38-62, y 16-24) at ``deck_z``.
    Returns x, y, z, hag (above the terrain: the valley floor under the deck), pred, and the deck's mask."""
    g = np.arange(0, 100, spacing)
    x, y = (a.ravel() for a in np.meshgrid(g, np.arange(0, 40, spacing), indexing="ij"))
    in_valley = (x >= 40) & (x < 60)
    on_deck = (x >= 38) & (x < 62) & (y >= 16) & (y < 24)
    road = (y >= 16) & (y < 24) & ~on_deck
    terrain = np.where(in_valley, valley, 0.0)
    z = np.where(on_deck, deck_z, np.where(road, road_z, terrain))
    pred = np.where(on_deck, BUILDING, GROUND)
    return x, y, z, z - terrain, pred, on_deck


def run(x, y, z, hag, pred, cell=1.0, rule: DeckRule | None = None):
    return deck_mask(x, y, z, hag, pred, BUILDING, GROUND, cell, rule or DeckRule())


def test_a_deck_across_a_valley_is_a_bridge():
    x, y, z, hag, pred, deck = scene()
    np.testing.assert_array_equal(run(x, y, z, hag, pred), deck)


def test_a_flat_roof_is_not():
    x, y, z, hag, pred, deck = scene(valley=0.0)  # no valley: the field is flat...
    roof = (x >= 30) & (x < 50) & (y >= 5) & (y < 25)
    z, pred = np.where(roof, 6.0, 0.0), np.where(roof, BUILDING, GROUND)  # ...with a 6 m building, walls all round
    assert not run(x, y, z, z.copy(), pred).any()


def test_a_deck_that_steps_up_from_the_road_has_no_ends():
    x, y, z, hag, pred, deck = scene(deck_z=2.0)  # 2 m above the road at both ends: a wall, not a ramp
    assert not run(x, y, z, hag, pred).any()


def test_a_deck_over_flat_ground_is_not_a_bridge():
    x, y, z, hag, pred, deck = scene(valley=0.0)  # the "deck" is ground the model called building
    assert not run(x, y, z, hag, pred).any()


def hillside_house():
    """A building dug into a slope: its roof (x 30-50, y 10-30, z 0) meets the uphill ground (x >= 50, z 0)
    along its east wall only; west of it the ground lies 6 m lower, and so does the DTM under the house."""
    x, y, *_ = scene()
    house = (x >= 30) & (x < 50) & (y >= 10) & (y < 30)
    terrain = np.where(x >= 50, 0.0, -6.0)
    z = np.where(house, 0.0, terrain)
    return x, y, z, z - terrain, np.where(house, BUILDING, GROUND)


def test_a_roof_level_with_the_ground_on_one_side_is_not():
    assert not run(*hillside_house()).any()


def test_each_condition_of_the_rule_is_needed():
    """Mutated rules: with a condition made void, a case it rules out becomes a bridge."""
    x, y, z, hag, pred, _ = scene(valley=0.0)  # the deck stands 0 m above the terrain
    assert not run(x, y, z, hag, pred).any()
    assert run(x, y, z, hag, pred, rule=DeckRule(span_height=0.0, span_rise=-1.0)).any()
    x, y, z, hag, pred, _ = scene(deck_z=2.0)
    assert not run(x, y, z, hag, pred).any()
    assert run(x, y, z, hag, pred, rule=DeckRule(step=2.5)).any()  # a 2 m step taken for a level end
    x, y, z, hag, pred, _ = scene(valley=-1.0)  # 1 m under the deck: a culvert, not a span (< 2 m)
    assert not run(x, y, z, hag, pred).any()
    assert run(x, y, z, hag, pred, rule=DeckRule(span_height=0.5, span_rise=0.5)).any()
    assert run(*hillside_house(), rule=DeckRule(span_rise=-10.0)).any()  # both ends on the uphill wall


def test_a_deck_the_edge_of_what_is_seen_cuts_is_not_judged():
    """B2: a component within one cell of the edge of what the rule sees is left alone, whatever it looks like:
    beyond the edge lie walls or ground the data does not show (the roof that the western edge of
    ahn3_cropped_2 cut, taken for a deck with single returns). A deck one cell further in is found."""
    x, y, z, hag, pred, deck = scene()
    cut = (0.0, 100.0, 15.5, 40.0)  # the data's edge half a metre from the deck's southern points
    assert not deck_mask(x, y, z, hag, pred, BUILDING, GROUND, 1.0, seen=cut).any()
    clear = (0.0, 100.0, 14.9, 40.0)  # 1.1 m from the deck's first points: more than a cell away
    np.testing.assert_array_equal(deck_mask(x, y, z, hag, pred, BUILDING, GROUND, 1.0, seen=clear), deck)


def test_a_short_deck_is_not():
    x, y, z, hag, pred, deck = scene()
    keep = ~deck | (x < 44)  # a 6 m stub: both ends would lie within min_span
    x, y, z, hag, pred = x[keep], y[keep], z[keep], hag[keep], pred[keep]
    stub = pred == BUILDING
    assert stub.any() and not run(x, y, z, hag, pred).any()


def test_the_cell_follows_the_density():
    assert DeckRule().cell(26.0) == 1.0
    assert DeckRule().cell(1.0) == pytest.approx(2.0)


def _segment(src, out, *extra):
    res = runner.invoke(app, ["segment", "-q", str(src), "-o", str(out), "--report", str(out) + ".json", *extra])
    assert res.exit_code == 0, res.output
    return laspy.read(out), json.loads((out.parent / (out.name + ".json")).read_text())


def test_the_dutch_harbour_structures_are_found(tmp_path):
    """Laserchicken's AHN3 at Den Oever: 32,151 class-26 points (civil structures: quays, a lock). By default
    (the rule is on with the default weights, since session 26), 5,752 of them become 17, and no other point does
    (benchmarks/results/bridges_edrop_s22.json); --no-bridges leaves every label as the model wrote it."""
    src = shared("als/nl/laserchicken/AHN3.laz")
    truth = np.asarray(laspy.read(src).classification)
    las, rep = _segment(src, tmp_path / "b.laz")
    made = np.asarray(las.classification) == 17
    assert made.sum() > 5000 and (truth[made] == 26).all()
    stage = rep["stages"][0] if "stages" in rep else rep
    assert stage["bridges"]["points"] == int(made.sum())
    plain, rep = _segment(src, tmp_path / "p.laz", "--no-bridges")
    assert not (np.asarray(plain.classification) == 17).any()
    assert (rep["stages"][0] if "stages" in rep else rep)["bridges"] is None
    off = np.asarray(plain.classification)
    np.testing.assert_array_equal(np.asarray(las.classification)[~made], off[~made])  # nothing else moved


def test_a_header_that_lies_about_the_bounds_does_not_hide_the_decks(tmp_path):
    """The edge the rule will not judge past is the points' own box: with the header's (a reviewer's finding), a
    header whose max x falls inside the data made every deck beyond it an "edge" one, and 0 points were found."""
    import shutil
    import struct

    src = shared("als/nl/laserchicken/AHN3.laz")
    lying = tmp_path / "lying.laz"
    shutil.copyfile(src, lying)
    with open(lying, "r+b") as f:  # LAS header: max x at byte 179; the file's x runs 131,785-132,542 m, the
        f.seek(179)                  # structures' 131,922-131,988
        f.write(struct.pack("<d", 131_900.0))
    las, rep = _segment(lying, tmp_path / "b.laz")
    assert any("bounds do not match" in w for w in rep["warnings"])
    assert rep["bridges"]["points"] > 5000


def test_a_town_tile_keeps_its_buildings(tmp_path):
    """An IGN tile with 14,908 building points and no bridge: --bridges changes no label."""
    src = shared("als/ign/tiles_770500_6277500/test_data_77055_627760_LA93_IGN69.laz")
    a, _ = _segment(src, tmp_path / "b.laz", "--bridges")
    b, _ = _segment(src, tmp_path / "p.laz", "--no-bridges")
    np.testing.assert_array_equal(np.asarray(a.classification), np.asarray(b.classification))


def test_too_sparse_a_cloud_is_left_alone(tmp_path):
    """The Danish file at 0.016 pt/m²: the first form of the rule made bridges of its buildings."""
    src = shared("als/dk/1km_6171_727_decimated.las")
    las, rep = _segment(src, tmp_path / "b.laz", "--bridges")
    stage = rep["stages"][0] if "stages" in rep else rep
    assert stage["bridges"]["ran"] is False and not (np.asarray(las.classification) == 17).any()


def test_the_rule_is_on_by_default_with_the_default_weights_only(tmp_path):
    """Rule B2 (docs/model-selection.md): measured with the default's building labels, it runs by default with
    them (the checkpoint or its ONNX export, by name, by path or as a copy) and stays opt-in with any other weights."""
    import shutil

    from fgcloud.inference.segment import SegmentRun, bridges_on
    from fgcloud.models.pretrained import DEFAULT, PRETRAINED, is_default, resolve_weights

    default = resolve_weights(None)
    assert is_default(default) and is_default(resolve_weights(DEFAULT))
    assert is_default(str(PRETRAINED[DEFAULT].path().with_suffix(".onnx")))
    assert not any(is_default(resolve_weights(n)) for n in PRETRAINED if n != DEFAULT)
    copy = tmp_path / "copy.pt"  # the same bytes: the same labels, the same rule
    shutil.copyfile(default, copy)
    assert is_default(copy) and not is_default(tmp_path / "missing.pt")
    changed = tmp_path / "changed.pt"  # one byte off: another checkpoint, opt-in
    data = bytearray(copy.read_bytes())
    data[-1] ^= 1
    changed.write_bytes(bytes(data))
    assert not is_default(changed)
    assert bridges_on(SegmentRun(), default) and not bridges_on(SegmentRun(bridges=False), default)
    assert not bridges_on(SegmentRun(), resolve_weights("fgnet-v0-multi"))
    assert bridges_on(SegmentRun(bridges=True), resolve_weights("fgnet-v0-multi"))


def test_evaluate_scores_what_segment_writes(tmp_path):
    """evaluate runs the deck rule when segment would: by default with the default weights, not with
    --no-bridges, not with other weights unless asked (the shipped sample tile)."""
    from tests.conftest import REPO

    sample = str(next((REPO / "data").glob("*.laz")))

    def rule(*extra):
        res = runner.invoke(app, ["evaluate", sample, "--json", *extra])
        assert res.exit_code == 0, res.output
        return json.loads(res.stdout)["files"][0].get("bridges")

    assert rule()["ran"] is True
    assert rule("--no-bridges") is None
    assert rule("-w", "fgnet-v0-multi") is None and rule("-w", "fgnet-v0-multi", "--bridges")["ran"] is True


class _Terrain:
    """The scene's terrain as a DTM (``Dtm.height`` on block coordinates: metres from ``origin``)."""

    def __init__(self, origin):
        self.origin = origin

    def height(self, x, y, z):
        bx = np.asarray(x) + self.origin[0]
        return np.asarray(z) + self.origin[2] - np.where((bx >= 40) & (bx < 60), -5.0, 0.0)


@pytest.mark.parametrize("tile_points", [4_000, 10**6])
def test_tiles_find_the_deck_of_the_whole_cloud(tmp_path, tile_points):
    """Per tile with a halo, the changes written after the last tile: small tiles find what one tile finds."""
    from fgcloud.inference.bridges import mark_bridges
    from fgcloud.io import open_cloud
    from fgcloud.tiling import TiledCloud

    x, y, z, _, pred, deck = scene()
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.01] * 3, [0.0] * 3
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.write(tmp_path / "scene.las")
    with TiledCloud([open_cloud(tmp_path / "scene.las")], tmp_path) as tiled:
        tiled.decode()
        tiled.spill(tile_points, 10.0)
        assert (len(tiled.tiles) > 4) == (tile_points < 10**5)
        column = pred.astype(np.uint8)
        names = ("ground", "vegetation", "building", "water", "bridge")
        rep = mark_bridges(tiled, column, names, _Terrain(tiled.origin))
    np.testing.assert_array_equal(column == names.index("bridge"), deck)
    assert rep["points"] == int(deck.sum())


@pytest.mark.slow
def test_the_rule_on_fixed_labels_does_not_depend_on_the_tiling(tmp_path):
    """The same predictions, judged in one tile or in 17: the same decks (a reviewer's finding: each tile's cells
    were anchored at its own context's minimum, and 473 of Laserchicken's points moved with the tiling)."""
    from fgcloud.ground.dtm import GroundConfig
    from fgcloud.ground.stage import cloud_dtm
    from fgcloud.inference.bridges import mark_bridges
    from fgcloud.io import open_cloud
    from fgcloud.tiling import TiledCloud

    src = shared("als/nl/laserchicken/AHN3.laz")
    las, _ = _segment(src, tmp_path / "p.laz", "--no-bridges")
    lut = np.full(256, 255, np.uint8)
    lut[2], lut[[3, 4, 5]], lut[6], lut[9] = 0, 1, 2, 3
    names = ("ground", "vegetation", "building", "water", "bridge")
    found = []
    for tile_points in (500_000, 20_000):
        work = tmp_path / f"w{tile_points}"
        work.mkdir()
        with TiledCloud([open_cloud(src)], work) as tiled:
            tiled.decode()
            tiled.spill(tile_points, 10.0)
            column = lut[np.asarray(las.classification)]
            mark_bridges(tiled, column, names, cloud_dtm(tiled, GroundConfig()))
            found.append(column == names.index("bridge"))
    assert found[0].sum() > 5000
    np.testing.assert_array_equal(found[0], found[1])
