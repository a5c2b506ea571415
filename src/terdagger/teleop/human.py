"""A person corrects the robot on an alarm, kinesthetically or with a teleoperation device, and records the same
:class:`~terdagger.experts.Correction` the simulated human does (observation, action, phase per 50 Hz step).

The hand-over (``mode="kinesthetic"``, the paper's):

1. the arm holds where the alarm caught it (stiff, ``hold_steps``), and the person is asked to take over;
2. MARK (a key, or a USB pedal that types one): zero stiffness with the cell's guiding damping; the person guides
   the plug; each step records the observation and, as the action, the pose the person moved the TCP to next;
3. MARK again (or SUCCESS / FAILURE / RERECORD at once): the stiffness ramps back linearly over
   ``handback_steps`` from where the person left the arm (the robot re-anchors its target there first), then the
   person marks the outcome.

With ``mode="teleop"`` (SpaceMouse or keyboard) the arm stays stiff and the person moves its target
(:class:`~terdagger.teleop.target.TeleopTarget`); the action recorded is the commanded target.

Phases: ``phase_of(pose)`` (the cell's: within the approach height and radius above the socket's nominal pose ->
insertion) tags each row; once a row is the insertion, the rest are too. The environment must report the person's
marks of each step in ``info["marks"]`` (the cell environment does).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from terdagger.experts import PHASE_INSERT, PHASE_REPOSITION, Correction
from terdagger.teleop.events import FAILURE, MARK, RERECORD, SUCCESS, Person, wait_for
from terdagger.teleop.target import TeleopTarget

MODES = ("kinesthetic", "teleop")
POLICY_DT_S = 0.02


@dataclass(frozen=True, kw_only=True)
class HandOver:
    """Timing of a person's takeover, in 50 Hz steps."""

    hold_steps: int = 15  # 0.3 s stiff hold at the alarm pose before the person is asked
    wait_steps: int = 3000  # 60 s for the person to take over, or to mark the outcome
    max_steps: int = 3000  # a correction's own budget (60 s)
    handback_steps: int = 25  # 0.5 s stiffness ramp back to the nominal gains
    teleop_speed_m_s: float = 0.05
    teleop_rot_speed_rad_s: float = 0.3


def ramp_gains(nominal, compliant, s: float):
    """Gains a fraction ``s`` in [0, 1] of the way back: ``K = s K_nom``, ``D = max(D_compliant, sqrt(s) D_nom)``
    (the damping of the critically damped law at that stiffness, never below the guiding damping)."""
    from terdagger.control import ImpedanceGains

    return ImpedanceGains(s * nominal.stiffness, np.maximum(compliant.damping, np.sqrt(s) * nominal.damping))


class Holder:
    """Steps ``env`` holding a pose (stiff) and keeps the latest observation."""

    def __init__(self, env, obs: dict) -> None:
        self.env, self.obs = env, obs
        self.info: dict = {}
        self.pose = np.asarray(obs["ee_pose"], dtype=np.float64).copy()

    def __call__(self) -> list[str]:
        self.obs, _, _, _, self.info = self.env.step(self.pose)
        return list(self.info.get("marks", ()))


def guidance_ends(info: dict) -> tuple[bool, str | None]:
    """Whether the person's guidance ends at this step, and its outcome: ``"fault"`` (the robot faulted), a mark of
    success / failure / re-record (the outcome at once), or None after MARK (the end of the guidance)."""
    if info.get("termination") == "fault":
        return True, "fault"
    marks = info.get("marks", ())
    decided = [m for m in marks if m in (SUCCESS, FAILURE, RERECORD)]
    if decided:
        return True, decided[0]
    return MARK in marks, None


def hand_back(env, holder: Holder, nominal, compliant, steps: int) -> bool:
    """Ramp the stiffness from zero to ``nominal`` over ``steps`` while holding the measured pose. False (the ramp
    stopped where it was) when the robot faulted on the way: the next reset recovers it."""
    holder.pose = np.asarray(holder.obs["ee_pose"], dtype=np.float64).copy()
    for i in range(1, steps + 1):
        env.robot.set_gains(ramp_gains(nominal, compliant, i / steps))
        holder()
        if holder.info.get("termination") == "fault":
            return False
    env.robot.set_gains(nominal)
    return True


class HumanCorrector:
    """``corrector(env, obs, rng) -> Correction`` for :func:`terdagger.experiments.dagger.collect_corrections`."""

    def __init__(
        self,
        person: Person,
        mode: str = "kinesthetic",
        phase_of: Callable[[np.ndarray], int] | None = None,
        compliant=None,
        timing: HandOver | None = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown correction mode {mode!r}; valid: {', '.join(MODES)}")
        from terdagger.control import ImpedanceGains

        self.person, self.mode, self.phase_of = person, mode, phase_of
        self.compliant = compliant or ImpedanceGains.compliant()
        self.timing = timing or HandOver()

    def __call__(self, env, obs: dict, rng: np.random.Generator | None = None) -> Correction:
        T = self.timing
        nominal = env.gains
        holder = Holder(env, obs)
        rec = Correction()
        early = []
        for _ in range(T.hold_steps):
            early += holder()
        self.person.prompt("takeover", "alarm: the arm holds here. Press MARK to take over (f: give up)")
        started = MARK if MARK in early else wait_for((MARK, FAILURE), holder, T.wait_steps)
        if started != MARK:
            rec.termination = "no takeover"
            return rec
        env.begin_intervention()
        kinesthetic = self.mode == "kinesthetic"
        if kinesthetic:
            env.robot.set_gains(self.compliant)
            self.person.prompt("guide", "zero stiffness: guide the plug in, then MARK (s / f / r: outcome at once)")
        else:
            target = TeleopTarget(holder.obs["ee_pose"], T.teleop_speed_m_s, T.teleop_rot_speed_rad_s)
            self.person.prompt("guide", "teleoperate the plug in, then MARK (s / f / r: outcome at once)")
        outcome, inserting = None, False
        obs = holder.obs
        for _ in range(T.max_steps):
            pose = np.asarray(obs["ee_pose"], dtype=np.float64)
            action = pose.copy() if kinesthetic else target.step(self.person.command(), POLICY_DT_S, pose)
            inserting = inserting or (self.phase_of is None) or self.phase_of(pose) == PHASE_INSERT
            rec.obs.append(obs)
            rec.phases.append(PHASE_INSERT if inserting else PHASE_REPOSITION)
            obs, _, _, _, info = env.step(action)
            rec.actions.append(np.asarray(obs["ee_pose"], dtype=np.float64).copy() if kinesthetic else action)
            stop, outcome = guidance_ends(info)
            if stop:
                break
        holder.obs = obs
        handed_back = (
            not kinesthetic or outcome == "fault" or hand_back(env, holder, nominal, self.compliant, T.handback_steps)
        )
        if not handed_back and outcome is None:  # a fault on the way back: no outcome is asked of a stopped robot
            outcome = "fault"
        if outcome is None:
            holder.pose = np.asarray(holder.obs["ee_pose"], dtype=np.float64).copy()
            self.person.prompt("outcome", "correction done: s success, f failure, r re-record")
            outcome = wait_for((SUCCESS, FAILURE, RERECORD), holder, T.wait_steps) or "no outcome"
        rec.success = outcome == SUCCESS
        rec.termination = outcome
        rec.steps = len(rec.actions)
        return rec
