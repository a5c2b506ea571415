"""`terdagger robot ...` end to end: a dry run of `robot dagger` on franky-sim (started in this process by the
example cell config on a random loopback address), fake cameras, the force detector alarming at its first step
(threshold -1: franky-sim has no socket and its O_F_ext_hat_K is always zero, so nothing real can alarm), and a
scripted person who pushes the compliant arm's hand through ``xfrc_applied``. The store it writes trains a
residual with `terdagger train`. Then the bad inputs, each one line on stderr and exit 2 with the arm held or
stopped: an unreachable robot, a missing camera, a workspace without the socket, a NaN policy output, no e-stop."""

from __future__ import annotations

import dataclasses
import random
import re
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from terdagger.cli import main
from terdagger.data import EpisodeStore, Source
from terdagger.experts import PHASE_INSERT, PHASE_REPOSITION
from terdagger.policies import build_policy, save_checkpoint
from terdagger.policies.normalization import fit_stats
from terdagger.training.profiles import policy_config

pytestmark = pytest.mark.timeout(300)

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "cells" / "franky_sim.toml"
TINY = {"image_hw": (48, 64), "cnn_channels": (8, 8, 8), "d_model": 32, "n_heads": 2, "dim_feedforward": 32,
        "chunk_size": 10, "n_encoder_layers": 1, "n_decoder_layers": 1, "n_vae_encoder_layers": 1, "latent_dim": 4}
TINY_SET = ["--set", "image_hw=48,64", "--set", "cnn_channels=8,8,8", "--set", "d_model=32", "--set", "n_heads=2",
            "--set", "dim_feedforward=32"]
START = np.array([0.554, 0.0, 0.53, 0.0, 1.0, 0.0, 0.0])  # the config's start pose
_rng = random.Random()


def free_loopback() -> str:
    for _ in range(50):
        host = f"127.{_rng.randint(100, 254)}.{_rng.randint(0, 255)}.{_rng.randint(1, 254)}"
        with socket.socket() as s:
            try:
                s.bind((host, 1337))
                return host
            except OSError:
                continue
    raise RuntimeError("no free loopback address")


def cell_config(tmp_path: Path, name: str = "cell.toml", **replace: str) -> Path:
    """The example config on a fresh loopback address, with ``key = value`` lines replaced (``key`` a regex). Unless
    replaced, a frame may be 2 s old and franky-sim has 30 s to answer: on a loaded 2-core machine a step of
    franky-sim takes up to 0.5 s of wall time, and with the example's 0.2 s / 3 s one dry run ended in a user error
    (exit 2) while the machine ran other jobs."""
    replace = {"max_frame_age_s": "max_frame_age_s = 2.0", "connect_timeout_s": "connect_timeout_s = 30.0", **replace}
    text = CONFIG.read_text().replace('ip = "127.0.0.1"', f'ip = "{free_loopback()}"')
    for key, line in replace.items():
        text, n = re.subn(rf"(?m)^{key}\b.*$", line, text, count=1)
        assert n == 1, key
    path = tmp_path / name
    path.write_text(text)
    return path


def tiny_base(tmp_path: Path, nan: bool = False, start: np.ndarray = START, name: str = "base.pt") -> Path:
    """An untrained tiny base policy whose normaliser is fitted around ``start`` (default the cell's start pose), so
    that its outputs stay within millimetres of it (a bad, not a dangerous, policy); ``nan``: its output layer makes
    NaN."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(policy_config("cpu", "base"), **TINY)
    pol = build_policy(cfg)
    rng = np.random.default_rng(0)
    poses = np.tile(start, (50, 1))
    poses[:, :3] += rng.normal(0.0, 5e-4, (50, 3))
    pol.model.normalizer.load_stats(fit_stats({"ee_pose": poses, "action": poses, "ee_wrench": rng.normal(0, 0.1, (50, 6))}))
    if nan:
        with torch.no_grad():
            for p in pol.model.parameters():
                p.fill_(float("nan"))
    return save_checkpoint(tmp_path / ("nan.pt" if nan else name), pol.model)


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(rc: int, err: str, says: str) -> str:
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, (rc, err)
    assert lines[0].startswith("terdagger robot: error: ") and says in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    """`terdagger robot dagger` on the example config: one correction (the slow part, ~10 s of franky-sim)."""
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("dry")
    cfg, ckpt, out = cell_config(tmp), tiny_base(tmp), tmp / "cell"
    rc = main([str(a) for a in ("robot", "dagger", "--cell", cfg, "--policy", ckpt, "--out", out, "--corrections",
                                "1", "--threshold", "-1", "--estop-in-hand")])  # fmt: skip
    assert rc == 0
    return {"ckpt": ckpt, "out": out, "tmp": tmp}


def test_dry_run_robot_dagger_records_a_correction_and_trains_a_residual(dry_run, capsys):
    out = dry_run["out"]
    corr = EpisodeStore.open(out / "corrections.zarr")
    assert len(corr) == 1
    ep, meta = corr.get_episode(0), corr.episode_meta(0)
    n_b = meta["n_rollout"]
    assert meta["alarm_step"] == 1 and n_b == 2  # threshold -1: the first step with a prediction alarms
    assert not ep["intervention"][:n_b].any() and ep["intervention"][n_b:].all()
    assert (ep["source"][n_b:] == Source.CORRECTION).all() and (ep["source"][:n_b] == Source.POLICY).all()
    human = ep["ee_pose"][n_b:]
    # the scripted person pushed the floating arm 3 cm down: the recorded poses follow the push
    assert human[0, 2] - human[-1, 2] > 0.02, human[[0, -1], 2]
    phases = ep["phase"][n_b:]
    assert phases[0] == PHASE_REPOSITION and (phases == PHASE_INSERT).any()
    first_insert = int(np.flatnonzero(phases == PHASE_INSERT)[0])
    assert (phases[first_insert:] == PHASE_INSERT).all() and meta["demo_start"] == first_insert
    assert human[first_insert, 2] <= 0.43 + 0.08 + 1e-9 < human[first_insert - 1, 2]  # from the approach height
    # kinesthetic: each action is where the person took the TCP next
    np.testing.assert_allclose(ep["action"][n_b:-1], ep["ee_pose"][n_b + 1 :], atol=1e-9)
    assert ep["front"].shape[1:] == (48, 64, 3) and ep["front"].std() > 10  # fake camera frames, not blank
    (line,) = [__import__("json").loads(x) for x in (out / "corrections.rollouts.jsonl").read_text().splitlines()]
    ages = line["frame_age_ms"]  # every step's frame ages: the rollout's, the hold, the correction, the hand-back
    assert sorted(ages) == ["front", "wrist"] and len(ages["front"]) == len(ages["wrist"]) > len(ep["ee_pose"])
    assert all(0 <= a <= 2000 for a in ages["front"])
    summary = __import__("json").loads((out / "robot_dagger.json").read_text())
    assert summary["interventions"]["successful_corrections"] == 1
    assert all(0 <= a["median_s"] <= 0.2 for a in summary["frame_age_s"].values())
    res_store = out / "residual_n20_pre-transition-human-post.zarr"
    assert len(EpisodeStore.open(res_store)) == 1
    rc, _, err = run_cli(capsys, "train", "--policy", "residual", "--data", res_store, "--out",
                         dry_run["tmp"] / "res", "--epochs", "1", "--val-frac", "0", "--no-progress", "--threads",
                         "1", *TINY_SET)  # fmt: skip
    assert rc == 0, err[-3000:]
    assert (dry_run["tmp"] / "res" / "last.pt").exists()


def test_collect_corrections_writes_the_same_store_on_both_environments(dry_run, tmp_path):
    """The same ``collect_corrections`` with the simulator and its simulated human: the two stores have the same
    keys, dtypes and episode meta keys. (The simulator's policy is fitted around the simulator's start pose: the
    cell's lies 5 cm above the simulated cell's workspace box, where the robot refuses targets.)"""
    from terdagger.experiments.dagger import CollectConfig, collect_corrections
    from terdagger.sim import InsertionEnv

    sim_start = np.array([0.5, 0.0, 0.33, 0.0, 1.0, 0.0, 0.0])  # usb: 30 cm above the socket's top
    ckpt = tiny_base(tmp_path, start=sim_start, name="sim_base.pt")
    env = InsertionEnv("usb", image_hw=(48, 64))
    try:
        sim_store = collect_corrections(
            CollectConfig("usb", str(ckpt), str(tmp_path / "sim.zarr"), 1, "force", -1.0), env=env
        )
    finally:
        env.close()
    cell_store = EpisodeStore.open(dry_run["out"] / "corrections.zarr")
    a, b = sim_store.get_episode(0), cell_store.get_episode(0)
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape[1:] == b[k].shape[1:], k
    assert sorted(sim_store.episode_meta(0)) == sorted(cell_store.episode_meta(0))
    assert sim_store.meta["kind"] == cell_store.meta["kind"] == "corrections"


def test_robot_check_reads_without_moving(tmp_path, capsys):
    cfg = cell_config(tmp_path)
    rc, stdout, err = run_cli(capsys, "robot", "check", "--cell", cfg, "--seconds", "0.5")
    assert rc == 0, err
    import json

    report = json.loads(stdout)
    assert report["state_reads"] >= 5 and report["wrench_bias"] == [0.0] * 6  # franky-sim: O_F_ext_hat_K = 0
    np.testing.assert_allclose(report["pose"][:3], [0.5544, 0.0, 0.5214], atol=2e-3)  # where franky-sim starts
    for cam in ("front", "wrist"):
        ages = report["frame_age_s"][cam]
        assert ages["frames"] == report["state_reads"] and 0 <= ages["median_s"] <= 0.2


def test_unreachable_robot_is_one_line_within_the_timeout(tmp_path, capsys):
    cfg = cell_config(tmp_path, **{"simulator": 'simulator = ""', "marks": 'marks = "keyboard"', "connect_timeout_s": "connect_timeout_s = 1.0"})
    t0 = time.monotonic()
    rc, _, err = run_cli(capsys, "robot", "eval", "--cell", cfg, "--policy", tiny_base(tmp_path), "--episodes",
                         "1", "--estop-in-hand")
    assert time.monotonic() - t0 < 10.0  # (the policy load included)
    one_line_error(rc, err, "cannot connect to the Franka robot")


def test_missing_camera_is_one_line_and_the_arm_never_moves(tmp_path, capsys):
    cfg = cell_config(tmp_path)
    text = cfg.read_text()
    wrist = '[cameras.wrist]\nbackend = "fake"'
    assert wrist in text
    cfg.write_text(text.replace(wrist, '[cameras.wrist]\nbackend = "opencv"\ndevice = "/dev/video97"'))
    rc, _, err = run_cli(capsys, "robot", "dagger", "--cell", cfg, "--policy", tiny_base(tmp_path), "--out",
                         tmp_path / "o", "--threshold", "-1", "--estop-in-hand")  # fmt: skip
    line = one_line_error(rc, err, "/dev/video97 does not exist")
    assert "robot was not moved" in line
    assert not (tmp_path / "o" / "corrections.zarr").exists()


def test_workspace_without_the_socket_is_refused_before_connecting(tmp_path, capsys):
    cfg = cell_config(tmp_path, hi_m="hi_m = [0.70, 0.15, 0.42]")  # below the socket's top (z 0.43)
    rc, _, err = run_cli(capsys, "robot", "check", "--cell", cfg)
    one_line_error(rc, err, "does not contain the socket's nominal position")


def test_no_estop_confirmation_moves_nothing(tmp_path, capsys):
    cfg = cell_config(tmp_path)
    rc, _, err = run_cli(capsys, "robot", "eval", "--cell", cfg, "--policy", tiny_base(tmp_path))
    one_line_error(rc, err, "user stop is in hand")


def test_nan_policy_output_stops_the_arm_and_is_one_line(tmp_path, capsys):
    cfg = cell_config(tmp_path)
    rc, _, err = run_cli(capsys, "robot", "eval", "--cell", cfg, "--policy", tiny_base(tmp_path, nan=True),
                         "--episodes", "3", "--estop-in-hand")
    line = one_line_error(rc, err, "policy output is not finite")
    assert "episode 0" in line and "robot stopped" in line  # the first episode halts the cell


def test_a_connection_lost_mid_session_is_one_line_and_keeps_the_store(tmp_path, capsys, monkeypatch):
    """`robot dagger` for 2 corrections; franky-sim shuts down when the person is asked to reset for the second
    rollout. One line, exit 2; the first correction stays in its store, and the command run again resumes from it
    (here: asked for 1 correction, it only builds the residual store)."""
    from terdagger.robots.cell import ScriptedHand

    torch.set_num_threads(1)
    prompt = ScriptedHand.prompt

    def prompt_then_lose(self, kind, text):
        prompt(self, kind, text)
        if kind == "reset" and sum(k == "reset" for k, _ in self.prompts) == 2:
            self.sim.server.cleanup()  # the robot's end of the connection goes away

    monkeypatch.setattr(ScriptedHand, "prompt", prompt_then_lose)
    ckpt, out = tiny_base(tmp_path), tmp_path / "cell"
    args = ("robot", "dagger", "--policy", ckpt, "--out", out, "--threshold", "-1", "--estop-in-hand")
    rc, _, err = run_cli(capsys, *args, "--cell", cell_config(tmp_path), "--corrections", "2")
    line = one_line_error(rc, err, "lost")
    assert "connection to the robot" in line and "run the command again to resume" in line
    corr = EpisodeStore.open(out / "corrections.zarr")  # verified: intact
    assert len(corr) == 1 and corr.episode_meta(0)["alarm_step"] == 1
    monkeypatch.setattr(ScriptedHand, "prompt", prompt)
    rc, stdout, err = run_cli(capsys, *args, "--cell", cell_config(tmp_path, "cell2.toml"), "--corrections", "1")
    assert rc == 0, err
    assert len(EpisodeStore.open(out / "residual_n20_pre-transition-human-post.zarr")) == 1


def test_robot_detect_eval_calibrates_on_the_persons_marks(tmp_path, capsys, monkeypatch):
    """`terdagger robot detect-eval`: detect-eval's flow on the dry-run cell. The scripted person marks the first
    rollout a success at its 6th step and the second a failure at its 12th; the failure, which never touched
    anything (franky-sim's wrench is zero), is labelled as a timeout without contact is, so `stall` is calibrated
    on it and `force_stalled` (which needs a jam) is not; thresholds.json is written beside the policy."""
    import json

    from terdagger.robots.cell import ScriptedHand
    from terdagger.teleop import FAILURE, SUCCESS

    torch.set_num_threads(1)
    prompt = ScriptedHand.prompt

    def prompt_and_mark(self, kind, text):
        prompt(self, kind, text)
        if kind == "reset":  # READY on the 4th poll, the tare polls 5 times, then one poll per step
            first = sum(k == "reset" for k, _ in self.prompts) == 1
            with self._lock:
                self._events.append((14, SUCCESS) if first else (20, FAILURE))

    monkeypatch.setattr(ScriptedHand, "prompt", prompt_and_mark)
    ckpt, out = tiny_base(tmp_path), tmp_path / "det"
    rc, stdout, err = run_cli(capsys, "robot", "detect-eval", "--cell", cell_config(tmp_path), "--policy", ckpt,
                              "--episodes", "2", "--out", out, "--max-steps", "20", "--estop-in-hand")  # fmt: skip
    assert rc == 0, err
    assert "2 episodes, 1 failures; thresholds saved beside the policy" in stdout
    data = json.loads((out / "detection_usb.json").read_text())
    eps = data["episodes"]
    assert [(e["termination"], e["outcome"], e["steps"]) for e in eps] == [
        ("success", "success", 6), ("failure", "timeout_no_contact", 12)]  # fmt: skip
    assert all(len(e["frame_age_ms"]["front"]) == e["steps"] + 1 for e in eps)  # every step's frame ages
    saved = json.loads((ckpt.parent / "thresholds.json").read_text())["usb"]
    assert set(saved) == {"kl", "recon", "position", "force", "stall"}
    assert 0 < saved["stall"] < max(eps[1]["traces"]["stall"])
    assert data["summary"]["by_outcome"]["force_stalled"]["note"] == "no jam episode to calibrate on"
    assert (out / "detection_usb.md").exists() and (out / "detection_usb.png").exists()


def test_robot_collect_writes_a_store_train_accepts_with_the_keys_of_a_collect_store(tmp_path, capsys):
    """`terdagger robot collect` on the dry-run cell (a kinesthetic demonstration: the scripted person pushes the
    compliant arm 3 cm down, the arm retraces and replays it): the store has the keys, dtypes and frame shapes of a
    `terdagger collect` store, and `terdagger train --policy base` trains on it."""
    torch.set_num_threads(1)
    cell_store, sim_store = tmp_path / "cell.zarr", tmp_path / "sim.zarr"
    rc, stdout, err = run_cli(capsys, "robot", "collect", "--cell", cell_config(tmp_path), "--out", cell_store,
                              "--episodes", "1", "--image-size", "48x64", "--estop-in-hand")  # fmt: skip
    assert rc == 0, err
    assert f"{cell_store}: 1 demonstrations" in stdout
    rc, _, err = run_cli(capsys, "collect", "--task", "usb", "--episodes", "1", "--out", sim_store,
                         "--image-size", "48x64")  # fmt: skip
    assert rc == 0, err
    cell, sim = EpisodeStore.open(cell_store), EpisodeStore.open(sim_store)
    a, b = cell.get_episode(0), sim.get_episode(0)
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape[1:] == b[k].shape[1:], k
    assert cell.meta["kind"] == sim.meta["kind"] == "base" and cell.meta["task"] == sim.meta["task"] == "usb"
    assert cell.image_codec == sim.image_codec  # JPEG 90, as `terdagger collect`
    assert not a["intervention"].any() and a["ee_pose"][0, 2] - a["ee_pose"][-1, 2] > 0.02  # the replayed 3 cm
    rc, _, err = run_cli(capsys, "train", "--policy", "base", "--data", cell_store, "--out", tmp_path / "base",
                         "--epochs", "1", "--val-frac", "0", "--no-progress", "--threads", "1", *TINY_SET, "--set",
                         "chunk_size=10")  # fmt: skip
    assert rc == 0, err[-3000:]
    assert (tmp_path / "base" / "last.pt").exists()


class _SpaceMouseHand:
    """A person at a SpaceMouse (fake reports, as pyspacemouse 1.x gives them: axes in [-1, 1], buttons) and a
    keyboard (scripted: Enter at the reset prompt), answering the correction's prompts: left button (MARK) to take
    over, the puck pushed down (-z) for ``down_reads`` reads, left button again to end, right button (SUCCESS)."""

    def __init__(self, down_reads: int = 35) -> None:
        from collections import deque

        from terdagger.teleop import READY, ScriptedPerson, SpaceMousePerson

        self.down_reads, self.script, self.state = down_reads, deque(), self._report()
        self.reads = []
        keys = ScriptedPerson({"reset": [[(2, READY)]]})
        self.person = SpaceMousePerson(reader=self, keys=keys, out=open(__import__("os").devnull, "w"))
        prompt = self.person.prompt

        def on_prompt(kind, text):
            prompt(kind, text)
            left, right = self._report(buttons=[1, 0]), self._report(buttons=[0, 1])
            if kind == "takeover":
                self.script.extend([self._report(), left, self._report()])
            elif kind == "guide":
                self.script.extend([self._report(z=-1.0)] * self.down_reads + [left, self._report()])
            elif kind == "outcome":
                self.script.extend([self._report(), right, self._report()])

        self.person.prompt = on_prompt

    @staticmethod
    def _report(z: float = 0.0, buttons=(0, 0)):
        from types import SimpleNamespace

        return SimpleNamespace(x=0.0, y=0.0, z=z, roll=0.0, pitch=0.0, yaw=0.0, buttons=list(buttons))

    def read(self):
        if self.script:
            self.state = self.script.popleft()
        self.reads.append(self.state.z)
        return self.state


def test_a_teleoperated_correction_on_the_cell_from_a_spacemouse(tmp_path, capsys, monkeypatch):
    """`robot dagger --input teleop` with a SpaceMouse's fake event stream: the stiff arm follows the target the
    puck moves (5 cm/s, at most 1 cm ahead of the TCP), the rows record the commanded targets, the person's
    measured poses and the phases, and the residual store is built from them."""
    hand = _SpaceMouseHand()
    monkeypatch.setattr("terdagger.cell.commands.make_person", lambda cfg, sim=None: hand.person)
    torch.set_num_threads(1)
    out = tmp_path / "cell"
    rc, _, err = run_cli(capsys, "robot", "dagger", "--cell", cell_config(tmp_path), "--policy", tiny_base(tmp_path),
                         "--out", out, "--corrections", "1", "--threshold", "-1", "--input", "teleop",
                         "--estop-in-hand")  # fmt: skip
    assert rc == 0, err
    kinds = [k for k, _ in hand.person.prompts]
    assert kinds == ["reset", "takeover", "guide", "outcome"]
    corr = EpisodeStore.open(out / "corrections.zarr")
    ep, meta = corr.get_episode(0), corr.episode_meta(0)
    n_b = meta["n_rollout"]
    assert ep["intervention"][n_b:].all() and (ep["source"][n_b:] == Source.CORRECTION).all()
    targets, poses = ep["action"][n_b:], ep["ee_pose"][n_b:]
    dz = np.diff(targets[:, 2])
    assert (dz <= 1e-9).all() and dz.min() >= -0.05 * 0.02 - 1e-9  # down, at most 5 cm/s x 20 ms a step
    assert targets[0, 2] - targets[-1, 2] > 0.025  # the puck pushed 35 steps: about 3.5 cm, less the lead bound
    assert np.linalg.norm(targets[:, :3] - poses[:, :3], axis=1).max() <= 0.01 + 1e-9  # never 1 cm ahead
    assert poses[0, 2] - poses[-1, 2] > 0.02  # the stiff arm followed
    np.testing.assert_allclose(targets[:, [0, 1]], np.tile(targets[0, [0, 1]], (len(targets), 1)), atol=1e-9)
    phases = ep["phase"][n_b:]
    assert phases[0] == PHASE_REPOSITION and phases[-1] == PHASE_INSERT
    assert len(EpisodeStore.open(out / "residual_n20_pre-transition-human-post.zarr")) == 1
