"""Where each trial of a two_pin policy ended: the plug tip in the socket frame [mm], one JSON line per seed.

Run for the session-4 note (two_pin Base, seeds 100000-100049, before the success criterion gained its
lateral condition: seed 100008 then still reads "success"):

    python scripts/diagnose_final_offsets.py runs/cpu/two_pin/base/last.pt none 50 \
        > results/cpu/diagnostics/two_pin_base_final_offsets.jsonl

Evaluations now record the same offsets (``final_offset_mm``).
"""
import json, sys
import numpy as np, torch
torch.set_num_threads(1)
from terdagger.experiments.evaluate import make_runner, make_env_for
from terdagger.runtime import run_policy

policy, residual = sys.argv[1], (sys.argv[2] if sys.argv[2] != "none" else None)
seeds = range(100000, 100000 + int(sys.argv[3]))
runner = make_runner(policy, residual)
env = make_env_for("two_pin", runner)
out = []
def yaw_of(env):
    d = env.robot.data
    R_ws = d.xmat[env._socket_body].reshape(3, 3); R_wt = d.site_xmat[env._tip_site].reshape(3, 3)
    R = R_ws.T @ R_wt
    return float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
for s in seeds:
    env.reset(seed=s)
    r = run_policy(env, runner, s)
    d = env.robot.data
    R_ws = d.xmat[env._socket_body].reshape(3, 3)
    rel = R_ws.T @ (d.site_xpos[env._tip_site] - env.socket_pose[:3])
    row = dict(seed=s, term=r.termination, steps=r.steps, socket_y_mm=1e3 * env.socket_pose[1],
               rel_mm=[round(1e3 * v, 2) for v in rel], yaw_deg=round(yaw_of(env), 2))
    print(json.dumps(row), flush=True)
