#!/bin/bash
# Film again the videos of some methods whose video files are gone (e.g. a lost work folder): drop their
# `TASK/videos/METHOD` stages from the work ledger and run `reproduce --methods ...` again. The policies they
# need are made again on the way, each checked against its recorded fingerprint (docs/dagger.md, "On a new
# machine"), so the videos show the evaluated policies on the same seeds.
#   scripts/refilm_videos.sh TASK WORK RESULTS METHOD...
#   scripts/refilm_videos.sh two_pin runs/cpu_libccd runs/cpu_libccd/results_two_pin Finetune HG-DAgger Retrain
set -euo pipefail
cd "$(dirname "$0")/.."
task=$1; work=$2; results=$3; shift 3
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
.venv/bin/python - "$task" "$work" "$@" <<'PY'
import sys
from pathlib import Path
from terdagger.experiments.ledger import Ledger
task, work, methods = sys.argv[1], sys.argv[2], sys.argv[3:]
Ledger(Path(work) / "cpu" / "stages.json").drop([f"{task}/videos/{m}" for m in methods])
PY
.venv/bin/terdagger reproduce --tasks "$task" --ablation-tasks --profile cpu --work "$work" --results "$results" \
  --part main --methods "$@"
