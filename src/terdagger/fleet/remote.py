"""``terdagger fleet --backend ray``: groups of cells in Ray actors, driven by the fleet in this process.

What runs where:

* each actor (:class:`CellGroup`, one CPU) builds its robots' cells itself from a :class:`~terdagger.fleet.run.CellSpec`
  (checkpoint paths, task, detector and thresholds: no live MuJoCo or torch object is pickled) and steps them in
  lock-step, one batched policy call for its running cells per tick, as the local fleet steps all of its cells;
* the driver keeps the fleet: the help queue, the humans, the allocation, the clocks and metrics, the dashboard and
  the one corrections store. Each of its cells is a :class:`RemoteCell`, the ``Cell`` interface forwarded to the
  actor that holds the cell, with a mirror of what the fleet reads between calls (seed, step, score, alarm, pose,
  the takeover's goal).

Per tick :class:`RemoteStepper` sends each actor the indices of its running cells in one call, to every actor
before it waits for any (the actors step concurrently), and the actor answers with each cell's result and state.
A lost actor (its process or node died, ``ray.kill``) is one :class:`ActorLostError` line naming its robots.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from terdagger.errors import UsageError
from terdagger.experts import Correction, HumanModel
from terdagger.fleet.cell import Alarm, FleetCell, Teleop
from terdagger.fleet.fleet import CellStepper

# the Cell methods the fleet (and its dashboard) calls on a cell outside the tick
CALLS = frozenset(
    {"start", "hold", "intervene_sim", "teleop_begin", "jog", "teleop_step", "hand_back", "thumbnail", "arrays"}
)


class ActorLostError(ConnectionError):
    """A Ray actor that holds fleet cells died (its process or node was lost, it was killed) or failed to start."""


def actor_groups(robots: int, cells_per_actor: int) -> list[list[int]]:
    """Robots ``0 .. robots - 1`` split into ``ceil(robots / cells_per_actor)`` groups of consecutive indices whose
    sizes differ by at most one: ``actor_groups(10, 4) -> [[0, 1, 2, 3], [4, 5, 6], [7, 8, 9]]``."""
    if robots < 1 or cells_per_actor < 1:
        raise ValueError(f"robots and cells_per_actor must be >= 1, got {robots} and {cells_per_actor}")
    n = math.ceil(robots / cells_per_actor)
    return [[int(i) for i in g] for g in np.array_split(np.arange(robots), n)]


def cell_state(cell) -> dict[str, Any]:
    """What the driver mirrors of ``cell`` (a ``fleet.cell.Cell``) after each call: its episode's seed and step,
    the latest detector score, the alarm, the tool pose and, while taken over, the takeover's goal and sent target
    (with its recording once the takeover ended the episode)."""
    tp = cell.teleop
    teleop = None
    if tp is not None:
        record = tp.record if tp.record.termination is not None else None
        teleop = (tp.goal.copy(), tp.sent.copy(), record)
    return {
        "seed": cell.seed,
        "t": getattr(cell, "t", 0),
        "last_score": getattr(cell, "last_score", math.nan),
        "alarm": cell.alarm,
        "tcp_pose": np.array(cell.tcp_pose(), dtype=np.float64),
        "teleop": teleop,
    }


class CellGroup:
    """The actor: robots ``indices``' cells, built here from ``spec``, and their stepper (``run.make_cells``)."""

    def __init__(self, spec, indices: list[int]) -> None:
        import torch

        from terdagger.fleet.run import make_cells

        if spec.threads:
            torch.set_num_threads(spec.threads)
        self.cells, self.stepper = make_cells(spec, indices)
        self.by_index = {c.index: c for c in self.cells}

    def ready(self) -> list[int]:
        """The robots this actor holds (returns once their cells are built)."""
        return list(self.by_index)

    def tick(self, indices: list[int]) -> list[tuple[str | None, dict]]:
        """One policy step of robots ``indices`` (``CellStepper.advance``): per robot its result and state."""
        cells = [self.by_index[i] for i in indices]
        return [(result, cell_state(c)) for c, result in zip(cells, self.stepper.advance(cells))]

    def call(self, index: int, name: str, *args) -> tuple[Any, dict]:
        """``Cell.<name>(*args)`` of robot ``index`` (one of :data:`CALLS`): its value and the cell's state."""
        if name not in CALLS:
            raise ValueError(f"{name!r} is not a cell call; valid: {', '.join(sorted(CALLS))}")
        cell = self.by_index[index]
        value = getattr(cell, name)(*args)
        return value, cell_state(cell)

    def teleop_record(self, index: int):
        """Robot ``index``'s takeover recording so far (``Teleop.record``)."""
        tp = self.by_index[index].teleop
        return None if tp is None else tp.record


def _robots(group: list[int]) -> str:
    return f"robot {group[0]}" if len(group) == 1 else f"robots {', '.join(str(i) for i in group)}"


def _get(ref, group: list[int]):
    """``ray.get(ref)`` of a call to the actor of robots ``group``; its loss is one :class:`ActorLostError` line."""
    import ray
    from ray import exceptions as rx

    try:
        return ray.get(ref)
    except rx.RayActorError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        why = lines[-1] if lines else type(exc).__name__
        what = "failed to start" if exc.actor_init_failed else "was lost"
        raise ActorLostError(f"{_robots(group)}: their Ray actor {what} ({why})") from None
    except (rx.WorkerCrashedError, rx.NodeDiedError, rx.LocalRayletDiedError, rx.ObjectLostError) as exc:
        raise ActorLostError(f"{_robots(group)}: their Ray actor was lost ({type(exc).__name__})") from None


class _DriverRunner:
    """What the driver keeps of a remote cell's runner: its base (``base.policy``, ``base.n_exec``), with which the
    corrections writer re-evaluates the base policy over a correction here, as for a local cell."""

    def __init__(self, base) -> None:
        self.base = base


class RemoteCell:
    """Robot ``index``, whose ``Cell`` lives in a Ray actor: the same methods, each forwarded to the actor, and a
    mirror of the attributes the fleet reads (``seed``, ``t``, ``last_score``, ``alarm``, ``teleop``; ``tcp_pose()``),
    refreshed by every call. ``detector`` is a copy of the actor's detector's configuration (its name, thresholds);
    the actor's scores. ``runner.base`` is the base policy's runner here (the corrections writer's)."""

    def __init__(self, index: int, actor_index: int, actor, group: list[int], detector, runner, image_hw) -> None:
        self.index, self.actor_index, self.actor, self.group = index, actor_index, actor, group
        self.detector, self.runner = detector, runner
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.seed: int | None = None
        self.t = 0
        self.last_score = math.nan
        self.alarm: Alarm | None = None
        self.teleop: Teleop | None = None
        self._tcp_pose: np.ndarray | None = None

    def absorb(self, state: dict) -> None:
        """Take the actor's ``cell_state`` of this cell."""
        self.seed, self.t, self.last_score = state["seed"], state["t"], state["last_score"]
        self.alarm, self._tcp_pose = state["alarm"], state["tcp_pose"]
        tp = state["teleop"]
        if tp is None:
            self.teleop = None
        else:
            goal, sent, record = tp
            self.teleop = Teleop(goal=goal, sent=sent) if record is None else Teleop(goal, sent, record)

    def _call(self, name: str, *args):
        value, state = _get(self.actor.call.remote(self.index, name, *args), self.group)
        self.absorb(state)
        return value

    def start(self, seed: int) -> None:
        self._call("start", int(seed))

    def hold(self, score: float) -> None:
        self._call("hold", score)

    def intervene_sim(self, human: HumanModel) -> Correction:
        return self._call("intervene_sim", human)

    def teleop_begin(self) -> None:
        self._call("teleop_begin")

    def jog(self, d_xyz_m, d_rot_rad=(0.0, 0.0, 0.0)) -> None:
        self._call("jog", np.asarray(d_xyz_m, dtype=np.float64), np.asarray(d_rot_rad, dtype=np.float64))

    def teleop_step(self) -> str | None:
        return self._call("teleop_step")

    def hand_back(self) -> Correction:
        return self._call("hand_back")

    def thumbnail(self) -> np.ndarray | None:
        return self._call("thumbnail")

    def arrays(self) -> dict[str, np.ndarray]:
        return self._call("arrays")

    def tcp_pose(self) -> np.ndarray:
        """The tool pose the actor last reported (held and waiting cells do not move)."""
        if self._tcp_pose is None:
            raise RuntimeError(f"robot {self.index} has not started an episode")
        return self._tcp_pose


class RemoteStepper(CellStepper):
    """Steps :class:`RemoteCell` s: per tick one ``CellGroup.tick`` call per actor with running cells, all sent
    before any answer is awaited; ``close`` kills the actors."""

    def __init__(self, actors: list, groups: list[list[int]]) -> None:
        self.actors, self.groups = actors, groups

    def actions(self, cells: Sequence[FleetCell]) -> list:
        raise TypeError("remote cells are stepped in their actors: use advance()")

    def advance(self, cells: Sequence[FleetCell]) -> list[str | None]:
        by_actor: dict[int, list[RemoteCell]] = {}
        for c in cast(Sequence[RemoteCell], cells):  # this stepper's cells are RemoteCells
            by_actor.setdefault(c.actor_index, []).append(c)
        refs = {k: self.actors[k].tick.remote([c.index for c in cs]) for k, cs in by_actor.items()}
        results: dict[int, str | None] = {}
        for k, ref in refs.items():
            for c, (result, state) in zip(by_actor[k], _get(ref, self.groups[k])):
                c.absorb(state)
                results[c.index] = result
        return [results[c.index] for c in cells]

    def close(self) -> None:
        import ray

        while self.actors:
            ray.kill(self.actors.pop())


def remote_cells(spec, robots: int, cells_per_actor: int, base) -> tuple[list[RemoteCell], RemoteStepper]:
    """``(cells, stepper)`` of a fleet whose robots live in Ray actors of at most ``cells_per_actor`` cells
    (:func:`actor_groups`), each built from ``spec``; returns once every actor has built its cells. ``base``: the
    base policy, loaded here (the corrections writer's). Ray is the cluster in ``RAY_ADDRESS`` or a local one with
    one CPU per actor (``experiments.parallel.ray_init``)."""
    from terdagger.detect import detector_from_thresholds
    from terdagger.experiments.parallel import ray_init
    from terdagger.fleet.run import n_exec_of
    from terdagger.policies import BasePolicyRunner

    groups = actor_groups(robots, cells_per_actor)
    ray = ray_init(len(groups))
    cpus = ray.cluster_resources().get("CPU", 0)
    if cpus < len(groups):
        raise UsageError(
            f"{robots} robots at --cells-per-actor {cells_per_actor} need {len(groups)} Ray actors of 1 CPU each, "
            f"but the Ray cluster has {cpus:g} CPUs: raise --cells-per-actor or add nodes"
        )
    actor_class = ray.remote(num_cpus=1, max_restarts=0)(CellGroup)
    actors = [actor_class.remote(spec, g) for g in groups]
    stepper = RemoteStepper(actors, groups)
    try:
        refs = [a.ready.remote() for a in actors]  # every actor builds its cells at once
        for g, ref in zip(groups, refs):
            _get(ref, g)
    except BaseException:
        stepper.close()
        raise
    n_exec = n_exec_of(base)
    cells = [
        RemoteCell(
            i,
            k,
            actors[k],
            g,
            detector_from_thresholds(spec.detector, spec.thresholds),
            _DriverRunner(BasePolicyRunner(base, n_exec=n_exec)),
            base.config.image_hw,
        )
        for k, g in enumerate(groups)
        for i in g
    ]
    return cells, stepper
