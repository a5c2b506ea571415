"""Simulator speed: bare mj_step in contact vs the full 1 ms control step, and real-time factors with cameras.

Prints one JSON object as its last line. ``overhead_ratio`` = control_step_us / mj_step_us, both measured
interleaved in this process from the same in-contact state (plug inserted and pressed against a wall).
``rtf_HxW`` = simulated seconds / wall seconds of a full scripted episode with both cameras at 50 Hz.
``collider_ratio`` = mj_step_us of the default collider (libccd for convex pairs such as the round pins) /
that of MuJoCo's native CCD (``native_ccd=True``), the same in-contact state, interleaved (usb: ~1, no such pairs).
The contact's time constant (``scene.CONTACT_TIMECONST_S``) against the legacy one (``LEGACY_CONTACT_TIMECONST_S``),
each from its own in-contact state, interleaved: ``contact_step_ratio`` = control_step_us / that of the legacy
contact, ``contact_rtf_ratio`` = rtf_120x160 / that of the legacy contact and ``contact_rtf_ratio_nocam`` the same
without cameras (medians of ``--reps`` alternating episodes; > 1: the current contact is faster).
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
from terdagger.sim import InsertionEnv, Realism  # noqa: E402
from terdagger.sim.scene import CONTACT_TIMECONST_S, LEGACY_CONTACT_TIMECONST_S, set_contact_timeconst  # noqa: E402


# the target's lateral offset that presses the plug on the socket's wall: 1 mm left usb, two_pin and three_pin
# without a contact under the franky-mirrored law (the plug rests inside the 0.05 mm clearance); 2-5 mm touch
LEAN_M = 0.003


def in_contact_state(task: str, native_ccd: bool = False, contact_timeconst_s: float = CONTACT_TIMECONST_S) -> InsertionEnv:
    env = InsertionEnv(task, cameras=(), realism=Realism(), native_ccd=native_ccd)
    set_contact_timeconst(env.model, contact_timeconst_s)
    run_scripted_episode(env, seed=0)
    press = env.target_tcp_pose(0.006)
    press[0] += LEAN_M  # lean on a wall
    env.robot.set_target(press)
    env.robot.run(1.0)  # the contact chatters for ~0.6 s before the plug rests on the wall
    if env.robot.data.ncon == 0:
        raise SystemExit(f"{task}: no contact after leaning {LEAN_M * 1e3:.0f} mm on a wall (the timing needs one)")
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


def rtf_env(task: str, hw: tuple[int, int] | None, contact_timeconst_s: float = CONTACT_TIMECONST_S) -> InsertionEnv:
    """An environment with both cameras at ``hw`` (None: no cameras), warmed up (numba, GL context)."""
    env = InsertionEnv(task, image_hw=hw or (120, 160), cameras=("front", "wrist") if hw else ())
    set_contact_timeconst(env.model, contact_timeconst_s)
    run_scripted_episode(env, seed=1)
    return env


def rtf(env: InsertionEnv) -> float:
    """Simulated seconds / wall seconds of one scripted episode."""
    t0 = time.perf_counter()
    out = run_scripted_episode(env, seed=2)
    wall = time.perf_counter() - t0
    return out["steps"] * 0.02 / wall


def rtf_pair(task: str, hw: tuple[int, int] | None, reps: int) -> tuple[float, float]:
    """(median rtf of the current contact, median of the per-pair ratios current / legacy), episodes alternating."""
    cur, old = rtf_env(task, hw), rtf_env(task, hw, LEGACY_CONTACT_TIMECONST_S)
    rc, ratios = [], []
    for _ in range(reps):
        a, b = rtf(cur), rtf(old)
        rc.append(a)
        ratios.append(a / b)
    cur.close()
    old.close()
    return statistics.median(rc), statistics.median(ratios)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="usb")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--steps", type=int, default=1000)
    args = ap.parse_args()
    env = in_contact_state(args.task)
    native = in_contact_state(args.task, native_ccd=True)
    legacy = in_contact_state(args.task, contact_timeconst_s=LEGACY_CONTACT_TIMECONST_S)
    for e in (env, native, legacy):
        time_steps(e, 200)  # warm-up
    bare, ctrl, bare_native, bare_legacy, ctrl_legacy, ncon, ncon_native = [], [], [], [], [], 0, 0
    for _ in range(args.reps):
        b, c, ncon = time_steps(env, args.steps)
        bare.append(b)
        ctrl.append(c)
        b_native, _, ncon_native = time_steps(native, args.steps)
        bare_native.append(b_native)
        b_legacy, c_legacy, _ = time_steps(legacy, args.steps)
        bare_legacy.append(b_legacy)
        ctrl_legacy.append(c_legacy)
    mj = statistics.median(bare)
    cs = statistics.median(ctrl)
    mj_legacy, cs_legacy = statistics.median(bare_legacy), statistics.median(ctrl_legacy)
    rtf_small, contact_rtf = rtf_pair(args.task, (120, 160), args.reps)
    _, contact_rtf_nocam = rtf_pair(args.task, None, args.reps)
    big = rtf_env(args.task, (480, 640))
    rtf_big = rtf(big)
    big.close()
    res = {
        "task": args.task,
        "contacts": ncon,
        "lean_m": LEAN_M,
        "mj_step_us": round(mj, 2),
        "control_step_us": round(cs, 2),
        "overhead_ratio": round(cs / mj, 3),
        "contacts_native_ccd": ncon_native,  # libccd's resting contacts chatter: 0 at some 1 ms steps
        "mj_step_native_ccd_us": round(statistics.median(bare_native), 2),
        "collider_ratio": round(mj / statistics.median(bare_native), 3),
        "contact_timeconst_s": CONTACT_TIMECONST_S,
        "legacy_contact_timeconst_s": LEGACY_CONTACT_TIMECONST_S,
        "mj_step_legacy_contact_us": round(mj_legacy, 2),
        "control_step_legacy_contact_us": round(cs_legacy, 2),
        "overhead_ratio_legacy_contact": round(cs_legacy / mj_legacy, 3),
        "contact_step_ratio": round(cs / cs_legacy, 3),
        "rtf_120x160": round(rtf_small, 3),
        "contact_rtf_ratio": round(contact_rtf, 3),
        "contact_rtf_ratio_nocam": round(contact_rtf_nocam, 3),
        "rtf_480x640": round(rtf_big, 3),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
    }
    print(json.dumps(res))


if __name__ == "__main__":
    main()
