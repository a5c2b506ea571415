"""``SimRobot``: the FR3 in MuJoCo behind the ``Robot`` interface, with the 1 kHz impedance loop.

One control step (1 ms):
    mj_step1                       positions, velocities, Jacobians, bias forces of the current state
    tau_ext  <- contact-only joint torques (last solver result) -> joint-torque sensor -> estimator filter
    g, c     <- qfrc_bias split into gravity and Coriolis (the law filters the torque without gravity)
    tau      <- controller.compute(q, dq, x, J, c, g)
    mj_step2                       constraint solve and integration with ctrl = tau
The middle two lines run as one compiled call (``terdagger.sim._step``) whenever nothing unusual is going
on (no hand, no active joint limit, no joint friction, controller running): same functions, same results,
about half the overhead over a bare ``mj_step``.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from terdagger.control import CartesianImpedanceController, ImpedanceGains, SafetyLimits, TargetReport, WrenchEstimator
from terdagger.control._kernel import gravity_torque, pose_from_site, within_open_range
from terdagger.geometry import validate_pose
from terdagger.robots.base import Robot, RobotState
from terdagger.robots.safety import REFUSE_OUTSIDE_M, TargetRefused, check_target
from terdagger.sim._step import STATUS_OUTSIDE_RANGE, pack_constants, sense_and_control
from terdagger.sim.sensors import JointTorqueSensor

N_ARM = 7
# the constraint rows a contact makes (mujoco 4.2 adds a capstan-friction type after them, so no ordering is assumed)
_CONTACT_TYPES = np.array(
    [
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS),
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL),
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC),
    ]
)


_UNSTABLE_WARNINGS = (
    ("qpos", int(mujoco.mjtWarning.mjWARN_BADQPOS)),
    ("qvel", int(mujoco.mjtWarning.mjWARN_BADQVEL)),
    ("qacc", int(mujoco.mjtWarning.mjWARN_BADQACC)),
)


class SimRobot(Robot):
    def __init__(
        self,
        model: mujoco.MjModel,
        gains: ImpedanceGains | None = None,
        limits: SafetyLimits | None = None,
        torque_sensor: JointTorqueSensor | None = None,
        filter_hz: float = 30.0,
        q_nullspace: np.ndarray | None = None,
        quat_ref: np.ndarray | None = None,
        refuse_outside_m: float = REFUSE_OUTSIDE_M,
    ) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.control_dt_s = float(model.opt.timestep)
        self.controller = CartesianImpedanceController(gains, limits, q_nullspace=q_nullspace, dt_s=self.control_dt_s)
        self.estimator = WrenchEstimator(N_ARM, self.control_dt_s, filter_hz)
        self.tcp_site = model.site("tcp").id
        self.quat_ref = np.array([0.0, 1.0, 0.0, 0.0]) if quat_ref is None else np.asarray(quat_ref, dtype=float)
        self.refuse_outside_m = float(refuse_outside_m)
        self.n_clipped_targets = 0
        self.n_refused_targets = 0
        if model.nv != N_ARM:
            raise ValueError(f"SimRobot expects a model with exactly {N_ARM} dofs (the arm), got nv={model.nv}")
        self._J = np.zeros((6, N_ARM))
        self._jacp, self._jacr = self._J[:3], self._J[3:]  # mj_jacSite writes straight into J
        self._quat = np.zeros(4)
        self._pose = np.zeros(7)
        self._zeros = np.zeros(N_ARM)
        # optional 1 kHz external wrench source (a simulated human hand), see set_hand
        self.hand: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
        try:
            self._hand_body = model.body("plug").id  # where a hand pushes
        except KeyError:
            self._hand_body = model.body(model.site_bodyid[self.tcp_site]).id
        self._qfrc_hand = np.zeros(model.nv)
        self._q_lo, self._q_hi = model.jnt_range[:N_ARM, 0].copy(), model.jnt_range[:N_ARM, 1].copy()
        self._has_dof_friction = bool(np.any(model.dof_frictionloss > 0))
        # gravity of the bias force: the bodies each hinge moves (its body's subtree), their masses, the gravity
        if not np.all(model.jnt_type[:N_ARM] == mujoco.mjtJoint.mjJNT_HINGE):
            raise ValueError("SimRobot expects the arm's 7 joints to be hinges")
        self._subtree = np.zeros((N_ARM, model.nbody))
        for i in range(N_ARM):
            jb = model.jnt_bodyid[i]
            for b in range(model.nbody):
                a = b
                while a != 0 and a != jb:
                    a = model.body_parentid[a]
                self._subtree[i, b] = float(a == jb)
        self._body_mass = model.body_mass.copy()
        self._gvec = model.opt.gravity.copy()
        if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY:
            self._gvec[:] = 0.0
        self._gravity, self._coriolis = np.zeros(N_ARM), np.zeros(N_ARM)
        self._tau_reading = np.zeros(N_ARM)
        self._no_noise = np.zeros((2, 1, N_ARM))
        self._no_bias = np.zeros(N_ARM)
        self.sensor = torque_sensor  # sets the fused step's constants
        self._bind_views()

    @property
    def sensor(self) -> JointTorqueSensor | None:
        """The joint-torque sensor model between the contact torques and the estimator (None: ideal)."""
        return self._sensor

    @sensor.setter
    def sensor(self, sensor: JointTorqueSensor | None) -> None:
        self._sensor = sensor
        params = (0.0, 0.0, 0.0) if sensor is None else (sensor.noise_std_nm, sensor.drift_nm, sensor.bias_max_nm)
        self._consts = pack_constants(self.quat_ref, self._q_lo, self._q_hi, *params, self.estimator.alpha)

    def _bind_views(self) -> None:
        """Cache numpy views of fixed-size MjData fields (their buffers never move) for the 1 kHz loop."""
        d = self.data
        self._qpos, self._qvel, self._bias = d.qpos, d.qvel, d.qfrc_bias
        self._qfrc_constraint, self._ctrl = d.qfrc_constraint, d.ctrl
        self._tcp_xpos, self._tcp_xmat = d.site_xpos[self.tcp_site], d.site_xmat[self.tcp_site]
        self._xipos, self._xanchor, self._xaxis = d.xipos, d.xanchor[:N_ARM], d.xaxis[:N_ARM]

    def bias_split(self) -> tuple[np.ndarray, np.ndarray]:
        """(gravity, Coriolis) joint torques ``(7,)`` [Nm] of the current kinematics; their sum is ``qfrc_bias``."""
        gravity_torque(
            self._xipos, self._xanchor, self._xaxis, self._body_mass, self._subtree, self._gvec, self._gravity
        )
        np.subtract(self._bias[:N_ARM], self._gravity, out=self._coriolis)
        return self._gravity, self._coriolis

    # --- state -------------------------------------------------------------------------------------------------
    def reset_joints(self, q: np.ndarray) -> None:
        """Put the arm at rest at ``q`` and start tracking the resulting TCP pose."""
        mujoco.mj_resetData(self.model, self.data)
        self._bind_views()
        self.data.qpos[:N_ARM] = q
        mujoco.mj_forward(self.model, self.data)
        self.estimator.reset()
        self.controller.reset(self.tcp_pose())

    def _update_jacobian(self) -> np.ndarray:
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.tcp_site)
        return self._J

    def tcp_pose(self) -> np.ndarray:
        """TCP pose (7,), the quaternion on the hemisphere of ``quat_ref`` (continuous near the nominal pose)."""
        return self._tcp_pose_into(np.empty(7))

    def _tcp_pose_into(self, pose: np.ndarray) -> np.ndarray:
        pose_from_site(self._tcp_xpos, self._tcp_xmat, self.quat_ref, pose)
        return pose

    def contact_joint_torques(self) -> np.ndarray:
        """Joint torques produced by contacts only (the truth a joint-torque sensor would see as tau_ext).

        The model's only non-contact constraints are joint limits and, with joint friction on, dof friction.
        Neither active (the common case) -> ``qfrc_constraint`` is contact-only (NOTES.md: to 1e-14) and is
        returned as is (a view); otherwise the contact rows of the constraint Jacobian are summed.
        """
        d = self.data
        if not self._has_dof_friction and within_open_range(self._qpos, self._q_lo, self._q_hi):
            return self._qfrc_constraint
        nefc = d.nefc
        if nefc == 0:
            return self._zeros
        types = d.efc_type[:nefc]
        rows = np.isin(types, _CONTACT_TYPES)
        J = d.efc_J[: nefc * self.model.nv].reshape(nefc, self.model.nv)
        return (J[rows].T @ d.efc_force[:nefc][rows])[:N_ARM]

    def read_state(self) -> RobotState:
        d = self.data
        J = self._update_jacobian()
        dq = d.qvel[:N_ARM].copy()
        return RobotState(
            time_s=float(d.time),
            q=d.qpos[:N_ARM].copy(),
            dq=dq,
            tau_j_nm=d.actuator_force[:N_ARM].copy(),
            tau_ext_nm=self.estimator.tau_filtered_nm.copy(),
            ee_pose=self.tcp_pose(),
            ee_twist=J @ dq,
            ee_wrench=self.estimator.wrench(J),
            fault=self.controller.fault,
        )

    # --- commands ----------------------------------------------------------------------------------------------
    def set_target(self, pose: np.ndarray) -> TargetReport:
        """Check ``pose`` (7,) with the rule ``FrankaRobot`` applies (:func:`terdagger.robots.safety.check_target`):
        a target less than ``refuse_outside_m`` outside the workspace box is clipped onto it and counted
        (``n_clipped_targets``); a malformed or non-finite one, or one farther outside, is refused: the fault is
        latched (the controller holds against gravity with joint damping, the episode ends as ``"fault"``) and
        :class:`~terdagger.robots.safety.TargetRefused` is raised."""
        try:
            checked = check_target(pose, self.controller.limits, self.refuse_outside_m)
        except TargetRefused as exc:
            self.n_refused_targets += 1
            if self.controller.fault is None:
                self.controller.fault = f"refused target: {exc}"
            raise
        self.n_clipped_targets += checked.clipped
        report = self.controller.set_target(checked.target)
        return TargetReport(target=report.target, clipped=checked.clipped, requested=np.asarray(pose, dtype=float))

    def set_gains(self, gains: ImpedanceGains) -> None:
        """Set the gains the law blends toward (``gains_time_constant_s``). Leaving zero stiffness on any axis
        first anchors target and reference at the current pose, as ``FrankaRobot`` does."""
        leaving_compliant = bool(np.any((self.controller.gains.stiffness == 0) & (gains.stiffness > 0)))
        self.controller.set_gains(gains)
        if leaving_compliant:
            self.controller.anchor(self.tcp_pose())

    @property
    def fault(self) -> str | None:
        return self.controller.fault

    def clear_fault(self) -> None:
        """Clear a latched fault and start tracking again at the current pose (the controller's ``reset``)."""
        self.controller.clear_fault(self.tcp_pose())

    def stop(self) -> None:
        """Hold the current pose (target := current TCP pose)."""
        self.controller.set_target(self.tcp_pose())

    def set_hand(self, hand) -> None:
        """Attach (or detach with None) a simulated hand: ``hand(pose (7,), twist (6,)) -> wrench (6,)`` at the
        TCP, world frame, applied to the plug every 1 ms. Its joint torques count as external torques, as a
        real FR3's torque sensors would see a person pushing the arm."""
        self.hand = hand
        if hand is None:
            self.data.xfrc_applied[:] = 0.0

    def _apply_hand(self, hand: Callable[[np.ndarray, np.ndarray], np.ndarray], pose: np.ndarray) -> np.ndarray:
        """Apply ``hand``'s wrench for the current TCP ``pose`` (Jacobian up to date); its joint torques."""
        d, b = self.data, self._hand_body
        w = np.asarray(hand(pose, self._J @ self._qvel), dtype=np.float64)
        d.xfrc_applied[b, :3] = w[:3]
        # the same wrench about the plug's centre of mass: m_com = m_tcp + (p_tcp - p_com) x f
        d.xfrc_applied[b, 3:] = w[3:] + np.cross(pose[:3] - d.xipos[b], w[:3])
        self._qfrc_hand[:] = 0.0
        mujoco.mj_applyFT(self.model, d, w[:3], w[3:], pose[:3], b, self._qfrc_hand)
        return self._qfrc_hand[:N_ARM]

    def control_step(self) -> None:
        """One 1 ms step: sense, control, integrate."""
        m, d = self.model, self.data
        mujoco.mj_step1(m, d)
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.tcp_site)
        if (
            self.hand is None
            and not self._has_dof_friction
            and self.estimator.primed
            and self.controller.ready_for_kernel
        ):
            if self._fused_sense_and_control():
                mujoco.mj_step2(m, d)
                return
        pose = self._tcp_pose_into(self._pose)
        tau_ext = self.contact_joint_torques()
        if self.hand is not None:
            tau_ext = tau_ext + self._apply_hand(self.hand, pose)
        if self.sensor is not None:
            tau_ext = self.sensor.read(tau_ext)
        self.estimator.update(tau_ext)
        gravity, coriolis = self.bias_split()
        self._ctrl[:] = self.controller.compute(self._qpos, self._qvel, pose, self._J, coriolis, gravity)
        mujoco.mj_step2(m, d)

    def _fused_sense_and_control(self) -> bool:
        """The sensing and control of this step as one compiled call; False (nothing done) if a joint limit
        may be active, so the general path sums the contact rows instead."""
        sensor = self._sensor
        noise, k = (self._no_noise, 0) if sensor is None else sensor.next_noise()
        status = sense_and_control(
            self._qpos,
            self._qvel,
            self._bias,
            self._qfrc_constraint,
            self._tcp_xpos,
            self._tcp_xmat,
            self._J,
            self._xipos,
            self._xanchor,
            self._xaxis,
            self._body_mass,
            self._subtree,
            self._gvec,
            self._gravity,
            self._coriolis,
            self._consts,
            self._no_bias if sensor is None else sensor.bias_nm,
            noise,
            k,
            self._tau_reading,
            self.estimator.tau_filtered_nm,
            self.controller.kernel_buffer,
            self._pose,
        )
        if status == STATUS_OUTSIDE_RANGE:
            if sensor is not None:
                sensor.unread()
            return False
        self._ctrl[:] = self.controller.on_status(status, self._qvel, self._coriolis, self._gravity)
        return True

    def run(self, duration_s: float) -> None:
        for _ in range(int(round(duration_s / self.control_dt_s))):
            self.control_step()
        self.check_auto_reset()

    def check_auto_reset(self) -> None:
        """Latch a fault when MuJoCo reset the simulation: with a NaN / Inf / huge joint position, velocity or
        acceleration it warns and puts the state back at the model's reference pose, and an episode would go on
        from there as if nothing happened (``mj_resetData`` at the episode's start clears the counters). ``run`` calls
        it at its end; a caller stepping ``control_step`` itself calls it after its steps."""
        w = self.data.warning
        bad = [name for name, i in _UNSTABLE_WARNINGS if w[i].number > 0]
        if bad and self.controller.fault is None:
            self.controller.fault = f"unstable simulation: MuJoCo reset the state (bad {', '.join(bad)})"


def solve_ik(
    model: mujoco.MjModel,
    pose: np.ndarray,
    q_init: np.ndarray,
    site: str = "tcp",
    iters: int = 300,
    tol: float = 1e-7,
    damping: float = 1e-4,
) -> np.ndarray:
    """Damped least-squares IK for the arm's 7 joints so that ``site`` reaches ``pose`` (7,)."""
    from terdagger.geometry import orientation_error

    pose = validate_pose(pose, "IK target")
    data = mujoco.MjData(model)
    q = np.asarray(q_init, dtype=np.float64).copy()
    sid = model.site(site).id
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    quat = np.zeros(4)
    lo, hi = model.jnt_range[:N_ARM, 0], model.jnt_range[:N_ARM, 1]
    for _ in range(iters):
        data.qpos[:N_ARM] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mju_mat2Quat(quat, data.site_xmat[sid])
        err = np.concatenate([pose[:3] - data.site_xpos[sid], orientation_error(pose[3:], quat)])
        if np.linalg.norm(err) < tol:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, sid)
        J = np.vstack([jacp[:, :N_ARM], jacr[:, :N_ARM]])
        dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
        q = np.clip(q + dq, lo, hi)
    else:
        raise RuntimeError(f"IK did not converge to {pose} (residual {np.linalg.norm(err):.2e})")
    return q
