"""The execution loop and the evaluation jobs, with tiny untrained policies (shapes and bookkeeping; the
numbers they produce are meaningless)."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from tiny_policies import near_the_start

from terdagger.detect import make_detector
from terdagger.experiments.detection import markdown, save_thresholds, load_threshold, score_rollout, summarise
from terdagger.experiments.evaluate import evaluate_policy
from terdagger.experiments.stats import wilson_interval
from terdagger.policies import BasePolicyRunner, PolicyOutputError, ResidualRunner, build_policy, save_checkpoint
from terdagger.runtime import run_policy
from terdagger.sim import InsertionEnv
from terdagger.training.profiles import policy_config

TINY = {"image_hw": (48, 64), "cnn_channels": (8, 8, 8), "d_model": 32, "n_heads": 2, "dim_feedforward": 32,
        "chunk_size": 10, "n_encoder_layers": 1, "n_decoder_layers": 1, "n_vae_encoder_layers": 1, "latent_dim": 4}


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(n)


def tiny_base(tmp_path, kind="base"):
    cfg = dataclasses.replace(policy_config("cpu", kind), **TINY)
    pol = near_the_start(build_policy(cfg))  # its targets near the start pose, inside the workspace box
    return pol, save_checkpoint(tmp_path / f"{kind}.pt", pol.model)


@pytest.fixture(scope="module")
def env():
    e = InsertionEnv("usb", image_hw=(48, 64), max_steps=30)
    yield e
    e.close()


def test_run_policy_records_every_step(tmp_path, env):
    pol, _ = tiny_base(tmp_path)
    runner = ResidualRunner(BasePolicyRunner(pol, n_exec=5))
    det = make_detector("force", threshold=np.inf)
    r = run_policy(env, runner, seed=1, detector=det, record_images=True)
    assert r.steps == 30 and r.termination == "timeout" and not r.success
    A = r.arrays
    assert A["action"].shape == (30, 7) and A["front"].shape == (30, 48, 64, 3)
    assert np.isnan(A["pred_wrench"][0]).all() and np.isfinite(A["pred_wrench"][1:]).all()
    np.testing.assert_allclose(A["action"], A["base_action"])  # no residual: executed = base
    s = r.scores["force"]
    np.testing.assert_allclose(s[1:], np.abs(A["pred_wrench"][1:] - A["ee_wrench"][1:]).sum(1), rtol=1e-12)
    traces = score_rollout(pol, r, stride=3)
    assert set(traces) == {"kl", "recon", "position", "force", "force_stalled", "stall"}
    assert all(v.shape == (30,) and np.isfinite(v).all() for v in traces.values())
    assert traces["kl"][:10].sum() == 0 and traces["kl"][10:].min() > 0  # needs n = 10 steps of history
    np.testing.assert_allclose(traces["position"][1:], np.linalg.norm(A["base_action"][:-1, :3] - A["ee_pose"][1:, :3], axis=1))


def test_alarm_hands_over_to_the_intervention(tmp_path, env):
    pol, _ = tiny_base(tmp_path)
    runner = ResidualRunner(BasePolicyRunner(pol, n_exec=5))
    calls = []

    def on_alarm(e, obs, info, rollout):
        calls.append(rollout.alarm_step)
        return {"success": True}

    r = run_policy(env, runner, seed=1, detector=make_detector("force", threshold=-1.0), on_alarm=on_alarm)
    assert calls == [1]  # the first step with a prediction for "now"
    assert r.termination == "intervention" and r.success and r.alarm_step == 1


def test_nan_policy_output_stops_the_robot_safely(tmp_path, env):
    pol, _ = tiny_base(tmp_path)

    class Broken:
        def __init__(self, runner):
            self.runner, self.residual = runner, None

        def reset(self):
            self.runner.reset()

        def step(self, obs):
            if self.runner.base.t >= 3:
                raise PolicyOutputError("the base policy produced non-finite poses")
            return self.runner.step(obs)

    r = run_policy(env, Broken(ResidualRunner(BasePolicyRunner(pol, n_exec=5))), seed=2)
    assert r.termination == "policy_fault" and r.steps == 3
    hold = env.robot.controller.target
    np.testing.assert_allclose(hold[:3], env.robot.tcp_pose()[:3], atol=1e-9)  # target := where it is


def test_evaluate_policy_counts_and_interval(tmp_path):
    _, path = tiny_base(tmp_path, "act")
    # one environment at a time: the rollout below is then the same to the last bit (a batched policy call sums in
    # another order, 1e-5 mm apart after 5 steps)
    res = evaluate_policy("usb", path, episodes=2, max_steps=5, batch=1)
    assert res.seeds == [100_000, 100_001] and res.success == [False, False]
    assert res.terminations == ["timeout", "timeout"]
    lo, hi = res.ci95
    assert lo == 0.0 and 0.5 < hi < 0.9
    json.dumps(res.to_json())
    # the final plug state: the tip in the socket frame by quaternion maths (the env uses MuJoCo's xmat)
    from terdagger.experiments.evaluate import make_env_for, make_runner
    from terdagger.geometry import quat_conj, quat_rotate

    runner = make_runner(str(path), None)
    r = run_policy(make_env_for("usb", runner), runner, 100_001, max_steps=5)
    rel = quat_rotate(quat_conj(r.info["socket_pose"][3:]), r.info["plug_tip_pose"][:3] - r.info["socket_pose"][:3])
    np.testing.assert_allclose(res.final_depth_mm[1], -1e3 * rel[2], atol=1e-6)
    np.testing.assert_allclose(res.final_lateral_mm[1], 1e3 * np.hypot(rel[0], rel[1]), atol=1e-6)
    np.testing.assert_allclose(res.final_offset_mm[1], 1e3 * rel[:2], atol=1e-6)
    assert res.final_depth_mm[1] < 0  # 0.1 s after the start the plug is still above the socket


def test_evaluate_policy_with_a_residual_ensemble_records_its_members(tmp_path):
    """Two residuals with different constant outputs (zero weights, set biases): the rollout executes
    clip(mean of the members) every step (averaged first, then bounded: here |dr| of the mean is clipped, |dp| not,
    and member 1 alone would have its |dp| clipped), and the evaluation of the pair differs from member 0's."""
    _, base_path = tiny_base(tmp_path, "base")
    cfg = dataclasses.replace(policy_config("cpu", "residual"), image_hw=TINY["image_hw"], backbone="small_cnn",
                              cnn_channels=TINY["cnn_channels"], d_model=TINY["d_model"], n_heads=TINY["n_heads"],
                              dim_feedforward=TINY["dim_feedforward"], n_layers=1)
    outputs = np.array([[0.004, -0.002, 0.001, 0.0, 0.0, 0.01],  # [dp (m), dr (rad)] of member 0 and member 1
                        [0.05, 0.02, 0.0, 0.06, 0.0, 0.09]])
    paths = []
    for i, out in enumerate(outputs):
        model = build_policy(cfg).model
        with torch.no_grad():
            model.head.residual.weight.zero_()
            model.head.residual.bias.copy_(torch.tensor(out))
        paths.append(str(save_checkpoint(tmp_path / f"res{i}.pt", model)))
    # the reference: the mean, then each part scaled down to its bound (|dp| <= max_dp_m, |dr| <= max_dr_rad)
    mean = outputs.mean(axis=0)
    want = mean.copy()
    for sl, bound in ((slice(0, 3), cfg.max_dp_m), (slice(3, 6), cfg.max_dr_rad)):
        want[sl] *= min(1.0, bound / np.linalg.norm(mean[sl]))
    assert np.linalg.norm(mean[:3]) < cfg.max_dp_m < np.linalg.norm(outputs[1, :3])  # the order matters here
    assert np.linalg.norm(mean[3:]) > cfg.max_dr_rad
    from terdagger.experiments.evaluate import make_env_for, make_runner

    runner = make_runner(base_path, paths)
    r = run_policy(make_env_for("usb", runner), runner, 100_000, max_steps=4)
    np.testing.assert_allclose(r.arrays["residual"], np.tile(want, (4, 1)), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(r.arrays["action"][:, :3], r.arrays["base_action"][:, :3] + want[:3], atol=1e-7)
    ens = evaluate_policy("usb", base_path, paths, episodes=1, max_steps=3)
    one = evaluate_policy("usb", base_path, paths[0], episodes=1, max_steps=3)
    assert ens.residual == paths and one.residual == paths[0]
    assert ens.steps == one.steps == [3]
    assert ens.residual_clips == 3 and one.residual_clips == 0  # the mean's |dr| every step; member 0 never
    assert np.abs(np.subtract(ens.final_offset_mm, one.final_offset_mm)).max() > 0.02  # [mm]: they moved it apart


@pytest.mark.parametrize("k", [0, 1, 13, 45, 50])
def test_wilson_interval_matches_scipy(k):
    from scipy.stats import binomtest

    ref = binomtest(k, 50).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(wilson_interval(k, 50), (ref.low, ref.high), atol=1e-12)


def _episode(success, peak, T=20, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(0, 1, T)
    tr = {d: base.copy() for d in ("kl", "recon", "position", "force")}
    tr["force"][T // 2] = peak
    return {"seed": seed, "success": success, "termination": "success" if success else "jam", "steps": T,
            "traces": {k: v.tolist() for k, v in tr.items()}}


def test_summarise_known_answer(tmp_path):
    eps = [_episode(False, 20.0, seed=1), _episode(False, 15.0, seed=2), _episode(True, 5.0, seed=3),
           _episode(True, 16.0, seed=4), _episode(True, 3.0, seed=5), _episode(False, 30.0, seed=6)]
    s = summarise("usb", eps)
    f = s["detectors"]["force"]
    assert f["threshold"] < 15.0 and f["threshold"] > 14.999  # just below the smallest failure maximum
    assert f["recall"] == 1.0 and abs(f["precision"] - 3 / 4) < 1e-12  # one success (16) is flagged
    assert "Force prediction error" in markdown(s)
    ckpt = tmp_path / "run" / "last.pt"
    ckpt.parent.mkdir()
    save_thresholds(ckpt, "usb", s)
    assert load_threshold(ckpt, "usb") == f["threshold"]
    with pytest.raises(KeyError):
        load_threshold(ckpt, "two_pin")


def test_summarise_all_success_has_a_clear_note():
    s = summarise("usb", [_episode(True, 1.0, seed=i) for i in range(3)])
    assert "all episodes succeeded" in s["note"] and not s["detectors"]


@pytest.mark.slow  # Ray's worker start-up (torch import in each worker) takes minutes on a loaded 2-core machine
def test_ray_backend_matches_processes(tmp_path):
    pytest.importorskip("ray")
    _, path = tiny_base(tmp_path, "act")
    a = evaluate_policy("usb", path, episodes=2, max_steps=4, backend="ray", workers=2)
    b = evaluate_policy("usb", path, episodes=2, max_steps=4)
    assert a.seeds == b.seeds and a.terminations == b.terminations and a.steps == b.steps
    import ray

    ray.shutdown()
