"""``terdagger reproduce``: the paper's simulation experiments under the trusted protocol, as a declared stage graph.

Per task: 100 demonstrations; per training seed k (two by default) a base policy, ACT and FILIC trained on them;
the detector's thresholds from dev-seed episodes (``detection.detect_eval``); 50 TER-DAgger corrections (the
online detector on base k), the residual; Finetune and Retrain on X_correct of those corrections; 50 HG-DAgger
takeovers (the privileged oracle), the base fine-tuned on them (Table 1) and on them plus the demonstrations
(aggregated). Every cell is evaluated once on the sealed test range (``terdagger.seeds``, 100 trials per cell
and training seed), logged to the sealed-evaluation log. On training seed 0 only: the budget table (rounds 2..R
of 50 corrections each: TER-DAgger's DAgger rounds, HG-DAgger aggregated over its rounds, Finetune and Retrain on
all corrections so far), Tables 5 and 6 (the ablation tasks' residual variants), the videos (dev seeds).

:func:`build_graph` declares the stages (``experiments.stages.Stage``), ``experiments.schedule.run_graph`` runs
what is not done on ``jobs`` processes, :func:`build_summary` reads the cells back from the ledger and
``experiments.report`` renders the report. docs/reproduce.md has the protocol and how to resume.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from terdagger.editing import REGIONS
from terdagger.errors import UsageError
from terdagger.experiments.config import (
    HG_AGGREGATED,
    METHODS,
    RUNNABLE,
    SUPPLEMENTARY,
    TER_PAPER_HEAD,
    ReproduceConfig,
)
from terdagger.experiments.dagger import DAGGER_SEED0, residual_tag
from terdagger.experiments.ledger import Ledger, check_simulator, read_ledger
from terdagger.experiments.stages import Graph, Stage, StageContext, Status, migrate
from terdagger.experiments.tuning import copy_chosen, select_candidate
from terdagger.seeds import (
    DEMO_SEED0,
    DEV_SEED0,
    ROLLOUT_SEED0,
    ROUND_SEED_STRIDE,
    TEST_RANGE_STRIDE,
    TEST_SEED0,
    sealed_seeds,
)

SUMMARY_VERSION = 2
SUBSET_NAMES = {
    ("pre", "transition"): "Transition",
    ("pre", "human"): "Demonstration",
    ("pre", "post"): "Post-editing",
    ("pre", "transition", "human"): "Transition + Demonstration",
    ("pre", "transition", "post"): "Transition + Post-editing",
    ("pre", "human", "post"): "Demonstration + Post-editing",
    ("pre", "transition", "human", "post"): "TER-DAgger",
}
PAPER_REAL_ONLY = "paper: real only"  # three_pin: the paper has no simulated result (real: 82 %)
PAPER = {
    "table1": {
        "usb": {"ACT": 0.26, "FILIC": 0.20, "HG-DAgger": 0.50, "Retrain": 0.48, "Finetune": 0.68, "TER-DAgger": 0.90},
        "two_pin": {
            "ACT": 0.22,
            "FILIC": 0.30,
            "HG-DAgger": 0.44,
            "Retrain": 0.56,
            "Finetune": 0.54,
            "TER-DAgger": 0.96,
        },
        "three_pin": PAPER_REAL_ONLY,
    },
    "table4": {
        "usb": {"ACT": 0.26, "Base": 0.34},
        "two_pin": {"ACT": 0.22, "Base": 0.28},
        "three_pin": PAPER_REAL_ONLY,
    },
    "table5": {
        "two_pin": {
            "Base Policy": 0.28,
            "Transition": 0.32,
            "Demonstration": 0.34,
            "Post-editing": 0.66,
            "Transition + Demonstration": 0.42,
            "Transition + Post-editing": 0.56,
            "Demonstration + Post-editing": 0.92,
            "TER-DAgger": 0.96,
        }
    },
    "table6": {"two_pin": {"10": 0.94, "20": 0.96, "30": 0.88, "40": 0.80}},
}
FULL = REGIONS  # the paper's four regions: the full TER-DAgger residual
BUDGET_METHODS = ("TER-DAgger", HG_AGGREGATED, "Finetune", "Retrain")  # the budget table's rows
_TUNED_BY = {HG_AGGREGATED: "HG-DAgger"}  # rows that take another row's tuning choice (experiments.tuning)
_CORRECTIONS_OF = {  # whose collection a Table 1 method learns from
    "TER-DAgger": "TER-DAgger",
    TER_PAPER_HEAD: "TER-DAgger",
    "Finetune": "TER-DAgger",
    "Retrain": "TER-DAgger",
    "HG-DAgger": "HG-DAgger",
    HG_AGGREGATED: "HG-DAgger",
}
BASELINES = ("Base", "ACT", "FILIC", "HG-DAgger", "Retrain", "Finetune", *SUPPLEMENTARY)  # McNemar against TER


# ---------------------------------------------------------------------------------------------------- stage functions
# Each is ``fn(ctx, params, inputs, outputs) -> dict`` (experiments.stages): inputs by role, outputs as paths.


def _demos(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    from terdagger.collect import collect
    from terdagger.experiments.positions import demos_by_socket_y

    store = collect(p["task"], p["demos"], outputs[0], "base", tuple(p["image_hw"]), seed=p["seed0"])
    return {"path": str(store.path), "by_socket_y": demos_by_socket_y(p["task"], store.path)}


def _epoch_seconds(checkpoint: str | Path) -> float | None:
    """The summed epoch times in ``metrics.csv`` beside a checkpoint: unlike a wall time, it counts the epochs of
    every run, resumed ones included (validation and checkpoints excluded). None: no metrics."""
    import csv

    metrics = Path(checkpoint).parent / "metrics.csv"
    if not metrics.exists():
        return None
    with open(metrics, newline="") as f:
        return float(sum(float(r["epoch_s"]) for r in csv.DictReader(f) if r.get("epoch_s")))


def _train(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    """A training; with a ``choice`` input (``experiments.tuning``) the epochs, learning rate and residual head
    the method's dev-seed tuning chose."""
    from terdagger.experiments.dagger import train_or_resume
    from terdagger.training.profiles import train_defaults

    init = inputs["init"][0]["path"] if "init" in inputs else None
    epochs, lr_scale, overrides = p["epochs"], p.get("lr_scale", 1.0), dict(p["overrides"] or {})
    if "choice" in inputs:
        choice = inputs["choice"][0]["choice"]
        epochs, lr_scale = choice["epochs"], choice.get("lr_scale", 1.0)
        if "head" in choice:
            overrides["head"] = choice["head"]
    ckpt = train_or_resume(
        p["profile"],
        p["kind"],
        [d["path"] for d in inputs["data"]],
        outputs[0].parent,
        init=init,
        epochs=epochs,
        overrides=overrides or None,
        threads=ctx.threads,
        progress=False,
        seed=p["seed"],
        lr=None if lr_scale == 1.0 else lr_scale * train_defaults(p["profile"], p["kind"]).lr,
        checkpoint_every=p.get("checkpoint_every"),
    )
    return {"path": str(ckpt), "epoch_seconds": _epoch_seconds(ckpt)}


def _detect(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    """The detectors on dev-seed base rollouts (``detection.detect_eval``): their thresholds, never from test
    seeds. ``force_threshold``: the force detector's 100 %-recall threshold, or, where the episodes hold no
    failure or no success, a threshold above every force score seen (alarm only beyond them)."""
    from rich.console import Console

    from terdagger.experiments.detection import detect_eval

    out = ctx.results / "detection" / f"s{p['seed']}"
    summary = detect_eval(
        p["task"],
        inputs["policy"][0]["path"],
        p["episodes"],
        out,
        seed0=p["seed0"],
        workers=ctx.workers,
        threads=ctx.threads,
        console=Console(quiet=True),
        max_steps=p["max_steps"],
        backend=ctx.backend,
    )
    force = summary.get("detectors", {}).get("force", {}).get("threshold")
    note = None
    if force is None:
        episodes = json.loads((out / f"detection_{p['task']}.json").read_text())["episodes"]
        force = float(max(max(e["traces"]["force"]) for e in episodes))
        note = f"{summary.get('note')}; the force threshold fell back to the largest score seen, {force:.4g}"
    return json.loads(json.dumps({"summary": summary, "force_threshold": force, "note": note}, default=float))


def _test_detection(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    """The detectors on the base's own rollouts of the sealed test seeds (no intervention), at the thresholds the
    dev episodes gave (``inputs["detect"]``): ``detection.detection_at``. Logged as one evaluation on test seeds
    (the base's rollouts here run one environment at a time, so their outcomes can differ from the Base cell's
    batched ones in a few trials)."""
    from terdagger.experiments.detection import OUTCOME_DETECTORS, detection_at, run_detection_episodes
    from terdagger.experiments.sealed import configuration_id

    dev = inputs["detect"][0]
    found = dev["summary"].get("detectors", {})
    thresholds = {"force": dev["force_threshold"], **{n: found.get(n, {}).get("threshold") for n in OUTCOME_DETECTORS}}
    policy = inputs["policy"][0]["path"]
    seed0 = sealed_seeds(p["trials"], p["test_range"])[0] if p["sealed"] else DEV_SEED0
    episodes = run_detection_episodes(
        p["task"], policy, p["trials"], seed0, workers=ctx.workers, threads=1, max_steps=p["max_steps"],
        backend=ctx.backend, sealed=p["sealed"],
    )  # fmt: skip
    report = detection_at(episodes, thresholds)
    out = {
        "seeds": [e["seed"] for e in episodes],
        "outcomes": [e["outcome"] for e in episodes],
        "thresholds": thresholds,
        "detectors": {k: v for k, v in report.items() if k not in ("episodes", "by_outcome")},
        "by_outcome": report["by_outcome"],
    }
    if p["sealed"]:
        conf = configuration_id(policy, [], {"max_steps": p["max_steps"], "detectors": thresholds})
        out["configuration"] = _log_test_evaluation(
            ctx, p, conf, out["seeds"], [o == "success" for o in out["outcomes"]]
        )
    return json.loads(json.dumps(out, default=float))


def _intervention_stats(store_path: str | Path) -> dict:
    """How a collection went (``dagger.rollout_stats``: rollouts, answered interventions, false alarms), its
    stored corrections, and the human's takeover time: the steps under human control / fps [s]."""
    from terdagger.data import EpisodeStore
    from terdagger.experiments.dagger import rollout_stats

    stats = rollout_stats(store_path)
    with EpisodeStore.open(store_path, verify=False) as store:
        flags = np.asarray(store.array("intervention")[:], dtype=bool)
        stats["corrections"] = len(store)
        stats["human_s"] = float(flags.sum()) / float(store.meta.get("fps", 50))
    return stats


def _corrections(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    from terdagger.experiments.dagger import CollectConfig, collect_corrections
    from terdagger.experiments.detection import save_thresholds

    base = inputs["policy"][0]["path"]
    residual = [r["path"] for r in inputs.get("residual", [])]
    threshold = None
    if p["trigger"] == "force":
        det = inputs["detect"][0]
        save_thresholds(base, p["task"], det["summary"])  # beside the base, also when it was made again
        if p["detector"] == "force":
            threshold = det["force_threshold"]
        else:
            have = det["summary"].get("detectors", {})
            missing = [d for d in p["detector"].split("+") if have.get(d, {}).get("threshold") is None]
            if missing:
                raise UsageError(
                    f"{p['task']}: detector {p['detector']!r} needs thresholds for {missing}, which the dev "
                    f"episodes did not give (no episode of the outcome they catch): use another --detector"
                )
    collect_corrections(
        CollectConfig(
            p["task"],
            base,
            str(outputs[0]),
            p["corrections"],
            p["trigger"],
            threshold,
            detector=p["detector"] if p["trigger"] == "force" else "force",
            seed0=p["seed0"],
            residual=(residual[0] if len(residual) == 1 else residual) or None,
        )
    )
    return {"path": str(outputs[0]), "interventions": _intervention_stats(outputs[0])}


def _residual_data(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    from terdagger.experiments.dagger import build_residual_store

    store = build_residual_store(inputs["corrections"][0]["path"], outputs[0], p["n_points"], tuple(p["regions"]))
    return {"path": str(store.path)}


def _xcorrect(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    from terdagger.experiments.dagger import build_corrected_store

    return {"path": str(build_corrected_store(inputs["corrections"][0]["path"], outputs[0], p["n_points"]).path)}


def _takeovers(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    from terdagger.experiments.dagger import build_takeover_store

    start = inputs["choice"][0]["choice"]["takeover_from"] if "choice" in inputs else p.get("takeover_from", "start")
    return {"path": str(build_takeover_store(inputs["corrections"][0]["path"], outputs[0], start).path)}


def _evaluate(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    """One cell for one training seed: ``trials`` trials on the sealed test range (logged to the sealed log and
    the ledger: the report counts them per cell), or on dev seeds (``eval_on="dev"``, nothing sealed)."""
    from terdagger.experiments.evaluate import evaluate_policy
    from terdagger.experiments.sealed import configuration_id
    from terdagger.experiments.tuning import epoch_checkpoint

    policy = inputs["policy"][0]["path"]
    residual = [r["path"] for r in inputs.get("residual", [])]
    if p.get("checkpoint_epoch"):  # a tuning candidate: the run's checkpoint after that many epochs
        if p["tuned_role"] == "residual":
            residual = [str(epoch_checkpoint(residual[0], p["checkpoint_epoch"]))]
        else:
            policy = str(epoch_checkpoint(policy, p["checkpoint_epoch"]))
    seed0 = sealed_seeds(p["trials"], p["test_range"])[0] if p["sealed"] else DEV_SEED0
    ev = evaluate_policy(
        p["task"],
        policy,
        residual or None,
        p["trials"],
        seed0=seed0,
        workers=ctx.workers,
        # one torch thread, as `terdagger eval` rolls out: another count changes the policies' floats, and a
        # published checkpoint's evaluation must give the cell's per-trial outcomes (docs/reproduce.md)
        threads=1,
        max_steps=p["max_steps"],
        backend=ctx.backend,
        sealed=p["sealed"],
        batch=p["batch"],
    )
    out = ev.to_json()
    if p["sealed"]:
        # the options as `terdagger eval --sealed` names them: the same configuration gets the same id
        conf = configuration_id(policy, residual, {"max_steps": p["max_steps"], "seam_blend_steps": 0})
        out["configuration"] = _log_test_evaluation(ctx, p, conf, ev.seeds, ev.success)
    return json.loads(json.dumps(out, default=float))


def _log_test_evaluation(ctx: StageContext, p: dict, conf: str, seeds: list[int], success: list[bool]) -> str:
    """Record stage ``p["stage"]``'s evaluation of configuration ``conf`` on test seeds: in the sealed log and the
    ledger (the report counts them per configuration). Returns ``conf``."""
    from terdagger.experiments.sealed import log_sealed

    assert ctx.sealed_log is not None  # (reproduce's context() sets it)
    entry = log_sealed(
        ctx.sealed_log,
        task=p["task"],
        configuration=conf,
        seeds=seeds,
        success=success,
        by="terdagger reproduce",
        label=p["stage"],
    )
    Ledger(ctx.ledger).record_test_evaluation({**entry, "stage": p["stage"]})
    return conf


def _publish(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    """Training seed 0's base and TER-DAgger residual of a task as a published folder (weights only,
    ``policies.published``) under ``RESULTS/checkpoints/PROFILE/TASK``, with the test evaluations of Base and
    TER-DAgger beside it (``test_eval_<method>.json``, the format of ``terdagger eval --out``): the files carry
    the same fingerprints as the checkpoints, so they are the same configurations, and an evaluation of the folder
    on those seeds gives the same per-trial outcomes (``terdagger compare`` shows it)."""
    from terdagger.data._fs import write_json_atomic
    from terdagger.experiments.ledger import fingerprint
    from terdagger.policies.published import publish

    out = ctx.results.parent / "checkpoints" / ctx.results.name / p["task"]
    base, residual = inputs["policy"][0]["path"], inputs["residual"][0]["path"]
    folder = publish(out, base, (residual,), dtype=p["dtype"], overwrite=True)
    files = {}
    for src, dst in zip((base, residual), (folder.base, *folder.residuals), strict=True):
        files[dst.name] = fingerprint(dst)
        if p["dtype"] == "float32" and fingerprint(src) != files[dst.name]:
            raise RuntimeError(f"{dst}: its weights differ from {src}'s")
    for role, method in (("base_eval", "Base"), ("ter_eval", "TER-DAgger")):
        write_json_atomic(out / f"test_eval_{method}.json", inputs[role][0], indent=1)
    return {"path": str(out), "files": files}


def _videos(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    """One success and one failure of a method, filmed on dev seeds (never test seeds), up to ``tries``."""
    from terdagger.experiments.evaluate import make_env_for, make_runner
    from terdagger.runtime import run_policy
    from terdagger.video import write_video

    residual = [r["path"] for r in inputs.get("residual", [])]
    runner = make_runner(inputs["policy"][0]["path"], (residual[0] if len(residual) == 1 else residual) or None)
    env = make_env_for(p["task"], runner)
    out, written = ctx.results / "videos", {}
    for seed in range(DEV_SEED0, DEV_SEED0 + p["tries"]):
        r = run_policy(env, runner, seed, record_images=True, max_steps=p["max_steps"])
        label = "success" if r.success else "failure"
        if label not in written:
            frames = list(np.concatenate([r.arrays["front"], r.arrays["wrist"]], axis=2))
            name = f"{p['task']}_{p['method']}_{label}.mp4"
            written[label] = {"file": str(write_video(out / name, frames)), "seed": seed}
        if len(written) == 2:
            break
    return written


# ---------------------------------------------------------------------------------------------------------- the graph


class _Builder:
    """Declares one reproduction's stages (``build_graph``)."""

    def __init__(self, cfg: ReproduceConfig) -> None:
        from terdagger.training.profiles import policy_config

        self.cfg = cfg
        self.stages: list[Stage] = []
        self.hw = list(cfg.image_hw or policy_config(cfg.profile, "base").image_hw)

    def add(self, **kw) -> str:
        self.stages.append(Stage(**kw))
        return kw["name"]

    def train(
        self, task, k, name, kind, data, *, init=None, method=None, part="main", overrides=None, folder=None,
        choice=None, tuning=None,
    ):  # fmt: skip
        """A training stage; ``init``: fine-tune that checkpoint (the finetune epochs); ``choice``: the select
        stage of the method's tuning (its epochs, learning rate, head); ``tuning``: a candidate run's
        ``lr_scale`` and ``checkpoint_every``."""
        cfg = self.cfg
        folder = folder or name.replace("/train/", "/runs/").replace("@", "_at")  # (its own folder: scratch)
        folder = folder.replace("[", "_").replace("]", "").replace(",", "_")
        params = {
            "profile": cfg.profile,
            "kind": kind,
            "epochs": cfg.epochs_given(kind, bool(init)),
            "overrides": {} if init else {**cfg.overrides.get(kind, {}), **(overrides or {})},
            "seed": k,
            **(tuning or {}),
        }
        inputs = tuple(("data", d) for d in data) + ((("init", init),) if init else ())
        inputs += (("choice", choice),) if choice else ()
        cost = {"residual": 10.0}.get(kind, 5.0 if init else 20.0)
        return self.add(
            name=name,
            fn=_train,
            params=params,
            inputs=inputs,
            outputs=(f"{folder}/last.pt",),
            scratch=(folder,),
            task=task,
            method=method,
            part=part,
            seed=k,
            cost=cost,
        )

    def corrections(self, task, k, name, policy, trigger, *, detect=None, residual=None, rnd=1, method=None, part):
        cfg = self.cfg
        params = {
            "task": task,
            "corrections": cfg.corrections,
            "budget": "answered interventions",  # (collections that counted stored corrections run again)
            "trigger": trigger,
            "detector": cfg.detector if trigger == "force" else None,
            "seed0": DAGGER_SEED0 + ROUND_SEED_STRIDE * (rnd - 1),
        }
        inputs = (
            (("policy", policy),)
            + ((("detect", detect),) if detect else ())
            + ((("residual", residual),) if residual else ())
        )
        store = name.replace("/corrections", "") + "/corrections.zarr"
        return self.add(
            name=name,
            fn=_corrections,
            params=params,
            inputs=inputs,
            outputs=(store, store.removesuffix(".zarr") + ".rollouts.jsonl"),
            task=task,
            method=method,
            part=part,
            seed=k,
            cost=8.0,
        )

    def store(self, task, k, name, fn, corrections, params, *, method=None, part="main", choice=None):
        out = name.replace("/data", "").replace("[", "_").replace("]", "") + ".zarr"
        return self.add(
            name=name,
            fn=fn,
            params=params,
            inputs=(("corrections", corrections),) + ((("choice", choice),) if choice else ()),
            outputs=(out,),
            task=task,
            method=method,
            part=part,
            seed=k,
        )

    def evaluate(
        self, task, k, method, policy, residual=None, *, budget=None, part="main", video=False, name=None,
        candidate=None,
    ):  # fmt: skip
        """A cell's evaluation (on the sealed test range, or dev seeds with ``eval_on="dev"``); ``candidate``
        (``{"checkpoint_epoch", "tuned_role"}``): a tuning candidate's, on ``tune_trials`` dev seeds."""
        cfg = self.cfg
        label = method if budget is None else f"{method}@{budget}"
        name = name or f"{task}/s{k}/test/{label}"
        params = {
            "task": task,
            "trials": cfg.tune_trials if candidate else cfg.trials,
            "sealed": cfg.eval_on == "test" and not candidate,
            "test_range": cfg.test_range,
            "max_steps": cfg.max_steps,
            "batch": cfg.batch,
            "stage": name,
            "method": method,
            "budget": budget if budget is not None else (cfg.corrections if method in BUDGET_METHODS else None),
            **(candidate or {}),
        }
        inputs = (("policy", policy),) + ((("residual", residual),) if residual else ())
        self.add(name=name, fn=_evaluate, params=params, inputs=inputs, task=task, method=method, part=part, seed=k,
                 cost=3.0)  # fmt: skip
        if video and cfg.videos:
            self.add(
                name=f"{task}/videos/{method}",
                fn=_videos,
                params={"task": task, "method": method, "tries": 6, "max_steps": cfg.max_steps},
                inputs=inputs,
                task=task,
                method=method,
                part=part,
                seed=k,
            )

    def tune_method(self, task, method, kind, data_of, *, init=None, policy=None, among=None):
        """``method``'s dev-seed tuning on ``task``, training seed 0 (``experiments.tuning``): a run per variant,
        its checkpoints at each candidate length evaluated on dev seeds, the select stage that keeps the best and
        the stage that copies its checkpoint; ``among`` ({row: {key: value}}): more rows choosing among the same
        evaluations, restricted to the candidates with those values. ``data_of(variant)``: the run's data stages;
        ``policy``: the base a residual is evaluated on. Returns {row: (select stage, chosen-checkpoint stage)}."""
        from terdagger.experiments import tuning
        from terdagger.training.profiles import train_defaults

        cfg, P = self.cfg, f"{task}/s0/tune/{method}"
        d = train_defaults(cfg.profile, kind)
        epochs = cfg.epochs_given(kind, bool(init)) or d.epochs_for(bool(init))
        cands = tuning.candidates(method, cfg.ter_head, epochs, d.checkpoint_every)
        every = tuning.checkpoint_every(epochs, d.checkpoint_every)
        runs = {}
        for i, variant in enumerate(tuning.variants(method, cfg.ter_head)):
            tag = tuning.label(variant)
            runs[i] = self.train(
                task, 0, f"{P}/train[{tag}]", kind, data_of(variant), init=init, method=method, part="tune",
                overrides={"head": variant["head"]} if "head" in variant else None,
                tuning={"lr_scale": variant.get("lr_scale", 1.0), "checkpoint_every": every},
            )  # fmt: skip
        role = "residual" if kind == "residual" else "policy"
        evals = []
        for c in cands:
            name = f"{P}/{tuning.label(c)}"
            run = runs[c["variant"]]
            pol, res = (policy, run) if role == "residual" else (run, None)
            self.evaluate(task, 0, method, pol, res, part="tune", name=name,
                          candidate={"checkpoint_epoch": c["epochs"], "tuned_role": role})  # fmt: skip
            evals.append(name)
        picked = {}
        for row, restrict in {method: {}, **(among or {})}.items():
            select = self.add(
                name=f"{task}/s0/tune/{row}/select",
                fn=select_candidate,
                params={"candidates": cands, "among": restrict},
                inputs=tuple(("candidate", e) for e in evals),
                task=task,
                method=row,
                part="tune",
                seed=0,
            )
            policy_stage = self.add(
                name=f"{task}/s0/tune/{row}/chosen",
                fn=copy_chosen,
                inputs=(("choice", select), *(("run", runs[i]) for i in sorted(runs))),
                outputs=(f"{task}/s0/tune/{row}/chosen.pt",),
                task=task,
                method=row,
                part="tune",
                seed=0,
            )
            picked[row] = (select, policy_stage)
        return picked


def build_graph(cfg: ReproduceConfig) -> Graph:
    """Every stage of ``cfg``'s reproduction, inputs declared before their readers (module docstring). With
    ``cfg.tune``, the tuning task comes first: on its training seed 0 each tuned method's cell is the policy its
    dev-seed tuning chose (``experiments.tuning``), and everywhere else its trainings take that choice."""
    b = _Builder(cfg)
    c = cfg.corrections
    tune_task = (cfg.tune_task or cfg.tasks[0]) if cfg.tune else None
    chosen: dict[str, str] = {}  # row -> its select stage (the tuning task's choice; every task reads it)
    picked: dict[str, str] = {}  # row -> the stage holding its chosen checkpoint (the tuning task, seed 0)

    def tuned(selects: dict[str, tuple[str, str]]) -> None:
        for row, (select, policy) in selects.items():
            chosen[row], picked[row] = select, policy

    for task in sorted(cfg.tasks, key=lambda t: t != tune_task):
        demos = b.add(
            name=f"{task}/demos",
            fn=_demos,
            params={"task": task, "demos": cfg.demos, "image_hw": b.hw, "seed0": DEMO_SEED0},
            outputs=(f"{task}/demos.zarr",),
            task=task,
            part="shared",
            cost=5.0,
        )
        for k in range(cfg.training_seeds):
            P = f"{task}/s{k}"
            video = k == 0
            tuning_here = task == tune_task and k == 0

            def train(row, name, kind, data, *, like=None, **kw):
                """``row``'s training, with the choice of its tuning (or of row ``like``'s), if tuned."""
                choice = chosen.get(like or _TUNED_BY.get(row, row))
                return b.train(task, k, name, kind, data, method=row, choice=choice, **kw)

            if tuning_here:
                tuned(b.tune_method(task, "Base", "base", lambda v: [demos]))
                base = picked["Base"]
            else:
                base = train("Base", f"{P}/train/base", "base", [demos])
            detect = b.add(
                name=f"{P}/detect",
                fn=_detect,
                params={
                    "task": task,
                    "episodes": cfg.detect_episodes,
                    "seed0": DEV_SEED0,
                    "max_steps": cfg.max_steps,
                    "seed": k,
                },  # fmt: skip
                inputs=(("policy", base),),
                task=task,
                seed=k,
                cost=4.0,
            )
            corr = b.corrections(task, k, f"{P}/ter/corrections", base, "force", detect=detect, part="main")
            b.evaluate(task, k, "Base", base, video=video)
            b.add(
                name=f"{P}/detection/test",
                fn=_test_detection,
                params={
                    "task": task,
                    "trials": cfg.trials,
                    "sealed": cfg.eval_on == "test",
                    "test_range": cfg.test_range,
                    "max_steps": cfg.max_steps,
                    "stage": f"{P}/detection/test",
                },
                inputs=(("policy", base), ("detect", detect)),
                task=task,
                seed=k,
                cost=3.0,
            )

            def residual_data(regions, n, *, method, part, rnd=1):
                prefix = f"{P}/ter" if rnd == 1 else f"{P}/ter/round{rnd}"
                return b.store(
                    task, k, f"{prefix}/data/{residual_tag(regions, n)}", _residual_data, corr,
                    {"n_points": n, "regions": list(regions)}, method=method, part=part,
                )  # fmt: skip

            def residual(regions, n, head_name, *, method, part, data=None, rnd=1, more=(), like=None):
                tag = residual_tag(regions, n)
                prefix = f"{P}/ter" if rnd == 1 else f"{P}/ter/round{rnd}"
                data = data or residual_data(regions, n, method=method, part=part, rnd=rnd)
                row = like or method
                if row in chosen:
                    suffix = "-tuned" if row == "TER-DAgger" else "-paper-tuned"
                else:
                    suffix = "" if head_name == "paper" else f"-head={head_name}"
                return data, train(
                    method, f"{prefix}/train/{tag}{suffix}", "residual", [*more, data], part=part,
                    overrides={"head": head_name}, like=like,
                )  # fmt: skip

            ter_data = residual_data(FULL, 20, method="TER-DAgger", part="main")
            if tuning_here:
                tuned(b.tune_method(task, "TER-DAgger", "residual", lambda v: [ter_data], policy=base,
                                            among={TER_PAPER_HEAD: {"head": "paper"}}))  # fmt: skip
                ter = picked["TER-DAgger"]
            else:
                _, ter = residual(FULL, 20, cfg.ter_head, data=ter_data, method="TER-DAgger", part="main")
            b.evaluate(task, k, "TER-DAgger", base, ter, video=video)
            if k == 0 and cfg.eval_on == "test":  # the published checkpoints (docs/reproduce.md)
                b.add(
                    name=f"{task}/publish",
                    fn=_publish,
                    params={"task": task, "dtype": "float32"},
                    inputs=(
                        ("policy", base),
                        ("residual", ter),
                        ("base_eval", f"{P}/test/Base"),
                        ("ter_eval", f"{P}/test/TER-DAgger"),
                    ),  # fmt: skip
                    task=task,
                    method="TER-DAgger",
                    seed=k,
                )
            if cfg.ter_head != "paper":
                if tuning_here:
                    paper_head = picked[TER_PAPER_HEAD]
                else:
                    _, paper_head = residual(FULL, 20, "paper", data=ter_data, method=TER_PAPER_HEAD, part="main")
                b.evaluate(task, k, TER_PAPER_HEAD, base, paper_head)
            for kind, method in (("act", "ACT"), ("filic", "FILIC")):
                if tuning_here:
                    tuned(b.tune_method(task, method, kind, lambda v: [demos]))
                    policy = picked[method]
                else:
                    policy = train(method, f"{P}/train/{kind}", kind, [demos])
                b.evaluate(task, k, method, policy, video=video)
            xc = b.store(task, k, f"{P}/xcorrect/data", _xcorrect, corr, {"n_points": 20})
            hg_corr = b.corrections(task, k, f"{P}/hg/corrections", base, "oracle", part="main")
            if tuning_here:
                tuned(b.tune_method(task, "Finetune", "base", lambda v: [xc], init=base))
                tuned(b.tune_method(task, "Retrain", "base", lambda v: [demos, xc]))

                def takeovers_of(variant):
                    start = variant["takeover_from"]
                    return [b.store(task, 0, f"{P}/tune/HG-DAgger/data[takeover_from={start}]", _takeovers, hg_corr,
                                    {"takeover_from": start}, method="HG-DAgger", part="tune")]  # fmt: skip

                tuned(b.tune_method(task, "HG-DAgger", "base", takeovers_of, init=base))
                finetune, retrain, hg = picked["Finetune"], picked["Retrain"], picked["HG-DAgger"]
            takeover = b.store(task, k, f"{P}/hg/data", _takeovers, hg_corr, {}, choice=chosen.get("HG-DAgger"))
            if not tuning_here:
                finetune = train("Finetune", f"{P}/train/finetune", "base", [xc], init=base)
                retrain = train("Retrain", f"{P}/train/retrain", "base", [demos, xc])
                hg = train("HG-DAgger", f"{P}/train/hg", "base", [takeover], init=base)
            b.evaluate(task, k, "Finetune", finetune, video=video)
            b.evaluate(task, k, "Retrain", retrain, video=video)
            b.evaluate(task, k, "HG-DAgger", hg, video=video)
            hg_agg = train(HG_AGGREGATED, f"{P}/train/hg_aggregated", "base", [demos, takeover], init=base)
            b.evaluate(task, k, HG_AGGREGATED, hg_agg)
            if k != 0:
                continue
            # the budget table (training seed 0): rounds 2..R of c corrections each
            ter_datas, xcs, takeovers = [ter_data], [xc], [takeover]
            prev_ter, prev_hg = ter, hg_agg
            for r in range(2, cfg.budget_rounds + 1):
                B = r * c
                corr_r = b.corrections(task, k, f"{P}/ter/round{r}/corrections", base, "force", detect=detect,
                                       residual=prev_ter, rnd=r, method="TER-DAgger", part="budget")  # fmt: skip
                data_r = b.store(
                    task, k, f"{P}/ter/round{r}/data/{residual_tag(FULL, 20)}", _residual_data, corr_r,
                    {"n_points": 20, "regions": list(FULL)}, method="TER-DAgger", part="budget",
                )  # fmt: skip
                _, prev_ter = residual(FULL, 20, cfg.ter_head, data=data_r, more=ter_datas, rnd=r, method="TER-DAgger",
                                       part="budget")  # fmt: skip
                ter_datas.append(data_r)
                b.evaluate(task, k, "TER-DAgger", base, prev_ter, budget=B, part="budget")
                xcs.append(b.store(task, k, f"{P}/xcorrect/round{r}/data", _xcorrect, corr_r, {"n_points": 20},
                                   method="Finetune", part="budget"))  # fmt: skip
                ft = train("Finetune", f"{P}/train/finetune@{B}", "base", xcs, init=base, part="budget")
                b.evaluate(task, k, "Finetune", ft, budget=B, part="budget")
                rt = train("Retrain", f"{P}/train/retrain@{B}", "base", [demos, *xcs], part="budget")
                b.evaluate(task, k, "Retrain", rt, budget=B, part="budget")
                hg_r = b.corrections(task, k, f"{P}/hg/round{r}/corrections", prev_hg, "oracle", rnd=r,
                                     method=HG_AGGREGATED, part="budget")  # fmt: skip
                takeovers.append(b.store(task, k, f"{P}/hg/round{r}/data", _takeovers, hg_r, {}, method=HG_AGGREGATED,
                                         part="budget", choice=chosen.get("HG-DAgger")))  # fmt: skip
                prev_hg = train(HG_AGGREGATED, f"{P}/train/hg_aggregated@{B}", "base", [demos, *takeovers], init=base,
                                part="budget")  # fmt: skip
                b.evaluate(task, k, HG_AGGREGATED, prev_hg, budget=B, part="budget")
            # Tables 5 and 6 (training seed 0): the residual from every region subset, and from other n_points; they
            # vary the recipe of their reference row (the paper's head, with its tuned epochs)
            if task in cfg.ablation_tasks:
                variants = [(s, 20) for s in _region_subsets() if s != ("pre",) and len(s) < 4]
                variants += [(FULL, n) for n in cfg.n_points if n != 20]
                for regions, n in variants:
                    method = _variant(regions, n)
                    _, res = residual(regions, n, "paper", method=method, part="ablation", like=TER_PAPER_HEAD)
                    b.evaluate(task, k, method, base, res, part="ablation")
    graph = Graph(b.stages)
    graph.ablation_reference = TER_PAPER_HEAD if cfg.ter_head != "paper" else "TER-DAgger"
    return graph


def _region_subsets():
    from terdagger.experiments.dagger import region_subsets

    return region_subsets()


def _variant(regions, n: int) -> str:
    return f"TER[{'-'.join(regions)},N={n}]"


# ----------------------------------------------------------------------------------------------------- migration


def _v1_rename(name: str, entry: dict) -> tuple[str, dict] | None:
    """A version 1 stage's name and output in version 2 (training seed 0), for the stages that made files; the
    others (evaluations on dev seeds, detection, videos) run again under the protocol."""
    task, _, rest = name.partition("/")
    out = entry.get("output")
    if not isinstance(out, str):
        return None
    moves = {
        "demos": "demos",
        "train/base": "s0/train/base",
        "train/act": "s0/train/act",
        "train/filic": "s0/train/filic",
        "ter/corrections": "s0/ter/corrections",
        "xcorrect/data": "s0/xcorrect/data",
        "finetune/train": "s0/train/finetune",
        "retrain/train": "s0/train/retrain",
        "hg/corrections": "s0/hg/corrections",
        "hg/data": "s0/hg/data",
        "hg/train": "s0/train/hg",
        "hg/train_aggregated": "s0/train/hg_aggregated",
    }
    if rest.startswith(("ter/data/", "ter/train/")):
        new = f"s0/{rest}"
    elif rest in moves:
        new = moves[rest]
    else:
        return None
    output: dict = {"path": out}
    if out.endswith(".pt"):
        output["epoch_seconds"] = entry.get("epoch_seconds")
    if new.endswith("/corrections"):
        if not Path(out).exists():
            return None  # its stats cannot be read back: collected again
        output["interventions"] = _intervention_stats(out)
    return f"{task}/{new}", output


# ------------------------------------------------------------------------------------------------------- the summary


def _pooled(evals: list[dict]) -> dict:
    """Several training seeds' evaluations of one cell as one: their trials one after another."""
    keys = ("seeds", "success", "terminations", "steps", "final_lateral_mm", "final_offset_mm")
    out: dict[str, Any] = {k: [x for e in evals for x in e.get(k, [])] for k in keys}
    out["residual"] = evals[0].get("residual")
    out["residual_clips"] = sum(int(e.get("residual_clips", 0)) for e in evals)
    return out


def _outcomes(e: dict) -> dict:
    """How the evaluation rollouts ended: counts per termination, and the residual clips (where a residual ran)."""
    from terdagger.runtime import TERMINATIONS

    out = {k: e["terminations"].count(k) for k in TERMINATIONS}
    out["mean_steps"] = float(np.mean(e["steps"]))
    if e.get("residual"):
        out["residual_clips"] = int(e.get("residual_clips", 0))
    lateral = [x for x, ok in zip(e["final_lateral_mm"], e["success"]) if not ok and np.isfinite(x)]
    if lateral:
        out["failure_lateral_mm_median"] = float(np.median(lateral))
    offsets = [x for x, ok in zip(e["final_offset_mm"], e["success"]) if not ok and np.all(np.isfinite(x))]
    if offsets:  # which way the failures missed: |x| and |y| in the socket frame (the socket varies along y)
        out["failure_abs_offset_mm_median"] = [float(v) for v in np.median(np.abs(offsets), axis=0)]
    return out


def _stage_total_s(entry: dict, attempts: list[dict]) -> float:
    """A stage's time over every run that worked on it: the finishing run, the remakes, the runs that raised,
    and for a training resumed after a kill the epochs beyond the finishing run (from its ``metrics.csv``)."""
    total = entry["seconds"] + sum(entry.get("redone_seconds", [])) + sum(a["seconds"] for a in attempts)
    epochs = (entry.get("output") or {}).get("epoch_seconds") if isinstance(entry.get("output"), dict) else None
    return total + max(0.0, (epochs or 0.0) - entry["seconds"])


def build_summary(cfg: ReproduceConfig, graph: Graph, ledger: dict, sealed_log: Path | None) -> dict:
    """``summary.json`` (version ``SUMMARY_VERSION``) from the ledger: every cell that is done, ``None`` for the
    others."""
    from terdagger.experiments.positions import success_by_socket_y
    from terdagger.experiments.schedule import critical_path
    from terdagger.experiments.sealed import evaluation_counts
    from terdagger.experiments.stats import mcnemar_exact, wilson_interval

    status = Status(graph, ledger["stages"])
    counts = evaluation_counts(sealed_log) if sealed_log is not None else {}
    seeds = list(range(cfg.training_seeds))
    evals = [s for s in graph if s.fn is _evaluate and s.part != "tune"]
    rows = [*["Base", *METHODS], *SUPPLEMENTARY]
    if cfg.ter_head == "paper":
        rows.remove(TER_PAPER_HEAD)
    test = sealed_seeds(cfg.trials, cfg.test_range)
    s: dict = {
        "version": SUMMARY_VERSION,
        "profile": cfg.profile,
        "tasks": list(cfg.tasks),
        "paper": PAPER,
        "ter_head": cfg.ter_head,
        "protocol": {
            "evaluated_on": cfg.eval_on,
            "seeds": {
                "demo": [DEMO_SEED0, DEV_SEED0 - 1],
                "dev": [DEV_SEED0, ROLLOUT_SEED0 - 1],
                "rollout": [ROLLOUT_SEED0, TEST_SEED0 - 1],
                "test": [test[0], test[-1]] if cfg.eval_on == "test" else None,
                "test_range": cfg.test_range if cfg.eval_on == "test" else None,
                "test_range_stride": TEST_RANGE_STRIDE,
                "detector_thresholds": [DEV_SEED0, DEV_SEED0 + cfg.detect_episodes - 1],
                "evaluation": [test[0], test[-1]] if cfg.eval_on == "test" else [DEV_SEED0, DEV_SEED0 + cfg.trials - 1],
                "correction_rollouts": [
                    [DAGGER_SEED0 + ROUND_SEED_STRIDE * (r - 1), DAGGER_SEED0 + ROUND_SEED_STRIDE * r - 1]
                    for r in range(1, cfg.budget_rounds + 1)
                ],
            },
            "demonstrations": cfg.demos,
            "trials_per_cell_and_seed": cfg.trials,
            "training_seeds": seeds,
            "one_seed": ["budget table", "Table 5", "Table 6", "videos"],
            "corrections_per_round": cfg.corrections,
            "budget_rounds": cfg.budget_rounds,
            "detector": cfg.detector,
            "tuning": _tuning_protocol(cfg),
            "budget": {},
            "test_evaluations": {},
        },
        "tuning": {  # per tuned row: the configurations tried, their dev rates, the choice (None: unfinished)
            st.method: {k: v for k, v in (status.output(st.name) or {"path": None}).items() if k != "path"} or None
            for st in graph
            if st.fn is select_candidate
        },
        "cells": {},
        "table1": {},
        "supplementary": {},
        "table4": {},
        "table5": {},
        "table6": {},
        "budget_table": {},
        "mcnemar": {},
        "detection": {},
        "detection_test": {},  # per task and training seed: the detectors on test seeds at the dev thresholds
        "interventions": {},
        "outcomes": {},
        "by_socket_y": {},
        "demos_by_socket_y": {},
    }
    for task in cfg.tasks:
        cells: dict = {}
        for st in evals:
            if st.task != task or st.params["budget"] not in (None, cfg.corrections):
                continue
            method = st.params["method"]
            e = status.output(st.name)
            cell = cells.setdefault(method, {"per_seed": {}})
            if e is None:
                continue
            conf = e.get("configuration")
            cell["per_seed"][str(st.seed)] = {
                "stage": st.name,
                "rate": e["rate"],
                "ci95": e["ci95"],
                "trials": len(e["success"]),
                "first_seed": e["seeds"][0],
                "seeds": e["seeds"],
                "success": e["success"],
                "terminations": e["terminations"],
                "configuration": conf,
                "test_evaluations": counts.get((task, conf, cfg.test_range), 0) if conf else None,
            }
        for method, cell in cells.items():
            per = cell["per_seed"]
            one_seed_row = method in _one_seed_rows(cfg)
            all_seeds = not one_seed_row and len(per) == cfg.training_seeds
            one_seed = one_seed_row and "0" in per
            if all_seeds or one_seed:
                pooled = [x for k in sorted(per, key=int) for x in per[k]["success"]]
                cell["rate"] = float(np.mean([per[k]["rate"] for k in per]))
                cell["ci95"] = list(wilson_interval(int(sum(pooled)), len(pooled)))
            else:
                cell["rate"], cell["ci95"] = None, None
        s["cells"][task] = cells

        def rate(method):
            return cells.get(method, {}).get("rate")

        s["table1"][task] = {m: rate(m) for m in METHODS}
        s["supplementary"][task] = {m: rate(m) for m in rows if m in SUPPLEMENTARY}
        s["table4"][task] = {"ACT": rate("ACT"), "Base": rate("Base")}
        if task in cfg.ablation_tasks:
            t5 = {"Base Policy": _seed0_rate(cells, "Base")}  # Tables 5 and 6: training seed 0
            for regions, name in SUBSET_NAMES.items():
                ref = graph.ablation_reference
                t5[name] = _seed0_rate(cells, ref) if len(regions) == 4 else rate(_variant(regions, 20))
            s["table5"][task] = t5
            s["table6"][task] = {
                str(n): _seed0_rate(cells, graph.ablation_reference) if n == 20 else rate(_variant(FULL, n))
                for n in cfg.n_points
            }
        # significance: TER-DAgger against each baseline on the pooled paired trials (same test seeds per seed)
        ter = cells.get("TER-DAgger", {}).get("per_seed", {})
        s["mcnemar"][task] = {}
        for other in BASELINES:
            theirs = cells.get(other, {}).get("per_seed", {})
            both = [k for k in sorted(ter, key=int) if k in theirs]
            if not both or len(both) < cfg.training_seeds:
                continue
            for k in both:
                if ter[k]["seeds"] != theirs[k]["seeds"]:
                    raise RuntimeError(f"{task}: TER-DAgger and {other} seed {k} ran on other trials")
            a = [x for k in both for x in ter[k]["success"]]
            b_ = [x for k in both for x in theirs[k]["success"]]
            m = mcnemar_exact(a, b_)
            s["mcnemar"][task][other] = {
                "only_ter": m["only_a"],
                "only_baseline": m["only_b"],
                "pairs": len(a),
                "training_seeds": [int(k) for k in both],
                "p": m["p"],
            }
        # detection, interventions and budgets
        s["detection"][task] = {}
        s["detection_test"][task] = {}
        s["interventions"][task] = {}
        for k in seeds:
            on_test = status.output(f"{task}/s{k}/detection/test")
            if on_test is not None:
                s["detection_test"][task][str(k)] = {key: v for key, v in on_test.items() if key != "seeds"}
            det = status.output(f"{task}/s{k}/detect")
            if det is not None:
                d = det["summary"]
                s["detection"][task][str(k)] = {
                    "episodes": d.get("episodes"),
                    "failures": d.get("failures"),
                    "force_threshold": det["force_threshold"],
                    **({"note": det["note"]} if det.get("note") else {}),
                    "detectors": {
                        name: {key: v.get(key) for key in ("threshold", "precision", "recall", "tp", "fp", "fn", "tn")}
                        for name, v in d.get("detectors", {}).items()
                    },
                }
            stats = {}
            for label, stage in (
                ("TER-DAgger", f"{task}/s{k}/ter/corrections"),
                ("HG-DAgger", f"{task}/s{k}/hg/corrections"),
            ):
                out = status.output(stage)
                if out is not None:
                    stats[label] = out["interventions"]
            s["interventions"][task][str(k)] = stats
        budget: dict[str, dict[str, Any]] = {}
        for method in rows:
            source = _CORRECTIONS_OF.get(method)
            if source is None:
                budget[method] = {"corrections": 0, "rounds": 0}
                continue
            got = [s["interventions"][task][str(k)].get(source) for k in seeds]
            budget[method] = {
                "corrections": cfg.corrections,
                "rounds": 1,
                "from": f"{source}'s collection",
                "interventions": [g["interventions"] if g else None for g in got],
                "human_s": [g["human_s"] if g else None for g in got],
            }
        s["protocol"]["budget"][task] = budget
        s["protocol"]["test_evaluations"][task] = {
            m: (
                max(v["test_evaluations"] for v in c["per_seed"].values())
                if c["per_seed"] and cfg.eval_on == "test"
                else None
            )
            for m, c in cells.items()
        }
        s["budget_table"][task] = _budget_table(cfg, graph, status, task)
        pooled_evals = {}
        for method, cell in cells.items():
            done = [status.output(v["stage"]) for v in cell["per_seed"].values()]
            if done:
                pooled_evals[method] = _pooled(done)
        s["outcomes"][task] = {m: _outcomes(e) for m, e in pooled_evals.items()}
        s["by_socket_y"][task] = {m: success_by_socket_y(task, e) for m, e in pooled_evals.items()}
        demos = status.output(f"{task}/demos")
        s["demos_by_socket_y"][task] = demos.get("by_socket_y") if demos else None
    # times: each stage's, each task's over every run, the critical path
    attempts = ledger.get("attempts", {})
    totals = {}
    s["stages"] = {}
    for st in graph:
        entry = ledger["stages"].get(st.name)
        if entry is None or not status.done(st.name):
            continue
        totals[st.name] = _stage_total_s(entry, attempts.get(st.name, []))
        s["stages"][st.name] = {
            "seconds": entry["seconds"],
            "total_s": totals[st.name],
            "task": st.task,
            "method": st.method,
            "part": st.part,
            "seed": st.seed,
            "inputs": list(st.needs),
            **({"replaced": True} if "replaced" in entry else {}),
        }
    s["task_wall_s"] = {t: sum(v for n, v in totals.items() if graph[n].task == t) for t in cfg.tasks}
    s["critical_path"] = critical_path(graph, totals)
    s["machines"] = _machines({n: ledger["stages"][n] for n in totals})
    s["test_evaluations_in_ledger"] = len(ledger.get("test_evaluations", []))
    wanted = [st.name for st in graph if cfg.methods is None or st.method in cfg.methods]
    s["complete"] = all(status.done(n) for n in wanted)
    return s


def _tuning_protocol(cfg: ReproduceConfig) -> dict | None:
    """Where and how the methods' configurations were chosen (``experiments.tuning``); None: not tuned."""
    from terdagger.experiments import tuning

    if not cfg.tune:
        return None
    return {
        "task": cfg.tune_task or cfg.tasks[0],
        "training_seed": 0,
        "dev_seeds": [DEV_SEED0, DEV_SEED0 + cfg.tune_trials - 1],
        "configurations_per_method": len(tuning.EPOCH_FRACTIONS) * 2,
        "epoch_fractions": list(tuning.EPOCH_FRACTIONS),
        "tuned": list(tuning.TUNED),
        "follow": {**_TUNED_BY, TER_PAPER_HEAD: "TER-DAgger (the paper-head candidates)"},
    }


def _one_seed_rows(cfg: ReproduceConfig) -> tuple[str, ...]:
    """The rows with one training seed: the Table 5 / 6 variants."""
    variants = [_variant(r, 20) for r in SUBSET_NAMES if len(r) < 4] + [_variant(FULL, n) for n in cfg.n_points]
    return tuple(variants)


def _seed0_rate(cells: dict, method: str):
    per = cells.get(method, {}).get("per_seed", {})
    return per["0"]["rate"] if "0" in per else None


def _budget_table(cfg: ReproduceConfig, graph: Graph, status: Status, task: str) -> dict:
    """Per budget method and budget B (c, 2c, ... corrections; training seed 0): the success rate, the corrections
    and answered interventions behind it, and the human's takeover seconds over all of them."""
    c = cfg.corrections
    ter_rounds = [f"{task}/s0/ter/corrections"] + [
        f"{task}/s0/ter/round{r}/corrections" for r in range(2, cfg.budget_rounds + 1)
    ]
    hg_rounds = [f"{task}/s0/hg/corrections"] + [
        f"{task}/s0/hg/round{r}/corrections" for r in range(2, cfg.budget_rounds + 1)
    ]
    table: dict = {}
    for method in BUDGET_METHODS:
        rounds = hg_rounds if method == HG_AGGREGATED else ter_rounds
        table[method] = {}
        for r in range(1, cfg.budget_rounds + 1):
            B = r * c
            name = f"{task}/s0/test/{method}" + ("" if r == 1 else f"@{B}")
            e = status.output(name) if name in graph.stages else None
            stats = [status.output(n) for n in rounds[:r]]
            done = all(x is not None for x in stats)
            table[method][str(B)] = {
                "rate": e["rate"] if e else None,
                "ci95": e["ci95"] if e else None,
                "corrections": sum(x["interventions"]["corrections"] for x in stats) if done else None,
                "interventions": sum(x["interventions"]["interventions"] for x in stats) if done else None,
                "human_s": sum(x["interventions"]["human_s"] for x in stats) if done else None,
            }
    return table


def _machines(stages: dict) -> list[dict]:
    """The machines the stages ran on (``ledger.machine``), each with its stages."""
    groups: list[dict] = []
    for name, rec in stages.items():
        m = rec.get("machine")
        group = next((g for g in groups if g["machine"] == m), None)
        if group is None:
            groups.append(group := {"machine": m, "stages": []})
        group["stages"].append(name)
    return groups


# --------------------------------------------------------------------------------------------------------- the run


def context(cfg: ReproduceConfig) -> StageContext:
    work = Path(cfg.work) / cfg.profile
    res = Path(cfg.results) / cfg.profile
    return StageContext(
        work=work,
        ledger=work / "stages.json",
        results=res,
        workers=cfg.workers,
        backend=cfg.backend,
        threads=cfg.threads,
        sealed_log=Path(cfg.results) / "sealed_evals.jsonl",
        copy_to=None if cfg.report_only else (res / "ledger", tuple(cfg.tasks)),
    )


def reproduce(cfg: ReproduceConfig, console=None, resume_from: Path | None = None) -> dict:
    """Run every stage of ``cfg`` that is not done (``cfg.jobs`` at once), then write ``summary.json`` and the
    report from the ledger; with ``cfg.report_only`` run nothing (unfinished cells: None / "–").
    ``resume_from``: first take the finished stages the work folder lacks from that ledger copy."""
    from rich.console import Console

    from terdagger.experiments.ledger import import_stages
    from terdagger.experiments.report import write_report
    from terdagger.experiments.schedule import run_graph

    console = console or Console()
    graph = build_graph(cfg)
    ctx = context(cfg)
    ctx.work.mkdir(parents=True, exist_ok=True)
    ctx.results.mkdir(parents=True, exist_ok=True)
    for ledger_path in (ctx.ledger, *([Path(resume_from) / "stages.json"] if resume_from else [])):
        kept = migrate(ledger_path, graph, _v1_rename)
        if kept is not None:
            console.log(f"{ledger_path}: a version 1 ledger, migrated ({len(kept)} stage(s) kept; the old file: "
                        "stages.v1.json)")  # fmt: skip
    if resume_from is not None:
        for task in cfg.tasks:
            names = import_stages(Path(resume_from), ctx.work, task)
            print(f"{task}: {len(names)} finished stage(s) taken from {resume_from}")
    if not cfg.report_only:
        check_simulator(ctx.work, cfg.tasks)
        wanted = None if cfg.methods is None else [s.name for s in graph if s.method in cfg.methods]
        run_graph(graph, ctx, wanted, jobs=cfg.jobs, log=lambda m: console.log(m, markup=False))
        Ledger(ctx.ledger).save_copy(ctx.results / "ledger", cfg.tasks)
    summary = build_summary(cfg, graph, read_ledger(ctx.ledger), ctx.sealed_log)
    (ctx.results / "graph.json").write_text(json.dumps([st.record() for st in graph], indent=1))
    write_report(summary, ctx.results)
    console.print(
        f"report: {ctx.results / 'report.md'}" + ("" if summary["complete"] else " (partial: rerun to continue)")
    )
    return summary


__all__ = ["RUNNABLE", "ReproduceConfig", "build_graph", "build_summary", "reproduce", "PAPER", "SUBSET_NAMES"]
