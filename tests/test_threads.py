"""``fgcloud._threads.split``: every row once, on the threads numba is set to, errors raised in the caller."""

from __future__ import annotations

import threading

import numba
import numpy as np
import pytest
from numba import njit

from fgcloud._threads import split


@njit(nogil=True)
def _mark(lo, hi, out):
    for i in range(lo, hi):
        out[i] += 1


def test_every_row_once():
    for n in (0, 1, 511, 512, 5000, 100_003):
        out = np.zeros(n, np.int64)
        split(_mark, n, out)
        assert (out == 1).all()


def test_threads_follow_numba_and_errors_reach_the_caller():
    seen = set()

    def kernel(lo, hi):
        seen.add(threading.get_ident())
        if lo == 0:
            raise ValueError("range 0 failed")

    with pytest.raises(ValueError, match="range 0 failed"):
        split(kernel, 100_000)
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        seen.clear()
        split(lambda lo, hi: seen.add(threading.get_ident()), 100_000)
        assert seen == {threading.get_ident()}  # one thread: the caller's
    finally:
        numba.set_num_threads(old)
