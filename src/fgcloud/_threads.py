"""Run a serial compiled kernel over row ranges on several threads (numba ``nogil`` kernels).

numba's ``parallel=True`` compiles a kernel in 3-6 s the first time it is used (then it is cached); the
same loop as a serial ``@njit(nogil=True)`` kernel compiles in a third of that, and Python threads
give it the cores. ``split(kernel, n, *args)`` calls ``kernel(lo, hi, *args)`` on contiguous ranges of ``[0, n)``, on
``numba.get_num_threads()`` threads at once (that count follows ``numba.set_num_threads`` of the calling
thread, as a parallel kernel's would), inside a ``native_section``.

The ranges are blocks of at most ``BLOCK_ROWS`` rows, taken in turn by the threads: a stop signal
(``fgcloud.signals``) is handled by the waiting main thread, the threads take no block after it,
and it is raised once the blocks in progress are done, instead of after the whole kernel (on a calling
thread other than the main one, as ``Interrupted``).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

from fgcloud.signals import cancelled, checkpoint, native_section

#: rows below which a kernel runs on the calling thread alone
MIN_ROWS_PER_THREAD = 512
#: ranges per thread, at least
PARTS_PER_THREAD = 4
#: rows per range, at most: how much work is left to finish after a stop signal
BLOCK_ROWS = 16384


def split(kernel, n: int, *args) -> None:
    import numba

    threads = max(1, min(numba.get_num_threads(), n // MIN_ROWS_PER_THREAD))
    # more ranges than threads: a slow range does not hold up the rest
    parts = max(threads * PARTS_PER_THREAD if threads > 1 else 1, -(-n // BLOCK_ROWS))
    bounds = [n * t // parts for t in range(parts + 1)]
    with native_section():
        if threads == 1:
            for t in range(parts):
                kernel(bounds[t], bounds[t + 1], *args)
                checkpoint()
            return
        blocks = iter(range(parts))  # shared: each thread takes the next block (next() holds the GIL)

        def work() -> None:
            for t in blocks:
                if cancelled():
                    return
                kernel(bounds[t], bounds[t + 1], *args)

        with ThreadPoolExecutor(threads) as pool:
            for f in [pool.submit(work) for _ in range(threads)]:
                f.result()
        checkpoint()
