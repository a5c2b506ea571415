"""Replay the HG-DAgger collections' rollouts that ended without a takeover, under the current success criterion.

Run for the session-4 note: python scripts/replay_hg_no_takeover.py
(printed: task, seed, termination, steps, final lateral error [mm]; all 10 were successes 0.02-0.05 mm off).
"""
import json, torch
torch.set_num_threads(1)
from terdagger.experiments.evaluate import make_runner, make_env_for
from terdagger.runtime import run_policy
for task in ("usb", "two_pin"):
    log = [json.loads(l) for l in open(f"runs/cpu/{task}/hg/corrections.rollouts.jsonl")]
    seeds = [r["seed"] for r in log if r.get("alarm_step") is None]
    runner = make_runner(f"runs/cpu/{task}/base/last.pt", None)
    env = make_env_for(task, runner)
    for s in seeds:
        r = run_policy(env, runner, s)
        print(task, s, r.termination, r.steps, round(1e3 * r.info["lateral_error_m"], 3), flush=True)
