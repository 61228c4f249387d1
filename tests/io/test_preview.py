"""``fgcloud preview`` and ``segment --preview`` on real files: a top-down PNG, streamed."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest
from PIL import Image

from fgcloud.errors import InputError, OptionError
from fgcloud.io import open_cloud
from fgcloud.preview import CLASS_COLOURS, Raster, render
from tests.conftest import REPO, SAMPLE, shared
from tests.lasraw import read_raw

TILES = "als/ign/tiles_770500_6277500"


def fgcloud(*args, tmp: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fgcloud", *map(str, args)], capture_output=True, cwd=REPO,
                          env=dict(os.environ, TMPDIR=str(tmp)), timeout=600)


def test_each_pixel_shows_its_highest_point():
    las = laspy.read(SAMPLE)
    x, y, z = np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)
    cls = np.asarray(las.classification).astype(np.int32)
    raster = Raster(float(x.min()), float(y.max()), 2.0, 26, 26, "class")
    for s in range(0, len(x), 7_919):  # many small chunks: the answer must not depend on them
        raster.add(x[s:s + 7_919], y[s:s + 7_919], z[s:s + 7_919], cls[s:s + 7_919])
    ix = np.clip(((x - x.min()) / 2.0).astype(int), 0, 25)
    iy = np.clip(((y.max() - y) / 2.0).astype(int), 0, 25)
    lin = iy * 26 + ix
    checked = 0
    for p in np.unique(lin)[::37]:
        at = np.flatnonzero(lin == p)
        top = at[z[at] == z[at].max()][-1]  # ties: the last in file order
        assert raster.top[p] == z[top] and raster.value[p] == cls[top]
        checked += 1
    assert checked > 10
    assert raster.points == len(x)
    assert sum(raster.classes.values()) == len(x)


def test_class_preview_of_a_real_file_has_the_class_colours(tmp_path):
    cloud = open_cloud(SAMPLE)
    try:
        png = render([cloud], by="class", size=400)
    finally:
        cloud.close()
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    assert image.shape[1] > 400  # the raster plus the legend panel
    colours = {tuple(c) for c in image.reshape(-1, 3)[::3]}
    present = np.unique(laspy.read(SAMPLE).classification)
    for code in present:
        assert CLASS_COLOURS[int(code)] in colours, code


def test_preview_is_the_same_for_any_chunk_size():
    cloud = open_cloud(SAMPLE)
    try:
        a = render([cloud], by="height", size=300)
        original = cloud.chunks
        cloud.chunks = lambda chunk_size=0: original(10_007)
        b = render([cloud], by="height", size=300)
    finally:
        cloud.close()
    assert a == b


def test_a_catalog_is_one_mosaic(tmp_path):
    folder = shared(TILES)
    out = tmp_path / "mosaic.png"
    r = fgcloud("preview", folder, "-o", out, "--by", "intensity", "--size", "300", "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    image = Image.open(out)
    assert image.format == "PNG"
    # the six 50 m tiles make a 150 x 100 m mosaic: the raster is 300 x 200 pixels beside the legend
    arr = np.asarray(image.convert("RGB"))
    raster = arr[:, :300]
    assert (raster != 255).any(axis=2)[:200].mean() > 0.9  # drawn where the tiles are
    assert (raster[205:] == 255).all()  # and nothing below the mosaic


def test_stdout_and_errors(tmp_path):
    r = fgcloud("preview", SAMPLE, "-o", "-", "--size", "64", "--by", "height", tmp=tmp_path)
    assert r.returncode == 0 and r.stdout[:8] == b"\x89PNG\r\n\x1a\n"
    r = fgcloud("preview", SAMPLE, "-o", tmp_path / "x.jpg", tmp=tmp_path)
    assert r.returncode == 2 and b"give a .png file name" in r.stderr and not (tmp_path / "x.jpg").exists()
    (tmp_path / "y.png").write_bytes(b"keep")
    r = fgcloud("preview", SAMPLE, "-o", tmp_path / "y.png", tmp=tmp_path)
    assert r.returncode == 2 and b"exists" in r.stderr and (tmp_path / "y.png").read_bytes() == b"keep"
    with pytest.raises(OptionError, match="--by"):
        render([], by="colour")


def test_no_points_is_an_error(tmp_path):
    empty = open_cloud(shared("io/no-points.las"))
    try:
        with pytest.raises(InputError, match="no-points.las: no points to draw"):
            render([empty])
    finally:
        empty.close()


def test_segment_writes_a_preview_of_its_labels(tmp_path, tiny_weights):
    out, png = tmp_path / "labels.laz", tmp_path / "labels.png"
    r = fgcloud("segment", SAMPLE, "-o", out, "--weights", tiny_weights, "--preview", png, "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    assert out.exists() and Image.open(png).format == "PNG"
    # an existing preview is refused before any work, like an existing output
    out.unlink()
    r = fgcloud("segment", SAMPLE, "-o", out, "--weights", tiny_weights, "--preview", png, tmp=tmp_path)
    assert r.returncode == 2 and b"--preview" in r.stderr and not out.exists()


def test_a_file_without_crs_and_the_size_asked(tmp_path):
    cloud = open_cloud(shared("io/sample_nc.las"))
    try:
        assert cloud.crs.name is None
        png = render([cloud], by="height", size=300)
    finally:
        cloud.close()
    image = Image.open(io.BytesIO(png))
    assert image.format == "PNG"
    arr = np.asarray(image.convert("RGB"))
    # the raster's longer side is the --size asked (the legend panel is beside it)
    drawn = (arr != 255).any(axis=2)
    cols, rows = np.flatnonzero(drawn[:, :300].any(axis=0)), np.flatnonzero(drawn[:, :300].any(axis=1))
    assert max(cols.max() + 1, rows.max() + 1) >= 290


def test_files_in_different_crs_are_refused():
    a, b = open_cloud(shared("als/au/house.laz")), open_cloud(shared("als/forest/MixedConifer.laz"))
    try:
        with pytest.raises(InputError, match="different CRSs"):
            render([a, b])
    finally:
        a.close()
        b.close()


def test_segment_extra_dim_preview_draws_the_predictions(tmp_path, tiny_weights):
    out, png = tmp_path / "labels.laz", tmp_path / "labels.png"
    r = fgcloud("segment", SAMPLE, "-o", out, "--weights", tiny_weights, "--write", "extra-dim", "--preview", png,
                "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    cloud = open_cloud(out)
    try:
        assert Image.open(png).tobytes() == Image.open(io.BytesIO(render([cloud], class_dim="pred_class"))).tobytes()
        assert Image.open(png).tobytes() != Image.open(io.BytesIO(render([cloud]))).tobytes()
    finally:
        cloud.close()
    r = fgcloud("segment", SAMPLE, "-o", tmp_path / "x.laz", "--weights", tiny_weights, "--preview", "-", tmp=tmp_path)
    assert r.returncode == 2 and b"give a .png file name" in r.stderr and b"stdout" not in r.stderr


def test_extra_dim_preview_of_a_file_with_two_extra_bytes_vlrs(tmp_path, tiny_weights):
    """IGN's file has two Extra Bytes VLRs; segment adds pred_class to the second, which laspy does not read:
    the preview failed ('has no pred_class dimension to draw', exit 2) after the labels were committed."""
    src = shared("als/ign/las_with_several_extra_byte_bloc.laz")
    out, png = tmp_path / "labels.laz", tmp_path / "labels.png"
    r = fgcloud("segment", src, "-o", out, "--weights", tiny_weights, "--write", "extra-dim", "--preview", png,
                "--bounds", "484850,6632850,484900,6632900", "-q", tmp=tmp_path)
    assert r.returncode == 0, r.stderr
    cloud = open_cloud(out)
    try:
        drawn = Image.open(png).tobytes()
        assert drawn == Image.open(io.BytesIO(render([cloud], class_dim="pred_class"))).tobytes()
        assert drawn != Image.open(io.BytesIO(render([cloud]))).tobytes()
        records = next(iter(cloud.chunks()))
        for name in ("pred_class", "confidence"):  # the bytes as an independent reader finds them
            np.testing.assert_array_equal(cloud.layout.extra_values(records, name), read_raw(out).extra(name))
    finally:
        cloud.close()
