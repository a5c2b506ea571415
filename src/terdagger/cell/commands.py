"""The ``terdagger robot`` commands on a cell config: ``check``, ``collect``, ``eval``, ``detect-eval``, ``dagger``.

None moves the arm before the operator has confirmed that the user stop (e-stop) is in hand: ``--estop-in-hand``
or ``estop_in_hand = true`` in the cell config. ``check`` only reads. Every failure the operator can act on (an
unreachable robot, a missing or stalled camera, a bad config, a policy that outputs NaN) is one
:class:`~terdagger.cell.env.CellError` line, after the robot has stopped.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from terdagger.cameras import CameraError
from terdagger.cell.config import CellConfig, load_cell_config
from terdagger.cell.env import CellEnv, CellError, make_rig, robot_errors


def require_estop(cfg: CellConfig, confirmed: bool) -> None:
    if not (confirmed or cfg.estop_in_hand):
        raise CellError(
            f"{cfg.path}: confirm that the user stop is in hand before the arm moves: pass --estop-in-hand or set "
            "estop_in_hand = true in the cell config (nothing was moved)"
        )


def make_person(cfg: CellConfig, sim=None):
    """The person's input device named by ``[inputs] marks``."""
    from terdagger.teleop import KeyboardPerson, SpaceMousePerson

    kind = cfg.inputs.marks
    try:
        if kind == "scripted-hand":
            from terdagger.robots.cell import ScriptedHand

            return ScriptedHand(sim)
        if kind == "spacemouse":
            keys = KeyboardPerson(mark_keys=cfg.inputs.mark_keys) if sys.stdin.isatty() else None
            return SpaceMousePerson(keys=keys)
        return KeyboardPerson(mark_keys=cfg.inputs.mark_keys)
    except OSError as exc:
        raise CellError(f"{cfg.path}: [inputs] marks = {kind!r}: {exc}") from None


def connect(cfg: CellConfig):
    """The cell's robot (and franky-sim for a dry run); one ``CellError`` line if it cannot be reached."""
    from terdagger.robots.cell import connect_cell_robot
    from terdagger.robots.franka import RobotConnectionError, RobotFaultError

    try:
        return connect_cell_robot(cfg)
    except (RobotConnectionError, RobotFaultError, OSError) as exc:
        raise CellError(" ".join(str(exc).split())) from None


@dataclass
class Session:
    cfg: CellConfig
    robot: Any
    sim: Any
    person: Any
    env: CellEnv | None = None


@contextlib.contextmanager
def session(cfg: CellConfig, image_hw: tuple[int, int] | None, max_steps: int | None = None) -> Iterator[Session]:
    """Open the cameras (with ``image_hw``; a missing one fails before the robot is touched), connect the robot,
    open the person's input; on the way out stop the robot and close everything, whatever happened. A lost
    connection, or a robot fault nothing recovered from, anywhere in the session is one ``CellError`` line."""
    rig = None
    if image_hw is not None:
        rig = make_rig(cfg, image_hw)
        try:
            rig.start()
        except CameraError as exc:
            raise CellError(f"{exc}; the robot was not moved") from None
    robot = sim = person = env = None
    try:
        robot, sim = connect(cfg)
        person = make_person(cfg, sim)
        if rig is not None and image_hw is not None:  # (a rig is made for an image_hw)
            env = CellEnv(cfg, robot, rig, person, image_hw, max_steps)
        with robot_errors("during the session"):
            yield Session(cfg, robot, sim, person, env)
    finally:
        for close in (
            getattr(rig, "close", None),
            getattr(person, "close", None),
            getattr(robot, "close", None),
            getattr(sim, "close", None),
        ):
            if close is not None:
                with contextlib.suppress(Exception):
                    close()


class GuardedRunner:
    """A policy runner whose NaN / inf output halts the cell: the robot stops and the next episode is refused
    (``CellEnv.halt``), so a broken policy is one error, not a run of faulted episodes. ``fatal``: raise that
    ``CellError`` at once instead of ending the episode as ``"policy_fault"`` (for a flow that goes on from episode
    to episode without looking at terminations)."""

    def __init__(self, runner, env: CellEnv, fatal: bool = False) -> None:
        self._runner, self._env, self._fatal = runner, env, fatal

    def step(self, obs):
        from terdagger.policies import PolicyOutputError

        try:
            return self._runner.step(obs)
        except PolicyOutputError as exc:
            self._env.halt(f"the policy output is not finite ({' '.join(str(exc).split())})")
            if self._fatal:
                raise CellError(f"{self._env.halted}; the robot stopped") from None
            raise

    def __getattr__(self, name):
        return getattr(self._runner, name)


# --- check ----------------------------------------------------------------------------------------------------


def robot_check(cfg: CellConfig, seconds: float = 1.0, image_hw: tuple[int, int] = (120, 160)) -> dict:
    """Connect, read robot states and camera frames for ``seconds`` without moving; report connection time,
    read latencies, frame ages, the robot clock's rate and the wrench bias (mean and spread at rest)."""
    t0 = time.perf_counter()
    robot, sim = connect(cfg)
    connect_s = time.perf_counter() - t0
    rig = make_rig(cfg, image_hw)
    try:
        try:
            rig.start()
        except Exception as exc:
            raise CellError(f"{exc}") from None
        reads, wrenches, times, walls = [], [], [], []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t = time.perf_counter()
            s = robot.read_state()
            reads.append(time.perf_counter() - t)
            try:
                rig.read()
            except Exception as exc:
                raise CellError(f"{exc}") from None
            wrenches.append(s.ee_wrench)
            times.append(s.time_s)
            walls.append(time.monotonic())
            time.sleep(0.02)
        W = np.asarray(wrenches)
        rate = (times[-1] - times[0]) / max(walls[-1] - walls[0], 1e-9) if len(times) > 1 else float("nan")
        report = {
            "robot": cfg.robot.ip,
            "simulator": cfg.robot.simulator or None,
            "connect_s": connect_s,
            "state_reads": len(reads),
            "state_read_ms": {"median": 1e3 * float(np.median(reads)), "max": 1e3 * float(np.max(reads))},
            "robot_clock_rate": float(rate),
            "pose": np.round(robot.read_state().ee_pose, 5).tolist(),
            "wrench_bias": np.round(W.mean(axis=0), 4).tolist(),
            "wrench_std": np.round(W.std(axis=0), 4).tolist(),
            "frame_age_s": rig.age_summary(),
        }
    finally:
        rig.close()
        with contextlib.suppress(Exception):
            robot.close()
        if sim is not None:
            sim.close()
    return report


# --- eval -----------------------------------------------------------------------------------------------------


def robot_eval(
    cfg: CellConfig, policy: str, residual=None, episodes: int = 10, seed0: int = 0, max_steps: int | None = None
) -> dict:
    """Roll the policy out ``episodes`` times; the person marks success or failure (or the cell's jam rule,
    timeout, fault ends an episode). Returns per-episode outcomes with every frame's age (``frame_age_ms``), and
    the session's age summary."""
    from terdagger.experiments.evaluate import make_runner
    from terdagger.experiments.stats import wilson_interval
    from terdagger.runtime import run_policy

    runner = make_runner(str(policy), residual)
    hw = tuple(runner.base.policy.config.image_hw)
    out: dict[str, Any] = {"cell": cfg.path, "policy": str(policy), "residual": residual, "episodes": []}
    with session(cfg, hw, max_steps) as s:
        assert s.env is not None  # (a session opened with image_hw has its cameras, so an env)
        guarded = GuardedRunner(runner, s.env)
        for i in range(episodes):
            r = run_policy(s.env, guarded, seed0 + i)
            if r.termination == "policy_fault":
                raise CellError(f"episode {i}: {s.env.halted}; the robot stopped")
            out["episodes"].append({"seed": seed0 + i, "success": bool(r.success), "termination": r.termination,
                                    "steps": int(r.steps), **s.env.episode_log()})  # fmt: skip
        out["frame_age_s"] = s.env.rig.age_summary()
    k = sum(e["success"] for e in out["episodes"])
    out["success_rate"] = k / max(1, episodes)
    out["ci95"] = list(wilson_interval(k, episodes))
    return out


# --- detect-eval ----------------------------------------------------------------------------------------------


def robot_detect_eval(
    cfg: CellConfig,
    policy: str,
    episodes: int,
    out: Path,
    seed0: int,
    stride: int = 5,
    max_steps: int | None = None,
    console=None,
) -> dict:
    """``terdagger detect-eval``'s flow (:func:`terdagger.experiments.detection.detect_eval`) on the cell: the base
    policy's rollouts without intervention, the person marking success or failure, every detector scored, the
    thresholds chosen and merged into ``thresholds.json`` beside the policy under the cell's task (as the
    simulation's detect-eval writes them: a calibration on the cell replaces that task's entry). The outcome labels
    the outcome-calibrated detectors need come from the person's marks and the cell's own jam rule (module
    docstring of ``detection``). Returns the summary."""
    from terdagger.experiments.detection import detect_eval
    from terdagger.experiments.evaluate import make_runner

    runner = make_runner(str(policy), None)
    hw = tuple(runner.base.policy.config.image_hw)
    with session(cfg, hw, max_steps) as s:
        assert s.env is not None  # (a session opened with image_hw has its cameras, so an env)
        summary = detect_eval(
            cfg.task, policy, episodes, out, seed0, stride, console=console, env=s.env,
            runner=GuardedRunner(runner, s.env, fatal=True),
        )  # fmt: skip
        summary["frame_age_s"] = s.env.rig.age_summary()
    return summary


# --- collect ----------------------------------------------------------------------------------------------------


def robot_collect(
    cfg: CellConfig,
    out: Path,
    episodes: int,
    mode: str = "kinesthetic",
    image_hw: tuple[int, int] = (120, 160),
    seed: int = 0,
    max_attempts_factor: int = 3,
):
    """Fill the store at ``out`` with ``episodes`` demonstrations a person records (resuming)."""
    from terdagger.data import EpisodeStore
    from terdagger.data.image_codec import DEFAULT_LOSSY
    from terdagger.teleop import record_demonstration

    meta = {
        "task": cfg.task,
        "fps": 50,
        "kind": "base",
        "input": mode,
        "cell": cfg.path,
        "controller": {"stiffness": cfg.impedance_gains().stiffness.tolist(),
                       "damping": cfg.impedance_gains().damping.tolist()},
    }  # fmt: skip
    with session(cfg, image_hw) as s:
        assert s.env is not None  # (a session opened with image_hw has its cameras, so an env)
        store = EpisodeStore.open_or_create(out, meta=meta, image_hw=image_hw, image_codec=DEFAULT_LOSSY)
        with store:  # the writer's lock is given up however the session ends (a resume in this process appends)
            attempt = 1 + max((store.episode_meta(i).get("attempt", -1) for i in range(len(store))), default=-1)
            while len(store) < episodes:
                if attempt >= max_attempts_factor * episodes:
                    raise CellError(f"only {len(store)} of {episodes} demonstrations after {attempt} attempts")
                rows, m = record_demonstration(
                    s.env, s.person, seed + attempt, mode, s.env.approach_phase, s.env.compliant_gains,
                    cfg.inputs.hand_over(),
                )  # fmt: skip
                if rows is not None:
                    store.add_episode(rows, {**m, "attempt": attempt, "success": True, "termination": "success"})
                attempt += 1
    return EpisodeStore.open(out, verify=False)


# --- dagger ---------------------------------------------------------------------------------------------------


def robot_dagger(
    cfg: CellConfig,
    policy: str,
    out: Path,
    corrections: int = 10,
    threshold: float | None = None,
    mode: str = "kinesthetic",
    residual=None,
    n_points: int = 20,
    seed0: int | None = None,
    max_rollouts: int = 400,
) -> dict:
    """One TER-DAgger round's data on the cell: base rollouts with the force detector, a person's correction at
    each first alarm (``collect_corrections``, the code the simulation runs), then the residual samples
    (``build_residual_store``). Training is ``terdagger train --policy residual --data <residual store>``."""
    from terdagger.editing import REGIONS
    from terdagger.experiments.dagger import (
        DAGGER_SEED0,
        CollectConfig,
        build_residual_store,
        collect_corrections,
        residual_tag,
        rollout_stats,
    )
    from terdagger.experiments.evaluate import make_runner
    from terdagger.teleop import HumanCorrector

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runner = make_runner(str(policy), residual)
    hw = tuple(runner.base.policy.config.image_hw)
    corr_path = out / "corrections.zarr"
    with session(cfg, hw) as s:
        assert s.env is not None  # (a session opened with image_hw has its cameras, so an env)
        corrector = HumanCorrector(
            s.person,
            "kinesthetic" if mode == "kinesthetic" else "teleop",
            s.env.approach_phase,
            s.env.compliant_gains,
            cfg.inputs.hand_over(),
        )
        collect_corrections(
            CollectConfig(
                cfg.task,
                str(policy),
                str(corr_path),
                corrections,
                "force",
                threshold,
                seed0=DAGGER_SEED0 if seed0 is None else seed0,
                max_rollouts=max_rollouts,
                residual=residual,
            ),
            runner=GuardedRunner(runner, s.env),
            env=s.env,
            corrector=corrector,
        )
        frame_ages = s.env.rig.age_summary()
    res_store = out / f"residual_{residual_tag(REGIONS, n_points)}.zarr"
    build_residual_store(corr_path, res_store, n_points, REGIONS)
    summary = {
        "cell": cfg.path,
        "policy": str(policy),
        "corrections": str(corr_path),
        "residual_store": str(res_store),
        "interventions": rollout_stats(corr_path),
        "frame_age_s": frame_ages,
    }
    (out / "robot_dagger.json").write_text(json.dumps(summary, indent=1))
    return summary


def load(path) -> CellConfig:
    return load_cell_config(path)
