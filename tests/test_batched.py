"""Batched lock-step evaluation against the one-at-a-time path: policy outputs on recorded observations
(the cpu profile's real-size models, untrained, with non-zero residual heads), the runner's re-plan timing and
detector scores, fault isolation, and whole trials of evaluate_policy."""

import dataclasses
import os

import numpy as np
import pytest
import torch
from tiny_policies import near_the_start

from terdagger.detect import DetectorStep, make_detector
from terdagger.experiments.evaluate import evaluate_policy, make_runner, run_lockstep
from terdagger.policies import BasePolicyRunner, PolicyOutputError, ResidualRunner, build_policy, save_checkpoint
from terdagger.policies.batched import BatchedRunner, stack_observations
from terdagger.runtime import run_policy
from terdagger.sim import InsertionEnv
from terdagger.training.profiles import policy_config

TINY = {"image_hw": (48, 64), "cnn_channels": (8, 8, 8), "d_model": 32, "n_heads": 2, "dim_feedforward": 32,
        "chunk_size": 10, "n_encoder_layers": 1, "n_decoder_layers": 1, "n_vae_encoder_layers": 1, "latent_dim": 4}
TINY_RES = {"image_hw": (48, 64), "cnn_channels": (8, 8, 8), "d_model": 32, "n_heads": 2, "dim_feedforward": 32,
            "n_layers": 1}
TOL = 1e-5  # CPU kernels sum in another order at another batch size


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(n)


def _jitter(handle, std=0.05, seed=1):
    """Non-zero weights everywhere (the residual's output layers start at zero: its untrained output is 0)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in handle.model.parameters():
            p.add_(std * torch.randn(p.shape, generator=g))
    return handle


def _policies(size):
    if size == "real":  # the cpu profile's architecture, as evaluated
        base = build_policy(policy_config("cpu", "base"))
        res = build_policy(policy_config("cpu", "residual"))
    else:
        base = build_policy(dataclasses.replace(policy_config("cpu", "base"), **TINY))
        res = build_policy(dataclasses.replace(policy_config("cpu", "residual"), **TINY_RES))
    return base, _jitter(res)


@pytest.fixture(scope="module")
def recorded():
    """Observations of 12 steps at 120x160, the target moved a few mm at random around the current pose."""
    env = InsertionEnv("usb", image_hw=(120, 160), max_steps=12)
    obs, _ = env.reset(seed=100_003)
    frames = [obs]
    rng = np.random.default_rng(0)
    for _ in range(11):
        a = obs["ee_pose"].copy()
        a[:3] += rng.uniform(-0.003, 0.003, 3)
        obs, *_ = env.step(a)
        frames.append(obs)
    env.close()
    return frames


def test_batched_policy_outputs_match_one_at_a_time_on_recorded_observations(recorded):
    base, res = _policies("real")
    obs = recorded[:6]
    batch = stack_observations(obs, ("front", "wrist", "ee_pose", "ee_wrench"))
    chunks = base.predict_chunks(batch)  # (6, n, 7), (6, n, 6)
    actions = np.stack([o["ee_pose"] for o in obs]) + np.array([0, 0, -0.002, 0, 0, 0, 0])
    rows, clipped = res.predict_residuals(batch, actions)  # (6, 6)
    raw = res.raw_residuals(batch, actions)
    assert np.abs(raw).max() > 1e-3  # a residual that says something
    for b, o in enumerate(obs):
        one = base.predict_chunk(o)
        np.testing.assert_allclose(chunks.poses[b], one.poses, atol=TOL, rtol=0)
        np.testing.assert_allclose(chunks.wrenches[b], one.wrenches, atol=TOL, rtol=0)
        np.testing.assert_allclose(raw[b], res.raw_residual(o, actions[b]), atol=TOL, rtol=0)
        np.testing.assert_allclose(rows[b], res.predict_residual(o, actions[b]), atol=TOL, rtol=0)
    assert clipped.dtype == bool and clipped.shape == (6,)


def test_batched_runner_replans_and_scores_as_k_separate_runners(recorded):
    """Three environments whose episodes start at steps 0, 2 and 5 of the recording (so their re-plan steps
    differ), with a force detector each, against three ResidualRunners stepped alone."""
    base, res = _policies("tiny")
    starts = (0, 2, 5)
    n_exec = 3
    dets = [make_detector("force", threshold=np.inf) for _ in starts]
    batched = BatchedRunner(base, res, n_envs=3, n_exec=n_exec, detectors=dets)
    batched.reset()
    singles = [ResidualRunner(BasePolicyRunner(base, n_exec=n_exec), res) for _ in starts]
    ref_dets = [make_detector("force", threshold=np.inf) for _ in starts]
    prev = [None, None, None]
    for s in singles:
        s.reset()
    replans = 0
    for t in range(len(recorded)):
        live = {i: recorded[t - s0] for i, s0 in enumerate(starts) if t >= s0}
        out = batched.step(live)
        assert set(out.steps) == set(live) and not out.faults
        for i, o in live.items():
            want = singles[i].step(o)
            got = out.steps[i]
            replans += int(singles[i].base.queried)
            assert batched.runners[i].queried == singles[i].base.queried
            for name in ("action", "base_action", "residual"):
                np.testing.assert_allclose(getattr(got, name), getattr(want, name), atol=TOL, rtol=0)
            if want.pred_wrench is None:
                assert got.pred_wrench is None and np.isnan(out.scores[i])
            else:
                np.testing.assert_allclose(got.pred_wrench, want.pred_wrench, atol=TOL, rtol=0)
                p = prev[i] if prev[i] is not None else o["ee_pose"]
                ref = ref_dets[i].update(
                    DetectorStep(pred_wrench=want.pred_wrench, wrench=o["ee_wrench"], pred_pose=p, pose=o["ee_pose"])
                )
                np.testing.assert_allclose(out.scores[i], ref, rtol=1e-6)
            prev[i] = want.base_action
    assert replans >= 8  # re-plans at different steps in the three environments


def test_a_non_finite_row_stops_only_its_environment(recorded):
    base, res = _policies("tiny")
    batched = BatchedRunner(base, res, n_envs=3, n_exec=3)
    batched.reset()
    model = res.model
    real = model.predict

    def predict(images, pose, base_action):  # NaN for the rows whose pose is the poisoned one
        out = real(images, pose, base_action)
        bad = (pose[:, 0] > 10.0)[:, None]
        return torch.where(bad, torch.full_like(out, float("nan")), out)

    model.predict = predict
    poisoned = dict(recorded[1], ee_pose=recorded[1]["ee_pose"] + np.array([20.0, 0, 0, 0, 0, 0, 0]))
    out = batched.step({0: recorded[0], 1: poisoned, 2: recorded[2]})
    assert set(out.faults) == {1} and isinstance(out.faults[1], PolicyOutputError)
    assert set(out.steps) == {0, 2}
    model.predict = real
    want = ResidualRunner(BasePolicyRunner(base, n_exec=3), res)
    want.reset()
    np.testing.assert_allclose(out.steps[2].action, want.step(recorded[2]).action, atol=TOL, rtol=0)


def _checkpoints(tmp_path):
    base, res = _policies("tiny")
    near_the_start(base)  # rolled out: its targets near the start pose, inside the workspace box
    return (str(save_checkpoint(tmp_path / "base.pt", base.model)),
            str(save_checkpoint(tmp_path / "res.pt", res.model)))


def test_evaluate_policy_batched_trials_match_one_at_a_time(tmp_path):
    """Five seeds, three environments in lock-step (the fourth and fifth seeds refill freed slots), with a
    residual: the same terminations and steps, and the plug's end state within 1e-3 mm."""
    base, res = _checkpoints(tmp_path)
    kw = dict(episodes=5, max_steps=25, seed0=100_010)
    one = evaluate_policy("usb", base, res, batch=1, **kw)
    many = evaluate_policy("usb", base, res, batch=3, **kw)
    assert many.seeds == one.seeds
    assert many.terminations == one.terminations and many.steps == one.steps
    assert many.residual_clips == one.residual_clips
    np.testing.assert_allclose(many.final_depth_mm, one.final_depth_mm, atol=1e-3)
    np.testing.assert_allclose(many.final_offset_mm, one.final_offset_mm, atol=1e-3)
    assert np.ptp(one.final_depth_mm) > 0.01  # the seeds differ, so matching them means something


def test_run_lockstep_ends_each_episode_at_its_own_step(tmp_path):
    """A step limit per episode via the environment: episodes of 4 and 9 steps side by side, then a refill."""
    base, _ = _checkpoints(tmp_path)
    single = make_runner(base, None)
    envs = [InsertionEnv("usb", image_hw=(48, 64), max_steps=m) for m in (4, 9)]
    out = run_lockstep(envs, BatchedRunner.from_runner(single, 2), [100_020, 100_021, 100_022])
    assert [t[0] for t in out] == [100_020, 100_021, 100_022]
    assert [t[2] for t in out] == ["timeout"] * 3
    assert [t[3] for t in out] == [4, 9, 4]  # the third seed took the slot freed first (max_steps 4)
    alone = run_policy(envs[0], single, 100_022)
    np.testing.assert_allclose(out[2][5], 1e3 * alone.info["insertion_depth_m"], atol=1e-3)
    for e in envs:
        e.close()


@pytest.mark.slow
def test_batched_outcomes_on_100_dev_seeds():
    """>= 98 % of 100 dev-seed trials end the same batched (8) and one at a time, with a trained base (and
    residual where given): TERDAGGER_EVAL_BASE / TERDAGGER_EVAL_RESIDUAL, else the dev run's base."""
    base = os.environ.get("TERDAGGER_EVAL_BASE", "/work/runs/dev/usb/base/last.pt")
    if not os.path.isfile(base):
        pytest.skip(f"no trained base checkpoint at {base}")
    residual = os.environ.get("TERDAGGER_EVAL_RESIDUAL") or None
    kw = dict(episodes=100, workers=2)
    one = evaluate_policy("usb", base, residual, batch=1, **kw)
    many = evaluate_policy("usb", base, residual, batch=8, **kw)
    same = np.mean([a == b for a, b in zip(one.terminations, many.terminations)])
    assert same >= 0.98, f"{same:.0%} of trials ended the same"


def test_seed_jobs_do_not_depend_on_the_workers():
    from terdagger.experiments.evaluate import JOB_BATCHES, _seed_jobs

    size = JOB_BATCHES * 2
    seeds = list(range(100_000 - 3, 100_000 + 2 * size + 1))
    jobs = _seed_jobs(seeds, 2)
    assert [len(j) for j in jobs] == [3, size, size, 1] and sum(jobs, []) == seeds
    assert all(len({s // size for s in j}) == 1 for j in jobs)
    # a trial's job is its block of seeds: the first trials of a longer run are batched as in a shorter one
    assert _seed_jobs(seeds[:5], 2)[:1] == jobs[:1]


def test_evaluate_policy_batched_gives_the_same_trials_with_one_or_two_workers(tmp_path):
    base, res = _checkpoints(tmp_path)
    kw = dict(episodes=4, max_steps=12, seed0=100_000, batch=2)
    one = evaluate_policy("usb", base, res, workers=1, **kw)
    two = evaluate_policy("usb", base, res, workers=2, **kw)
    assert two.seeds == one.seeds and two.terminations == one.terminations and two.steps == one.steps
    assert two.final_depth_mm == one.final_depth_mm and two.final_offset_mm == one.final_offset_mm  # bit for bit
