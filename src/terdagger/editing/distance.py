"""Pose distance and nearest-point alignment (paper, "Nearest-Point Alignment").

    D(k)  = w_p d_p(x^b_k, x^h_0) + w_q d_q(x^b_k, x^h_0)
    d_p   = || p^b_k - p^h_0 ||_2                      [m]
    d_q   = 1 - |< q^b_k, q^h_0 >|                     [-], in [0, 1], sign-invariant
    k*    = argmin_k D(k)

The paper uses w_p = 1.0 [1/m], w_q = 0.5.
"""

from __future__ import annotations

import numpy as np

from terdagger.editing import _checks

W_P = 1.0  # paper's position weight w_p [1/m]
W_Q = 0.5  # paper's orientation weight w_q [-]


def _distance(a: np.ndarray, b: np.ndarray, w_p: float, w_q: float) -> np.ndarray:
    """Unvalidated ``D`` for pose arrays ``a (..., 7)``, ``b (..., 7)`` (broadcast) -> ``(...)``."""
    d_p_m = np.linalg.norm(a[..., :3] - b[..., :3], axis=-1)  # ||p_a - p_b||_2  [m]
    d_q = 1.0 - np.abs(np.sum(a[..., 3:] * b[..., 3:], axis=-1))  # 1 - |<q_a, q_b>|
    return w_p * d_p_m + w_q * np.clip(d_q, 0.0, 1.0)


def pose_distance(a, b, w_p: float = W_P, w_q: float = W_Q):
    """``D(a, b) = w_p ||p_a - p_b||_2 + w_q (1 - |<q_a, q_b>|)``.

    Args:
        a, b: poses ``(..., 7)`` ``[x, y, z, qw, qx, qy, qz]``, broadcast against each other.
        w_p: position weight [1/m], >= 0.
        w_q: orientation weight, >= 0.

    Returns:
        ``(...)`` distances (a float for two single poses). Invariant to the sign of either quaternion.
    """
    a = _checks.pose_array(a, "a")
    b = _checks.pose_array(b, "b")
    w_p = _checks.weight(w_p, "w_p")
    w_q = _checks.weight(w_q, "w_q")
    try:
        np.broadcast_shapes(a.shape, b.shape)
    except ValueError:
        raise ValueError(f"a {a.shape} and b {b.shape} do not broadcast") from None
    d = _distance(a, b, w_p, w_q)
    return float(d) if d.ndim == 0 else d


def nearest_point(base, query, w_p: float = W_P, w_q: float = W_Q) -> int:
    """``k* = argmin_k D(base[k], query)``, the first minimiser on ties.

    Args:
        base: trajectory ``(Nb, 7)``, Nb >= 1.
        query: one pose ``(7,)`` (the paper's ``x^h_0``).

    Returns:
        The row index ``k*`` in ``[0, Nb - 1]``.
    """
    base = _checks.trajectory(base, "base")
    query = _checks.single_pose(query, "query")
    d = _distance(base, query, _checks.weight(w_p, "w_p"), _checks.weight(w_q, "w_q"))  # (Nb,)
    return int(np.argmin(d))
