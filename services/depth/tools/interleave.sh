#!/usr/bin/env bash
# prop3d SGM (examples/sgm_time, full post-processing) and OpenCV StereoSGBM 3WAY, both on 2 threads,
# alternating in ROUNDS rounds of 15 frames each, so that both see the same machine load. Prints
# "round prop3d_p50_ms opencv_p50_ms ratio".
#   cargo build --release -p prop3d-depth --example sgm_time
#   python3 -m venv /tmp/cvenv && /tmp/cvenv/bin/pip install opencv-python-headless numpy
#   services/depth/tools/interleave.sh [ROUNDS] [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/../../.."
rounds=${1:-6}
py=${2:-/tmp/cvenv/bin/python}
sgm=${SGM:-target/release/examples/sgm_time}
for i in $(seq 1 "$rounds"); do
  a=$("$sgm" 15 | grep -o "p50 [0-9.]*" | cut -d' ' -f2)
  b=$("$py" services/depth/tools/opencv_sgbm.py --iters 15 --speed-only --threads 2 | grep -o "p50 [0-9.]*" | cut -d' ' -f2)
  echo "$i $a $b $(python3 -c "print(round($a / $b, 3))")"
done
