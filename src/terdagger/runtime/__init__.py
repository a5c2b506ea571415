"""The execution loop: base policy (1 Hz chunks) + residual (50 Hz) + detector (50 Hz) on a robot.

``run_policy`` drives a gymnasium ``InsertionEnv`` now; the loop only talks to the environment's
``reset``/``step`` and the policy runners, so a real-robot environment with the same observation keys
slots in unchanged.
"""

from terdagger.runtime.rollout import TERMINATIONS, Rollout, run_policy

__all__ = ["TERMINATIONS", "Rollout", "run_policy"]
