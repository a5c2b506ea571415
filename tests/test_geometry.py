"""terdagger.geometry against scipy's Rotation (an independent implementation; it uses (x, y, z, w) order)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from terdagger import geometry as G


def to_scipy(q):
    return Rotation.from_quat(np.roll(q, -1, axis=-1))


def random_quats(n, seed=0):
    q = np.random.default_rng(seed).standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quat_mul_matches_scipy():
    a, b = random_quats(50, 1), random_quats(50, 2)
    ours = G.quat_mul(a, b)
    ref = (to_scipy(a) * to_scipy(b)).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(ours * np.roll(ref, 1, axis=-1), axis=1)), 1.0, atol=1e-12)


def test_exp_log_match_scipy_and_round_trip():
    r = np.random.default_rng(3).uniform(-3, 3, (100, 3))
    r = r[np.linalg.norm(r, axis=1) < np.pi - 1e-3]
    q = G.quat_exp(r)
    np.testing.assert_allclose(G.quat_to_mat(q), Rotation.from_rotvec(r).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(G.quat_log(q), r, atol=1e-10)
    np.testing.assert_allclose(G.quat_log(-q), r, atol=1e-10)  # sign does not matter
    np.testing.assert_allclose(G.quat_exp(np.zeros(3)), [1, 0, 0, 0])
    np.testing.assert_allclose(G.quat_log(np.array([1.0, 0, 0, 0])), np.zeros(3))


def test_mat_to_quat_all_branches():
    q = random_quats(200, 4)
    back = G.mat_to_quat(G.quat_to_mat(q))
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)
    for axis in np.eye(3):  # 180-degree rotations hit the non-trace branches
        qq = G.quat_exp(np.pi * axis)
        assert abs(abs(G.mat_to_quat(G.quat_to_mat(qq)) @ qq) - 1) < 1e-12


def test_orientation_error_is_world_frame_rotvec():
    q, qd = random_quats(20, 5), random_quats(20, 6)
    e = G.orientation_error(qd, q)
    np.testing.assert_allclose(G.quat_to_mat(G.quat_mul(G.quat_exp(e), q)), G.quat_to_mat(qd), atol=1e-10)
    assert np.all(np.linalg.norm(e, axis=1) <= np.pi + 1e-9)  # shortest path


def test_rotate():
    q, v = random_quats(10, 7), np.random.default_rng(8).standard_normal((10, 3))
    np.testing.assert_allclose(G.quat_rotate(q, v), to_scipy(q).apply(v), atol=1e-12)


@pytest.mark.parametrize(
    "pose, match",
    [
        ([0, 0, 0, 1, 0, 0], "shape"),
        ([0, 0, 0, 2, 0, 0, 0], "unit quaternion"),
        ([0, 0, 0, np.nan, 0, 0, 1], "NaN"),
        ([0, 0, 0, 0, 0, 0, 0], "unit quaternion"),
    ],
)
def test_validate_pose_errors(pose, match):
    with pytest.raises(ValueError, match=match):
        G.validate_pose(pose)


def test_validate_pose_accepts_either_sign():
    G.validate_pose([0.1, 0, 0, -1, 0, 0, 0])


def test_pose_interp_matches_scipy_slerp():
    from scipy.spatial.transform import Slerp

    rng = np.random.default_rng(7)
    for qa, qb in zip(random_quats(10, 8), random_quats(10, 9)):
        a = np.concatenate([rng.uniform(-1, 1, 3), qa])
        b = np.concatenate([rng.uniform(-1, 1, 3), -qb if rng.random() < 0.5 else qb])  # either sign of b
        s = np.linspace(0.0, 1.0, 7)
        ours = G.pose_interp(a, b, s)
        np.testing.assert_allclose(ours[:, :3], a[:3] + s[:, None] * (b[:3] - a[:3]), atol=1e-12)
        ref = Slerp([0.0, 1.0], to_scipy(np.stack([qa, qb])))(s)  # scipy takes the short way too
        np.testing.assert_allclose(G.quat_to_mat(ours[:, 3:]), ref.as_matrix(), atol=1e-10)
        np.testing.assert_allclose(ours[0], a, atol=1e-12)  # starts at a, on a's sign
        np.testing.assert_allclose(G.pose_interp(a, b, 0.5), ours[3], atol=1e-12)  # a scalar fraction: one pose
