"""``terdagger fleet``: build the fleet from its options, serve the dashboard, run, write the results.

Writes, in ``--out``: ``corrections.zarr`` (the round's corrections store) with ``corrections.rollouts.jsonl``,
and ``fleet.json`` (the options, the metrics, every episode), written under a temporary name and renamed.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import sys
import threading
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from terdagger.errors import UsageError

if TYPE_CHECKING:
    from terdagger.fleet.cell import Cell, FleetCell
    from terdagger.fleet.fleet import CellStepper


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def episode_seeds(seed0: int, robots: int, episodes: int) -> list[list[int]]:
    """Robot i's k-th episode runs seed ``seed0 + k * robots + i`` (every seed once across the fleet)."""
    return [[seed0 + k * robots + i for k in range(episodes)] for i in range(robots)]


def _thresholds(opts) -> dict[str, float]:
    """The detector's thresholds by member (thresholds.json, or ``--threshold`` for ``--detector force``)."""
    from terdagger.experiments.detection import resolve_thresholds

    return resolve_thresholds(opts.policy, opts.task, opts.detector, opts.threshold)


@dataclass(frozen=True)
class CellSpec:
    """What builds a fleet's cells, picklable (paths and settings, no live objects): a Ray actor builds its
    cells from it (``fleet.remote``), as :func:`build_fleet` builds them here."""

    task: str
    policy: str
    residual: tuple[str, ...]
    detector: str
    thresholds: dict[str, float]
    max_steps: int | None
    teleop_speed_m_s: float
    batch: bool
    threads: int

    @classmethod
    def of(cls, opts, thresholds: dict[str, float]) -> "CellSpec":
        """The spec of ``opts`` (a ``terdagger.options.FleetOptions``) with the detector's ``thresholds``."""
        return cls(
            task=opts.task,
            policy=str(opts.policy),
            residual=tuple(str(p) for p in opts.residual),
            detector=opts.detector,
            thresholds=dict(thresholds),
            max_steps=opts.max_steps,
            teleop_speed_m_s=opts.teleop_speed_m_s,
            batch=opts.batch,
            threads=opts.threads,
        )


def load_policies(spec: CellSpec):
    """``(base, residual)``: the base policy (checked to be a chunk policy) and the residual(s) or None."""
    from terdagger.policies import load_policy, load_residual

    base = load_policy(spec.policy, "cpu", expect_type=None)
    if not hasattr(base.config, "chunk_size"):
        raise UsageError(f"--policy {spec.policy} is a {base.type!r} policy, not a base (chunk) policy")
    residual = load_residual(list(spec.residual)) if spec.residual else None
    return base, residual


def n_exec_of(base) -> int:
    """The base policy's receding horizon in the fleet: half its chunk (``experiments.evaluate.make_runner``'s
    default, the paper's 50 of 100)."""
    return max(1, base.chunk_size // 2)


def make_cells(spec: CellSpec, indices, base=None, residual=None) -> tuple[list[Cell], CellStepper]:
    """``(cells, stepper)``: the cells of robots ``indices`` (each its own environment, runner and detector) and
    the ``CellStepper`` that steps them (one batched policy call per tick unless ``spec.batch`` is False).
    ``base`` / ``residual``: the loaded policies (None: load them from ``spec``)."""
    from terdagger.detect import detector_from_thresholds
    from terdagger.fleet.cell import Cell
    from terdagger.fleet.fleet import BatchedCellStepper, CellStepper
    from terdagger.policies import BasePolicyRunner, ResidualRunner
    from terdagger.sim import InsertionEnv

    if base is None:
        base, residual = load_policies(spec)
    n_exec = n_exec_of(base)
    h, w = base.config.image_hw
    cells = []
    for i in indices:
        runner = ResidualRunner(BasePolicyRunner(base, n_exec=n_exec), residual)
        env = InsertionEnv(spec.task, image_hw=(h, w))
        detector = detector_from_thresholds(spec.detector, spec.thresholds)
        cells.append(Cell(i, env, runner, detector, max_steps=spec.max_steps, teleop_speed_m_s=spec.teleop_speed_m_s))
    stepper = BatchedCellStepper(cells) if spec.batch and cells else CellStepper()
    return cells, stepper


def build_fleet(opts, writer=None, thresholds: dict[str, float] | None = None):
    """The :class:`~terdagger.fleet.Fleet` of ``opts`` (a ``terdagger.options.FleetOptions``): its cells in this
    process, or with ``opts.backend == "ray"`` in Ray actors of ``opts.cells_per_actor`` cells (``fleet.remote``).

    ``thresholds``: the detector's thresholds by member, as ``detection.resolve_thresholds`` gives them for
    ``opts`` (None: resolve them here; :func:`run_fleet` passes the ones it has resolved and recorded)."""
    from terdagger.fleet.allocation import make_allocation
    from terdagger.fleet.fleet import Fleet

    if thresholds is None:
        thresholds = _thresholds(opts)
    spec = CellSpec.of(opts, thresholds)
    base, residual = load_policies(spec)  # here too with ray: checked once, and the corrections writer's base
    cells: Sequence[FleetCell]
    stepper: CellStepper
    if opts.backend == "ray":
        from terdagger.fleet.remote import remote_cells

        cells, stepper = remote_cells(spec, opts.robots, opts.cells_per_actor, base)
    else:
        cells, stepper = make_cells(spec, range(opts.robots), base, residual)
    sim = opts.humans if opts.sim_human else 0
    try:
        return Fleet(
            cells,
            episode_seeds(opts.seed0, opts.robots, opts.episodes),
            make_allocation(opts.allocation),
            sim_humans=sim,
            dashboard_humans=opts.humans - sim,
            reaction_delay_s=opts.reaction_delay_s,
            min_intervention_s=opts.min_intervention_s,
            writer=writer,
            stepper=stepper,
            seed=opts.seed,
            rohe_lambda=opts.rohe_lambda,
        )
    except BaseException:
        stepper.close()
        raise


def write_json(path: Path, obj) -> None:
    """``obj`` as JSON at ``path``, written under a temporary name and renamed (never half-written)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def results(fleet, opts) -> dict:
    from terdagger.fleet.metrics import episode_json, finite_json

    options = json.loads(json.dumps(asdict(opts), default=str))
    return finite_json(
        {"options": options, "metrics": fleet.metrics(), "episodes": [episode_json(e) for e in fleet.episodes]}
    )


def run_fleet(opts, stop: threading.Event | None = None, on_url=None) -> dict:
    """The command: build, serve (unless ``--no-dashboard``), run to the end, Ctrl-C / SIGTERM or ``stop``, write
    ``fleet.json``. ``on_url(url)`` is called with the dashboard's URL (token included) once it serves."""
    import torch

    from terdagger.experts import HumanModel
    from terdagger.fleet.fleet import CorrectionsWriter

    if opts.threads:
        torch.set_num_threads(opts.threads)
    out = Path(opts.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a folder")
    if (out / "fleet.json").exists() or (out / "corrections.zarr").exists():
        raise UsageError(f"--out {out} holds a fleet run already: choose a new folder")
    from terdagger.fleet.spacemouse import open_spacemouse

    thresholds = _thresholds(opts)  # before anything is written
    spacemouse = open_spacemouse(opts)  # likewise (None without --spacemouse)
    out.mkdir(parents=True, exist_ok=True)
    try:
        fleet = build_fleet(opts, thresholds=thresholds)
    except BaseException:
        if spacemouse is not None:
            spacemouse.close()
        raise
    fleet.spacemouse = spacemouse
    fleet_meta = {
        "robots": opts.robots,
        "humans": opts.humans,
        "sim_human": opts.sim_human,
        "allocation": opts.allocation,
        "reaction_delay_s": opts.reaction_delay_s,
        "min_intervention_s": opts.min_intervention_s,
        "thresholds": thresholds,
        "detector": opts.detector,
    }
    residual = [str(p) for p in opts.residual]
    hw = fleet.cells[0].image_hw
    try:
        writer = CorrectionsWriter(
            out / "corrections.zarr", opts.task, str(opts.policy), residual, HumanModel(), hw, fleet_meta
        )
    except BaseException:
        fleet.close()
        raise
    fleet.writer = writer
    server = None
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():  # SIGTERM stops the run as Ctrl-C does
        signal.signal(signal.SIGTERM, _interrupt)
    try:
        if opts.dashboard:
            from terdagger.fleet.server import DashboardServer, make_app

            token = opts.token or secrets.token_urlsafe(16)
            server = DashboardServer(make_app(fleet, token), opts.host, opts.port).start()
            print(f"dashboard: {server.url}?token={token}", flush=True)
            if on_url is not None:
                on_url(f"{server.url}?token={token}")
            if opts.token is None:
                print(f"control token: {token}", file=sys.stderr, flush=True)
        realtime = opts.pace == "realtime" or (opts.pace == "auto" and not opts.sim_human)
        fleet.run(realtime=realtime, stop=stop)
        if server is not None and opts.linger_s > 0:
            stop.wait(opts.linger_s)
    except KeyboardInterrupt:
        print("interrupted: writing what was measured", file=sys.stderr)
    finally:
        res = results(fleet, opts)
        write_json(out / "fleet.json", res)
        writer.close()
        if server is not None:
            server.stop()
        fleet.close()  # its Ray actors (--backend ray) and its SpaceMouse
    m = res["metrics"]
    print(
        f"fleet: {m['robots']} robots, {m['humans']} human(s), {m['policy']}: {m['episodes']} episodes, "
        f"{m['successes']} successes, idle fraction {m['idle_fraction']}, human s per robot-hour "
        f"{m['human_s_per_robot_hour']}, corrections stored {m['corrections_stored']}; written to {out}",
        flush=True,
    )
    return res
