"""Success rate of a base (+ residual) policy over seeded trials, in worker processes.

Evaluation seeds start at ``EVAL_SEED0``, the dev range of ``terdagger.seeds``; sealed test seeds are
refused unless the evaluation is declared sealed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from terdagger.experiments.parallel import file_fingerprint, parallel_map
from terdagger.experiments.stats import wilson_interval
from terdagger.seeds import DEV_SEED0, check_unsealed

EVAL_SEED0 = DEV_SEED0
DEFAULT_BATCH = 8  # EvalOptions.batch's default (terdagger.options, torch-free, spells it out too)


@dataclass
class EvalResult:
    task: str
    policy: str
    residual: str | list[str] | None  # one checkpoint, or the members of an ensemble
    seeds: list[int]
    success: list[bool]
    terminations: list[str]
    steps: list[int]
    residual_clips: int = 0
    # where the plug tip ended, from the simulator's privileged state (NaN where the robot gives none)
    final_depth_mm: list[float] = field(default_factory=list)
    final_lateral_mm: list[float] = field(default_factory=list)
    final_offset_mm: list[list[float]] = field(default_factory=list)  # the tip's [x, y] in the socket frame
    extra: dict = field(default_factory=dict)
    simulator: dict = field(default_factory=lambda: _simulator())  # the collider the trials ran on

    @property
    def rate(self) -> float:
        return float(np.mean(self.success)) if self.success else float("nan")

    @property
    def ci95(self) -> tuple[float, float]:
        return wilson_interval(int(np.sum(self.success)), len(self.success))

    def to_json(self) -> dict:
        return {
            "task": self.task,
            "policy": self.policy,
            "residual": self.residual,
            "seeds": self.seeds,
            "success": self.success,
            "terminations": self.terminations,
            "steps": self.steps,
            "rate": self.rate,
            "ci95": list(self.ci95),
            "residual_clips": self.residual_clips,
            "final_depth_mm": self.final_depth_mm,
            "final_lateral_mm": self.final_lateral_mm,
            "final_offset_mm": self.final_offset_mm,
            "simulator": self.simulator,
            **self.extra,
        }


def _simulator() -> dict:
    from terdagger.sim.scene import SIMULATOR  # lazily, as the env: importing this module needs no MuJoCo

    return dict(SIMULATOR)


_CACHE: dict = {}  # this process's runners and environments (a worker's, between its jobs)


def _residual_paths(residual) -> tuple[str, ...]:
    """``None`` / one path / several paths (an ensemble) -> a tuple of path strings (empty: no residual)."""
    if not residual:
        return ()
    if isinstance(residual, (str, Path)):
        return (str(residual),)
    return tuple(str(p) for p in residual)


def _residual_label(paths: tuple[str, ...]) -> str | list[str] | None:
    return None if not paths else paths[0] if len(paths) == 1 else list(paths)


def make_runner(
    policy_path: str, residual_path, n_exec: int | None = None, device: str = "cpu", seam_blend_steps: int = 0
):
    """Receding-horizon runner; ``n_exec`` defaults to half the chunk (the paper: 50 of 100);
    ``seam_blend_steps``: ``BasePolicyRunner``'s (0: the paper's execution).

    ``residual_path``: None, one residual checkpoint, or a sequence of them (their mean, ``ResidualEnsemble``).
    Checkpoints may be published files (``.safetensors``, ``terdagger.policies.published``): the loaders read both.
    """
    from terdagger.policies import BasePolicyRunner, ChunkPolicyConfig, ResidualRunner, load_policy, load_residual
    from terdagger.policies.errors import CheckpointMismatchError

    paths = _residual_paths(residual_path)
    # keyed by the files' fingerprints: a checkpoint rewritten at the same path is loaded again
    key = (file_fingerprint(policy_path), tuple(file_fingerprint(p) for p in paths), n_exec, seam_blend_steps)
    if key not in _CACHE:
        base = load_policy(policy_path, device)
        if not isinstance(base.config, ChunkPolicyConfig):
            raise CheckpointMismatchError(
                f"{policy_path}: holds a {base.type!r} policy; the base must be a chunk policy (act, filic, base)"
            )
        n_exec = n_exec or max(1, base.chunk_size // 2)
        res = load_residual(paths, device) if paths else None
        _CACHE[key] = ResidualRunner(BasePolicyRunner(base, n_exec=n_exec, seam_blend_steps=seam_blend_steps), res)
    return _CACHE[key]


def make_env_for(task: str, runner):
    from terdagger.sim import InsertionEnv

    hw = tuple(runner.base.policy.config.image_hw)
    key = ("env", task, hw)
    if key not in _CACHE:
        _CACHE[key] = InsertionEnv(task, image_hw=hw)
    return _CACHE[key]


def make_envs_for(task: str, runner, n: int) -> list:
    """``n`` environments of ``task`` for ``runner``'s cameras (the first is :func:`make_env_for`'s), cached."""
    from terdagger.sim import InsertionEnv

    hw = tuple(runner.base.policy.config.image_hw)
    envs = [make_env_for(task, runner)]
    for slot in range(1, n):
        key = ("env", task, hw, slot)
        if key not in _CACHE:
            _CACHE[key] = InsertionEnv(task, image_hw=hw)
        envs.append(_CACHE[key])
    return envs


Trial = tuple[int, bool, str, int, int, float, float, list[float]]
"""One trial's outcome: seed, success, termination, steps, residual clips, final depth, lateral error and
the tip's [x, y] offset in the socket frame [mm]."""


def _outcome(seed: int, success: bool, termination: str | None, steps: int, clips: int, info: dict) -> Trial:
    depth_mm, lateral_mm = (1e3 * float(info.get(k, np.nan)) for k in ("insertion_depth_m", "lateral_error_m"))
    offset_mm = [1e3 * float(v) for v in info.get("tip_in_socket_m", (np.nan, np.nan))[:2]]
    return seed, bool(success), str(termination), int(steps), int(clips), depth_mm, lateral_mm, offset_mm


def _trial(args) -> Trial:
    task, policy_path, residual_path, seed, threads, max_steps, seam_blend_steps = args
    import torch

    from terdagger.runtime import run_policy

    torch.set_num_threads(threads)
    runner = make_runner(policy_path, residual_path, seam_blend_steps=seam_blend_steps)
    env = make_env_for(task, runner)
    r = run_policy(env, runner, seed, max_steps=max_steps)
    return _outcome(seed, r.success, r.termination, r.steps, r.residual_clips, r.info)


def run_lockstep(envs: Sequence, runner, seeds: Sequence[int], max_steps: int | None = None) -> list[Trial]:
    """The trials of ``seeds`` on ``len(envs)`` environments stepped in lock-step, in seed order.

    ``runner``: a ``terdagger.policies.batched.BatchedRunner`` with one state per environment. Each environment
    takes the next seed when its episode ends, so the batch stays full while seeds are left; each step calls
    the policies once on the batch of live environments. An episode ends as in ``terdagger.runtime.run_policy``:
    the environment terminates or truncates, the step limit (``max_steps``, else the environment's) is
    reached ("timeout"), or the policy output is non-finite ("policy_fault": that robot is stopped).
    """
    if len(envs) != runner.n_envs:
        raise ValueError(f"{len(envs)} environments for a runner of {runner.n_envs}")
    queue = list(seeds)[::-1]
    results: dict[int, Trial] = {}
    live: dict[int, dict] = {}  # slot -> {seed, obs, info, steps, limit}

    def start(slot: int) -> None:
        seed = queue.pop()
        env = envs[slot]
        obs, info = env.reset(seed=seed)
        runner.reset(slot)
        limit = env.max_steps if max_steps is None else int(max_steps)
        live[slot] = {"seed": seed, "obs": obs, "info": info, "steps": 0, "limit": limit}

    def finish(slot: int, termination: str, info: dict) -> None:
        st = live.pop(slot)
        results[st["seed"]] = _outcome(
            st["seed"], termination == "success", termination, st["steps"], runner.clip_counts[slot], info
        )
        if queue:
            start(slot)

    for slot in range(min(len(envs), len(queue))):
        start(slot)
    while live:
        for slot in [s for s, st in live.items() if st["steps"] >= st["limit"]]:
            finish(slot, "timeout", live[slot]["info"])  # the loop's own step limit (0 steps: none run)
        if not live:
            break
        out = runner.step({slot: st["obs"] for slot, st in live.items()})
        for slot, exc in out.faults.items():
            envs[slot].robot.stop()
            finish(slot, "policy_fault", dict(live[slot]["info"], policy_error=str(exc)))
        for slot, step in out.steps.items():
            st = live[slot]
            obs, _, terminated, truncated, info = envs[slot].step(step.action)
            st["steps"] += 1
            st["obs"], st["info"] = obs, info
            if terminated or truncated:
                finish(slot, info["termination"], info)
    return [results[s] for s in seeds]


def _batched_trials(args) -> list[Trial]:
    task, policy_path, residual_path, seeds, batch, threads, max_steps, seam_blend_steps = args
    import torch

    from terdagger.policies.batched import BatchedRunner

    torch.set_num_threads(threads)
    single = make_runner(policy_path, residual_path, seam_blend_steps=seam_blend_steps)
    n = min(batch, len(seeds))
    key = ("batched", id(single), n)
    if key not in _CACHE:
        _CACHE[key] = BatchedRunner.from_runner(single, n)
    return run_lockstep(make_envs_for(task, single, n), _CACHE[key], seeds, max_steps)


JOB_BATCHES = 4  # a job of the batched path steps this many batches' worth of seeds (it refills its slots)


def _seed_jobs(seeds: list[int], batch: int) -> list[list[int]]:
    """Split the seeds into jobs of the seeds that share ``seed // (JOB_BATCHES * batch)``: a job refills its
    slots, so longer jobs keep batches full, and several jobs keep the workers busy to the end. The split does not
    depend on the number of workers, and a trial's job is the same in any run that holds its whole block of seeds,
    so the batches a trial is stepped in (and the float rounding of the batched policy calls, which depends on
    them) are the same with 1 or 2 workers."""
    size = JOB_BATCHES * batch
    jobs: list[list[int]] = []
    for s in seeds:
        if jobs and int(s) // size == jobs[-1][0] // size:
            jobs[-1].append(int(s))
        else:
            jobs.append([int(s)])
    return jobs


def evaluate_policy(
    task: str,
    policy: str | Path,
    residual: str | Path | Sequence[str | Path] | None = None,
    episodes: int = 50,
    seed0: int = EVAL_SEED0,
    workers: int = 1,
    threads: int = 1,
    progress=None,
    max_steps: int | None = None,
    backend: str = "process",
    seam_blend_steps: int = 0,
    sealed: bool = False,
    batch: int = DEFAULT_BATCH,
) -> EvalResult:
    """Roll out ``policy`` (+ ``residual``: one checkpoint or several, averaged) on ``episodes`` seeds
    ``seed0, seed0 + 1, ...``. ``seam_blend_steps > 0`` (not in the paper) blends each new base chunk into the
    old one (``BasePolicyRunner``); the result then records it in ``extra``. Sealed test seeds raise
    ``SealedSeedError`` unless ``sealed`` (the caller then logs the evaluation, ``experiments.sealed``).

    ``batch``: environments each worker steps in lock-step, with one policy call per step on the batch
    (:func:`run_lockstep`); 1: one environment at a time (``terdagger.runtime.run_policy``)."""
    check_unsealed(range(seed0, seed0 + episodes), sealed)
    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an int >= 1, got {batch!r}")
    paths = _residual_paths(residual)
    seeds = [seed0 + i for i in range(episodes)]
    if batch == 1:
        jobs = [(task, str(policy), paths, s, threads, max_steps, seam_blend_steps) for s in seeds]
        results = parallel_map(_trial, jobs, workers, backend)
    else:
        batch_jobs = [
            (task, str(policy), paths, part, batch, threads, max_steps, seam_blend_steps)
            for part in _seed_jobs(seeds, batch)
        ]
        results = (t for part in parallel_map(_batched_trials, batch_jobs, workers, backend) for t in part)
    res = EvalResult(
        task,
        str(policy),
        _residual_label(paths),
        [],
        [],
        [],
        [],
        extra={"seam_blend_steps": seam_blend_steps} if seam_blend_steps else {},
    )
    for seed, ok, term, steps, clips, depth_mm, lateral_mm, offset_mm in results:
        res.seeds.append(seed)
        res.success.append(ok)
        res.terminations.append(term)
        res.steps.append(steps)
        res.residual_clips += clips
        res.final_depth_mm.append(depth_mm)
        res.final_lateral_mm.append(lateral_mm)
        res.final_offset_mm.append(offset_mm)
        if progress is not None:
            progress()
    return res
