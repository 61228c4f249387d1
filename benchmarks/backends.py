"""Network backends side by side, on the same replicated file in one run: torch eager (FG-Conv fused by
``nn.fused``), the torch layer unfused, torch.compile,
onnxruntime (CPU execution provider; the export time is measured apart).

    python benchmarks/backends.py --points 1000000 --repeat 3 > backends.json   # docs/export.md: results/backends_1e6_session9.json

Each backend runs in its own process (``--one NAME``): ``fgcloud.bench.pipeline.run`` with the stages
prepare, network and total (``fgcloud benchmark``'s figures: seconds per 10^5 points, medians of
--repeat), plus the process's peak RSS. The one-off costs are reported apart: ``warmup_s`` (the first
tile: torch.compile's compile when on) and ``export_s`` (``fgcloud export``, for onnx).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BCTS = REPO.parent / "shared" / "data" / "bench" / "bcts"
BACKENDS = {"torch-eager": {"backend": "torch", "compile": "off"},
            "torch-layer": {"backend": "torch", "compile": "off", "fused": False},
            "torch-compile": {"backend": "torch", "compile": "on"},
            "onnxruntime": {"backend": "onnx", "compile": "off"}}


def one(name: str, src: str, weights: str | None, repeat: int, tile_points: int) -> dict:
    from fgcloud.bench import pipeline

    opts = BACKENDS[name]
    if not opts.get("fused", True):  # the FG-Conv as torch operations (before nn.fused)
        from fgcloud.nn.layers import FGConv

        FGConv.fused = False
    out = pipeline.run([Path(src)], None, ("prepare", "network", "total"), weights=weights, device="cpu",
                       tile_points=tile_points, repeat=repeat, compile=opts["compile"], backend=opts["backend"])
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tile-points", type=int, default=500_000)
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--input", help=argparse.SUPPRESS)
    ap.add_argument("--weights", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.input, args.weights, args.repeat, args.tile_points)))
        return
    from fgcloud.bench.replicate import replicate

    with tempfile.TemporaryDirectory(prefix="fgcloud-backends-") as tmp:
        src = Path(tmp) / "input.laz"
        replicate(sorted(BCTS.glob("*.laz")), src, args.points)
        onnx = Path(tmp) / "fgnet.onnx"
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "fgcloud", "export", "-q", "-o", str(onnx)], check=True)
        export_s = time.perf_counter() - t
        rows = {}
        for name in args.backends.split(","):
            cmd = [sys.executable, __file__, "--one", name, "--input", str(src), "--repeat", str(args.repeat),
                   "--tile-points", str(args.tile_points)]
            if BACKENDS[name]["backend"] == "onnx":
                cmd += ["--weights", str(onnx)]
            res = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
            if BACKENDS[name]["backend"] == "onnx":
                res["export_s"] = export_s
            rows[name] = res
            per = res["seconds_per_1e5"]
            print(f"{name:14s} prepare {per['prepare']:.3f}  network {per['network']:.3f}  total {per['total']:.3f} "
                  f"s/1e5; warm-up {res.get('warmup_s', 0):.1f} s; peak RSS {res['peak_rss_mb']:.0f} MB",
                  file=sys.stderr)
    print(json.dumps({"points": args.points, "tile_points": args.tile_points, "repeat": args.repeat,
                      "backends": rows}, indent=1))


if __name__ == "__main__":
    main()
