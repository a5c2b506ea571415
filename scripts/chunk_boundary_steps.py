"""How the target moves just before the plug reaches the socket, and how far off in x the plug arrives.

    python scripts/chunk_boundary_steps.py TASK BASE.pt RESIDUAL.pt[,RESIDUAL2.pt ...] --seeds 100000 50 \
        > chunk_steps.jsonl

Runs base + residual from each seed (as ``terdagger eval`` does) and finds the first step at which the TCP is less
than ``--contact-mm`` above its aligned pose at the socket top (privileged, ``env.target_tcp_pose``). Over the
``--window`` steps before it, it reports the largest downward step of the executed target along z [mm] and whether
it came at one of the base policy's chunk boundaries (every ``n_exec`` steps the base re-plans; the new chunk
need not start where the old one was heading), the TCP's x and y offset from the socket axis on arrival [mm]
(socket frame), and the largest |x| over the window. The J^T impedance law shapes no inertia, so a vertical
target step pushes the TCP sideways in x (``scripts/impedance_coupling.py``); a plug more than the capture range
(``TaskSpec.capture_range_m``) off when it arrives jams. One JSON line per seed, then a summary line.
"""
import argparse
import json

import numpy as np
import torch

from terdagger.experiments.evaluate import make_env_for, make_runner
from terdagger.runtime import run_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task")
    ap.add_argument("policy")
    ap.add_argument("residual", help="residual checkpoint(s), comma-separated (their mean), or 'none'")
    ap.add_argument("--seeds", type=int, nargs=2, default=(100000, 50), metavar=("FIRST", "COUNT"))
    ap.add_argument("--contact-mm", type=float, default=0.5, help="height above the socket top that counts as arrived")
    ap.add_argument("--window", type=int, default=25, help="steps before arrival searched for the largest z step")
    ap.add_argument("--big-step-mm", type=float, default=5.0, help="the summary splits trials at this z step")
    args = ap.parse_args()
    torch.set_num_threads(1)
    residual = None if args.residual == "none" else args.residual.split(",")
    runner = make_runner(args.policy, residual)
    env = make_env_for(args.task, runner)
    every = runner.base.n_exec  # the base re-plans every n_exec steps (BasePolicyRunner)
    capture_mm = 1e3 * env.task.capture_range_m
    rows = []
    for seed in range(args.seeds[0], args.seeds[0] + args.seeds[1]):
        r = run_policy(env, runner, seed)
        tgt = env.target_tcp_pose(0.0)  # socket frame = world axes here (the socket is not rotated)
        ee_mm = 1e3 * (r.arrays["ee_pose"][:, :3] - tgt[:3])
        act_mm = 1e3 * (r.arrays["action"][:, :3] - tgt[:3])
        below = np.flatnonzero(ee_mm[:, 2] < args.contact_mm)
        t_c = int(below[0]) if below.size else len(ee_mm) - 1
        dz = np.diff(act_mm[:, 2], prepend=act_mm[0, 2])
        lo = max(0, t_c - args.window)
        j = lo + int(np.argmin(dz[lo:t_c + 1]))
        row = {"seed": seed, "termination": r.termination, "success": bool(r.success), "arrival_step": t_c,
               "arrived": bool(below.size), "x_at_arrival_mm": round(float(ee_mm[t_c, 0]), 2),
               "y_at_arrival_mm": round(float(ee_mm[t_c, 1]), 2),
               "max_abs_x_window_mm": round(float(np.abs(ee_mm[lo:t_c + 1, 0]).max()), 2),
               "largest_z_step_mm": round(float(-dz[j]), 2), "z_step_at": j, "at_chunk_boundary": j % every == 0}
        rows.append(row)
        print(json.dumps(row), flush=True)
    arrived = [r for r in rows if r["arrived"]]
    summary = {"summary": True, "task": args.task, "trials": len(rows), "arrived": len(arrived),
               "capture_range_mm": round(capture_mm, 3), "chunk_every_steps": every, "big_step_mm": args.big_step_mm}
    for name, group in (("big_step", [r for r in arrived if r["largest_z_step_mm"] >= args.big_step_mm]),
                        ("small_step", [r for r in arrived if r["largest_z_step_mm"] < args.big_step_mm])):
        summary[name] = {"trials": len(group), "successes": sum(r["success"] for r in group),
                         "at_chunk_boundary": sum(r["at_chunk_boundary"] for r in group),
                         "median_abs_x_at_arrival_mm": (round(float(np.median([abs(r["x_at_arrival_mm"]) for r in group])), 2)
                                                        if group else None),
                         "beyond_capture_at_arrival": sum(abs(r["x_at_arrival_mm"]) > capture_mm for r in group)}
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
