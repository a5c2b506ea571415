"""A SpaceMouse on the server driving the goal of a robot a person at the dashboard took over (``--spacemouse``).

Per fleet tick of ``dt`` [s], with the device's normalised twist ``u`` in ``[-1, 1]^6``
(``teleop.SpaceMousePerson.command``: ``[vx, vy, vz, wx, wy, wz]`` in the robot's base frame, after its dead
zone), as the real cell's teleoperation scales it (``teleop.target.twist_velocity``):

    v = v_max u[:3]   (|v| <= v_max) [m/s],      w = w_max u[3:]   (|w| <= w_max) [rad/s]
    d_xyz = v dt [m],   d_rot = w dt [rad]       -> ``Cell.jog(d_xyz, d_rot)``

so the goal moves as the keyboard's jogs move it (inside the workspace box, recorded the same way). It drives the
robot most recently taken over of those a dashboard human holds now (``Fleet.spacemouse_robot``); a press of
its left button hands that robot back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from terdagger.errors import UsageError

HAND_BACK = "mark"  # the event of the left button (``teleop.MARK``)


@dataclass
class SpaceMouseTick:
    """What the device asks of the driven robot in one tick."""

    d_xyz_m: np.ndarray  # (3,) goal translation [m, base frame]
    d_rot_rad: np.ndarray  # (3,) goal rotation vector [rad, base frame]
    hand_back: bool  # the left button was pressed since the last tick


class SpaceMouseDrive:
    """``person``: a ``teleop.SpaceMousePerson`` (its ``poll()`` reads the device once, without blocking, and
    returns the button presses; ``command()`` the twist of that read). ``max_speed_m_s`` and
    ``max_rot_speed_rad_s``: the goal's speed at full deflection."""

    def __init__(self, person: Any, max_speed_m_s: float, max_rot_speed_rad_s: float) -> None:
        if not (max_speed_m_s > 0 and max_rot_speed_rad_s > 0):
            raise ValueError("the SpaceMouse's speeds must be > 0")
        self.person = person
        self.max_speed_m_s = float(max_speed_m_s)
        self.max_rot_speed_rad_s = float(max_rot_speed_rad_s)

    def read(self, dt_s: float) -> SpaceMouseTick:
        """One read of the device: the goal's motion over ``dt_s`` [s] and whether to hand back."""
        from terdagger.teleop.target import twist_velocity

        events = self.person.poll()
        v, w = twist_velocity(self.person.command(), self.max_speed_m_s, self.max_rot_speed_rad_s)
        return SpaceMouseTick(v * dt_s, w * dt_s, HAND_BACK in events)

    def close(self) -> None:
        self.person.close()


def open_spacemouse(opts, reader: Any = None) -> SpaceMouseDrive | None:
    """The SpaceMouse of ``opts`` (a ``terdagger.options.FleetOptions``): None without ``--spacemouse`` (nothing
    is opened); else the first one found, or ``reader`` (anything with ``read()``, as ``SpaceMousePerson``'s).
    A missing device or pyspacemouse is a one-line :class:`~terdagger.errors.UsageError`."""
    if not opts.spacemouse:
        return None
    from terdagger.teleop.events import SpaceMousePerson

    try:
        person = SpaceMousePerson(reader=reader, buttons=(HAND_BACK,))
    except OSError as exc:
        raise UsageError(f"--spacemouse: {exc}") from None
    return SpaceMouseDrive(person, opts.spacemouse_speed_m_s, opts.spacemouse_rot_speed_rad_s)
