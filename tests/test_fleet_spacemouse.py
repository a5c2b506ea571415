"""The server's SpaceMouse driving a taken-over robot's goal (``terdagger fleet --spacemouse``): fleet cells
(``fleet.cell.Cell``) on a stand-in environment whose arm goes where it is sent, a scripted SpaceMouse reader,
the goal's motion checked against twist * speed * dt per tick, computed by hand."""

import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from terdagger.errors import UsageError
from terdagger.fleet import make_allocation
from terdagger.fleet.cell import Cell
from terdagger.fleet.fleet import Fleet
from terdagger.fleet.spacemouse import HAND_BACK, open_spacemouse
from terdagger.options import FleetOptions
from terdagger.policies.runtime import ResidualStep
from terdagger.runtime.rollout import IMAGE_KEYS, LOWDIM_KEYS
from terdagger.teleop import events

DT = 0.02
LO, HI = np.array([0.3, -0.2, 0.015]), np.array([0.7, 0.2, 0.48])  # the workspace box [m]
POSE0 = np.array([0.5, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0])  # tool down: 180 degrees about x (w, x, y, z)


class ArmEnv:
    """Enough of ``sim.InsertionEnv`` for a fleet cell: the arm is where it was last sent; nothing inserts."""

    max_steps = 10_000
    task = SimpleNamespace(jam_force_n=30.0, capture_range_m=0.002)

    def __init__(self):
        limits = SimpleNamespace(workspace_lo_m=LO, workspace_hi_m=HI)
        self.robot = SimpleNamespace(pose=POSE0.copy(), controller=SimpleNamespace(limits=limits), stop=lambda: None)
        self.robot.tcp_pose = lambda: self.robot.pose

    def _obs(self):
        obs = {k: np.zeros(6) for k in (*LOWDIM_KEYS, *IMAGE_KEYS)}
        obs["ee_pose"] = self.robot.pose.copy()
        return obs

    def reset(self, seed):
        self.robot.pose = POSE0.copy()
        return self._obs(), {}

    def step(self, action):
        self.robot.pose = np.asarray(action, dtype=np.float64).copy()
        return self._obs(), 0.0, False, False, {}

    def begin_intervention(self):
        pass

    def insertion_error(self):
        return 0.1, 0.0  # (depth, lateral) [m]: 10 cm above the socket


class HoldRunner:
    """A policy that holds the current pose (the running robots)."""

    residual = None

    def reset(self):
        pass

    def step(self, obs):
        return ResidualStep(obs["ee_pose"].copy(), obs["ee_pose"].copy(), np.zeros(6), None)


class QuietDetector:
    name, threshold, triggered = "force", 1.0, False

    def reset(self):
        pass


@dataclass
class State:
    """A pyspacemouse state: axes in [-1, 1], buttons (left, right)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    buttons: tuple = (0, 0)


class Reader:
    """Returns ``states`` one per read (the last one repeats)."""

    def __init__(self, *states):
        self.states, self.reads, self.closed = list(states), 0, False

    def read(self):
        s = self.states[min(self.reads, len(self.states) - 1)]
        self.reads += 1
        return s

    def close(self):
        self.closed = True


def sm_options(**kw):
    return FleetOptions(policy="x.pt", sim_human=False, spacemouse=True, **kw)


def fleet_of(robots, reader, dashboard_humans=2, **kw):
    cells = [Cell(i, ArmEnv(), HoldRunner(), QuietDetector(), teleop_speed_m_s=0.025) for i in range(robots)]
    spacemouse = open_spacemouse(sm_options(**kw), reader=reader) if reader is not None else None
    return Fleet(
        cells,
        [[i] for i in range(robots)],
        make_allocation("fifo"),
        sim_humans=0,
        dashboard_humans=dashboard_humans,
        spacemouse=spacemouse,
    )


def goal(f, robot):
    return f.cells[robot].teleop.goal.copy()


# x = 0.55 and y = -0.28 past the 0.1 dead zone: (0.55 - 0.1) / 0.9 = 0.5 and -0.2; z = 0.1 is in it; yaw 0.91: 0.9
TWIST = State(x=0.55, y=-0.28, z=0.1, yaw=0.91)


def test_the_goal_of_the_robot_taken_over_last_moves_by_twist_speed_dt_per_tick():
    reader = Reader(TWIST)
    f = fleet_of(3, reader)
    for _ in range(5):  # no robot taken over: the device is read, nothing moves and nothing is kept
        f.step()
    assert reader.reads == 5 and all(c.teleop is None for c in f.cells)
    f.take_over(0)
    f.take_over(1)
    g0 = goal(f, 0)
    assert f.spacemouse_robot == 1 and f.snapshot()["spacemouse"] == {"robot": 1}
    n = 10
    for _ in range(n):
        f.step()
    assert reader.reads == 5 + n
    # per tick: dx = 0.025 m/s * 0.5 * 0.02 s = 2.5e-4 m, dy = 0.025 * -0.2 * 0.02 = -1e-4 m, dz = 0;
    # rz = 0.3 rad/s * 0.9 * 0.02 s = 5.4e-3 rad
    g1 = goal(f, 1)
    np.testing.assert_allclose(g1[:3], POSE0[:3] + n * np.array([2.5e-4, -1e-4, 0.0]), rtol=0, atol=1e-15)
    theta = n * 5.4e-3  # exp(theta z) * (180 degrees about x) = [0, cos(theta / 2), sin(theta / 2), 0]
    np.testing.assert_allclose(g1[3:], [0.0, math.cos(theta / 2), math.sin(theta / 2), 0.0], rtol=0, atol=1e-12)
    # the first robot taken over, and the running one, do not move
    np.testing.assert_array_equal(goal(f, 0), g0)
    assert f.cells[2].teleop is None and f.status[2].state == "running"
    np.testing.assert_array_equal(f.cells[2].env.robot.pose, POSE0)
    # the target followed the goal (each tick's 0.27 mm and 0.31 degree are within the 25 mm/s, 0.5 rad/s of
    # the following) and every tick is recorded as the takeover's correction
    rec = f.cells[1].teleop.record
    assert len(rec.actions) == n
    np.testing.assert_allclose(rec.actions[-1], g1, atol=1e-12)
    # robot 1 handed back: the SpaceMouse drives robot 0 (still taken over) from its goal on
    f.hand_back(1)
    assert f.spacemouse_robot == 0
    f.step()
    np.testing.assert_allclose(goal(f, 0)[:3], g0[:3] + [2.5e-4, -1e-4, 0.0], rtol=0, atol=1e-15)


def test_full_deflection_is_norm_limited_and_the_goal_stays_in_the_workspace_box():
    f = fleet_of(1, Reader(State(x=1.0, y=1.0)), dashboard_humans=1)
    f.take_over(0)
    n = 7
    for _ in range(n):
        f.step()
    # |v| <= 0.025 m/s: each of x and y moves 0.025 / sqrt(2) m/s * 0.02 s per tick
    step = 0.025 / math.sqrt(2) * DT
    np.testing.assert_allclose(goal(f, 0)[:3], POSE0[:3] + [n * step, n * step, 0.0], rtol=0, atol=1e-15)
    f.jog(0, [1.0, 0.0, 0.0])  # to the box's x limit (0.7 m)
    y = goal(f, 0)[1]
    for _ in range(n):
        f.step()
    g = goal(f, 0)
    assert g[0] == HI[0]
    assert g[1] == pytest.approx(y + n * step, abs=1e-15)


def test_its_left_button_hands_the_driven_robot_back_once_per_press():
    rest, left, right = State(), State(buttons=(1, 0)), State(buttons=(0, 1))
    reader = Reader(rest, right, left, left, rest, left)
    f = fleet_of(2, reader, dashboard_humans=1)
    f.take_over(1)
    f.step()  # rest
    f.step()  # the right button: nothing
    assert f.status[1].state == "helped"
    f.step()  # the left button pressed: handed back, the policy runs it again this tick
    assert f.status[1].state == "running" and f.cells[1].teleop is None and f.status[1].human is None
    f.take_over(1)
    f.step()  # still held down: not a new press
    f.step()  # released
    assert f.status[1].state == "helped"
    f.step()  # pressed again
    assert f.status[1].state == "running" and f.spacemouse_robot is None
    assert HAND_BACK == events.MARK


def test_without_the_option_nothing_is_opened(monkeypatch):
    def no_device():
        raise AssertionError("the SpaceMouse was opened")

    monkeypatch.setattr(events, "import_pyspacemouse", no_device)
    assert open_spacemouse(FleetOptions(policy="x.pt", sim_human=False)) is None
    f = fleet_of(1, None, dashboard_humans=1)
    f.take_over(0)
    g = goal(f, 0)
    f.step()
    np.testing.assert_array_equal(goal(f, 0), g)
    assert f.snapshot()["spacemouse"] is None


def test_a_missing_spacemouse_is_a_one_line_user_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(events, "import_pyspacemouse", lambda: SimpleNamespace(open=lambda: None))
    with pytest.raises(UsageError, match=r"^--spacemouse: no SpaceMouse found"):
        open_spacemouse(sm_options())

    def no_package():
        raise OSError("the SpaceMouse input needs pyspacemouse (pip install 'terdagger[real]')")

    monkeypatch.setattr(events, "import_pyspacemouse", no_package)
    from terdagger.cli import main

    (tmp_path / "base.pt").write_bytes(b"")
    out = tmp_path / "fleet"
    argv = [
        "fleet",
        "--policy",
        str(tmp_path / "base.pt"),
        "--detector",
        "force",
        "--threshold",
        "1",
        "--no-sim-human",
        "--spacemouse",
        "--out",
        str(out),
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--spacemouse: the SpaceMouse input needs pyspacemouse" in err
    assert not out.exists()  # refused before anything was written


def test_close_closes_the_device():
    reader = Reader(State())
    open_spacemouse(sm_options(), reader=reader).close()
    assert reader.closed


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(spacemouse=True), "needs --no-sim-human and the dashboard"),
        (dict(spacemouse=True, sim_human=False, dashboard=False), "needs --no-sim-human and the dashboard"),
        (dict(spacemouse_speed_m_s=0.0), "spacemouse_speed_m_s must be in"),
        (dict(spacemouse_rot_speed_rad_s=float("nan")), "spacemouse_rot_speed_rad_s must be in"),
    ],
)
def test_spacemouse_options_refuse_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        FleetOptions(policy="x.pt", **kw)
