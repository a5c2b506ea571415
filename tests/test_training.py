"""Training: datasets over the episode store, the loop (checkpoints, resume, init), profiles, CLI."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch

from terdagger.data import EpisodeStore
from terdagger.policies import CheckpointMismatchError, PolicyConfigError, load_policy, resolve_device
from terdagger.training import (
    ChunkDataset,
    DatasetError,
    ResidualDataset,
    RunDirError,
    make_train_config,
    policy_config,
    split_episodes,
    train,
    train_defaults,
)
from terdagger.training.cli import config_from_options
from terdagger.training.datasets import all_episodes
from terdagger.training.synthetic import write_synthetic_store

HW = (24, 32)
T = 20
TINY = {"image_hw": "24,32", "backbone": "small_cnn", "cnn_channels": "8,16", "d_model": "32", "n_heads": "2",
        "dim_feedforward": "64", "dropout": "0"}
TINY_CHUNK = {**TINY, "chunk_size": "6", "n_encoder_layers": "1", "n_decoder_layers": "1",
              "n_vae_encoder_layers": "1", "latent_dim": "8"}


@pytest.fixture(autouse=True)
def _threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # see test_policies.py
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    return {"chunk": str(write_synthetic_store(root / "chunk.zarr", 5, T, HW, seed=3)),
            "chunk2": str(write_synthetic_store(root / "chunk2.zarr", 2, 12, (48, 64), seed=4)),
            "residual": str(write_synthetic_store(root / "res.zarr", 3, T, HW, seed=5, residual=True))}


def tiny_train_config(policy_type, data_paths, out, **kw):
    ov = TINY_CHUNK if policy_type != "residual" else {**TINY, "n_layers": "1"}
    kw.setdefault("epochs", 3)
    return make_train_config("cpu", policy_type, data_paths, str(out), overrides=ov, progress=False, **kw)


def test_chunk_samples_align_actions_and_wrenches_with_padding(data):
    store = EpisodeStore.open(data["chunk"])
    ds = ChunkDataset([store], all_episodes([store]), ("front", "wrist"), HW, chunk_size=6)
    ep = store.get_episode(1)
    s = T - 4  # the chunk runs past the end of the episode
    item = ds[(1, s)]
    np.testing.assert_allclose(item["ee_pose"].numpy(), ep["ee_pose"][s], atol=1e-6)
    np.testing.assert_allclose(item["action"][:4].numpy(), ep["action"][s:s + 4], atol=1e-6)
    np.testing.assert_allclose(item["action"][4:].numpy(), np.repeat(ep["action"][-1:], 2, 0), atol=1e-6)
    assert item["action_pad"].tolist() == [False] * 4 + [True] * 2
    np.testing.assert_allclose(item["wrench_chunk"][:3].numpy(), ep["ee_wrench"][s + 1:s + 4], atol=1e-5)
    assert item["wrench_pad"].tolist() == [False] * 3 + [True] * 3
    assert item["images"].shape == (2, *HW, 3) and item["images"].dtype == torch.uint8
    np.testing.assert_array_equal(item["images"][0].numpy(), ep["front"][s])


def test_plans_and_split_are_seeded(data):
    store = EpisodeStore.open(data["chunk"])
    eps = all_episodes([store])
    tr, va = split_episodes(eps, 0.2, seed=0)
    assert len(va) == 1 and sorted(tr + va) == eps and split_episodes(eps, 0.2, seed=0) == (tr, va)
    ds = ChunkDataset([store], eps, ("front", "wrist"), HW, chunk_size=6)
    plan = ds.plan("episode", np.random.default_rng(1))
    assert sorted(k for k, _ in plan) == list(range(len(eps)))  # one start per episode per epoch
    assert plan == ds.plan("episode", np.random.default_rng(1))
    assert sorted(ds.plan("step", np.random.default_rng(1))) == [(k, s) for k in range(len(eps)) for s in range(T)]
    with pytest.raises(ValueError, match="episode"):
        ds.plan("random", np.random.default_rng(0))


def _region_store(path, phases_per_episode):
    """A residual store whose episodes carry the given region codes in ``phase``."""
    from terdagger.data import float_key, pose_key
    from terdagger.training.synthetic import synthetic_episode

    rng = np.random.default_rng(7)
    extra = {"base_action": pose_key("A_hat"), "residual": float_key(6, "float64", "dA")}
    with EpisodeStore.create(path, meta={"task": "synthetic", "fps": 50}, image_hw=HW, extra_keys=extra) as store:
        for phases in phases_per_episode:
            ep = synthetic_episode(rng, len(phases), HW, residual=True)
            ep["phase"] = np.asarray(phases, np.int8)
            store.add_episode(ep)
    return EpisodeStore.open(path)


def test_region_plan_balances_the_regions(data, tmp_path):
    # 2 episodes, 30 steps: region 0 x 16, region 1 x 2, region 2 x 10, region 3 x 2 (a residual store's skew)
    phases = [[0] * 8 + [1] + [2] * 5 + [3], [0] * 8 + [1] + [2] * 5 + [3]]
    store = _region_store(tmp_path / "regions.zarr", phases)
    ds = ResidualDataset([store], all_episodes([store]), ("front", "wrist"), HW)
    plan = ds.plan("region", np.random.default_rng(3))
    assert len(plan) == 30  # as many items as a "step" epoch
    codes = np.array([phases[k][s] for k, s in plan])
    assert np.bincount(codes).tolist() == [8, 8, 7, 7]  # equal shares (30 = 8 + 8 + 7 + 7)
    assert plan == ds.plan("region", np.random.default_rng(3)) != ds.plan("region", np.random.default_rng(4))
    assert all(0 <= s < 15 for _, s in plan)
    chunk = EpisodeStore.open(data["chunk"])
    with pytest.raises(DatasetError, match="region labels"):
        ChunkDataset([chunk], all_episodes([chunk]), ("front", "wrist"), HW, chunk_size=6).plan(
            "region", np.random.default_rng(0))
    cfg = tiny_train_config("residual", [str(tmp_path / "regions.zarr")], tmp_path / "run", epochs=1,
                            sampling="region", val_frac=0.0)
    assert load_policy(train(cfg)).type == "residual"


def test_aux_offset_target_is_the_demonstration_end_minus_the_base_action(data, tmp_path):
    phases = [[0] * 4 + [1] + [2] * 6 + [3] * 3, [0] * 3 + [2] * 4 + [3] * 2]
    store = _region_store(tmp_path / "aux.zarr", phases)
    ds = ResidualDataset([store], all_episodes([store]), ("front", "wrist"), HW, aux_offset=True)
    for k, ph in enumerate(phases):
        ep = store.get_episode(k)
        end = ep["ee_pose"][np.flatnonzero(np.asarray(ph) == 2)[-1], :2]  # the last human-region pose
        for s in (0, len(ph) - 1):
            np.testing.assert_allclose(ds[(k, s)]["aux_offset"].numpy(), end - ep["base_action"][s, :2], atol=1e-6)
    assert "aux_offset" not in ResidualDataset([store], all_episodes([store]), ("front", "wrist"), HW)[(0, 0)]
    no_human = _region_store(tmp_path / "no_human.zarr", [[0] * 5 + [3] * 3])
    with pytest.raises(DatasetError, match="no human-region samples"):
        ResidualDataset([no_human], all_episodes([no_human]), ("front", "wrist"), HW, aux_offset=True)
    # the paper's head starts at zero: an untrained residual changes nothing
    from terdagger.policies.checkpoint import build_model

    fresh = build_model(tiny_train_config("residual", [str(tmp_path / "aux.zarr")], tmp_path / "run", epochs=1).policy)
    item = ds[(0, 0)]
    with torch.no_grad():
        assert not fresh.predict(item["images"][None], item["ee_pose"][None], item["base_action"][None]).any()
        assert fresh.predict_with_offset(item["images"][None], item["ee_pose"][None], item["base_action"][None])[1] is None


def test_datasets_name_missing_keys(data):
    chunk = EpisodeStore.open(data["chunk"])
    with pytest.raises(DatasetError, match=r"lacks keys \['base_action', 'residual'\]"):
        ResidualDataset([chunk], all_episodes([chunk]), ("front", "wrist"), HW)


def test_images_of_another_size_are_resized(data):
    store = EpisodeStore.open(data["chunk2"])  # 48x64 images
    ds = ChunkDataset([store], all_episodes([store]), ("front", "wrist"), HW, chunk_size=6)
    assert ds[(0, 0)]["images"].shape == (2, *HW, 3)


def test_train_writes_checkpoints_metrics_and_loads(data, tmp_path, caplog):
    cfg = tiny_train_config("base", [data["chunk"], data["chunk2"]], tmp_path / "run", checkpoint_every=2)
    with caplog.at_level("INFO", logger="terdagger.training.loop"):
        last = train(cfg)
    # without a progress bar, each checkpoint is logged (how a log file shows a run's progress)
    assert [r.getMessage().split(": epoch ")[1].split(",")[0] for r in caplog.records if ": epoch " in r.getMessage()] \
        == ["2/3", "3/3"]
    assert last == tmp_path / "run" / "last.pt"
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["epoch_0002.pt", "epoch_0003.pt"]
    rows = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    for col in ("train_loss", "train_action_l1", "train_kl", "train_wrench_l1", "val_loss", "val_action_l1_prior"):
        assert np.isfinite(float(rows[-1][col])), col
    saved = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert saved["policy_type"] == "base" and saved["policy"]["d_model"] == 32
    pol = load_policy(last)
    assert pol.type == "base" and pol.meta["epoch"] == 3 and pol.normalizer.fitted
    assert pol.meta["train_config"]["data"] == [data["chunk"], data["chunk2"]]
    # statistics come from the data, not identity
    assert abs(float(pol.normalizer.ee_pose_mean[2])) > 0.1


def test_resume_continues_exactly(data, tmp_path):
    straight = train(tiny_train_config("act", [data["chunk"]], tmp_path / "a", epochs=4))
    train(tiny_train_config("act", [data["chunk"]], tmp_path / "b", epochs=2))
    resumed = train(tiny_train_config("act", [data["chunk"]], tmp_path / "b", epochs=4, resume=True))
    sa = torch.load(straight, weights_only=True)["model"]
    sb = torch.load(resumed, weights_only=True)["model"]
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=1e-5, atol=1e-6, msg=k)
    rows = list(csv.DictReader((tmp_path / "b" / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]


def test_run_directory_guards(data, tmp_path):
    with pytest.raises(RunDirError, match="no checkpoint"):
        train(tiny_train_config("act", [data["chunk"]], tmp_path / "none", resume=True))
    train(tiny_train_config("act", [data["chunk"]], tmp_path / "run", epochs=1))
    with pytest.raises(RunDirError, match="--resume"):
        train(tiny_train_config("act", [data["chunk"]], tmp_path / "run", epochs=1))
    other = tiny_train_config("act", [data["chunk"]], tmp_path / "run", epochs=2, resume=True)
    other = dataclasses.replace(other, policy=dataclasses.replace(other.policy, d_model=64))
    with pytest.raises(CheckpointMismatchError, match="d_model"):
        train(other)


def test_finetune_from_init_keeps_statistics_and_checks_architecture(data, tmp_path):
    base = train(tiny_train_config("base", [data["chunk"]], tmp_path / "base", epochs=1))
    src = load_policy(base)
    ft = train(tiny_train_config("base", [data["chunk2"]], tmp_path / "ft", epochs=1, init=str(base)))
    tuned = load_policy(ft)
    torch.testing.assert_close(tuned.normalizer.ee_pose_mean, src.normalizer.ee_pose_mean)
    bad = tiny_train_config("base", [data["chunk2"]], tmp_path / "bad", epochs=1, init=str(base))
    bad = dataclasses.replace(bad, policy=dataclasses.replace(bad.policy, n_heads=4))
    with pytest.raises(CheckpointMismatchError, match="n_heads"):
        train(bad)
    with pytest.raises(CheckpointMismatchError, match="expected 'act'"):
        train(tiny_train_config("act", [data["chunk2"]], tmp_path / "bad2", epochs=1, init=str(base)))


def test_train_residual_on_residual_store(data, tmp_path):
    cfg = tiny_train_config("residual", [data["residual"]], tmp_path / "res", epochs=2)
    assert cfg.sampling == "step"
    pol = load_policy(train(cfg))
    assert pol.type == "residual"
    rows = list(csv.DictReader((tmp_path / "res" / "metrics.csv").open()))
    assert "train_residual_l1" in rows[0] and float(rows[0]["samples_per_s"]) > 0
    with pytest.raises(DatasetError, match="base_action"):
        train(tiny_train_config("residual", [data["chunk"]], tmp_path / "res2", epochs=1))


def test_cli_parser_builds_config(data, tmp_path):
    from terdagger.cli import parse
    from terdagger.errors import UsageError
    from terdagger.options import TrainOptions

    opts = parse(["train", "--policy", "filic", "--data", data["chunk"], data["chunk2"], "--out",
                  str(tmp_path / "x"), "--epochs", "7", "--seed", "3", "--set", "d_model=128",
                  "--set", "cnn_channels=8,16,32", "--no-progress"])
    assert isinstance(opts, TrainOptions) and opts.overrides == {"d_model": "128", "cnn_channels": "8,16,32"}
    cfg = config_from_options(opts)
    assert cfg.policy.type == "filic" and cfg.policy.d_model == 128 and cfg.policy.cnn_channels == (8, 16, 32)
    assert cfg.epochs == 7 and cfg.seed == 3 and cfg.data == (data["chunk"], data["chunk2"])
    assert cfg.device == "auto" and cfg.profile == "cpu" and not cfg.progress
    bad = parse(["train", "--policy", "act", "--data", "d", "--out", "o", "--set", "d_modle=3"])
    with pytest.raises(PolicyConfigError, match="valid fields"):
        config_from_options(bad)
    with pytest.raises(UsageError, match="diffusion"):
        parse(["train", "--policy", "diffusion", "--data", "d", "--out", "o"])
    with pytest.raises(UsageError, match="val_frac"):  # TrainConfig's own validation, as a usage error
        config_from_options(parse(["train", "--policy", "act", "--data", "d", "--out", "o", "--val-frac", "1"]))


def test_profiles():
    for t in ("act", "filic", "base"):
        paper = policy_config("paper", t)
        assert (paper.d_model, paper.dim_feedforward, paper.n_heads) == (512, 3200, 8)
        assert (paper.n_encoder_layers, paper.n_decoder_layers, paper.n_vae_encoder_layers) == (4, 7, 4)
        assert paper.image_hw == (480, 640) and paper.backbone == "resnet18" and paper.chunk_size == 100
        assert paper.kl_weight == 10 and train_defaults("paper", t).epochs == 2000
        cpu = policy_config("cpu", t)
        assert cpu.image_hw == (120, 160) and cpu.d_model == 256 and cpu.chunk_size == 100
    res = policy_config("paper", "residual")
    assert (res.n_layers, res.d_model, res.n_heads, res.backbone) == (2, 256, 8, "resnet18")
    assert train_defaults("paper", "residual").epochs == 200 and train_defaults("paper", "base").finetune_epochs == 200
    with pytest.raises(ValueError, match="cpu"):
        policy_config("gpu", "base")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.slow
def test_cpu_profile_base_learns_synthetic_task(tmp_path):
    """The cpu profile, unchanged, learns poses and wrenches of the synthetic task (a few minutes)."""
    store = write_synthetic_store(tmp_path / "s.zarr", 12, 60, (120, 160), seed=0)
    cfg = make_train_config("cpu", "base", [str(store)], str(tmp_path / "run"), epochs=80, val_frac=0.25,
                            progress=False, threads=1, checkpoint_every=80)
    train(cfg)
    rows = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    first, last = rows[0], rows[-1]
    assert float(last["val_action_l1_prior"]) < float(first["val_action_l1_prior"]) / 2
    assert float(last["val_wrench_l1"]) < float(first["val_wrench_l1"]) / 2


def test_cli_main_trains_and_reports_usage_errors(data, tmp_path, capsys):
    from terdagger.training.cli import main

    sets = [x for k, v in TINY_CHUNK.items() for x in ("--set", f"{k}={v}")]
    argv = ["train", "--policy", "base", "--data", data["chunk"], "--out", str(tmp_path / "cli"), "--epochs", "1",
            "--no-progress", "--threads", "1", *sets]
    assert main(argv) == 0
    assert "last checkpoint" in capsys.readouterr().out and (tmp_path / "cli" / "last.pt").is_file()
    assert main(argv) == 2  # the run exists and --resume is not given: one line, exit 2
    err = capsys.readouterr().err
    assert "--resume" in err and len(err.strip().splitlines()) == 1
    assert main([*argv[:8], "2", "--no-progress", "--threads", "1", "--resume"]) == 0  # architecture from last.pt
    assert load_policy(tmp_path / "cli" / "last.pt").meta["epoch"] == 2


def test_resume_after_a_kill_past_the_checkpoint_keeps_each_epoch_once(data, tmp_path):
    """A run killed after its last checkpoint logged epochs it will redo: the resumed metrics.csv has
    each epoch exactly once (the redone rows), and a cut last line is dropped."""
    out = tmp_path / "run"
    train(tiny_train_config("act", [data["chunk"]], out, epochs=2))
    with (out / "metrics.csv").open() as f:
        lines = f.read().splitlines()
    # as if the killed run had logged epochs 3 and 4 past its checkpoint at 2, the last line cut short
    ghost = [lines[-1].replace("2,", "3,", 1), lines[-1].replace("2,", "4,", 1)[:7]]
    (out / "metrics.csv").write_text("\n".join(lines + ghost) + "\n")
    train(tiny_train_config("act", [data["chunk"]], out, epochs=4, resume=True))
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]


def test_gate_loss_is_the_binary_cross_entropy_of_the_non_transition_rows():
    """Against the cross entropy written out by hand: pre rows want g = 0, human / post rows g = 1, transition
    rows are left out (their labels blend the two)."""
    from terdagger.policies.residual import gate_loss

    logit = torch.tensor([-2.0, 0.3, 1.5, 0.7, -0.4, 3.0], dtype=torch.float64)
    region = torch.tensor([0, 1, 2, 3, 0, 1])
    g = 1.0 / (1.0 + np.exp(-logit.numpy()))
    rows, targets = [0, 2, 3, 4], [0.0, 1.0, 1.0, 0.0]
    by_hand = -np.mean([t * np.log(g[i]) + (1 - t) * np.log(1 - g[i]) for i, t in zip(rows, targets)])
    assert float(gate_loss(logit, region)) == pytest.approx(by_hand, rel=1e-12)
    only_transition = gate_loss(logit[[1, 5]], region[[1, 5]])
    assert float(only_transition) == 0.0 and only_transition.requires_grad is False


def test_the_gated_offset_head_blends_head_and_offset_and_trains_each_part_on_its_own_loss(data, tmp_path):
    """head="gated_offset": dp_xy = (1 - g) Linear_xy + g ((x_t - A_hat)_xy + e_hat), the rest from Linear;
    checked against the raw layers and at the gate's limits. The loss is L1 + w (offset L1 + gate BCE), each
    written out here, and the residual L1 gives no gradient to the gate or the offset layer."""
    from terdagger.policies.residual import GatedOffsetHead, gate_loss

    phases = [[0] * 4 + [1] + [2] * 6 + [3] * 3]
    store = _region_store(tmp_path / "gated.zarr", phases)
    cfg = tiny_train_config("residual", [str(tmp_path / "gated.zarr")], tmp_path / "run", epochs=1, val_frac=0.0)
    pcfg = dataclasses.replace(cfg.policy, head="gated_offset", offset_loss_weight=0.5)
    model = load_policy(train(dataclasses.replace(cfg, policy=pcfg))).model.eval()
    assert isinstance(model.head, GatedOffsetHead)
    ds = ResidualDataset([store], all_episodes([store]), ("front", "wrist"), HW, aux_offset=True, region=True)
    batch = {k: torch.stack([ds[(0, s)][k] for s in range(len(phases[0]))])
             for k in ("images", "ee_pose", "base_action", "residual", "aux_offset", "region")}
    inputs = (batch["images"], batch["ee_pose"], batch["base_action"])
    scale = model.normalizer.residual_scale
    h = model.head
    with torch.no_grad():
        cls = model.encode(*inputs)
        lin, e_hat, g = h.residual(cls), h.error(cls) * scale[:2], torch.sigmoid(h.gate(cls))
        hold = batch["ee_pose"][:, :2] - batch["base_action"][:, :2]
        res, off = model.predict_with_offset(*inputs)
        torch.testing.assert_close(off, hold + e_hat)
        torch.testing.assert_close(res[:, :2], (1 - g) * lin[:, :2] * scale[:2] + g * (hold + e_hat))
        torch.testing.assert_close(res[:, 2:], lin[:, 2:] * scale[2:])
        torch.testing.assert_close(res, model.predict(*inputs))
        for bias, want in ((40.0, hold + e_hat), (-40.0, lin[:, :2] * scale[:2])):  # g = 1: the offset; g = 0: Linear
            h.gate.bias.fill_(bias)
            torch.testing.assert_close(model.predict(*inputs)[:, :2], want)
        h.gate.bias.fill_(0.0)
        out = model.compute_loss(batch)
        l1 = (model.normalizer.normalize_residual(batch["residual"]) - model.read_out(*inputs).residual).abs().mean()
        offset_l1 = ((hold + e_hat - batch["aux_offset"]) / scale[:2]).abs().mean()
        bce = gate_loss(h.gate(cls)[:, 0], batch["region"])
        torch.testing.assert_close(out["residual_l1"], l1)
        torch.testing.assert_close(out["aux_offset_l1"], offset_l1)
        torch.testing.assert_close(out["loss"], l1 + 0.5 * (offset_l1 + bce))
    model.train()
    for name, parts in (("residual_l1", ("residual",)), ("aux_offset_l1", ("error",)), ("gate_bce", ("gate",))):
        model.zero_grad()
        model.compute_loss(batch)[name].backward()
        for layer in ("residual", "error", "gate"):
            grad = getattr(h, layer).weight.grad
            assert (grad is not None and bool(grad.abs().sum() > 0)) == (layer in parts), (name, layer)
    with pytest.raises(KeyError, match="region"):
        model.compute_loss({k: v for k, v in batch.items() if k != "region"})
    with pytest.raises(PolicyConfigError, match="head must be one of"):
        dataclasses.replace(pcfg, head="mlp")
    with pytest.raises(PolicyConfigError, match="offset_loss_weight"):
        dataclasses.replace(pcfg, offset_loss_weight=0.0)


def test_a_version_1_residual_checkpoint_is_migrated_to_its_named_head(tmp_path):
    """The flags of a version 1 residual map onto a named head, and its head weights move under head.*:
    the migrated model predicts what a model built with the new head and the same weights predicts."""
    from terdagger.policies.checkpoint import build_model, read_checkpoint, save_checkpoint
    from terdagger.policies.errors import CheckpointError

    pcfg = dataclasses.replace(tiny_train_config("residual", ["x"], tmp_path / "r", epochs=1).policy, head="gated_offset")
    model = build_model(pcfg)
    path = save_checkpoint(tmp_path / "new.pt", model)
    ckpt = torch.load(path, weights_only=True)
    config = {k: v for k, v in ckpt["config"].items() if k not in ("head", "offset_loss_weight")}
    v1_flags = {"aux_offset_weight": 1.0, "head_hidden": 0, "base_action_noise_m": 0.0, "position_anchor": "base",
                "gated_offset": True, "aux_offset_anchor": "current", "gated_offset_mode": "replace"}
    rename = {"head.residual.": "head.", "head.error.": "aux_head.", "head.gate.": "gate_head."}
    weights = {next((v + k[len(o):] for o, v in rename.items() if k.startswith(o)), k): w for k, w in ckpt["model"].items()}
    torch.save({**ckpt, "schema_version": 1, "config": {**config, **v1_flags}, "model": weights}, tmp_path / "v1.pt")
    migrated = read_checkpoint(tmp_path / "v1.pt")
    assert migrated["config"]["head"] == "gated_offset" and migrated["schema_version"] == 2
    assert set(migrated["model"]) == set(ckpt["model"])
    assert all(torch.equal(migrated["model"][k], ckpt["model"][k]) for k in ckpt["model"])
    torch.save({**ckpt, "schema_version": 1, "config": {**config, **v1_flags, "head_hidden": 8}, "model": weights},
               tmp_path / "v1_mlp.pt")
    with pytest.raises(CheckpointError, match="no named head has"):
        read_checkpoint(tmp_path / "v1_mlp.pt")


def test_batched_image_reads_equal_one_item_at_a_time(data):
    """__getitems__ (what the DataLoader calls per batch) reads each camera once per source for the batch; the
    samples are the per-item ones exactly, over two sources, one of another image size (resized)."""
    srcs = [EpisodeStore.open(data["chunk"]), EpisodeStore.open(data["chunk2"])]
    for ds in (ChunkDataset(srcs, all_episodes(srcs), ("front", "wrist"), HW, chunk_size=6),
               ResidualDataset([EpisodeStore.open(data["residual"])], [(0, 0), (0, 2)], ("front", "wrist"), HW)):
        items = ds.plan("step", np.random.default_rng(1))[:11] + [ds.plan("step", np.random.default_rng(1))[0]]
        for got, item in zip(ds.__getitems__(items), items):
            want = ds[item]
            assert got.keys() == want.keys()
            for k in want:
                assert torch.equal(got[k], want[k]), (item, k)
        assert len({tuple(ds[i]["images"].shape) for i in items}) == 1


def test_prefetch_yields_the_same_batches_and_raises_the_readers_error():
    from terdagger.training.loop import prefetch

    assert list(prefetch(iter(range(7)), depth=2)) == list(range(7))

    def broken():
        yield 1
        raise OSError("store vanished")

    got = []
    with pytest.raises(OSError, match="store vanished"):
        for b in prefetch(broken()):
            got.append(b)
    assert got == [1]
    gen = prefetch(iter(range(1000)), depth=2)  # closing early stops the reader thread
    assert next(gen) == 0
    gen.close()
    import threading

    assert not [t for t in threading.enumerate() if t.name == "batch-prefetch"]


def test_train_or_resume_trains_skips_a_finished_run_and_continues_a_shorter_one(data, tmp_path):
    """``experiments.dagger.train_or_resume``: a fresh folder trains; a finished run is returned untouched; asked
    for more epochs, it continues from the checkpoint with the run's own architecture (not the overrides')."""
    from terdagger.experiments.dagger import train_or_resume

    out = tmp_path / "run"
    kw = dict(epochs=1, overrides=TINY_CHUNK, progress=False)
    last = train_or_resume("cpu", "act", [data["chunk"]], out, **kw)
    before = last.stat().st_mtime_ns
    assert train_or_resume("cpu", "act", [data["chunk"]], out, **kw) == last and last.stat().st_mtime_ns == before
    # the overrides are ignored on a resume (the checkpoint holds the architecture): None would mean cpu sizes
    train_or_resume("cpu", "act", [data["chunk"]], out, epochs=2, overrides=None, progress=False)
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2]


def test_validation_runs_at_the_first_epoch_every_val_every_at_checkpoints_and_at_the_end(data, tmp_path):
    """Validation does not touch the training: the weights equal those of a run that validates every epoch, and
    epochs without a validation leave the metrics row's val columns empty."""
    import dataclasses

    import torch

    base = tiny_train_config("base", [data["chunk"]], tmp_path / "a", epochs=7, checkpoint_every=5)
    every = dataclasses.replace(base, out=str(tmp_path / "b"), val_every=1)
    sparse = dataclasses.replace(base, val_every=3)
    pa, pb = train(sparse), train(every)
    rows = list(csv.DictReader((tmp_path / "a" / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows if r["val_loss"]] == [1, 3, 5, 6, 7]
    assert all(np.isfinite(float(r["train_loss"])) for r in rows)
    wa, wb = (torch.load(p, weights_only=False)["model"] for p in (pa, pb))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_training_with_and_without_the_prefetching_thread_gives_the_same_weights(data, tmp_path, monkeypatch):
    """The prefetching thread runs only when torch's threads leave a core spare; either way the batches and so the
    weights are the same."""
    import dataclasses

    import torch

    from terdagger.training import loop

    base = tiny_train_config("base", [data["chunk"]], tmp_path / "on", epochs=3)
    used = []
    real_prefetch = loop.prefetch

    def counting_prefetch(batches, depth=2):
        used.append(True)
        return real_prefetch(batches, depth)

    monkeypatch.setattr(loop, "prefetch", counting_prefetch)
    monkeypatch.setattr(loop, "_spare_core", lambda: True)
    p_on = train(base)
    assert len(used) == 3  # one prefetching reader per epoch
    monkeypatch.setattr(loop, "_spare_core", lambda: False)
    p_off = train(dataclasses.replace(base, out=str(tmp_path / "off")))
    assert len(used) == 3
    won, woff = (torch.load(p, weights_only=False)["model"] for p in (p_on, p_off))
    assert won.keys() == woff.keys() and all(torch.equal(won[k], woff[k]) for k in won)
