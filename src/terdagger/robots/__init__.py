"""The ``Robot`` interface: everything above ``sim`` and ``robots`` reaches a robot only through it."""

from terdagger.robots.base import Robot, RobotState

__all__ = ["Robot", "RobotState"]
