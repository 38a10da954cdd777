#!/usr/bin/env bash
# MJX-JAX throughput levers on one GPU, in one device call. Each RUN is BATCH[:SETTINGS[:e2e]]:
# a batch size, TrialConfig overrides (bench_trials.py --set syntax) and, with ':e2e', an
# end-to-end run_trials pass as well (status counts: did any world fall?). Without RUNs: batch
# 16,384, physics only, defaults, then joint limits off + two contacts per foot + the triangle
# ("surface") collider, the first two alone together, and each of the three alone. A physics-only
# run at 16,384 took about a minute on an H100 (compile 13 s, then two passes of 22 s:
# results/trials_mjx_gpu-NVIDIA-H100-80GB-HBM3_b16384.json); ':e2e' adds a third pass. Each
# lever is physics-checked against MuJoCo C on the CPU (docs/design/physics.md §6).
# Results: OUT_DIR/levers_b<BATCH>_<settings>[_e2e].json.
#   usage: [PYTHON=python] bash benchmarks/gpu_levers.sh OUT_DIR [RUN ...]
set -uo pipefail
out=${1:?output folder}
shift
runs=("$@")
if [ ${#runs[@]} -eq 0 ]; then
  runs=(16384 16384:joint_limits=0,mjx_contacts=2,mjx_collider=surface 16384:joint_limits=0,mjx_contacts=2
        16384:joint_limits=0 16384:mjx_contacts=2 16384:mjx_collider=surface)
fi
cd "$(dirname "$0")/.."
export PYTHONPATH="${PYTHONPATH:+$PYTHONPATH:}src" PYTHONUNBUFFERED=1
for run in "${runs[@]}"; do
  IFS=: read -r batch set mode <<<"$run"
  tag=${set:-defaults}; tag=${tag//=/}; tag=${tag//,/_}; tag=${tag//-/m}
  [ "$mode" = e2e ] && extra=() || extra=(--physics-only)
  "${PYTHON:-python3}" benchmarks/bench_trials.py --backend mjx --batch "$batch" "${extra[@]}" \
    ${set:+--set "$set"} --out-dir "$out" --name "levers_b${batch}_${tag}${mode:+_$mode}"
done
