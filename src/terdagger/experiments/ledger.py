"""The reproduction's stage ledger: ``<work>/stages.json``, what each finished stage returned, its key, how long
it took, the machine it ran on and a fingerprint of every file it made.

Format version 2 (``LEDGER_VERSION``)::

    {"version": 2,
     "stages": {NAME: {"key": sha256, "output": {...}, "seconds": s, "files": {path: sha256}, "inputs": [NAME..],
                       "machine": {...}, "redone_seconds": [s..], "replaced": {...}}},
     "attempts": {NAME: [{"seconds": s, "error": "..."}]},      # runs of a stage that raised
     "test_evaluations": [{"stage": NAME, "configuration": id, "task": t, "first_seed": s, "trials": n}]}

A stage's key (``terdagger.experiments.stages.stage_key``) hashes its name, its function, its parameters and what
its inputs made (their files' fingerprints, else their outputs), never a path: a stage is finished when the ledger
holds it under the key it has now. A version 1 ledger (a flat ``{NAME: entry}``) is migrated once by
``terdagger.experiments.stages.migrate`` (the file kept as ``stages.v1.json``).

Several processes may share one ledger: every change is merged into the file as it is on disk, under an exclusive
lock, and written atomically, so no process drops another's stages.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import os
import platform
from collections.abc import Callable
from pathlib import Path

import numpy as np

from terdagger.data._fs import write_json_atomic
from terdagger.errors import UsageError

LEDGER_VERSION = 2


def fingerprint(path: str | os.PathLike) -> str:
    """sha256 of what a stage made, not of when: an episode store's episode ends, metas and every array; a
    policy checkpoint's (or published file's) weights and normalisation statistics (its meta holds wall times);
    any other file's bytes."""
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():
        from terdagger.data import EpisodeStore

        with EpisodeStore.open(p, verify=False) as store:
            h.update(np.asarray(store.episode_ends(), dtype=np.int64).tobytes())
            for i in range(len(store)):
                h.update(json.dumps(store.episode_meta(i), sort_keys=True).encode())
            for key in sorted(store.keys):
                arr, block = store.array(key), 4096
                h.update(f"{key}{arr.dtype}{arr.shape}".encode())
                for start in range(0, len(arr), block):
                    h.update(np.ascontiguousarray(arr[start : start + block]).tobytes())
    elif p.suffix in (".pt", ".safetensors"):
        import torch

        from terdagger.policies.checkpoint import read_checkpoint

        # a published file (float32) and the checkpoint it came from get the same fingerprint
        ckpt = torch.load(p, map_location="cpu", weights_only=True) if p.suffix == ".pt" else read_checkpoint(p)
        for group in ("model", "normalizer"):
            for key, value in sorted((ckpt.get(group) or {}).items()):
                value = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
                h.update(f"{group}/{key}{value.dtype}{value.shape}".encode())
                h.update(np.ascontiguousarray(value).tobytes())
    else:
        h.update(p.read_bytes())
    return h.hexdigest()


def machine() -> dict:
    """What a stage ran on, as far as it changes float results: the CPU (model and the vector units BLAS and
    torch pick kernels by), torch's thread count now, and the numerics libraries' versions."""
    import torch

    return {**_fixed_machine(), "torch_threads": torch.get_num_threads()}


@functools.lru_cache(maxsize=1)
def _fixed_machine() -> dict:
    import mujoco
    import torch

    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:  # not Linux
        pass
    return {
        "cpu": model,
        "simd": sorted(flags & {"avx", "avx2", "fma", "avx512f", "avx512_bf16", "amx_tile"}),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
    }


def machine_change(recorded: dict | None, now: dict) -> str:
    """How the machine a stage is remade on differs from the one it was recorded on, in words."""
    if not recorded:
        return "its machine was not recorded"
    changed = [f"{k} {recorded.get(k)} -> {now[k]}" for k in now if recorded.get(k) != now[k]]
    return "machine changed: " + "; ".join(changed) if changed else "same machine type and versions"


def _empty() -> dict:
    return {"version": LEDGER_VERSION, "stages": {}, "attempts": {}, "test_evaluations": []}


def read_ledger(path: str | os.PathLike) -> dict:
    """The ledger at ``path`` (an empty one if there is none). A file of another version is refused: version 1
    is migrated by ``terdagger reproduce`` (``stages.migrate``) before anything reads it."""
    path = Path(path)
    if not path.exists():
        return _empty()
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UsageError(f"{path}: not a JSON ledger ({exc})") from None
    version = data.get("version") if isinstance(data, dict) else None
    if version != LEDGER_VERSION:
        raise UsageError(
            f"{path}: ledger format version {version or 1}, this code reads version {LEDGER_VERSION} "
            "(run `terdagger reproduce` once to migrate a version 1 ledger)"
        )
    return data


class Ledger:
    """``stages.json`` (module docstring): read with :attr:`stages`, changed only through :meth:`update`."""

    def __init__(self, path: str | os.PathLike, copy_to: tuple[Path, tuple[str, ...]] | None = None) -> None:
        self.path = Path(path)
        self.copy_to = copy_to  # (folder, tasks): keep a copy of those tasks' stages there (save_copy)
        self.data = read_ledger(self.path)

    def refresh(self) -> dict:
        self.data = read_ledger(self.path)
        return self.data

    @property
    def stages(self) -> dict:
        return self.data["stages"]

    def update(self, change: Callable[[dict], None]) -> None:
        """``change(data)`` on the ledger as it is on disk, under an exclusive lock, written atomically (and
        copied)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_suffix(".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            data = read_ledger(self.path)
            change(data)
            write_json_atomic(self.path, data, indent=1, default=str)
            self.data = data
        if self.copy_to is not None:
            self.save_copy(*self.copy_to)

    def record(self, name: str, entry: dict) -> None:
        def change(data):
            data["stages"][name] = entry

        self.update(change)

    def record_attempt(self, name: str, seconds: float, error: str) -> None:
        """A run of ``name`` that raised: its time counts towards the task's wall time."""

        def change(data):
            data["attempts"].setdefault(name, []).append({"seconds": seconds, "error": error[:500]})

        self.update(change)

    def record_test_evaluation(self, entry: dict) -> None:
        def change(data):
            data["test_evaluations"].append(entry)

        self.update(change)

    def save_copy(self, folder: Path, tasks) -> Path:
        """``tasks``' stages and the work folder's simulator into ``folder`` (e.g. beside a report): with
        :func:`import_stages` a reproduction goes on from them on another machine, making again only the
        files the stages it still has to run need."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        data = self.refresh()
        mine = set(tasks)
        copy = {
            "version": LEDGER_VERSION,
            "stages": {k: v for k, v in data["stages"].items() if k.split("/", 1)[0] in mine},
            "attempts": {k: v for k, v in data["attempts"].items() if k.split("/", 1)[0] in mine},
            "test_evaluations": [e for e in data["test_evaluations"] if e.get("task") in mine],
        }
        write_json_atomic(folder / "stages.json", copy, indent=1, default=str)
        sim = recorded_simulator(self.path.parent)
        if sim is not None:
            write_json_atomic(folder / "simulator.json", sim, indent=1)
        return folder / "stages.json"


def recorded_simulator(work: Path) -> dict | None:
    """The simulator a work folder's stages ran on: ``simulator.json`` beside ``stages.json``; None for a folder
    with no stage yet. A folder with stages and no record is refused."""
    work = Path(work)
    path = work / "simulator.json"
    if path.exists():
        return json.loads(path.read_text())
    if (work / "stages.json").exists():
        raise UsageError(f"{work} holds stages but no simulator.json: its simulator is unknown, use a new --work")
    return None


def check_simulator(work: Path, tasks=()) -> None:
    """Refuse a work folder whose finished stages of ``tasks`` ran on another simulator than this code's
    (``terdagger.sim.scene.SIMULATOR``, as far as each task depends on it: ``simulator_for``): its cells would
    be read back beside new ones. A fresh folder records the current one."""
    from terdagger.sim.scene import SIMULATOR, simulator_for

    work = Path(work)
    recorded = recorded_simulator(work)
    if recorded is None:
        work.mkdir(parents=True, exist_ok=True)
        write_json_atomic(work / "simulator.json", SIMULATOR, indent=1)
        return
    for task in tasks:
        if simulator_for(task, recorded) != simulator_for(task, SIMULATOR):
            raise UsageError(
                f"{work} holds {task} stages run on simulator {recorded}, this code simulates "
                f"{SIMULATOR}: use a new --work (or --report-only to write the old folder's report)"
            )


def import_stages(src: Path, dst: Path, task: str) -> list[str]:
    """Copy ``task``'s finished stages from the ledger in ``src`` (a work folder or a ledger copy,
    :meth:`Ledger.save_copy`) into ``dst``'s ledger (those ``dst`` lacks), so a reproduction in ``dst`` goes on
    from them instead of running them again; their files, if gone, are made again when a stage needs them.
    Refused unless both folders' simulators agree as far as ``task`` depends on them. Returns the names."""
    from terdagger.sim.scene import SIMULATOR, simulator_for

    src, dst = Path(src), Path(dst)
    src_sim = recorded_simulator(src)
    if src_sim is None:
        raise UsageError(f"{src} has no finished stage")
    dst_sim = recorded_simulator(dst) or SIMULATOR
    if simulator_for(task, src_sim) != simulator_for(task, dst_sim):
        raise UsageError(
            f"{task}'s stages in {src} ran on simulator {src_sim}, {dst} is {dst_sim}: "
            f"{task} depends on the difference, its stages must run again"
        )
    check_simulator(dst, [task])  # records dst's simulator when it is fresh
    source = read_ledger(src / "stages.json")
    target = Ledger(dst / "stages.json")
    names = [k for k in source["stages"] if k.startswith(f"{task}/") and k not in target.stages]

    def change(data):
        for name in names:
            data["stages"][name] = source["stages"][name]
        for name, attempts in source["attempts"].items():
            if name.startswith(f"{task}/") and name not in data["attempts"]:
                data["attempts"][name] = attempts
        known = {json.dumps(e, sort_keys=True) for e in data["test_evaluations"]}
        data["test_evaluations"] += [
            e
            for e in source["test_evaluations"]
            if e.get("task") == task and json.dumps(e, sort_keys=True) not in known
        ]

    target.update(change)
    return names
