"""Robot interface shared by the MuJoCo simulator (``terdagger.sim.SimRobot``) and a real FR3.

Frames and units: world = robot base frame; poses ``[x, y, z, qw, qx, qy, qz]`` of the TCP [m]; twists
``[v, w]`` [m/s, rad/s]; wrenches ``[fx, fy, fz, tx, ty, tz]`` [N, Nm] applied by the environment on the robot
at the TCP, in the base frame. That is the opposite sign of Franka's ``O_F_ext_hat_K`` (the robot's wrench on the
environment, at the stiffness frame K): ``FrankaRobot`` reports ``-O_F_ext_hat_K`` with the moment moved from K
to the TCP (``terdagger.robots.franka.wrench_from_o_f_ext_hat_k``).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from terdagger.control import ImpedanceGains, TargetReport


@dataclass(frozen=True)
class RobotState:
    time_s: float
    q: np.ndarray  # (7,) joint positions [rad]
    dq: np.ndarray  # (7,) joint velocities [rad/s]
    tau_j_nm: np.ndarray  # (7,) measured joint torques [Nm]
    tau_ext_nm: np.ndarray  # (7,) estimated external joint torques (filtered) [Nm]
    ee_pose: np.ndarray  # (7,) TCP pose in the base frame
    ee_twist: np.ndarray  # (6,) TCP twist in the base frame
    ee_wrench: np.ndarray  # (6,) estimated external wrench F = pinv(J^T) tau_ext
    fault: str | None = None


class Robot(abc.ABC):
    """A torque-controlled arm running the Cartesian impedance law at ``control_dt_s``."""

    control_dt_s: float = 0.001

    @abc.abstractmethod
    def read_state(self) -> RobotState: ...

    @abc.abstractmethod
    def set_target(self, pose: np.ndarray) -> TargetReport:
        """Absolute TCP target pose (7,), checked by :func:`terdagger.robots.safety.check_target` on every robot:
        clipped onto the workspace box within 5 cm of it (and counted); malformed, non-finite or farther outside:
        refused (:class:`~terdagger.robots.safety.TargetRefused` raised, the robot holds and stops, fault latched)."""

    @abc.abstractmethod
    def set_gains(self, gains: ImpedanceGains) -> None:
        """Change stiffness/damping at run time (``ImpedanceGains.compliant()`` for human correction)."""

    @abc.abstractmethod
    def run(self, duration_s: float) -> None:
        """Let the 1 kHz control loop run for ``duration_s`` (simulation: step physics; real: wait)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop safely: hold position (sim) or stop the motion (real)."""

    @property
    @abc.abstractmethod
    def fault(self) -> str | None:
        """Why the robot stopped on its own (latched until :meth:`clear_fault`), or None."""

    @abc.abstractmethod
    def clear_fault(self) -> None:
        """Recover after a fault (real: libfranka's error recovery) and clear the latch; tracking starts again at
        the next target, from the measured pose."""
