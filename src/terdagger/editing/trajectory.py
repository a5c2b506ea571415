"""The corrected trajectory (paper, Eq. "corrected_traj").

k*        = argmin_k D(x^b_k, x^h_0)
X~        = edit_segment(X_b, k*, x^h_0)        over base indices s = max(0, k* - N) .. k*
X_correct = [x^b_0, ..., x^b_{s-1},  X~,  x^h_1, ..., x^h_{n_h-1}]     (k* + n_h rows)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from terdagger.editing import _checks
from terdagger.editing.distance import W_P, W_Q, _distance
from terdagger.editing.segment import LAMBDA_E, LAMBDA_Q, LAMBDA_S, N_POINTS, _edit, segment_start


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class CorrectedTrajectory:
    """Result of :func:`correct_trajectory` (arrays are read-only).

    Attributes:
        poses: ``(k_star + n_h, 7)`` ``X_correct``.
        k_star: index of the base pose nearest to ``x^h_0``.
        start: ``s = max(0, k_star - N)``, first base index of the edited segment.
        segment: ``(k_star - start + 1, 7)`` the edited transition ``X~`` (``poses[start:k_star + 1]``).
    """

    poses: np.ndarray
    k_star: int
    start: int
    segment: np.ndarray


@dataclass(frozen=True, kw_only=True)
class EditWeights:
    """The weights of the trajectory edit; the defaults are the paper's. Validated on construction.

    Attributes:
        lambda_s, lambda_e: smoothness and endpoint weights of the segment edit, >= 0.
        lambda_q: ``(lambda_q^f, lambda_q^s, lambda_q^e)``, each >= 0.
        hard_endpoint: impose ``x~_k = x^h_0`` exactly (the paper); see :func:`~terdagger.editing.edit_segment`.
        w_p, w_q: weights of the alignment distance ``D`` [1/m], [-].
    """

    lambda_s: float = LAMBDA_S
    lambda_e: float = LAMBDA_E
    lambda_q: tuple[float, float, float] = LAMBDA_Q
    hard_endpoint: bool = True
    w_p: float = W_P
    w_q: float = W_Q

    def __post_init__(self) -> None:
        for name in ("lambda_s", "lambda_e", "w_p", "w_q"):
            object.__setattr__(self, name, _checks.weight(getattr(self, name), name))
        object.__setattr__(self, "lambda_q", _checks.quat_weights(self.lambda_q))
        object.__setattr__(self, "hard_endpoint", bool(self.hard_endpoint))


PAPER_WEIGHTS = EditWeights()


def _correct(base: np.ndarray, human: np.ndarray, n_points: int, w: EditWeights):
    """Unvalidated :func:`correct_trajectory` -> ``(k, s, segment (m, 7), poses)``."""
    k = int(np.argmin(_distance(base, human[0], w.w_p, w.w_q)))
    s = segment_start(k, n_points)
    seg = _edit(base[s : k + 1], human[0], w.lambda_s, w.lambda_e, w.lambda_q, hard=w.hard_endpoint)
    poses = np.concatenate([base[:s], seg, human[1:]], axis=0)
    return k, s, seg, poses


def correct_trajectory(
    base, human, n_points: int = N_POINTS, *, weights: EditWeights = PAPER_WEIGHTS
) -> CorrectedTrajectory:
    """Align the human correction to the base trajectory and splice in a smooth transition.

    Args:
        base: ``(n_b, 7)`` base trajectory ``X_b``, n_b >= 1.
        human: ``(n_h, 7)`` human correction ``X_h``, n_h >= 1.
        n_points: ``N`` >= 1, the length of the edited window.
        weights: the edit's and the alignment's weights (:class:`EditWeights`; default the paper's).

    Returns:
        :class:`CorrectedTrajectory`. Base prefix and human suffix rows are copied as given.
    """
    base = _checks.trajectory(base, "base")
    human = _checks.trajectory(human, "human")
    n_points = _checks.count(n_points, "n_points", 1)
    k, s, seg, poses = _correct(base, human, n_points, weights)
    return CorrectedTrajectory(poses=_frozen(poses), k_star=k, start=s, segment=_frozen(seg))
