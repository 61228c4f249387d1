"""Issue #28's robustness criteria for the default model, on three validation files from three countries, each
clean and as ten other sensors or producers would record it (``fgcloud.bench.perturb``): no class above 95% of
the points where the truth has below 70% of it, and at least half the clean-file mIoU.

The whole matrix (every shipped model x the seven validation files) is ``benchmarks/robustness.py``; its JSON
(``benchmarks/results/robustness.json``) gave the figures of the known failures below. They are keyed by model,
so the test follows ``DEFAULT`` when it changes: a new default is held to every cell it has not been measured
to fail, and a fixed cell shows as XPASS (strict: the entry must then go).
"""

from __future__ import annotations

import laspy
import pytest

from fgcloud.bench.perturb import PERTURBATIONS
from fgcloud.bench.robustness import score_cell
from fgcloud.models.pretrained import DEFAULT, resolve_weights
from fgcloud.models.weights import load_model
from tests.conftest import shared

#: name -> (path in ../shared/data, class source): LAS 1.4 pf8 IGN 24 pt/m2, LAS 1.4 pf6 Danish 1 pt/m2 without
#: a CRS record, LAS 1.2 pf1 Australian house 32 pt/m2 (validation files of configs/multi-country-ft2.toml)
FILES = {
    "ign": ("als/ign/tiles_770500_6277500/test_data_77060_627760_LA93_IGN69.laz", "ign"),
    "dk": ("als/dk/1km_6171_727_decimated.las", "asprs"),
    "house": ("als/au/house.laz", "asprs"),
}

# low1 (1% of the points 20-25 m under the ground) failed for every model until session 12's supported minimum
# (ground/dtm.py): the DTM sank 23-25 m. fgnet-v0-ign still fails: its height input is the 10 m cell minimum.
#: (model, file, perturbation) -> why it fails, with the figure measured by benchmarks/robustness.py (seed 0)
KNOWN_FAILURES = {
    ("fgnet-v0-ign-dtm", "ign", "thin10"): "mIoU 0.433 vs 0.909 clean (2.4 pt/m2: below its 8-39 pt/m2 training)",
    ("fgnet-v0-ign-dtm", "house", "thin10"): "mIoU 0.332 vs 0.868 clean (3.2 pt/m2: below its training range)",
    ("fgnet-v0-ign-dtm", "house", "single"): "mIoU 0.374 vs 0.868 clean (54.8% building, truth 13.2%)",
    ("fgnet-v0-ign", "ign", "thin10"): "mIoU 0.396 vs 0.900 clean",
    ("fgnet-v0-ign", "ign", "low1"): "mIoU 0.217 vs 0.900 clean (79.7% building)",
    ("fgnet-v0-ign", "dk", "thin10"): "99.7% building where the truth has 18.5%",
    ("fgnet-v0-ign", "dk", "single"): "99.6% building where the truth has 18.5%",
    ("fgnet-v0-ign", "house", "low1"): "100.0% building where the truth has 13.2%, mIoU 0.044 vs 0.732",
}


def _cells():
    for file in FILES:
        for perturbation in PERTURBATIONS:
            reason = KNOWN_FAILURES.get((DEFAULT, file, perturbation))
            marks = [pytest.mark.xfail(strict=True, reason=f"{DEFAULT}: {reason}")] if reason else []
            yield pytest.param(file, perturbation, marks=marks, id=f"{file}-{perturbation}")


@pytest.fixture(scope="module")
def model():
    return load_model(resolve_weights(DEFAULT))


@pytest.fixture(scope="module")
def clouds():
    """name -> (LasData, source, clean cell), read and scored once."""
    return {}


def _clean(clouds: dict, model, file: str):
    if file not in clouds:
        rel, source = FILES[file]
        las = laspy.read(shared(rel))
        clouds[file] = (las, source, score_cell(model, las, source, None))
    return clouds[file]


@pytest.mark.slow
@pytest.mark.parametrize("file", list(FILES))
def test_the_clean_file_does_not_collapse(model, clouds, file):
    _, _, clean = _clean(clouds, model, file)
    assert clean["violations"] == [], clean


@pytest.mark.slow
@pytest.mark.parametrize(("file", "perturbation"), list(_cells()))
def test_the_default_model_survives_the_perturbation(model, clouds, file, perturbation):
    las, source, clean = _clean(clouds, model, file)
    cell = score_cell(model, las, source, perturbation, clean_miou=clean["miou"])
    assert cell["violations"] == [], (f"{DEFAULT} on {file} ({perturbation}): mIoU {cell['miou']:.3f}, clean "
                                      f"{clean['miou']:.3f}; top {cell['top_class']} {cell['top_share']:.1%} "
                                      f"(truth {cell['truth_share_of_top']:.1%})")
