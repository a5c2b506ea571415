"""Teleoperation of the target pose: a normalised twist command integrated at the policy rate, rate limited.

Per step of ``dt_s`` [s], with the command ``u`` in ``[-1, 1]^6`` (``[vx, vy, vz, wx, wy, wz]``, base frame):

    v = v_max u[:3]          |v| <= v_max          (the translation's norm is limited, not each axis)
    w = w_max u[3:]          |w| <= w_max
    p <- p + v dt,   q <- exp(w dt) q              (rotation about base-frame axes)

and the target never leads the measured TCP by more than ``max_lead_m`` (a person who pushes the device against
a contact does not wind up a spring that snaps when the contact gives way).
"""

from __future__ import annotations

import numpy as np

from terdagger.geometry import quat_exp, quat_mul, quat_normalize


def twist_velocity(
    command: np.ndarray, max_speed_m_s: float, max_rot_speed_rad_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The velocity ``v (3,)`` [m/s] and angular velocity ``w (3,)`` [rad/s] of the normalised twist ``command``
    ``(6,)``: ``v = v_max u[:3]``, ``w = w_max u[3:]``, each norm limited (``u`` clipped to [-1, 1]; a non-finite
    command is zero)."""
    u = np.clip(np.asarray(command, dtype=np.float64).reshape(6), -1.0, 1.0)
    if not np.all(np.isfinite(u)):
        u = np.zeros(6)
    v = max_speed_m_s * u[:3]
    n = np.linalg.norm(v)
    if n > max_speed_m_s:
        v *= max_speed_m_s / n
    w = max_rot_speed_rad_s * u[3:]
    n = np.linalg.norm(w)
    if n > max_rot_speed_rad_s:
        w *= max_rot_speed_rad_s / n
    return v, w


class TeleopTarget:
    def __init__(
        self,
        pose: np.ndarray,
        max_speed_m_s: float = 0.05,
        max_rot_speed_rad_s: float = 0.3,
        max_lead_m: float = 0.01,
    ) -> None:
        if not (max_speed_m_s > 0 and max_rot_speed_rad_s > 0 and max_lead_m > 0):
            raise ValueError("teleop speeds and max_lead_m must be > 0")
        self.pose = np.asarray(pose, dtype=np.float64).copy()
        self.max_speed_m_s = float(max_speed_m_s)
        self.max_rot_speed_rad_s = float(max_rot_speed_rad_s)
        self.max_lead_m = float(max_lead_m)

    def step(self, command: np.ndarray, dt_s: float, measured: np.ndarray | None = None) -> np.ndarray:
        """The next target pose ``(7,)`` after ``dt_s`` of ``command`` ``(6,)``; ``measured`` (7,) bounds the lead."""
        v, w = twist_velocity(command, self.max_speed_m_s, self.max_rot_speed_rad_s)
        p = self.pose[:3] + v * dt_s
        if measured is not None:
            lead = p - np.asarray(measured, dtype=np.float64)[:3]
            d = np.linalg.norm(lead)
            if d > self.max_lead_m:
                p = measured[:3] + lead * (self.max_lead_m / d)
        q = quat_normalize(quat_mul(quat_exp(w * dt_s), self.pose[3:]))
        self.pose = np.concatenate([p, q])
        return self.pose.copy()
