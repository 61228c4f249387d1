"""Sampling benchmark: the paper's "computational cost and memory of sampling methods" figure.

For each size (10^2 ... 10^7 real points, replicated BCTS tiles) and method, the points are
down-sampled 5 times by a factor of 4, as the network's encoder does. Each (method, size) runs
in a fresh subprocess so that its peak memory (ru_maxrss above the loaded points) is its own.

Methods (what each figure includes):
* ``random``: uniform keys from the point index hash, top-k (fgcloud's ``random``).
* ``ids_reuse``: IDS with the density already computed by the filter's query (level 0 counts,
  carried down with the kept points): Gumbel keys + top-k only.
* ``ids``: IDS with its own capped radius query at every level (radius doubling per level).
* ``voxel``: fgcloud's voxel (nearest centre), voxel side doubling per level.
* ``fps``: fpsample bucket KD-line FPS (<= 10^6 points).
* ``open3d_voxel``, ``open3d_fps``: Open3D's ``voxel_down_sample`` and
  ``farthest_point_down_sample`` (FPS <= 10^5 points: it is O(N*M)).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time

import numpy as np

from fgcloud.bench.common import default_inputs, load_xyz, peer_status, replicate_xyz
from fgcloud.spatial.sampling import fps_indices, ids_keys, local_density, random_keys, select_top, voxel_winners

ROUNDS, FACTOR = 5, 4
METHODS = ("random", "ids_reuse", "ids", "voxel", "fps", "open3d_voxel", "open3d_fps")
LIMITS = {"fps": 10**6, "open3d_fps": 10**5}


def _rounds(xyz: np.ndarray, method: str, spacing: float) -> list[int]:
    sizes = [len(xyz)]
    pts = xyz
    density = None
    if method == "ids_reuse":  # the filter's counts, computed outside the timed region by the caller
        density = _DENSITY
    for level in range(ROUNDS):
        m = max(1, len(pts) // FACTOR)
        idx = np.arange(len(pts))
        if method == "random":
            keep = select_top(random_keys(idx, level), m)
        elif method == "ids_reuse":
            keep = select_top(ids_keys(idx, density, level), m)
            density = density[keep]
        elif method == "ids":
            r = 2 * spacing * 2**level
            d = local_density(pts, np.empty((0, 3)), r, 16)
            keep = select_top(ids_keys(idx, d, level), m)
        elif method == "voxel":
            keep = voxel_winners(pts, idx, 2 * spacing * 2**level, "nearest")
        elif method == "fps":
            keep = fps_indices(pts, m)
        elif method == "open3d_voxel":
            import open3d as o3d

            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            pts = np.asarray(pcd.voxel_down_sample(2 * spacing * 2**level).points)
            sizes.append(len(pts))
            continue
        else:
            import open3d as o3d

            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            pts = np.asarray(pcd.farthest_point_down_sample(m).points)
            sizes.append(len(pts))
            continue
        pts = pts[keep]
        sizes.append(len(pts))
    return sizes


_DENSITY: np.ndarray = np.empty(0)


def one(method: str, n: int) -> dict:
    """Run one (method, size) in this process and report time and peak memory above the data."""
    global _DENSITY
    base = load_xyz(default_inputs())
    xyz = replicate_xyz(base, n)
    spacing = 1 / np.sqrt(len(base) / max(len(np.unique(np.floor(base[:, :2]), axis=0)), 1))
    if method == "ids_reuse":
        _DENSITY = local_density(xyz, np.empty((0, 3)), 2 * spacing, 16)
    if method.startswith("open3d"):
        import open3d  # noqa: F401  (import cost outside the timed region)
    import fpsample  # noqa: F401
    before = _rss_mb()
    _reset_peak()
    t = time.perf_counter()
    sizes = _rounds(xyz, method, spacing)
    seconds = time.perf_counter() - t
    peak = _peak_mb()
    return {"method": method, "points": n, "seconds": seconds, "peak_mb_above_data": max(peak - before, 0.0),
            "sizes": sizes}


def _reset_peak() -> None:
    """Reset the kernel's peak-RSS mark (VmHWM) so the peak below is this method's alone."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _peak_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def run(inputs, sizes: list[int], repeat: int = 1, peer: bool = True) -> dict:
    rows = []
    status = peer_status(peer)
    methods = [m for m in METHODS if status["status"] == "timed" or not m.startswith("open3d")]
    for n in sizes:
        for method in methods:
            if n > LIMITS.get(method, 10**12):
                continue
            runs = []
            for _ in range(max(repeat, 1)):
                out = subprocess.run([sys.executable, "-m", "fgcloud.bench.sample", method, str(n)],
                                     capture_output=True, text=True, check=True)
                runs.append(json.loads(out.stdout))
            best = sorted(runs, key=lambda r: r["seconds"])[len(runs) // 2]
            best["s_per_1e6"] = best["seconds"] / n * 1e6
            rows.append(best)
    result = {"stage": "sample", "unit": "s per 1e6 points", "rounds": ROUNDS, "factor": FACTOR,
              "inputs": [str(p) for p in inputs], "peer": status, "rows": rows}
    return result


def plot_png(result: dict) -> bytes:
    """Time and memory against the point count, log-log, as a PNG (the command commits it like any output)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for method in dict.fromkeys(r["method"] for r in result["rows"]):
        rs = [r for r in result["rows"] if r["method"] == method]
        a.loglog([r["points"] for r in rs], [max(r["seconds"], 1e-5) for r in rs], "o-", label=method)
        b.loglog([r["points"] for r in rs], [max(r["peak_mb_above_data"], 0.01) for r in rs], "o-", label=method)
    a.set(xlabel="points", ylabel="seconds (5 rounds of /4)", title="time")
    b.set(xlabel="points", ylabel="peak MiB above the input", title="memory")
    a.legend(fontsize=8)
    a.grid(True, which="both", alpha=0.3)
    b.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=110)
    plt.close(fig)
    return png.getvalue()


if __name__ == "__main__":
    print(json.dumps(one(sys.argv[1], int(sys.argv[2]))))
