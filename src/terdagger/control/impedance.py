"""Cartesian impedance controller (the paper's eq. for ``tau``), pure numpy.

    tau = J^T ( K (x_d - x) + D (xd_dot - x_dot) ) + N^T tau_null + bias

* ``x_d - x`` is ``[p_d - p, log(q_d * conj(q))]`` (position [m], world-frame rotation vector [rad]);
* ``bias`` is what the robot needs on top of the task torque: gravity + Coriolis in simulation
  (MuJoCo's ``qfrc_bias``); on a real FR3 libfranka adds gravity itself and the backend passes Coriolis;
* ``N^T tau_null = (I - J^T (J J^T)^{-1} J) (k_n (q_0 - q) - d_n q_dot)`` keeps the elbow near a posture;
* safety: the commanded target is validated (unit, finite quaternion), clipped to the workspace box and
  approached by a rate-limited reference; the Cartesian wrench is clamped; torques are rate-limited and
  saturated at the FR3 limits; any non-finite input or output puts the controller in a latched fault state in
  which it outputs only ``bias`` (gravity hold) plus joint damping, until ``clear_fault``.

Zero stiffness (``ImpedanceGains.compliant()``) leaves only damping: the arm floats under gravity compensation
and a human (or the scripted corrective expert) can move it, as in the paper's intervention mode.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from terdagger.control import _kernel as _k
from terdagger.geometry import orientation_error, quat_align, quat_exp, quat_mul, validate_pose

FR3_TAU_MAX_NM = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])


class ControllerFault(RuntimeError):
    """Raised by ``set_target`` on invalid input; the controller itself latches faults in ``fault``."""


@dataclass(frozen=True)
class ImpedanceGains:
    """Diagonal Cartesian stiffness ``K`` and damping ``D``: ``[x, y, z, rx, ry, rz]`` in N/m, Nm/rad, N s/m."""

    stiffness: np.ndarray
    damping: np.ndarray

    def __post_init__(self) -> None:
        for name in ("stiffness", "damping"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (6,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"ImpedanceGains.{name} must be 6 finite values >= 0, got {v!r}")
            object.__setattr__(self, name, v)

    @classmethod
    def isotropic(cls, k_trans: float = 2000.0, k_rot: float = 150.0, damping_ratio: float = 1.0) -> "ImpedanceGains":
        """``D = 2 zeta sqrt(K)`` (unit apparent mass, as in Franka's example controller)."""
        K = np.array([k_trans] * 3 + [k_rot] * 3, dtype=np.float64)
        return cls(K, 2.0 * damping_ratio * np.sqrt(K))

    @classmethod
    def compliant(cls, d_trans: float = 10.0, d_rot: float = 1.0) -> "ImpedanceGains":
        """Zero stiffness with light damping: the teach / human-correction mode."""
        return cls(np.zeros(6), np.array([d_trans] * 3 + [d_rot] * 3, dtype=np.float64))


@dataclass(frozen=True)
class SafetyLimits:
    """Limits enforced by the controller (defaults: FR3 torque limits, gentle reference speeds)."""

    tau_max_nm: np.ndarray = field(default_factory=lambda: FR3_TAU_MAX_NM.copy())
    dtau_max_nm_per_step: float = 1.0  # libfranka's torque-rate limit: 1 Nm per 1 ms
    max_force_n: float = 60.0  # clamp on |K e + D e_dot| (translational part)
    max_torque_nm: float = 8.0  # clamp on the rotational part
    max_ref_speed_m_s: float = 0.3  # reference (target) limiting
    max_ref_rot_speed_rad_s: float = 1.5
    workspace_lo_m: np.ndarray = field(default_factory=lambda: np.array([0.2, -0.4, 0.0]))
    workspace_hi_m: np.ndarray = field(default_factory=lambda: np.array([0.8, 0.4, 0.8]))


@dataclass(frozen=True)
class TargetReport:
    """What ``set_target`` did with a commanded pose."""

    target: np.ndarray  # (7,) the target that will be tracked
    clipped: bool  # the position was outside the workspace and was clipped
    requested: np.ndarray  # (7,) as commanded


class CartesianImpedanceController:
    """1 kHz Cartesian impedance law; see the module docstring for the equation and the safety chain.

    The per-step maths runs in ``terdagger.control._kernel.impedance_step`` (numba-compiled when available);
    :func:`reference_torque` below is the same law written plainly in numpy, used by the tests as a reference.
    """

    def __init__(
        self,
        gains: ImpedanceGains | None = None,
        limits: SafetyLimits | None = None,
        q_nullspace: np.ndarray | None = None,
        k_null: float = 10.0,
        d_null: float | None = None,
        dt_s: float = 0.001,
        null_refresh_steps: int = 10,
    ) -> None:
        self.gains = gains or ImpedanceGains.isotropic()
        self.limits = limits or SafetyLimits()
        self.q_nullspace = np.zeros(7) if q_nullspace is None else np.asarray(q_nullspace, dtype=np.float64).copy()
        self.k_null = 0.0 if q_nullspace is None else float(k_null)
        self.d_null = 2.0 * np.sqrt(self.k_null) if d_null is None else float(d_null)
        self.dt_s = float(dt_s)
        self.null_refresh_steps = int(null_refresh_steps)
        self.fault: str | None = None
        self.n_clipped_targets = 0
        self._started = False
        self._buf = np.zeros(_k.BUF_SIZE)
        self._null_proj = np.zeros((7, 7))
        view = lambda name: self._buf[_k.SLICES[name]]  # noqa: E731
        self._target, self._ref, self._ref_vel = view("target"), view("ref"), view("ref_vel")
        self._tau, self._null_state = view("tau"), view("null_state")
        view("q_null")[:] = self.q_nullspace
        self._refresh_params()

    @property
    def target(self) -> np.ndarray | None:
        """The commanded target (7,) being tracked (validated, clipped), or None before the first reset."""
        return self._target.copy() if self._started else None

    @property
    def reference(self) -> np.ndarray | None:
        """The rate-limited reference x_d (7,)."""
        return self._ref.copy() if self._started else None

    @property
    def reference_vel(self) -> np.ndarray:
        return self._ref_vel.copy()

    def _refresh_params(self) -> None:
        L, P = self.limits, self._buf[_k.SLICES["params"]]
        P[_k.P_MAX_FORCE] = L.max_force_n
        P[_k.P_MAX_TORQUE] = L.max_torque_nm
        P[_k.P_REF_SPEED] = L.max_ref_speed_m_s
        P[_k.P_REF_ROT_SPEED] = L.max_ref_rot_speed_rad_s
        P[_k.P_DT] = self.dt_s
        P[_k.P_DTAU] = L.dtau_max_nm_per_step
        P[_k.P_K_NULL] = self.k_null
        P[_k.P_D_NULL] = self.d_null
        P[_k.P_NULL_REFRESH] = self.null_refresh_steps
        self._buf[_k.SLICES["tau_max"]] = L.tau_max_nm
        self._buf[_k.SLICES["K"]] = self.gains.stiffness
        self._buf[_k.SLICES["D"]] = self.gains.damping

    # --- commands -------------------------------------------------------------------------------------------
    def set_gains(self, gains: ImpedanceGains) -> None:
        """Change K and D at run time (e.g. ``ImpedanceGains.compliant()`` for a human correction)."""
        self.gains = gains
        self._buf[_k.SLICES["K"]] = gains.stiffness
        self._buf[_k.SLICES["D"]] = gains.damping

    def set_limits(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self._refresh_params()

    def set_target(self, pose) -> TargetReport:
        """Validate and clip a target pose ``(7,)``; raises ``ValueError`` for NaN or non-unit quaternions.

        Either sign of the quaternion is accepted (``q`` and ``-q`` are the same rotation).
        """
        requested = validate_pose(pose, "target pose")
        if requested.shape != (7,):
            raise ValueError(f"target pose must have shape (7,), got {requested.shape}")
        target = requested.copy()
        target[3:] /= np.linalg.norm(target[3:])
        lo, hi = self.limits.workspace_lo_m, self.limits.workspace_hi_m
        clipped_pos = np.clip(target[:3], lo, hi)
        clipped = bool(np.any(clipped_pos != target[:3]))
        if clipped:
            self.n_clipped_targets += 1
        target[:3] = clipped_pos
        if self._started:
            target[3:] = quat_align(target[3:], self._ref[3:])
            self._target[:] = target
        else:
            self.reset(target)
        return TargetReport(target=target.copy(), clipped=clipped, requested=requested.copy())

    def reset(self, pose: np.ndarray) -> None:
        """Start tracking at ``pose`` (the current TCP pose) with no motion and no fault."""
        pose = validate_pose(pose, "reset pose").copy()
        pose[3:] /= np.linalg.norm(pose[3:])
        self._ref[:] = pose
        self._target[:] = pose
        self._ref_vel[:] = 0.0
        self.fault = None
        self._null_state[:] = 0.0
        self._started = True
        self._refresh_params()

    def clear_fault(self, pose: np.ndarray) -> None:
        self.reset(pose)

    # --- the 1 kHz law ---------------------------------------------------------------------------------------
    def compute(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        pose: np.ndarray,
        J: np.ndarray,
        bias_nm: np.ndarray,
    ) -> np.ndarray:
        """Joint torques ``(7,)`` for one control step (a view, overwritten by the next call).

        q, dq: joint positions [rad] and velocities [rad/s] ``(7,)``; pose: TCP pose ``(7,)``; J: TCP Jacobian
        ``(6, 7)`` (rows v then w, world frame; the TCP twist is ``J dq``); bias_nm ``(7,)`` added as is.
        """
        if not self._started:
            self.reset(pose)
        if self.fault is None:
            status = _k.controller_step(q, dq, pose, J, bias_nm, self._buf, self._null_proj)
            return self.on_status(status, dq, bias_nm)
        return self._fault_torque(dq, bias_nm)

    @property
    def ready_for_kernel(self) -> bool:
        """Started and not faulted: a caller may run ``_kernel.controller_step`` on ``kernel_buffers`` itself
        (the simulator fuses it with its sensing), then hand a non-OK status to :meth:`on_status`."""
        return self._started and self.fault is None

    @property
    def kernel_buffers(self) -> tuple[np.ndarray, np.ndarray]:
        """(packed state/parameter buffer, null-space projector) that ``_kernel.controller_step`` takes."""
        return self._buf, self._null_proj

    def on_status(self, status: int, dq: np.ndarray, bias_nm: np.ndarray) -> np.ndarray:
        """The torque after a kernel step returned ``status``: the law's torque, or the latched stop on fault."""
        if status == _k.STATUS_OK:
            return self._tau
        if self.fault is None:
            self.fault = "non-finite robot state" if status == _k.STATUS_BAD_STATE else "non-finite torque command"
        return self._fault_torque(dq, bias_nm)

    def _fault_torque(self, dq: np.ndarray, bias_nm: np.ndarray) -> np.ndarray:
        """Stop on fault: hold against gravity and damp the joints."""
        tau = np.nan_to_num(bias_nm) - 2.0 * np.nan_to_num(dq)
        self._tau[:] = np.clip(tau, -self.limits.tau_max_nm, self.limits.tau_max_nm)
        return self._tau


def reference_torque(
    target: np.ndarray,
    ref: np.ndarray,
    q: np.ndarray,
    dq: np.ndarray,
    pose: np.ndarray,
    J: np.ndarray,
    bias_nm: np.ndarray,
    gains: ImpedanceGains,
    limits: SafetyLimits,
    dt_s: float,
    q_null: np.ndarray | None = None,
    k_null: float = 0.0,
    d_null: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The controller's first step from reference ``ref``, written plainly (no torque-rate limit, exact null
    space projector). Returns ``(tau, new_ref)``. Used as the independent reference in tests.
    """
    dp = target[:3] - ref[:3]
    dp *= min(1.0, limits.max_ref_speed_m_s * dt_s / max(np.linalg.norm(dp), 1e-300))
    dr = orientation_error(target[3:], ref[3:])
    dr *= min(1.0, limits.max_ref_rot_speed_rad_s * dt_s / max(np.linalg.norm(dr), 1e-300))
    new_ref = np.concatenate([ref[:3] + dp, quat_mul(quat_exp(dr), ref[3:])])
    ref_vel = np.concatenate([dp, dr]) / dt_s
    err = np.concatenate([new_ref[:3] - pose[:3], orientation_error(new_ref[3:], pose[3:])])
    F = gains.stiffness * err + gains.damping * (ref_vel - J @ dq)
    F[:3] *= min(1.0, limits.max_force_n / max(np.linalg.norm(F[:3]), 1e-300))
    F[3:] *= min(1.0, limits.max_torque_nm / max(np.linalg.norm(F[3:]), 1e-300))
    tau = J.T @ F + bias_nm
    if q_null is not None and k_null > 0:
        tau0 = k_null * (q_null - q) - d_null * dq
        tau += (np.eye(len(q)) - J.T @ np.linalg.pinv(J.T)) @ tau0
    return np.clip(tau, -limits.tau_max_nm, limits.tau_max_nm), new_ref
