"""fpsample's bucket KD-line farthest point sampling, in this process or in a child that a stop signal kills.

fpsample holds the GIL for the whole call: seconds on a 500,000-point tile (4.0 s for 50,000 of 500,000
uniform points), and roughly n x m on heavy-tailed clouds (17 s for 99,000 of 100,000 log-normal points).
A stop signal would wait for it, so a long call runs in a child process (``fgcloud.childcall``) with the
points in and the indices out as .npy files; the child makes the very same call on the same float32
array, so the sample is the same. A short call stays here: a child costs about 0.25 s to start (Python,
numpy and fpsample imported), more than the whole call below ``IN_PROCESS_WORK``.

This file is the child's script too, so it imports no fgcloud module at its top.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

#: n x m at or below which the call runs in this process: at most 0.4 s measured (10,000 log-normal points,
#: m = 9,900, the slowest shape tried; 0.01 s for a 10,000-point ALS tile), so a signal waits no longer
IN_PROCESS_WORK = 10**8


def bucket_fps(pts: np.ndarray, m: int, height: int, start: int) -> np.ndarray:
    """Indices (sorted, int64) of ``m`` of ``pts`` ((n, 3) float32, C order) by fpsample, from ``start``."""
    import fpsample

    idx = fpsample.bucket_fps_kdline_sampling(pts, m, h=height, start_idx=start)
    return np.sort(np.asarray(idx, dtype=np.int64))


def killable_bucket_fps(pts: np.ndarray, m: int, height: int, start: int, workdir: str | os.PathLike[str]) -> np.ndarray:
    """``bucket_fps``, in a child process for a long call (n x m above ``IN_PROCESS_WORK``), its arrays in a
    folder of ``workdir`` (the run's work folder)."""
    if len(pts) * m <= IN_PROCESS_WORK:
        return bucket_fps(pts, m, height, start)
    from fgcloud.childcall import call_folder, run_script

    with call_folder(workdir, "fps-") as folder:
        np.save(folder / "points.npy", pts)
        run_script(__file__, folder, str(m), str(height), str(start), what="farthest point sampling (fpsample)")
        return np.load(folder / "indices.npy")


if __name__ == "__main__":
    import sys

    work = Path(sys.argv[1])
    m, height, start = map(int, sys.argv[2:5])
    np.save(work / "indices.npy", bucket_fps(np.load(work / "points.npy"), m, height, start))
