"""benchmarks/transfer.py's scoring and docs/model-selection.md's rule, on figures small enough to check by hand."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "transfer.py"


@pytest.fixture(scope="module")
def transfer():
    spec = importlib.util.spec_from_file_location("transfer", _PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


NAMES = ("ground", "vegetation", "building", "water", "bridge")


def test_ground_non_ground_score(transfer):
    cm = np.zeros((5, 5), np.int64)
    cm[0] = [90, 5, 5, 0, 0]  # ground: 10 predicted non-ground
    cm[2] = [20, 30, 50, 0, 0]  # object (placeholder code 6 -> building): 20 predicted ground
    got = transfer.file_scores(cm, NAMES, two_class=True)
    assert got["per_class"]["ground"] == pytest.approx(90 / 120)
    assert got["per_class"]["non-ground"] == pytest.approx(80 / 110)  # vegetation and building both count
    assert got["nonground_recall"] == pytest.approx(0.8)
    assert got["miou"] == pytest.approx((90 / 120 + 80 / 110) / 2)
    everything_ground = np.zeros((5, 5), np.int64)
    everything_ground[0, 0], everything_ground[2, 0] = 100, 100
    assert transfer.file_scores(everything_ground, NAMES, two_class=True)["miou"] == pytest.approx(0.25)


def _res(countries):
    worst = min(countries, key=countries.get)
    return {"countries": countries, "worst_country": worst, "worst_country_score": countries[worst],
            "mean_over_countries": float(np.mean(list(countries.values())))}


def test_rule_floor_then_worst_country_then_mean(transfer):
    forest = _res({"FR": 0.6, "DE": 0.5})
    results = {"a": _res({"FR": 0.9, "DE": 0.49}),  # best worst-country of all, but below the forest on DE
               "b": _res({"FR": 0.7, "DE": 0.60}), "c": _res({"FR": 0.8, "DE": 0.595}),  # tied: c has the better mean
               transfer.FOREST: forest}
    choice, why = transfer.select(results)
    assert choice == "c" and any("a: not eligible" in w for w in why)
    results["c"] = _res({"FR": 0.8, "DE": 0.58})  # no longer within 0.01
    assert transfer.select(results)[0] == "b"


def test_rule_without_an_eligible_candidate(transfer):
    results = {"a": _res({"FR": 0.9, "DE": 0.3}), "b": _res({"FR": 0.5, "DE": 0.45}),
               transfer.FOREST: _res({"FR": 0.95, "DE": 0.5})}
    choice, why = transfer.select(results)
    assert choice == "b" and any("no candidate is eligible" in w for w in why)


def test_countries(transfer):
    assert transfer.country("als/pdal/autzen_class.las") == "US"
    assert transfer.country("als/ign/lidar-prod/prio4_bridge_with_probas.las") == "FR"
    assert transfer.country("als/de/isprs/samp11-utm.laz") == "DE"
