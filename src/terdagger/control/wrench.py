"""External wrench estimate from joint torques: ``F = pinv(J^T) tau_ext`` (the paper's eq. 2).

The wrench is the one the environment applies on the robot at the TCP, expressed in the base frame, ordered
``[fx, fy, fz, tx, ty, tz]`` [N, Nm]: the opposite sign of Franka's ``O_F_ext_hat_K`` (the robot's wrench on the
environment; ``terdagger.robots.franka.wrench_from_o_f_ext_hat_k`` converts it).
"""

from __future__ import annotations

import numpy as np

from terdagger.control._kernel import lowpass_inplace


def estimate_wrench(J: np.ndarray, tau_ext_nm: np.ndarray) -> np.ndarray:
    """``F = pinv(J^T) tau_ext`` for a full-row-rank ``J (6, n)``.

    ``pinv(J^T) = (J J^T)^{-1} J``, so ``F`` solves ``(J J^T) F = J tau_ext``: the same result as ``pinv`` and
    about 3x cheaper (NOTES.md). Returns ``(6,)``.
    """
    return np.linalg.solve(J @ J.T, J @ tau_ext_nm)


class WrenchEstimator:
    """Franka-like estimator: first-order low-pass on ``tau_ext`` at the control rate, then ``pinv(J^T)``.

    ``cutoff_hz = 0`` disables the filter. The filter is the discrete exponential smoother
    ``y_k = y_{k-1} + a (x_k - y_{k-1})`` with ``a = 1 - exp(-2 pi f_c dt)``.
    """

    def __init__(self, n_joints: int = 7, dt_s: float = 0.001, cutoff_hz: float = 30.0) -> None:
        if cutoff_hz < 0:
            raise ValueError(f"cutoff_hz must be >= 0, got {cutoff_hz}")
        self.alpha = 1.0 if cutoff_hz == 0 else 1.0 - float(np.exp(-2.0 * np.pi * cutoff_hz * dt_s))
        self.tau_filtered_nm = np.zeros(n_joints)
        self._primed = False

    def reset(self) -> None:
        self.tau_filtered_nm[:] = 0.0
        self._primed = False

    @property
    def primed(self) -> bool:
        """True once the filter holds a sample (from then on every update is the plain smoother step)."""
        return self._primed

    def update(self, tau_ext_nm: np.ndarray) -> None:
        """Feed one control-rate sample of the external joint torques ``(n,)`` [Nm]."""
        if not self._primed:
            self.tau_filtered_nm[:] = tau_ext_nm
            self._primed = True
        else:
            lowpass_inplace(self.tau_filtered_nm, tau_ext_nm, self.alpha)

    def wrench(self, J: np.ndarray) -> np.ndarray:
        """The filtered wrench ``(6,)`` at the TCP whose Jacobian is ``J (6, n)``."""
        return estimate_wrench(J, self.tau_filtered_nm)
