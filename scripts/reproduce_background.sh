#!/bin/bash
# The cpu reproduction in the background on one 2-core machine: one `terdagger reproduce` process per task
# (the main part: everything but the Table 5 / 6 residuals), each training on one torch thread, sharing one
# ledger. Resumable: run it again to go on. On a new machine (empty work folder) it first takes the finished
# stages from the ledger copy committed beside the report (--resume-from), so only what is left is done.
#
#   scripts/reproduce_background.sh                      # usb and two_pin, every method
#   METHODS="ACT,HG-DAgger (aggregated)" scripts/reproduce_background.sh   # only these methods (comma-separated)
#   PART=ablations TASKS=two_pin scripts/reproduce_background.sh   # the Table 5 / 6 residuals
#
# Logs: $WORK/<task>.log. The per-task reports go to $WORK/results_<task>; the combined one:
#   terdagger reproduce --tasks usb two_pin --profile cpu --work $WORK --results results --report-only
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${WORK:-runs}
PROFILE=${PROFILE:-cpu}
TASKS=${TASKS:-usb two_pin}
PART=${PART:-main}
LEDGER=${LEDGER:-results/$PROFILE/ledger}  # the committed copy to go on from
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
mkdir -p "$WORK"
for task in $TASKS; do
  args=(reproduce --tasks "$task" --ablation-tasks two_pin --profile "$PROFILE" --work "$WORK"
        --results "$WORK/results_$task" --part "$PART")
  if [ -n "${METHODS:-}" ]; then IFS=',' read -ra methods <<< "$METHODS"; args+=(--methods "${methods[@]}"); fi
  if [ -f "$LEDGER/stages.json" ]; then args+=(--resume-from "$LEDGER"); fi
  setsid nohup .venv/bin/terdagger "${args[@]}" >> "$WORK/$task.log" 2>&1 < /dev/null &
  echo "$task: pid $! (log $WORK/$task.log)"
done
