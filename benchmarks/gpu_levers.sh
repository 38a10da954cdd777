#!/usr/bin/env bash
# MJX-JAX throughput levers on one GPU, in one device call. Each RUN is BATCH[:SETTINGS[:e2e]]:
# a batch size, TrialConfig overrides (foothold bench --set syntax) and, with ':e2e', run_trials
# and the whole sweep path at the same batch as well (status counts: did any world fall?).
# Without RUNs: batch 16,384 and 32,768 with the current defaults (joint limits off, two
# contacts per foot, the triangle "surface" collider), 4,096 with them, and the settings before
# commit 6f2227d at 16,384 as the same-card baseline. Each lever is physics-checked against
# MuJoCo C on the CPU (docs/design/physics.md §6). Records (foothold bench): OUT_DIR/<device-kind>.json.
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
  [ "$mode" = e2e ] && extra=() || extra=(--physics-only)
  "${PYTHON:-python3}" -m foothold bench --stage trials_mjx --batch "$batch" "${extra[@]}" \
    ${set:+--set "$set"} --out-dir "$out"
done
