"""Published checkpoints (terdagger.policies.published, `terdagger publish`): the weights' round trip (float32
bit-exact, float16 within its precision), `terdagger eval` on a published folder giving the same trials as on the
checkpoints it came from, and every way a folder can be wrong, each a one-line error."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import get_args

import numpy as np
import pytest
import torch

from terdagger.cli import main
from terdagger.options import PublishDtype
from terdagger.policies import CheckpointError, CheckpointMismatchError, build_policy, load_model, save_checkpoint
from terdagger.policies.normalization import fit_stats
from terdagger.policies.published import DTYPES, MANIFEST, publish, read_manifest, resolve_eval_inputs
from terdagger.training.profiles import policy_config

TINY = {"image_hw": (48, 64), "cnn_channels": (8, 8, 8), "d_model": 32, "n_heads": 2, "dim_feedforward": 32,
        "chunk_size": 10, "n_encoder_layers": 1, "n_decoder_layers": 1, "n_vae_encoder_layers": 1, "latent_dim": 4}
TINY_RES = {"image_hw": (48, 64), "cnn_channels": (8, 8, 8), "d_model": 32, "n_heads": 2, "dim_feedforward": 32,
            "n_layers": 1}
EVAL = ["--task", "usb", "--episodes", "3", "--max-steps", "12", "--seed0", "100000"]  # 2 re-plans of the 10-chunk
TRIAL_KEYS = ("seeds", "success", "terminations", "steps", "residual_clips", "final_depth_mm", "final_lateral_mm",
              "final_offset_mm")


def _jitter(handle, seed: int, std: float = 0.05):
    """Non-zero weights everywhere (the residual's output layers start at zero: its untrained output is 0)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in handle.model.parameters():
            p.add_(std * torch.randn(p.shape, generator=g))
    return handle


def _stats(seed: int, residual: bool) -> dict:
    """Normalisation statistics of made-up data: not the identity, so their round trip shows."""
    rng = np.random.default_rng(seed)
    pose = np.concatenate([rng.normal([0.55, 0.0, 0.3], 0.02, (64, 3)), np.tile([0.0, 1.0, 0.0, 0.0], (64, 1))], 1)
    arrays = {"ee_pose": pose, "action": pose + rng.normal(0, 1e-3, pose.shape), "ee_wrench": rng.normal(0, 2, (64, 6))}
    if residual:
        arrays["residual"] = rng.normal(0, 1e-3, (64, 6))
    return fit_stats(arrays)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    """A tiny base and two residuals (an ensemble), as torch checkpoints."""
    root = tmp_path_factory.mktemp("ckpts")
    torch.manual_seed(0)
    base = build_policy(dataclasses.replace(policy_config("cpu", "base"), **TINY))
    base.model.normalizer.load_stats(_stats(0, residual=False))
    paths = {"base": save_checkpoint(root / "base.pt", base.model, meta={"epoch": 3})}
    for i in range(2):
        res = _jitter(build_policy(dataclasses.replace(policy_config("cpu", "residual"), **TINY_RES)), seed=1 + i)
        res.model.normalizer.load_stats(_stats(1 + i, residual=True))
        paths[f"res{i}"] = save_checkpoint(root / f"res{i}.pt", res.model)
    return paths


def _same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].dtype == sb[k].dtype and torch.equal(sa[k], sb[k]), k


def _eval(tmp_path: Path, name: str, *argv) -> dict:
    out = tmp_path / f"{name}.json"
    assert main(["eval", *EVAL, "--out", str(out), *map(str, argv)]) == 0
    return json.loads(out.read_text())


def _fails(capsys, argv, needle: str) -> str:
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and needle in err, err
    return err


def test_dtype_choices_are_the_modules_own():
    assert get_args(PublishDtype) == DTYPES


def test_float32_round_trip_is_bit_exact(ckpts, tmp_path):
    pub = publish(tmp_path / "pub", ckpts["base"], (ckpts["res0"],), seam_blend_steps=2)
    names = sorted(p.name for p in (tmp_path / "pub").iterdir())
    assert names == ["base.safetensors", MANIFEST, "residual.safetensors"]  # no temporary file left
    doc = json.loads(pub.manifest.read_text())
    assert doc["schema"] == "terdagger.published" and doc["schema_version"] == 1 and doc["dtype"] == "float32"
    assert doc["eval_options"] == {"seam_blend_steps": 2} and doc["base"]["policy_type"] == "base"
    assert [e["file"] for e in doc["residuals"]] == ["residual.safetensors"]
    for src, file in ((ckpts["base"], pub.base), (ckpts["res0"], pub.residuals[0])):
        original, _ = load_model(src)
        back, ckpt = load_model(file)
        assert back.config == original.config
        _same_state(back, original)
        assert back.normalizer.stats() == original.normalizer.stats() == ckpt["normalizer"]
        assert "train_state" not in ckpt and ckpt["published"]["dtype"] == "float32"
    assert load_model(pub.base)[1]["meta"] == {"epoch": 3}


def test_float16_within_its_precision(ckpts, tmp_path):
    pub32 = publish(tmp_path / "f32", ckpts["base"], (ckpts["res0"],))
    pub16 = publish(tmp_path / "f16", ckpts["base"], (ckpts["res0"],), dtype="float16")
    assert pub16.dtype == "float16"
    assert pub16.base.stat().st_size < 0.6 * pub32.base.stat().st_size
    for src, file in ((ckpts["base"], pub16.base), (ckpts["res0"], pub16.residuals[0])):
        original, _ = load_model(src)
        back, _ = load_model(file)
        assert back.normalizer.stats() == original.normalizer.stats()  # the statistics stay float32
        for (k, a), b in zip(original.state_dict().items(), back.state_dict().values()):
            assert b.dtype == a.dtype, k  # cast back to float32 on loading
            if a.is_floating_point():
                torch.testing.assert_close(b, a, rtol=2**-10, atol=1e-7, msg=k)  # float16: 11 significant bits


def test_eval_of_a_published_folder_repeats_the_checkpoints_trials(ckpts, tmp_path, capsys):
    """Base + a 2-residual ensemble + a seam blend: the same trials from the checkpoints, from the folder (and its
    manifest), and from its files named one by one."""
    ref = _eval(tmp_path, "ckpt", "--policy", ckpts["base"], "--residual", ckpts["res0"], ckpts["res1"],
                "--seam-blend-steps", "2")
    assert len(ref["residual"]) == 2
    assert main(["publish", "--policy", str(ckpts["base"]), "--residual", str(ckpts["res0"]), str(ckpts["res1"]),
                 "--out", str(tmp_path / "pub"), "--seam-blend-steps", "2"]) == 0
    assert "evaluate with: terdagger eval" in capsys.readouterr().out
    folder = _eval(tmp_path, "folder", "--policy", tmp_path / "pub")
    files = _eval(tmp_path, "files", "--policy", tmp_path / "pub" / "base.safetensors", "--residual",
                  tmp_path / "pub" / "residual_0.safetensors", tmp_path / "pub" / "residual_1.safetensors",
                  "--seam-blend-steps", "2")
    alone = _eval(tmp_path, "alone", "--policy", ckpts["base"], "--seam-blend-steps", "2")
    assert alone["final_offset_mm"] != ref["final_offset_mm"]  # the residuals move the plug: their weights count
    for got in (folder, files):
        assert {k: got[k] for k in TRIAL_KEYS} == {k: ref[k] for k in TRIAL_KEYS}
        assert got["seam_blend_steps"] == 2
    assert folder["published"] == str(tmp_path / "pub" / MANIFEST) and "published" not in files
    inputs = resolve_eval_inputs(tmp_path / "pub" / MANIFEST)
    assert inputs.residual == (tmp_path / "pub" / "residual_0.safetensors", tmp_path / "pub" / "residual_1.safetensors")


def test_manifest_names_the_residuals_and_eval_options(ckpts, tmp_path, capsys):
    publish(tmp_path / "pub", ckpts["base"], (ckpts["res0"],), seam_blend_steps=2)
    base = ["eval", "--task", "usb", "--policy", tmp_path / "pub"]
    _fails(capsys, [*base, "--residual", ckpts["res1"]], "--residual cannot be combined with the published folder")
    _fails(capsys, ["eval", "--task", "usb", "--policy", tmp_path / "pub" / MANIFEST, "--residual", ckpts["res1"]],
           "--residual cannot be combined")
    _fails(capsys, [*base, "--seam-blend-steps", "0"], "differs from the 2 that")
    assert resolve_eval_inputs(tmp_path / "pub", seam_blend_steps=2).seam_blend_steps == 2  # the same value is fine


def test_a_tampered_file_fails_its_sha256(ckpts, tmp_path, capsys):
    pub = publish(tmp_path / "pub", ckpts["base"], (ckpts["res0"],))
    data = bytearray(pub.base.read_bytes())
    data[-5] ^= 0x01  # one bit of one weight: still a valid safetensors file
    pub.base.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256 mismatch"):
        read_manifest(pub.manifest)
    with pytest.raises(CheckpointError, match="sha256 mismatch"):
        load_model(pub.base)  # the file alone: the manifest beside it is checked too
    _fails(capsys, ["eval", "--task", "usb", "--policy", tmp_path / "pub"], "sha256 mismatch")
    copy = tmp_path / "alone.safetensors"
    shutil.copy(pub.base, copy)  # away from its manifest nothing records its hash: it loads
    load_model(copy)


def test_a_truncated_file_is_refused(ckpts, tmp_path, capsys):
    pub = publish(tmp_path / "pub", ckpts["base"], (ckpts["res0"],))
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(pub.residuals[0].read_bytes()[:-1000])
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_model(cut)
    _fails(capsys, ["eval", "--task", "usb", "--policy", pub.base, "--residual", cut], "not a readable safetensors")
    pub.residuals[0].write_bytes(pub.residuals[0].read_bytes()[:100])  # in the folder: the manifest sees it first
    _fails(capsys, ["eval", "--task", "usb", "--policy", tmp_path / "pub"], "sha256 mismatch")
    (tmp_path / "pub" / MANIFEST).write_text('{"schema": "terdagger.published", "sche')
    _fails(capsys, ["eval", "--task", "usb", "--policy", tmp_path / "pub"], "not a readable manifest")


def test_a_wrong_policy_type_is_refused(ckpts, tmp_path, capsys):
    pub = publish(tmp_path / "pub", ckpts["base"], (ckpts["res0"],))
    with pytest.raises(CheckpointMismatchError, match="holds a 'base' policy, expected 'residual'"):
        load_model(pub.base, expect_type="residual")
    _fails(capsys, ["eval", "--task", "usb", "--policy", pub.base, "--residual", pub.base], "expected 'residual'")
    _fails(capsys, ["eval", "--task", "usb", "--policy", pub.residuals[0]], "the base must be a chunk policy")
    _fails(capsys, ["publish", "--policy", ckpts["res0"], "--out", tmp_path / "p2"], "the base must be a chunk policy")
    with pytest.raises(CheckpointMismatchError, match="expected 'residual'"):
        publish(tmp_path / "p3", ckpts["base"], (ckpts["base"],))


def _rewrite_metadata(src: Path, dst: Path, **changes: str) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as f:
        meta = {**f.metadata(), **changes}
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118  (safe_open is no mapping)
    save_file(tensors, str(dst), metadata=meta)


def test_a_config_from_another_version_is_refused(ckpts, tmp_path):
    pub = publish(tmp_path / "pub", ckpts["base"], (ckpts["res0"],))
    odd = tmp_path / "odd.safetensors"
    _rewrite_metadata(pub.base, odd, config_schema_version="3")
    with pytest.raises(CheckpointError, match="schema version 3; this terdagger reads version 2"):
        load_model(odd)
    from safetensors import safe_open

    with safe_open(str(pub.residuals[0]), framework="pt") as f:
        config = json.loads(f.metadata()["config"])
    _rewrite_metadata(pub.residuals[0], odd, config=json.dumps({**config, "wobble_gain": 1.0}))
    with pytest.raises(CheckpointError, match="config is not valid here.*wobble_gain"):
        load_model(odd)
    _rewrite_metadata(pub.base, odd, schema_version="2")
    with pytest.raises(CheckpointError, match="published format version '2'"):
        load_model(odd)
    _rewrite_metadata(pub.base, odd, schema="someone.else")
    with pytest.raises(CheckpointError, match="not a terdagger published policy"):
        load_model(odd)


def test_publish_command_overwrites_only_when_asked(ckpts, tmp_path, capsys):
    out = tmp_path / "pub"
    argv = ["publish", "--policy", ckpts["base"], "--out", out]
    assert main([*map(str, argv), "--residual", str(ckpts["res0"]), str(ckpts["res1"])]) == 0
    _fails(capsys, argv, "already holds a published folder")
    _fails(capsys, [*argv, "--overwrite", "--seam-blend-steps", "9"], "seam_blend_steps must be an int in [0, 5]")
    assert len(read_manifest(out).residuals) == 2  # refused before anything was written: the old folder stands
    assert main([*map(str, argv), "--overwrite", "--dtype", "float16", "--residual", str(ckpts["res0"])]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["base.safetensors", MANIFEST, "residual.safetensors"]
    assert read_manifest(out).dtype == "float16"
    _fails(capsys, ["publish", "--policy", ckpts["base"], "--out", ckpts["base"]], "is a file, not a folder")
