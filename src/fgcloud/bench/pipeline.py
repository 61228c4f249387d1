"""``fgcloud benchmark`` (default stage ``all``): seconds per 10^5 points for each stage of the
segmentation pipeline, on real data, plus a peer where one is installed.

What each figure includes (N = points of the benchmark input):
* ``read``: decoding the input once (LAZ through lazrs), all chunks.
* ``filter``: fgcloud's filter computation (Algorithm 1: neighbour search, statistics, fit,
  decision) on the whole input in memory; ``filter_open3d`` the Open3D pair on the same points.
* ``prepare``: CPU preparation of every tile (features, the IDS chain, neighbour / pooling /
  up-sampling indices) at the given tile size, including the halo points; after one untimed preparation of a
  small block (``prepare_warmup_s``: loading the compiled kernels, once per process).
* ``network``: the network's forward pass over every prepared tile (inference mode, autocast on
  CUDA), including the copy to the device and the softmax; excludes ``prepare``.
* ``write``: encoding N points to LAZ with a new classification.
* ``total``: the real command end to end, as a user runs it: ``fgcloud run IN -o OUT filter segment``
  (``segment`` alone when the stages asked for leave out ``filter``) with its defaults, in a fresh
  interpreter: start and imports, model loading, reading, the filter's rasters and tests, tiling, the
  ground the model needs, CPU preparation overlapped with the network, the vegetation split, the collapse
  guard, writing. ``command`` breaks it down by the command's own report (``stages_s``; ``prepare`` and
  ``network`` are parts of ``segment``, listed in ``within_segment``); ``other_s`` is the rest
  (interpreter start, imports, option parsing, the checks of the input and output). ``total_check`` compares ``total`` with the sum of the parts timed apart above.

Unit: seconds per 10^5 points for every stage here (the paper's segmentation unit); ``--stage filter`` and
``--stage sample`` report seconds per 10^6 points (its filter unit). The JSON says which in ``unit``. A peer
that cannot run is reported in ``peer`` as absent, with the reason.

The paper's two figures differ by 4.6x because they time different things: 0.05 s per 10^5
points for a whole segmentation vs 18.6 Hz on 5x10^5-point scans (0.011 s per 10^5), a network
forward on points already in GPU memory. ``network`` here is the latter's counterpart.
"""

from __future__ import annotations

import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from fgcloud.bench.common import load_xyz, peak_rss_mb, peer_status
from fgcloud.io import open_cloud

STAGES = ("read", "filter", "prepare", "network", "write", "total")


TOTAL_PARTS = ("read", "prepare", "network", "write")


def total_check(seconds: dict[str, float]) -> dict:
    """How ``total`` compares with the sum of the stages it includes that were timed apart.

    ``total`` can be below that sum: the segment command prepares tiles in worker threads while the network
    runs (the overlap), and reads the input once for tiling where ``read`` decodes it again.
    """
    parts = [k for k in TOTAL_PARTS if k in seconds]
    summed = sum(seconds[k] for k in parts)
    total = seconds["total"]
    if total >= summed:
        note = (f"total includes {', '.join(parts)}, and the model load, filter, tiling and ground "
                f"(+{total - summed:.3f} s beyond their sum)")
    else:
        note = (f"total is {summed - total:.3f} s below the sum of {', '.join(parts)}: preparation runs in worker "
                "threads while the network computes, so the two overlap")
    return {"parts": parts, "sum_s": summed, "total_s": total, "note": note}


def _device_name(device: str) -> str:
    import torch

    if device == "cuda":
        return torch.cuda.get_device_name(0)
    return platform.processor() or platform.machine()


#: stage timings of the command that are parts of its ``segment`` timing (the network overlaps preparation)
WITHIN_SEGMENT = ("prepare", "network")


def time_command(src: Path, folder: Path, stage_args: list[str], tile_points: int) -> dict:
    """One run of the real command, ``fgcloud run SRC -o OUT --tile-points N STAGE_ARGS...``, in a fresh
    interpreter as a user runs it: its wall time and its report's stage timings; ``other_s`` is the rest
    (interpreter start, imports, option parsing, the input and output checks)."""
    import json
    import subprocess
    import sys

    report = folder / "command.json"
    argv = [sys.executable, "-m", "fgcloud", "run", str(src), "-o", str(folder / "command.laz"), "--force", "-q",
            "--report", str(report), "--tile-points", str(tile_points), *stage_args]
    t = time.perf_counter()
    done = subprocess.run(argv, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if done.returncode != 0:
        from fgcloud.errors import FgcloudError

        lines = done.stderr.strip().splitlines()
        raise FgcloudError(f"benchmark total: fgcloud run {' '.join(stage_args)} failed: {lines[-1] if lines else '?'}")
    timings = json.loads(report.read_text())["timings_s"]
    stages = {k: v for k, v in timings.items() if k != "total"}
    top = sum(v for k, v in stages.items() if k not in WITHIN_SEGMENT)
    return {"stages_s": stages, "within_segment": [k for k in WITHIN_SEGMENT if k in stages], "total_s": wall,
            "other_s": wall - top}


def run(inputs: list[Path], points: int | None, stages: tuple[str, ...] = STAGES, *, weights: str | None = None,
        device: str = "auto", threads: int = 0, tile_points: int = 500_000, peer: bool = True,
        repeat: int = 1, compile: str = "auto", backend: str = "auto",
        command: list[str] | None = None) -> dict:
    """``command``: the stage arguments of the real command ``total`` times (``fgcloud run``'s, e.g.
    ``["filter", "segment", "--device", "cpu"]``; see the module docstring); without it, ``total`` is
    ``fgcloud segment``'s run in this process with the model already loaded."""
    import torch

    from fgcloud.bench.replicate import replicate
    from fgcloud.inference.predict import compile_first_levels
    from fgcloud.inference.segment import SegmentRun, load_predictor, run_segment, wants_compile

    with tempfile.TemporaryDirectory(prefix="fgcloud-bench-") as tmp:
        src = Path(tmp) / "input.laz"
        if points:
            replicate(inputs, src, points)
        elif len(inputs) == 1:
            src = Path(inputs[0])
        else:
            replicate(inputs, src, sum(open_cloud(p).point_count for p in inputs))
        cloud = open_cloud(src)
        n = cloud.point_count
        run_cfg = SegmentRun(weights=weights, device=device, threads=threads, tile_points=tile_points, force=True,
                             compile=compile, backend=backend)
        predictor, wpath, dev, _ = load_predictor(run_cfg)
        out: dict = {"points": n, "device": dev, "device_name": _device_name(dev), "backend": predictor.backend,
                     "threads": torch.get_num_threads(),
                     "tile_points": tile_points, "weights": wpath, "input": [str(p) for p in inputs],
                     "replicated": bool(points), "seconds": {}, "runs": {}}

        def timed(name, fn):
            times = []
            for _ in range(max(repeat, 1)):
                t = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t)
            out["runs"][name] = times
            out["seconds"][name] = float(np.median(times))

        if "read" in stages:
            timed("read", lambda: sum(len(c) for c in cloud.chunks()))
        if "filter" in stages:
            from fgcloud.bench.filter import _density, open3d_filter
            from fgcloud.filtering import FilterConfig, auto_radius, filter_array

            xyz = load_xyz([src])
            cfg = FilterConfig(radius=auto_radius(_density(xyz)))
            timed("filter", lambda: filter_array(xyz, cfg))
            out["peer"] = peer_status(peer)
            if out["peer"]["status"] == "timed":
                timed("filter_open3d", lambda: open3d_filter(xyz, cfg.radius))
        if "prepare" in stages or "network" in stages:
            from fgcloud.tiling.tiled import TiledCloud, workdir_for

            tiled = TiledCloud.build([cloud], workdir_for(tmp), tile_points=tile_points, halo=10.0)
            predictor.attach(tiled)
            blocks = [np.concatenate(t.load()) for t in tiled.tiles]
            cores = [t.n_core for t in tiled.tiles]
            prepared = []

            def prep():
                prepared.clear()
                for b, c in zip(blocks, cores, strict=True):
                    prepared.append(predictor.prepare_tile(b[:c], b[c:]))

            # a first, untimed preparation of a small block loads the compiled kernels (numba's cache: ~1.4 s
            # once per process), as the network's warm-up below does for the network
            t = time.perf_counter()
            small = blocks[0][: min(cores[0], 20_000)]
            predictor.prepare_tile(small, small[:0])
            out["prepare_warmup_s"] = time.perf_counter() - t
            timed("prepare", prep)
            if "network" in stages:
                out["compiled"] = wants_compile(run_cfg, dev, n, predictor.backend, predictor.model)
                t = time.perf_counter()
                if out["compiled"]:
                    compile_first_levels(predictor.model)
                predictor.run(*prepared[0])  # warm-up (allocator, kernels; the compile when on)
                out["warmup_s"] = time.perf_counter() - t
                if dev == "cuda":
                    torch.cuda.synchronize()

                def net():
                    for p, c in prepared:
                        predictor.run(p, c)
                    if dev == "cuda":
                        torch.cuda.synchronize()

                timed("network", net)
        if "write" in stages:
            from fgcloud.io import output_header, write_cloud

            chunks = list(cloud.chunks())

            def write():
                with write_cloud(Path(tmp) / "w.laz", output_header(cloud), "laz", force=True) as sink:  # each repeat
                    for c in chunks:
                        sink.write_points(c)

            timed("write", write)
        if "total" in stages and command:
            runs = [time_command(src, Path(tmp), command, tile_points) for _ in range(max(repeat, 1))]
            median = sorted(runs, key=lambda r: r["total_s"])[(len(runs) - 1) // 2]
            out["command"] = {"command": f"fgcloud run IN -o OUT {' '.join(command)}", **median}
            out["runs"]["total"] = [r["total_s"] for r in runs]
            out["seconds"]["total"] = median["total_s"]
        elif "total" in stages:
            def total():
                run_segment([cloud], str(Path(tmp) / "seg.laz"), run_cfg, predictor=predictor)

            timed("total", total)
        out["unit"] = "s per 1e5 points"
        out["seconds_per_1e5"] = {k: v / n * 1e5 for k, v in out["seconds"].items()}
        if "total" in out["seconds"]:
            out["total_check"] = total_check(out["seconds"])
        if "filter_open3d" in out["seconds"]:
            out["filter_speedup_vs_open3d"] = out["seconds"]["filter_open3d"] / out["seconds"]["filter"]
        out["points_per_s"] = {k: n / v for k, v in out["seconds"].items() if v > 0}
        out["peak_rss_mb"] = peak_rss_mb()
        return out
