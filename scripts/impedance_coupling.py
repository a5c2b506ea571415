"""How far a vertical step of the target moves the TCP sideways: the J^T impedance law's axis coupling.

    python scripts/impedance_coupling.py [--task two_pin] [--seed 100000] [--steps-mm 2 5 10] \
        [--ref-speeds 0.3 0.1 0.03] [--damping-ratios 1 2] [--k-trans 2000 4000] > coupling.json

The controller (``tau = J^T (K e + D e_dot) + bias``, the paper's) shapes no inertia: a force along z also
accelerates the TCP along x and y through the off-diagonal terms of the arm's Cartesian inertia. From the
episode's start the TCP is first brought to and held (3 s) at ``--hold-mm`` above its aligned pose at the socket top
(``env.target_tcp_pose``; reached at the limited reference speed), then the target steps down by each
``--steps-mm`` with x and y unchanged; the script reports the largest |x| and |y| tracking error over the next second [mm], for each reference speed limit
(``SafetyLimits.max_ref_speed_m_s``; 0.3 m/s is the default). Compare with the chamfer's capture range
(``TaskSpec.capture_range_m``): a plug that reaches the socket that far off laterally jams.
``--damping-ratios`` / ``--k-trans`` repeat the 0.3 m/s rows with other gains (``ImpedanceGains.isotropic``:
D = 2 zeta sqrt(K), a unit apparent mass). Also reported: the translational block of the Cartesian inertia at the
held pose, Lambda = (J M^-1 J^T)^-1 [kg] (the TCP's jacobian, MuJoCo's joint-space inertia, armature included),
whose off-diagonal xz term is the coupling and whose diagonal gives the damping ratio the unit-mass D really has.
One JSON object on stdout.
"""
import argparse
import dataclasses
import json

import mujoco
import numpy as np

from terdagger.control import ImpedanceGains
from terdagger.sim import InsertionEnv, get_task
from terdagger.sim.env import workspace_limits


def step_response(env: InsertionEnv, seed: int, hold_m: float, step_m: float, ref_speed_m_s: float) -> dict:
    """Largest lateral tracking error [mm] in the second after a ``step_m`` drop of the target."""
    ctrl = env.robot.controller
    ctrl.set_limits(dataclasses.replace(workspace_limits(env.task), max_ref_speed_m_s=ref_speed_m_s))
    obs, _ = env.reset(seed=seed)
    target = env.target_tcp_pose(0.0)
    target[2] += hold_m
    travel_s = float(np.linalg.norm(target[:3] - obs["ee_pose"][:3])) / ref_speed_m_s
    for _ in range(int(50 * (travel_s + 3.0))):  # there at the limited speed, then 3 s at 50 Hz: settled
        obs, *_ = env.step(target)
    settled = 1e3 * np.abs(target[:2] - obs["ee_pose"][:2])
    target[2] -= step_m
    err = []
    for _ in range(50):
        obs, *_ = env.step(target)
        err.append(1e3 * (target[:3] - obs["ee_pose"][:3]))
    err = np.abs(np.array(err))
    return {"step_mm": 1e3 * step_m, "ref_speed_m_s": ref_speed_m_s,
            "settled_xy_mm": [round(float(v), 4) for v in settled],
            "max_abs_x_mm": round(float(err[:, 0].max()), 3), "max_abs_y_mm": round(float(err[:, 1].max()), 3),
            "final_abs_z_mm": round(float(err[-1, 2]), 3)}


def cartesian_inertia_kg(env: InsertionEnv) -> np.ndarray:
    """Translational Cartesian inertia at the TCP, Lambda = (J M^-1 J^T)^-1 over the full joint space (3, 3)."""
    m, d = env.model, env.robot.data
    jacp = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, None, env.robot.tcp_site)
    minv_jt_t = np.zeros((3, m.nv))
    mujoco.mj_solveM(m, d, minv_jt_t, jacp)  # row i: M^-1 J_i (M is symmetric), i.e. (M^-1 J^T)^T
    return np.linalg.inv(jacp @ minv_jt_t.T)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="two_pin")
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--hold-mm", type=float, default=15.0, help="height above the aligned pose before the step")
    ap.add_argument("--steps-mm", type=float, nargs="+", default=[2.0, 5.0, 10.0])
    ap.add_argument("--ref-speeds", type=float, nargs="+", default=[0.3, 0.1, 0.03], help="[m/s]")
    ap.add_argument("--damping-ratios", type=float, nargs="+", default=[1.0, 2.0], help="zeta of the gain rows")
    ap.add_argument("--k-trans", type=float, nargs="+", default=[2000.0, 4000.0], help="[N/m] of the gain rows")
    args = ap.parse_args()
    if any(s >= args.hold_mm for s in args.steps_mm):
        raise SystemExit("each --steps-mm must stay below --hold-mm (the step would hit the socket)")
    env = InsertionEnv(args.task, image_hw=(24, 32))  # images unused: the smallest
    rows = [step_response(env, args.seed, 1e-3 * args.hold_mm, 1e-3 * s, v)
            for v in args.ref_speeds for s in args.steps_mm]
    lam = cartesian_inertia_kg(env)  # at the last row's end: held 15 mm above the socket less the last step
    default = ImpedanceGains.isotropic()  # the rows above
    gain_rows = []
    for zeta in args.damping_ratios:
        for k in args.k_trans:
            gains = ImpedanceGains.isotropic(k_trans=k, damping_ratio=zeta)
            if np.array_equal(gains.stiffness, default.stiffness) and np.array_equal(gains.damping, default.damping):
                continue
            env.gains = gains
            gain_rows += [{"damping_ratio": zeta, "k_trans_n_m": k,
                           **step_response(env, args.seed, 1e-3 * args.hold_mm, 1e-3 * s, 0.3)}
                          for s in args.steps_mm]
    capture_mm = 1e3 * get_task(args.task).capture_range_m
    print(json.dumps({"task": args.task, "seed": args.seed, "hold_mm": args.hold_mm,
                      "capture_range_mm": round(capture_mm, 3), "rows": rows,
                      "cartesian_inertia_kg": np.round(lam, 3).tolist(),
                      "damping_ratio_of_default_gains_xyz": np.round(  # zeta = D / (2 sqrt(K m))
                          default.damping[:3] / (2.0 * np.sqrt(default.stiffness[:3] * np.diag(lam))), 3).tolist(),
                      "gain_rows": gain_rows}, indent=1))


if __name__ == "__main__":
    main()
