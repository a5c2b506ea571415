"""Untrained policies that roll out in the simulator: their normaliser is fitted around the task's start pose, so
their targets stay within centimetres of it. A bad policy, not one whose targets the robot refuses: a target more
than 5 cm outside the workspace box ends the episode as a fault (``terdagger.robots.safety``, in sim as on the
arm), and an untrained normaliser's targets lie near the base frame's origin."""

import numpy as np

from terdagger.policies.normalization import fit_stats
from terdagger.sim.tasks import get_task

Q_TOOL_DOWN = (0.0, 1.0, 0.0, 0.0)


def near_the_start(handle, task: str = "usb", std_m=(0.01, 0.02, 0.02), seed: int = 0):
    """Fit ``handle``'s normaliser (a base / act policy) to poses around ``task``'s start pose, position spread
    ``std_m`` [m]; returns ``handle``."""
    t = get_task(task)
    rng = np.random.default_rng(seed)
    start = np.array([t.socket_x_m, 0.0, t.socket_height_m + t.start_height_m])
    pos = start + rng.normal(0.0, std_m, (200, 3))
    poses = np.concatenate([pos, np.tile(Q_TOOL_DOWN, (200, 1))], axis=1)
    wrenches = rng.normal(0.0, 1.0, (200, 6))
    handle.model.normalizer.load_stats(fit_stats({"ee_pose": poses, "action": poses, "ee_wrench": wrenches}))
    return handle
