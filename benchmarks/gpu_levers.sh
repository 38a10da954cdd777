#!/usr/bin/env bash
# MJX-JAX throughput levers on one GPU, in one device call. Each RUN is BATCH[:SETTINGS[:e2e]]:
# a batch size, TrialConfig overrides (bench_trials.py --set syntax) and, with ':e2e', an
# end-to-end run_trials pass as well (status counts: did any world fall?). Without RUNs: batch
# 16,384 and 32,768 with the current defaults (joint limits off, two contacts per foot, the
# triangle "surface" collider), 4,096 with them, and the settings before commit 6f2227d at 16,384
# as the same-card baseline. A physics-only run of the current defaults at 16,384 took 61 s on
# an H200, wheel install included (compile 18.9 s, first call 30.2 s with it, then 11.2 s:
# results/trials_mjx_gpu-NVIDIA-H200_b16384_defaults_surface2.json); ':e2e' adds a run_trials
# pass with its own compile. Each lever is physics-checked against MuJoCo C on the CPU
# (docs/design/physics.md §6).
# Results: OUT_DIR/levers_b<BATCH>_<settings>[_e2e].json.
#   usage: [PYTHON=python] bash benchmarks/gpu_levers.sh OUT_DIR [RUN ...]
set -uo pipefail
out=${1:?output folder}
shift
runs=("$@")
if [ ${#runs[@]} -eq 0 ]; then
  runs=(16384 32768 4096 16384:joint_limits=1,mjx_contacts=4,mjx_collider=prisms)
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
