"""ground's work is bounded by the cloud, whatever --window and --cell say (issue 32, item 10):
--window 1e12 and --cell 1e-5 on a 14k-point file ran past 120 s (the latter at 0.75 GB)."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from fgcloud.errors import OptionError
from fgcloud.ground import GroundConfig
from fgcloud.ground.dtm import dtm_of_points
from tests.conftest import FIXTURES, shared

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def terrain(n: int = 3000, seed: int = 0):
    """A sloped plane 60 x 40 m with a 10 m box on it (about 1.25 points per m2)."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 60, n), rng.uniform(0, 40, n)
    z = 0.05 * x + np.where((abs(x - 30) < 5) & (abs(y - 20) < 5), 10.0, 0.0)
    return x, y, z


def test_a_window_wider_than_the_raster_is_the_raster_and_quick(monkeypatch):
    from scipy import ndimage

    x, y, z = terrain()
    wide = dtm_of_points(x, y, z, GroundConfig(cell=1.0, window=200.0))  # 200 cells: past the 61 x 41 raster
    steps, opening = [], ndimage.maximum_filter

    def counted(*args, **kw):  # one call per opening step (and a few for the plateaus)
        steps.append(1)
        if len(steps) > 1000:
            raise AssertionError("the opening is not capped at the raster's size")  # uncapped: 1e12 steps
        return opening(*args, **kw)

    monkeypatch.setattr(ndimage, "maximum_filter", counted)
    huge = dtm_of_points(x, y, z, GroundConfig(cell=1.0, window=1e12))
    assert 0 < len(steps) <= 200, len(steps)  # about the raster's longer side (61 cells), not window / cell
    assert np.array_equal(wide.z, huge.z) and wide.objects == huge.objects > 0


def test_a_cell_far_below_the_point_spacing_is_refused():
    x, y, z = terrain()
    with pytest.raises(OptionError, match=r"--cell 1e-05: finer than 0.25 of the cloud's mean point spacing .* "
                                          r"give --cell 0\.\d+ or more"):
        dtm_of_points(x, y, z, GroundConfig(cell=1e-5))
    dtm_of_points(x, y, z, GroundConfig(cell=0.5))  # under one spacing (0.9 m) is still a DTM


@pytest.mark.parametrize("option", [["--window", "1e12"], ["--cell", "1e-5"]])
def test_the_cli_refuses_them_at_once(tmp_path, option, monkeypatch):
    from fgcloud.ground import dtm

    def never(*args, **kw):
        raise AssertionError("the DTM was computed before the refusal")

    monkeypatch.setattr(dtm, "smrf", never)  # "at once": before any DTM work, however fast the machine
    src = shared("io/sample_nc.las")  # the 14,408-point file of the report
    res = invoke("ground", "-q", src, "-o", tmp_path / "g.las", *option)
    assert res.exit_code == 2, (res.output, res.exception)
    assert option[0] in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "g.las").exists()


def test_the_smallest_cell_the_error_offers_runs(tmp_path):
    src = FIXTURES / "warsaw_small.las"
    res = invoke("ground", "-q", src, "-o", tmp_path / "g.las", "--cell", "1e-5")
    assert res.exit_code == 2
    offered = res.stderr.split("give --cell ")[1].split()[0]
    res = invoke("ground", "-q", src, "-o", tmp_path / "g.las", "--cell", offered)
    assert res.exit_code == 0, res.output
