"""Degenerate geometry: stacks of identical points, lattices of a few positions, flat surfaces at 10^5 points
per m2. The searches used to scan every point of a stack per query (10^5 identical points: 24-170 s for the
filter, 95 s for pykdtree); now they search the distinct points, each standing for its copies, or a finer
grid, with results bit-identical to the plain search wherever both run.

The time bounds are generous (the quadratic searches take minutes at these sizes, the fixed ones well under
a second); they catch a return of the quadratic cost, not a slow machine. They are asserted only in the slow
suite (the ``timed`` cases): the fast suite checks the same results and holds no wall-clock bound.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from fgcloud.spatial import gridsearch
from fgcloud.spatial import knn as knn_module
from fgcloud.spatial.distinct import distinct_rows
from fgcloud.spatial.gridknn import knn_self
from fgcloud.spatial.knn import knn
from fgcloud.spatial.sampling import fps_indices

#: seconds a search of N_STACK degenerate points may take (the quadratic searches: minutes)
GENEROUS_S = 30.0
N_STACK = 200_000


#: each timed test runs in the fast suite for its results, and in the slow suite with its time bound as well
TIMED = [pytest.param(False, id="results"), pytest.param(True, id="timed", marks=pytest.mark.slow)]


def _bounded(timed: bool, took: float, what: str) -> None:
    if timed:
        assert took < GENEROUS_S, f"{what} took {took:.1f} s"


def _timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t


def _warm():
    """Compile (or load) every kernel on a small input first, so the timings below are of the search."""
    pts = np.full((5000, 3), 0.5, np.float32)
    gridsearch.radius_stats(pts, len(pts), 16, 1.0)
    gridsearch.radius_count(pts, 16, 1.0)
    knn_self(pts, 16)


def _plane(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.c_[rng.random((n, 2)), np.full(n, 0.5)].astype(np.float32)


@pytest.mark.parametrize("timed", TIMED)
@pytest.mark.parametrize("kind", ["identical", "lattice", "plane"])
def test_radius_search_on_degenerate_points_is_not_quadratic(kind, timed):
    _warm()
    if kind == "identical":
        pts = np.full((N_STACK, 3), 0.5, np.float32)
    elif kind == "lattice":  # 27 positions 1 mm apart (LAS quantisation makes near-identical points this)
        pts = (np.random.default_rng(1).integers(0, 3, (N_STACK, 3)) * 0.001 + 0.5).astype(np.float32)
    else:
        pts = _plane(N_STACK)
    (count, s1, _, _), took = _timed(gridsearch.radius_stats, pts, len(pts), 16, 1.0)
    _bounded(timed, took, f"radius_stats on {N_STACK} {kind} points")
    assert (count == 16).all()
    if kind == "identical":
        assert (s1 == 0).all()
    capped, took = _timed(gridsearch.radius_count, pts, 16, 1.0)
    _bounded(timed, took, f"radius_count on {N_STACK} {kind} points")
    assert (capped == 16).all()


def _cloud_with_stacks_and_a_roof(seed=2):
    """Scattered points, stacks of 1-60 copies of some of them, and a flat, dense roof; coordinates on a 1 cm
    grid, as LAS stores them, so that there are ties in distance and in z."""
    rng = np.random.default_rng(seed)
    base = rng.random((2500, 3)) * [20, 20, 3]
    stacks = np.repeat(base[:200], rng.integers(1, 60, 200), axis=0)
    roof = np.c_[rng.random((4000, 2)) * 2 + 5, np.full(4000, 2.0)]
    pts = np.concatenate([base, stacks, roof])[rng.permutation(len(base) + len(stacks) + 4000)]
    return (np.round(pts * 100) / 100).astype(np.float32)


@pytest.mark.parametrize("k,r", [(4, 0.5), (16, 1.0), (24, 1.5)])
def test_distinct_points_and_the_fine_grid_give_the_plain_searchs_bits(monkeypatch, k, r):
    pts = _cloud_with_stacks_and_a_roof()
    n = len(pts) - 500  # the rest is halo
    monkeypatch.setattr(gridsearch, "DUPLICATE_PAIRS_PER_POINT", 10**12)
    monkeypatch.setattr(gridsearch, "TIED_PAIRS_PER_POINT", 10**12)
    plain = gridsearch.radius_stats(pts, n, k, r), gridsearch.radius_count(pts, k, r, n)
    grids = []
    monkeypatch.setattr(gridsearch, "FINE_POINTS_PER_COLUMN", 1)  # columns of a few points: several across r
    monkeypatch.setattr(gridsearch, "_grid", lambda *a, _g=gridsearch._grid: grids.append(a[2:]) or _g(*a))
    for dup, tied in ((-1, 10**12), (10**12, -1), (-1, -1)):
        monkeypatch.setattr(gridsearch, "DUPLICATE_PAIRS_PER_POINT", dup)
        monkeypatch.setattr(gridsearch, "TIED_PAIRS_PER_POINT", tied)
        grids.clear()
        got = gridsearch.radius_stats(pts, n, k, r), gridsearch.radius_count(pts, k, r, n)
        for a, b in zip(plain[0], got[0], strict=True):
            assert np.array_equal(a, b), (dup, tied)
        assert np.array_equal(plain[1], got[1]), (dup, tied)
        if tied < 0:
            assert any(g and g[0] > 1 for g in grids), "the fine grid was not used"


@pytest.mark.parametrize("timed", TIMED)
def test_knn_on_identical_points_is_not_quadratic(timed):
    _warm()
    pts = np.full((N_STACK, 3), 0.5, np.float32)
    (d, i), took = _timed(knn, pts, pts, 16)
    _bounded(timed, took, f"knn on {N_STACK} identical points")
    assert (d == 0).all() and (i == np.arange(16)).all()  # the lowest indices of the stack
    (d, i), took = _timed(knn_self, pts, 16)
    _bounded(timed, took, f"knn_self on {N_STACK} identical points")
    assert (d == 0).all() and (i == np.arange(16)).all()


def test_knn_on_distinct_points_keeps_the_trees_distances(monkeypatch):
    rng = np.random.default_rng(3)
    base = rng.random((3000, 3)).astype(np.float32)
    pts = np.repeat(base, rng.integers(1, 12, 3000), axis=0)
    queries = np.concatenate([pts[::7], rng.random((500, 3)).astype(np.float32)])
    monkeypatch.setattr(knn_module, "DUPLICATE_PAIRS_PER_POINT", 10**12)
    d_ref, i_ref = knn(pts, queries, 16)
    monkeypatch.setattr(knn_module, "DUPLICATE_PAIRS_PER_POINT", -1)
    d, i = knn(pts, queries, 16)
    np.testing.assert_array_equal(d, d_ref)
    # the indices are points at those distances (which of tied points: the lowest index of a stack)
    got = np.sqrt(((pts[i] - queries[:, None, :]) ** 2).sum(axis=2, dtype=np.float32))
    np.testing.assert_allclose(got, d, rtol=1e-6, atol=1e-7)
    assert all(len(set(row)) == 16 for row in i.tolist())


@pytest.mark.parametrize("timed", TIMED)
def test_fps_on_few_positions_takes_each_position_and_is_not_quadratic(timed):
    pts = np.full((N_STACK, 3), 0.5)
    idx, took = _timed(fps_indices, pts, N_STACK // 10, 7)
    _bounded(timed, took, f"fps on {N_STACK} identical points")
    assert len(idx) == N_STACK // 10 and 7 in idx and (np.diff(idx) > 0).all()
    lattice = np.random.default_rng(4).integers(0, 3, (50_000, 3)) * 0.001
    idx = fps_indices(lattice, 100)
    assert len(np.unique(lattice[idx], axis=0)) == 27  # every position once, then ties


def test_distinct_rows_groups_by_bits():
    pts = np.array([[1, 2, 3], [0, 0, 0], [1, 2, 3], [-0.0, 0, 0], [1, 2, 3]], np.float32)
    first, inverse, count = distinct_rows(pts)
    assert sorted(count.tolist()) == [1, 1, 3]
    assert inverse[0] == inverse[2] == inverse[4] and inverse[1] != inverse[3]  # -0.0 is its own point
    assert first[inverse[0]] == 0
