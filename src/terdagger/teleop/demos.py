"""Demonstrations by a person, recorded into the same episode rows as the scripted ones (``terdagger collect``).

Kinesthetic (the paper's): recorded in teach mode at zero stiffness, then replayed under impedance control. The
teach pass keeps the measured TCP poses ``x_0 .. x_T`` at 50 Hz; once the person marks it a success the arm,
stiff again, retraces them back to ``x_0`` and replays them as targets (``action_t = x_{t+1}``), and the replay's
observations (images, poses, joint torques, wrench) are what is stored, as the paper logs torques and forces on
the replay. The person marks whether the replay inserted the plug; only then is it kept.

Teleoperated (SpaceMouse, keyboard): the arm stays stiff and follows the commanded target; that pass is stored
directly (``action_t`` = the commanded target).

Rows: the observation keys, ``action``, ``intervention`` False, ``source`` POLICY and ``phase`` (approach, then
insertion from the approach height above the socket on), as :func:`terdagger.collect.record_base_demo` writes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from terdagger.data import Source
from terdagger.experts import PHASE_APPROACH, PHASE_INSERT
from terdagger.teleop.events import FAILURE, MARK, READY, RERECORD, SUCCESS, Person, wait_for
from terdagger.teleop.human import POLICY_DT_S, HandOver, Holder, guidance_ends, hand_back
from terdagger.teleop.target import TeleopTarget

OBS_KEYS = ("front", "wrist", "ee_pose", "ee_wrench", "joint_pos", "joint_vel", "joint_torque")
DEMO_MODES = ("kinesthetic", "teleop")


def _rows(obs_list: list[dict], actions: list[np.ndarray], phases: list[int], keys) -> dict[str, np.ndarray]:
    rows = {k: np.stack([o[k] for o in obs_list]) for k in keys}
    rows["action"] = np.stack(actions)
    n = len(actions)
    rows["intervention"] = np.zeros(n, bool)
    rows["source"] = np.full(n, Source.POLICY, np.int8)
    rows["phase"] = np.asarray(phases, np.int8)
    return rows


def _phases(poses, phase_of) -> list[int]:
    out, inserting = [], False
    for p in poses:
        inserting = inserting or (phase_of is None) or phase_of(p) == PHASE_INSERT
        out.append(PHASE_INSERT if inserting else PHASE_APPROACH)
    return out


def record_demonstration(
    env,
    person: Person,
    seed: int,
    mode: str = "kinesthetic",
    phase_of: Callable[[np.ndarray], int] | None = None,
    compliant=None,
    timing: HandOver | None = None,
) -> tuple[dict[str, np.ndarray] | None, dict]:
    """One demonstration on ``env`` (reset with ``seed``: the person is asked to reset the socket). Returns the
    episode rows (None when the person marked it a failure or asked to re-record) and its meta."""
    if mode not in DEMO_MODES:
        raise ValueError(f"unknown demonstration mode {mode!r}; valid: {', '.join(DEMO_MODES)}")
    from terdagger.control import ImpedanceGains

    T = timing or HandOver()
    compliant = compliant or ImpedanceGains.compliant()
    nominal = env.gains
    obs, _ = env.reset(seed=seed)
    keys = tuple(k for k in OBS_KEYS if k in obs)
    holder = Holder(env, obs)
    person.prompt("demo", "demonstration: press MARK, move the plug into the socket, then MARK again")
    if wait_for((MARK,), holder, T.wait_steps) != MARK:
        return None, {"outcome": "no start"}
    env.begin_intervention()
    kinesthetic = mode == "kinesthetic"
    if kinesthetic:
        env.robot.set_gains(compliant)
    else:
        target = TeleopTarget(holder.obs["ee_pose"], T.teleop_speed_m_s, T.teleop_rot_speed_rad_s)
    obs_list, actions, outcome = [], [], None
    obs = holder.obs
    for _ in range(T.max_steps):
        pose = np.asarray(obs["ee_pose"], dtype=np.float64)
        action = pose.copy() if kinesthetic else target.step(person.command(), POLICY_DT_S, pose)
        obs_list.append(obs)
        obs, _, _, _, info = env.step(action)
        actions.append(np.asarray(obs["ee_pose"], dtype=np.float64).copy() if kinesthetic else action)
        stop, outcome = guidance_ends(info)
        if stop:
            break
    holder.obs = obs
    handed_back = not kinesthetic or outcome == "fault" or hand_back(env, holder, nominal, compliant, T.handback_steps)
    if not handed_back and outcome is None:  # a fault on the way back: no outcome is asked of a stopped robot
        outcome = "fault"
    if outcome is None:
        holder.pose = np.asarray(holder.obs["ee_pose"], dtype=np.float64).copy()
        person.prompt("outcome", "demonstration done: s success, f failure, r re-record")
        outcome = wait_for((SUCCESS, FAILURE, RERECORD), holder, T.wait_steps) or "no outcome"
    meta = {"seed": int(seed), "input": mode, "taught_steps": len(actions), "outcome": outcome}
    if outcome != SUCCESS:
        return None, meta
    if not kinesthetic:
        return _rows(obs_list, actions, _phases([o["ee_pose"] for o in obs_list], phase_of), keys), meta
    taught = np.stack([np.asarray(o["ee_pose"], dtype=np.float64) for o in obs_list] + [actions[-1]])  # x_0..x_T
    person.prompt("replay", "the arm retraces the demonstration to its start and replays it: READY (Enter)")
    holder.pose = np.asarray(holder.obs["ee_pose"], dtype=np.float64).copy()
    if wait_for((READY,), holder, T.wait_steps) != READY:
        meta["outcome"] = "no replay"
        return None, meta
    for p in taught[::-1]:  # back along the taught path: it is free of collisions by construction
        holder.pose = p
        holder()
    holder.pose = taught[0]
    for _ in range(T.hold_steps):
        holder()
    env.begin_intervention()
    obs = holder.obs
    obs_list, actions = [], []
    for t in range(len(taught) - 1):
        obs_list.append(obs)
        actions.append(taught[t + 1].copy())
        obs, _, _, _, info = env.step(taught[t + 1])
        if info.get("termination") == "fault":
            meta["outcome"] = "fault during the replay"
            return None, meta
    holder.obs, holder.pose = obs, taught[-1].copy()
    person.prompt("outcome", "replay done: did it insert the plug? s success, f failure, r re-record")
    replay = wait_for((SUCCESS, FAILURE, RERECORD), holder, T.wait_steps) or "no outcome"
    meta["replay_outcome"] = replay
    meta["replay_error_m"] = float(np.linalg.norm(np.asarray(obs["ee_pose"])[:3] - taught[-1][:3]))
    if replay != SUCCESS:
        return None, meta
    return _rows(obs_list, actions, _phases([o["ee_pose"] for o in obs_list], phase_of), keys), meta
