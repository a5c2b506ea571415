"""N cells, M humans, a help queue and an allocation policy, advanced in lock-step ticks of simulated time.

Per tick ``k`` (sim time ``k * dt``, dt = 20 ms):
  1. humans: a simulated human whose reaction delay ended starts the correction (the cell is ``helped`` until
     ``max(min_intervention_s, correction length)`` later); one whose intervention ended frees the cell, which
     starts its next episode;
  2. each free simulated human takes the request the allocation policy picks (``assigned``: the robot still holds);
  3. every running cell takes one policy step (``CellStepper.advance``: here, or in Ray actors with
     ``fleet.remote``), every taken-over cell one teleoperation step (the server's SpaceMouse, ``--spacemouse``,
     first moves the goal of the robot it drives: ``fleet.spacemouse``).
Corrections that insert are appended to the round's corrections store as ``experiments.dagger.collect_corrections``
writes them (one episode: the rollout up to the alarm, then the correction), and every rollout is logged beside it
(``corrections.rollouts.jsonl``, read by ``experiments.dagger.rollout_stats``): a fleet run is a DAgger round.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from terdagger.detect import thresholds_of
from terdagger.errors import UsageError
from terdagger.experts import HumanModel
from terdagger.fleet.allocation import Allocation
from terdagger.fleet.cell import Cell, FleetCell
from terdagger.fleet.metrics import POLICY_DT_S, ROHE_LAMBDA, EpisodeRecord, StateClock, finite_json, fleet_metrics
from terdagger.fleet.queue import HelpQueue, HelpRequest
from terdagger.jsonl import append_jsonl
from terdagger.policies import PolicyOutputError

if TYPE_CHECKING:
    from terdagger.fleet.spacemouse import SpaceMouseDrive, SpaceMouseTick

log = logging.getLogger(__name__)


class CellStepper:
    """Steps the running cells: ``advance(cells) -> [result]``, one per cell, each what ``Cell.apply`` returns
    (None, ``"alarm"`` or the episode's termination). ``actions(cells) -> [ResidualStep | PolicyOutputError]``
    is the policy's part of it.

    This one asks each cell's runner in turn (today's runners, batch 1); a batched runner can replace it, and
    ``fleet.remote.RemoteStepper`` steps cells that live in Ray actors."""

    def actions(self, cells: Sequence[FleetCell]) -> list:
        out = []
        for cell in cast(Sequence[Cell], cells):  # this stepper's cells are Cells in this process
            try:
                out.append(cell.policy_step())
            except PolicyOutputError as exc:
                out.append(exc)
        return out

    def advance(self, cells: Sequence[FleetCell]) -> list[str | None]:
        """One policy step of every cell in ``cells``: the policy's actions, then each cell scores, records and
        executes its own (``Cell.apply``; ``Cell.policy_fault`` for a policy that gave no usable action)."""
        return [
            cell.policy_fault(step) if isinstance(step, PolicyOutputError) else cell.apply(step)
            for cell, step in zip(cast(Sequence[Cell], cells), self.actions(cells))
        ]

    def close(self) -> None:
        """Release what the stepper holds (nothing here; ``RemoteStepper``: its actors)."""


class BatchedCellStepper(CellStepper):
    """One batched policy call per tick for every running cell (``policies.batched.BatchedRunner``, which holds
    the cells' runner states); each cell's ``runner`` becomes its slot of the batch. Outputs agree with one call
    per cell to ~1e-6 (the CPU kernels sum in another order at another batch size)."""

    def __init__(self, cells: list[Cell]) -> None:
        from terdagger.policies.batched import BatchedRunner

        template = cells[0].runner
        self.batched = BatchedRunner.from_runner(template, len(cells))
        self.slot = {cell.index: k for k, cell in enumerate(cells)}  # robot index -> its slot of the batch
        for cell in cells:
            cell.runner = _BatchSlot(self.batched, self.slot[cell.index], template)

    def actions(self, cells: Sequence[FleetCell]) -> list:
        if not cells:
            return []
        out = self.batched.step({self.slot[c.index]: c.obs for c in cast(Sequence[Cell], cells)})
        slots = [self.slot[c.index] for c in cells]
        return [out.steps[k] if k in out.steps else out.faults[k] for k in slots]


class _BatchSlot:
    """Cell ``i``'s view of the batched runner: ``reset`` restarts its slot; ``base`` / ``residual`` as a
    ``ResidualRunner``'s (the correction's base re-evaluation and the ensemble's disagreement read them)."""

    def __init__(self, batched, i: int, template) -> None:
        self.batched, self.i = batched, i
        self.base, self.residual = template.base, template.residual

    def reset(self) -> None:
        self.batched.reset(self.i)

    def step(self, obs):
        out = self.batched.step({self.i: obs})
        if self.i in out.faults:
            raise out.faults[self.i]
        return out.steps[self.i]


@dataclass
class Human:
    """Human ``index``: simulated (``sim``) or a person at the dashboard (``dashboard``)."""

    index: int
    kind: str
    robot: int | None = None
    start_tick: int = 0  # when the intervention starts (after the reaction delay)
    end_tick: int | None = None  # when it ends (known once the correction ran)
    assigned_tick: int = 0
    takeover: int = 0  # the fleet's count of dashboard takeovers when this one took its robot over
    busy_s: float = 0.0
    correction: object = None


@dataclass
class RobotStatus:
    """What the dashboard shows of a robot."""

    state: str = "running"
    episode: int = 0
    human: int | None = None
    scores: deque = field(default_factory=lambda: deque(maxlen=120))
    idle_s: float = 0.0  # idle seconds over all its episodes so far
    idle_at_episode_start: float = 0.0
    last_outcome: str | None = None


class CorrectionsWriter:
    """The round's corrections store and rollout log, as ``collect_corrections`` writes them."""

    def __init__(self, out: Path, task: str, policy: str, residual, human: HumanModel, image_hw, fleet_meta: dict):
        from terdagger.data import EpisodeStore, pose_key
        from terdagger.data.image_codec import DEFAULT_LOSSY

        self.path = Path(out)
        if self.path.exists():
            raise UsageError(f"{self.path} exists: a fleet run writes a new corrections store; choose another --out")
        meta = {
            "task": task,
            "fps": 50,
            "kind": "corrections",
            "policy": str(policy),
            "trigger": "force",
            "human": json.loads(json.dumps(asdict(human), default=str)),
            "fleet": fleet_meta,
        }
        if residual:
            meta["residual"] = str(residual) if isinstance(residual, (str, Path)) else [str(p) for p in residual]
        self.store = EpisodeStore.create(
            self.path,
            meta=meta,
            image_hw=tuple(image_hw),
            extra_keys={"base_action": pose_key()},
            image_codec=DEFAULT_LOSSY,  # as collect_corrections' default
        )
        self.log_path = self.path.with_suffix(".rollouts.jsonl")
        self.lock = threading.Lock()

    def add(self, cell: FleetCell, correction, base, n_exec: int, human: str) -> None:
        from terdagger.experiments.dagger import correction_episode

        arrays = cell.arrays()
        n_b = len(arrays["action"])  # the rollout's rows: up to the alarm step (or the takeover), inclusive
        alarm = cell.alarm
        assert alarm is not None  # (a correction follows an alarm or a takeover, and both hold the robot)
        rows, ep_meta = correction_episode(arrays, n_b, correction, base, n_exec)
        with self.lock:
            self.store.add_episode(
                rows,
                {
                    "seed": cell.seed,
                    "alarm_step": int(alarm.step),
                    **ep_meta,
                    "oracle_false_alarm": alarm.false_alarm,
                    "trigger": "force",
                    "robot": cell.index,
                    "human": human,
                },
            )

    def log_rollout(self, record: dict) -> None:
        with self.lock:
            append_jsonl(self.log_path, record)

    def __len__(self) -> int:
        return len(self.store)

    def close(self) -> None:
        self.store.close()


class Fleet:
    """The fleet's loop (module docstring). ``seeds[i]``: robot i's episode seeds, run in order. ``cells``: each a
    :class:`~terdagger.fleet.cell.FleetCell` (a ``Cell``, or a ``fleet.remote.RemoteCell`` forwarded to a Ray actor)."""

    def __init__(
        self,
        cells: Sequence[FleetCell],
        seeds: list[list[int]],
        allocation: Allocation,
        *,
        sim_humans: int = 1,
        dashboard_humans: int = 0,
        human: HumanModel | None = None,
        reaction_delay_s: float = 1.0,
        min_intervention_s: float = 5.0,
        writer: CorrectionsWriter | None = None,
        stepper: CellStepper | None = None,
        seed: int = 0,
        rohe_lambda: float = ROHE_LAMBDA,
        dt_s: float = POLICY_DT_S,
        spacemouse: SpaceMouseDrive | None = None,
    ) -> None:
        if len(seeds) != len(cells):
            raise ValueError(f"{len(cells)} cells but seeds for {len(seeds)}")
        if reaction_delay_s < 0 or min_intervention_s < 0:
            raise ValueError("reaction_delay_s and min_intervention_s must be >= 0")
        self.cells, self.seeds = list(cells), [list(s) for s in seeds]
        self.allocation = allocation
        self.humans = [Human(j, "sim") for j in range(sim_humans)]
        self.humans += [Human(sim_humans + j, "dashboard") for j in range(dashboard_humans)]
        self.human_model = human or HumanModel()
        self.dt_s = float(dt_s)
        self.reaction_ticks = int(round(reaction_delay_s / self.dt_s))
        self.min_ticks = int(math.ceil(min_intervention_s / self.dt_s - 1e-9))
        self.reaction_delay_s, self.min_intervention_s = reaction_delay_s, min_intervention_s
        self.writer = writer
        self.stepper = stepper or CellStepper()
        self.spacemouse = spacemouse
        self._takeovers = 0
        self.rng = np.random.default_rng(seed)
        self.rohe_lambda = rohe_lambda
        self.queue = HelpQueue()
        self.clock = StateClock(len(cells))
        self.status = [RobotStatus() for _ in cells]
        self.episodes: list[EpisodeRecord] = []
        self.tick = 0
        self.end_tick: int | None = None
        self.lock = threading.RLock()  # the dashboard's thread reads snapshots and sends commands
        self.wall0 = time.perf_counter()
        self.wall_s = 0.0
        self._idle_since: dict[int, int] = {}
        self._episode_human_s = [0.0] * len(cells)
        for i, cell in enumerate(cells):
            if self.seeds[i]:
                cell.start(self.seeds[i][0])
            else:
                self._set(i, "done")

    # -- bookkeeping -----------------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.tick * self.dt_s

    def _set(self, robot: int, state: str) -> None:
        st = self.status[robot]
        if state in ("waiting", "assigned") and st.state not in ("waiting", "assigned"):
            self._idle_since[robot] = self.tick
        if state not in ("waiting", "assigned") and robot in self._idle_since:
            st.idle_s += (self.tick - self._idle_since.pop(robot)) * self.dt_s
        self.clock.enter(robot, state, self.t_s)
        st.state = state

    @property
    def done(self) -> bool:
        return all(s.state == "done" for s in self.status)

    def _end_episode(self, robot: int, success: bool, termination: str, correction_success=None, stored=False):
        cell, st = self.cells[robot], self.status[robot]
        self._set(robot, "running")  # closes an idle interval into st.idle_s
        alarm = cell.alarm
        assert cell.seed is not None  # (the cell's episode was started)
        rec = EpisodeRecord(
            robot=robot,
            seed=cell.seed,
            success=bool(success),
            termination=termination,
            alarmed=alarm is not None,
            false_alarm=bool(alarm is not None and alarm.false_alarm),
            human_s=self._episode_human_s[robot],
            idle_s=st.idle_s - st.idle_at_episode_start,
            correction_success=correction_success,
            stored=stored,
        )
        st.idle_at_episode_start = st.idle_s
        self.episodes.append(rec)
        self._episode_human_s[robot] = 0.0
        st.last_outcome = "success" if success else termination
        if self.writer is not None:
            log_rec: dict[str, Any] = {
                "seed": cell.seed,
                "termination": termination,
                "alarm_step": alarm.step if alarm else None,
            }
            thresholds = thresholds_of(cell.detector)  # as collect_corrections logs them
            log_rec.update(steps=cell.t, detector=cell.detector.name, thresholds=thresholds, robot=robot)
            if correction_success is not None:
                assert alarm is not None  # (an intervention follows an alarm or a takeover)
                log_rec.update(correction_success=bool(correction_success), oracle_false_alarm=alarm.false_alarm)
            self.writer.log_rollout(log_rec)
        st.episode += 1
        if st.episode < len(self.seeds[robot]):
            cell.start(self.seeds[robot][st.episode])
        else:
            self._set(robot, "done")
            if self.done:
                self.end_tick = self.tick

    # -- one tick --------------------------------------------------------------------------------------------
    def step(self) -> None:
        """Advance the fleet by one tick (module docstring)."""
        sm = self.spacemouse.read(self.dt_s) if self.spacemouse is not None else None  # never waits on the lock
        with self.lock:
            if sm is not None:
                self._spacemouse_step(sm)
            self._humans_events()
            self._allocate()
            self._humans_events()  # an intervention without reaction delay starts in the tick it was assigned
            running = [c for c in self.cells if self.status[c.index].state == "running"]
            for cell, result in zip(running, self.stepper.advance(running)):
                self._after_step(cell, result)
            for cell in self.cells:
                if self.status[cell.index].state == "helped" and cell.teleop is not None:
                    self._teleop_step(cell)
            self.tick += 1
            self.wall_s = time.perf_counter() - self.wall0

    def _after_step(self, cell: FleetCell, result: str | None) -> None:
        """The fleet's part of a cell's policy step (``result`` as ``Cell.apply``'s): its score, its help request."""
        i = cell.index
        if not math.isnan(cell.last_score):
            self.status[i].scores.append(cell.last_score)
        if result is None:
            return
        if result == "alarm":
            a = cell.alarm
            assert a is not None  # (set by the hold that returned "alarm")
            self.queue.push(
                HelpRequest(
                    robot=i,
                    t_s=self.t_s,
                    score=a.score,
                    threshold=a.threshold,
                    constraint=a.constraint,
                    uncertainty=a.uncertainty,
                    context={"seed": cell.seed, "episode": self.status[i].episode, "step": a.step},
                )
            )
            self._set(i, "waiting")
            return
        self._end_episode(i, result == "success", result)

    def _humans_events(self) -> None:
        for h in self.humans:
            if h.kind != "sim" or h.robot is None:
                continue
            cell = self.cells[h.robot]
            if h.end_tick is None and self.tick >= h.start_tick:
                self._set(h.robot, "helped")
                h.correction = cell.intervene_sim(self.human_model)
                h.end_tick = h.start_tick + max(self.min_ticks, int(h.correction.steps))
            if h.end_tick is not None and self.tick >= h.end_tick:
                self._finish_intervention(h, h.correction, f"sim{h.index}")

    def _finish_intervention(self, h: Human, corr, who: str) -> None:
        robot = h.robot
        assert robot is not None  # (a human who intervenes is assigned a robot)
        cell = self.cells[robot]
        spent = (self.tick - h.assigned_tick) * self.dt_s
        h.busy_s += spent
        self._episode_human_s[robot] += spent
        stored = False
        if corr.success and self.writer is not None:
            base = cell.runner.base
            self.writer.add(cell, corr, base.policy, base.n_exec, who)
            stored = True
        h.robot, h.end_tick, h.correction = None, None, None
        self.status[robot].human = None
        self._end_episode(robot, bool(corr.success), "intervention", bool(corr.success), stored)

    def _allocate(self) -> None:
        for h in self.humans:
            if h.kind != "sim" or h.robot is not None or not len(self.queue):
                continue
            req = self.allocation.choose(self.queue.pending(), self.rng)
            self.queue.pop(req.robot)
            h.robot, h.assigned_tick = req.robot, self.tick
            h.start_tick, h.end_tick = self.tick + self.reaction_ticks, None
            self.status[req.robot].human = h.index
            self._set(req.robot, "assigned")

    # -- a person at the dashboard ---------------------------------------------------------------------------
    def take_over(self, robot: int) -> int:
        """A person takes robot ``robot`` (waiting for help, or running: they may step in early). Returns the
        dashboard human's index; raises ``ValueError`` with the reason when it cannot be taken."""
        with self.lock:
            if not 0 <= robot < len(self.cells):
                raise ValueError(f"no robot {robot}: the fleet has robots 0..{len(self.cells) - 1}")
            st = self.status[robot]
            if st.state not in ("waiting", "running"):
                raise ValueError(f"robot {robot} is {st.state}: only a waiting or running robot can be taken over")
            free = [h for h in self.humans if h.kind == "dashboard" and h.robot is None]
            if not free:
                raise ValueError("every dashboard human is busy (start the fleet with more --humans)")
            h = free[0]
            cell = self.cells[robot]
            if st.state == "running":
                cell.hold(cell.last_score)
            if robot in self.queue:
                self.queue.pop(robot)
            cell.teleop_begin()
            self._takeovers += 1
            h.robot, h.assigned_tick, h.takeover = robot, self.tick, self._takeovers
            st.human = h.index
            self._set(robot, "helped")
            return h.index

    def jog(self, robot: int, d_xyz_m, d_rot_rad=(0.0, 0.0, 0.0)) -> None:
        """Move a taken-over robot's goal (``Cell.jog``)."""
        with self.lock:
            if self.cells[robot].teleop is None:
                raise ValueError(f"robot {robot} is not taken over")
            self.cells[robot].jog(d_xyz_m, d_rot_rad)

    def hand_back(self, robot: int) -> None:
        """The person returns control; the policy resumes (the takeover did not insert: logged, not stored)."""
        with self.lock:
            cell = self.cells[robot]
            if cell.teleop is None:
                raise ValueError(f"robot {robot} is not taken over")
            h = next(h for h in self.humans if h.robot == robot)
            spent = (self.tick - h.assigned_tick) * self.dt_s
            h.busy_s += spent
            self._episode_human_s[robot] += spent
            h.robot = None
            self.status[robot].human = None
            if self.writer is not None:
                assert cell.alarm is not None  # (a takeover holds the robot, which records an alarm)
                self.writer.log_rollout(
                    {"seed": cell.seed, "termination": "handed_back", "alarm_step": cell.alarm.step, "robot": robot}
                )
            cell.hand_back()
            self._set(robot, "running")

    @property
    def spacemouse_robot(self) -> int | None:
        """The robot the SpaceMouse drives: the one most recently taken over of those a dashboard human holds
        now (None: none is)."""
        held = [h for h in self.humans if h.kind == "dashboard" and h.robot is not None]
        return max(held, key=lambda h: h.takeover).robot if held else None

    def _spacemouse_step(self, sm: SpaceMouseTick) -> None:
        """The SpaceMouse's tick (``fleet.spacemouse``): jog the robot it drives, or hand it back."""
        robot = self.spacemouse_robot
        if robot is None:
            return
        if sm.hand_back:
            self.hand_back(robot)
        else:
            self.jog(robot, sm.d_xyz_m, sm.d_rot_rad)

    def _teleop_step(self, cell: FleetCell) -> None:
        result = cell.teleop_step()
        if result is None:
            return
        h = next(h for h in self.humans if h.robot == cell.index)
        assert cell.teleop is not None  # (teleop_step keeps it; hand_back clears it)
        self._finish_intervention(h, cell.teleop.record, f"dashboard{h.index}")

    # -- results ---------------------------------------------------------------------------------------------
    def metrics(self) -> dict:
        with self.lock:
            t_end = self.end_tick if self.end_tick is not None else self.tick
            m = fleet_metrics(
                self.episodes,
                self.clock.totals(t_end * self.dt_s),
                [h.busy_s for h in self.humans],
                t_end * self.dt_s,
                self.rohe_lambda,
                self.dt_s,
            )
            m.update(
                policy=self.allocation.name,
                reaction_delay_s=self.reaction_delay_s,
                min_intervention_s=self.min_intervention_s,
                wall_s=self.wall_s,
                slowdown=self.wall_s / (self.tick * self.dt_s) if self.tick else None,
            )
            return finite_json(m)

    def close(self) -> None:
        """Release the cells' processes (Ray actors with ``--backend ray``; nothing for cells in this process) and
        the server's SpaceMouse (``--spacemouse``)."""
        self.stepper.close()
        if self.spacemouse is not None:
            self.spacemouse.close()
            self.spacemouse = None

    def run(self, realtime: bool = False, stop: threading.Event | None = None, max_ticks: int | None = None) -> dict:
        """Tick until every robot is done (or ``stop`` is set, or ``max_ticks``); ``realtime``: never run ahead of
        the wall clock (for people at the dashboard). Returns :meth:`metrics`."""
        self.wall0 = time.perf_counter() - self.wall_s
        while not self.done and not (stop is not None and stop.is_set()):
            if max_ticks is not None and self.tick >= max_ticks:
                break
            self.step()
            if realtime:
                ahead = self.t_s - (time.perf_counter() - self.wall0)
                if ahead > 0:
                    time.sleep(ahead)
        return self.metrics()

    def snapshot(self) -> dict:
        """The dashboard's view: robots, queue, metrics, clocks (JSON-able)."""
        with self.lock:
            robots = []
            for i, (cell, st) in enumerate(zip(self.cells, self.status)):
                idle = st.idle_s + ((self.tick - self._idle_since[i]) * self.dt_s if i in self._idle_since else 0.0)
                tp = cell.teleop
                robots.append(
                    {
                        "robot": i,
                        "state": st.state,
                        "episode": st.episode,
                        "episodes": len(self.seeds[i]),
                        "seed": cell.seed,
                        "step": cell.t,
                        "human": st.human,
                        "idle_s": idle,
                        "threshold": float(cell.detector.threshold),
                        "scores": [float(s) for s in st.scores],
                        "last_outcome": st.last_outcome,
                        "tcp_pose": [float(v) for v in cell.tcp_pose()],
                        "goal_pose": [float(v) for v in tp.goal] if tp is not None else None,
                    }
                )
            queue = [
                {"robot": r.robot, "t_s": r.t_s, "score": r.score, "constraint": r.constraint, "risk": r.risk}
                for r in self.queue.pending()
            ]
            next_pick = None
            if len(self.queue):
                next_pick = self.allocation.choose(self.queue.pending(), np.random.default_rng(self.tick)).robot
            return finite_json(
                {
                    "t_s": self.t_s,
                    "wall_s": self.wall_s,
                    "slowdown": self.wall_s / self.t_s if self.t_s > 0 else None,
                    "robots": robots,
                    "queue": queue,
                    "next": next_pick,
                    "humans": [{"human": h.index, "kind": h.kind, "robot": h.robot} for h in self.humans],
                    "spacemouse": None if self.spacemouse is None else {"robot": self.spacemouse_robot},
                    "metrics": self.metrics(),
                    "corrections": len(self.writer) if self.writer is not None else 0,
                    "done": self.done,
                }
            )
