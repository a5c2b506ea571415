"""Pose and quaternion maths shared by every package.

Conventions (see docs/architecture.md):
  * a pose is ``[x, y, z, qw, qx, qy, qz]`` — metres, unit quaternion in MuJoCo's (w, x, y, z) order;
  * a rotation vector ``r`` is axis * angle [rad]; ``exp(r)`` is the quaternion it generates;
  * every function broadcasts over leading dimensions ``(..., 4)`` / ``(..., 7)``.

All functions are pure numpy and never mutate their inputs.
"""

from __future__ import annotations

import numpy as np

UNIT_TOL = 1e-3  # |‖q‖ - 1| allowed before a quaternion is rejected as non-unit


def as_float_array(x, name: str = "array") -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr!r}")
    return arr


def validate_quat(q, name: str = "quaternion", tol: float = UNIT_TOL) -> np.ndarray:
    """Return ``q`` as float64 after checking shape ``(..., 4)``, finiteness and unit norm."""
    q = as_float_array(q, name)
    if q.shape[-1:] != (4,):
        raise ValueError(f"{name} must have shape (..., 4) [qw, qx, qy, qz], got {q.shape}")
    norm = np.linalg.norm(q, axis=-1)
    if np.any(np.abs(norm - 1.0) > tol):
        bad = np.atleast_1d(norm)[np.abs(np.atleast_1d(norm) - 1.0) > tol][0]
        raise ValueError(f"{name} must be a unit quaternion (|q| = 1 +/- {tol}), got norm {bad:.6g}")
    return q


def validate_pose(pose, name: str = "pose", tol: float = UNIT_TOL) -> np.ndarray:
    """Return ``pose`` as float64 after checking shape ``(..., 7)``, finiteness and a unit quaternion."""
    pose = as_float_array(pose, name)
    if pose.shape[-1:] != (7,):
        raise ValueError(f"{name} must have shape (..., 7) [x, y, z, qw, qx, qy, qz], got {pose.shape}")
    validate_quat(pose[..., 3:], f"{name} quaternion", tol)
    return pose


def quat_normalize(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_conj(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_canonical(q) -> np.ndarray:
    """The representative of ``±q`` with ``qw >= 0``."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_align(q, ref) -> np.ndarray:
    """``±q`` on the hemisphere of ``ref`` (``<q, ref> >= 0``)."""
    q = np.asarray(q, dtype=np.float64)
    dot = np.sum(q * np.asarray(ref, dtype=np.float64), axis=-1, keepdims=True)
    return np.where(dot < 0.0, -q, q)


def quat_exp(rotvec) -> np.ndarray:
    """Unit quaternion of rotation vector ``r``: ``[cos(|r|/2), sin(|r|/2) r/|r|]``."""
    r = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a, with its Taylor series near 0 (1/2 - a^2/48)
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), k * r], axis=-1)


def quat_log(q) -> np.ndarray:
    """Rotation vector of unit quaternion ``q`` (shortest rotation: the sign of ``q`` does not matter)."""
    q = quat_canonical(q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-12
    k = np.where(small, 2.0 / np.where(w == 0, 1.0, w), angle / np.where(small, 1.0, s))
    return k * v


def quat_to_mat(q) -> np.ndarray:
    """Rotation matrix ``(..., 3, 3)`` of unit quaternion ``q``."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def mat_to_quat(R) -> np.ndarray:
    """Unit quaternion (``qw >= 0``) of rotation matrix ``R (3, 3)`` (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        return np.stack([mat_to_quat(r) for r in R.reshape(-1, 3, 3)]).reshape(R.shape[:-2] + (4,))
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_canonical(quat_normalize(np.array(q)))


def quat_rotate(q, v) -> np.ndarray:
    """Rotate vector(s) ``v (..., 3)`` by unit quaternion ``q``."""
    return np.einsum("...ij,...j->...i", quat_to_mat(q), np.asarray(v, dtype=np.float64))


def orientation_error(q_desired, q) -> np.ndarray:
    """World-frame rotation vector taking ``q`` to ``q_desired``: ``log(q_d * conj(q))`` [rad]."""
    return quat_log(quat_mul(q_desired, quat_conj(q)))


def pose_from_pos_quat(p, q) -> np.ndarray:
    return np.concatenate([np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)], axis=-1)


def pose_interp(pose_a, pose_b, s) -> np.ndarray:
    """The pose(s) a fraction ``s`` (scalar or ``(n,)``) of the way from ``pose_a`` to ``pose_b`` (both ``(7,)``):
    linear in position, slerp in orientation, ``q = exp(s log(q_b q_a^-1)) q_a`` (the short way: ``q_b`` on
    ``q_a``'s hemisphere). Returns ``(7,)`` or ``(n, 7)``."""
    a, b = np.asarray(pose_a, dtype=np.float64), np.asarray(pose_b, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)[..., None]
    p = a[:3] + s * (b[:3] - a[:3])
    r = quat_log(quat_mul(quat_align(b[3:], a[3:]), quat_conj(a[3:])))  # rotation a -> b (world frame)
    q = quat_mul(quat_exp(s * r), a[3:])
    return np.concatenate([p, quat_align(q, a[3:])], axis=-1)
