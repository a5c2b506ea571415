"""The cell environment and its config: the checks a config file gets, a camera that stalls mid-episode (the
robot stops), a teach-mode demonstration on franky-sim (a scripted person pushes the compliant arm, the arm
retraces and replays it under impedance control), and an episode that ends in a robot fault followed by one that
runs (the person confirms the recovery)."""

import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from terdagger.cameras import CameraRig, FakeCamera
from terdagger.cell import PRIVILEGED_INFO_KEYS, CellEnv, CellError, load_cell_config
from terdagger.errors import UsageError
from terdagger.robots import RobotState
from terdagger.teleop import ScriptedPerson

pytestmark = pytest.mark.timeout(300)

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "cells" / "franky_sim.toml"


@pytest.mark.parametrize("edit,says", [
    (("[robot]", "[robot]\nspeed = 1"), "[robot] has unknown key(s) ['speed']"),
    (("nominal_pose = [0.554, 0.0, 0.43, 1.0", "nominal_pose = [0.554, 0.0, 0.43, 2.0"), "unit quaternion"),
    (("lo_m = [0.40, -0.15, 0.40]", "lo_m = [0.60, -0.15, 0.40]"), "does not contain the socket's nominal"),
    (("backend = \"fake\"", "backend = \"gopro\""), "backend must be one of realsense, opencv, fake"),
    (("task = \"usb\"", "task = \"hdmi\""), "valid tasks"),
    (("[robot]", "[robots]"), "unknown key(s) or table(s) ['robots']"),
])  # fmt: skip
def test_config_errors_are_one_line_naming_the_file(tmp_path, edit, says):
    text = CONFIG.read_text()
    assert edit[0] in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(UsageError) as info:
        load_cell_config(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and says in msg and "\n" not in msg, msg


class _HeldRobot:
    """A robot that stays where it is (the env's bookkeeping only; the physics is franky-sim's, tested below)."""

    fault = None

    def __init__(self, pose):
        self.pose, self.stops, self.targets = np.asarray(pose, float), 0, []

    def read_state(self):
        z = np.zeros(7)
        return RobotState(time.monotonic(), z, z, z, z, self.pose.copy(), np.zeros(6), np.zeros(6))

    def set_target(self, pose):
        self.targets.append(np.asarray(pose))
        return type("R", (), {"clipped": False})()

    def set_gains(self, gains):
        pass

    def run(self, duration_s):
        time.sleep(duration_s)

    def stop(self):
        self.stops += 1


def test_a_camera_stalling_mid_episode_stops_the_robot_with_one_line():
    from terdagger.sim import InsertionEnv

    sim = InsertionEnv("usb", cameras=(), image_hw=(24, 32))
    _, sim_info = sim.reset(seed=0)
    cfg = load_cell_config(CONFIG)
    robot = _HeldRobot(cfg.start_pose())
    cam = FakeCamera("front", (24, 32), fps=100.0)
    rig = CameraRig([cam], max_age_s=0.5)
    person = ScriptedPerson({"reset": [[(0, "ready")]]})
    env = CellEnv(cfg, robot, rig, person, (24, 32))
    try:
        obs, info = env.reset(seed=0)
        assert set(obs) == {"front", "ee_pose", "ee_wrench", "joint_pos", "joint_vel", "joint_torque"}
        assert set(sim_info) - set(PRIVILEGED_INFO_KEYS) <= set(info)  # the contract's info keys
        env.step(cfg.start_pose())
        assert robot.stops == 0
        cam.stall()
        with pytest.raises(CellError, match="fake camera 'front' stalled.*the robot stopped"):
            for _ in range(100):
                env.step(cfg.start_pose())
        assert robot.stops == 1
    finally:
        env.close()


def test_teach_mode_demonstration_then_replay_on_franky_sim(tmp_path):
    from terdagger.cell.commands import session
    from terdagger.experts import PHASE_APPROACH, PHASE_INSERT
    from terdagger.teleop import record_demonstration

    import test_robot_cli as helpers

    cfg = load_cell_config(helpers.cell_config(tmp_path))
    with session(cfg, (24, 32)) as s:
        rows, meta = record_demonstration(s.env, s.person, 0, "kinesthetic", s.env.approach_phase,
                                          s.env.compliant_gains, cfg.inputs.hand_over())  # fmt: skip
        kinds = [k for k, _ in s.person.prompts]
    assert rows is not None, meta
    assert kinds == ["reset", "demo", "outcome", "replay", "outcome"]
    z = rows["ee_pose"][:, 2]
    assert z[0] - z[-1] > 0.02  # the replay went down the taught 3 cm
    assert meta["replay_error_m"] < 0.005  # and ended where the person had left the arm (K = 2000 N/m)
    assert rows["phase"][0] == PHASE_APPROACH and rows["phase"][-1] == PHASE_INSERT
    assert not rows["intervention"].any() and len(rows["action"]) == len(z) == meta["taught_steps"]
    assert rows["front"].shape[1:] == (24, 32, 3)


class _ScriptedRunner:
    """A policy runner (``run_policy``'s interface) that plays ``plan(episode, t, obs) -> action``."""

    residual = None

    def __init__(self, plan):
        self.plan, self.episode, self.t = plan, -1, 0

    def reset(self):
        self.episode, self.t = self.episode + 1, 0

    def step(self, obs):
        a = np.asarray(self.plan(self.episode, self.t, obs), dtype=np.float64)
        self.t += 1
        return SimpleNamespace(action=a, base_action=a, residual=np.zeros(6), pred_wrench=None)


def test_a_fault_episode_then_the_next_episode_runs_after_the_person_confirms(tmp_path):
    """Episode 0 commands a target 15 cm above the workspace box: franky-sim's FrankaRobot refuses it, holds, ramps
    down and latches the fault, and the episode ends as ``"fault"``. The next reset tells the person (prompt
    ``fault``, naming it), waits for READY, clears the fault (libfranka's recovery) and the next episode runs."""
    import test_robot_cli as helpers

    from terdagger.cell.commands import session
    from terdagger.runtime import run_policy

    cfg = load_cell_config(helpers.cell_config(tmp_path, max_steps="max_steps = 4"))
    far = cfg.start_pose()
    far[2] = cfg.workspace.hi_m[2] + 0.15

    def plan(episode, t, obs):
        return far if episode == 0 else cfg.start_pose()

    with session(cfg, (24, 32)) as s:
        runner = _ScriptedRunner(plan)
        first = run_policy(s.env, runner, 0)
        assert first.termination == "fault" and first.steps == 1
        assert "refused target" in s.robot.fault and "outside the workspace box" in s.robot.fault
        second = run_policy(s.env, runner, 1)
        kinds = [k for k, _ in s.person.prompts]
        fault_prompts = [text for k, text in s.person.prompts if k == "fault"]
        assert s.robot.fault is None and s.robot.n_refused_targets == 1
    assert second.termination == "timeout" and second.steps == 4
    assert kinds == ["reset", "fault", "reset"]
    assert len(fault_prompts) == 1 and "refused target" in fault_prompts[0] and "\n" not in fault_prompts[0]
    assert s.env.recovered_faults and "refused target" in s.env.recovered_faults[0]
    np.testing.assert_allclose(second.arrays["ee_pose"][-1, :3], cfg.start_pose()[:3], atol=3e-3)


def test_the_person_declining_the_recovery_is_one_line():
    """A robot stopped on a fault; the person answers the ``fault`` prompt with FAILURE: one CellError line."""
    cfg = load_cell_config(CONFIG)
    robot = _HeldRobot(cfg.start_pose())
    robot.fault = "force reaction: |f| >= 50.0 N on O_F_ext_hat_K, stopped (TorqueStop)"
    robot.clear_fault = lambda: pytest.fail("cleared without the person's confirmation")
    person = ScriptedPerson({"fault": [[(2, "failure")]], "reset": [[(0, "ready")]]})
    env = CellEnv(cfg, robot, CameraRig([FakeCamera("front", (24, 32), fps=100.0)], max_age_s=0.5), person, (24, 32))
    try:
        with pytest.raises(CellError, match=r"the robot stopped \(force reaction.*did not confirm the recovery"):
            env.reset(seed=0)
        assert [k for k, _ in person.prompts] == ["fault"]
    finally:
        env.close()


def test_a_lost_connection_reading_the_state_is_one_line():
    from terdagger.robots.franka import RobotConnectionError

    cfg = load_cell_config(CONFIG)
    robot = _HeldRobot(cfg.start_pose())
    person = ScriptedPerson({"reset": [[(0, "ready")]]})
    env = CellEnv(cfg, robot, CameraRig([FakeCamera("front", (24, 32), fps=100.0)], max_age_s=0.5), person, (24, 32))
    try:
        env.reset(seed=0)
        env.step(cfg.start_pose())

        def lost():
            raise RobotConnectionError("connection to the robot at 127.0.0.1 lost: no new robot state for 0.50 s")

        robot.read_state = lost
        with pytest.raises(CellError, match="lost.*reading the robot state.*run the command again to resume"):
            env.step(cfg.start_pose())
    finally:
        env.close()


def test_every_frame_age_of_an_episode_is_in_its_log():
    """``episode_log()["frame_age_ms"]``: one age per camera and observation since the reset (the reset's own
    observation, then every step), in ms; the reset's hold steps before it are not the episode's."""
    cfg = load_cell_config(CONFIG)
    robot = _HeldRobot(cfg.start_pose())
    cams = [FakeCamera("front", (24, 32), fps=100.0), FakeCamera("wrist", (24, 32), fps=100.0)]
    person = ScriptedPerson({"reset": [[(3, "ready")]]})
    env = CellEnv(cfg, robot, CameraRig(cams, max_age_s=0.5), person, (24, 32))
    try:
        _, info = env.reset(seed=0)
        infos = [info] + [env.step(cfg.start_pose())[4] for _ in range(4)]
        log = env.episode_log()["frame_age_ms"]
        assert sorted(log) == ["front", "wrist"] and all(len(v) == 5 for v in log.values())
        for key, ages in log.items():
            np.testing.assert_allclose(ages, [1e3 * i["frame_age_s"][key] for i in infos], atol=0.05)
        assert all(0 <= a < 500 for a in log["front"])
        env.reset(seed=1)
        assert all(len(v) == 1 for v in env.episode_log()["frame_age_ms"].values())
    finally:
        env.close()
