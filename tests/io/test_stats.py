"""``fgcloud stats``'s figures against the file's own records (io/stats.py)."""

from __future__ import annotations

from fgcloud.io import open_cloud
from fgcloud.io.stats import file_stats
from tests.conftest import FIXTURES, shared


def test_extra_dims_of_every_extra_bytes_vlr():
    """IGN's file has two Extra Bytes VLRs (Deviation; confidence). laspy reads the first only and names the
    byte the second describes 'ExtraBytes': stats listed a dimension the file does not have and left out its
    'confidence', which segment --probabilities then refused as already present."""
    cloud = open_cloud(shared("als/ign/las_with_several_extra_byte_bloc.laz"))
    assert file_stats(cloud, duplicates=False)["extra_dims"] == ["Deviation", "confidence"]


def test_extra_dims_of_one_vlr_and_of_none():
    assert file_stats(open_cloud(FIXTURES / "crop_duplicate.laz"), duplicates=False)["extra_dims"] == [
        "Infrared", "Deviation", "confidence"]
    assert file_stats(open_cloud(FIXTURES / "warsaw_small.las"), duplicates=False)["extra_dims"] == []
