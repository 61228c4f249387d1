"""The cloth simulation filter (Zhang et al. 2016) in a child process: ``ground --method csf``.

The ``cloth-simulation-filter`` package holds the GIL for the whole simulation (minutes on a large raster, so a
stop signal would wait for it) and prints its progress to the C stdout (which would corrupt a LAS stream on
stdout). So it runs in a child process of its own (``fgcloud.childcall``), whose stdout goes nowhere, and a
stop signal kills it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: lidR's ``csf()`` defaults but the cloth resolution (the raster's cell, given by the caller)
RIGIDNESS, ITERATIONS, TIME_STEP = 1, 500, 0.65


def _filter(points: np.ndarray, resolution: float, threshold: float) -> np.ndarray:
    """The indices of the ground points (run in the child)."""
    import CSF

    csf = CSF.CSF()
    csf.params.bSloopSmooth = False
    csf.params.cloth_resolution = float(resolution)
    csf.params.rigidness = RIGIDNESS
    csf.params.interations = ITERATIONS  # (sic: the package's spelling)
    csf.params.time_step = TIME_STEP
    csf.params.class_threshold = float(threshold)
    csf.setPointCloud(np.ascontiguousarray(points, dtype=np.float64))
    ground, off = CSF.VecInt(), CSF.VecInt()
    csf.do_filtering(ground, off, False)
    return np.asarray(ground, dtype=np.int64)


def available() -> bool:
    import importlib.util

    return importlib.util.find_spec("CSF") is not None


def csf_ground(points: np.ndarray, resolution: float, threshold: float, workdir=None) -> np.ndarray:
    """The ground points (a bool mask) of ``points`` (n, 3) metres, by CSF with a cloth of ``resolution`` m.

    The child runs this file without the package (``fgcloud.childcall``, with FOLDER RESOLUTION THRESHOLD): points in
    and ground indices out as .npy files in a folder of ``workdir`` (the run's work folder, under ``--tmp-dir``;
    else a work folder of its own), removed after; its progress lines are dropped. One OpenMP thread: the
    package's parallel loops gave a few points more or fewer from run to run (112,805 / 112,808 / 112,826 ground
    points on a 1 km IGN tile).
    """
    from fgcloud.childcall import call_folder, run_script
    from fgcloud.errors import OptionError

    if not available():
        raise OptionError("--method csf needs the cloth-simulation-filter package: pip install 'fgcloud[csf]'")
    with call_folder(workdir, "csf-") as folder:
        np.save(folder / "points.npy", np.ascontiguousarray(points, dtype=np.float64))
        run_script(__file__, folder, repr(float(resolution)), repr(float(threshold)),
                   what="the cloth simulation filter", env={"OMP_NUM_THREADS": "1"})
        ground = np.load(folder / "ground.npy")
    mask = np.zeros(len(points), dtype=bool)
    mask[ground] = True
    return mask


if __name__ == "__main__":
    import sys

    work = Path(sys.argv[1])
    np.save(work / "ground.npy", _filter(np.load(work / "points.npy"), float(sys.argv[2]), float(sys.argv[3])))
