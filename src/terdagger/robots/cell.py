"""The robot of a real cell, from its config (``terdagger.cell.config``), and franky-sim standing in for it.

:func:`connect_cell_robot` makes the cell's :class:`~terdagger.robots.franka.FrankaRobot` (gains, workspace box,
guiding damping, force reaction, end effector). With ``[robot] simulator = "franky-sim"`` it first starts franky-sim
in this process on the configured loopback address (:class:`LoopbackFrankySim`: MuJoCo FR3 behind the libfranka
protocol), so that a cell config runs end to end without an arm: a dry run. :class:`ScriptedHand` is the person of
such a dry run: it answers the cell's prompts and, when asked to take over or demonstrate, pushes franky-sim's hand
with an external force (``data.xfrc_applied``) toward a goal, as a person guiding the compliant arm would.

franky-sim's own loop (``SimulationServer.run_async``) steps without waiting for the client, so a command can land
two or more ticks after the state it answers, or not at all; the FCI applies each on the next tick.
:class:`LoopbackFrankySim` runs the loop in lockstep instead: after sending a state it waits (at most
``reply_timeout_s``, wall clock) for the client's answer while a client is answering, so every command lands one
tick late, as on the arm. docs/real_robot.md has what the free-running loop did to franky's law.
"""

from __future__ import annotations

import select
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from terdagger.teleop.events import MARK, READY, SUCCESS

HAND_BODY = "robot0_hand"


class LoopbackFrankySim:
    """franky-sim (MuJoCo FR3) serving the libfranka protocol on ``hostname`` (a 127.x.y.z address, or candidates
    to try in turn), its 1 kHz loop in lockstep with the client (see the module docstring) in a thread."""

    def __init__(self, hostname: str | Iterable[str], reply_timeout_s: float = 0.02) -> None:
        from franky_sim import SimulationServer
        from franky_sim.mujoco_simulator import MujocoSimulator

        candidates = iter([hostname]) if isinstance(hostname, str) else iter(hostname)
        self.reply_timeout_s = float(reply_timeout_s)
        self.sim = MujocoSimulator()
        self.sim.__enter__()
        try:
            self.sim.add_robot()
            self.server = SimulationServer(self.sim, hostname_candidates=candidates)
            self.server.__enter__()
            self._robot_server = self.server.robot_servers[0]
            self._udp_socket()  # fails here, clearly, on a franky-sim without the attribute
            self.server.running = True
            self.server.async_thread = threading.Thread(target=self._serve, name="franky-sim", daemon=True)
            self.server.async_thread.start()
        except Exception as exc:
            self.sim.__exit__(None, None, None)
            raise OSError(f"cannot serve franky-sim on {hostname}: {exc}") from exc
        self.hostname = self._robot_server.hostname
        self._hand = self.sim.model.body(HAND_BODY).id

    def _udp_socket(self) -> Any:
        """The server's UDP socket (None before a client connects): franky-sim 1.0 keeps it private."""
        try:
            return self._robot_server._FrankaServer__udp_socket
        except AttributeError as exc:
            raise RuntimeError("this franky-sim has no FrankaServer UDP socket to wait on (pinned: 1.0.x)") from exc

    def _serve(self) -> None:
        """``run_once`` (commands, one 1 ms step, state; at most real time) per tick; before each, while the client
        answers states, wait for its answer to the last one."""
        answering = False
        while self.server.running:
            sock = self._udp_socket()
            timeout_s = self.reply_timeout_s if answering else 0.0
            try:
                answering = sock is not None and bool(select.select([sock], [], [], timeout_s)[0])
            except (OSError, ValueError):  # the client went away and its socket closed
                answering = False
            self.server.run_once(realtime=True)

    def push(self, force_n: Sequence[float]) -> None:
        """External force [N] (base frame) on the hand body."""
        self.sim.data.xfrc_applied[self._hand, :3] = force_n

    def hand_position(self) -> tuple[float, np.ndarray]:
        """(simulation time [s], hand body position [m])."""
        d = self.sim.data
        return float(d.time), np.array(d.xpos[self._hand], dtype=np.float64)

    def close(self) -> None:
        self.push([0.0, 0.0, 0.0])
        self.server.cleanup()
        for rs in self.server.robot_servers:
            rs.reset_state()
        self.sim.__exit__(None, None, None)


class ScriptedHand:
    """A dry run's person (a :class:`terdagger.teleop.Person`): answers ``reset``, ``replay`` and ``fault`` with
    READY and ``outcome`` with SUCCESS after ``wait_polls`` polls; on ``takeover`` or ``demo`` it marks the start,
    then pushes the hand toward ``goal_offset_m`` from where it was (a spring ``k_n_m`` with damping ``d_n_s_m``,
    at most ``max_force_n``, in simulation time), and marks the end once the hand has stayed within ``tol_m`` of the
    goal for ``settle_s`` (or after ``timeout_s`` of simulation time)."""

    def __init__(
        self,
        sim: LoopbackFrankySim,
        goal_offset_m: Sequence[float] = (0.0, 0.0, -0.03),
        k_n_m: float = 400.0,
        d_n_s_m: float = 40.0,
        max_force_n: float = 20.0,
        tol_m: float = 0.004,
        settle_s: float = 0.1,
        timeout_s: float = 6.0,
        wait_polls: int = 3,
    ) -> None:
        self.sim = sim
        self.goal_offset_m = np.asarray(goal_offset_m, dtype=np.float64)
        self.k, self.d, self.max_force_n = float(k_n_m), float(d_n_s_m), float(max_force_n)
        self.tol_m, self.settle_s, self.timeout_s = float(tol_m), float(settle_s), float(timeout_s)
        self.wait_polls = int(wait_polls)
        self._events: deque[tuple[int, str]] = deque()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.prompts: list[tuple[str, str]] = []
        self.pushes = 0  # completed pushes
        self.max_force_seen_n = 0.0

    def prompt(self, kind: str, text: str) -> None:
        self.prompts.append((kind, text))
        if kind in ("reset", "replay", "fault"):
            self._later(READY)
        elif kind == "outcome":
            self._later(SUCCESS)
        elif kind in ("takeover", "demo"):
            self._later(MARK)
            self._start_push()

    def _later(self, event: str) -> None:
        with self._lock:
            self._events.append((self.wait_polls, event))

    def poll(self) -> list[str]:
        out: list[str] = []
        keep: deque[tuple[int, str]] = deque()
        with self._lock:
            for n, event in self._events:
                (out.append(event) if n <= 0 else keep.append((n - 1, event)))
            self._events = keep
        return out

    def command(self) -> np.ndarray:
        return np.zeros(6)

    def _start_push(self) -> None:
        self._join()
        self._stop.clear()
        self._thread = threading.Thread(target=self._push, name="scripted-hand", daemon=True)
        self._thread.start()

    def _push(self) -> None:
        t0, p0 = self.sim.hand_position()
        goal = p0 + self.goal_offset_m
        last_t, last_p, v = t0, p0, np.zeros(3)
        settled_since = None
        try:
            while not self._stop.is_set():
                t, p = self.sim.hand_position()
                if t > last_t:
                    v = (p - last_p) / (t - last_t)
                    last_t, last_p = t, p
                f = self.k * (goal - p) - self.d * v
                n = float(np.linalg.norm(f))
                if n > self.max_force_n:
                    f *= self.max_force_n / n
                self.max_force_seen_n = max(self.max_force_seen_n, float(min(n, self.max_force_n)))
                self.sim.push(f)
                near = np.linalg.norm(goal - p) < self.tol_m
                settled_since = (settled_since if settled_since is not None else t) if near else None
                if (settled_since is not None and t - settled_since >= self.settle_s) or t - t0 > self.timeout_s:
                    break
                time.sleep(0.002)
        finally:
            self.sim.push([0.0, 0.0, 0.0])
        self.pushes += 1
        self._later(MARK)

    def _join(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._thread = None

    def close(self) -> None:
        self._join()


def connect_cell_robot(cfg) -> tuple[Any, LoopbackFrankySim | None]:
    """The cell's ``FrankaRobot`` (and the franky-sim serving it, for a dry run). Raises ``RobotConnectionError``
    (unreachable, refused, no handshake within ``[robot] connect_timeout_s``)."""
    from terdagger.robots.franka import FrankaRobot

    r = cfg.robot
    sim = LoopbackFrankySim(r.ip) if r.simulator == "franky-sim" else None
    try:
        robot = FrankaRobot(
            r.ip,
            cfg.impedance_gains(),
            cfg.safety_limits(),
            realtime=r.realtime,
            connect_timeout_s=r.connect_timeout_s,
            compliant_damping_floor=tuple(cfg.gains.compliant_damping),
            force_stop_n=r.force_stop_n,
            ne_t_ee=None if r.ne_t_ee is None else np.asarray(r.ne_t_ee, dtype=np.float64),
        )
    except BaseException:
        if sim is not None:
            sim.close()
        raise
    return robot, sim
