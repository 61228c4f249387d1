"""Run a serial compiled kernel over row ranges on several threads (numba ``nogil`` kernels).

numba's ``parallel=True`` compiles a kernel in 3-6 s the first time it is used (then it is cached); the
same loop as a serial ``@njit(nogil=True)`` kernel compiles in a third of that, and Python threads
give it the cores. ``split(kernel, n, *args)`` calls ``kernel(lo, hi, *args)`` on contiguous ranges of ``[0, n)``, on
``numba.get_num_threads()`` threads at once (that count follows ``numba.set_num_threads`` of the calling
thread, as a parallel kernel's would), inside a ``native_section``: a stop signal waits until every range
is done.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

from fgcloud.runner.signals import native_section

#: rows below which a kernel runs on the calling thread alone
MIN_ROWS_PER_THREAD = 512
#: ranges per thread
PARTS_PER_THREAD = 4


def split(kernel, n: int, *args) -> None:
    import numba

    threads = max(1, min(numba.get_num_threads(), n // MIN_ROWS_PER_THREAD))
    with native_section():
        if threads == 1:
            kernel(0, n, *args)
            return
        parts = threads * PARTS_PER_THREAD  # more ranges than threads: a slow range does not hold up the rest
        bounds = [n * t // parts for t in range(parts + 1)]
        with ThreadPoolExecutor(threads) as pool:
            for f in [pool.submit(kernel, bounds[t], bounds[t + 1], *args) for t in range(parts)]:
                f.result()
