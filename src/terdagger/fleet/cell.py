"""One robot cell of the fleet, stepped one policy step (20 ms of sim time) at a time.

A cell runs the runtime's loop (``terdagger.runtime.run_policy``) split into ticks so that N cells advance in
lock-step: per tick a running cell asks its runner for an action (base chunk every ``n_exec`` steps, residual
every step), scores the detector on the base policy's wrench prediction for now, and either steps the
environment or, at the detector's first alarm, **holds**: the robot's target becomes its current pose
(``Robot.stop``) and the cell raises a help request. A held cell's simulator is not stepped while it waits (the arm
rests where it stopped, nothing moves), so a correction starts from the state the alarm saw, as in
``experiments.dagger.collect_corrections``.

Interventions: a simulated human (``intervene_sim``: ``terdagger.experts.correct``, zero stiffness and the
simulated hand, exactly as the DAgger round's) or a person at the dashboard driving the target pose
(``teleop_*``: nominal stiffness, the sent target following the person's goal at ``teleop_speed_m_s``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from terdagger.detect import DetectorStep
from terdagger.experts import Correction, HumanModel, correct
from terdagger.experts.scripted import PHASE_INSERT
from terdagger.geometry import quat_exp, quat_mul, quat_normalize
from terdagger.policies import PolicyOutputError
from terdagger.robots.safety import rate_limit
from terdagger.runtime.rollout import LOWDIM_KEYS

log = logging.getLogger(__name__)

ROW_KEYS = (*LOWDIM_KEYS, "front", "wrist", "action", "base_action", "residual", "pred_wrench", "pred_pose")


def would_insert(env) -> bool:
    """The reproduction's false-alarm proxy (``experiments.dagger``): the tip is above the socket top and within
    the task's capture range, so the policy would have inserted (privileged: the simulator's state)."""
    depth, lateral = env.insertion_error()
    return bool(lateral <= env.task.capture_range_m and depth < 0.0)


@dataclass
class Alarm:
    """What the cell saw at its detector's first alarm."""

    step: int
    score: float
    threshold: float
    constraint: bool
    uncertainty: float
    false_alarm: bool


@dataclass
class Teleop:
    """A person's takeover: the goal they steer, the target sent (rate-limited toward it) and the recording."""

    goal: np.ndarray
    sent: np.ndarray
    record: Correction = field(default_factory=Correction)


class FleetCell(Protocol):
    """What the fleet (``fleet.Fleet``, the dashboard) reads and calls of a robot cell: a :class:`Cell` here, or a
    ``fleet.remote.RemoteCell`` whose cell lives in a Ray actor. Stepping a cell's policy is its stepper's part
    (``fleet.CellStepper``)."""

    index: int
    seed: int | None
    t: int
    last_score: float
    alarm: Alarm | None
    teleop: Teleop | None
    detector: Any  # its configuration: ``name``, ``threshold``
    runner: Any  # ``runner.base``: the base policy's runner (the corrections writer's re-evaluation)

    @property
    def image_hw(self) -> tuple[int, int]: ...

    def start(self, seed: int) -> None: ...

    def hold(self, score: float) -> None: ...

    def intervene_sim(self, human: HumanModel) -> Correction: ...

    def teleop_begin(self) -> None: ...

    def jog(self, d_xyz_m, d_rot_rad=(0.0, 0.0, 0.0)) -> None: ...

    def teleop_step(self) -> str | None: ...

    def hand_back(self) -> Correction: ...

    def thumbnail(self) -> np.ndarray | None: ...

    def arrays(self) -> dict[str, np.ndarray]: ...

    def tcp_pose(self) -> np.ndarray: ...


class Cell:
    """Robot ``index`` with its environment, runner (``policies.ResidualRunner``) and detector."""

    def __init__(self, index: int, env, runner, detector, max_steps: int | None = None, teleop_speed_m_s=0.025):
        self.index = index
        self.env, self.runner, self.detector = env, runner, detector
        self.max_steps = env.max_steps if max_steps is None else int(max_steps)
        self.teleop_speed_m_s = float(teleop_speed_m_s)
        self.seed: int | None = None
        self.alarm: Alarm | None = None
        self.teleop: Teleop | None = None
        self.scores: list[float] = []

    # -- an episode ------------------------------------------------------------------------------------------
    def start(self, seed: int) -> None:
        self.seed = int(seed)
        self.obs, self.info = self.env.reset(seed=self.seed)
        self.rng = np.random.default_rng([self.seed, 11])  # the correction's generator, as collect_corrections'
        self._begin_segment()
        self.scores = []
        self.last_score = float("nan")

    def _begin_segment(self) -> None:
        """Start recording the policy's rollout (at the episode's start, or after a hand-back)."""
        self.runner.reset()
        self.detector.reset()
        self.rows: dict[str, list] = {k: [] for k in ROW_KEYS}
        self.t = 0
        self.prev_base = None
        self.alarm = None
        self.teleop = None

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded rollout rows, as ``runtime.Rollout.arrays``."""
        return {k: np.stack(v) if v else np.zeros((0,)) for k, v in self.rows.items()}

    def policy_step(self):
        """The runner's step for the current observation (``policies.ResidualStep``)."""
        return self.runner.step(self.obs)

    def apply(self, step) -> str | None:
        """Score, record and execute one policy step. Returns ``"alarm"`` (holding now), the episode's termination
        (``success``, ``jam``, ``timeout``, ``fault``, ``policy_fault``), or None (still running)."""
        obs = self.obs
        pred_pose = self.prev_base if self.prev_base is not None else obs["ee_pose"]
        score = float("nan")
        if step.pred_wrench is not None:
            score = self.detector.update(DetectorStep(step.pred_wrench, obs["ee_wrench"], pred_pose, obs["ee_pose"]))
        self.last_score = score
        self.scores.append(score)
        for k in (*LOWDIM_KEYS, "front", "wrist"):
            self.rows[k].append(obs[k])
        self.rows["action"].append(step.action)
        self.rows["base_action"].append(step.base_action)
        self.rows["residual"].append(step.residual)
        self.rows["pred_wrench"].append(step.pred_wrench if step.pred_wrench is not None else np.full(6, np.nan))
        self.rows["pred_pose"].append(pred_pose)
        if self.detector.triggered:
            self.hold(score)
            return "alarm"
        self.prev_base = step.base_action
        self.obs, _, terminated, truncated, self.info = self.env.step(step.action)
        self.t += 1
        if terminated or truncated:
            return self.info["termination"]
        if self.t >= self.max_steps:
            return "timeout"
        return None

    def policy_fault(self, exc: PolicyOutputError) -> str:
        log.error("robot %d: policy fault at step %d: %s; stopping the robot", self.index, self.t, exc)
        self.env.robot.stop()
        return "policy_fault"

    def hold(self, score: float) -> None:
        """The safety behaviour on an alarm: stop where it is (target := current pose) and record the alarm."""
        self.env.robot.stop()
        force_n = float(np.linalg.norm(self.obs["ee_wrench"][:3]))
        self.alarm = Alarm(
            step=self.t,
            score=score,
            threshold=float(self.detector.threshold),
            constraint=force_n > self.env.task.jam_force_n,
            uncertainty=self._uncertainty(),
            false_alarm=would_insert(self.env),
        )

    def _uncertainty(self) -> float:
        """C.U.R.'s uncertainty now [m]: with a residual ensemble its members' disagreement (the mean over x, y, z of
        their std of dp); with one residual (or none) the base CVAE's spread over latent samples
        (``PolicyHandle.latent_spread``, seeded by the robot and step); 0 for a runner without a policy."""
        members = getattr(self.runner.residual, "members", None)
        if members and self.rows["base_action"]:
            base = self.rows["base_action"][-1]
            dp = np.stack([m.raw_residual(self.obs, base)[:3] for m in members])  # (M, 3)
            return float(dp.std(axis=0).mean())
        base_runner = getattr(self.runner, "base", self.runner)  # a residual runner's base, or the base runner itself
        handle = getattr(base_runner, "policy", None)  # (a scripted runner, e.g. in tests, has no policy: 0)
        if handle is None:
            return 0.0
        return handle.latent_spread(self.obs, seed=self.index * 1_000_003 + self.t)

    # -- interventions ---------------------------------------------------------------------------------------
    def intervene_sim(self, human: HumanModel) -> Correction:
        """The simulated kinesthetic human corrects now (``terdagger.experts.correct``); the episode ends with it."""
        return correct(self.env, self.obs, self.rng, human)

    def teleop_begin(self) -> None:
        """A person takes over: nominal stiffness, the target starts at the current pose."""
        pose = self.env.robot.tcp_pose().copy()
        self.env.robot.stop()
        self.env.begin_intervention()
        self.teleop = Teleop(goal=pose.copy(), sent=pose.copy())

    def jog(self, d_xyz_m, d_rot_rad=(0.0, 0.0, 0.0)) -> None:
        """Move the takeover's goal by ``d_xyz_m (3,)`` [m, base frame], kept inside the workspace box, and turn it
        by the rotation vector ``d_rot_rad (3,)`` [rad, base frame]: ``q <- exp(d_rot) q``."""
        if self.teleop is None:
            raise RuntimeError(f"robot {self.index} is not taken over")
        lim = self.env.robot.controller.limits
        goal = self.teleop.goal.copy()
        goal[:3] = np.clip(goal[:3] + np.asarray(d_xyz_m, dtype=np.float64), lim.workspace_lo_m, lim.workspace_hi_m)
        goal[3:] = quat_normalize(quat_mul(quat_exp(np.asarray(d_rot_rad, dtype=np.float64)), goal[3:]))
        self.teleop.goal = goal

    def teleop_step(self) -> str | None:
        """One 20 ms step toward the goal; returns the termination (``success``, ``jam``, ``fault``) when the
        takeover ended the episode, else None. Recorded like the simulated human's correction."""
        tp = self.teleop
        if tp is None:
            raise RuntimeError(f"robot {self.index} is not taken over")
        tp.sent = rate_limit(tp.sent, tp.goal, 0.02, self.teleop_speed_m_s, 0.5)
        tp.record.obs.append(self.obs)
        tp.record.actions.append(tp.sent.copy())
        tp.record.phases.append(PHASE_INSERT)
        self.obs, _, terminated, truncated, self.info = self.env.step(tp.sent)
        if terminated:  # a person's takeover has no step budget: the env's timeout does not end it
            tp.record.success = bool(self.info.get("success", False))
            tp.record.termination = self.info["termination"]
            tp.record.steps = len(tp.record.actions)
            return self.info["termination"]
        return None

    def hand_back(self) -> Correction:
        """The person returns control: the policy resumes from here, its rollout recorded afresh."""
        if self.teleop is None:
            raise RuntimeError(f"robot {self.index} is not taken over")
        record = self.teleop.record
        record.termination, record.steps = "handed_back", len(record.actions)
        self._begin_segment()
        return record

    def thumbnail(self) -> np.ndarray | None:
        """The latest front camera image ``(H, W, 3)`` uint8."""
        return self.obs.get("front")

    def tcp_pose(self) -> np.ndarray:
        """The robot's tool pose now ``(7,)`` ``[x, y, z, qw, qx, qy, qz]`` [m] in the base frame."""
        return self.env.robot.tcp_pose()

    @property
    def image_hw(self) -> tuple[int, int]:
        """The cameras' image size ``(H, W)``."""
        return tuple(self.env.image_hw)
