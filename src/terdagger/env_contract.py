"""What every insertion environment (the simulated ``InsertionEnv``, the real cell's ``CellEnv``) does the same way:
its policy-step budget, the jam rule, and a fresh budget for an intervention. The DAgger loop and the runtime use
only these public methods, so the same code drives either environment."""

from __future__ import annotations

import numpy as np


class EpisodeClock:
    """The step budget and the jam rule of an insertion environment.

    A jam: the estimated contact force ``|F_xyz|`` stays above ``task.jam_force_n`` for ``task.jam_hold_steps``
    consecutive policy steps (0.1 s at 50 Hz with the defaults). Subclasses reset the clock with
    :meth:`begin_intervention` at every episode start.
    """

    _steps: int = 0
    _jam_count: int = 0

    def begin_intervention(self) -> None:
        """An intervention starts: its own step budget and jam counter (the episode's may be spent)."""
        self._steps = 0
        self._jam_count = 0

    def episode_log(self) -> dict:
        """What the environment logs about the episode since ``reset``, beyond the rollout's arrays: JSON-ready,
        added to the episode's line of a rollout log. Nothing in simulation; the cell's frame ages."""
        return {}

    @property
    def steps(self) -> int:
        """Policy steps since ``reset`` or the last ``begin_intervention`` (the budget ``max_steps`` counts)."""
        return self._steps

    def _jammed(self, wrench: np.ndarray, task) -> bool:
        """Count one step of the jam rule on the measured wrench ``(6,)``; True once the force was held long enough."""
        force_n = float(np.linalg.norm(np.asarray(wrench, dtype=np.float64)[:3]))
        self._jam_count = self._jam_count + 1 if force_n > task.jam_force_n else 0
        return self._jam_count >= task.jam_hold_steps
