"""The class tables: the papers' class counts, distinct codes, user codes in each dataset's block."""

from __future__ import annotations

import pytest

from fgcloud.classes import ClassMap
from fgcloud.datasets import TABLES, source_codes, table
from fgcloud.errors import RegistryError
from tests.conftest import REPO

ASPRS_STANDARD = set(range(0, 19))
BLOCKS = {"semantickitti": 100, "s3dis": 120, "semantic3d": 140, "npm3d": 160, "toronto3d": 180, "dales": 200}


@pytest.mark.parametrize("name,scored,unlabeled", [
    ("semantickitti", 19, "unlabeled"), ("s3dis", 13, None), ("semantic3d", 8, "unlabeled"),
    ("npm3d", 9, "unclassified"), ("toronto3d", 8, "unclassified"), ("dales", 8, "unknown")])
def test_class_counts_as_the_papers(name, scored, unlabeled):
    t = table(name)
    assert len(t.scored) == scored
    assert (t.classes[t.unlabeled].name if t.unlabeled is not None else None) == unlabeled
    if unlabeled:
        assert t.classes[t.unlabeled].code == 1  # ASPRS unclassified


@pytest.mark.parametrize("name", list(TABLES))
def test_codes_distinct_and_in_the_dataset_block(name):
    t = table(name)
    codes = [c.code for c in t.classes]
    assert len(set(codes)) == len(codes) and len({c.name for c in t.classes}) == len(t.classes)
    for c in t.classes:
        assert c.code in ASPRS_STANDARD or c.code == BLOCKS[name] + c.id
    # every raw id maps to a class; the class map is a valid ClassMap over the scored classes
    assert set(t.learning_map) == set(t.raw_names)
    cmap = ClassMap.from_dict(t.class_map())
    assert cmap.names == tuple(c.name for c in t.scored)
    assert source_codes()[name] == {code: cmap.names[k] for code, k in cmap.codes.items()}


def test_semantickitti_learning_map():
    t = table("semantickitti")
    assert len(t.raw_names) == 34
    name = {raw: t.classes[t.learning_map[raw]].name for raw in t.raw_names}
    assert name[252] == "car" and name[254] == "person" and name[60] == "road" and name[13] == "other-vehicle"
    assert name[1] == name[52] == name[99] == "unlabeled"
    assert {c.name: c.code for c in t.classes if c.code < 64} == {"unlabeled": 1, "road": 11, "building": 6,
                                                                  "vegetation": 5, "terrain": 2}


def test_unknown_dataset():
    with pytest.raises(RegistryError, match="valid: semantickitti, s3dis"):
        table("kitti")


@pytest.mark.parametrize("name", list(TABLES))
def test_docs_show_the_tables_as_the_code_has_them(name):
    """docs/datasets.md's class tables are the code's: id, name, LAS code and whether it is scored."""
    doc = (REPO / "docs" / "datasets.md").read_text()
    t = table(name)
    for c in t.classes:
        row = f"| {c.id} | {c.name} | {c.code} | {'no' if c.id == t.unlabeled else 'yes'} |"
        assert row in doc, row
