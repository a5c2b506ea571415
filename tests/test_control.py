"""The impedance law and wrench estimate against plain numpy references (no MuJoCo here)."""

import numpy as np
import pytest

from terdagger.control import CartesianImpedanceController, ImpedanceGains, SafetyLimits, estimate_wrench
from terdagger.control import _kernel
from terdagger.control.impedance import reference_torque
from terdagger.geometry import mat_to_quat, quat_exp, quat_mul, quat_to_mat


def _random_state(rng):
    q = rng.uniform(-1, 1, 7)
    dq = rng.uniform(-0.5, 0.5, 7)
    J = rng.standard_normal((6, 7))
    pose = np.concatenate([rng.uniform(0.3, 0.6, 3), quat_exp(rng.uniform(-0.3, 0.3, 3))])
    bias = rng.uniform(-5, 5, 7)
    return q, dq, J, pose, bias


@pytest.mark.parametrize("seed", range(10))
def test_kernel_matches_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    q, dq, J, pose, bias = _random_state(rng)
    gains = ImpedanceGains.isotropic(1500.0, 120.0)
    limits = SafetyLimits(max_force_n=1e6, max_torque_nm=1e6, tau_max_nm=np.full(7, 1e6),
                          workspace_lo_m=np.full(3, -10.0), workspace_hi_m=np.full(3, 10.0))
    ref0 = pose.copy()
    ref0[:3] += rng.uniform(-0.01, 0.01, 3)
    ref0[3:] = quat_mul(quat_exp(rng.uniform(-0.05, 0.05, 3)), pose[3:])
    target = ref0.copy()
    target[:3] += rng.uniform(-0.05, 0.05, 3)
    target[3:] = quat_mul(quat_exp(rng.uniform(-0.2, 0.2, 3)), ref0[3:])
    q_null = rng.uniform(-1, 1, 7)
    ctrl = CartesianImpedanceController(gains, limits, q_nullspace=q_null, k_null=10.0)
    ctrl.reset(ref0)
    ctrl.set_target(target)
    tau = ctrl.compute(q, dq, pose, J, bias).copy()
    tau_ref, ref_ref = reference_torque(target, ref0, q, dq, pose, J, bias, gains, limits, 0.001,
                                        q_null, 10.0, ctrl.d_null)
    np.testing.assert_allclose(tau, tau_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ctrl.reference, ref_ref, atol=1e-12)


def test_kernel_pure_python_path_agrees():
    """The numba-compiled kernel and its Python source give the same torques."""
    rng = np.random.default_rng(42)
    q, dq, J, pose, bias = _random_state(rng)
    outs = []
    for fn in (_kernel.controller_step, getattr(_kernel.controller_step, "py_func", _kernel.controller_step)):
        ctrl = CartesianImpedanceController(q_nullspace=np.zeros(7))
        ctrl.reset(pose)
        t = pose.copy()
        t[2] += 0.01
        ctrl.set_target(t)
        buf, proj = ctrl._buf.copy(), np.zeros((7, 7))
        assert fn(q, dq, pose, J, bias, buf, proj) == _kernel.STATUS_OK
        outs.append(buf[_kernel.SLICES["tau"]].copy())
    np.testing.assert_allclose(outs[0], outs[1], atol=1e-12)


def test_reference_limiting_bounds_speed():
    ctrl = CartesianImpedanceController(limits=SafetyLimits(max_ref_speed_m_s=0.1, workspace_lo_m=np.full(3, -9.0),
                                                            workspace_hi_m=np.full(3, 9.0)))
    pose = np.array([0.5, 0, 0.3, 0, 1, 0, 0])
    ctrl.reset(pose)
    ctrl.set_target(pose + np.array([0.5, 0, 0, 0, 0, 0, 0]))
    J = np.eye(6, 7)
    for _ in range(100):
        ctrl.compute(np.zeros(7), np.zeros(7), pose, J, np.zeros(7))
    np.testing.assert_allclose(ctrl.reference[0], 0.5 + 100 * 0.1 * 0.001, atol=1e-12)


def test_torque_saturation_and_rate_limit():
    ctrl = CartesianImpedanceController(ImpedanceGains.isotropic(1e5, 1e4))
    pose = np.array([0.5, 0, 0.3, 0, 1, 0, 0])
    ctrl.reset(pose)
    J = np.ones((6, 7))
    far = pose.copy()
    far[:3] += 0.2
    ctrl.set_target(far)
    taus = [ctrl.compute(np.zeros(7), np.zeros(7), pose, J, np.zeros(7)).copy() for _ in range(300)]
    taus = np.array(taus)
    assert np.all(np.abs(taus) <= ctrl.limits.tau_max_nm + 1e-12)
    assert np.max(np.abs(np.diff(taus, axis=0))) <= ctrl.limits.dtau_max_nm_per_step + 1e-12
    assert np.max(np.abs(taus[-1])) > 11.9  # it does reach the limit of the wrist joints


def test_force_clamp():
    limits = SafetyLimits(max_force_n=20.0, dtau_max_nm_per_step=1e9, tau_max_nm=np.full(7, 1e9))
    ctrl = CartesianImpedanceController(ImpedanceGains.isotropic(2000.0, 150.0), limits)
    pose = np.array([0.5, 0, 0.3, 0, 1, 0, 0])
    ctrl.reset(pose)
    J = np.eye(6, 7)
    moved = pose.copy()
    moved[2] -= 0.05  # 100 N of spring force, clamped to 20 N
    for _ in range(400):
        tau = ctrl.compute(np.zeros(7), np.zeros(7), moved, J, np.zeros(7))
    assert abs(np.linalg.norm(tau[:3]) - 20.0) < 1e-9


def test_zero_stiffness_leaves_only_damping():
    ctrl = CartesianImpedanceController(ImpedanceGains.compliant(d_trans=5.0, d_rot=0.5))
    pose = np.array([0.5, 0, 0.3, 0, 1, 0, 0])
    ctrl.reset(pose)
    far = pose.copy()
    far[:3] += 0.1
    ctrl.set_target(far)
    J = np.eye(6, 7)
    # at rest, with the reference moving, only D * xd_dot acts; with the reference settled nothing acts
    for _ in range(2000):
        tau = ctrl.compute(np.zeros(7), np.zeros(7), pose, J, np.zeros(7))
    np.testing.assert_allclose(tau, 0.0, atol=1e-9)


@pytest.mark.parametrize("bad", [[0.5, 0, 0.3, np.nan, 1, 0, 0], [0.5, 0, 0.3, 0.5, 0.5, 0, 0], [0.5, 0, 0.3, 0, 0, 0, 0],
                                 [0.5, 0, 0.3, 1, 0, 0]])
def test_set_target_rejects_bad_quaternions(bad):
    ctrl = CartesianImpedanceController()
    with pytest.raises(ValueError):
        ctrl.set_target(bad)


def test_set_target_sign_and_workspace_clip():
    ctrl = CartesianImpedanceController()
    ctrl.reset(np.array([0.5, 0, 0.3, 0, 1, 0, 0]))
    rep = ctrl.set_target(np.array([0.5, 0, 0.3, 0, -1, 0, 0]))  # the same orientation, other sign
    np.testing.assert_allclose(rep.target[3:], [0, 1, 0, 0])
    assert not rep.clipped
    rep = ctrl.set_target(np.array([5.0, 0, -1.0, 0, 1, 0, 0]))
    assert rep.clipped and ctrl.n_clipped_targets == 1
    np.testing.assert_allclose(rep.target[:3], [0.8, 0.0, 0.0])
    np.testing.assert_allclose(rep.requested[:3], [5.0, 0.0, -1.0])


def test_fault_on_nan_state_is_latched_and_safe():
    ctrl = CartesianImpedanceController()
    pose = np.array([0.5, 0, 0.3, 0, 1, 0, 0])
    ctrl.reset(pose)
    bias = np.full(7, 2.0)
    q = np.zeros(7)
    q[3] = np.nan
    tau = ctrl.compute(q, np.zeros(7), pose, np.eye(6, 7), bias)
    assert ctrl.fault == "non-finite robot state"
    np.testing.assert_allclose(tau, bias)  # gravity hold only
    tau = ctrl.compute(np.zeros(7), np.zeros(7), pose, np.eye(6, 7), bias)
    assert ctrl.fault is not None  # latched until clear_fault
    ctrl.clear_fault(pose)
    assert ctrl.fault is None


def test_gains_validation():
    with pytest.raises(ValueError, match="stiffness"):
        ImpedanceGains(np.array([1.0, 2, 3]), np.zeros(6))
    with pytest.raises(ValueError, match="damping"):
        ImpedanceGains(np.zeros(6), -np.ones(6))
    g = ImpedanceGains.isotropic(400.0, 100.0)
    np.testing.assert_allclose(g.damping, [40, 40, 40, 20, 20, 20])


def test_estimate_wrench_equals_pinv():
    rng = np.random.default_rng(0)
    J = rng.standard_normal((6, 7))
    w = rng.standard_normal(6)
    tau_ext = J.T @ w  # a wrench at the TCP maps to joint torques J^T w
    np.testing.assert_allclose(estimate_wrench(J, tau_ext), w, atol=1e-10)
    tau = rng.standard_normal(7)
    np.testing.assert_allclose(estimate_wrench(J, tau), np.linalg.pinv(J.T) @ tau, atol=1e-10)


def test_pose_from_site_matches_geometry():
    rng = np.random.default_rng(1)
    ref = np.array([0.0, 1.0, 0.0, 0.0])
    for _ in range(50):
        q = quat_exp(rng.uniform(-3, 3, 3))
        out = np.zeros(7)
        _kernel.pose_from_site(np.array([1.0, 2, 3]), quat_to_mat(q).ravel(), ref, out)
        expect = mat_to_quat(quat_to_mat(q))
        if expect @ ref < 0:
            expect = -expect
        np.testing.assert_allclose(out[3:], expect, atol=1e-12)
        np.testing.assert_allclose(out[:3], [1, 2, 3])
