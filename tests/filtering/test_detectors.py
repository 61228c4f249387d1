"""The ALS noise detectors (elm, ivf, dtm): each finds injected noise of its kind on a real tile, each check
can fail on a wrong formula, and the tiled pipeline equals the whole-cloud answer whatever the tile size."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.errors import OptionError
from fgcloud.filtering import Action, FilterRun, NoiseConfig, detect_array, parse_methods, run_filter
from fgcloud.filtering import detectors as det
from fgcloud.filtering.inject import KINDS, inject_in_box, inject_noise, write_like
from fgcloud.io import open_cloud
from tests.conftest import SAMPLE

CLEAN = (2, 3, 4, 5, 6)


@pytest.fixture(scope="module")
def tile():
    """A real IGN tile (60,653 points, 24 pt/m2), shifted as the tiler shifts it, with its classes."""
    las = laspy.read(SAMPLE)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    return xyz - np.floor(xyz.min(axis=0)), np.asarray(las.classification)


def found(tile, method: str, kinds: tuple[str, ...], share: float = 0.0005, **kw):
    xyz, cls = tile
    inj = inject_noise(xyz, seed=1, share=share, kinds=kinds)
    flags = detect_array(inj.xyz, NoiseConfig(methods=(method,), **kw))
    noise = det.is_noise(flags)
    n = len(xyz)
    return noise[n:].mean(), noise[:n][np.isin(cls, CLEAN)].mean(), flags, inj


def test_generator_is_deterministic_and_places_each_kind(tile):
    xyz, _ = tile
    a, b = inject_noise(xyz, seed=4), inject_noise(xyz, seed=4)
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.kind, b.kind)
    assert not np.array_equal(a.xyz, inject_noise(xyz, seed=5).xyz)
    assert np.array_equal(a.xyz[: len(xyz)], xyz) and (a.kind[: len(xyz)] == -1).all()
    counts = np.bincount(a.kind[len(xyz):], minlength=len(KINDS))
    assert counts[0] == counts[1] == max(int(len(xyz) * 0.0005), 5)
    assert 4 * 20 <= counts[2] <= 4 * 200 and 4 * 20 <= counts[3] <= 4 * 200
    from fgcloud.ground.dtm import GroundConfig, dtm_of_points, occupied_density

    dtm = dtm_of_points(xyz[:, 0], xyz[:, 1], xyz[:, 2], GroundConfig(), occupied_density(xyz[:, 0], xyz[:, 1]))
    low = a.xyz[a.kind == 0]
    depth = dtm.at(low[:, 0], low[:, 1])[0] - low[:, 2]
    assert depth.min() >= 1.0 - 1e-9 and depth.max() <= 30.0 + 1e-9
    assert (a.xyz[a.kind == 3][:, 2] > xyz[:, 2].max()).all()  # high clusters float over the top surface
    with pytest.raises(ValueError, match="kind"):
        inject_noise(xyz, kinds=("birds",))


def test_elm_finds_low_points(tile):
    """ELM compares with the neighbouring 10 m cells' lowest points, which lie up to a slope times 10 m
    below a point's own ground: it finds the low points more than 2 m under."""
    from fgcloud.ground.dtm import GroundConfig, dtm_of_points, occupied_density

    xyz, _ = tile
    _, clean, flags, inj = found(tile, "elm", ("low",), share=0.0002)
    dtm = dtm_of_points(xyz[:, 0], xyz[:, 1], xyz[:, 2], GroundConfig(), occupied_density(xyz[:, 0], xyz[:, 1]))
    low = inj.xyz[len(xyz):]
    deep = dtm.at(low[:, 0], low[:, 1])[0] - low[:, 2] > 2.0
    assert deep.sum() >= 8 and det.is_noise(flags[len(xyz):])[deep].mean() >= 0.9 and clean <= 0.005


def test_ivf_finds_isolated_points(tile):
    recall, clean, flags, inj = found(tile, "ivf", ("high",))
    assert recall >= 0.95 and clean <= 0.005
    high = flags[inj.kind == 1]
    # most are above their block's other points (class 18); two injected points sharing a block split
    assert ((high & det.BELOW) != 0).mean() < 0.4


def test_dtm_finds_low_and_high_clusters(tile):
    recall, clean, flags, inj = found(tile, "dtm", ("low", "cluster_low", "cluster_high"))
    assert recall >= 0.95 and clean <= 0.005
    assert ((flags[inj.kind == 2] & det.DTM_LOW) != 0).all()
    assert ((flags[inj.kind == 3] & det.DTM_HIGH) != 0).all()


def test_a_wrong_formula_is_caught(tile, monkeypatch):
    """The checks above can fail: the pit test with its comparison flipped misses the low clusters, and an
    ivf whose voxels forget z (columns, not voxels) misses the isolated high points."""
    real_pits = det.pit_cells
    monkeypatch.setattr(det, "pit_cells", lambda zmin, depth, cells: real_pits(-zmin, depth, cells))
    recall, _, _, _ = found(tile, "dtm", ("cluster_low",))
    assert recall < 0.95
    monkeypatch.setattr(det, "pit_cells", real_pits)
    real_keys = det.voxel_keys
    monkeypatch.setattr(det, "voxel_keys", lambda x, y, z, size, origin=None: real_keys(x, y, 0 * z, size, origin))
    recall, _, _, _ = found(tile, "ivf", ("high",))
    assert recall < 0.95


@pytest.fixture(scope="module")
def injected_file(tile, tmp_path_factory):
    xyz, _ = tile
    inj = inject_noise(xyz, seed=2)
    path = tmp_path_factory.mktemp("inj") / "injected.laz"
    write_like(path, inj.xyz, SAMPLE)
    return path, inj


@pytest.mark.parametrize("methods", ["elm,ivf,dtm", "paper,dtm"])
def test_tiled_equals_whole_cloud_for_any_tile_size(injected_file, tmp_path, methods):
    path, inj = injected_file
    # narrower neighbourhoods than the defaults (halo 9 m, not 26) so that tiles of a few thousand points
    # are allowed on a 60,000-point file; the invariance does not depend on the sizes
    noise = NoiseConfig(methods=parse_methods(methods), ivf_res=2.0, cluster_voxel=1.0, cluster_size=6.0)
    results = []
    for tile_points in (6_007, 20_011, 1_000_000):
        out = tmp_path / f"o{tile_points}.laz"
        run = FilterRun(action=Action.classify, tile_points=tile_points, force=True, tmp_dir=str(tmp_path), noise=noise)
        from fgcloud.filtering import FilterConfig

        run_filter([open_cloud(path)], str(out), FilterConfig(radius=1.0), run)
        results.append(np.asarray(laspy.read(out).classification))
    assert np.array_equal(results[0], results[1]) and np.array_equal(results[0], results[2])
    las = laspy.read(path)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    if "paper" not in methods:
        origin = np.floor(xyz.min(axis=0))
        want = det.is_noise(detect_array(xyz - origin, noise, origin=origin))
        assert np.array_equal(results[0] != 1, want)
    assert (results[0][(inj.kind >= 0) & (inj.kind <= 2)] != 1).mean() >= 0.95  # (high clusters: > 6 m here)
    assert set(np.unique(results[0])) <= {1, 7, 18}


def test_classify_is_the_cli_default(injected_file, tmp_path):
    from fgcloud.cli.main import app

    path, inj = injected_file
    out = tmp_path / "cli.laz"
    res = CliRunner().invoke(app, ["filter", str(path), "-o", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    las = laspy.read(out)
    assert len(las.points) == len(inj.xyz)  # every point kept
    cls = np.asarray(las.classification)
    assert (cls[inj.kind == 0] == 7).mean() >= 0.95 and (cls[inj.kind == 3] == 18).mean() >= 0.95
    res = CliRunner().invoke(app, ["filter", str(path), "-o", str(tmp_path / "r.laz"), "--action", "remove",
                                   "--method", "dtm", "--quiet"])
    assert res.exit_code == 0, res.output
    assert len(laspy.read(tmp_path / "r.laz").points) < len(inj.xyz)
    res = CliRunner().invoke(app, ["filter", str(path), "-o", str(tmp_path / "x.laz"), "--method", "elm,foo"])
    assert res.exit_code != 0 and "foo" in res.output


def test_methods_parse_and_validate():
    assert parse_methods("dtm, elm,dtm") == ("elm", "dtm")
    assert parse_methods("auto") == det.AUTO
    with pytest.raises(OptionError, match="unknown method"):
        parse_methods("lasnoise")
    with pytest.raises(OptionError, match="at least one"):
        parse_methods(" , ")
    with pytest.raises(OptionError, match="ivf-res"):
        NoiseConfig(methods=("ivf",), ivf_res=0)


def test_ring_minimum_is_the_ring():
    a = np.arange(49, dtype=float).reshape(7, 7)
    got = det.ring_minimum(a, 2)
    i, j = 3, 3
    ring = [a[p, q] for p in range(7) for q in range(7) if max(abs(p - i), abs(q - j)) == 2]
    assert got[i, j] == min(ring)
    edge = det.ring_minimum(a, 2)[0, 0]  # clipped ring at a corner: its cells inside the raster
    assert edge == min(a[p, q] for p in range(3) for q in range(3) if max(p, q) == 2)


@pytest.fixture(scope="module")
def injected_catalog(tmp_path_factory):
    """The six adjacent IGN grid tiles (a real catalog, 411,318 points with the noise) with noise of every kind
    injected inside each file's box; the file paths."""
    from tests.conftest import shared

    src = tmp_path_factory.mktemp("catalog")
    for k, p in enumerate(sorted(shared("als/ign/tiles_770500_6277500").glob("*.laz"))):
        las = laspy.read(p)
        write_like(src / p.name, inject_in_box(np.stack([las.x, las.y, las.z], axis=1), seed=k), p)
    return sorted(str(p) for p in src.glob("*.laz"))


def catalog_differences(files, tmp_path, methods: str) -> int:
    """Points whose class differs between ``--catalog per-file`` (each file with its neighbours as context) and
    ``--catalog merge``."""
    from fgcloud.cli.main import app

    per, merged = tmp_path / f"per_{methods}", tmp_path / f"merged_{methods}.laz"
    per.mkdir()
    for target, mode in ((per, "per-file"), (merged, "merge")):
        res = CliRunner().invoke(app, ["filter", "-q", *files, "-o", str(target), "--catalog", mode,
                                       "--method", methods])
        assert res.exit_code == 0, res.output
    a = np.concatenate([np.asarray(laspy.read(per / Path(f).name).classification) for f in files])
    b = np.asarray(laspy.read(merged).classification)
    assert len(a) == len(b) and (b != 1).sum() > 100
    return int((a != b).sum())


def test_catalog_elm_per_file_matches_merged(injected_catalog, tmp_path):
    """ELM's reference propagates from cell to cell: with two cells of context (20 m) 6 points differed
    between a file run with its neighbours and the merged files; with ``ELM_REACH`` cells, none."""
    assert catalog_differences(injected_catalog, tmp_path, "elm") == 0


def test_dtm_does_not_depend_on_empty_raster_rows(tile):
    """A catalog's file at the catalog's outer edge gets a raster that goes on past its points (the context
    margin, on every side); the merged files' raster ends at the points. Empty rows changed the DTM near that
    edge (SMRF fills and opens them: on a 1 km tile cut into four, 18 of 20 points that differed were there);
    the raster is cut to the cells that hold points. The DTM at every point is the same bits."""
    xyz, _ = tile
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    cfg = NoiseConfig(methods=("dtm",))
    ground = []
    for pad in (0.0, 30.0):
        r = det.NoiseRasters(x.min(), y.min(), x.max() + pad, y.max() + pad, 24.0, cfg)
        r.add(x, y, z)
        r.finish()
        ground.append(np.concatenate(r.dtm.at(x, y)))
    assert np.array_equal(ground[0], ground[1])


@pytest.mark.slow
def test_catalog_per_file_matches_merged(injected_catalog, tmp_path):
    """A catalog: each file with its neighbours' points as context gives the verdicts of the merged files, for
    every method, on this real catalog (ivf by construction: voxels on map multiples, context >= its halo; elm
    and dtm read per-cloud rasters whose exactness has bounds: docs/filter.md)."""
    for methods in ("ivf", "elm", "dtm"):
        assert catalog_differences(injected_catalog, tmp_path, methods) == 0, methods


def test_low_noise_depth_is_at_least_half_a_coarse_cell(monkeypatch):
    """On a sparse survey (the 0.33 pt/m2 IGN tile: 3 m DTM cells) a bilinear DTM misses the terrain by up to
    half a cell: real ground points 1-1.5 m under it were low noise. With the half-cell floor the injected
    noise is found at precision and recall >= 0.95; with the plain 1 m depth precision falls under it."""
    from tests.conftest import shared

    las = laspy.read(shared("als/ign/test_semis_2021_0382_6565_LA93_IGN69_cropped.laz"))
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    inj = inject_noise(xyz - np.floor(xyz.min(axis=0)), seed=0)

    def precision_recall():
        noise = det.is_noise(detect_array(inj.xyz, NoiseConfig(methods=("dtm",))))
        tp = (noise & inj.truth).sum()
        return tp / noise.sum(), tp / inj.truth.sum()

    p, r = precision_recall()
    assert p >= 0.95 and r >= 0.95, (p, r)
    assert det.low_depth(1.0, 1.0) == 1.0 and det.low_depth(1.0, 3.0) == 1.5
    monkeypatch.setattr(det, "low_depth", lambda dtm_low, cell: dtm_low)
    p, r = precision_recall()
    assert p < 0.95 and r >= 0.95, (p, r)


def test_with_the_dtm_an_isolated_points_side_is_the_grounds(tile):
    """ivf or paper points are 7 under the DTM and 18 over it when the DTM is built (--method ivf,dtm or
    paper,dtm): a neighbourhood's mean puts an isolated point 4 m up under a canopy below its neighbours."""
    xyz, _ = tile
    inj = inject_noise(xyz, seed=3, share=0.001, kinds=("low", "high"))
    x, y, z = inj.xyz[:, 0], inj.xyz[:, 1], inj.xyz[:, 2]
    cfg = NoiseConfig(methods=parse_methods("ivf,dtm"))
    flags = detect_array(inj.xyz, cfg)
    grid_flags = detect_array(inj.xyz, NoiseConfig(methods=parse_methods("dtm")))  # the same DTM, no side bits
    assert ((flags & det.DTM_SIDE) != 0).all() and not ((grid_flags & det.DTM_SIDE) != 0).any()
    from fgcloud.filtering.detectors import NoiseRasters
    from fgcloud.ground.dtm import occupied_density
    from fgcloud.tiling.plan import Grid

    g = Grid.covering(np.array([x.min(), y.min()]), np.array([x.max(), y.max()]))
    rasters = NoiseRasters(g.x0, g.y0, g.x0 + g.nx * g.cell, g.y0 + g.ny * g.cell, occupied_density(x, y), cfg, None)
    rasters.add(x, y, z)
    rasters.finish()
    under = z < rasters.dtm.at(x, y)[0]
    assert np.array_equal((flags & det.BELOW) != 0, under) and 0 < under.sum() < len(z)
    # the classes follow the side, whatever the neighbours' mean says (paper_low all True, then all False)
    plain = (flags & (det.ELM | det.DTM_LOW | det.DTM_HIGH)) == 0  # as if paper flagged every point these did not
    assert under[plain].sum() > 500 and (~under[plain]).sum() > 500
    for paper_low in (np.ones(len(z), bool), np.zeros(len(z), bool)):
        codes = det.noise_classes(flags | det.PAPER, paper_low)
        assert np.array_equal(codes[plain], np.where(under[plain], 7, 18))
    # without the DTM the paper's own side stands
    assert (det.noise_classes(np.full(3, det.PAPER, np.uint8), np.array([True, False, True])) == [7, 18, 7]).all()


def test_remove_says_how_many_kept_points_the_input_called_noise(tmp_path):
    """St_Barth's producer classes 38 points 7; --action remove drops what the detectors flag and never a point for
    its input class alone, so the ones they miss stay: the summary line and the report count them (they were kept
    without a word), and name the command that drops them."""
    import json

    from fgcloud.cli.main import app
    from tests.conftest import shared

    src = shared("als/ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz")
    out, rep = tmp_path / "clean.laz", tmp_path / "r.json"
    res = CliRunner().invoke(app, ["filter", str(src), "-o", str(out), "--action", "remove", "--report", str(rep)])
    assert res.exit_code == 0, res.output
    left = int(np.isin(np.asarray(laspy.read(out).classification), [7, 18]).sum())
    report = json.loads(rep.read_text())
    assert 0 < left < 38 and report["input_noise_kept"] == left
    assert f"{left} kept points were noise (class 7/18) in the input" in res.stderr
    assert "translate --drop-classes 7,18" in res.stderr
    res = CliRunner().invoke(app, ["filter", str(src), "-o", str(tmp_path / "c.laz"), "--report", str(tmp_path / "c.json")])
    assert res.exit_code == 0 and json.loads((tmp_path / "c.json").read_text())["input_noise_kept"] == 0  # classify
