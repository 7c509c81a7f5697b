#!/usr/bin/env bash
# The speed benchmarks of issue 12 on an accelerator, as one script (the device tool's run).
# Usage: bash benchmarks/gpu.sh [OUT_DIR]   (default: $OUT, else benchmarks/gpu-out)
# Installs the package with the CUDA jaxlib if jax sees no GPU, then writes one JSON file per
# benchmark into OUT_DIR, each with its machine facts (the device named by jax).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-benchmarks/gpu-out}}"
mkdir -p "$out"
if ! python -c "import jax, sys; sys.exit(0 if jax.default_backend() == 'gpu' else 1)" 2>/dev/null; then
  pip install -q -e . 'jax[cuda12]'
fi
python -c "import jax; print(jax.devices())" | tee "$out/devices.txt"
python benchmarks/conv_speed.py --preset paper --batch 1024 --json > "$out/conv_speed_paper.json"
python benchmarks/train_throughput.py --presets tiny,paper --agents 8 64 256 --repeats 3 --json > "$out/train_throughput.json"
python benchmarks/inference.py --agents 32 64 128 256 512 --json > "$out/inference.json"
echo "wrote $out"
