"""terdagger: force-aware, human-in-the-loop imitation learning for precision insertion (TER-DAgger)."""

import os as _os

# Headless rendering: MuJoCo reads MUJOCO_GL when it is first imported, so set it before anything imports it.
_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
