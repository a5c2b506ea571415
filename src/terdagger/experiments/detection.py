"""Detector evaluation (the paper's Tables 2 and 3): roll out a base policy, score every detector, choose
thresholds at 100 % recall of failures, report precision / recall, plus a split-half estimate.

Scores per policy step ``t`` (steps where a score is not defined yet count as 0):
* ``force``    ``||F_hat_t - F_t||_1``, the base policy's predicted wrench for now vs the measured one;
* ``position`` ``||p_hat_t - p_t||_2``, the base target for now vs the measured TCP position [m];
* ``kl``       KL(q(z | x_{t-n}, A_{t-n:t}, F_{t-n+1:t+1}) || N(0, I)): the paper leaves the test-time input of
  the CVAE encoder open; we feed it what was actually executed and measured over the last n steps (the
  encoder's training input is the same window, in the future direction), so the score asks "was the last
  chunk of behaviour like the demonstrations?";
* ``recon``    the mean position distance between that executed window and its reconstruction through the
  encoder (z = posterior mean) and the decoder conditioned on the observation at t - n [m].
``kl`` and ``recon`` are computed every ``stride`` steps (held in between) and need n = chunk steps of history.

Beyond the paper, the detectors that the DAgger loop can use instead (``terdagger.detect``), with thresholds chosen
by outcome (the trusted-reproduction definitions, :func:`terdagger.detect.metrics.outcome_report`):
* ``force_stalled`` the force error averaged over 5 steps while the depth stalls, at 100 % recall of jams (times
  ``margin``);
* ``stall``        seconds without progress in depth out of contact, at 100 % recall of the timeouts that never
  touched anything (times ``margin``);
* ``force_stalled+stall`` an alarm from either.

The environment is injected: ``detect_eval`` rolls out on simulated ``InsertionEnv`` seeds (in worker processes),
or on the environment it is given, e.g. a real cell's ``CellEnv`` (``terdagger robot detect-eval``), one episode
after the other, with the same scores, thresholds and files. The outcome of an episode
(:func:`terdagger.detect.metrics.episode_outcome`) comes from its termination and measured wrench: in simulation
from the privileged success and the environment's jam rule; on the cell success and failure are the person's
marks, ``jam`` is the cell's own jam rule on the measured (tared) wrench, and a failure the person marked counts
as a timeout does (``timeout_contact`` if the measured force ever passed ``CONTACT_N``, else
``timeout_no_contact``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from terdagger.detect import (
    check_detector_threshold,
    choose_threshold,
    evaluate_detectors,
    kl_to_standard_normal,
    no_progress_seconds,
    stalled_force,
)
from terdagger.detect.detectors import CONTACT_N, STALL_PROGRESS_M, STALLED_DESCENT_M, STALLED_WINDOW
from terdagger.detect.metrics import OUTCOMES, episode_outcome, flag_report, outcome_report
from terdagger.errors import UsageError, one_line
from terdagger.experiments.evaluate import EVAL_SEED0, make_env_for, make_runner
from terdagger.experiments.parallel import parallel_map
from terdagger.seeds import check_unsealed

DETECTOR_NAMES = ("kl", "recon", "position", "force")  # the paper's Tables 2 and 3
OUTCOME_DETECTORS = {"force_stalled": ("jam",), "stall": ("timeout_no_contact",)}  # name -> the outcomes it must catch
FPS = 50.0
THRESHOLD_MARGIN = 0.9  # the outcome detectors' threshold: this times the 100 %-recall one on the dev episodes
# (chosen on two halves of 100 dev episodes of the usb base: the largest round margin below 1 with no false alarm of
# force_stalled on either half, 10 % below the smallest jam maximum for seeds not seen; docs/detection.md)


def score_rollout(policy, r, stride: int = 5) -> dict[str, np.ndarray]:
    """All four score traces ``(T,)`` of a recorded rollout ``r`` (see the module docstring)."""
    A = r.arrays
    T = r.steps
    force = np.nan_to_num(np.abs(A["pred_wrench"] - A["ee_wrench"]).sum(axis=1), nan=0.0)
    position = np.linalg.norm(A["pred_pose"][:, :3] - A["ee_pose"][:, :3], axis=1)
    position[0] = 0.0  # no prediction before the first action
    kl = np.zeros(T)
    recon = np.zeros(T)
    n = policy.chunk_size
    last_kl = last_rec = 0.0
    for t in range(T):
        if t >= n and (t - n) % stride == 0:
            s = t - n
            obs = {k: A[k][s] for k in ("front", "wrist", "ee_pose", "ee_wrench")}
            actions = A["action"][s:t]
            wrenches = A["ee_wrench"][s + 1 : t + 1]
            mu, logvar = policy.posterior(obs, actions, wrenches)
            last_kl = kl_to_standard_normal(mu, logvar)
            rec = policy.reconstruct(obs, actions, wrenches)
            last_rec = float(np.mean(np.linalg.norm(rec[:, :3] - actions[:, :3], axis=1)))
        kl[t], recon[t] = last_kl, last_rec
    z_m = A["ee_pose"][:, 2]
    stalled = stalled_force(force, z_m, STALLED_WINDOW, STALLED_DESCENT_M)
    stall = no_progress_seconds(z_m, np.linalg.norm(A["ee_wrench"][:, :3], axis=1), FPS, STALL_PROGRESS_M, CONTACT_N)
    return {"kl": kl, "recon": recon, "position": position, "force": force, "force_stalled": stalled, "stall": stall}


def detection_episode(env, runner, seed: int, stride: int = 5, max_steps: int | None = None) -> dict:
    """One detect-eval episode of ``runner`` (a ``ResidualRunner``, base alone) on ``env`` (an ``InsertionEnv`` or a
    ``CellEnv``): its result, outcome, the score traces and what the environment logs (``episode_log``)."""
    from terdagger.runtime import run_policy

    r = run_policy(env, runner, seed, record_images=True, max_steps=max_steps)
    traces = score_rollout(runner.base.policy, r, stride)
    return {
        "seed": seed,
        "success": bool(r.success),
        "termination": str(r.termination),
        "outcome": episode_outcome(r.success, str(r.termination), r.arrays["ee_wrench"]),
        "steps": int(r.steps),
        "traces": {k: v.tolist() for k, v in traces.items()},
        **env.episode_log(),
    }


def _det_trial(args) -> dict:
    task, policy_path, seed, stride, threads, max_steps = args
    import torch

    torch.set_num_threads(threads)
    runner = make_runner(policy_path, None)
    return detection_episode(make_env_for(task, runner), runner, seed, stride, max_steps)


def run_detection_episodes(
    task: str,
    policy: str | Path,
    episodes: int,
    seed0: int = EVAL_SEED0,
    stride: int = 5,
    workers: int = 1,
    threads: int = 1,
    progress=None,
    max_steps: int | None = None,
    backend: str = "process",
    sealed: bool = False,
    env=None,
    runner=None,
) -> list[dict]:
    """The episodes of seeds ``seed0 ..``: on simulated ``task`` seeds in ``workers`` processes, or, with ``env``,
    one after the other on it with ``runner`` (default: the policy's)."""
    check_unsealed(range(seed0, seed0 + episodes), sealed)
    if env is not None:
        runner = runner or make_runner(str(policy), None)
        out = []
        for i in range(episodes):
            out.append(detection_episode(env, runner, seed0 + i, stride, max_steps))
            if progress:
                progress()
        return out
    jobs = [(task, str(policy), seed0 + i, stride, threads, max_steps) for i in range(episodes)]
    out = []
    for res in parallel_map(_det_trial, jobs, workers, backend):
        out.append(res)
        if progress:
            progress()
    return out


def summarise(task: str, episodes: list[dict], fps: float = 50.0, seed: int = 0) -> dict:
    """Table 2 (precision / recall at the 100 %-recall threshold on all episodes) and Table 3 (thresholds),
    plus split-half precision / recall, false alarms per successful episode and lead times."""
    failed = np.array([not e["success"] for e in episodes])
    traces = {d: [np.asarray(e["traces"][d]) for e in episodes] for d in DETECTOR_NAMES}
    maxima = {d: np.array([t.max() for t in traces[d]]) for d in DETECTOR_NAMES}
    result: dict[str, Any] = {"task": task, "episodes": len(episodes), "failures": int(failed.sum()), "detectors": {}}
    if not failed.any() or failed.all():
        result["note"] = (
            "all episodes succeeded" if not failed.any() else "all episodes failed"
        ) + ": the 100 %-recall threshold is undefined or trivial; no table"
        return result
    failure_steps = [e["steps"] - 1 if not e["success"] else None for e in episodes]
    split = evaluate_detectors(traces, failed, failure_steps, fps, seed)
    for d in DETECTOR_NAMES:
        ch = choose_threshold(maxima[d], failed)
        rep = split[d]
        leads = rep.lead_times_s[np.isfinite(rep.lead_times_s)]
        result["detectors"][d] = {
            "threshold": ch.threshold,
            "precision": ch.confusion.precision,
            "recall": ch.confusion.recall,
            "tp": ch.confusion.tp,
            "fp": ch.confusion.fp,
            "fn": ch.confusion.fn,
            "tn": ch.confusion.tn,
            "note": ch.note,
            "split": {
                "threshold": rep.threshold,
                "precision": rep.evaluation.precision,
                "recall": rep.evaluation.recall,
                "false_alarms_per_success": rep.false_alarms_per_success,
                "lead_time_s_median": float(np.median(leads)) if leads.size else None,
                "missed_failures": int(np.sum(~np.isfinite(rep.lead_times_s))),
            },
        }
    result["by_outcome"] = outcome_detectors(episodes)
    for name, rep in result["by_outcome"].items():
        if name in OUTCOME_DETECTORS and rep.get("threshold") is not None:
            result["detectors"][name] = {"threshold": rep["threshold"]}
    return result


def outcome_detectors(episodes: list[dict], margin: float = THRESHOLD_MARGIN) -> dict:
    """The outcome detectors' thresholds (100 % recall of the outcomes each must catch, times ``margin``) and
    what each, and their union, flags on ``episodes`` by the trusted-reproduction definitions."""
    outs = [e.get("outcome") or OUTCOMES[-1] for e in episodes]
    out: dict = {}
    flagged_any = np.zeros(len(episodes), bool)
    for name, positives in OUTCOME_DETECTORS.items():
        if not all(name in e["traces"] for e in episodes):  # (episodes recorded before these detectors)
            continue
        maxima = np.array([max(e["traces"][name], default=0.0) for e in episodes])
        rep = flag_report(maxima, outs, positives, margin)
        if rep["threshold"] is not None:
            flagged_any |= maxima > rep["threshold"]
            rep = {"margin": margin, "catches": list(positives), **rep}
        out[name] = rep
    if all(name in out and out[name].get("threshold") is not None for name in OUTCOME_DETECTORS):
        failures = tuple(k for k in OUTCOMES if k != "success")
        out["+".join(OUTCOME_DETECTORS)] = outcome_report(flagged_any, outs, failures)
    return out


TEST_DETECTORS = {  # name -> the failures whose recall is reported (the trusted-reproduction definitions)
    "force": ("jam",),
    "force_stalled": ("jam",),
    "stall": ("timeout_no_contact",),
    "force_stalled+stall": ("jam", "timeout_no_contact"),
}


def detection_at(episodes: list[dict], thresholds: dict[str, float | None]) -> dict:
    """The detectors on ``episodes`` (base rollouts without intervention, e.g. on test seeds) at ``thresholds``
    chosen elsewhere (dev episodes), by the trusted-reproduction definitions (:func:`outcome_report`): an episode
    is alarmed when its score passed the threshold before it ended (its trace ends at the termination);
    precision = alarmed failures / alarmed episodes; recall of the failures each detector is for (``force`` and
    ``force_stalled``: jams; ``stall``: timeouts that never touched anything; the combined detector: both); false
    alarms per episode that succeeded. ``failure_recall``: of every failure. A detector without a threshold or
    without traces is left out."""
    outs = [e.get("outcome") or OUTCOMES[-1] for e in episodes]
    failures = tuple(k for k in OUTCOMES if k != "success")
    flags: dict[str, np.ndarray] = {}
    for name in ("force", *OUTCOME_DETECTORS):
        c = thresholds.get(name)
        if c is not None and all(name in e["traces"] for e in episodes):
            flags[name] = np.array([max(e["traces"][name], default=0.0) > c for e in episodes])
    if all(n in flags for n in OUTCOME_DETECTORS):
        flags["+".join(OUTCOME_DETECTORS)] = np.logical_or.reduce([flags[n] for n in OUTCOME_DETECTORS])
    out: dict = {"episodes": len(episodes), "by_outcome": {k: outs.count(k) for k in OUTCOMES if k in outs}}
    for name, flagged in flags.items():
        rep = outcome_report(flagged, outs, TEST_DETECTORS[name])
        rep["failure_recall"] = outcome_report(flagged, outs, failures)["recall"]
        out[name] = {"threshold": thresholds.get(name), "catches": list(TEST_DETECTORS[name]), **rep}
    return out


def markdown(summary: dict) -> str:
    t = summary["task"]
    lines = [f"## Failure detection, {t} ({summary['episodes']} episodes, {summary['failures']} failures)", ""]
    if "note" in summary:
        return "\n".join(lines + [summary["note"], ""])
    D = summary["detectors"]
    names = {
        "kl": "KL loss",
        "recon": "Reconstruction loss",
        "position": "Position prediction error",
        "force": "Force prediction error (ours)",
    }
    lines += [
        "Table 2 (threshold chosen on all episodes at 100 % recall of failures):",
        "",
        "| metric | " + " | ".join(names[d] for d in DETECTOR_NAMES) + " |",
        "|---|" + "---|" * len(DETECTOR_NAMES),
        "| precision [%] | " + " | ".join(f"{100 * D[d]['precision']:.0f}" for d in DETECTOR_NAMES) + " |",
        "| recall [%] | " + " | ".join(f"{100 * D[d]['recall']:.0f}" for d in DETECTOR_NAMES) + " |",
        "",
        "Table 3 (thresholds):",
        "",
        "| KL | Recon. [m] | Pos. [m] | Force [N+Nm] |",
        "|---|---|---|---|",
        "| " + " | ".join(f"{D[d]['threshold']:.4g}" for d in DETECTOR_NAMES) + " |",
        "",
        "Beyond the paper: threshold chosen on one half, measured on the other:",
        "",
        "| detector | precision [%] | recall [%] | false alarms / success | median lead time [s] |",
        "|---|---|---|---|---|",
    ]
    for d in DETECTOR_NAMES:
        s = D[d]["split"]
        p = "n/a" if s["precision"] != s["precision"] else f"{100 * s['precision']:.0f}"
        lead = "n/a" if s["lead_time_s_median"] is None else f"{s['lead_time_s_median']:.2f}"
        lines.append(f"| {names[d]} | {p} | {100 * s['recall']:.0f} | {s['false_alarms_per_success']:.2f} | {lead} |")
    by = summary.get("by_outcome")
    if by:
        counts: dict = next(iter(v["episodes_by_outcome"] for v in by.values() if "episodes_by_outcome" in v), {})
        lines += [
            "",
            "Beyond the paper, by outcome (" + ", ".join(f"{k} {n}" for k, n in counts.items()) + "): precision = "
            "alarmed failures / alarmed episodes, recall of the outcomes each detector must catch, false alarms per "
            "episode",
            "",
            "| detector | catches | threshold | precision [%] | recall [%] | false alarms / success |",
            "|---|---|---|---|---|---|",
        ]
        for name, r in by.items():
            if "alarmed" not in r:
                lines.append(f"| {name} | {r.get('note', '')} | | | | |")
                continue
            c = "" if r.get("threshold") is None else f"{r['threshold']:.4g}"
            catches = "/".join(r.get("catches", ["all failures"]))
            prec = "n/a" if r["precision"] is None else f"{100 * r['precision']:.0f}"
            rec = "n/a" if r["recall"] is None else f"{100 * r['recall']:.0f}"
            fa = "n/a" if r["false_alarms_per_success"] is None else f"{r['false_alarms_per_success']:.2f}"
            lines.append(f"| {name} | {catches} | {c} | {prec} | {rec} | {fa} |")
    return "\n".join(lines + [""])


def plot_traces(episodes: list[dict], summary: dict, path: Path, fps: float = 50.0) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
    for ax, d in zip(axes, DETECTOR_NAMES):
        for e in episodes:
            tr = np.asarray(e["traces"][d])
            ax.plot(np.arange(tr.size) / fps, tr, color="#c0392b" if not e["success"] else "#27ae60", lw=0.8, alpha=0.6)
        c = summary.get("detectors", {}).get(d, {}).get("threshold")
        if c is not None:
            ax.axhline(c, color="k", ls="--", lw=1)
        ax.set_title(d)
        ax.set_xlabel("time [s]")
    axes[0].plot([], [], color="#c0392b", label="failed")
    axes[0].plot([], [], color="#27ae60", label="succeeded")
    axes[0].plot([], [], color="k", ls="--", label="threshold")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"detector scores, {summary['task']}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def save_thresholds(policy_path: str | Path, task: str, summary: dict) -> Path:
    """Merge this task's thresholds into ``thresholds.json`` beside the checkpoint (read by the DAgger loop)."""
    path = Path(policy_path).parent / "thresholds.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data[task] = {d: v["threshold"] for d, v in summary.get("detectors", {}).items()}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)
    return path


def load_threshold(policy_path: str | Path, task: str, detector: str = "force") -> float:
    path = Path(policy_path).parent / "thresholds.json"
    if not path.exists():
        raise FileNotFoundError(f"no thresholds beside {policy_path}: run `terdagger detect-eval` first")
    data = json.loads(path.read_text())
    if task not in data or detector not in data[task]:
        raise KeyError(f"{path} has no {detector!r} threshold for task {task!r} (has: {data})")
    return float(data[task][detector])


def detector_thresholds(
    policy_path: str | Path, task: str, detector: str, threshold: float | None = None
) -> dict[str, float]:
    """The thresholds of an online detector (``terdagger.detect.ONLINE_DETECTORS``; ``a+b``: each member's), by
    member name: from thresholds.json beside the policy (``detect-eval``), or ``threshold`` for the paper's
    ``force`` detector alone. Raises ValueError (``threshold`` for another detector), FileNotFoundError, KeyError."""
    check_detector_threshold(detector, threshold)
    if threshold is not None:
        return {"force": float(threshold)}
    return {name: load_threshold(policy_path, task, name) for name in detector.split("+")}


def resolve_thresholds(policy_path: str | Path, task: str, detector: str, threshold: float | None) -> dict[str, float]:
    """:func:`detector_thresholds` for a command line: a missing thresholds.json or threshold, or a bad option,
    is a one-line :class:`~terdagger.errors.UsageError` saying what to run or pass."""
    try:
        return detector_thresholds(policy_path, task, detector, threshold)
    except (FileNotFoundError, KeyError) as exc:
        raise UsageError(
            f"{one_line(exc)}: run `terdagger detect-eval --task {task}` with this policy, or pass "
            "--detector force --threshold C"
        ) from None
    except ValueError as exc:
        raise UsageError(one_line(exc)) from None


def detect_eval(
    task: str,
    policy: str | Path,
    episodes: int,
    out: Path,
    seed0: int = EVAL_SEED0,
    stride: int = 5,
    workers: int = 1,
    threads: int = 1,
    console=None,
    max_steps: int | None = None,
    backend: str = "process",
    sealed: bool = False,
    env=None,
    runner=None,
) -> dict:
    """Tables 2 and 3 and the thresholds of ``policy`` on ``episodes`` rollouts: in simulation (``task``'s
    ``InsertionEnv``), or on ``env`` with ``runner`` (a real cell, see the module docstring). Writes
    ``out/detection_TASK.{json,md,png}`` and merges the thresholds into ``thresholds.json`` beside the policy."""
    from rich.console import Console

    from terdagger.progress import progress_bar

    console = console or Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with progress_bar(console, f"detect-eval {task}", episodes) as advance:
        eps = run_detection_episodes(
            task, policy, episodes, seed0, stride, workers, threads, advance, max_steps, backend, sealed, env, runner
        )
    summary = summarise(task, eps)
    (out / f"detection_{task}.json").write_text(json.dumps({"summary": summary, "episodes": eps}))
    (out / f"detection_{task}.md").write_text(markdown(summary))
    plot_traces(eps, summary, out / f"detection_{task}.png")
    if summary.get("detectors"):
        save_thresholds(policy, task, summary)
    console.print(markdown(summary))
    return summary
