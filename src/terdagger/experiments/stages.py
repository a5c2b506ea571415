"""Declared stages and the executor that runs one over the fingerprint ledger (``experiments.ledger``).

A :class:`Stage` is a record: its name, the stages whose outputs it reads (``inputs``, each under a role), the
files it makes (``outputs``, relative to the work folder), what it belongs to (task, method, part, training seed),
its parameters and its function ``fn(ctx, params, inputs, outputs) -> dict``. The function sees nothing else:
``params`` (JSON), the recorded outputs of its inputs by role, and the absolute paths of its outputs. So a
stage's key,

    key = sha256(name, fn, params, [(role, input, fingerprints of the input's files, else its output)]),

names everything its result depends on besides the code and the machine, and no path (a work folder may move).

A stage is *done* when the ledger holds it under the key it has now and every input is done. :func:`run_stage`
makes one stage (in this process or a scheduler's worker): it takes the stage's lock (``<work>/claims``; a second
process waits, then finds it done), calls the function and records the output, the files' fingerprints, the
seconds and the machine. A done stage whose files are gone is made again only when a stage that needs them runs
(``remake``): if its files come out as recorded its entry stays (and the stages after it stay done); if not, the
new entry replaces it and every stage that read it has another key now, so it runs again.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from terdagger.experiments.ledger import Ledger, fingerprint, machine, machine_change, read_ledger

# Stage.part: per task / Table 1 / budget table / Tables 5, 6 / the dev-seed tuning (experiments.tuning)
PARTS = ("shared", "main", "budget", "ablation", "tune")


@dataclass(frozen=True, kw_only=True)
class Stage:
    """One stage of the graph (module docstring); ``cost`` only orders the scheduler's choices."""

    name: str
    fn: Callable[..., dict]
    params: Mapping[str, Any] = field(default_factory=dict)
    inputs: tuple[tuple[str, str], ...] = ()  # (role, stage name)
    outputs: tuple[str, ...] = ()  # files it makes, relative to the work folder
    scratch: tuple[str, ...] | None = None  # what it owns, removed before a run under a new key (None: outputs)
    task: str
    method: str | None = None  # the row it belongs to (None: shared by several)
    part: str = "main"
    seed: int | None = None  # the training seed of the policies it makes or uses
    cost: float = 1.0

    def __post_init__(self) -> None:
        if self.part not in PARTS:
            raise ValueError(f"{self.name}: part must be one of {PARTS}, got {self.part!r}")

    @property
    def needs(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(n for _, n in self.inputs))

    def record(self) -> dict:
        """What the stage is, printable (and written beside the summary)."""
        return {
            "name": self.name,
            "function": f"{self.fn.__module__}.{self.fn.__qualname__}",
            "params": dict(self.params),
            "inputs": [list(i) for i in self.inputs],
            "outputs": list(self.outputs),
            "task": self.task,
            "method": self.method,
            "part": self.part,
            "seed": self.seed,
        }


@dataclass(frozen=True, kw_only=True)
class StageContext:
    """Where stages write and how they run; none of it changes a result (so none of it is in a key)."""

    work: Path  # the work folder (outputs are relative to it)
    ledger: Path  # its stages.json
    results: Path  # the report's folder (videos, detection tables)
    workers: int = 1  # rollout workers inside a stage
    backend: str = "process"
    threads: int = 1  # torch threads per stage
    sealed_log: Path | None = None  # the log of evaluations on sealed test seeds (experiments.sealed)
    copy_to: tuple[Path, tuple[str, ...]] | None = None  # Ledger.copy_to


class Graph:
    """Stages by name, in declaration order (which is a topological order: an input is declared first)."""

    # the method whose cells stand for the full-regions ablation row (set by experiments.reproduce.build_graph)
    ablation_reference: str

    def __init__(self, stages: Iterable[Stage]) -> None:
        self.stages: dict[str, Stage] = {}
        for s in stages:
            if s.name in self.stages:
                raise ValueError(f"stage {s.name} declared twice")
            missing = [n for n in s.needs if n not in self.stages]
            if missing:
                raise ValueError(f"stage {s.name} reads {missing}, not declared before it")
            self.stages[s.name] = s

    def __getitem__(self, name: str) -> Stage:
        return self.stages[name]

    def __iter__(self):
        return iter(self.stages.values())

    def __len__(self) -> int:
        return len(self.stages)

    def ancestors(self, names: Iterable[str]) -> set[str]:
        """``names`` and every stage they read from, directly or not."""
        found, frontier = set(), list(names)
        while frontier:
            n = frontier.pop()
            if n not in found:
                found.add(n)
                frontier.extend(self.stages[n].needs)
        return found

    def dependents(self, name: str) -> set[str]:
        """Every stage that reads ``name``, directly or not."""
        found: set[str] = set()
        for s in self:
            if name in s.needs or found & set(s.needs):
                found.add(s.name)
        return found


def _content(entry: dict):
    """What a recorded stage made, as its readers' keys see it: its files' fingerprints, else its output."""
    return sorted(entry["files"].values()) if entry.get("files") else entry["output"]


def stage_key(stage: Stage, recorded: Mapping[str, dict]) -> str | None:
    """The stage's key from the recorded entries of its inputs (module docstring); None while one is missing."""
    if any(n not in recorded for n in stage.needs):
        return None
    what = {
        "name": stage.name,
        "function": f"{stage.fn.__module__}.{stage.fn.__qualname__}",
        "params": stage.params,
        "inputs": [[role, n, _content(recorded[n])] for role, n in stage.inputs],
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()


def gone(entry: dict) -> list[str]:
    """The files a recorded stage made that are not here."""
    return [f for f in entry.get("files", {}) if not Path(f).exists()]


class Status:
    """Which stages of ``graph`` are done in the ledger ``recorded`` (memoised for one look at the ledger)."""

    def __init__(self, graph: Graph, recorded: Mapping[str, dict]) -> None:
        self.graph, self.recorded = graph, recorded
        self._done: dict[str, bool] = {}

    def done(self, name: str) -> bool:
        if name not in self._done:
            stage, entry = self.graph[name], self.recorded.get(name)
            self._done[name] = (
                entry is not None
                and all(self.done(n) for n in stage.needs)
                and entry.get("key") == stage_key(stage, self.recorded)
            )
        return self._done[name]

    def output(self, name: str):
        return self.recorded[name]["output"] if self.done(name) else None


def _lock_path(ctx: StageContext, name: str) -> Path:
    return ctx.work / "claims" / (name.replace("/", "_").replace(" ", "_") + ".lock")


def held_elsewhere(ctx: StageContext, name: str) -> bool:
    """Whether another process holds ``name``'s lock now (it is making that stage)."""
    path = _lock_path(ctx, name)
    if not path.exists():
        return False
    with open(path, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
    return False


def _begin(ctx: StageContext, stage: Stage, key: str, remake: bool) -> None:
    """Keep what an interrupted run of this stage under ``key`` left (its functions resume from it); anything
    else at its paths (a run under another key, unknown files, what is left of a remade stage) is removed."""
    import shutil

    marker = _lock_path(ctx, stage.name).with_suffix(".key")
    if not remake and marker.exists() and marker.read_text() == key:
        return
    for rel in stage.scratch if stage.scratch is not None else stage.outputs:
        path = ctx.work / rel
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    marker.write_text(key)


def run_stage(stage: Stage, ctx: StageContext) -> str:
    """Make ``stage`` (its inputs done and their files here) and record it; returns what happened: "ran",
    "remade" (files gone, made again as recorded), "replaced" (made again, different), or "skipped" (another
    process made it meanwhile)."""
    import torch

    torch.set_num_threads(ctx.threads)
    lock_path = _lock_path(ctx, stage.name)
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one process per stage; the kernel drops it if this one dies
        ledger = Ledger(ctx.ledger, copy_to=ctx.copy_to)
        recorded = ledger.stages
        key = stage_key(stage, recorded)
        if key is None:
            raise RuntimeError(f"{stage.name}: inputs {[n for n in stage.needs if n not in recorded]} not finished")
        entry = recorded.get(stage.name)
        if entry is not None and entry.get("key") == key and not gone(entry):
            return "skipped"
        lost = [f for n in stage.needs for f in gone(recorded[n])]
        if lost:
            raise RuntimeError(f"{stage.name}: the files of its inputs are gone: {lost}")
        inputs: dict[str, list] = {}
        for role, n in stage.inputs:
            inputs.setdefault(role, []).append(recorded[n]["output"])
        outputs = [ctx.work / o for o in stage.outputs]
        _begin(ctx, stage, key, remake=entry is not None and entry.get("key") == key)
        t0 = time.perf_counter()
        try:
            out = stage.fn(ctx, dict(stage.params), inputs, outputs)
        except BaseException as exc:
            ledger.record_attempt(stage.name, time.perf_counter() - t0, f"{type(exc).__name__}: {exc}")
            raise
        seconds = time.perf_counter() - t0
        missing = [str(o) for o in outputs if not o.exists()]
        if missing:
            raise RuntimeError(f"{stage.name} did not make its declared outputs {missing}")
        files = {str(o): fingerprint(o) for o in outputs}
        new: dict[str, Any] = {
            "key": key,
            "output": out,
            "seconds": seconds,
            **({"files": files} if files else {}),
            "inputs": list(stage.needs),
            "machine": machine(),
        }
        if entry is not None and entry.get("key") == key:  # a done stage whose files were gone
            if sorted(files.values()) == sorted(entry.get("files", {}).values()):
                ledger.record(
                    stage.name,
                    {
                        **entry,
                        "output": out,
                        "files": files,
                        "redone_seconds": [*entry.get("redone_seconds", []), seconds],
                    },
                )
                return "remade"
            old = {k: v for k, v in entry.items() if k != "replaced"}
            note = (
                f"made again and differs from the one recorded ({machine_change(entry.get('machine'), new['machine'])})"
            )
            ledger.record(stage.name, {**new, "replaced": old, "note": note})
            return "replaced"
        ledger.record(stage.name, new)
        return "ran"


def migrate(path: Path, graph: Graph, rename: Callable[[str, dict], tuple[str, dict] | None]) -> list[str] | None:
    """Migrate a version 1 ledger at ``path`` (a flat ``{name: entry}``) to version 2, once, keeping the old file as
    ``stages.v1.json``: ``rename(old name, old entry)`` gives the graph's stage and its output for the entries
    that carry over (the others are dropped and run again); their keys are computed in graph order from the
    migrated inputs, i.e. the v1 run is taken to have used this config's parameters. Returns the names kept, or
    None when ``path`` needs no migration."""
    from terdagger.data._fs import write_json_atomic
    from terdagger.experiments.ledger import LEDGER_VERSION

    path = Path(path)
    if not path.exists():
        return None
    old = json.loads(path.read_text())
    if isinstance(old, dict) and "version" in old:
        return None
    moved: dict[str, dict] = {}
    for name, entry in old.items():
        renamed = rename(name, entry)
        if renamed is not None and renamed[0] in graph.stages:
            new_name, output = renamed
            moved[new_name] = {
                "output": output,
                "seconds": entry.get("seconds", 0.0),
                **({"files": entry["files"]} if entry.get("files") else {}),
                "machine": entry.get("machine"),
                "migrated_from": name,
            }
    stages: dict[str, dict] = {}
    for stage in graph:
        if stage.name in moved and all(n in stages for n in stage.needs):
            stages[stage.name] = {**moved[stage.name], "key": stage_key(stage, stages), "inputs": list(stage.needs)}
    path.with_name("stages.v1.json").write_text(json.dumps(old, indent=1))
    data = {"version": LEDGER_VERSION, "stages": stages, "attempts": {}, "test_evaluations": []}
    write_json_atomic(path, data, indent=1, default=str)
    read_ledger(path)  # (checks what was written)
    return list(stages)
