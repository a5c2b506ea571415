#!/bin/bash
# One report for the tasks of a reproduction run as one process per task (scripts/reproduce_background.sh):
# gathers each task's detection tables and videos from $WORK/results_<task>, writes the combined report with
# --report-only, and copies it with the ledger (both tasks) into $OUT.
#   WORK=runs/cpu_libccd OUT=results/cpu/libccd scripts/combine_reports.sh
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${WORK:-runs}; PROFILE=${PROFILE:-cpu}; TASKS=${TASKS:-usb two_pin}; OUT=${OUT:-results/$PROFILE}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
ALL=$WORK/results_all/$PROFILE
rm -rf "$WORK/results_all"; mkdir -p "$ALL/detection" "$ALL/videos" "$OUT"
for task in $TASKS; do
  cp "$WORK/results_$task/$PROFILE"/detection/* "$ALL/detection/" 2>/dev/null || true
  cp "$WORK/results_$task/$PROFILE"/videos/* "$ALL/videos/" 2>/dev/null || true
done
# diagnostics kept beside the report ($OUT/diagnostics/README.md): the report links them
if [ -f "$OUT/diagnostics/README.md" ]; then cp -r "$OUT/diagnostics" "$ALL/"; fi
.venv/bin/terdagger reproduce --tasks $TASKS --ablation-tasks two_pin --profile "$PROFILE" --work "$WORK" \
  --results "$WORK/results_all" --report-only > /dev/null
cp -r "$ALL"/report.md "$ALL"/summary.json "$ALL"/table1.png "$ALL"/detection "$ALL"/videos "$OUT"/
for fig in rounds.png by_socket_y.png; do if [ -f "$ALL/$fig" ]; then cp "$ALL/$fig" "$OUT/"; fi; done
.venv/bin/python -c "
import sys
from terdagger.experiments.ledger import Ledger
Ledger(sys.argv[1]).save_copy(sys.argv[2], sys.argv[3].split())" "$WORK/$PROFILE/stages.json" "$OUT/ledger" "$TASKS"
echo "report: $OUT/report.md"
