"""The contact-failure and no-progress detectors: online updates against their offline traces and hand cases."""

from __future__ import annotations

import numpy as np
import pytest

from terdagger.detect import (AnyDetector, DetectorStep, NoProgressDetector, StalledForceDetector,
                              detector_from_thresholds, force_error, make_detector, no_progress_seconds,
                              stalled_force)


def _steps(err_fz, z, meas_fz=None):
    """DetectorSteps whose force error is |err_fz| (pred - meas on fz) at TCP heights z."""
    meas_fz = np.zeros(len(z)) if meas_fz is None else np.asarray(meas_fz, float)
    out = []
    for e, zz, m in zip(err_fz, z, meas_fz):
        wrench = np.array([0, 0, m, 0, 0, 0], float)
        pred = wrench + np.array([0, 0, e, 0, 0, 0], float)
        pose = np.array([0.5, 0.0, zz, 1, 0, 0, 0], float)
        out.append(DetectorStep(pred, wrench, pose, pose))
    return out


def _run(det, steps):
    det.reset()
    return np.array([det.update(s) for s in steps])


@pytest.mark.parametrize("window", [1, 5, 10])
def test_stalled_force_online_equals_its_offline_trace(window):
    rng = np.random.default_rng(window)
    T = 200
    # descend at a random pace with pauses (a stall every so often), errors from 0 to 40 N
    dz = rng.choice([0.0, 0.0002, 0.001, 0.002], size=T)
    z = 0.3 - np.cumsum(dz)
    err = rng.uniform(0, 40, T)
    steps = _steps(err, z)
    det = StalledForceDetector(threshold=1e9, window=window, stall_descent_m=0.0005)
    online = _run(det, steps)
    errs = np.array([force_error(s.pred_wrench, s.wrench) for s in steps])
    np.testing.assert_allclose(online, stalled_force(errs, z, window, 0.0005), rtol=1e-12, atol=1e-12)
    # and the score() of a step equals what update() then returns (score is pure)
    det.reset()
    for s in steps[:50]:
        want = det.score(s)
        assert det.update(s) == want


def test_stalled_force_hand_case_jam_vs_insertion():
    # 10 steps going down 1 mm a step with a 30 N error (friction while it goes in), then stuck at 30 N
    z = np.concatenate([0.1 - 0.001 * np.arange(10), np.full(10, 0.091)])
    det = StalledForceDetector(threshold=25.0, window=5)
    s = _run(det, _steps([30.0] * 20, z))
    assert s[0] == 30.0  # no past yet: no descent to see
    assert (s[1:10] == 0.0).all()  # going in: no score, whatever the force
    assert det.first_trigger == 0  # (the first step alarms: the plug has not moved yet)
    np.testing.assert_allclose(s[14:], 30.0)
    det2 = StalledForceDetector(threshold=25.0, window=5)
    s2 = _run(det2, _steps([0.0] + [30.0] * 19, z))
    # z_{t-5} - z_t: 0.005 m while going in, 0.001 m at t = 13 (z_8 = 0.092), 0 from t = 14 (z_9 = z_14)
    assert det2.first_trigger == 14
    assert s2[13] == 0.0 and s2[14] == pytest.approx(30.0)


def test_no_progress_online_equals_its_offline_trace():
    rng = np.random.default_rng(3)
    T = 300
    z = 0.3 - np.cumsum(rng.choice([0.0, 0.0, 0.0005, 0.003], size=T)) + rng.normal(0, 1e-4, T)
    meas = np.where(rng.random(T) < 0.1, 6.0, 0.5)  # some steps in contact (|F| > 3 N)
    steps = _steps(np.zeros(T), z, meas)
    det = NoProgressDetector(threshold=1e9, fps=50.0, progress_m=0.001, contact_n=3.0)
    online = _run(det, steps)
    np.testing.assert_allclose(online, no_progress_seconds(z, np.abs(meas), 50.0, 0.001, 3.0), rtol=0, atol=1e-12)


def test_no_progress_hand_case():
    z = [0.2] * 11 + [0.198]
    det = NoProgressDetector(threshold=0.1)  # 0.1 s = 5 steps at 50 Hz
    s = _run(det, _steps([0.0] * 12, z))
    np.testing.assert_allclose(s[:11], np.arange(11) / 50.0)
    assert s[11] == 0.0
    assert det.first_trigger == 6  # 6 / 50 = 0.12 s > 0.1 s


def test_any_detector_alarms_when_a_member_does_and_scores_the_largest_ratio():
    z = [0.2] * 30  # no progress at all, no contact
    a = StalledForceDetector(threshold=20.0, window=5)
    b = NoProgressDetector(threshold=0.3)  # 15 steps
    both = AnyDetector([a, b])
    assert both.name == "force_stalled+stall"
    s = _run(both, _steps([10.0] * 30, z))  # 10 N: a never alarms; b alarms at step 16 (16/50 > 0.3)
    assert not a.triggered and b.triggered
    assert both.first_trigger == 16
    np.testing.assert_allclose(s[:5], np.maximum(10.0 / 20.0, np.arange(5) / 50.0 / 0.3))
    both.reset()
    assert not a.triggered and not b.triggered and both.first_trigger is None


def test_detector_from_thresholds():
    d = detector_from_thresholds("force_stalled+stall", {"force_stalled": 12.0, "stall": 3.0, "force": 9.0})
    assert isinstance(d, AnyDetector) and [m.threshold for m in d.members] == [12.0, 3.0]
    f = detector_from_thresholds("force", {"force": 9.0})
    assert f.name == "force" and f.threshold == 9.0
    with pytest.raises(KeyError, match="stall"):
        detector_from_thresholds("force_stalled+stall", {"force_stalled": 12.0})
    with pytest.raises(ValueError, match="unknown detector"):
        make_detector("forcee", 1.0)
    with pytest.raises(ValueError, match="window"):
        StalledForceDetector(1.0, window=0)


def test_outcome_detector_thresholds_and_report_known_answer():
    from terdagger.experiments.detection import THRESHOLD_MARGIN, markdown, outcome_detectors, summarise

    def ep(outcome, stalled_peak, stall_peak, seed):
        T = 20
        tr = {d: np.zeros(T) for d in ("kl", "recon", "position", "force", "force_stalled", "stall")}
        tr["force"][5] = stalled_peak  # (the paper's score: anything)
        tr["force_stalled"][10] = stalled_peak
        tr["stall"][12] = stall_peak
        return {"seed": seed, "success": outcome == "success", "outcome": outcome,
                "termination": {"success": "success", "jam": "jam"}.get(outcome, "timeout"), "steps": T,
                "traces": {k: v.tolist() for k, v in tr.items()}}

    eps = [ep("jam", 30.0, 0.0, 1), ep("jam", 24.0, 0.1, 2), ep("timeout_no_contact", 0.0, 6.0, 3),
           ep("timeout_no_contact", 0.0, 8.0, 4), ep("success", 19.0, 1.0, 5), ep("success", 17.0, 4.6, 6),
           ep("success", 2.0, 0.5, 7), ep("timeout_contact", 10.0, 0.0, 8)]
    assert 0.75 < THRESHOLD_MARGIN <= 1.0
    rep = outcome_detectors(eps, margin=0.75)
    fs, st, both = rep["force_stalled"], rep["stall"], rep["force_stalled+stall"]
    assert fs["threshold"] == pytest.approx(24.0 * 0.75)  # 18: flags both jams and the 19 N success
    assert fs["alarmed"] == 3 and fs["recall"] == 1.0 and fs["precision"] == pytest.approx(2 / 3)
    assert fs["false_alarms"] == 1 and fs["false_alarms_per_success"] == pytest.approx(1 / 3)
    assert st["threshold"] == pytest.approx(6.0 * 0.75)  # 4.5: flags both no-contact timeouts, 4.6
    assert st["flagged_by_outcome"] == {"success": 1, "jam": 0, "timeout_contact": 0, "timeout_no_contact": 2}
    # union: jams 2, no-contact 2, successes 5 and 6; the contact timeout (10 N, 0 s) is missed
    assert both["alarmed"] == 6 and both["false_alarms"] == 2 and both["recall"] == pytest.approx(4 / 5)
    s = summarise("usb", eps)  # at THRESHOLD_MARGIN
    assert s["detectors"]["force_stalled"]["threshold"] == pytest.approx(24.0 * THRESHOLD_MARGIN)
    assert s["detectors"]["stall"]["threshold"] == pytest.approx(6.0 * THRESHOLD_MARGIN)
    assert "| force_stalled+stall | all failures |" in markdown(s)


def _tiny_base(tmp_path):
    import dataclasses

    import torch

    from terdagger.policies import build_policy, save_checkpoint
    from terdagger.training.profiles import policy_config

    torch.manual_seed(0)
    tiny = {"image_hw": (48, 64), "cnn_channels": (8, 8, 8), "d_model": 32, "n_heads": 2, "dim_feedforward": 32,
            "chunk_size": 10, "n_encoder_layers": 1, "n_decoder_layers": 1, "n_vae_encoder_layers": 1,
            "latent_dim": 4}
    from tiny_policies import near_the_start

    pol = near_the_start(build_policy(dataclasses.replace(policy_config("cpu", "base"), **tiny)))
    return pol, save_checkpoint(tmp_path / "run" / "last.pt", pol.model)


class _HoverRunner:
    """A policy double that holds the first pose it sees and predicts no wrench: the plug hovers, no progress."""

    residual = None

    def reset(self):
        self.hold = None

    def step(self, obs):
        from terdagger.policies.runtime import ResidualStep

        self.hold = np.array(obs["ee_pose"]) if self.hold is None else self.hold
        return ResidualStep(self.hold.copy(), self.hold.copy(), np.zeros(6), np.zeros(6))


def test_the_runtime_alarms_where_the_offline_trace_first_crosses():
    """In a real rollout the combined detector's alarm is the first step where either offline trace, recomputed
    from the recorded arrays, crosses its threshold."""
    from terdagger.runtime import run_policy
    from terdagger.sim import InsertionEnv

    env = InsertionEnv("usb", image_hw=(48, 64), max_steps=60, cameras=())
    try:
        det = detector_from_thresholds("force_stalled+stall", {"force_stalled": 1e9, "stall": 0.3})
        r = run_policy(env, _HoverRunner(), seed=100_003, detector=det)
    finally:
        env.close()
    A = r.arrays
    z, wrench = A["ee_pose"][:, 2], A["ee_wrench"]
    stall = no_progress_seconds(z, np.linalg.norm(wrench[:, :3], axis=1), 50.0, 0.001, 3.0)
    crossing = int(np.argmax(stall > 0.3))
    assert stall[crossing] > 0.3 and crossing == 16  # 16 steps after the first without progress: 0.32 s
    assert det.first_trigger == crossing and r.alarm_step == crossing
    np.testing.assert_allclose(r.scores["force_stalled+stall"], stall / 0.3, rtol=1e-12)


def test_collect_corrections_with_the_combined_detector_records_its_thresholds(tmp_path):
    import json

    from terdagger.data import EpisodeStore
    from terdagger.experiments.dagger import CollectConfig, collect_corrections

    _, ckpt = _tiny_base(tmp_path)
    # force_stalled at -1: the first scored step (step 1, the first with a prediction) alarms
    (ckpt.parent / "thresholds.json").write_text(json.dumps({"usb": {"force_stalled": -1.0, "stall": 0.2}}))
    out = tmp_path / "corr.zarr"
    store = collect_corrections(CollectConfig("usb", str(ckpt), str(out), corrections=1, detector="force_stalled+stall"))
    assert len(store) == 1
    log = [json.loads(x) for x in out.with_suffix(".rollouts.jsonl").read_text().splitlines()]
    assert log[0]["detector"] == "force_stalled+stall"
    assert log[0]["thresholds"] == {"force_stalled": -1.0, "stall": 0.2} and log[0]["alarm_step"] == 1
    assert EpisodeStore.open(out).episode_meta(0)["seed"] == log[0]["seed"]
    # resuming with other thresholds is refused
    (ckpt.parent / "thresholds.json").write_text(json.dumps({"usb": {"force_stalled": -1.0, "stall": 0.5}}))
    with pytest.raises(Exception, match="collected with detector thresholds"):
        collect_corrections(CollectConfig("usb", str(ckpt), str(out), corrections=2, detector="force_stalled+stall"))


def test_detector_thresholds_from_thresholds_json_or_the_force_threshold(tmp_path):
    import json

    from terdagger.experiments.detection import detector_thresholds

    ckpt = tmp_path / "base" / "last.pt"
    ckpt.parent.mkdir()
    (ckpt.parent / "thresholds.json").write_text(json.dumps({"usb": {"force": 3.0, "force_stalled": 19.4, "stall": 0.86}}))
    assert detector_thresholds(ckpt, "usb", "force_stalled+stall") == {"force_stalled": 19.4, "stall": 0.86}
    assert detector_thresholds(ckpt, "usb", "force") == {"force": 3.0}
    assert detector_thresholds(ckpt, "usb", "force", threshold=-1.0) == {"force": -1.0}  # --threshold wins
    with pytest.raises(ValueError, match="--threshold sets the paper's force detector"):
        detector_thresholds(ckpt, "usb", "stall", threshold=1.0)
    with pytest.raises(KeyError, match="no 'stall' threshold for task 'two_pin'"):
        detector_thresholds(ckpt, "two_pin", "stall")
    with pytest.raises(ValueError, match="unknown online detector 'kl'"):
        detector_thresholds(ckpt, "usb", "kl")
    with pytest.raises(FileNotFoundError, match="detect-eval"):
        detector_thresholds(tmp_path / "elsewhere" / "last.pt", "usb", "force")


def test_the_budget_counts_answered_interventions_failed_corrections_included(tmp_path):
    """``corrections`` is the human budget: every answered alarm counts; a correction that fails is logged but
    not stored. A resume goes on counting from the log."""
    import dataclasses
    import json

    from terdagger.data import EpisodeStore
    from terdagger.experiments.dagger import CollectConfig, answered_interventions, collect_corrections, rollout_stats
    from terdagger.experts import HumanModel, correct

    _, ckpt = _tiny_base(tmp_path)
    calls = []

    def second_fails(env, obs, rng):
        corr = correct(env, obs, rng, HumanModel())
        assert corr.success  # the simulated human inserts from an alarm at the first step
        calls.append(corr)
        return dataclasses.replace(corr, success=False) if len(calls) == 2 else corr

    out = tmp_path / "corr.zarr"
    log_path = out.with_suffix(".rollouts.jsonl")
    cfg = CollectConfig("usb", str(ckpt), str(out), corrections=2, threshold=-1.0)  # alarms at the first step
    ticks = []
    store = collect_corrections(cfg, progress=lambda: ticks.append(1), corrector=second_fails)
    assert len(calls) == 2 and len(ticks) == 2 and len(store) == 1  # two answered, one stored
    log = [json.loads(x) for x in log_path.read_text().splitlines()]
    assert [r["correction_success"] for r in log] == [True, False] and answered_interventions(log) == 2
    assert rollout_stats(out)["interventions"] == 2
    store.close()
    store = collect_corrections(dataclasses.replace(cfg, corrections=3), corrector=second_fails)
    assert len(calls) == 3 and len(store) == len(EpisodeStore.open(out)) == 2
    assert answered_interventions([json.loads(x) for x in log_path.read_text().splitlines()]) == 3


def test_a_rerecorded_correction_is_not_an_answer_and_its_rollout_is_redone(tmp_path):
    """The person marks the first correction for re-recording (``r``): it is logged (``rerecord``), not counted and
    not stored, and the same seed is rolled out again; that correction answers the budget of 1."""
    import json

    from terdagger.experiments.dagger import CollectConfig, answered_interventions, collect_corrections, rollout_stats
    from terdagger.experts import Correction, HumanModel, correct
    from terdagger.teleop import RERECORD

    _, ckpt = _tiny_base(tmp_path)
    calls = []

    def first_rerecorded(env, obs, rng):
        calls.append(env.steps)
        return Correction(termination=RERECORD) if len(calls) == 1 else correct(env, obs, rng, HumanModel())

    out = tmp_path / "corr.zarr"
    ticks = []
    cfg = CollectConfig("usb", str(ckpt), str(out), corrections=1, threshold=-1.0)  # alarms at the first step
    store = collect_corrections(cfg, progress=lambda: ticks.append(1), corrector=first_rerecorded)
    log = [json.loads(x) for x in out.with_suffix(".rollouts.jsonl").read_text().splitlines()]
    assert [bool(r.get("rerecord")) for r in log] == [True, False]
    assert log[0]["seed"] == log[1]["seed"] == store.episode_meta(0)["seed"] == cfg.seed0  # redone, not skipped
    assert len(calls) == 2 and len(ticks) == 1 and len(store) == 1 and answered_interventions(log) == 1
    stats = rollout_stats(out)
    assert (stats["rollouts"], stats["interventions"], stats["rerecorded"]) == (1, 1, 1)


def test_thresholds_of_a_detector_and_of_a_combined_one():
    from terdagger.detect import detector_from_thresholds, make_detector, thresholds_of

    both = {"force_stalled": 19.4, "stall": 0.86}
    assert thresholds_of(detector_from_thresholds("force_stalled+stall", both)) == both
    assert thresholds_of(make_detector("force", 3.0)) == {"force": 3.0}


def test_logged_thresholds_reads_both_rollout_log_forms():
    """Rollout-log lines hold ``thresholds`` now; older ones the force detector's ``threshold`` alone."""
    from terdagger.experiments.dagger import logged_thresholds

    assert logged_thresholds({"seed": 1, "thresholds": {"force_stalled": 19.4, "stall": 0.86}}) == {
        "force_stalled": 19.4,
        "stall": 0.86,
    }
    assert logged_thresholds({"seed": 1, "threshold": -1}) == {"force": -1.0}
    assert logged_thresholds({"seed": 1, "alarm_step": 3}) is None  # the oracle logs none
