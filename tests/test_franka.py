"""``FrankaRobot`` (franky-control 2.x): pure conversions and safety rules on hand-made / recorded states,
and the robot end to end against franky-sim embedded in this process (MuJoCo FR3, libfranka protocol on
loopback).

franky-sim never fills ``O_F_ext_hat_K`` (always zero), copies ``tau_J`` into ``tau_ext_hat_filtered`` and
never fires force reactions, so the wrench path and the force-stop rule are tested on hand-made states here;
on the simulator only the wiring of the force reaction is exercised (a 0 N threshold, which holds at |f| = 0).
Each simulator test gets its own server on a random 127.x.y.z address (port 1337 is fixed by libfranka).
"""

from __future__ import annotations

import _thread
import gc
import random
import socket
import threading
import time
from types import SimpleNamespace

import franky
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from terdagger.control import ImpedanceGains, SafetyLimits, estimate_wrench
from terdagger.robots.cell import LoopbackFrankySim
from terdagger.robots.franka import (
    FrankaRobot,
    RobotConnectionError,
    RobotFaultError,
    force_reaction_armed,
    force_stop_condition,
    force_stop_triggered,
    o_t_ee_from_pose,
    pose_from_o_t_ee,
    recover_from_errors,
    robot_state_from_franka,
    tau_ext_from_franka,
    transform_from_franka,
    wrench_from_o_f_ext_hat_k,
)
from terdagger.robots.safety import TargetRefused, check_target, rate_limit

pytestmark = pytest.mark.timeout(60)

# O_T_EE recorded from franky-sim at its start configuration q = (0, 0, 0, -1.57, 0, 1.57, 0.785) with the
# Franka hand TCP (column-major, as libfranka sends it): tool z down, x along world x.
RECORDED_O_T_EE = np.array([
    9.99999940e-01, 3.98163393e-04, 3.53640133e-19, 0.0,
    3.98163393e-04, -9.99999940e-01, -8.88178367e-16, 0.0,
    0.0, 8.88178420e-16, -1.00000000e00, 0.0,
    5.54434180e-01, 2.90431795e-16, 5.21405756e-01, 1.0,
])
IDENTITY16 = np.eye(4).flatten(order="F")

# TCP tracking error measured on franky-sim at K = 2000 N/m, D = 2 sqrt(K) (2 cm line along y, one target per
# 20 ms of robot time, then 0.5 s to settle): 2.23-2.36 mm while moving (damping acts on the measured velocity,
# targets are held 20 ms, MuJoCo joint friction), 0.42-0.43 mm after settling (friction bias); 6 runs with the
# free-running loop on a loaded machine, 3 in lockstep (2.27-2.32 mm, 0.42-0.43 mm). Asserted with margin.
TRACK_MOVING_BOUND_M = 0.004
TRACK_SETTLED_BOUND_M = 0.001


# --- pure conversions ---------------------------------------------------------------------------------------


def test_transform_accepts_column_major_affine_and_matrix():
    T = transform_from_franka(RECORDED_O_T_EE)
    assert T[0, 3] == pytest.approx(0.554434180) and T[2, 3] == pytest.approx(0.521405756)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(transform_from_franka(franky.Affine(T)), T, atol=1e-12)
    np.testing.assert_allclose(transform_from_franka(T), T)
    with pytest.raises(ValueError, match="transform"):
        transform_from_franka(np.zeros(12))


@pytest.mark.parametrize("seed", range(5))
def test_pose_from_o_t_ee_against_scipy(seed):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.uniform(-0.5, 0.8, 3)
    pose = pose_from_o_t_ee(T.flatten(order="F"))
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    ref = np.array([w, x, y, z])
    ref = ref if np.dot(ref, [0, 1, 0, 0]) >= 0 else -ref  # hemisphere of the nominal tool-down quaternion
    np.testing.assert_allclose(pose[:3], T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(pose[3:], ref, atol=1e-12)
    np.testing.assert_allclose(o_t_ee_from_pose(pose), T, atol=1e-12)


def test_recorded_pose_matches_franky_own_quaternion():
    """The recorded sim state against franky's Eigen conversion (``Affine.quaternion`` is [x, y, z, w])."""
    pose = pose_from_o_t_ee(RECORDED_O_T_EE)
    x, y, z, w = np.asarray(franky.Affine(transform_from_franka(RECORDED_O_T_EE)).quaternion).ravel()
    ref = np.array([w, x, y, z])
    np.testing.assert_allclose(pose[3:], ref if np.dot(ref, pose[3:]) > 0 else -ref, atol=1e-7)
    np.testing.assert_allclose(pose, [0.554434180, 0.0, 0.521405756, 0.0, 1.0, 1.99e-4, 0.0], atol=1e-6)


def test_wrench_sign_pressing_down_on_a_table():
    """Tool pressing down with 20 N: the table pushes the robot up (+z); libfranka reports the robot's."""
    o_f_ext_hat_k = np.array([0.0, 0.0, -20.0, 0.0, 0.0, 0.0])
    w = wrench_from_o_f_ext_hat_k(o_f_ext_hat_k, RECORDED_O_T_EE, IDENTITY16)
    np.testing.assert_allclose(w, [0, 0, 20.0, 0, 0, 0], atol=1e-12)


def test_wrench_moment_shifted_from_stiffness_frame_to_tcp():
    """K 5 cm along a rotated tool axis; the moment about the TCP from an independent rotation (scipy)."""
    rot = Rotation.from_euler("xyz", [170.0, 10.0, 30.0], degrees=True)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot.as_matrix(), [0.5, 0.1, 0.3]
    t_ee_k = np.array([0.0, 0.0, 0.05])
    ee_t_k = np.eye(4)
    ee_t_k[:3, 3] = t_ee_k
    o_f = np.array([3.0, -4.0, 12.0, 0.2, -0.1, 0.05])
    w = wrench_from_o_f_ext_hat_k(o_f, T.flatten(order="F"), ee_t_k.flatten(order="F"))
    f_env = -o_f[:3]
    lever = rot.apply(t_ee_k)  # EE origin -> K origin in the base frame
    np.testing.assert_allclose(w[:3], f_env, atol=1e-12)
    np.testing.assert_allclose(w[3:], -o_f[3:] + np.cross(lever, f_env), atol=1e-12)


def test_tau_ext_and_wrench_signs_agree_with_the_estimator():
    """libfranka: tau_ext_hat = J^T F_robot_on_env, O_F_ext_hat_K = F_robot_on_env. After conversion
    ``ee_wrench = pinv(J^T) tau_ext_nm`` as in SimRobot (terdagger.control.estimate_wrench)."""
    rng = np.random.default_rng(3)
    J = rng.standard_normal((6, 7))
    f_env_on_robot = np.array([1.5, -2.0, 25.0, 0.3, 0.1, -0.2])
    tau_ext_hat = J.T @ (-f_env_on_robot)
    tau_ext_nm = tau_ext_from_franka(tau_ext_hat)
    ee_wrench = wrench_from_o_f_ext_hat_k(-f_env_on_robot, np.eye(4), np.eye(4))
    np.testing.assert_allclose(estimate_wrench(J, tau_ext_nm), ee_wrench, atol=1e-9)


def test_robot_state_from_recorded_state():
    rng = np.random.default_rng(0)
    J = rng.standard_normal((6, 7))
    state = SimpleNamespace(
        time=1.234, q=rng.uniform(-1, 1, 7), dq=rng.uniform(-0.1, 0.1, 7), tau_J=rng.uniform(-5, 5, 7),
        tau_ext_hat_filtered=rng.uniform(-1, 1, 7), O_T_EE=RECORDED_O_T_EE,
        O_F_ext_hat_K=np.array([0.0, 0.0, -7.0, 0.0, 0.0, 0.0]), EE_T_K=IDENTITY16,
    )
    s = robot_state_from_franka(state, J, fault=None)
    assert s.time_s == 1.234
    np.testing.assert_allclose(s.q, state.q)
    np.testing.assert_allclose(s.tau_j_nm, state.tau_J)
    np.testing.assert_allclose(s.tau_ext_nm, -state.tau_ext_hat_filtered)
    np.testing.assert_allclose(s.ee_twist, J @ state.dq)
    np.testing.assert_allclose(s.ee_wrench, [0, 0, 7.0, 0, 0, 0])
    np.testing.assert_allclose(s.ee_pose[:3], [0.554434180, 0.0, 0.521405756], atol=1e-9)


# --- safety rules -------------------------------------------------------------------------------------------

LIMITS = SafetyLimits()
INSIDE = np.array([0.5, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0])


def test_check_target_inside_clipped_and_refused():
    c = check_target(INSIDE, LIMITS)
    assert not c.clipped and c.outside_m == 0.0
    np.testing.assert_allclose(c.target, INSIDE)
    slightly = INSIDE.copy()
    slightly[0] = LIMITS.workspace_hi_m[0] + 0.03
    c = check_target(slightly, LIMITS)
    assert c.clipped and c.outside_m == pytest.approx(0.03)
    assert c.target[0] == pytest.approx(LIMITS.workspace_hi_m[0])
    far = INSIDE.copy()
    far[2] = LIMITS.workspace_lo_m[2] - 0.051
    with pytest.raises(TargetRefused, match="outside the workspace"):
        check_target(far, LIMITS)


@pytest.mark.parametrize("bad", [
    np.full(7, np.nan),
    np.array([0.5, 0.0, np.inf, 0.0, 1.0, 0.0, 0.0]),
    np.array([0.5, 0.0, 0.3, 0.0, 1.1, 0.0, 0.0]),  # |q| = 1.1
    np.array([0.5, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0]),  # |q| = 0
    np.zeros(6),
])
def test_check_target_refuses_malformed(bad):
    with pytest.raises(TargetRefused):
        check_target(bad, LIMITS)


def test_rate_limit_bounds_position_and_rotation_steps():
    ref = INSIDE.copy()
    target = INSIDE.copy()
    target[:3] += [0.1, 0.0, 0.0]
    x, y, z, w = (Rotation.from_rotvec([0.0, 0.0, 0.5]) * Rotation.from_quat([1.0, 0.0, 0.0, 0.0])).as_quat()
    target[3:] = [w, x, y, z]
    new = rate_limit(ref, target, 0.01, 0.3, 1.5)
    assert np.linalg.norm(new[:3] - ref[:3]) == pytest.approx(0.003)
    step = Rotation.from_quat(np.roll(new[3:], -1)) * Rotation.from_quat(np.roll(ref[3:], -1)).inv()
    assert step.magnitude() == pytest.approx(0.015)
    for _ in range(100):
        new = rate_limit(new, target, 0.01, 0.3, 1.5)
    np.testing.assert_allclose(new[:3], target[:3], atol=1e-12)
    assert abs(np.dot(new[3:], target[3:])) == pytest.approx(1.0, abs=1e-12)


def test_force_stop_rule_on_recorded_wrenches():
    """O_F_ext_hat_K samples of the kinds NOTES.md reports in simulation (free motion, inserted, jammed on the
    rim, an impact spike), in libfranka's sign; threshold 50 N on |f|."""
    samples = {
        "free": ([0.3, -0.2, -0.5, 0.01, 0.0, 0.0], False),
        "inserted": ([0.5, 0.4, -4.0, 0.05, 0.02, 0.0], False),
        "jammed": ([2.0, 9.0, -31.0, 0.4, -0.2, 0.1], False),
        "impact": ([10.0, -5.0, -104.0, 1.0, 0.5, 0.0], True),
        "at_threshold": ([30.0, 40.0, 0.0, 0.0, 0.0, 0.0], True),
        "sign_flipped": ([-10.0, 5.0, 104.0, 0.0, 0.0, 0.0], True),
    }
    for name, (wrench, expected) in samples.items():
        assert force_stop_triggered(np.array(wrench), 50.0) is expected, name
    cond = repr(force_stop_condition(50.0))
    assert "F_x" in cond and "F_y" in cond and "F_z" in cond and "2500" in cond
    with pytest.raises(ValueError):
        force_stop_condition(-1.0)


class _FakeFranky:
    def __init__(self, recovers: bool = True, raises: BaseException | None = None):
        self.recovers, self.raises, self.calls = recovers, raises, 0
        self.has_errors = True
        self.state = SimpleNamespace(current_errors="[cartesian_reflex]")

    def recover_from_errors(self) -> bool:
        self.calls += 1
        if self.raises is not None:
            raise self.raises
        self.has_errors = not self.recovers
        return self.recovers


def test_recover_from_errors_on_a_fake_robot():
    ok = _FakeFranky()
    recover_from_errors(ok)
    assert ok.calls == 1 and not ok.has_errors
    with pytest.raises(RobotFaultError, match="cartesian_reflex"):
        recover_from_errors(_FakeFranky(recovers=False))
    with pytest.raises(RobotConnectionError, match="no connection"):
        recover_from_errors(_FakeFranky(raises=franky.NetworkException("libfranka: UDP receive: Timeout")))
    with pytest.raises(RobotFaultError, match="user stop"):
        recover_from_errors(_FakeFranky(raises=franky.CommandException("user stop pressed")))


# --- connection ---------------------------------------------------------------------------------------------

_rng = random.Random()


def _random_loopback() -> str:
    return f"127.{_rng.randint(100, 254)}.{_rng.randint(0, 255)}.{_rng.randint(1, 254)}"


def test_unused_address_fails_fast_with_one_clear_message():
    host = _random_loopback()
    t0 = time.monotonic()
    with pytest.raises(RobotConnectionError) as info:
        FrankaRobot(host, realtime=False, connect_timeout_s=2.0)
    assert time.monotonic() - t0 < 2.5
    assert host in str(info.value) and "refused" in str(info.value)


def test_silent_server_times_out():
    """A peer that accepts TCP but never answers (libfranka alone would wait forever)."""
    for _ in range(20):
        host = _random_loopback()
        listener = socket.socket()
        try:
            listener.bind((host, 1337))
            break
        except OSError:
            listener.close()
    listener.listen(4)
    try:
        t0 = time.monotonic()
        with pytest.raises(RobotConnectionError, match="handshake"):
            FrankaRobot(host, realtime=False, connect_timeout_s=1.0)
        assert time.monotonic() - t0 < 3.0
    finally:
        listener.close()


# --- against franky-sim -------------------------------------------------------------------------------------


class _Sim(LoopbackFrankySim):
    """franky-sim (MuJoCo FR3) in lockstep with the client, on a random loopback address."""

    def __init__(self) -> None:
        super().__init__(_random_loopback() for _ in range(50))

    def shut_down(self) -> None:
        self.server.cleanup()


@pytest.fixture
def sim():
    s = _Sim()
    yield s
    s.close()


@pytest.fixture
def make_robot(sim):
    made = []

    def make(**kwargs) -> FrankaRobot:
        kwargs.setdefault("realtime", False)
        # franky-sim's loop is a Python thread: on a loaded 2-core machine it has stalled for over the arm's 0.5 s
        # (a clear_fault then found the connection "lost"); the lost-connection test sets 0.5 s itself
        kwargs.setdefault("stale_state_s", 2.0)
        robot = FrankaRobot(sim.hostname, **kwargs)
        made.append(robot)
        return robot

    yield make
    for robot in made:
        robot.close()
    made.clear()
    gc.collect()


def _wait_robot_time(robot: FrankaRobot, duration_s: float) -> None:
    """Sleep ``duration_s`` of robot time without commanding (``run`` raises while a fault is latched)."""
    end = robot.read_state().time_s + duration_s
    deadline = time.monotonic() + 2 * duration_s + 1
    while robot.read_state().time_s < end and time.monotonic() < deadline:
        time.sleep(0.01)


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a)[:3] - np.asarray(b)[:3]))


def test_connect_read_state_and_track_a_line(make_robot):
    robot = make_robot()
    s = robot.read_state()
    assert s.fault is None and np.all(np.isfinite(s.q))
    np.testing.assert_allclose(s.ee_pose, pose_from_o_t_ee(RECORDED_O_T_EE), atol=2e-3)
    np.testing.assert_allclose(s.ee_wrench, np.zeros(6))  # franky-sim never fills O_F_ext_hat_K
    robot.start()
    start = robot.read_state().ee_pose
    moving = []
    for k in range(1, 51):
        target = start.copy()
        target[1] += 0.02 * k / 50
        report = robot.set_target(target)
        assert not report.clipped
        robot.run(0.02)  # robot time: franky-sim's clock lags the wall clock on a loaded machine
        moving.append(_dist(robot.read_state().ee_pose, target))
    robot.run(0.5)
    settled = _dist(robot.read_state().ee_pose, target)
    assert max(moving) < TRACK_MOVING_BOUND_M, max(moving)
    assert settled < TRACK_SETTLED_BOUND_M, settled
    assert robot.n_clipped_targets == 0
    robot.stop()
    assert not robot.tracking and robot.fault is None
    assert np.max(np.abs(robot.read_state().dq)) < 0.05


def test_ne_t_ee_moves_the_tcp(make_robot):
    """``ne_t_ee`` (NE -> EE) is set with ``set_ee``: 5 cm along the tool z (pointing down) lowers the TCP."""
    ne_t_ee = np.eye(4)
    ne_t_ee[2, 3] = 0.05
    robot = make_robot(ne_t_ee=ne_t_ee)
    pose = robot.read_state().ee_pose
    np.testing.assert_allclose(pose[:3], pose_from_o_t_ee(RECORDED_O_T_EE)[:3] - [0, 0, 0.05], atol=2e-3)


def test_a_hold_right_after_a_fast_motion_settles(make_robot):
    """Holding the measured pose while the arm moves at ~0.25 m/s comes to rest (the stop of a refused target).
    With franky-sim's free-running loop (2-tick command latency, dropped ticks) this oscillated +/- 6 cm at the
    default gains in 11 of 12 runs; in lockstep (1 tick, as the FCI) it settles."""
    robot = make_robot()
    robot.start()
    robot.run(0.3)
    target = robot.read_state().ee_pose
    target[1] += 0.07
    robot.set_target(target)
    robot.run(0.1)
    moving = robot.read_state()
    assert np.linalg.norm(moving.ee_twist[:3]) > 0.15
    robot.set_target(moving.ee_pose)
    robot.run(1.5)
    ys = []
    for _ in range(30):
        robot.run(0.01)
        ys.append(robot.read_state().ee_pose[1])
    assert np.ptp(ys) < 1e-3, np.ptp(ys)
    assert _dist(robot.read_state().ee_pose, moving.ee_pose) < 2e-3


def test_zero_stiffness_and_back(sim, make_robot):
    robot = make_robot(q_nullspace=np.array([0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785]))  # with a posture task
    robot.start()
    robot.set_gains(ImpedanceGains(np.zeros(6), np.zeros(6)))  # damping below the floor is raised
    g = robot.commanded_gains()
    np.testing.assert_allclose(g.stiffness, 0.0)
    np.testing.assert_allclose(g.damping, [10, 10, 10, 1, 1, 1])
    robot.set_gains(ImpedanceGains.compliant(d_trans=15.0, d_rot=2.0))
    np.testing.assert_allclose(robot.commanded_gains().damping, [15, 15, 15, 2, 2, 2])
    robot.run(0.4)  # franky blends the gains with a 0.1 s time constant
    p0 = robot.read_state().ee_pose
    sim.push([0.0, 15.0, 0.0])
    robot.run(0.15)
    sim.push([0.0, 0.0, 0.0])
    pushed = robot.read_state().ee_pose
    assert pushed[1] - p0[1] > 0.01  # a 15 N push moves the floating arm (at 2000 N/m: 7.5 mm at most)
    robot.run(0.3)
    robot.set_gains(ImpedanceGains.isotropic())
    anchor = robot.read_state().ee_pose
    assert _dist(robot.target, anchor) < 1e-3  # re-anchored where the person left it
    robot.run(0.6)
    assert _dist(robot.read_state().ee_pose, anchor) < 1e-3
    np.testing.assert_allclose(robot.commanded_gains().stiffness, [2000] * 3 + [150] * 3)
    with pytest.raises(ValueError, match="clip_stiffness"):
        robot.set_gains(ImpedanceGains.isotropic(3000.0, 150.0))
    np.testing.assert_allclose(robot.translational_error_clip_m, 60.0 / 2000.0)
    np.testing.assert_allclose(robot.rotational_error_clip_rad, 8.0 / 150.0)


def test_time_reaction_stops_with_torque_stop_motion(make_robot):
    robot = make_robot()
    robot.start(stop_reactions={"timeout": franky.Measure.REL_TIME > 0.3})
    t0 = time.monotonic()
    with pytest.raises(RobotFaultError, match="timeout"):
        robot.run(3.0)
    assert time.monotonic() - t0 < 3.0
    assert not robot.tracking and "timeout" in robot.fault
    with pytest.raises(RobotFaultError):
        robot.set_target(robot.read_state().ee_pose)
    robot.clear_fault()
    assert robot.fault is None
    assert np.max(np.abs(robot.read_state().dq)) < 0.05  # the stop motion brought the arm to rest
    target = robot.read_state().ee_pose
    target[2] += 0.01
    robot.set_target(target)  # starts tracking again
    robot.run(0.6)
    assert robot.tracking and _dist(robot.read_state().ee_pose, target) < 4e-3


def test_force_reaction_wiring(make_robot):
    """|f| >= 0 N holds at franky-sim's zero O_F_ext_hat_K: the force reaction fires and stops the arm."""
    robot = make_robot(force_stop_n=0.0)
    with pytest.raises(RobotFaultError, match="force reaction"):
        robot.start()
        robot.run(1.0)
    assert not robot.tracking


def test_refuses_nan_and_far_targets_then_holds_and_stops(make_robot):
    lo, hi = np.array([0.50, -0.05, 0.47]), np.array([0.60, 0.05, 0.57])
    robot = make_robot(limits=SafetyLimits(workspace_lo_m=lo, workspace_hi_m=hi))
    robot.start()
    here = robot.read_state().ee_pose
    slightly = here.copy()
    slightly[1] = hi[1] + 0.02
    report = robot.set_target(slightly)
    assert report.clipped and report.target[1] == pytest.approx(hi[1]) and robot.n_clipped_targets == 1
    robot.run(0.1)
    before = robot.read_state().ee_pose
    bad = here.copy()
    bad[3] = np.nan
    with pytest.raises(TargetRefused, match="NaN"):
        robot.set_target(bad)
    assert "refused" in robot.fault and not robot.tracking
    with pytest.raises(RobotFaultError, match="refused"):
        robot.run(0.1)  # every call reports the latched fault
    _wait_robot_time(robot, 0.5)  # the ramp-down finishes; the arm holds close to where it was refused
    assert _dist(robot.read_state().ee_pose, before) < 0.03  # no coasting: a 0.25 m/s arm overshoots ~2 cm
    assert np.max(np.abs(robot.read_state().dq)) < 0.05
    with pytest.raises(RobotFaultError, match="refused"):
        robot.set_target(here)
    robot.clear_fault()
    far = here.copy()
    far[1] = hi[1] + 0.06
    with pytest.raises(TargetRefused, match="outside the workspace"):
        robot.set_target(far)
    assert robot.n_refused_targets == 2
    robot.clear_fault()
    robot.set_target(here)
    robot.run(0.3)
    assert robot.tracking


def test_keyboard_interrupt_stops_cleanly(make_robot):
    robot = make_robot()
    robot.start()
    timer = threading.Timer(0.3, _thread.interrupt_main)
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        robot.run(5.0)
    timer.join()
    assert not robot.tracking and robot.fault is None
    assert not robot.franky_robot.is_in_control


def test_lost_connection_raises_and_does_not_hang(sim, make_robot):
    robot = make_robot(stale_state_s=0.5)
    robot.start()
    target = robot.read_state().ee_pose
    target[1] += 0.005
    robot.set_target(target)
    robot.run(0.2)
    sim.shut_down()
    t0 = time.monotonic()
    with pytest.raises(RobotConnectionError, match="lost"):
        robot.run(5.0)
    assert time.monotonic() - t0 < 3.0
    t0 = time.monotonic()
    for call in (robot.read_state, lambda: robot.set_target(target), robot.clear_fault):
        with pytest.raises(RobotConnectionError):
            call()
    robot.stop()
    robot.close()
    assert time.monotonic() - t0 < 1.0


def test_franky_motion_gets_the_simulator_laws_parameters(make_robot):
    """One source for both laws: the error clips, torque-rate limit, joint-limit repulsion and gain time constant
    franky's motion runs with are those SimRobot's controller derives from the same gains and SafetyLimits."""
    from terdagger.control import CartesianImpedanceController

    gains = ImpedanceGains(np.array([1500.0, 2000, 1800, 120, 150, 100]), np.array([70.0, 80, 75, 20, 22, 18]))
    robot = make_robot(gains=gains)
    robot.start()
    sim_law = CartesianImpedanceController(gains, LIMITS)
    p = robot._motion.params
    np.testing.assert_allclose(np.asarray(p.translational_error_clip), sim_law.translational_error_clip_m)
    np.testing.assert_allclose(np.asarray(p.rotational_error_clip), sim_law.rotational_error_clip_rad)
    np.testing.assert_allclose(sim_law.translational_error_clip_m, 60.0 / gains.stiffness[:3])
    s = p.safety
    assert s.max_delta_tau == LIMITS.dtau_max_nm_per_step
    np.testing.assert_allclose(np.asarray(s.lower_joint_limits), LIMITS.q_min_rad)
    np.testing.assert_allclose(np.asarray(s.upper_joint_limits), LIMITS.q_max_rad)
    assert (s.joint_limit_activation_distance, s.joint_limit_stiffness, s.joint_limit_damping,
            s.joint_limit_max_torque) == (LIMITS.joint_limit_activation_rad, LIMITS.joint_limit_stiffness_nm,
                                          LIMITS.joint_limit_damping_nm_s_rad, LIMITS.joint_limit_max_torque_nm)
    assert robot.gains_time_constant_s == LIMITS.gains_time_constant_s
    g = robot.commanded_gains()
    np.testing.assert_allclose(g.stiffness, sim_law.gains.stiffness)
    np.testing.assert_allclose(g.damping, sim_law.gains.damping)


def test_force_reaction_armed_except_at_zero_stiffness_on_recorded_wrenches():
    """The force reaction is disarmed while every axis is at zero stiffness (a person guides the arm), on the
    recorded samples of the force-stop test: the impact spike stops a stiff arm, not a guided one."""
    impact = np.array([10.0, -5.0, -104.0, 1.0, 0.5, 0.0])
    jammed = np.array([2.0, 9.0, -31.0, 0.4, -0.2, 0.1])
    cases = {
        "stiff": (ImpedanceGains.isotropic(), True),
        "hand-back ramp, first step": (ImpedanceGains(np.r_[[80.0] * 3, [6.0] * 3], np.full(6, 17.9)), True),
        "only rotation compliant": (ImpedanceGains(np.r_[[2000.0] * 3, [0.0] * 3], np.full(6, 10.0)), True),
        "guided at zero stiffness": (ImpedanceGains.compliant(), False),
    }
    for name, (gains, armed) in cases.items():
        assert force_reaction_armed(gains) is armed, name
        assert (force_reaction_armed(gains) and force_stop_triggered(impact, 50.0)) is armed, name
        assert not (force_reaction_armed(gains) and force_stop_triggered(jammed, 50.0)), name


def test_the_force_reaction_is_disarmed_while_guided_at_zero_stiffness(sim, make_robot):
    """On franky-sim: zero stiffness runs a tracking motion without the force reaction, the hand-back one with it
    again (franky's reactions are fixed per motion), and the switches do not move the arm. Next test: a 0 N
    threshold, which holds at franky-sim's zero force, fires only once the stiffness is back; a pushed arm floats
    meanwhile."""
    robot = make_robot()  # 50 N: never fires on franky-sim; the motions' reactions show the switch
    robot.start()
    assert len(robot._motion.reactions) == 1
    here = robot.read_state().ee_pose
    robot.set_gains(ImpedanceGains.compliant())
    assert len(robot._motion.reactions) == 0 and robot.tracking
    robot.run(0.3)
    assert _dist(robot.read_state().ee_pose, here) < 2e-3  # the switch does not move the arm
    robot.set_gains(ImpedanceGains.isotropic())
    assert len(robot._motion.reactions) == 1
    robot.run(0.3)
    assert robot.fault is None and _dist(robot.read_state().ee_pose, here) < 2e-3


def test_a_zero_newton_force_reaction_fires_only_once_the_stiffness_is_back(sim, make_robot):
    fires = make_robot(force_stop_n=0.0, gains=ImpedanceGains.compliant())
    fires.start()
    fires.run(0.3)
    p0 = fires.read_state().ee_pose
    sim.push([0.0, 15.0, 0.0])
    fires.run(0.15)
    sim.push([0.0, 0.0, 0.0])
    assert fires.fault is None and fires.read_state().ee_pose[1] - p0[1] > 0.01
    fires.set_gains(ImpedanceGains.isotropic(400.0, 30.0))  # the first step of a hand-back
    with pytest.raises(RobotFaultError, match="force reaction"):
        fires.run(1.0)
