"""The full TER-DAgger residual with the human demonstration starting at its first insertion step.

The paper's corrective demonstration starts at the approach pose; the simulated human holds there for 0.3 s
(the settle phase) before inserting, and the base policy, re-run on those observations, keeps descending, so
those samples are labelled "up" (``scripts/human_region_labels.py``). This trains the same four-region
residual as the reproduction's TER-DAgger row (N = 20, the cpu profile's 40 x 2048 samples) from the same 50
corrections with the settle hold dropped from X_h, and evaluates it on the same 50 seeds. Resumable: rerun it.

    python scripts/experiment_human_from_insert.py two_pin > results/cpu/diagnostics/two_pin_human_from_insert.json
"""
import json
import sys
from pathlib import Path

from terdagger.experiments.dagger import build_residual_store, residual_tag, train_or_resume
from terdagger.experiments.evaluate import evaluate_policy
from terdagger.experiments.reproduce import FULL, _outcomes

task = sys.argv[1]
T = Path("runs/cpu") / task
tag = residual_tag(FULL, 20, "insert")  # n20_pre-transition-human-post_from-insert
store = build_residual_store(T / "ter" / "corrections.zarr", T / "ter" / f"residual_{tag}.zarr", 20, FULL,
                             human_from="insert")
print(f"{len(store)} episodes, {store.num_steps} samples", file=sys.stderr, flush=True)
residual = train_or_resume("cpu", "residual", [str(store.path)], T / "ter" / tag, threads=1, progress=False)
r = evaluate_policy(task, T / "base" / "last.pt", residual, 50, workers=1).to_json()
print(json.dumps({"task": task, "variant": tag, "rate": r["rate"], "ci95": r["ci95"],
                  "seeds": [r["seeds"][0], r["seeds"][-1]], "outcomes": _outcomes(r)}, indent=1))
