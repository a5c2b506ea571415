"""Evaluation throughput: base + residual trials batched in lock-step against one at a time, and where an
episode's time goes (rendering, physics, policy).

    python benchmarks/bench_eval.py                               # 100 trials, 2 workers (many minutes)
    python benchmarks/bench_eval.py --trials 16 --max-steps 150   # a shorter run
    python benchmarks/bench_eval.py --base runs/usb/base/last.pt --residual runs/usb/res/last.pt

Checkpoints: ``--base`` / ``--residual``; by default the dev run's base (/work/runs/dev/usb/base/last.pt)
if it exists, else an untrained base of the cpu profile's real size, and an untrained cpu-profile residual
(its output layers perturbed, so its correction is not exactly zero). Untrained policies reach no socket:
every trial runs to the step limit, the longest an evaluation's trials can be.

Both evaluations run on the same seeds, one after the other: ``speedup_vs_sequential`` is the wall-time ratio
of ``--seq-trials`` trials one at a time (``batch=1``) over the same trials batched, both in this process (one
worker: a few seeds are a single job of the batched path, which would leave the second worker idle).
``trials_per_job`` is how the ``--trials`` seeds split into the batched path's jobs (``_seed_jobs``), which the
workers share. ``eval_100_trials_s`` is the measured wall time of ``--trials`` batched trials when that is 100,
else it is absent and ``eval_trials_s`` (with ``trials``) says what ran. The share breakdown steps
``--batch`` environments in one process, timing the policy calls, the cameras' rendering and the rest of
the environment step (physics, controller, sensors). The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

DEV_BASE = Path("/work/runs/dev/usb/base/last.pt")


def _checkpoints(args, tmp: str) -> tuple[str, str, str]:
    import torch

    from terdagger.policies import build_policy, save_checkpoint
    from terdagger.training.profiles import policy_config

    torch.manual_seed(0)
    base = args.base or (str(DEV_BASE) if DEV_BASE.is_file() else None)
    note = "trained" if base else "untrained cpu-profile base (real size)"
    if base is None:
        base = str(save_checkpoint(Path(tmp) / "base.pt", build_policy(policy_config("cpu", "base")).model))
    residual = args.residual
    if residual is None:
        res = build_policy(policy_config("cpu", "residual"))
        with torch.no_grad():
            for p in res.model.parameters():
                p.add_(0.01 * torch.randn_like(p))
        residual = str(save_checkpoint(Path(tmp) / "residual.pt", res.model))
        note += ", untrained cpu-profile residual"
    return base, residual, note


def _shares(task: str, base: str, residual: str, batch: int, seeds: list[int], max_steps: int) -> dict:
    """Wall seconds in policy calls, rendering and the rest of env.step over ``seeds`` stepped ``batch`` at a
    time in this process (one thread)."""
    import torch

    from terdagger.experiments.evaluate import make_envs_for, make_runner, run_lockstep
    from terdagger.policies.batched import BatchedRunner

    torch.set_num_threads(1)
    single = make_runner(base, residual)
    envs = make_envs_for(task, single, batch)
    runner = BatchedRunner.from_runner(single, batch)
    spent = {"policy_s": 0.0, "render_s": 0.0, "env_step_s": 0.0}

    def timed(fn, key):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[key] += time.perf_counter() - t0

        return wrapper

    runner.step = timed(runner.step, "policy_s")
    for env in envs:
        env.renderer.render_all = timed(env.renderer.render_all, "render_s")
        env.step = timed(env.step, "env_step_s")
    t0 = time.perf_counter()
    trials = run_lockstep(envs, runner, seeds, max_steps)
    total = time.perf_counter() - t0
    steps = sum(t[3] for t in trials)
    physics = spent["env_step_s"] - spent["render_s"]  # rendering of the step's observation is inside env.step
    return {
        "batch": batch,
        "trials": len(trials),
        "env_steps": steps,
        "wall_s": total,
        "ms_per_env_step": 1e3 * total / steps,
        "share_policy": spent["policy_s"] / total,
        "share_render": spent["render_s"] / total,
        "share_physics": physics / total,
        "share_other": 1.0 - (spent["policy_s"] + spent["env_step_s"]) / total,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="usb")
    ap.add_argument("--base", default=None)
    ap.add_argument("--residual", default=None)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seq-trials", type=int, default=16, help="trials of the one-at-a-time baseline")
    ap.add_argument("--share-trials", type=int, default=8, help="trials of the in-process share breakdown")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=None, help="cap each trial (default: the task's)")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")

    from terdagger.experiments.evaluate import EVAL_SEED0, _seed_jobs, evaluate_policy
    from terdagger.experiments.parallel import shutdown_pools

    with tempfile.TemporaryDirectory() as tmp:
        base, residual, note = _checkpoints(args, tmp)
        kw = dict(workers=args.workers, max_steps=args.max_steps, seed0=EVAL_SEED0)

        def run(batch: int, trials: int, **over) -> tuple[float, object]:
            t0 = time.perf_counter()
            r = evaluate_policy(args.task, base, residual, trials, batch=batch, **{**kw, **over})
            return time.perf_counter() - t0, r

        # start the pool and fill the workers' caches (policies, every slot's environment)
        run(args.batch, 2 * args.workers * args.batch, max_steps=2)
        run(1, args.workers, max_steps=2)
        run(args.batch, args.batch, max_steps=2, workers=1)  # and this process's
        run(1, 1, max_steps=2, workers=1)
        # batching itself, in one process: the batched path's jobs are blocks of JOB_BATCHES * batch seeds
        # (evaluate._seed_jobs, fixed so a trial's batch does not depend on the workers), so a few seeds would be one
        # job on one worker while one-at-a-time trials spread over both
        seq_s, seq = run(1, args.seq_trials, workers=1)
        bat_s, bat = run(args.batch, args.seq_trials, workers=1)
        same = sum(a == b for a, b in zip(seq.terminations, bat.terminations)) / len(seq.terminations)
        full_s, full = run(args.batch, args.trials)
        shutdown_pools()
        shares = {
            f"batch{b}": _shares(args.task, base, residual, b, list(range(EVAL_SEED0, EVAL_SEED0 + n)), args.max_steps)
            for b, n in ((1, max(2, args.share_trials // 4)), (args.batch, args.share_trials))
        }
    out = {
        "task": args.task,
        "checkpoints": note,
        "workers": args.workers,
        "batch": args.batch,
        "max_steps": args.max_steps,
        "trials": args.trials,
        "trials_per_job": [len(j) for j in _seed_jobs(list(range(EVAL_SEED0, EVAL_SEED0 + args.trials)), args.batch)],
        "eval_trials_s": full_s,
        "mean_steps": sum(full.steps) / len(full.steps),
        "seq_trials": args.seq_trials,
        "sequential_s": seq_s,
        "batched_s": bat_s,
        "speedup_vs_sequential": seq_s / bat_s,
        "same_termination_frac": same,
        "terminations": {t: full.terminations.count(t) for t in sorted(set(full.terminations))},
        "shares": shares,
        "load_avg_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }
    if args.trials == 100:
        out["eval_100_trials_s"] = full_s
    print(json.dumps(out))


if __name__ == "__main__":
    main()
