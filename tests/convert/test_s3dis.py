"""S3DIS: small rooms written in the dataset's layout (Area_N/<room>/Annotations/<class>_<k>.txt)."""

from __future__ import annotations

import laspy
import numpy as np
import pytest

from fgcloud.convert import convert
from fgcloud.convert.s3dis import find
from fgcloud.datasets import table
from fgcloud.errors import InputError, OptionError
from tests.convert.util import leftovers, xyz

CODES = {c.name: c.code for c in table("s3dis").classes}


def write_room(root, area, room, objects, seed=0):
    """objects: file stem -> number of points; returns {stem: (n, 6) rows} as written (3 decimals, RGB ints)."""
    rng = np.random.default_rng(seed)
    folder = root / area / room / "Annotations"
    folder.mkdir(parents=True)
    rows = {}
    for stem, n in objects.items():
        xyz_ = np.round(rng.uniform(-20, 40, size=(n, 3)), 3)
        rgb = rng.integers(0, 256, size=(n, 3))
        rows[stem] = np.hstack([xyz_, rgb])
        lines = [f"{x:.3f} {y:.3f} {z:.3f} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(xyz_, rgb, strict=True)]
        (folder / f"{stem}.txt").write_text("\n".join(lines) + "\n")
    return rows


OBJECTS = {"wall_1": 30, "chair_2": 11, "chair_1": 7, "table_1": 5, "stairs_1": 4, "board_1": 3}


def test_room_round_trip(tmp_path):
    rows = write_room(tmp_path / "s3dis", "Area_1", "office_1", OBJECTS)
    report = convert("s3dis", [tmp_path / "s3dis" / "Area_1" / "office_1"], tmp_path / "office_1.laz")
    assert not report.failed and report.points == sum(OBJECTS.values())
    las = laspy.read(tmp_path / "office_1.laz")
    assert las.header.point_format.id == 7
    order = sorted(OBJECTS)  # annotation files in name order: board_1, chair_1, chair_2, stairs_1, table_1, wall_1
    expected = np.vstack([rows[s] for s in order])
    assert np.allclose(xyz(las), expected[:, :3], atol=1e-9, rtol=0)  # millimetres kept exactly
    assert np.array_equal(np.stack([las.red, las.green, las.blue], axis=1), expected[:, 3:] * 257)
    names = [c.name for c in table("s3dis").classes]
    cls = [names.index("clutter" if s.startswith("stairs") else s.split("_")[0]) for s in order]
    label = np.repeat(cls, [OBJECTS[s] for s in order])
    assert np.array_equal(las["label"], label)
    assert np.array_equal(las.classification, [table("s3dis").classes[k].code for k in label])
    assert np.array_equal(las["instance"], np.repeat(np.arange(1, len(order) + 1), [OBJECTS[s] for s in order]))


@pytest.mark.parametrize("chunk", [1, 3, 8])
def test_chunk_size_does_not_change_a_byte(tmp_path, chunk):
    write_room(tmp_path / "s3dis", "Area_2", "hallway_1", OBJECTS)
    room = tmp_path / "s3dis" / "Area_2" / "hallway_1"
    convert("s3dis", [room], tmp_path / "whole.laz")
    convert("s3dis", [room], tmp_path / "chunked.laz", chunk_points=chunk)
    assert (tmp_path / "whole.laz").read_bytes() == (tmp_path / "chunked.laz").read_bytes()


def test_dataset_root_gives_one_output_per_room(tmp_path):
    root = tmp_path / "Stanford3dDataset_v1.2_Aligned_Version"
    write_room(root, "Area_1", "office_1", {"wall_1": 4})
    write_room(root, "Area_1", "office_2", {"floor_1": 5})
    write_room(root, "Area_5", "hallway_6", {"ceiling_1": 6})
    for given in (root, root / "Area_1"):
        rooms = find([given])
        assert {str(r.relative) for r in rooms} >= {"Area_1/office_1", "Area_1/office_2"}
    report = convert("s3dis", [root], tmp_path / "out")
    outs = sorted(p.relative_to(tmp_path / "out").as_posix() for p in (tmp_path / "out").rglob("*.laz"))
    assert outs == ["Area_1/office_1.laz", "Area_1/office_2.laz", "Area_5/hallway_6.laz"] and report.points == 15
    assert (laspy.read(tmp_path / "out" / "Area_5" / "hallway_6.laz").classification == CODES["ceiling"]).all()


def test_mixed_rooms_refused(tmp_path):
    root = tmp_path / "s3dis"
    write_room(root, "Area_1", "office_1", {"wall_1": 4})
    write_room(root, "Area_1", "office_2", {"floor_1": 5})
    a = root / "Area_1" / "office_1" / "Annotations" / "wall_1.txt"
    b = root / "Area_1" / "office_2" / "Annotations" / "floor_1.txt"
    with pytest.raises(OptionError, match="mixed rooms: .* 2 rooms"):
        convert("s3dis", [a, b], tmp_path / "x.laz")
    with pytest.raises(OptionError, match="mixed rooms"):
        convert("s3dis", [a, root / "Area_1" / "office_2"], tmp_path / "out")
    assert not (tmp_path / "x.laz").exists()
    # the files of one room make that room's output
    report = convert("s3dis", [a], tmp_path / "wall.laz")
    assert report.points == 4


def test_unknown_class_name(tmp_path):
    write_room(tmp_path / "s3dis", "Area_1", "office_1", {"wall_1": 4, "lamp_1": 3})
    report = convert("s3dis", [tmp_path / "s3dis" / "Area_1" / "office_1"], tmp_path / "o.laz")
    error = report.failed[0]["error"]
    assert "lamp_1.txt: class 'lamp'" in error and "is not an S3DIS class" in error and "\n" not in error
    assert not (tmp_path / "o.laz").exists() and not leftovers(tmp_path)


@pytest.mark.parametrize("bad,expected", [
    ("1.000 2.000 3.000 10 20", "line 3: expected 6 numbers (x y z r g b), found 5"),
    ("1.000 2.000 3.000 10 20\x10 30", "line 3: '20\\x10' is not a number"),  # Area_5/hallway_6's stray byte
    ("1.000 2.000 3.000 10 300 30", "line 3: colour [10.0, 300.0, 30.0] is not three integers in 0..255"),
])
def test_inconsistent_room_lines(tmp_path, bad, expected):
    write_room(tmp_path / "s3dis", "Area_5", "hallway_6", {"ceiling_1": 5, "wall_1": 3})
    path = tmp_path / "s3dis" / "Area_5" / "hallway_6" / "Annotations" / "ceiling_1.txt"
    lines = path.read_text().splitlines()
    lines.insert(2, bad)
    path.write_text("\n".join(lines) + "\n")
    report = convert("s3dis", [tmp_path / "s3dis"], tmp_path / "out", chunk_points=2)  # line 3 is in block 2
    error = report.failed[0]["error"]
    assert error.startswith(f"{path}: {expected}"), error
    assert not list((tmp_path / "out").rglob("*.laz")) and not leftovers(tmp_path)


def test_blank_lines_are_not_points(tmp_path):
    write_room(tmp_path / "s3dis", "Area_1", "wc_1", {"floor_1": 4})
    path = tmp_path / "s3dis" / "Area_1" / "wc_1" / "Annotations" / "floor_1.txt"
    path.write_text(path.read_text().replace("\n", "\n\n", 2) + "\n\n")
    assert convert("s3dis", [path.parent.parent], tmp_path / "o.laz").points == 4


def test_not_a_room(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no S3DIS rooms under it"):
        find([tmp_path / "empty"])
    (tmp_path / "room" / "Annotations").mkdir(parents=True)
    assert "no annotation files" in convert("s3dis", [tmp_path / "room"], tmp_path / "r.laz").failed[0]["error"]


def test_a_nan_coordinate_names_its_annotation_file(tmp_path):
    # the error named the room, and its line number could be in any of the room's files
    root = tmp_path / "s3dis"
    write_room(root, "Area_1", "office_1", {"ceiling_1": 5, "chair_1": 5})
    chair = root / "Area_1" / "office_1" / "Annotations" / "chair_1.txt"
    lines = chair.read_text().splitlines()
    lines[2] = "nan " + lines[2].split(" ", 1)[1]
    chair.write_text("\n".join(lines) + "\n")
    report = convert("s3dis", [root / "Area_1" / "office_1"], tmp_path / "out")
    assert len(report.failed) == 1
    assert "chair_1.txt: line 3: coordinate is NaN or infinite" in str(report.failed[0]), report.failed
