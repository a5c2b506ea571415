"""Simulator speed: bare mj_step in contact vs the full 1 ms control step, and real-time factors with cameras.

Prints one JSON object as its last line. ``overhead_ratio`` = control_step_us / mj_step_us, both measured
interleaved in this process from the same in-contact state (plug inserted and pressed against a wall).
``rtf_HxW`` = simulated seconds / wall seconds of a full scripted episode with both cameras at 50 Hz.
``collider_ratio`` = mj_step_us of the default collider (libccd for convex pairs such as the round pins) /
that of MuJoCo's native CCD (``native_ccd=True``), the same in-contact state, interleaved (usb: ~1, no such pairs).
Usage: python benchmarks/bench_sim.py [--task usb] [--reps 5] [--steps 1000]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import terdagger  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)

import mujoco  # noqa: E402

from terdagger.experts import run_scripted_episode  # noqa: E402
from terdagger.sim import InsertionEnv, Realism


def in_contact_state(task: str, native_ccd: bool = False) -> InsertionEnv:
    env = InsertionEnv(task, cameras=(), realism=Realism(), native_ccd=native_ccd)
    run_scripted_episode(env, seed=0)
    press = env.target_tcp_pose(0.006)
    press[0] += 0.001  # lean on a wall
    env.robot.set_target(press)
    env.robot.run(0.3)
    return env


def time_steps(env: InsertionEnv, n: int) -> tuple[float, float, int]:
    m, d = env.model, env.robot.data
    snapshot = mujoco.MjData(m)
    mujoco.mj_copyData(snapshot, m, d)
    ncon = d.ncon
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    bare = (time.perf_counter() - t0) / n * 1e6
    mujoco.mj_copyData(d, m, snapshot)
    t0 = time.perf_counter()
    for _ in range(n):
        env.robot.control_step()
    ctrl = (time.perf_counter() - t0) / n * 1e6
    mujoco.mj_copyData(d, m, snapshot)
    return bare, ctrl, ncon


def rtf(task: str, hw: tuple[int, int]) -> float:
    env = InsertionEnv(task, image_hw=hw)
    run_scripted_episode(env, seed=1)  # warm-up (numba, GL context)
    t0 = time.perf_counter()
    out = run_scripted_episode(env, seed=2)
    wall = time.perf_counter() - t0
    env.close()
    return out["steps"] * 0.02 / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="usb")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--steps", type=int, default=1000)
    args = ap.parse_args()
    env = in_contact_state(args.task)
    native = in_contact_state(args.task, native_ccd=True)
    time_steps(env, 200)  # warm-up
    time_steps(native, 200)
    bare, ctrl, bare_native, ncon, ncon_native = [], [], [], 0, 0
    for _ in range(args.reps):
        b, c, ncon = time_steps(env, args.steps)
        bare.append(b)
        ctrl.append(c)
        b_native, _, ncon_native = time_steps(native, args.steps)
        bare_native.append(b_native)
    mj = statistics.median(bare)
    cs = statistics.median(ctrl)
    res = {
        "task": args.task,
        "contacts": ncon,
        "mj_step_us": round(mj, 2),
        "control_step_us": round(cs, 2),
        "overhead_ratio": round(cs / mj, 3),
        "contacts_native_ccd": ncon_native,  # libccd's resting contacts chatter: 0 at some 1 ms steps
        "mj_step_native_ccd_us": round(statistics.median(bare_native), 2),
        "collider_ratio": round(mj / statistics.median(bare_native), 3),
        "rtf_120x160": round(rtf(args.task, (120, 160)), 3),
        "rtf_480x640": round(rtf(args.task, (480, 640)), 3),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
    }
    print(json.dumps(res))


if __name__ == "__main__":
    main()
