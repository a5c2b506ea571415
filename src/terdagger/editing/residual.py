"""Pose residuals: the label ``ΔA_{t+1} = target - Â_{t+1}`` and the executed action ``Â_{t+1} + ΔA_{t+1}``.

The paper writes both with ``+``/``-``; on poses we read them as

    pose_residual(x_t, Â) = [ p_t - p_b ,  log(q_t ⊗ conj(q_b)) ]            (6,)  [m, rad]
    apply_residual(Â, Δ)  = [ p_b + Δp ,  exp(Δr) ⊗ q_b ]                    (7,)

``Δr`` is a world-frame rotation vector (axis * angle, |Δr| <= π), the same convention as
:func:`terdagger.geometry.orientation_error`, so ``apply_residual(b, pose_residual(t, b)) == t``
up to the sign of the quaternion, and ``pose_residual`` ignores the sign of either input.
"""

from __future__ import annotations

import numpy as np

from terdagger.editing import _checks
from terdagger.geometry import as_float_array, orientation_error, quat_exp, quat_mul, quat_normalize


def pose_residual(target, base_action) -> np.ndarray:
    """``[p_t - p_b, rotvec(q_t ⊗ conj(q_b))]``.

    Args:
        target: poses ``(..., 7)``.
        base_action: poses ``(..., 7)``, broadcast against ``target``.

    Returns:
        ``(..., 6)``: position difference [m], then world-frame rotation vector [rad], norm in [0, π].
    """
    target = _checks.pose_array(target, "target")
    base_action = _checks.pose_array(base_action, "base_action")
    try:
        np.broadcast_shapes(target.shape, base_action.shape)
    except ValueError:
        raise ValueError(f"target {target.shape} and base_action {base_action.shape} do not broadcast") from None
    return _residual(target, base_action)


def _residual(target: np.ndarray, base_action: np.ndarray) -> np.ndarray:
    """Unvalidated :func:`pose_residual`."""
    dp_m = target[..., :3] - base_action[..., :3]
    dr_rad = orientation_error(target[..., 3:], base_action[..., 3:])  # log(q_t ⊗ conj(q_b))
    dp_m, dr_rad = np.broadcast_arrays(dp_m, dr_rad)
    return np.concatenate([dp_m, dr_rad], axis=-1)


def _clip_norm(v: np.ndarray, max_norm: float | None) -> np.ndarray:
    """Scale each row of ``v (..., 3)`` down to norm ``<= max_norm`` (direction kept)."""
    if max_norm is None:
        return v
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    scale = np.where(norm > max_norm, max_norm / np.where(norm > 0.0, norm, 1.0), 1.0)
    return v * scale


def apply_residual(base_action, residual, *, max_dp_m: float | None = None, max_dr_rad: float | None = None):
    """``[p_b + Δp, exp(Δr) ⊗ q_b]``, optionally bounding ``||Δp|| <= max_dp_m`` and ``||Δr|| <= max_dr_rad``.

    Args:
        base_action: poses ``(..., 7)`` (the base policy's ``Â_{t+1}``).
        residual: ``(..., 6)`` ``[Δp [m], Δr [rad]]``, broadcast against ``base_action``.
        max_dp_m: if given (>= 0), a residual translation longer than this is scaled down to it [m].
        max_dr_rad: if given (>= 0), a residual rotation larger than this is scaled down to it [rad].

    Returns:
        ``(..., 7)`` poses with unit quaternions (on the hemisphere of ``q_b`` when ``||Δr|| <= π``).
    """
    base_action = _checks.pose_array(base_action, "base_action")
    residual = as_float_array(residual, "residual")
    if residual.shape[-1:] != (6,):
        raise ValueError(f"residual must have shape (..., 6) [dx, dy, dz, rx, ry, rz], got {residual.shape}")
    try:
        np.broadcast_shapes(base_action.shape[:-1], residual.shape[:-1])
    except ValueError:
        raise ValueError(f"base_action {base_action.shape} and residual {residual.shape} do not broadcast") from None
    if max_dp_m is not None:
        max_dp_m = _checks.weight(max_dp_m, "max_dp_m")
    if max_dr_rad is not None:
        max_dr_rad = _checks.weight(max_dr_rad, "max_dr_rad")
    dp_m = _clip_norm(residual[..., :3], max_dp_m)
    dr_rad = _clip_norm(residual[..., 3:], max_dr_rad)
    p = base_action[..., :3] + dp_m
    q = quat_normalize(quat_mul(quat_exp(dr_rad), base_action[..., 3:]))  # exp(Δr) ⊗ q_b
    return np.concatenate([p, q], axis=-1)  # both (batch..., .) with the broadcast batch shape
