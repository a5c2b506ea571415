"""Policies: shapes, no input mutation, overfitting, checkpoints, residual identity, NaN handling."""

from __future__ import annotations

import copy
import dataclasses
import logging

import numpy as np
import pytest
import torch

from terdagger.policies import (
    POLICY_TYPES,
    BasePolicyConfig,
    BasePolicyRunner,
    CheckpointError,
    CheckpointMismatchError,
    ObservationError,
    PolicyConfigError,
    PolicyOutputError,
    ResidualConfig,
    ResidualRunner,
    build_policy,
    config_from_dict,
    config_to_dict,
    fit_stats,
    load_policy,
    save_checkpoint,
)
from terdagger.policies.checkpoint import SCHEMA, read_checkpoint
from terdagger.training.datasets import ChunkDataset, ResidualDataset, all_episodes
from terdagger.training.profiles import policy_config
from terdagger.training.synthetic import synthetic_episode, write_synthetic_store

HW = (24, 32)
T = 30
TINY = {"image_hw": HW, "backbone": "small_cnn", "cnn_channels": (8, 16), "d_model": 32, "n_heads": 2,
        "dim_feedforward": 64, "dropout": 0.0}
TINY_CHUNK = {**TINY, "chunk_size": 8, "n_encoder_layers": 1, "n_decoder_layers": 1, "n_vae_encoder_layers": 1,
              "latent_dim": 8}


def tiny_config(policy_type: str):
    cfg = policy_config("cpu", policy_type)
    extra = {"n_layers": 1} if policy_type == "residual" else TINY_CHUNK
    return dataclasses.replace(cfg, **{**TINY, **extra})


@pytest.fixture(autouse=True)
def _seed_and_threads():
    # One thread: on a 2-core machine shared with other jobs, two torch threads are several times
    # slower than one for models this small (see docs/policies.md).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("stores")
    from terdagger.data import EpisodeStore

    chunk = EpisodeStore.open(write_synthetic_store(root / "chunk.zarr", 4, T, HW, seed=1))
    res = EpisodeStore.open(write_synthetic_store(root / "res.zarr", 3, T, HW, seed=2, residual=True))
    return {"chunk": chunk, "residual": res}


def dataset_for(policy_type, stores):
    cfg = tiny_config(policy_type)
    if policy_type == "residual":
        src = [stores["residual"]]
        return cfg, ResidualDataset(src, all_episodes(src), cfg.cameras, cfg.image_hw)
    src = [stores["chunk"]]
    return cfg, ChunkDataset(src, all_episodes(src), cfg.cameras, cfg.image_hw, cfg.chunk_size)


def fitted_policy(policy_type, stores):
    cfg, ds = dataset_for(policy_type, stores)
    pol = build_policy(cfg)
    pol.model.normalizer.load_stats(fit_stats(ds.stat_arrays()))
    return pol, ds


def first_batch(ds, n=4):
    items = [ds[(k % len(ds), 3 * k)] for k in range(n)]
    return {key: torch.stack([it[key] for it in items]) for key in items[0]}


def observation(seed=0, hw=HW):
    ep = synthetic_episode(np.random.default_rng(seed), 10, hw, residual=True)
    return {k: ep[k][5].copy() for k in ("front", "wrist", "ee_pose", "ee_wrench")}, ep["base_action"][5].copy()


def run_policy(pol, obs, base_action):
    if pol.type == "residual":
        return pol.predict_residual(obs, base_action)
    pred = pol.predict_chunk(obs)
    return pred.poses if pred.wrenches is None else np.concatenate([pred.poses, pred.wrenches], axis=1)


@pytest.mark.parametrize("policy_type", POLICY_TYPES)
def test_forward_inference_shapes_and_no_mutation(policy_type, stores):
    pol, ds = fitted_policy(policy_type, stores)
    batch = first_batch(ds)
    before = {k: v.clone() for k, v in batch.items()}
    pol.model.train()
    losses = pol.model.compute_loss(batch)
    assert torch.isfinite(losses["loss"]) and losses["loss"].ndim == 0
    for k in batch:
        assert torch.equal(batch[k], before[k]), f"compute_loss modified batch[{k!r}]"
    pol.model.eval()

    obs, base_action = observation()
    obs_copy, base_copy = copy.deepcopy(obs), base_action.copy()
    if policy_type == "residual":
        r = pol.predict_residual(obs, base_action)
        assert r.shape == (6,) and np.all(np.isfinite(r))
    else:
        pred = pol.predict_chunk(obs)
        n = pol.config.chunk_size
        assert pred.poses.shape == (n, 7)
        np.testing.assert_allclose(np.linalg.norm(pred.poses[:, 3:], axis=1), 1.0, atol=1e-6)
        if policy_type == "base":
            assert pred.wrenches.shape == (n, 6)
        else:
            assert pred.wrenches is None
        batched = pol.predict_chunks({k: np.stack([v, v]) for k, v in obs.items()})
        assert batched.poses.shape == (2, n, 7)
        np.testing.assert_allclose(batched.poses[0], pred.poses, atol=1e-5)
    for k in obs:
        np.testing.assert_array_equal(obs[k], obs_copy[k], err_msg=f"inference modified obs[{k!r}]")
    np.testing.assert_array_equal(base_action, base_copy)


def _eval_losses(model, batch):
    model.eval()
    with torch.no_grad():
        out = {k: float(v) for k, v in model.compute_loss(batch).items()}
    model.train()
    return out


@pytest.mark.parametrize("policy_type", POLICY_TYPES)
def test_overfits_one_batch(policy_type, stores):
    pol, ds = fitted_policy(policy_type, stores)
    batch = first_batch(ds)
    model = pol.model.train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3 if policy_type != "residual" else 1e-3)
    first = _eval_losses(model, batch)
    for _ in range(120):
        loss = model.compute_loss(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = _eval_losses(model, batch)
    fit = "residual_l1" if policy_type == "residual" else "action_l1"
    for key in ("loss", fit):
        assert final[key] < first[key] / 10, f"{policy_type}: {key} {first[key]:.4g} -> {final[key]:.4g}, not 10x lower"


def test_base_wrench_head_is_trained(stores):
    """On data whose wrench varies (contact force grows with depth) the wrench loss falls."""
    pol, ds = fitted_policy("base", stores)
    model = pol.model.train()
    val = first_batch(ds, n=8)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    head_before = model.wrench_head.weight.detach().clone()
    first = _eval_losses(model, val)["wrench_l1"]
    rng = np.random.default_rng(0)
    for _ in range(60):
        items = [ds[(int(rng.integers(len(ds))), int(rng.integers(T)))] for _ in range(8)]
        batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
        loss = model.compute_loss(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = _eval_losses(model, val)["wrench_l1"]
    assert final < first / 2, f"wrench_l1 {first:.4g} -> {final:.4g}"
    assert not torch.equal(model.wrench_head.weight, head_before)
    assert float(ds.stat_arrays()["ee_wrench"][:, 2].std()) > 1.0  # the data's Fz does vary [N]


@pytest.mark.parametrize("policy_type", POLICY_TYPES)
def test_save_load_gives_identical_outputs(policy_type, stores, tmp_path):
    pol, _ = fitted_policy(policy_type, stores)
    if policy_type == "residual":  # a non-zero residual, so that the comparison means something
        torch.nn.init.normal_(pol.model.head.residual.weight, std=0.01)
    obs, base_action = observation()
    expected = run_policy(pol, obs, base_action)
    path = save_checkpoint(tmp_path / "p.pt", pol.model, meta={"note": "test"})
    loaded = load_policy(path, device="cpu")
    assert loaded.type == policy_type and loaded.config == pol.config
    assert loaded.meta["note"] == "test"
    np.testing.assert_array_equal(run_policy(loaded, obs, base_action), expected)
    ckpt = read_checkpoint(path)
    assert ckpt["schema"] == SCHEMA and "ee_pose_mean" in ckpt["normalizer"]
    np.testing.assert_allclose(loaded.normalizer.ee_pose_mean.numpy(), pol.normalizer.ee_pose_mean.numpy())


def test_untrained_residual_returns_base_action_exactly(stores):
    base, _ = fitted_policy("base", stores)
    residual, _ = fitted_policy("residual", stores)
    obs, _ = observation()
    runner = ResidualRunner(BasePolicyRunner(base, n_exec=4), residual)
    for _ in range(6):
        step = runner.step(obs)
        np.testing.assert_array_equal(step.residual, np.zeros(6))
        np.testing.assert_array_equal(step.action, step.base_action)
    assert residual.predict_residual(obs, step.base_action).tolist() == [0.0] * 6


def test_residual_is_bounded_and_clipping_is_logged(stores, caplog):
    pol, _ = fitted_policy("residual", stores)
    with torch.no_grad():
        pol.model.head.residual.bias.copy_(torch.tensor([1e3, 0, 0, 0, 0, 1e3]))
    obs, base_action = observation()
    with caplog.at_level(logging.WARNING, logger="terdagger.policies.runtime"):
        r = pol.predict_residual(obs, base_action)
    cfg = pol.config
    assert np.linalg.norm(r[:3]) == pytest.approx(cfg.max_dp_m)
    assert np.linalg.norm(r[3:]) == pytest.approx(cfg.max_dr_rad)
    assert pol.clip_count == 1 and "clipped" in caplog.text


def test_residual_ensemble_bounds_the_mean_of_its_members(stores, tmp_path):
    from terdagger.policies import ResidualEnsemble, load_residual

    members = []
    for bias in ([0.004, -0.002, 0.0, 0.0, 0.0, 0.01], [0.0, 0.006, 0.002, 0.0, 0.01, 0.0]):
        pol, _ = fitted_policy("residual", stores)
        with torch.no_grad():  # the head's weight is 0 untrained: the normalised output is the bias
            pol.model.head.residual.bias.copy_(torch.as_tensor(bias) / pol.normalizer.residual_scale)
        members.append(pol)
    obs, base_action = observation()
    raws = [m.raw_residual(obs, base_action) for m in members]
    ens = ResidualEnsemble(members)
    np.testing.assert_allclose(ens.predict_residual(obs, base_action), np.mean(raws, axis=0), rtol=1e-5)
    assert ens.type == "residual" and ens.clip_count == 0
    with torch.no_grad():  # a mean past the bound is clipped once, on the ensemble
        members[1].model.head.residual.bias.copy_(torch.tensor([1e3, 0, 0, 0, 0, 0]))
    r = ens.predict_residual(obs, base_action)
    assert np.linalg.norm(r[:3]) == pytest.approx(ens.config.max_dp_m) and ens.clip_count == 1
    assert members[0].clip_count == members[1].clip_count == 0
    paths = [tmp_path / "a.pt", tmp_path / "b.pt"]
    for m, path in zip(members, paths):
        save_checkpoint(path, m.model)
    assert isinstance(load_residual(paths), ResidualEnsemble) and not isinstance(load_residual(paths[0]),
                                                                                  ResidualEnsemble)
    with pytest.raises(ValueError, match="at least 2"):
        ResidualEnsemble(members[:1])
    base, _ = fitted_policy("base", stores)
    with pytest.raises(TypeError, match="not a residual"):
        ResidualEnsemble([members[0], base])
    other = build_policy(dataclasses.replace(members[0].config, image_hw=(48, 64)))
    with pytest.raises(ValueError, match="cameras"):
        ResidualEnsemble([members[0], other])
    save_checkpoint(tmp_path / "base.pt", base.model)
    with pytest.raises(CheckpointMismatchError, match="'base' policy, expected 'residual'"):
        load_residual([paths[0], tmp_path / "base.pt"])


def test_base_runner_receding_horizon(stores):
    pol, _ = fitted_policy("base", stores)
    n, n_exec = pol.config.chunk_size, 3
    calls = []

    def fake_predict(obs):
        from terdagger.policies import ChunkPrediction

        q = len(calls)
        calls.append(q)
        poses = np.tile([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], (n, 1))
        poses[:, 0] = 100 * q + np.arange(n)  # chunk q, element i -> x = 100 q + i
        wrenches = np.zeros((n, 6))
        wrenches[:, 2] = 100 * q + np.arange(n)
        return ChunkPrediction(poses, wrenches)

    pol.predict_chunk = fake_predict
    runner = BasePolicyRunner(pol, n_exec=n_exec)
    obs, _ = observation()
    xs, fz = [], []
    for _ in range(7):
        a, w = runner.step(obs)
        xs.append(a[0])
        fz.append(None if w is None else w[2])
    assert calls == [0, 1, 2]  # queried at steps 0, 3, 6
    assert xs == [0, 1, 2, 100, 101, 102, 200]
    # predicted wrench for the current step: element k-1 of the chunk queried k steps ago
    assert fz == [None, 0, 1, 2, 100, 101, 102]
    with pytest.raises(ValueError, match="n_exec"):
        BasePolicyRunner(pol, n_exec=n + 1)
    # seam blending: the new chunk's first B poses lean on what the old chunk predicted for the same steps
    blended = BasePolicyRunner(pol, n_exec=n_exec, seam_blend_steps=2)
    calls.clear()
    xs = [blended.step(obs)[0][0] for _ in range(7)]
    # step 3: old chunk 0's element 3 (x = 3) vs new chunk 1's element 0 (x = 100), w = 1/3; step 4: 4 vs 101, w = 2/3
    np.testing.assert_allclose(xs, [0, 1, 2, 3 + (100 - 3) / 3, 4 + 2 * (101 - 4) / 3, 102,
                                    103 + (200 - 103) / 3])
    blended.reset()  # a reset forgets the old chunk: nothing to blend with
    calls.clear()
    assert blended.step(obs)[0][0] == 0
    with pytest.raises(ValueError, match="seam_blend_steps"):
        BasePolicyRunner(pol, n_exec=n_exec, seam_blend_steps=n - n_exec + 1)


def test_posterior_and_reconstruct(stores):
    pol, ds = fitted_policy("base", stores)
    obs, _ = observation()
    sample = ds[(0, 2)]
    a, w = sample["action"].numpy(), sample["wrench_chunk"].numpy()
    mu, logvar = pol.posterior(obs, a, w)
    assert mu.shape == logvar.shape == (pol.config.latent_dim,)
    poses = pol.reconstruct(obs, a, w)
    assert poses.shape == (pol.config.chunk_size, 7)
    with pytest.raises(ObservationError, match="wrench_chunk"):
        pol.posterior(obs, a, None)
    act, _ = fitted_policy("act", stores)
    assert act.posterior(obs, a)[0].shape == (act.config.latent_dim,)
    with pytest.raises(TypeError, match="chunk policy"):
        fitted_policy("residual", stores)[0].posterior(obs, a, w)


def test_latent_spread_is_the_std_of_chunks_decoded_from_seeded_prior_samples(stores):
    """The base CVAE's uncertainty (C.U.R.'s, without a residual ensemble) against decodes one latent at a time."""
    pol, _ = fitted_policy("base", stores)
    pol.model.eval()
    obs, _ = observation()
    z = torch.randn(5, pol.config.latent_dim, generator=torch.Generator().manual_seed(3))
    images, pose, wrench = pol._state(obs, batched=False, need_wrench=True)
    with torch.inference_mode():
        one_by_one = np.stack([pol.model.predict(images, pose, wrench, z=z[i : i + 1])[0][0, :, :3].numpy()
                               for i in range(5)])  # fmt: skip
    expected = one_by_one.std(axis=0).mean()
    spread = pol.latent_spread(obs, samples=5, seed=3)
    assert spread == pytest.approx(expected, rel=1e-4) and spread > 0  # an untrained decoder uses z
    assert pol.latent_spread(obs, samples=5, seed=3) == spread  # seeded
    with pytest.raises(ValueError, match="samples >= 2"):
        pol.latent_spread(obs, samples=1)
    with pytest.raises(TypeError, match="chunk policy"):
        fitted_policy("residual", stores)[0].latent_spread(obs)


def test_nan_output_raises_clear_error(stores):
    obs, base_action = observation()
    for policy_type in ("base", "residual"):
        pol, _ = fitted_policy(policy_type, stores)
        head = pol.model.head.residual if policy_type == "residual" else pol.model.action_head
        with torch.no_grad():
            head.bias.fill_(float("nan"))
        with pytest.raises(PolicyOutputError, match="non-finite"):
            run_policy(pol, obs, base_action)


def test_bad_observations_are_refused(stores):
    pol, _ = fitted_policy("base", stores)
    obs, _ = observation()
    with pytest.raises(ObservationError, match="ee_wrench"):
        pol.predict_chunk({k: v for k, v in obs.items() if k != "ee_wrench"})
    with pytest.raises(ObservationError, match="uint8"):
        pol.predict_chunk({**obs, "front": obs["front"].astype(np.float32)})
    with pytest.raises(ObservationError, match="NaN"):
        pol.predict_chunk({**obs, "ee_pose": np.full(7, np.nan)})
    big, _ = observation(hw=(48, 64))  # other image sizes are resized, not refused
    assert pol.predict_chunk(big).poses.shape == (pol.config.chunk_size, 7)


def test_checkpoint_of_other_config_type_or_schema_fails_clearly(stores, tmp_path):
    pol, _ = fitted_policy("base", stores)
    path = save_checkpoint(tmp_path / "base.pt", pol.model)
    other = dataclasses.replace(pol.config, d_model=64)
    with pytest.raises(CheckpointMismatchError, match=r"d_model: checkpoint 32 vs requested 64"):
        load_policy(path, config=other)
    with pytest.raises(CheckpointMismatchError, match="'base' policy, expected 'residual'"):
        load_policy(path, expect_type="residual")
    ckpt = torch.load(path, weights_only=True)
    ckpt["schema_version"] = 99
    torch.save(ckpt, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="schema version 99"):
        load_policy(tmp_path / "future.pt")
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a terdagger policy checkpoint"):
        load_policy(tmp_path / "foreign.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        load_policy(tmp_path / "junk.pt")
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"]["d_model"] = 64  # config and weights disagree
    torch.save(ckpt, tmp_path / "tampered.pt")
    with pytest.raises(CheckpointMismatchError, match="weights do not fit"):
        load_policy(tmp_path / "tampered.pt")


def test_config_validation_lists_choices():
    with pytest.raises(PolicyConfigError, match="resnet18"):
        BasePolicyConfig(backbone="vgg")
    with pytest.raises(PolicyConfigError, match="divisible by n_heads"):
        BasePolicyConfig(d_model=100, n_heads=8)
    with pytest.raises(PolicyConfigError, match="cameras"):
        ResidualConfig(cameras=("top",))
    with pytest.raises(PolicyConfigError, match="valid fields"):
        config_from_dict("base", {"d_modle": 3})
    with pytest.raises(PolicyConfigError, match="valid types"):
        config_from_dict("diffusion", {})
    cfg = BasePolicyConfig(d_model=256)
    assert config_from_dict("base", config_to_dict(cfg)) == cfg


def test_quaternion_sign_does_not_change_statistics():
    rng = np.random.default_rng(0)
    poses = np.tile([0.5, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0], (50, 1)) + rng.normal(0, 1e-3, (50, 7))
    poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    flipped = poses.copy()
    flipped[::2, 3:] *= -1
    a = fit_stats({"ee_pose": poses, "action": poses})
    b = fit_stats({"ee_pose": flipped, "action": flipped})
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=1e-12)
    assert a["ee_pose_std"][4] < 0.01  # not inflated by sign flips


def test_user_supplied_resnet18_weights_load(tmp_path):
    import torchvision

    from terdagger.policies.backbones import ResNet18Trunk, SmallCNN, load_resnet18_weights

    net = torchvision.models.resnet18(weights=None)
    torch.save(net.state_dict(), tmp_path / "r18.pth")  # torchvision format, with fc.*
    trunk = ResNet18Trunk()
    load_resnet18_weights(trunk, tmp_path / "r18.pth")
    torch.testing.assert_close(trunk.body[0].weight, net.conv1.weight)
    torch.testing.assert_close(trunk.body[7][1].conv2.weight, net.layer4[1].conv2.weight)
    torch.testing.assert_close(trunk.body[1].running_var, net.bn1.running_var)
    with pytest.raises(TypeError, match="resnet18"):
        load_resnet18_weights(SmallCNN((8,)), tmp_path / "r18.pth")
    torch.save({"conv9.weight": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="unexpected key"):
        load_resnet18_weights(trunk, tmp_path / "bad.pth")

@pytest.mark.slow
@pytest.mark.parametrize("policy_type", POLICY_TYPES)
def test_paper_profile_runs_at_480x640(policy_type):
    pol = build_policy(policy_config("paper", policy_type))
    obs, base_action = observation(hw=(480, 640))
    out = run_policy(pol, obs, base_action)
    assert out.shape == ((6,) if policy_type == "residual" else (100, 13 if policy_type == "base" else 7))
    n_params = sum(p.numel() for p in pol.model.parameters())
    assert n_params > (10e6 if policy_type == "residual" else 80e6)


def test_random_shift_matches_an_edge_padded_crop_and_only_acts_in_training():
    from terdagger.policies.backbones import ImageTokenizer, random_shift

    x = torch.arange(2 * 3 * 6 * 8, dtype=torch.float32).reshape(2, 3, 6, 8)
    assert random_shift(x, 0) is x
    torch.manual_seed(3)
    out = random_shift(x, 2)
    torch.manual_seed(3)
    offsets = torch.randint(0, 5, (2, 2)).tolist()  # the same draw: (dy, dx) per image
    for i, (dy, dx) in enumerate(offsets):
        ref = np.pad(x[i].numpy(), ((0, 0), (2, 2), (2, 2)), mode="edge")[:, dy : dy + 6, dx : dx + 8]
        np.testing.assert_array_equal(out[i].numpy(), ref)
    assert any(o != [2, 2] for o in offsets)  # (an offset other than the centre was drawn and checked)

    tok = ImageTokenizer("small_cnn", (8, 8), 2, 16, (32, 32), shared=True, shift_px=4)
    images = torch.randint(0, 256, (3, 2, 32, 32, 3), dtype=torch.uint8)
    tok.eval()
    with torch.no_grad():
        a, b = tok(images)[0], tok(images)[0]
        torch.testing.assert_close(a, b, rtol=0, atol=0)  # evaluation sees the images as they are
        tok.train()
        c = tok(images)[0]
    assert not torch.allclose(a, c)


def test_shift_px_is_validated_and_set_from_strings():
    from terdagger.policies.config import with_overrides

    with pytest.raises(PolicyConfigError, match="shift_px"):
        BasePolicyConfig(shift_px=-1)
    with pytest.raises(PolicyConfigError, match="shift_px"):
        ResidualConfig(image_hw=(32, 32), shift_px=16)
    assert with_overrides(BasePolicyConfig(), {"shift_px": "4"}).shift_px == 4
    assert config_from_dict("base", {k: v for k, v in config_to_dict(BasePolicyConfig()).items() if k != "shift_px"})\
        .shift_px == 0  # a checkpoint from before the option reads as no augmentation
