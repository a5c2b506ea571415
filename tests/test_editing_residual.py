"""pose_distance, nearest_point, pose_residual, apply_residual: hand-worked cases, properties, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from terdagger.editing import apply_residual, nearest_point, pose_distance, pose_residual
from terdagger.geometry import quat_exp, quat_mul

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def pose(p, q=IDENTITY) -> np.ndarray:
    return np.concatenate([np.asarray(p, float), np.asarray(q, float)])


def rot(axis, angle_rad) -> np.ndarray:
    return quat_exp(np.asarray(axis, float) * angle_rad)


# ------------------------------------------------------------------------------------------------ distance


def test_pose_distance_by_hand():
    a = pose([0, 0, 0])
    b = pose([0.3, 0.4, 0], rot([0, 0, 1], np.pi / 2))  # |dp| = 0.5, <q_a, q_b> = cos(pi/4)
    assert pose_distance(a, b) == pytest.approx(0.5 + 0.5 * (1 - np.sqrt(0.5)), rel=1e-12)
    assert pose_distance(a, b, w_p=2.0, w_q=0.0) == pytest.approx(1.0, rel=1e-12)
    assert pose_distance(a, a) == 0.0
    assert isinstance(pose_distance(a, b), float)


def test_pose_distance_sign_invariant_and_symmetric():
    a = pose([0.1, 0, 0], rot([1, 0, 0], 0.3))
    b = pose([0, 0.2, 0], rot([0, 1, 0], -0.7))
    b_flip = np.concatenate([b[:3], -b[3:]])
    assert pose_distance(a, b_flip) == pytest.approx(pose_distance(a, b), rel=1e-14)
    assert pose_distance(b, a) == pytest.approx(pose_distance(a, b), rel=1e-14)
    # a rotation by pi: the quaternions are orthogonal, d_q = 1
    assert pose_distance(pose([0, 0, 0]), pose([0, 0, 0], rot([0, 0, 1], np.pi))) == pytest.approx(0.5)


def test_pose_distance_broadcasts():
    a = np.stack([pose([0, 0, z]) for z in (0.0, 0.1, 0.2)])  # (3, 7)
    b = np.stack([pose([0, 0, 0]), pose([0, 0, 1.0])])[:, None, :]  # (2, 1, 7)
    d = pose_distance(a, b)
    assert d.shape == (2, 3)
    np.testing.assert_allclose(d, [[0.0, 0.1, 0.2], [1.0, 0.9, 0.8]], atol=1e-14)


def test_nearest_point_by_hand():
    base = np.stack([pose([0, 0, z]) for z in np.linspace(0.5, 0.0, 11)])  # z = 0.5, 0.45, ..., 0
    assert nearest_point(base, pose([0.01, 0, 0.31])) == 4  # z = 0.3
    assert nearest_point(base, pose([0, 0, 0.9])) == 0
    assert nearest_point(base, pose([0, 0, -1.0])) == 10
    # orientation breaks a position tie: rows 2 and 3 equidistant in position, row 3 rotated like the query
    base2 = base.copy()
    base2[3, 3:] = rot([0, 0, 1], 1.0)
    query = pose([0, 0, 0.375], rot([0, 0, 1], 1.0))
    assert nearest_point(base2, query) == 3
    assert nearest_point(base2, query, w_q=0.0) == 2  # tie -> first
    assert isinstance(nearest_point(base, query), int)
    assert nearest_point(base[:1], query) == 0  # one-row trajectory


# ------------------------------------------------------------------------------------------------ residual


def test_pose_residual_by_hand_world_frame():
    base = pose([0.1, 0.2, 0.3], rot([1, 0, 0], np.pi / 2))
    target = pose([0.2, 0.2, 0.25], quat_mul(rot([0, 0, 1], np.pi / 2), rot([1, 0, 0], np.pi / 2)))
    np.testing.assert_allclose(pose_residual(target, base), [0.1, 0.0, -0.05, 0.0, 0.0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(pose_residual(base, base), np.zeros(6), atol=1e-15)


def test_pose_residual_takes_the_short_way_round():
    base = pose([0, 0, 0])
    target = pose([0, 0, 0], rot([0, 0, 1], 1.5 * np.pi))  # = -pi/2 about z
    np.testing.assert_allclose(pose_residual(target, base)[3:], [0, 0, -np.pi / 2], atol=1e-12)


def test_apply_residual_by_hand_and_bounds():
    base = pose([0.1, 0.2, 0.3], rot([1, 0, 0], np.pi / 2))
    out = apply_residual(base, [0.3, 0.4, 0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(out[:3], [0.4, 0.6, 0.3], atol=1e-14)
    np.testing.assert_allclose(out[3:], quat_mul(rot([0, 0, 1], 1.0), rot([1, 0, 0], np.pi / 2)), atol=1e-14)
    bounded = apply_residual(base, [0.3, 0.4, 0.0, 0.0, 0.0, 1.0], max_dp_m=0.1, max_dr_rad=0.5)
    np.testing.assert_allclose(bounded[:3], [0.1 + 0.06, 0.2 + 0.08, 0.3], atol=1e-14)
    np.testing.assert_allclose(bounded[3:], quat_mul(rot([0, 0, 1], 0.5), rot([1, 0, 0], np.pi / 2)), atol=1e-14)
    # a bound larger than the residual changes nothing; a zero bound removes it
    np.testing.assert_allclose(apply_residual(base, [0.01, 0, 0, 0, 0.1, 0], max_dp_m=1.0, max_dr_rad=1.0),
                               apply_residual(base, [0.01, 0, 0, 0, 0.1, 0]), atol=1e-15)
    np.testing.assert_allclose(apply_residual(base, [0.3, 0.4, 0.0, 0.0, 0.0, 1.0], max_dp_m=0.0, max_dr_rad=0.0),
                               base, atol=1e-15)


def test_apply_residual_broadcasts_and_returns_unit_quaternions():
    base = np.stack([pose([0, 0, 0.1 * i], rot([0, 1, 0], 0.2 * i)) for i in range(4)])  # (4, 7)
    residual = np.random.default_rng(0).normal(0, 2.0, (3, 1, 6))  # (3, 1, 6), large rotations
    out = apply_residual(base, residual, max_dr_rad=2.0)
    assert out.shape == (3, 4, 7)
    np.testing.assert_allclose(np.linalg.norm(out[..., 3:], axis=-1), 1.0, atol=1e-14)
    assert np.all(np.sum(out[..., 3:] * base[..., 3:], axis=-1) >= 0.0)  # exp(dr), |dr| <= pi: same hemisphere


def unit_quats(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 20))
def test_property_round_trip_and_sign_invariance(seed, n):
    rng = np.random.default_rng(seed)
    target = np.concatenate([rng.normal(0, 0.3, (n, 3)), unit_quats(n, seed)], -1)
    base = np.concatenate([rng.normal(0, 0.3, (n, 3)), unit_quats(n, seed + 1)], -1)
    res = pose_residual(target, base)
    assert res.shape == (n, 6)
    assert np.all(np.linalg.norm(res[:, 3:], axis=-1) <= np.pi + 1e-12)
    back = apply_residual(base, res)
    np.testing.assert_allclose(back[:, :3], target[:, :3], atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(back[:, 3:] * target[:, 3:], -1)), 1.0, atol=1e-12)
    # flipping the sign of any quaternion changes no residual
    flip_t = target.copy()
    flip_t[:, 3:] *= rng.choice([-1.0, 1.0], (n, 1))
    flip_b = base.copy()
    flip_b[:, 3:] *= rng.choice([-1.0, 1.0], (n, 1))
    np.testing.assert_allclose(pose_residual(flip_t, flip_b), res, atol=1e-12)
    # and the reverse direction: pose_residual(apply_residual(b, r), b) == r for |r_rot| < pi
    r = np.concatenate([rng.normal(0, 0.1, (n, 3)), rng.normal(0, 0.8, (n, 3))], -1)
    r[:, 3:] *= np.minimum(1.0, 3.0 / np.linalg.norm(r[:, 3:], axis=-1, keepdims=True))
    np.testing.assert_allclose(pose_residual(apply_residual(base, r), base), r, atol=1e-10)


def test_inputs_not_mutated():
    base = pose([0.1, 0.2, 0.3], rot([1, 0, 0], 0.4))
    target = pose([0.0, 0.2, 0.3], rot([0, 1, 0], 0.4))
    residual = np.array([0.5, 0, 0, 0, 0, 2.0])
    copies = base.copy(), target.copy(), residual.copy()
    pose_residual(target, base)
    apply_residual(base, residual, max_dp_m=0.1, max_dr_rad=0.1)
    pose_distance(base, target)
    for a, b in zip((base, target, residual), copies):
        np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------------------------------------- bad input

GOOD = pose([0, 0, 0])
NON_UNIT = pose([0, 0, 0], [1.1, 0, 0, 0])
NAN = pose([0, np.nan, 0])


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: pose_distance(GOOD, NON_UNIT), "unit"),
        (lambda: pose_distance(NAN, GOOD), "NaN"),
        (lambda: pose_distance(GOOD[:6], GOOD), "shape"),
        (lambda: pose_distance(np.zeros((2, 7)) + GOOD, np.zeros((3, 7)) + GOOD), "broadcast"),
        (lambda: pose_distance(GOOD, GOOD, w_p=-1.0), "w_p"),
        (lambda: pose_distance(GOOD, GOOD, w_q=np.nan), "w_q"),
        (lambda: nearest_point(np.zeros((0, 7)), GOOD), "empty"),
        (lambda: nearest_point(GOOD, GOOD), r"\(N, 7\)"),
        (lambda: nearest_point(np.stack([GOOD, NON_UNIT]), GOOD), "unit"),
        (lambda: nearest_point(np.stack([GOOD, GOOD]), np.stack([GOOD, GOOD])), r"\(7,\)"),
        (lambda: pose_residual(NON_UNIT, GOOD), "unit"),
        (lambda: pose_residual(GOOD, NAN), "NaN"),
        (lambda: pose_residual(GOOD, GOOD[:4]), "shape"),
        (lambda: apply_residual(GOOD, np.zeros(7)), r"\(\.\.\., 6\)"),
        (lambda: apply_residual(GOOD, [0, 0, np.nan, 0, 0, 0]), "NaN"),
        (lambda: apply_residual(NON_UNIT, np.zeros(6)), "unit"),
        (lambda: apply_residual(np.stack([GOOD] * 2), np.zeros((3, 6))), "broadcast"),
        (lambda: apply_residual(GOOD, np.zeros(6), max_dp_m=-0.1), "max_dp_m"),
        (lambda: apply_residual(GOOD, np.zeros(6), max_dr_rad="big"), "max_dr_rad"),
    ],
)
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call()
