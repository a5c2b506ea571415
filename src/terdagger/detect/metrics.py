"""Episode-level evaluation of failure detectors (pure numpy).

Inputs are per-episode score traces (``(T_i,)`` each, one score per policy step, e.g. recorded
from a :class:`~terdagger.detect.Detector`) and labels ``failed`` (True = the episode failed).
A failure is the positive class. An episode is *flagged* when its largest score exceeds the
threshold: ``max_t e_t > c``.

Threshold choice follows the paper (Sec. IV-C): the largest ``c`` that keeps 100 % recall of the
failures, which also maximises precision (precision can only grow with ``c`` while recall stays
at 100 %). With ``m`` the smallest per-episode maximum among failures, that is the largest float
below ``m``. To estimate how it generalises, :func:`evaluate_split` chooses it on one half of the
episodes and reports precision, recall, false alarms and lead times on the other half.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .detectors import CONTACT_N


def check_traces(traces: Sequence[np.ndarray], name: str = "traces") -> list[np.ndarray]:
    """Each trace as a float64 ``(T_i,)`` array; refuses empty, non-1-D or non-finite ones (episode named)."""
    if len(traces) == 0:
        raise ValueError(f"{name}: no episodes")
    out = []
    for i, tr in enumerate(traces):
        a = np.asarray(tr, dtype=np.float64)
        if a.ndim != 1 or a.size == 0:
            raise ValueError(f"{name}: episode {i} must be a non-empty 1-D score trace, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: episode {i} has NaN/inf at step {int(np.argmax(~np.isfinite(a)))}")
        out.append(a)
    return out


def check_labels(failed: Sequence[bool] | np.ndarray, n: int) -> np.ndarray:
    """``failed`` as a bool ``(n,)`` array (True = failure); refuses other lengths or non-0/1 values."""
    f = np.asarray(failed)
    if f.shape != (n,):
        raise ValueError(f"failed must have one label per episode, shape ({n},), got {f.shape}")
    if f.dtype != np.bool_:
        if not np.isin(f, (0, 1)).all():
            raise ValueError("failed must be booleans (True = failure) or 0/1")
        f = f.astype(np.bool_)
    return f


def episode_max(traces: Sequence[np.ndarray]) -> np.ndarray:
    """``(N,)`` the largest score of each episode."""
    return np.array([t.max() for t in check_traces(traces)])


@dataclass(frozen=True)
class Confusion:
    """Episode counts with failure as the positive class; rates are nan where undefined."""

    tp: int  # failures flagged
    fp: int  # successes flagged (false alarms)
    fn: int  # failures missed
    tn: int  # successes not flagged

    @property
    def precision(self) -> float:
        """tp / (tp + fp); nan when nothing was flagged."""
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else math.nan

    @property
    def recall(self) -> float:
        """tp / (tp + fn); nan without failures."""
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else math.nan

    @property
    def false_alarm_rate(self) -> float:
        """fp / (fp + tn): the fraction of successful episodes flagged; nan without successes."""
        return self.fp / (self.fp + self.tn) if self.fp + self.tn else math.nan


def confusion(flagged: np.ndarray, failed: np.ndarray) -> Confusion:
    """Counts from ``(N,)`` bool flags and ``(N,)`` bool labels."""
    flagged = np.asarray(flagged, dtype=bool)
    failed = np.asarray(failed, dtype=bool)
    if flagged.shape != failed.shape:
        raise ValueError(f"flagged {flagged.shape} and failed {failed.shape} must have the same shape")
    return Confusion(
        tp=int(np.sum(flagged & failed)),
        fp=int(np.sum(flagged & ~failed)),
        fn=int(np.sum(~flagged & failed)),
        tn=int(np.sum(~flagged & ~failed)),
    )


@dataclass(frozen=True)
class ThresholdChoice:
    """Result of :func:`choose_threshold`.

    Attributes:
        threshold: c, the largest float below ``min_failure_max``.
        confusion: counts on the episodes it was chosen on (recall 1 by construction).
        min_failure_max: the smallest per-episode maximum among failures.
        n_tied_successes: successes whose maximum equals ``min_failure_max`` exactly: flagged at any
            threshold that keeps 100 % recall.
        note: a warning about the data ('' when none).
    """

    threshold: float
    confusion: Confusion
    min_failure_max: float
    n_tied_successes: int
    note: str = ""


def choose_threshold(max_scores: np.ndarray, failed: Sequence[bool] | np.ndarray) -> ThresholdChoice:
    """The paper's threshold: the largest ``c`` with 100 % recall of failures (flag: ``max > c``).

    Args:
        max_scores: ``(N,)`` per-episode maximum score (see :func:`episode_max`).
        failed: ``(N,)`` True for failed episodes.

    Raises:
        ValueError: no failures (recall is undefined and nothing bounds the threshold), or bad input.
    """
    m = np.asarray(max_scores, dtype=np.float64)
    if m.ndim != 1 or m.size == 0 or not np.isfinite(m).all():
        raise ValueError(f"max_scores must be a non-empty finite (N,) array, got shape {m.shape}")
    f = check_labels(failed, m.size)
    if not f.any():
        raise ValueError(
            f"all {m.size} episodes succeeded: with no failure, 100 % recall does not bound the threshold; "
            "calibrate on episodes that include failures"
        )
    m_fail = float(m[f].min())
    c = float(np.nextafter(m_fail, -np.inf))
    tied = int(np.sum(~f & (m == m_fail)))
    note = ""
    if f.all():
        note = (
            f"all {m.size} episodes failed: precision is trivially 1 and only the failures bound the "
            "threshold; include successful episodes to measure false alarms"
        )
        warnings.warn(note, stacklevel=2)
    elif tied:
        note = f"{tied} successful episode(s) tie the smallest failure maximum {m_fail:g} and stay flagged"
    return ThresholdChoice(c, confusion(m > c, f), m_fail, tied, note)


def stratified_halves(
    failed: Sequence[bool] | np.ndarray, seed: int | np.random.Generator = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Split episode indices into two halves with the failures and the successes each split evenly.

    Returns:
        ``(calibration, evaluation)`` sorted index arrays; with an odd count the extra episode of each
        class goes to the calibration half.
    """
    f = np.asarray(failed, dtype=bool)
    rng = np.random.default_rng(seed)
    a, b = [], []
    for cls in (True, False):
        idx = rng.permutation(np.flatnonzero(f == cls))
        k = (idx.size + 1) // 2
        a.append(idx[:k])
        b.append(idx[k:])
    return np.sort(np.concatenate(a)), np.sort(np.concatenate(b))


def first_alarm(trace: np.ndarray, threshold: float) -> int | None:
    """Index of the first step with ``score > threshold``, or None."""
    above = np.asarray(trace) > threshold
    return int(np.argmax(above)) if above.any() else None


def alarm_onsets(trace: np.ndarray, threshold: float) -> int:
    """Number of alarms in a trace: steps where the score rises above the threshold (rising edges)."""
    above = np.asarray(trace) > threshold
    return int(above[0]) + int(np.sum(above[1:] & ~above[:-1]))


def lead_time_s(trace: np.ndarray, threshold: float, failure_step: int, fps: float) -> float:
    """``(failure_step - first alarm) / fps`` [s]: > 0 when the alarm came before the failure; nan if none."""
    k = first_alarm(trace, threshold)
    return math.nan if k is None else (failure_step - k) / fps


@dataclass(frozen=True)
class DetectionReport:
    """Threshold chosen on ``calibration`` episodes, measured on ``evaluation`` episodes.

    Attributes:
        choice: the threshold and its counts on the calibration half.
        evaluation: counts on the evaluation half at ``choice.threshold``.
        false_alarms_per_success: mean number of alarm onsets per successful evaluation episode.
        lead_times_s: ``(F,)`` lead time [s] of each failed evaluation episode (nan: missed); empty
            when no failure steps were given.
        calibration_idx, evaluation_idx: the episode indices of each half.
    """

    choice: ThresholdChoice
    evaluation: Confusion
    false_alarms_per_success: float
    lead_times_s: np.ndarray
    calibration_idx: np.ndarray
    evaluation_idx: np.ndarray

    @property
    def threshold(self) -> float:
        return self.choice.threshold


def evaluate_split(
    traces: Sequence[np.ndarray],
    failed: Sequence[bool] | np.ndarray,
    failure_steps: Sequence[int | None] | None = None,
    fps: float = 50.0,
    seed: int | np.random.Generator = 0,
    halves: tuple[np.ndarray, np.ndarray] | None = None,
) -> DetectionReport:
    """Choose the threshold on one half of the episodes and evaluate it on the other.

    Args:
        traces: per-episode score traces ``(T_i,)``.
        failed: ``(N,)`` labels, True = failure.
        failure_steps: per episode, the step at which it failed (None for successes), for lead times.
        fps: policy steps per second [Hz], for lead times in seconds.
        seed: selects the stratified split (ignored when ``halves`` is given).
        halves: explicit ``(calibration, evaluation)`` indices, e.g. the same split for every detector.
    """
    tr = check_traces(traces)
    f = check_labels(failed, len(tr))
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    steps = _check_failure_steps(failure_steps, tr, f) if failure_steps is not None else None
    cal, ev = halves if halves is not None else stratified_halves(f, seed)
    cal, ev = np.asarray(cal, dtype=np.int64), np.asarray(ev, dtype=np.int64)
    if np.intersect1d(cal, ev).size:
        raise ValueError("calibration and evaluation halves overlap")
    m = np.array([t.max() for t in tr])
    choice = choose_threshold(m[cal], f[cal])
    c = choice.threshold
    conf = confusion(m[ev] > c, f[ev])
    succ = [i for i in ev if not f[i]]
    fa = float(np.mean([alarm_onsets(tr[i], c) for i in succ])) if succ else math.nan
    leads = np.empty(0)
    if steps is not None:
        leads = np.array([lead_time_s(tr[i], c, steps[i], fps) for i in ev if f[i]])
    return DetectionReport(choice, conf, fa, leads, cal, ev)


def evaluate_detectors(
    traces_by_detector: Mapping[str, Sequence[np.ndarray]],
    failed: Sequence[bool] | np.ndarray,
    failure_steps: Sequence[int | None] | None = None,
    fps: float = 50.0,
    seed: int | np.random.Generator = 0,
) -> dict[str, DetectionReport]:
    """:func:`evaluate_split` for several detectors on the same episodes and the same split."""
    f = np.asarray(failed, dtype=bool)
    halves = stratified_halves(f, seed)
    return {
        name: evaluate_split(traces, f, failure_steps, fps, halves=halves)
        for name, traces in traces_by_detector.items()
    }


def _check_failure_steps(steps: Sequence[int | None], traces: list[np.ndarray], failed: np.ndarray) -> list[int]:
    if len(steps) != len(traces):
        raise ValueError(f"failure_steps needs one entry per episode ({len(traces)}), got {len(steps)}")
    out = []
    for i, (s, tr) in enumerate(zip(steps, traces)):
        if not failed[i]:
            out.append(-1)
            continue
        if s is None or not 0 <= int(s) < tr.size:
            raise ValueError(f"episode {i} failed: its failure step must be in [0, {tr.size}), got {s!r}")
        out.append(int(s))
    return out


# ---------------------------------------------------------------------------- by outcome (beyond the paper)
OUTCOMES = ("success", "jam", "timeout_contact", "timeout_no_contact", "other")
"""How an episode without intervention ended: a success, a jam (sustained contact force, the environment's
``jam`` termination), a timeout after touching something, a timeout that never touched anything. On a real cell
(no privileged state) a failure the person marked (termination ``"failure"``) counts as a timeout does."""


def episode_outcome(success: bool, termination: str, wrench: np.ndarray, contact_n: float = CONTACT_N) -> str:
    """The outcome (:data:`OUTCOMES`) of an episode from its result and its measured wrenches ``(T, 6)``: a timeout,
    or a failure the person marked on a real cell, touched something if ``|F_xyz|`` ever passed ``contact_n``."""
    if success:
        return "success"
    if termination == "jam":
        return "jam"
    if termination in ("timeout", "failure"):
        force = np.linalg.norm(np.asarray(wrench, dtype=np.float64)[:, :3], axis=1)
        return "timeout_contact" if force.size and force.max() > contact_n else "timeout_no_contact"
    return "other"


def threshold_for(maxima: np.ndarray, positive: np.ndarray, margin: float = 1.0) -> float:
    """``margin`` times the largest float below the smallest maximum of the ``positive`` episodes: at
    ``margin = 1`` the paper's 100 %-recall threshold on these episodes, below 1 a safety margin for episodes
    not seen (a failure on other seeds whose maximum is a little lower)."""
    m = np.asarray(maxima, dtype=np.float64)[np.asarray(positive, dtype=bool)]
    if m.size == 0:
        raise ValueError("no positive episode: 100 % recall does not bound the threshold")
    if not 0 < margin <= 1:
        raise ValueError(f"margin must be in (0, 1], got {margin}")
    return float(np.nextafter(m.min(), -np.inf)) * margin


def outcome_report(flagged: np.ndarray, outcomes: Sequence[str], positives: tuple[str, ...]) -> dict:
    """What an alarm flags, by the trusted-reproduction definitions: precision = alarmed failures / alarmed
    episodes; recall = alarmed ``positives`` / ``positives``; a false alarm is an alarmed episode that
    succeeded (counted per episode, not per onset)."""
    o = np.asarray(outcomes)
    flagged = np.asarray(flagged, dtype=bool)
    pos = np.isin(o, positives)
    failed = o != "success"
    n_flag = int(flagged.sum())
    n_success = int((~failed).sum())
    return {
        "alarmed": n_flag,
        "precision": float((flagged & failed).sum() / n_flag) if n_flag else None,
        "recall": float((flagged & pos).sum() / pos.sum()) if pos.any() else None,
        "false_alarms": int((flagged & ~failed).sum()),
        "false_alarms_per_success": float((flagged & ~failed).sum() / n_success) if n_success else None,
        "flagged_by_outcome": {k: int((flagged & (o == k)).sum()) for k in OUTCOMES if (o == k).any()},
        "episodes_by_outcome": {k: int((o == k).sum()) for k in OUTCOMES if (o == k).any()},
    }


def flag_report(maxima: np.ndarray, outcomes: Sequence[str], positives: tuple[str, ...], margin: float = 1.0) -> dict:
    """The threshold at 100 % recall of ``positives`` times ``margin`` (:func:`threshold_for`) and what it flags
    (flag: ``max > threshold``, :func:`outcome_report`); without a positive episode, no threshold and a note."""
    maxima = np.asarray(maxima, dtype=np.float64)
    pos = np.isin(np.asarray(outcomes), positives)
    if not pos.any():
        return {"threshold": None, "note": f"no {'/'.join(positives)} episode to calibrate on"}
    c = threshold_for(maxima, pos, margin)
    return {"threshold": c, **outcome_report(maxima > c, outcomes, positives)}
