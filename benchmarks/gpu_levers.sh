#!/usr/bin/env bash
# MJX-JAX throughput levers on one GPU, in one device call (about 8 minutes on an H100):
# batch 16,384, physics only: defaults; joint limits off, two contacts per foot and the triangle
# ("surface") sphere-hfield collider together; the first two together, with and without a 1e-6
# solver tolerance; then each of the three alone. Each lever is physics-checked
# against MuJoCo C on the CPU (docs/design/physics.md §5-6). Results: OUT_DIR/levers_b16384_*.json.
#   usage: [PYTHON=python] bash benchmarks/gpu_levers.sh OUT_DIR [BATCH]
set -uo pipefail
out=${1:?output folder}
batch=${2:-16384}
cd "$(dirname "$0")/.."
export PYTHONPATH="${PYTHONPATH:+$PYTHONPATH:}src" PYTHONUNBUFFERED=1
for set in "" "joint_limits=0,mjx_contacts=2,mjx_collider=surface" "joint_limits=0,mjx_contacts=2" \
           "joint_limits=0,mjx_contacts=2,tolerance=1e-6" "joint_limits=0" "mjx_contacts=2" \
           "mjx_collider=surface"; do
  tag=${set:-defaults}; tag=${tag//=/}; tag=${tag//,/_}; tag=${tag//-/m}
  "${PYTHON:-python3}" benchmarks/bench_trials.py --backend mjx --batch "$batch" --physics-only \
    ${set:+--set "$set"} --out-dir "$out" --name "levers_b${batch}_${tag}"
done
