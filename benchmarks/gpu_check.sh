#!/usr/bin/env bash
# The GPU figures of issue #7 in one short call, for a session that is lent a device machine.
#
# Here (this machine, once): fetch the wheels the device image lacks (it has torch, numba, typer, rich,
# joblib, numpy, scipy; nothing can be downloaded there):
#   pip download -q --no-deps --only-binary :all: --python-version 3.12 \
#       --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 \
#       -d .wheels laspy lazrs pyproj plyfile pykdtree fpsample onnx protobuf
#   and export the shipped model here (torch.onnx needs onnxscript, which the image lacks):
#   fgcloud export -o .wheels/fgnet.onnx
# Then one device `run` with carry [".wheels"] and command `bash benchmarks/gpu_check.sh` (timeout ~540 s).
# Results (JSON) go to $OUT. Data: the shipped sample, replicated to 10^6 points (../shared does not travel).
set -euo pipefail
out=${OUT:-benchmarks/results/gpu}
mkdir -p "$out"
python3 -m pip install -q --no-index --find-links .wheels laspy lazrs pyproj plyfile pykdtree fpsample
# onnxruntime-gpu (~250 MB) is over the 64 MiB carry limit: the CUDA provider is timed only where the image has it
python3 -m pip install -q --no-deps --no-index --find-links .wheels onnx protobuf || echo "no onnx wheels in .wheels"
python3 -m pip install -q --no-deps --no-build-isolation -e .
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.csv" || true
python3 -c "import torch; print(torch.__version__, torch.cuda.get_device_name(0))" | tee "$out/torch.txt"
# network alone at the default tile size (5e5), one tile per pass vs batched tiles; then the whole pipeline
timeout 150 fgcloud benchmark --stage network --points 1000000 --repeat 5 --device cuda --json \
    > "$out/network_1e6.json" 2> "$out/network_1e6.err" || true
timeout 200 fgcloud benchmark --points 2000000 --repeat 3 --device cuda --compile off --json \
    > "$out/pipeline_2e6.json" 2> "$out/pipeline_2e6.err" || true
# issue #17: the onnxruntime CUDA execution provider on the same points (target: network <= 0.01 s per 1e5)
if [ -f .wheels/fgnet.onnx ] && python3 -c "import onnxruntime as o, sys; sys.exit('CUDAExecutionProvider' not in o.get_available_providers())"; then
  timeout 120 fgcloud benchmark --stage network --points 1000000 --repeat 5 --device cuda --weights .wheels/fgnet.onnx \
      --json > "$out/network_onnx_1e6.json" 2> "$out/network_onnx_1e6.err" || true
fi
# the CUDA path against the CPU tests' expectations: same labels batched or not, autocast on the GPU
timeout 120 python3 -m pytest -q -x tests/inference -k "segment or batched or autocast" \
    > "$out/pytest_inference.txt" 2>&1 || true
python3 - "$out" <<'EOF'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
for name in ("network_1e6.json", "network_onnx_1e6.json", "pipeline_2e6.json"):
    p = out / name
    if p.exists() and p.stat().st_size:
        d = json.loads(p.read_text())
        print(name, d.get("device_name"), {k: round(v, 4) for k, v in d.get("seconds_per_1e5", {}).items()})
EOF
