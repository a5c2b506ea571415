"""``FrankaRobot``: the ``Robot`` interface on a Franka Research 3 through franky-control 2.x.

Control runs in franky's C++ 1 kHz Cartesian impedance loop (``CartesianImpedanceTrackingMotion``) on the
robot's torque interface; Python only streams targets (50 Hz, through :meth:`FrankaRobot.set_target`) and
gains (:meth:`FrankaRobot.set_gains`). The law franky runs each 1 ms (franky 2.0 ``CartesianImpedanceBase``):

    e_p = clip(p - p_d, +/- translational_error_clip)          [m], elementwise, base frame
    e_r = clip(-R log(R^T R_d), +/- rotational_error_clip)     [rad], elementwise, base frame
    F   = -K e - D (J dq - twist_d)                            twist_d = 0 here
    tau = J^T F + N tau_posture + tau_joint_limits + coriolis   (libfranka adds gravity)
    tau rate-limited to +/- max_delta_tau [Nm] per 1 ms against the last commanded torque

with ``K`` and ``D`` moved toward their set values by a first-order filter (``gains_time_constant``).
libfranka then low-pass filters the command (``cutoff_frequency``, 100 Hz). ``terdagger.control`` mirrors this law
for the simulator; both take their parameters from the same ``SafetyLimits`` (``error_clips``, ``checked_gains``).

Frames, units and signs (every conversion is a pure function below, unit-tested on hand-made states):

* pose: ``O_T_EE`` (libfranka: column-major 4x4 of the EE frame in the base frame O; franky: ``Affine``) ->
  ``[x, y, z, qw, qx, qy, qz]`` [m]. The EE frame must be the TCP: configure the end effector in Desk so that
  ``F_T_EE`` ends at the plug tip, or pass ``ne_t_ee`` (NE -> EE, set with ``Robot.set_ee``).
* wrench: libfranka's ``O_F_ext_hat_K`` is the wrench the *robot applies on the environment*, at the stiffness
  frame K, in the base frame (libfranka ``robot_state.h``: "Forces applied by the robot to the environment are
  positive"). The project's ``ee_wrench`` is the wrench the *environment applies on the robot*, at the TCP:
  ``ee_wrench = -O_F_ext_hat_K`` with the moment shifted from K to the EE origin (``EE_T_K`` is the identity
  by default, then only the sign changes). Pressing the tool down on a table gives ``ee_wrench[2] > 0``.
* ``tau_ext_nm = -tau_ext_hat_filtered`` for the same reason, so that ``ee_wrench = pinv(J^T) tau_ext_nm``
  holds as in ``SimRobot``.
* twist: ``J dq`` with ``J = zero_jacobian(EndEffector)`` (rows v then w, base frame) [m/s, rad/s].

Safety before anything is sent (:mod:`terdagger.robots.safety`): every target is validated, clipped to the
workspace box or refused (then the robot holds, ramps down with ``TorqueStopMotion`` and latches a fault), and
the reference sent to franky approaches it at bounded speed. A force reaction (``|f| >= force_stop_n`` on
``O_F_ext_hat_K``) and optional extra reactions replace the tracking motion by ``TorqueStopMotion`` inside the
1 kHz loop. The force reaction is disarmed while every axis is at zero stiffness (a person guides the arm: the
controller then pushes with no stiffness force, whatever the person does is theirs), by switching to a tracking
motion without it; libfranka's collision thresholds and the workspace check stay. A lost connection or a reflex
surfaces as one exception on the next call.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Self

import franky
import numpy as np

from terdagger.control import ImpedanceGains, SafetyLimits, TargetReport
from terdagger.control.impedance import (
    COMPLIANT_DAMPING_FLOOR,
    checked_gains,
    clip_stiffness_for,
    error_clips,
)
from terdagger.geometry import mat_to_quat, quat_align, quat_to_mat
from terdagger.robots.base import Robot, RobotState
from terdagger.robots.safety import REFUSE_OUTSIDE_M, TargetRefused, check_target, rate_limit

log = logging.getLogger(__name__)

FCI_COMMAND_PORT = 1337  # libfranka's TCP command port
QUAT_NOMINAL = np.array([0.0, 1.0, 0.0, 0.0])  # tool z down: observed quaternions are kept on its hemisphere
DEFAULT_FORCE_STOP_N = 50.0


class RobotConnectionError(ConnectionError):
    """The robot cannot be reached, does not answer, or the connection was lost."""


class RobotFaultError(RuntimeError):
    """The robot stopped on its own (reaction, reflex, refused target); ``clear_fault()`` before moving on."""


# --- pure conversions ---------------------------------------------------------------------------------------


def transform_from_franka(t: Any) -> np.ndarray:
    """A homogeneous transform as ``(4, 4)``: from libfranka's column-major 16-vector, a franky ``Affine``
    (its ``.matrix``) or a ``(4, 4)`` array."""
    arr = np.asarray(getattr(t, "matrix", t), dtype=np.float64)
    if arr.shape == (16,):
        return arr.reshape(4, 4, order="F")
    if arr.shape == (4, 4):
        return arr.copy()
    raise ValueError(f"expected a column-major (16,) or a (4, 4) transform, got shape {arr.shape}")


def pose_from_o_t_ee(o_t_ee: Any, quat_ref: np.ndarray = QUAT_NOMINAL) -> np.ndarray:
    """TCP pose ``[x, y, z, qw, qx, qy, qz]`` [m] in the base frame from ``O_T_EE`` (see
    :func:`transform_from_franka`); the quaternion is put on the hemisphere of ``quat_ref``."""
    T = transform_from_franka(o_t_ee)
    return np.concatenate([T[:3, 3], quat_align(mat_to_quat(T[:3, :3]), quat_ref)])


def o_t_ee_from_pose(pose: np.ndarray) -> np.ndarray:
    """The ``(4, 4)`` transform of the EE (TCP) in the base frame for pose ``(7,)``; inverse of
    :func:`pose_from_o_t_ee` up to the quaternion sign."""
    pose = np.asarray(pose, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = quat_to_mat(pose[3:] / np.linalg.norm(pose[3:]))
    T[:3, 3] = pose[:3]
    return T


def wrench_from_o_f_ext_hat_k(o_f_ext_hat_k: np.ndarray, o_t_ee: Any, ee_t_k: Any) -> np.ndarray:
    """``ee_wrench`` ``(6,)`` [N, Nm]: the wrench the environment applies on the robot, at the EE (TCP)
    origin, in the base frame, from libfranka's ``O_F_ext_hat_K`` (robot on environment, at K, base frame).

        f_ee = -f_K,    m_ee = -m_K + (R_O_EE t_EE_K) x f_ee

    (the moment about the EE origin of a force ``f_ee`` acting at K, offset ``R_O_EE t_EE_K`` from the EE).
    """
    w = np.asarray(o_f_ext_hat_k, dtype=np.float64)
    if w.shape != (6,):
        raise ValueError(f"O_F_ext_hat_K must have shape (6,), got {w.shape}")
    R = transform_from_franka(o_t_ee)[:3, :3]
    r_ee_k = R @ transform_from_franka(ee_t_k)[:3, 3]  # EE origin -> K origin, base frame [m]
    f = -w[:3]
    return np.concatenate([f, -w[3:] + np.cross(r_ee_k, f)])


def tau_ext_from_franka(tau_ext_hat_filtered: np.ndarray) -> np.ndarray:
    """External joint torques ``(7,)`` [Nm], project sign: ``J^T`` of the environment-on-robot wrench."""
    return -np.asarray(tau_ext_hat_filtered, dtype=np.float64)


def _seconds(t: Any) -> float:
    return float(t.to_sec()) if hasattr(t, "to_sec") else float(t)


def robot_state_from_franka(
    state: Any, jacobian: np.ndarray, fault: str | None = None, quat_ref: np.ndarray = QUAT_NOMINAL
) -> RobotState:
    """``RobotState`` from a franky/libfranka robot state (or any object with its fields: ``time``, ``q``,
    ``dq``, ``tau_J``, ``tau_ext_hat_filtered``, ``O_T_EE``, ``O_F_ext_hat_K``, ``EE_T_K``) and the EE zero
    Jacobian ``(6, 7)`` at that state (rows v then w, base frame)."""
    o_f_ext_hat_k = np.asarray(state.O_F_ext_hat_K, dtype=np.float64).reshape(6)
    q = np.asarray(state.q, dtype=np.float64).reshape(7)
    dq = np.asarray(state.dq, dtype=np.float64).reshape(7)
    J = np.asarray(jacobian, dtype=np.float64).reshape(6, 7)
    return RobotState(
        time_s=_seconds(state.time),
        q=q.copy(),
        dq=dq.copy(),
        tau_j_nm=np.asarray(state.tau_J, dtype=np.float64).reshape(7).copy(),
        tau_ext_nm=tau_ext_from_franka(np.asarray(state.tau_ext_hat_filtered).reshape(7)),
        ee_pose=pose_from_o_t_ee(state.O_T_EE, quat_ref),
        ee_twist=J @ dq,
        ee_wrench=wrench_from_o_f_ext_hat_k(o_f_ext_hat_k, state.O_T_EE, state.EE_T_K),
        fault=fault,
    )


def force_stop_triggered(o_f_ext_hat_k: np.ndarray, threshold_n: float) -> bool:
    """The force-reaction rule: ``|f| >= threshold_n`` [N] for the force part of ``O_F_ext_hat_K`` (either
    sign convention: only the magnitude counts). :func:`force_stop_condition` is the same rule for franky."""
    f = np.asarray(o_f_ext_hat_k, dtype=np.float64)[:3]
    return bool(np.dot(f, f) >= threshold_n * threshold_n)


def force_reaction_armed(gains: ImpedanceGains) -> bool:
    """Whether the force reaction guards tracking at ``gains``: yes unless every axis has zero stiffness (the
    person guiding the arm at zero stiffness pushes it as firmly as they need; the controller adds no stiffness
    force, libfranka's collision reflexes and the workspace check still act)."""
    return bool(np.any(np.asarray(gains.stiffness) > 0))


def force_stop_condition(threshold_n: float) -> franky.Condition:
    """franky condition ``Fx^2 + Fy^2 + Fz^2 >= threshold_n^2`` (``Measure.FORCE_*`` read O_F_ext_hat_K)."""
    if not np.isfinite(threshold_n) or threshold_n < 0:
        raise ValueError(f"force threshold must be finite and >= 0 N, got {threshold_n}")
    m = franky.Measure
    return m.FORCE_X * m.FORCE_X + m.FORCE_Y * m.FORCE_Y + m.FORCE_Z * m.FORCE_Z >= float(threshold_n) ** 2


def recover_from_errors(robot: Any) -> None:
    """Run libfranka's automatic error recovery on ``robot`` (a ``franky.Robot``: ``recover_from_errors()``,
    ``has_errors``, ``state.current_errors``); raise if it fails or errors remain."""
    try:
        ok = bool(robot.recover_from_errors())
        remaining = bool(robot.has_errors)
    except franky.NetworkException as exc:
        raise RobotConnectionError(f"error recovery failed, no connection to the robot: {exc}") from exc
    except franky.Exception as exc:
        raise RobotFaultError(f"error recovery failed: {exc}") from exc
    if not ok or remaining:
        try:
            errors = str(robot.state.current_errors)
        except franky.Exception:
            errors = "unknown"
        raise RobotFaultError(
            f"error recovery failed, the robot still reports errors: {errors} (check the user stop and Desk)"
        )


# --- connection ---------------------------------------------------------------------------------------------


def _probe(hostname: str, timeout_s: float) -> None:
    """Fail fast when nothing answers on the FCI command port (refused, unreachable, or silent)."""
    try:
        with socket.create_connection((hostname, FCI_COMMAND_PORT), timeout=timeout_s):
            pass
    except ConnectionRefusedError:
        reason = f"connection refused on port {FCI_COMMAND_PORT} (is FCI activated in Desk?)"
    except TimeoutError:
        reason = f"no TCP answer within {timeout_s:.1f} s (cable, IP address, network?)"
    except OSError as exc:
        reason = f"{exc.strerror or exc}"
    else:
        return
    raise RobotConnectionError(f"cannot connect to the Franka robot at {hostname}: {reason}")


def connect(hostname: str, *, realtime: bool = True, timeout_s: float = 3.0) -> franky.Robot:
    """``franky.Robot(hostname)`` within ``timeout_s`` [s], or :class:`RobotConnectionError` with one clear
    message.

    libfranka waits forever for a server that accepts TCP but never answers, so the constructor runs in a
    daemon thread; on a timeout that thread is left behind (it ends when the peer closes the socket).
    """
    t0 = time.monotonic()
    _probe(hostname, timeout_s)
    result: dict[str, Any] = {}
    config = franky.RealtimeConfig.Enforce if realtime else franky.RealtimeConfig.Ignore

    def construct() -> None:
        try:
            result["robot"] = franky.Robot(hostname, realtime_config=config)
        except Exception as exc:  # noqa: BLE001 - any failure is handed to the caller's thread
            result["error"] = exc

    thread = threading.Thread(target=construct, name=f"franky-connect-{hostname}", daemon=True)
    thread.start()
    thread.join(max(0.5, timeout_s - (time.monotonic() - t0)))
    if thread.is_alive():
        raise RobotConnectionError(
            f"cannot connect to the Franka robot at {hostname}: no libfranka handshake within {timeout_s:.1f} s"
        )
    if "error" in result:
        exc = result["error"]
        if isinstance(exc, franky.RealtimeException):
            raise RobotConnectionError(
                f"cannot connect to the Franka robot at {hostname}: {exc} (run on a PREEMPT_RT kernel with "
                "realtime permissions, or realtime=False for a simulator)"
            ) from exc
        raise RobotConnectionError(f"cannot connect to the Franka robot at {hostname}: {exc}") from exc
    return result["robot"]


# --- the robot ----------------------------------------------------------------------------------------------


class _ReactionFlag:
    """Reaction callback ``(state, rel_time, abs_time)``: records which reaction fired (franky runs it on a
    non-real-time thread, possibly late). Holds the robot weakly: franky keeps reactions alive in C++."""

    def __init__(self, robot: FrankaRobot, name: str) -> None:
        self._robot = weakref.ref(robot)
        self._name = name

    def __call__(self, _state: Any, _rel_time: Any, _abs_time: Any) -> None:
        robot = self._robot()
        if robot is not None:
            robot._on_reaction(self._name)


@dataclass(frozen=True)
class CollisionThresholds:
    """libfranka collision behaviour: external joint torques [Nm] (7) and Cartesian wrench [N, Nm] (6) above
    ``lower_*`` set the contact flags, above ``upper_*`` trigger a reflex that aborts the motion. The upper
    force limit sits above ``SafetyLimits.max_force_n`` (60 N) and the force reaction (50 N): those act
    first."""

    lower_torque_nm: np.ndarray = field(default_factory=lambda: np.array([20.0] * 4 + [10.0] * 3))
    upper_torque_nm: np.ndarray = field(default_factory=lambda: np.array([60.0] * 4 + [20.0] * 3))
    lower_force_n: np.ndarray = field(default_factory=lambda: np.array([30.0] * 3 + [10.0] * 3))
    upper_force_n: np.ndarray = field(default_factory=lambda: np.array([80.0] * 3 + [20.0] * 3))


class FrankaRobot(Robot):
    """An FR3 behind the ``Robot`` interface (see the module docstring for the law, frames and safety chain).

    Lifecycle: the constructor connects, recovers from errors and sets the collision thresholds; :meth:`start`
    (also entered by the context manager, and by the first :meth:`set_target`) starts tracking at the current
    pose; :meth:`stop` ramps down and leaves the arm at rest (held by the robot in idle); :meth:`clear_fault`
    recovers after a fault; :meth:`close` stops. Exceptions: :class:`RobotConnectionError` (unreachable or
    lost), :class:`RobotFaultError` (stopped by a reaction, reflex or refused target), :class:`TargetRefused`.

    Gains: ``ImpedanceGains`` map to diagonal ``K`` and ``D``; damping is always passed explicitly (franky
    would otherwise track ``2 sqrt(K)``, i.e. zero at ``K = 0``) and axes with zero stiffness get at least
    ``compliant_damping_floor``. The error clips are fixed per motion from ``clip_stiffness`` (default: the
    initial gains, or ``ImpedanceGains.isotropic()`` when those are compliant): ``translational_error_clip =
    max_force_n / K`` and ``rotational_error_clip = max_torque_nm / K_rot`` per axis, so the stiffness force
    on each axis stays below ``max_force_n`` (60 N) / ``max_torque_nm`` for every ``K <= clip_stiffness``;
    gains above ``clip_stiffness`` are refused.
    """

    control_dt_s: float = 0.001

    def __init__(
        self,
        hostname: str,
        gains: ImpedanceGains | None = None,
        limits: SafetyLimits | None = None,
        *,
        realtime: bool = True,
        connect_timeout_s: float = 3.0,
        clip_stiffness: np.ndarray | None = None,
        compliant_damping_floor: tuple[float, float] = COMPLIANT_DAMPING_FLOOR,
        force_stop_n: float | None = DEFAULT_FORCE_STOP_N,
        collision: CollisionThresholds | None = None,
        q_nullspace: np.ndarray | None = None,
        k_null: float = 10.0,
        gains_time_constant_s: float | None = None,
        reference_period_s: float | None = None,
        refuse_outside_m: float = REFUSE_OUTSIDE_M,
        ne_t_ee: np.ndarray | None = None,
        quat_ref: np.ndarray | None = None,
        stop_timeout_s: float = 4.0,
        stale_state_s: float = 0.5,
        hold_timeout_s: float = 1.0,
        rest_speed_m_s: float = 0.005,
        rest_rot_speed_rad_s: float = 0.05,
    ) -> None:
        """Connect to the robot at ``hostname`` (the FCI address of the control box).

        Args (units in the names; times are robot time unless noted):
            gains, limits: initial impedance gains (default ``ImpedanceGains.isotropic()``) and the project's
                ``SafetyLimits`` (workspace box, rate limits, ``max_force_n``, ``max_torque_nm``, dtau).
            realtime: ``RealtimeConfig.Enforce`` (a real arm) or ``Ignore`` (a simulator).
            connect_timeout_s: wall-clock bound on connecting.
            clip_stiffness: ``(6,)`` stiffness the error clips are computed for (see the class docstring).
            compliant_damping_floor: (N s/m, Nm s/rad) minimum damping on axes with zero stiffness.
            force_stop_n: force-reaction threshold on ``|f|`` of ``O_F_ext_hat_K`` (None: no reaction; disarmed
                while every axis is at zero stiffness, see :meth:`set_gains`).
            collision: libfranka collision thresholds.
            q_nullspace, k_null: posture task (joint target [rad], stiffness [Nm/rad], damping
                ``2 sqrt(k_null)``) in the null space, as in ``SimRobot``; None: no posture task.
            gains_time_constant_s: franky's first-order blend of gain changes (default
                ``limits.gains_time_constant_s``).
            reference_period_s: wall-clock period of the reference update inside :meth:`run` (default
                ``limits.reference_period_s``).
            refuse_outside_m: refuse targets farther than this outside the workspace box.
            ne_t_ee: ``(4, 4)`` or column-major ``(16,)`` NE -> EE transform to set (EE = TCP), or None.
            quat_ref: observed quaternions are put on this quaternion's hemisphere (default tool down).
            stop_timeout_s: bound on waiting for a stop ramp to finish.
            stale_state_s: wall-clock time without a new robot state after which the connection is lost.
            hold_timeout_s: bound on holding before the ramp-down of a stop.
            rest_speed_m_s, rest_rot_speed_rad_s: TCP speed counted as at rest.
        """
        self.hostname = hostname
        self.limits = limits or SafetyLimits()
        self.quat_ref = QUAT_NOMINAL.copy() if quat_ref is None else np.asarray(quat_ref, dtype=np.float64)
        self.compliant_damping_floor = (float(compliant_damping_floor[0]), float(compliant_damping_floor[1]))
        if force_stop_n is not None:
            force_stop_condition(force_stop_n)  # validates
        self.force_stop_n = force_stop_n
        self.q_nullspace = None if q_nullspace is None else np.asarray(q_nullspace, dtype=float).reshape(7)
        self.k_null = float(k_null)
        L = self.limits
        self.gains_time_constant_s = float(
            L.gains_time_constant_s if gains_time_constant_s is None else gains_time_constant_s
        )
        self.reference_period_s = float(L.reference_period_s if reference_period_s is None else reference_period_s)
        self.refuse_outside_m = float(refuse_outside_m)
        self.stop_timeout_s = float(stop_timeout_s)
        self.stale_state_s = float(stale_state_s)
        self.hold_timeout_s = float(hold_timeout_s)
        self.rest_speed_m_s = float(rest_speed_m_s)
        self.rest_rot_speed_rad_s = float(rest_rot_speed_rad_s)
        gains = gains or ImpedanceGains.isotropic()
        if clip_stiffness is None:
            clip_stiffness = clip_stiffness_for(gains)
        self.clip_stiffness = np.asarray(clip_stiffness, dtype=np.float64).reshape(6).copy()
        self.translational_error_clip_m, self.rotational_error_clip_rad = error_clips(self.limits, self.clip_stiffness)
        self.gains = self._checked_gains(gains)
        self.n_clipped_targets = 0
        self.n_refused_targets = 0
        self._fault: str | None = None
        self._lost = False
        self._tracking = False
        self._motion: franky.CartesianImpedanceTrackingMotion | None = None
        self._force_armed = False  # the running motion has the force reaction
        self._stop_reactions: dict[str, franky.Condition] = {}
        self._reaction_fired: str | None = None
        self._target = np.zeros(7)
        self._reference = np.zeros(7)
        self._reference_ms = 0
        self._state_ms = -1
        self._state_wall = 0.0

        self._robot = connect(hostname, realtime=realtime, timeout_s=connect_timeout_s)
        recover_from_errors(self._robot)
        c = collision or CollisionThresholds()
        try:
            self._robot.set_collision_behavior(c.lower_torque_nm, c.upper_torque_nm, c.lower_force_n, c.upper_force_n)
            if ne_t_ee is not None:
                self._set_ee(transform_from_franka(ne_t_ee))
        except franky.NetworkException as exc:
            raise RobotConnectionError(f"connection to the robot at {hostname} lost: {exc}") from exc

    # --- state ----------------------------------------------------------------------------------------------
    @property
    def fault(self) -> str | None:
        """Why the robot stopped on its own (latched until :meth:`clear_fault`), or None."""
        self._poll(raise_on_fault=False)
        return self._fault

    @property
    def tracking(self) -> bool:
        """True while the impedance tracking motion runs."""
        self._poll(raise_on_fault=False)
        return self._tracking

    @property
    def target(self) -> np.ndarray:
        """The (clipped) target pose ``(7,)`` the reference approaches."""
        return self._target.copy()

    @property
    def reference(self) -> np.ndarray:
        """The rate-limited reference pose ``(7,)`` last sent to franky."""
        return self._reference.copy()

    @property
    def franky_robot(self) -> franky.Robot:
        """The underlying ``franky.Robot`` (for cell-specific calls: load, gripper hand-over, Desk)."""
        return self._robot

    def commanded_gains(self) -> ImpedanceGains | None:
        """The gains franky's loop is moving toward (diagonals of its ``K`` and ``D``; unset damping means
        franky's critical ``2 sqrt(K)``), or None when not tracking."""
        if self._motion is None:
            return None
        g = self._motion.get_gains()
        K = np.diag(np.asarray(g.stiffness)).copy()
        D = 2.0 * np.sqrt(np.maximum(K, 0.0)) if g.damping is None else np.diag(np.asarray(g.damping)).copy()
        return ImpedanceGains(K, D)

    def read_state(self) -> RobotState:
        self._poll(raise_on_fault=False)
        self._raise_if_lost()
        state = self._franky_state()
        try:
            J = self._robot.model.zero_jacobian(franky.Frame.EndEffector, state)
        except franky.Exception as exc:
            raise RobotFaultError(f"cannot evaluate the robot model: {exc}") from exc
        return robot_state_from_franka(state, J, fault=self._fault, quat_ref=self.quat_ref)

    def measured_pose(self) -> np.ndarray:
        """The measured TCP pose ``(7,)`` (``O_T_EE``)."""
        self._raise_if_lost()
        return pose_from_o_t_ee(self._franky_state().O_T_EE, self.quat_ref)

    # --- commands -------------------------------------------------------------------------------------------
    def start(self, stop_reactions: Mapping[str, franky.Condition] | None = None) -> None:
        """Start impedance tracking at the measured pose. ``stop_reactions`` (name -> franky condition) add
        reactions that, like the force reaction, replace the tracking by ``TorqueStopMotion`` in the 1 kHz
        loop and latch a fault naming them (e.g. ``{"timeout": franky.Measure.REL_TIME > 30.0}``); they stay
        with this tracking (a switch of the force reaction, see :meth:`set_gains`, restarts their ``REL_TIME``)."""
        self._poll(raise_on_fault=True)
        if self._tracking:
            return
        self._join_motion()
        if self._robot.has_errors:
            errors = self._robot.state.current_errors
            raise RobotFaultError(f"the robot reports errors: {errors}; call clear_fault()")
        self._stop_reactions = dict(stop_reactions or {})
        pose = self.measured_pose()
        self._reaction_fired = None
        motion, armed = self._tracking_motion(pose, self.gains, self.gains)
        self._target = pose.copy()
        self._reference = pose.copy()
        state_ms = self._franky_state().time.to_msec()
        self._reference_ms = state_ms
        self._move(motion, "cannot start tracking")
        self._motion, self._force_armed = motion, armed
        self._tracking = True
        self._state_ms, self._state_wall = state_ms, time.monotonic()
        self._wait_until_running()

    def _tracking_motion(
        self, pose: np.ndarray, start: ImpedanceGains, gains: ImpedanceGains
    ) -> tuple[franky.CartesianImpedanceTrackingMotion, bool]:
        """franky's tracking motion at ``pose`` (7,): it starts from ``start``'s isotropic stiffness (franky's
        constructor, with its critical damping) and blends toward ``gains``; with the force reaction unless
        ``gains`` are compliant (:func:`force_reaction_armed`), and the extra stop reactions. Returns it and
        whether the force reaction is armed."""
        kwargs: dict[str, Any] = {}
        if self.q_nullspace is not None and self.k_null > 0:
            d_null = 2.0 * np.sqrt(self.k_null)
            kwargs["posture_task"] = franky.PostureTask(self.q_nullspace, self.k_null, d_null)
        motion = franky.CartesianImpedanceTrackingMotion(
            translational_stiffness=float(start.stiffness[0]),
            rotational_stiffness=float(start.stiffness[3]),
            max_delta_tau=float(self.limits.dtau_max_nm_per_step),
            lower_joint_limits=self.limits.q_min_rad,
            upper_joint_limits=self.limits.q_max_rad,
            joint_limit_activation_distance=float(self.limits.joint_limit_activation_rad),
            joint_limit_stiffness=float(self.limits.joint_limit_stiffness_nm),
            joint_limit_damping=float(self.limits.joint_limit_damping_nm_s_rad),
            joint_limit_max_torque=float(self.limits.joint_limit_max_torque_nm),
            translational_error_clip=self.translational_error_clip_m,
            rotational_error_clip=self.rotational_error_clip_rad,
            gains_time_constant=self.gains_time_constant_s,
            **kwargs,
        )
        motion.set_gains(self._franky_gains(gains))
        motion.set_reference(franky.CartesianReference(target=franky.Affine(o_t_ee_from_pose(pose))))
        reactions: dict[str, franky.Condition] = {}
        if self.force_stop_n is not None and force_reaction_armed(gains):
            reactions["force"] = force_stop_condition(self.force_stop_n)
        armed = "force" in reactions
        reactions.update(self._stop_reactions)
        for name, condition in reactions.items():
            reaction = franky.TorqueReaction(condition, franky.TorqueStopMotion())
            reaction.register_callback(_ReactionFlag(self, name))
            motion.add_reaction(reaction)
        return motion, armed

    def _move(self, motion: franky.BaseTorqueMotion, what: str) -> None:
        """``robot.move(motion)`` asynchronously (it takes over from a running motion in the 1 kHz loop)."""
        try:
            self._robot.move(motion, asynchronous=True, cutoff_frequency=float(self.limits.torque_cutoff_hz))
        except franky.NetworkException as exc:
            self._on_lost(exc)
            raise RobotConnectionError(self._fault) from exc
        except franky.Exception as exc:
            self._fault = f"{what}: {exc}"
            raise RobotFaultError(self._fault) from exc

    def set_target(self, pose: np.ndarray) -> TargetReport:
        """Check ``pose`` (7,) (see :mod:`terdagger.robots.safety`) and track it; starts tracking if stopped.

        A refused target raises :class:`TargetRefused` after the robot holds its measured pose and ramps down
        (fault latched). Clipped targets are counted in ``n_clipped_targets``.
        """
        self._poll(raise_on_fault=True)
        try:
            checked = check_target(pose, self.limits, self.refuse_outside_m)
        except TargetRefused as exc:
            self.n_refused_targets += 1
            self._halt(f"refused target: {exc}")
            raise
        if checked.clipped:
            self.n_clipped_targets += 1
        if not self._tracking:
            self.start()
        target = checked.target.copy()
        target[3:] = quat_align(target[3:], self._reference[3:])
        self._target = target
        self._advance_reference()
        return TargetReport(
            target=target.copy(), clipped=checked.clipped, requested=np.asarray(pose, dtype=np.float64).copy()
        )

    def set_gains(self, gains: ImpedanceGains) -> None:
        """Change ``K`` and ``D`` (franky blends them with ``gains_time_constant_s``). Leaving zero stiffness
        on any axis first re-anchors target and reference at the measured pose, so the arm stays where the
        person left it instead of springing back to an old target.

        Going to zero stiffness on every axis disarms the force reaction, and leaving it arms it again
        (:func:`force_reaction_armed`): franky's reactions are fixed per motion, so tracking goes on in a new
        motion at the measured pose (it takes over in the 1 kHz loop, from the old gains' isotropic stiffness
        blending toward the new gains; its damping starts at ``2 sqrt(K_old)``)."""
        new = self._checked_gains(gains)
        leaving_compliant = bool(np.any((self.gains.stiffness == 0) & (new.stiffness > 0)))
        self._poll(raise_on_fault=True)
        old, self.gains = self.gains, new
        if not self._tracking or self._motion is None:
            return
        if self.force_stop_n is not None and force_reaction_armed(new) != self._force_armed:
            pose = self.measured_pose()
            motion, armed = self._tracking_motion(pose, old, new)
            self._target, self._reference = pose.copy(), pose.copy()
            self._reference_ms = self._state_ms
            self._move(motion, "cannot switch the tracking motion")
            self._motion, self._force_armed = motion, armed
            return
        if leaving_compliant:
            pose = self.measured_pose()
            self._target, self._reference = pose.copy(), pose.copy()
            self._reference_ms = self._state_ms
            self._send_reference(pose)
        self._motion.set_gains(self._franky_gains(new))

    def run(self, duration_s: float) -> None:
        """Let the 1 kHz loop run for ``duration_s`` [s] of robot time (``RobotState.time``, the real-time
        clock of the arm or of a simulator), moving the reference toward the target every
        ``reference_period_s``. Raises on a fault or a lost connection; stops the robot on KeyboardInterrupt.
        A simulator slower than real time makes this take longer in wall time; a stalled clock raises."""
        try:
            self._poll(raise_on_fault=True)
            end_ms = self._robot_time_ms() + 1000.0 * float(duration_s)
            while True:
                self._poll(raise_on_fault=True)
                if self._tracking:
                    self._advance_reference()
                remaining_s = (end_ms - self._robot_time_ms()) / 1000.0
                if remaining_s <= 0:
                    return
                time.sleep(min(self.reference_period_s, remaining_s))
        except KeyboardInterrupt:
            log.warning("interrupted: stopping the robot")
            self.stop()
            raise

    def stop(self) -> None:
        """Hold the measured pose until the TCP rests, ramp the torque down with ``TorqueStopMotion`` and wait
        for it (at most ``stop_timeout_s``); the robot then holds the arm in idle. Not a fault: tracking can
        start again."""
        if self._lost:
            self._tracking = False
            return
        self._poll(raise_on_fault=False)
        if self._tracking:
            self._hold_and_ramp_down()
        self._join_motion()

    def clear_fault(self) -> None:
        """After a fault: wait for the stop to finish, run the robot's error recovery, clear the latch."""
        if self._lost:
            raise RobotConnectionError(f"{self._fault}; create a new FrankaRobot to reconnect")
        self._join_motion()
        if self._lost:  # the robot stopped answering while the stop ramp was waited for
            raise RobotConnectionError(f"{self._fault}; create a new FrankaRobot to reconnect")
        recover_from_errors(self._robot)
        self._fault = None
        self._reaction_fired = None

    def close(self) -> None:
        """Stop (ramp down) and release the motion; the connection closes with the object."""
        try:
            self.stop()
        finally:
            self._motion = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> Literal[False]:
        try:
            self.close()
        except (RobotConnectionError, RobotFaultError):
            if exc_type is None:
                raise
        return False

    # --- internals ------------------------------------------------------------------------------------------
    def _set_ee(self, ne_t_ee: np.ndarray) -> None:
        """``set_ee``, then wait until the robot's state reports the new ``NE_T_EE``: the first state after the
        command was made before it (measured on franky-sim), so ``O_T_EE`` would still be the old TCP."""
        self._robot.set_ee(ne_t_ee.flatten(order="F").tolist())

        def reported() -> bool:
            return bool(np.allclose(transform_from_franka(self._franky_state().NE_T_EE), ne_t_ee, atol=1e-6))

        if not self._wait_robot_time(self.stale_state_s, reported):
            raise RobotConnectionError(f"the robot at {self.hostname} did not report the new NE_T_EE after set_ee")

    def _checked_gains(self, gains: ImpedanceGains) -> ImpedanceGains:
        return checked_gains(gains, self.clip_stiffness, self.compliant_damping_floor)

    @staticmethod
    def _franky_gains(gains: ImpedanceGains) -> franky.CartesianImpedanceGains:
        return franky.CartesianImpedanceGains.diagonal(gains.stiffness, gains.damping)

    def _on_reaction(self, name: str) -> None:
        if self._reaction_fired is None:
            self._reaction_fired = name

    def _on_lost(self, cause: object) -> None:
        self._lost = True
        self._tracking = False
        self._fault = f"connection to the robot at {self.hostname} lost: {cause}"

    def _raise_if_lost(self) -> None:
        if self._lost:
            raise RobotConnectionError(self._fault)

    def _franky_state(self) -> Any:
        try:
            return self._robot.state
        except franky.NetworkException as exc:
            self._on_lost(exc)
            raise RobotConnectionError(self._fault) from exc

    def _poll(self, raise_on_fault: bool) -> None:
        """Notice a tracking motion that ended or was replaced by a reaction; latch the reason."""
        if self._tracking and not self._lost:
            reason = None
            if self._reaction_fired is not None:
                reason = self._reaction_reason(self._reaction_fired)
            elif not self._robot.is_in_control:
                reason = self._ended_reason()
            else:
                try:
                    state = self._robot.state
                except franky.NetworkException as exc:
                    self._on_lost(exc)
                else:
                    self._check_fresh(state)
                    if (
                        not self._lost
                        and self.force_stop_n is not None
                        and self._force_armed
                        and force_stop_triggered(np.asarray(state.O_F_ext_hat_K), self.force_stop_n)
                    ):
                        reason = self._reaction_reason("force")
            if reason is not None:
                self._tracking = False
                if self._fault is None:
                    self._fault = reason
        if raise_on_fault and self._fault is not None:
            if self._lost:
                raise RobotConnectionError(self._fault)
            raise RobotFaultError(f"{self._fault} (call clear_fault() to go on)")

    def _check_fresh(self, state: Any) -> None:
        """Declare the connection lost when the control loop's state stops advancing for ``stale_state_s``:
        libfranka itself may block on a dead peer (e.g. waiting for a motion to start) and never report it."""
        now = time.monotonic()
        ms = state.time.to_msec()
        if ms != self._state_ms:
            self._state_ms, self._state_wall = ms, now
        elif now - self._state_wall > self.stale_state_s:
            self._on_lost(f"no new robot state for {now - self._state_wall:.2f} s")

    def _wait_until_running(self) -> None:
        """After ``move``: return once the control loop delivers fresh states; raise if it never does."""
        start_ms = self._state_ms
        while self._state_ms == start_ms:
            self._poll(raise_on_fault=True)
            if not self._tracking:
                return
            time.sleep(0.002)

    def _reaction_reason(self, name: str) -> str:
        if name == "force":
            return f"force reaction: |f| >= {self.force_stop_n:.1f} N on O_F_ext_hat_K, stopped (TorqueStop)"
        return f"'{name}' reaction fired, stopped (TorqueStopMotion)"

    def _ended_reason(self) -> str | None:
        try:
            self._robot.join_motion(timeout=1.0)
        except franky.NetworkException as exc:
            self._on_lost(exc)
            return self._fault
        except franky.Exception as exc:
            return f"control stopped by the robot: {exc}"
        if self._reaction_fired is not None:
            return self._reaction_reason(self._reaction_fired)
        return "the tracking motion ended without a stop command (a reaction fired)"

    def _send_reference(self, pose: np.ndarray) -> None:
        assert self._motion is not None
        self._motion.set_reference(franky.CartesianReference(target=franky.Affine(o_t_ee_from_pose(pose))))

    def _robot_time_ms(self) -> int:
        """The robot clock [ms]: the last state seen by :meth:`_poll` while tracking, else a fresh read."""
        if self._tracking and self._state_ms >= 0:
            return self._state_ms
        return self._franky_state().time.to_msec()

    def _advance_reference(self) -> None:
        """Move the reference toward the target by the rate limits over the robot time since the last move
        (at most ``5 reference_period_s``, so a late call never makes a jump)."""
        now_ms = self._state_ms
        dt = min(max(now_ms - self._reference_ms, 0) / 1000.0, 5.0 * self.reference_period_s)
        self._reference_ms = now_ms
        L = self.limits
        new = rate_limit(self._reference, self._target, dt, L.max_ref_speed_m_s, L.max_ref_rot_speed_rad_s)
        if not np.array_equal(new, self._reference):
            self._reference = new
            self._send_reference(new)

    def _hold_and_ramp_down(self) -> None:
        """Reference := measured pose and wait (at most ``hold_timeout_s``) until the impedance law has
        brought the TCP to rest, then queue ``TorqueStopMotion`` (it takes over in the 1 kHz loop and ramps
        the torque into joint damping). Ramping down straight from a moving arm lets it coast: the stop
        motion starts from the last, accelerating torque and its default joint damping (14 Nm s/rad) is
        light."""
        try:
            if not self._tracking or self._motion is None or not self._robot.is_in_control:
                return
            pose = self.measured_pose()
            self._target, self._reference = pose.copy(), pose.copy()
            self._send_reference(pose)
            self._wait_robot_time(self.hold_timeout_s, self._held)
            if not self._tracking or self._lost:
                return  # a reaction's stop motion or the robot ended the loop
            self._robot.move(franky.TorqueStopMotion(), asynchronous=True)
        except RobotConnectionError:
            pass
        except franky.NetworkException as exc:
            self._on_lost(exc)
        except franky.Exception as exc:
            log.warning("stop motion not accepted (%s); the control loop has already ended", exc)
        finally:
            self._tracking = False

    def _held(self) -> bool:
        """The hold is over: the loop ended (reaction, robot) or the TCP rests."""
        self._poll(raise_on_fault=False)
        return not self._tracking or self._lost or self._tcp_at_rest()

    def _wait_robot_time(self, duration_s: float, done: Callable[[], bool]) -> bool:
        """Poll ``done()`` every 5 ms: True once it holds; False after ``duration_s`` of robot time or when
        the robot clock stalls for ``stale_state_s`` (which marks the connection lost)."""
        t0_ms = last_ms = self._franky_state().time.to_msec()
        last_wall = time.monotonic()
        while not done():
            ms = self._franky_state().time.to_msec()
            now = time.monotonic()
            if ms != last_ms:
                last_ms, last_wall = ms, now
            elif now - last_wall > self.stale_state_s:
                self._on_lost(f"no new robot state for {now - last_wall:.2f} s")
                return False
            if ms - t0_ms >= 1000.0 * duration_s:
                return False
            time.sleep(0.005)
        return True

    def _tcp_at_rest(self) -> bool:
        """TCP speed below ``rest_speed_m_s`` and ``rest_rot_speed_rad_s`` (null-space motion not counted)."""
        state = self._robot.state
        J = np.asarray(self._robot.model.zero_jacobian(franky.Frame.EndEffector, state))
        twist = J @ np.asarray(state.dq).reshape(7)
        v, w = np.linalg.norm(twist[:3]), np.linalg.norm(twist[3:])
        return bool(v < self.rest_speed_m_s and w < self.rest_rot_speed_rad_s)

    def _halt(self, reason: str) -> None:
        """Latch ``reason``, hold and ramp down (the stop ramp is joined by the next blocking call)."""
        if self._fault is None:
            self._fault = reason
        if not self._lost:
            self._hold_and_ramp_down()

    def _motion_finished(self) -> bool:
        """No motion runs (raises the exception that ended the last one, as ``join_motion`` does)."""
        return bool(self._robot.join_motion(timeout=0.0))

    def _join_motion(self) -> None:
        """Wait (at most ``stop_timeout_s`` of robot time) for a running motion, e.g. a stop ramp, to finish;
        record what ended it."""
        if self._lost:
            return
        try:
            finished = self._wait_robot_time(self.stop_timeout_s, self._motion_finished)
        except (RobotConnectionError, franky.NetworkException) as exc:
            if not self._lost:
                self._on_lost(exc)
            return
        except franky.ControlException as exc:
            if "preempted" not in str(exc) and self._fault is None:
                self._fault = f"control stopped by the robot: {exc}"
            finished = True
        if not finished and not self._lost:
            log.error("the robot did not come to rest within %.1f s", self.stop_timeout_s)
            if self._fault is None:
                self._fault = f"the stop ramp did not finish within {self.stop_timeout_s:.1f} s"
        self._tracking = False
        self._motion = None
