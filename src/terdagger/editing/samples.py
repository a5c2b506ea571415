"""Residual training data (paper, "Residual Training Data Generation").

With ``k = k*``, ``s = max(0, k - N)`` and the edited segment ``x~`` (indexed by base index), each
sample is ``(x_t, Â_{t+1}, ΔA_{t+1})`` from one of four regions:

    pre         t in [0, s-1]       x_t = x^b_t   ΔA = 0
    transition  t in [s, k-1]       x_t = x^b_t   ΔA = x~_{t+1} ⊖ Â_{t+1}
    human       t in [0, n_h-2]     x_t = x^h_t   ΔA = x^h_{t+1} ⊖ Â^base_{t+1}
    post        t in [k, n_b-1]     x_t = x^b_t   ΔA = Ã_{t+1} ⊖ Â_{t+1},
                                    Ã_{t+1} = argmin_{x^h_i} d_p(x^h_i, Â_{t+1}) + 0.5 d_q(x^h_i, Â_{t+1})

where ``a ⊖ b`` is :func:`~terdagger.editing.pose_residual`. The pre, transition and post regions
cover every base step exactly once. ``regions`` selects a subset (the paper's Table 5 ablation).

``human_targets`` (optional, not in the paper): the human's *commanded* poses ``u^h_t`` (the target sent at step
``t``, like ``Â_{t+1}``) replace the measured ``x^h_{t+1}`` in the human label (``ΔA = u^h_t ⊖ Â^base_{t+1}``) and
in the post region's nearest-pose search, so that labels compare commands with commands. Under impedance control a
command leads the measured pose (``K^-1`` times the force it must apply: damping in free motion, friction in
the socket); a label built from measured poses asks the residual to take that lead away.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from terdagger.editing import _checks
from terdagger.editing.distance import _distance
from terdagger.editing.residual import _residual
from terdagger.editing.segment import N_POINTS
from terdagger.editing.trajectory import PAPER_WEIGHTS, EditWeights, _correct, _frozen

REGIONS = ("pre", "transition", "human", "post")  # region code = index in this tuple
PRE, TRANSITION, HUMAN, POST = range(4)
SOURCE_BASE, SOURCE_HUMAN = 0, 1


@dataclass(frozen=True)
class ResidualSamples:
    """Residual supervision, one row per sample (S rows, arrays read-only), ordered pre, transition, human, post.

    Attributes:
        source: ``(S,)`` int, 0 = base rollout, 1 = human demonstration.
        t: ``(S,)`` int, the step index into that source.
        region: ``(S,)`` int, 0 pre, 1 transition, 2 human, 3 post (``REGIONS[region]``).
        state: ``(S, 7)`` the pose ``x_t``.
        base_action: ``(S, 7)`` the base policy's action ``Â_{t+1}``.
        residual: ``(S, 6)`` the label ``ΔA_{t+1}`` ``[Δp [m], Δr [rad]]``.
        k_star: the alignment index ``k*`` into the base rollout.
        start: ``s = max(0, k* - N)``.
    """

    source: np.ndarray
    t: np.ndarray
    region: np.ndarray
    state: np.ndarray
    base_action: np.ndarray
    residual: np.ndarray
    k_star: int
    start: int

    def __len__(self) -> int:
        return int(self.t.shape[0])


def _region_codes(regions) -> set[int]:
    if isinstance(regions, str):
        raise ValueError(f"regions must be a sequence of region names from {REGIONS}, got the string {regions!r}")
    try:
        names = list(regions)
    except TypeError:
        raise ValueError(f"regions must be a sequence of region names from {REGIONS}, got {regions!r}") from None
    bad = [r for r in names if r not in REGIONS]
    if bad:
        raise ValueError(f"unknown region(s) {bad}; valid regions are {REGIONS}")
    if len(set(names)) != len(names):
        raise ValueError(f"regions contains duplicates: {names}")
    return {REGIONS.index(r) for r in names}


def _paired(poses, actions, pose_name: str, action_name: str) -> tuple[np.ndarray, np.ndarray]:
    poses = _checks.trajectory(poses, pose_name)
    actions = _checks.trajectory(actions, action_name)
    if actions.shape != poses.shape:
        raise ValueError(
            f"{action_name} must have one action per state of {pose_name}: shape {poses.shape}, got {actions.shape}"
        )
    return poses, actions


def residual_samples(
    base_poses,
    base_actions,
    human_poses,
    human_base_actions,
    n_points: int = N_POINTS,
    regions=REGIONS,
    *,
    weights: EditWeights = PAPER_WEIGHTS,
    human_targets=None,
) -> ResidualSamples:
    """Build the residual-policy samples of one intervention.

    Args:
        base_poses: ``(n_b, 7)`` base rollout ``x^b_t``.
        base_actions: ``(n_b, 7)``, ``base_actions[t] = Â_{t+1}`` computed at step ``t`` of the rollout.
        human_poses: ``(n_h, 7)`` human demonstration ``x^h_t``.
        human_base_actions: ``(n_h, 7)``, the base policy's action ``Â^base_{t+1}`` evaluated on the
            demonstration's state at step ``t`` (same receding-horizon scheme); the last row is unused.
        n_points: ``N`` >= 1.
        regions: which of ``("pre", "transition", "human", "post")`` to produce.
        weights: the edit's weights (:class:`~terdagger.editing.EditWeights`; default the paper's); its
            ``w_p, w_q`` weigh ``D`` both for ``k*`` and for the post region's nearest human pose.
        human_targets: ``(n_h, 7)`` commanded poses of the demonstration (row ``t`` sent at step ``t``), or
            None (the paper: the measured ``x^h``); see the module docstring.

    Returns:
        :class:`ResidualSamples`.
    """
    base_poses, base_actions = _paired(base_poses, base_actions, "base_poses", "base_actions")
    human_poses, human_base_actions = _paired(human_poses, human_base_actions, "human_poses", "human_base_actions")
    if human_targets is None:  # the paper: measured poses, x^h_{t+1} the target of step t
        human_next, human_set = human_poses[1:], human_poses
    else:
        human_targets = _paired(human_poses, human_targets, "human_poses", "human_targets")[1]
        human_next, human_set = human_targets[:-1], human_targets
    codes = _region_codes(regions)
    n_points = _checks.count(n_points, "n_points", 1)
    k, s, seg, _ = _correct(base_poses, human_poses, n_points, weights)
    n_b, n_h = base_poses.shape[0], human_poses.shape[0]

    parts = []  # (source, t (R,), region, state (R,7), base_action (R,7), residual (R,6))
    if PRE in codes:  # ΔA = 0
        t = np.arange(0, s)
        parts.append((SOURCE_BASE, t, PRE, base_poses[t], base_actions[t], np.zeros((t.size, 6))))
    if TRANSITION in codes:  # ΔA = x~_{t+1} ⊖ Â_{t+1}, x~ indexed by base index (seg[i] = x~_{s+i})
        t = np.arange(s, k)
        res = _residual(seg[t + 1 - s], base_actions[t])
        parts.append((SOURCE_BASE, t, TRANSITION, base_poses[t], base_actions[t], res))
    if HUMAN in codes:  # ΔA = x^h_{t+1} ⊖ Â^base_{t+1}  (or u^h_t ⊖ Â^base_{t+1})
        t = np.arange(0, n_h - 1)
        res = _residual(human_next[t], human_base_actions[t])
        parts.append((SOURCE_HUMAN, t, HUMAN, human_poses[t], human_base_actions[t], res))
    if POST in codes:  # ΔA = Ã_{t+1} ⊖ Â_{t+1}, Ã the human pose nearest to Â_{t+1}
        t = np.arange(k, n_b)
        d = _distance(base_actions[t][:, None, :], human_set[None, :, :], weights.w_p, weights.w_q)  # (R, n_h)
        nearest = human_set[np.argmin(d, axis=1)]  # (R, 7)
        res = _residual(nearest, base_actions[t])
        parts.append((SOURCE_BASE, t, POST, base_poses[t], base_actions[t], res))

    def cat(i: int, width: int | None, dtype) -> np.ndarray:
        if not parts:
            return np.zeros((0,) if width is None else (0, width), dtype=dtype)
        if width is None and i in (0, 2):
            return np.concatenate([np.full(p[1].size, p[i], dtype=dtype) for p in parts])
        return np.concatenate([np.asarray(p[i], dtype=dtype) for p in parts], axis=0)

    return ResidualSamples(
        source=_frozen(cat(0, None, np.int64)),
        t=_frozen(cat(1, None, np.int64)),
        region=_frozen(cat(2, None, np.int64)),
        state=_frozen(cat(3, 7, np.float64)),
        base_action=_frozen(cat(4, 7, np.float64)),
        residual=_frozen(cat(5, 6, np.float64)),
        k_star=k,
        start=s,
    )
