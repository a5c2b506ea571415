"""Tests of terdagger.detect: known scores, online vs offline, threshold choice, split evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from terdagger.detect import (
    DETECTORS,
    Confusion,
    DetectorStep,
    ForceDetector,
    KLDetector,
    alarm_onsets,
    choose_threshold,
    confusion,
    episode_max,
    evaluate_detectors,
    evaluate_split,
    first_alarm,
    force_error,
    kl_to_standard_normal,
    lead_time_s,
    make_detector,
    position_error,
    stratified_halves,
)

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


def step(pred_wrench=np.zeros(6), wrench=np.zeros(6), pred_pose=IDENTITY, pose=IDENTITY,
         **kw) -> DetectorStep:
    return DetectorStep(np.asarray(pred_wrench, float), np.asarray(wrench, float), pred_pose, pose, **kw)


# ---------------------------------------------------------------------------- scores
def test_force_error_is_l1_over_the_six_components() -> None:
    pred = np.array([1.0, -2.0, 3.0, 0.1, -0.2, 0.3])
    meas = np.array([0.5, 1.0, 3.0, -0.1, 0.0, 0.0])
    # |0.5| + |-3| + 0 + |0.2| + |-0.2| + |0.3| = 4.2
    assert force_error(pred, meas) == pytest.approx(4.2)
    assert ForceDetector(1.0).score(step(pred, meas)) == pytest.approx(4.2)
    batch = force_error(np.stack([pred, meas]), np.stack([meas, meas]))  # (2,)
    np.testing.assert_allclose(batch, [4.2, 0.0])


def test_position_error_ignores_orientation() -> None:
    a = np.r_[0.3, 0.0, 0.2, IDENTITY[3:]]
    b = np.r_[0.303, 0.004, 0.2, 0.0, 1.0, 0.0, 0.0]  # 3-4-5 mm offset, different orientation
    assert position_error(a, b) == pytest.approx(0.005)
    assert make_detector("position", 0.004).update(step(pred_pose=a, pose=b)) == pytest.approx(0.005)


def test_kl_to_standard_normal() -> None:
    assert kl_to_standard_normal(np.zeros(4), np.zeros(4)) == 0.0
    # 0.5 * (mu^2 + e^lv - 1 - lv) per dim: mu = 1 -> 0.5; lv = log 2 -> 0.5 * (1 - log 2)
    expected = 0.5 + 0.5 * (1 - math.log(2))
    assert kl_to_standard_normal([1.0, 0.0], [0.0, math.log(2.0)]) == pytest.approx(expected)


def test_trigger_is_strictly_greater_and_latches() -> None:
    det = make_detector("force", threshold=6.0)
    assert det.update(step(np.ones(6))) == 6.0 and not det.triggered  # e = c does not trigger
    det.update(step(np.full(6, 2.0)))
    assert det.triggered and det.first_trigger == 1 and det.max_score == 12.0
    det.update(step())  # back below: still triggered until reset
    assert det.triggered and det.last_score == 0.0 and det.steps == 3
    det.reset()
    assert not det.triggered and det.steps == 0 and math.isnan(det.last_score)


def test_online_matches_offline_trace() -> None:
    rng = np.random.default_rng(1)
    T = 200
    pred_w, meas_w = rng.normal(0, 3, (T, 6)), rng.normal(0, 3, (T, 6))
    pred_p = np.tile(IDENTITY, (T, 1)) + np.c_[rng.normal(0, 0.01, (T, 3)), np.zeros((T, 4))]
    offline = {
        "force": force_error(pred_w, meas_w),
        "position": position_error(pred_p, np.tile(IDENTITY, (T, 1))),
    }
    for name, trace in offline.items():
        c = float(np.quantile(trace, 0.9))
        det = make_detector(name, c)
        online = [det.update(step(pred_w[t], meas_w[t], pred_p[t], IDENTITY)) for t in range(T)]
        np.testing.assert_allclose(online, trace, rtol=1e-12)
        assert det.first_trigger == first_alarm(trace, c) is not None


def test_detector_step_validates_and_does_not_mutate() -> None:
    w = np.arange(6.0)
    s = step(w, w)
    s.pred_wrench  # noqa: B018
    np.testing.assert_array_equal(w, np.arange(6.0))
    with pytest.raises(ValueError, match=r"DetectorStep.wrench must have shape \(6,\)"):
        step(wrench=np.zeros(3))
    with pytest.raises(ValueError, match="DetectorStep.pred_pose contains NaN"):
        step(pred_pose=np.r_[np.nan, IDENTITY[1:]])
    with pytest.raises(ValueError, match="DetectorStep.kl must be finite"):
        step(kl=float("inf"))


def test_kl_and_recon_take_a_score_fn_or_the_step_field() -> None:
    det = KLDetector(0.5)
    assert det.update(step(kl=0.7)) == 0.7 and det.triggered
    with pytest.raises(ValueError, match=r"KLDetector needs DetectorStep.kl or a score_fn"):
        det.update(step())
    seen = []
    recon = make_detector("recon", 1.0, score_fn=lambda s: seen.append(s) or 2.5)
    assert recon.update(step(recon=0.0)) == 2.5 and recon.triggered and len(seen) == 1  # score_fn wins
    with pytest.raises(ValueError, match="returned nan"):
        make_detector("kl", 1.0, score_fn=lambda s: float("nan")).update(step())


def test_make_detector_errors() -> None:
    assert set(DETECTORS) == {"force", "position", "kl", "recon", "force_stalled", "stall"}
    valid = r"unknown detector 'torque'; valid: \['force', 'position', 'kl', 'recon', 'force_stalled', 'stall'\]"
    with pytest.raises(ValueError, match=valid):
        make_detector("torque", 1.0)
    with pytest.raises(ValueError, match="score_fn is only for"):
        make_detector("force", 1.0, score_fn=lambda s: 0.0)
    with pytest.raises(ValueError, match="threshold must be a number"):
        make_detector("force", float("nan"))
    never = make_detector("force", math.inf)
    never.update(step(np.full(6, 1e9)))
    assert not never.triggered and never.max_score == 6e9


# ---------------------------------------------------------------------------- episode metrics
def test_confusion_arithmetic() -> None:
    flagged = np.array([1, 1, 0, 1, 0, 0], bool)
    failed = np.array([1, 1, 1, 0, 0, 0], bool)
    c = confusion(flagged, failed)
    assert (c.tp, c.fp, c.fn, c.tn) == (2, 1, 1, 2)
    assert c.precision == pytest.approx(2 / 3) and c.recall == pytest.approx(2 / 3)
    assert c.false_alarm_rate == pytest.approx(1 / 3)
    empty = Confusion(0, 0, 0, 3)
    assert math.isnan(empty.precision) and math.isnan(empty.recall) and empty.false_alarm_rate == 0.0


def test_choose_threshold_known_answer() -> None:
    m = np.array([5.0, 7.0, 9.0, 1.0, 2.0, 6.0, 10.0])
    failed = np.array([1, 1, 1, 0, 0, 0, 0], bool)
    ch = choose_threshold(m, failed)
    assert ch.threshold < 5.0 and np.nextafter(ch.threshold, np.inf) == 5.0  # the largest float below 5
    assert ch.min_failure_max == 5.0 and ch.n_tied_successes == 0 and ch.note == ""
    assert (ch.confusion.tp, ch.confusion.fp, ch.confusion.fn, ch.confusion.tn) == (3, 2, 0, 2)
    assert ch.confusion.precision == pytest.approx(3 / 5) and ch.confusion.recall == 1.0
    # any larger threshold loses recall; any smaller one cannot raise precision
    assert confusion(m > 5.0, failed).recall < 1.0
    for c in np.linspace(0.0, ch.threshold, 50):
        assert confusion(m > c, failed).precision <= ch.confusion.precision + 1e-12


def test_choose_threshold_ties_all_success_all_failure() -> None:
    ch = choose_threshold([5.0, 5.0, 4.0], [True, False, False])
    assert ch.n_tied_successes == 1 and ch.confusion.fp == 1 and "tie" in ch.note
    with pytest.raises(ValueError, match="all 3 episodes succeeded"):
        choose_threshold([1.0, 2.0, 3.0], [False, False, False])
    with pytest.warns(UserWarning, match="all 2 episodes failed"):
        ch = choose_threshold([3.0, 4.0], [True, True])
    assert ch.confusion.precision == 1.0 and np.nextafter(ch.threshold, np.inf) == 3.0
    with pytest.raises(ValueError, match=r"one label per episode, shape \(2,\)"):
        choose_threshold([3.0, 4.0], [True])


def test_traces_are_checked_with_the_episode_named() -> None:
    with pytest.raises(ValueError, match="episode 1 has NaN/inf at step 2"):
        episode_max([np.zeros(3), np.array([0.0, 1.0, np.nan])])
    with pytest.raises(ValueError, match="episode 0 must be a non-empty 1-D"):
        episode_max([np.zeros(0)])


def test_alarm_onsets_first_alarm_lead_time() -> None:
    tr = np.array([0.0, 6.0, 0.0, 6.0, 6.0, 0.0])
    assert alarm_onsets(tr, 5.0) == 2 and first_alarm(tr, 5.0) == 1
    assert alarm_onsets(np.array([9.0, 9.0]), 5.0) == 1 and first_alarm(tr, 6.0) is None
    ramp = np.r_[np.zeros(10), np.full(30, 20.0)]  # alarm at step 10, failure at step 35, 50 Hz
    assert lead_time_s(ramp, 13.0, failure_step=35, fps=50.0) == pytest.approx(0.5)
    assert lead_time_s(ramp, 13.0, failure_step=5, fps=50.0) == pytest.approx(-0.1)  # late alarm
    assert math.isnan(lead_time_s(ramp, 25.0, failure_step=35, fps=50.0))


def test_stratified_halves() -> None:
    failed = np.array([1] * 5 + [0] * 8, bool)
    a, b = stratified_halves(failed, seed=3)
    assert np.intersect1d(a, b).size == 0 and np.union1d(a, b).tolist() == list(range(13))
    assert failed[a].sum() == 3 and failed[b].sum() == 2 and (~failed[a]).sum() == 4
    a2, _ = stratified_halves(failed, seed=3)
    np.testing.assert_array_equal(a, a2)


def _synthetic_traces():
    """10 episodes with known maxima; failures 0-3 fail at step 30 after a ramp starting at step 20."""
    T = 40
    peaks = {0: 20.0, 1: 14.0, 2: 12.0, 3: 25.0, 4: 3.0, 5: 13.0, 6: 4.0, 7: 5.0, 8: 2.0, 9: 15.0}
    traces = []
    for i in range(10):
        tr = np.full(T, 1.0)
        tr[20:] = peaks[i] if i < 4 else 1.0
        if i >= 4:
            tr[25] = peaks[i]  # a successful episode with one spike
        traces.append(tr)
    failed = np.array([i < 4 for i in range(10)])
    steps = [30 if f else None for f in failed]
    return traces, failed, steps


def test_evaluate_split_known_answer() -> None:
    traces, failed, steps = _synthetic_traces()
    halves = (np.array([0, 1, 4, 5, 6]), np.array([2, 3, 7, 8, 9]))
    rep = evaluate_split(traces, failed, steps, fps=50.0, halves=halves)
    # calibration: failure maxima 20, 14 -> c just below 14; success 13 is below, success 3, 4 too
    assert np.nextafter(rep.threshold, np.inf) == 14.0
    assert rep.choice.confusion.precision == 1.0
    # evaluation: failure 2 (max 12) is missed, failure 3 (25) caught, success 9 (15) a false alarm
    e = rep.evaluation
    assert (e.tp, e.fp, e.fn, e.tn) == (1, 1, 1, 2)
    assert e.precision == 0.5 and e.recall == 0.5
    assert rep.false_alarms_per_success == pytest.approx(1 / 3)
    assert math.isnan(rep.lead_times_s[0]) and rep.lead_times_s[1] == pytest.approx(10 / 50)


def test_evaluate_split_errors_and_detectors() -> None:
    traces, failed, steps = _synthetic_traces()
    with pytest.raises(ValueError, match=r"episode 0 failed: its failure step must be in \[0, 40\)"):
        evaluate_split(traces, failed, [None] * 10)
    with pytest.raises(ValueError, match="overlap"):
        evaluate_split(traces, failed, halves=(np.arange(6), np.arange(5, 10)))
    scaled = [t * 0.001 for t in traces]  # a detector in other units ranks the same episodes the same way
    reps = evaluate_detectors({"force": traces, "position": scaled}, failed, steps, seed=1)
    assert reps["force"].evaluation == reps["position"].evaluation
    np.testing.assert_array_equal(reps["force"].evaluation_idx, reps["position"].evaluation_idx)
    assert reps["force"].lead_times_s.shape == (failed[reps["force"].evaluation_idx].sum(),)


def test_detection_at_dev_thresholds_follows_the_trusted_definitions_on_a_hand_case():
    """Five episodes, thresholds given (as the dev episodes give them): counts worked out by hand."""
    from terdagger.experiments.detection import detection_at

    def ep(outcome, force, stalled, stall):
        return {"outcome": outcome, "traces": {"force": [0.0, force], "force_stalled": [stalled], "stall": [stall]}}

    episodes = [
        ep("success", 0.5, 0.0, 0.0),
        ep("jam", 2.0, 3.0, 0.0),
        ep("timeout_no_contact", 0.1, 0.0, 5.0),
        ep("success", 1.5, 0.2, 0.0),  # a false alarm of the force detector
        ep("timeout_contact", 1.2, 0.1, 0.5),
    ]
    rep = detection_at(episodes, {"force": 1.0, "force_stalled": 1.0, "stall": 2.0})
    assert rep["episodes"] == 5 and rep["by_outcome"] == {"success": 2, "jam": 1, "timeout_contact": 1,
                                                          "timeout_no_contact": 1}  # fmt: skip
    f = rep["force"]
    assert (f["alarmed"], f["false_alarms"]) == (3, 1)
    assert f["precision"] == 2 / 3 and f["recall"] == 1.0 and f["failure_recall"] == 2 / 3
    assert f["false_alarms_per_success"] == 0.5 and f["catches"] == ["jam"] and f["threshold"] == 1.0
    fs, st, both = rep["force_stalled"], rep["stall"], rep["force_stalled+stall"]
    assert (fs["alarmed"], fs["precision"], fs["recall"], fs["failure_recall"]) == (1, 1.0, 1.0, 1 / 3)
    assert (st["alarmed"], st["precision"], st["recall"], st["catches"]) == (1, 1.0, 1.0, ["timeout_no_contact"])
    assert (both["alarmed"], both["precision"], both["recall"], both["failure_recall"]) == (2, 1.0, 1.0, 2 / 3)
    assert both["false_alarms_per_success"] == 0.0
    # a detector whose dev episodes gave no threshold is left out, and so is the combination
    partial = detection_at(episodes, {"force": 1.0, "force_stalled": None, "stall": 2.0})
    assert set(partial) == {"episodes", "by_outcome", "force", "stall"}
