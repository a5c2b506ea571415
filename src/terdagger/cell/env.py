"""``CellEnv``: a real cell with the contract of :class:`terdagger.sim.InsertionEnv`.

The same action (the absolute target TCP pose at 50 Hz), the same observation keys (``front``, ``wrist``,
``ee_pose``, ``ee_wrench``, ``joint_pos``, ``joint_vel``, ``joint_torque``), the same info keys except the
simulator's privileged ones (:data:`PRIVILEGED_INFO_KEYS`), and the same methods the runtime, collection and
DAgger code call (``reset``, ``step``, ``begin_intervention``, ``steps``, ``insertion_error``, ``robot``,
``task``, ``gains``, ``image_hw``, ``max_steps``), so they run on it unchanged.

One step: ``robot.set_target(action)``, ``robot.run(0.02)`` (franky's 1 kHz impedance loop underneath), read the
robot state, then the newest frame of every camera: each frame's age relative to that state is in
``info["frame_age_s"]``, every age of the episode is in ``episode_log()["frame_age_ms"]`` (one list per camera,
from the observation ``reset`` returns on, [ms] to 0.1 ms: what the rollout logs record), and the rig keeps every
age of the session (``rig.age_summary()``). The person's marks of the step are in ``info["marks"]``; SUCCESS /
FAILURE end the episode (``termination`` ``"success"`` / ``"failure"``): the cell has no privileged state, the
person judges. ``"jam"`` is the measured force above the task's ``jam_force_n`` for ``jam_hold_steps`` steps, as
in simulation; ``"fault"`` a robot fault (reaction, refused target).

A camera that stalls or fails, or a lost connection, stops the robot and raises :class:`CellError` (one line).
After an episode that ended in a robot fault, the next ``reset`` tells the person what the fault was (prompt
``fault``), waits for READY, clears the fault (``robot.clear_fault()``: libfranka's error recovery) and goes on; a
fault that cannot be cleared, or no confirmation, is one ``CellError`` line.
``ee_wrench`` is tared at every reset (``[robot] tare_wrench``): the wrench measured at rest at the start pose is
subtracted, as the FR3's estimate carries a load-model bias of a few N.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator

import numpy as np

from terdagger.cameras import CameraError, CameraRig
from terdagger.env_contract import EpisodeClock
from terdagger.errors import UsageError, one_line
from terdagger.experts import PHASE_INSERT, PHASE_REPOSITION
from terdagger.geometry import quat_conj, quat_rotate
from terdagger.teleop.events import FAILURE, READY, SUCCESS, wait_for

log = logging.getLogger(__name__)

POLICY_DT_S = 0.02  # 50 Hz
PRIVILEGED_INFO_KEYS = (
    "insertion_depth_m",
    "lateral_error_m",
    "tip_in_socket_m",
    "contact_wrench",
    "target_pose",
    "plug_tip_pose",
    "max_penetration_m",
)
TARE_STEPS = 5  # 0.1 s at rest averaged for the wrench tare
SEED_Y_STREAM = 23  # the socket's y offset asked of the person: numpy.random.default_rng([seed, 23])


class CellError(UsageError):
    """The cell cannot go on (camera missing or stalled, robot unreachable or lost, a policy fault); the robot has
    been stopped. One line, exit status 2 on the command line."""


@contextlib.contextmanager
def robot_errors(doing: str) -> Iterator[None]:
    """A lost connection or a robot fault raised while ``doing`` as one :class:`CellError` line (the robot stops on
    its own: a lost connection ends in the arm's communication reflex, a fault has already stopped it)."""
    from terdagger.robots.franka import RobotConnectionError, RobotFaultError

    try:
        yield
    except RobotConnectionError as exc:
        raise CellError(
            f"{one_line(exc)} ({doing}); the arm stops on its own when commands stop arriving; what is stored is kept: "
            "run the command again to resume"
        ) from None
    except RobotFaultError as exc:
        raise CellError(f"robot fault {doing}: {one_line(exc)}; the robot stopped") from None


def make_camera(key: str, section, image_hw: tuple[int, int], seed: int = 0):
    """The camera of a ``[cameras.KEY]`` table (see :mod:`terdagger.cell.config`)."""
    from terdagger.cameras import FakeCamera, OpenCVCamera, RealSenseCamera

    if section.backend == "realsense":
        return RealSenseCamera(key, section.serial, image_hw, section.stream_hw, section.fps)
    if section.backend == "opencv":
        dev = int(section.device) if section.device.isdigit() else section.device
        return OpenCVCamera(key, dev, image_hw, section.stream_hw, section.fps)
    return FakeCamera(key, image_hw, fps=section.fps, seed=seed)


def make_rig(cfg, image_hw: tuple[int, int]) -> CameraRig:
    cams = {k: make_camera(k, s, image_hw, seed=i) for i, (k, s) in enumerate(sorted(cfg.cameras.items()))}
    return CameraRig(cams, max_age_s=cfg.max_frame_age_s)


class CellEnv(EpisodeClock):
    """A real cell (see the module docstring). ``robot``: a :class:`terdagger.robots.Robot` with ``stop``;
    ``rig``: its cameras (started here); ``person``: a :class:`terdagger.teleop.Person`."""

    metadata = {"render_fps": 50}

    def __init__(self, cfg, robot, rig: CameraRig, person, image_hw: tuple[int, int], max_steps: int | None = None):
        from terdagger.sim.tasks import get_task

        self.cfg = cfg
        self.task = get_task(cfg.task)
        self.robot, self.rig, self.person = robot, rig, person
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.cameras = tuple(rig.cameras)
        self.max_steps = cfg.max_steps if max_steps is None else int(max_steps)
        self.gains = cfg.impedance_gains()
        self.compliant_gains = cfg.compliant_gains()
        self.nominal_socket_pose = cfg.socket_pose()
        self.socket_pose = self.nominal_socket_pose.copy()
        self._steps = 0
        self._jam_count = 0
        self._wrench_bias = np.zeros(6)
        self.halted: str | None = None
        self.recovered_faults: list[str] = []  # the faults cleared at a reset, in order
        self.last_frame_age_s: dict[str, float] = {}
        self._episode_ages_ms: dict[str, list[float]] = {}
        try:
            rig.start()  # (a no-op for cameras already started)
        except CameraError as exc:
            self._stop_robot()
            raise CellError(f"{exc}; the robot was not moved") from None

    # --- helpers --------------------------------------------------------------------------------------------
    def _stop_robot(self) -> None:
        try:
            self.robot.stop()
        except Exception as exc:  # noqa: BLE001 - stopping is best effort once something already failed
            log.warning("stopping the robot failed: %s", exc)

    def halt(self, reason: str) -> None:
        """Stop the robot and refuse further episodes (a policy fault): the next ``reset`` raises ``CellError``."""
        self.halted = reason
        self._stop_robot()

    def _observation(self) -> tuple[dict, dict[str, float]]:
        with robot_errors("reading the robot state"):
            s = self.robot.read_state()
        t_state = time.monotonic()
        try:
            frames = self.rig.read(t_state)
        except CameraError as exc:
            self._stop_robot()
            raise CellError(f"{exc}; the robot stopped") from None
        obs = dict(frames.images)
        obs.update(
            ee_pose=s.ee_pose,
            ee_wrench=s.ee_wrench - self._wrench_bias,
            joint_pos=s.q,
            joint_vel=s.dq,
            joint_torque=s.tau_j_nm,
        )
        self.last_frame_age_s = frames.age_s
        for key, age_s in frames.age_s.items():
            self._episode_ages_ms.setdefault(key, []).append(round(1e3 * float(age_s), 1))
        return obs, frames.age_s

    def _run(self, action: np.ndarray):
        """Send ``action`` and let the robot run one step: ``(report, None)``, or ``(None, fault)`` when the robot
        refused the target or stopped on a fault (a lost connection raises ``CellError``)."""
        from terdagger.robots.franka import RobotFaultError

        with robot_errors("while moving"):
            try:
                report = self.robot.set_target(action)
                self.robot.run(POLICY_DT_S)
                return report, None
            except (RobotFaultError, ValueError) as exc:
                return None, one_line(exc)

    def socket_offset_for_seed(self, seed: int | None) -> float:
        """The socket's y offset [m] the person is asked to set for ``seed`` (0 without ``randomise_y_m``)."""
        r = self.cfg.socket.randomise_y_m
        if not r or seed is None:
            return 0.0
        return float(np.random.default_rng([int(seed), SEED_Y_STREAM]).uniform(-r, r))

    # --- the environment contract -----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Ask the person to reset the socket (at the seed's y offset when the cell randomises it), move the arm
        stiffly to the start pose above it, let it settle, tare the wrench; returns ``(obs, info)``."""
        if self.halted:
            raise CellError(f"the cell stopped: {self.halted}")
        options = dict(options or {})
        unknown = set(options) - {"socket_y_m"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid: socket_y_m")
        dy = float(options.get("socket_y_m", self.socket_offset_for_seed(seed)))
        self.socket_pose = self.nominal_socket_pose.copy()
        self.socket_pose[1] += dy
        where = f" at y {1e3 * dy:+.1f} mm from nominal" if dy else ""
        with robot_errors("while resetting"):
            self._recover()
            self.robot.set_gains(self.gains)
            pose = np.asarray(self.robot.read_state().ee_pose, dtype=np.float64)
        start = self.cfg.start_pose(self.socket_pose)
        self._steps, self._jam_count = 0, 0
        # move up first (out of the socket), then across, then wait for the person
        lifted = pose.copy()
        lifted[2] = max(pose[2], start[2])
        for waypoint in (lifted, start):
            self._go_to(waypoint)
        self.person.prompt("reset", f"put the socket back{where}, clear the cell, then READY (Enter)")
        got = wait_for((READY, FAILURE), lambda: self._hold_step(start), 30000)
        if got != READY:
            self._stop_robot()
            raise CellError("the person did not confirm the reset; the robot stopped")
        self._wrench_bias = np.zeros(6)
        if self.cfg.robot.tare_wrench:
            samples = []
            for _ in range(TARE_STEPS):
                self._hold_step(start)
                with robot_errors("while taring the wrench"):
                    samples.append(self.robot.read_state().ee_wrench)
            self._wrench_bias = np.mean(samples, axis=0)
        self._steps, self._jam_count = 0, 0
        self._episode_ages_ms = {}
        obs, ages = self._observation()
        return obs, self._info(None, False, ages, [], None)

    def _recover(self) -> None:
        """If the robot is stopped on a fault (the last episode ended in ``"fault"``): tell the person what it was,
        wait for READY (FAILURE or no answer: one ``CellError`` line), clear it (libfranka's error recovery)."""
        self.robot.read_state()  # a lost connection raises here, before the person is asked anything
        fault = self.robot.fault
        if fault is None:
            return
        what = " ".join(str(fault).split())
        self.person.prompt(
            "fault", f"the robot stopped: {what}. Make the cell safe, then READY (Enter) to recover and go on (f: stop)"
        )
        got = wait_for((READY, FAILURE), self._idle_step, 30000)
        if got != READY:
            raise CellError(f"the robot stopped ({what}) and the person did not confirm the recovery")
        self.robot.clear_fault()
        self.recovered_faults.append(what)
        log.info("recovered from a robot fault: %s", what)

    def _idle_step(self) -> list[str]:
        """One 50 Hz step without commanding the robot (it is stopped): the person's marks."""
        time.sleep(POLICY_DT_S)
        return self.person.poll()

    def _hold_step(self, pose: np.ndarray) -> list[str]:
        _, fault = self._run(pose)
        if fault is not None:
            raise CellError(f"robot fault while holding: {fault}")
        self._observation()
        return self.person.poll()

    def _go_to(self, pose: np.ndarray, tol_m: float = 0.002, max_steps: int = 1000) -> None:
        """Track ``pose`` (the robot rate-limits the reference) until the TCP is within ``tol_m`` and at rest."""
        for _ in range(max_steps):
            _, fault = self._run(pose)
            if fault is not None:
                raise CellError(f"robot fault while moving to the start pose: {fault}")
            with robot_errors("while moving to the start pose"):
                s = self.robot.read_state()
            if np.linalg.norm(s.ee_pose[:3] - pose[:3]) < tol_m and np.linalg.norm(s.ee_twist[:3]) < 0.005:
                return
        raise CellError(f"the arm did not reach {np.round(pose[:3], 4).tolist()} within {max_steps} steps")

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)  # a non-finite or far target: the robot refuses it, a fault
        if action.shape != (7,):
            raise ValueError(f"action must have shape (7,) [x, y, z, qw, qx, qy, qz], got {action.shape}")
        report, fault = self._run(action)
        self._steps += 1
        obs, ages = self._observation()
        marks = self.person.poll()
        jammed = self._jammed(obs["ee_wrench"], self.task)
        termination = None
        if fault is not None:
            termination = "fault"
        elif SUCCESS in marks:
            termination = "success"
        elif FAILURE in marks:
            termination = "failure"
        elif jammed:
            termination = "jam"
        elif self._steps >= self.max_steps:
            termination = "timeout"
        info = self._info(termination, bool(report is not None and report.clipped), ages, marks, fault)
        reward = 1.0 if termination == "success" else 0.0
        return obs, reward, termination in ("success", "failure", "jam", "fault"), termination == "timeout", info

    def _info(self, termination, clipped: bool, ages: dict, marks: list, fault: str | None) -> dict:
        return {
            "success": termination == "success",
            "termination": termination,
            "socket_pose": self.socket_pose.copy(),
            "target_clipped": clipped,
            "step": self._steps,
            "frame_age_s": dict(ages),
            "marks": list(marks),
            "fault": fault,
        }

    def episode_log(self) -> dict:
        """``{"frame_age_ms": {camera: [age of each observation's frame since reset, ms]}}`` (policy steps, holds,
        the person's correction and the hand-back alike: every ``step``)."""
        return {"frame_age_ms": {k: list(v) for k, v in self._episode_ages_ms.items()}}

    def insertion_error(self) -> tuple[float, float]:
        """Estimated, not privileged: (depth of the TCP below the socket's top [m], its lateral distance from the
        socket axis [m]) from the measured TCP (the plug tip: Desk's end effector) and this episode's socket pose
        (the nominal one, moved as the person was asked). Off by however far the person placed the socket."""
        with robot_errors("reading the robot state"):
            p = np.asarray(self.robot.read_state().ee_pose[:3], dtype=np.float64)
        p_socket = quat_rotate(quat_conj(self.socket_pose[3:]), p - self.socket_pose[:3])
        return float(-p_socket[2]), float(np.hypot(p_socket[0], p_socket[1]))

    def approach_phase(self, pose: np.ndarray) -> int:
        """PHASE_INSERT within the approach height above the socket and the approach radius of its axis, else
        PHASE_REPOSITION (how a person's correction is split into reposition and insertion)."""
        p = np.asarray(pose, dtype=np.float64)[:3]
        p_socket = quat_rotate(quat_conj(self.socket_pose[3:]), p - self.socket_pose[:3])
        s = self.cfg.socket
        near = np.hypot(p_socket[0], p_socket[1]) <= s.approach_radius_m
        return PHASE_INSERT if near and p_socket[2] <= s.approach_height_m + 1e-9 else PHASE_REPOSITION

    def close(self) -> None:
        self.rig.close()
