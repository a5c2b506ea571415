"""TER-DAgger's data collection and its derived training sets.

One round (the paper does one; ``RoundConfig.rounds`` repeats it, see ``run_round``):
  1. ``collect_corrections``: roll out the base policy with the force detector; at its first alarm execution
     pauses, stiffness goes to zero and the (simulated) human corrects; the base rollout up to the alarm and the
     correction are stored as one episode of a *corrections store* (rollout rows ``source = 0``, correction rows
     ``source = 1``, ``intervention`` set). Until ``n`` corrections are stored; resumable.
     ``trigger="oracle"`` is HG-DAgger's expert: it watches the privileged state and takes over when failure is
     anticipated (the plug within 5 mm of the socket top while laterally outside the capture range, or the
     episode nearly out of time).
  2. ``build_residual_store``: per correction, ``terdagger.editing.residual_samples`` over the base rollout
     (poses, A_hat_{t+1}) and the human demonstration (from its first insertion step on, ``_split``; the base policy
     re-evaluated on its observations under the same receding-horizon scheme), with the camera frames of the
     row each sample's state came from.
  3. ``build_corrected_store``: per correction, the corrected trajectory X_correct as a demonstration episode
     (Retrain / Finetune baselines); ``build_takeover_store``: the raw takeovers (HG-DAgger).

The three derived stores hold no frames of their own: each step records the corrections store's row whose
frames it shows (``EpisodeStore.create(frames_from=...)``, docs/store.md). From a schema version 1 corrections
store, or when resuming a derived store that holds copies, the frames are copied as before.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from terdagger.data import EpisodeStore, Source, float_key, pose_key
from terdagger.data.image_codec import DEFAULT_LOSSY, ImageCodec
from terdagger.detect import check_detector_threshold
from terdagger.editing import REGIONS, apply_residual, correct_trajectory, pose_residual, residual_samples
from terdagger.errors import UsageError
from terdagger.experiments.config import (  # noqa: F401  (HUMAN_FROM: re-exported)
    DEFAULT_HUMAN_FROM,
    HUMAN_FROM,
    RoundOptions,
    _check_human_from,
)
from terdagger.experts import HumanModel, correct
from terdagger.experts.scripted import PHASE_INSERT, PHASE_REPOSITION, ScriptedExpert
from terdagger.jsonl import append_jsonl, read_jsonl
from terdagger.seeds import ROLLOUT_SEED0, ROUND_SEED_STRIDE
from terdagger.teleop.events import RERECORD

OBS_KEYS = ("front", "wrist", "ee_pose", "ee_wrench", "joint_pos", "joint_vel", "joint_torque")
IMAGE_KEYS = OBS_KEYS[:2]
LOWDIM_OBS_KEYS = OBS_KEYS[2:]
ROW = "row"  # in a derived store's rows while they are built: the corrections store's row of each step's frames
DAGGER_SEED0 = ROLLOUT_SEED0  # rollouts for corrections (terdagger.seeds: one range per role)
TRIGGERS = ("force", "oracle")


@dataclass(frozen=True)
class CollectConfig:
    task: str
    policy: str  # base checkpoint
    out: str  # corrections store
    corrections: int = 50  # answered interventions (the human budget; failed corrections count, unstored;
    # a re-recorded one does not: its rollout is discarded and redone)
    trigger: str = "force"
    threshold: float | None = None  # force threshold; None: thresholds.json beside the checkpoint
    detector: str = "force"  # trigger "force": the online detector (terdagger.detect; "a+b": either alarms)
    seed0: int = DAGGER_SEED0
    max_rollouts: int = 400
    human: HumanModel = field(default_factory=HumanModel)
    residual: str | list[str] | None = None  # round >= 2: roll out base + this residual (a list: their mean)
    image_codec: ImageCodec = DEFAULT_LOSSY  # a new store's camera frames (a resumed store keeps its own)

    def __post_init__(self) -> None:
        if self.trigger not in TRIGGERS:
            raise ValueError(f"unknown trigger {self.trigger!r}; valid: {', '.join(TRIGGERS)}")
        check_detector_threshold(self.detector, self.threshold)
        if self.corrections < 1:
            raise ValueError("corrections must be >= 1")


class OracleTrigger:
    """HG-DAgger's watching expert (privileged): anticipates failure from the simulator's state."""

    name = "oracle"

    def __init__(self, env, margin_m: float = 0.005, time_frac: float = 0.9) -> None:
        self.env, self.margin_m, self.time_frac = env, margin_m, time_frac
        self.reset()

    def reset(self) -> None:
        self.first_trigger: int | None = None
        self.steps = 0

    @property
    def triggered(self) -> bool:
        return self.first_trigger is not None

    def update(self, step) -> float:
        depth, lateral = self.env.insertion_error()
        near = depth > -self.margin_m
        score = float(near and lateral > self.env.task.capture_range_m) or float(
            self.env.steps >= self.time_frac * self.env.max_steps
        )
        if score > 0 and self.first_trigger is None:
            self.first_trigger = self.steps
        self.steps += 1
        return score


def human_base_actions(runner_factory, demo_obs: list[dict]) -> np.ndarray:
    """A_hat^base_{t+1} on the human demonstration's observations, receding horizon from its first step."""
    runner = runner_factory()
    runner.reset()
    return np.stack([runner.step(o)[0] for o in demo_obs])


def correction_episode(arrays: dict, n_b: int, corr, base, n_exec: int) -> tuple[dict, dict]:
    """One corrections-store episode: the rollout's rows ``0 .. n_b - 1`` (up to and including the alarm step;
    ``arrays`` as ``runtime.Rollout.arrays``) then the correction's rows (``corr``, a ``terdagger.experts.Correction``),
    with ``base_action`` over the demonstration re-evaluated by the base policy ``base`` (receding horizon
    ``n_exec``). Returns the rows and the episode meta ``n_rollout`` / ``demo_start``."""
    from terdagger.policies import BasePolicyRunner

    demo = corr.demo_slice()
    demo_obs = corr.obs[demo]
    hb = human_base_actions(lambda: BasePolicyRunner(base, n_exec=n_exec), demo_obs)
    A = arrays
    rows = {k: np.concatenate([A[k][:n_b], np.stack([o[k] for o in corr.obs])]) for k in OBS_KEYS}
    base_act = np.concatenate([A["base_action"][:n_b], np.asarray(corr.actions)])
    base_act[n_b + demo.start :] = hb  # reposition rows keep the hand's waypoint as a placeholder
    rows.update(
        action=np.concatenate([A["action"][:n_b], np.asarray(corr.actions)]),
        base_action=base_act,
        intervention=np.concatenate([np.zeros(n_b, bool), np.ones(len(corr.actions), bool)]),
        phase=np.concatenate([np.full(n_b, -1), np.asarray(corr.phases)]).astype(np.int8),
        source=np.concatenate([np.full(n_b, Source.POLICY), np.full(len(corr.actions), Source.CORRECTION)]).astype(
            np.int8
        ),
    )
    return rows, {"n_rollout": int(n_b), "demo_start": int(demo.start)}


def collect_corrections(cfg: CollectConfig, progress=None, runner=None, env=None, corrector=None) -> EpisodeStore:
    """Roll out until ``cfg.corrections`` interventions were answered (resuming an interrupted collection): the
    human budget, false alarms included. An answered correction that inserts is stored in ``cfg.out``; one the
    human fails is logged (``correction_success: false``) and counted, but not stored. A correction the person
    marks for re-recording (termination ``RERECORD``: the attempt was botched, not the insertion) is not an answer:
    it is logged with ``rerecord: true``, not counted, and the rollout of the same seed is done again (every
    attempt counts against ``max_rollouts``). ``progress()`` is called once per answered intervention.

    ``corrector(env, obs, rng) -> terdagger.experts.Correction`` is the human source; the default is the
    simulated kinesthetic human (``terdagger.experts.correct`` with ``cfg.human``). A real set-up passes one
    that switches the robot to zero stiffness and records a person's guidance (or a teleoperation device).
    """
    corrector = corrector or (lambda env_, obs, rng: correct(env_, obs, rng, cfg.human))
    from terdagger.detect import Detector, detector_from_thresholds
    from terdagger.experiments.detection import detector_thresholds
    from terdagger.experiments.evaluate import make_env_for, make_runner
    from terdagger.runtime import run_policy

    runner = runner or make_runner(cfg.policy, cfg.residual)
    env = env or make_env_for(cfg.task, runner)
    base = runner.base.policy
    hw = tuple(env.image_hw)
    meta = {
        "task": cfg.task,
        "fps": 50,
        "kind": "corrections",
        "policy": str(cfg.policy),
        "trigger": cfg.trigger,
        "human": json.loads(json.dumps(asdict(cfg.human), default=str)),
    }
    if cfg.residual is not None:  # (absent in round 1: stores from before rounds existed stay compatible)
        meta["residual"] = (
            str(cfg.residual) if isinstance(cfg.residual, (str, Path)) else [str(p) for p in cfg.residual]
        )
    store = EpisodeStore.open_or_create(
        cfg.out, meta=meta, image_hw=hw, extra_keys={"base_action": pose_key()}, image_codec=cfg.image_codec
    )
    try:  # the writer's lock is given up however the collection ends: the next round (or stage, or a resume)
        # in this process may append to it
        log_path = Path(cfg.out).with_suffix(".rollouts.jsonl")
        log = read_jsonl(log_path)
        stored_seeds = {store.episode_meta(i)["seed"] for i in range(len(store))}
        done_seeds = {r["seed"] for r in log if not r.get("rerecord")} | stored_seeds
        rerecords = sum(bool(r.get("rerecord")) for r in log)
        seed = max(done_seeds, default=cfg.seed0 - 1) + 1
        thresholds = None
        detector: Detector | OracleTrigger
        if cfg.trigger == "force":  # the online detector (terdagger.detect), its thresholds from detect-eval
            thresholds = detector_thresholds(cfg.policy, cfg.task, cfg.detector, cfg.threshold)
            used = {t for t in map(_log_thresholds, log) if t is not None}
            if used and used != {json.dumps(thresholds, sort_keys=True)}:
                raise UsageError(
                    f"{cfg.out}: its rollouts were collected with detector thresholds {', '.join(sorted(used))}, not "
                    f"{json.dumps(thresholds, sort_keys=True)}: resume with the same thresholds (thresholds.json, "
                    "--threshold) or collect into a new store"
                )
            detector = detector_from_thresholds(cfg.detector, thresholds)
        else:
            detector = OracleTrigger(env)
        n_exec = runner.base.n_exec
        answered = answered_interventions(log, stored_seeds)
        while answered < cfg.corrections:
            if seed - cfg.seed0 + rerecords >= cfg.max_rollouts:
                raise RuntimeError(
                    f"{answered} answered interventions after {cfg.max_rollouts} rollouts: the detector rarely "
                    "fires; lower the threshold or raise max_rollouts"
                )
            rng = np.random.default_rng([seed, 11])
            holder: dict = {}

            def on_alarm(env_, obs, info, rollout):
                depth, lateral = env_.insertion_error()
                holder["oracle_false_alarm"] = bool(lateral <= env_.task.capture_range_m and depth < 0.0)
                holder["correction"] = corrector(env_, obs, rng)
                return {"success": holder["correction"].success}

            r = run_policy(env, runner, seed, detector=detector, on_alarm=on_alarm, record_images=True)
            rec = {"seed": seed, "termination": r.termination, "alarm_step": r.alarm_step, "steps": r.steps}
            rec.update(env.episode_log())  # (the cell: every frame's age; nothing in simulation)
            if thresholds is not None:
                rec.update(detector=cfg.detector, thresholds=thresholds)
            corr = holder.get("correction")
            if corr is not None and corr.termination == RERECORD:  # discarded: the same seed again
                append_jsonl(log_path, {**rec, "rerecord": True})
                rerecords += 1
                continue
            if corr is not None:
                rec.update(correction_success=corr.success, oracle_false_alarm=holder["oracle_false_alarm"])
                answered += 1
            if corr is not None and corr.success:
                assert r.alarm_step is not None  # (a correction is made on an alarm)
                rows, ep_meta = correction_episode(r.arrays, r.steps + 1, corr, base, n_exec)
                store.add_episode(
                    rows,
                    {
                        "seed": seed,
                        "alarm_step": int(r.alarm_step),
                        **ep_meta,
                        "oracle_false_alarm": holder["oracle_false_alarm"],
                        "trigger": cfg.trigger,
                    },
                )
            append_jsonl(log_path, rec)
            if corr is not None and progress:
                progress()
            seed += 1
    finally:
        store.close()
    return EpisodeStore.open(cfg.out, verify=False)  # every episode was validated by add_episode above


def answered_interventions(log: list[dict], stored_seeds: Iterable[int] = ()) -> int:
    """How many interventions a collection's rollout log (and its store's seeds) answered: the rollouts with an
    alarm (a re-recorded correction's excepted), and any stored correction whose log line was lost (a crash
    between storing and logging)."""
    answered = {r["seed"] for r in log if r.get("alarm_step") is not None and not r.get("rerecord")}
    return len(answered | set(stored_seeds))


def rollout_stats(corrections_path: str | Path) -> dict:
    """Interventions and alarms of a collection, from its rollout log."""
    full_log = read_jsonl(Path(corrections_path).with_suffix(".rollouts.jsonl"))
    log = [r for r in full_log if not r.get("rerecord")]
    alarms = [r for r in log if r.get("alarm_step") is not None]
    thresholds = next((t for t in map(logged_thresholds, log) if t), None)
    return {
        "rollouts": len(log),
        "interventions": len(alarms),
        "successful_corrections": sum(bool(r.get("correction_success")) for r in alarms),
        "oracle_false_alarms": sum(bool(r.get("oracle_false_alarm")) for r in alarms),
        "rerecorded": len(full_log) - len(log),  # corrections discarded and done again (not in the counts above)
        "no_alarm_success": sum(r["termination"] == "success" for r in log if r.get("alarm_step") is None),
        "no_alarm_failure": sum(r["termination"] != "success" for r in log if r.get("alarm_step") is None),
        # the detector thresholds the rollouts ran with (one store never mixes two), and the force detector's
        # (None: another detector, the oracle, or a log from before they were kept)
        "threshold": None if thresholds is None else thresholds.get("force"),
        "thresholds": thresholds,
    }


def logged_thresholds(rec: dict) -> dict[str, float] | None:
    """The detector thresholds one rollout-log line ran with (``thresholds``, or the ``threshold`` of the force
    detector alone that logs from before the other detectors hold), or None (the oracle)."""
    if rec.get("thresholds") is not None:
        return {str(k): float(v) for k, v in rec["thresholds"].items()}
    if rec.get("threshold") is not None:
        return {"force": float(rec["threshold"])}
    return None


def _log_thresholds(rec: dict) -> str | None:
    t = logged_thresholds(rec)
    return None if t is None else json.dumps(t, sort_keys=True)


HUMAN_TARGETS = ("pose", "command")


def _check_human_target(human_target: str) -> None:
    if human_target not in HUMAN_TARGETS:
        raise ValueError(f"human_target must be one of {HUMAN_TARGETS}, got {human_target!r}")


def _split(ep: dict, meta: dict, human_from: str = DEFAULT_HUMAN_FROM) -> tuple[dict, dict]:
    """The base rollout and the human demonstration of one correction. ``human_from="insert"`` (the default):
    the demonstration from its first insertion step on, as the paper's interpolation from 8 cm above the
    target; ``"approach"``: from the approach pose on, the simulated human's settle hold there included."""
    _check_human_from(human_from)
    n_b = meta["n_rollout"]
    s = n_b + meta["demo_start"]
    if human_from == "insert":
        later = np.flatnonzero(ep["phase"][s:] == PHASE_INSERT)
        if later.size == 0:
            raise ValueError("a correction without insertion steps: it cannot start the demonstration at 'insert'")
        s += int(later[0])
    base = {k: v[:n_b] for k, v in ep.items()}
    human = {k: v[s:] for k, v in ep.items()}
    return base, human


def build_residual_store(
    corrections: str | Path,
    out: str | Path,
    n_points: int = 20,
    regions=("pre", "transition", "human", "post"),
    human_from: str = DEFAULT_HUMAN_FROM,
    human_target: str = "pose",
) -> EpisodeStore:
    """Residual training samples (the paper's four regions, or a subset) from a corrections store.

    ``human_from``: where the human demonstration X_h starts (``_split``): at its first insertion step (the
    paper's corrective demonstration, the default) or at the approach pose (the settle hold included).
    ``human_target``: what the human and post labels aim at: ``"pose"``, the measured x^h (the paper; all that
    kinesthetic teaching records), or ``"command"``, the human's commanded pose (the correction's ``action``:
    the simulated hand's waypoint, an impedance target of the robot's stiffness; a teleoperation device's
    command), see :func:`terdagger.editing.residual_samples`. Stores record it in their meta (absent: pose).

    In a later round the rollout ran base + the previous residual; its pre-deviation steps were right as
    executed, so their label is the executed residual ``A_exec ⊖ Â`` (in round 1 that is the paper's 0).
    The other regions are labelled against the base action, as in round 1.
    """
    _check_human_from(human_from)  # before anything is written
    _check_human_target(human_target)
    src = EpisodeStore.open(corrections)
    executed_residual = bool(src.meta.get("residual"))
    meta = {
        "task": src.meta["task"],
        "fps": 50,
        "kind": "residual",
        "n_points": int(n_points),
        "regions": list(regions),
        "corrections": str(corrections),
        "human_from": human_from,
    }
    if human_target != "pose":  # (stores from before the option hold measured-pose labels and no key)
        meta["human_target"] = human_target
    extra = {"base_action": pose_key("base action A_hat_{t+1}"), "residual": float_key(6, "float64", "dA_{t+1}")}
    out_store = _derived_store(out, src, meta, extra)
    for i in range(len(out_store), len(src)):
        ep = _source_episode(src, i)
        b, h = _split(ep, src.episode_meta(i), human_from)
        smp = residual_samples(
            b["ee_pose"],
            b["base_action"],
            h["ee_pose"],
            h["base_action"],
            n_points=n_points,
            regions=tuple(regions),
            human_targets=h["action"] if human_target == "command" else None,
        )
        rows = {k: np.empty((len(smp),) + ep[k].shape[1:], ep[k].dtype) for k in (*LOWDIM_OBS_KEYS, ROW)}
        for j, (sr, t) in enumerate(zip(smp.source, smp.t)):
            part = b if sr == 0 else h
            for k in rows:
                rows[k][j] = part[k][t]
        rows["ee_pose"] = np.asarray(smp.state, dtype=np.float64)
        res = np.array(smp.residual)
        if executed_residual:
            pre = np.asarray(smp.region) == 0
            t = np.asarray(smp.t)[pre]
            res[pre] = pose_residual(b["action"][t], b["base_action"][t])
        rows.update(
            base_action=np.asarray(smp.base_action),
            residual=res,
            action=apply_residual(np.asarray(smp.base_action), res),
            intervention=np.asarray(smp.region) != 0,
            phase=np.asarray(smp.region).astype(np.int8),
            source=np.asarray(smp.source).astype(np.int8),
        )
        _add_derived(out_store, src, rows, {"correction": i, "k_star": int(smp.k_star), "start": int(smp.start)})
    return out_store


def build_corrected_store(
    corrections: str | Path,
    out: str | Path,
    n_points: int = 20,
    human_from: str = DEFAULT_HUMAN_FROM,
    action_target: str = "pose",
) -> EpisodeStore:
    """X_correct = [x_b[0..s-1], edited segment, x_h[1..]] of every correction, as demonstration episodes:
    observation i is the rollout's for i <= k*, the human's (i - k*) after; action i = X_correct[i + 1].
    ``human_from``: where x_h starts, as in :func:`build_residual_store`.

    ``action_target``: ``"pose"`` (the paper: the next pose of X_correct) or ``"command"`` (not in the paper):
    that pose plus the lead of the command that produced it in the source, position only,
    ``a_i = X_correct[i + 1] + (c_i - x_{i+1})`` with ``c`` the rollout's executed command or the hand's waypoint
    (the robot's and the hand's stiffness are equal, 2000 N/m). Away from the edited segment that is the
    source's own commanded position; the scripted demonstrations' commands lead their poses by ~1 mm into the
    socket during insertion (the press), which X_correct's next measured pose does not carry.
    """
    _check_human_from(human_from)  # before anything is written
    if action_target not in ("pose", "command"):
        raise ValueError(f"action_target must be 'pose' or 'command', got {action_target!r}")
    src = EpisodeStore.open(corrections)
    meta = {
        "task": src.meta["task"],
        "fps": 50,
        "kind": "corrected",
        "n_points": int(n_points),
        "corrections": str(corrections),
        "human_from": human_from,
        **({"action_target": action_target} if action_target != "pose" else {}),
    }
    out_store = _derived_store(out, src, meta)
    for i in range(len(out_store), len(src)):
        ep = _source_episode(src, i)
        b, h = _split(ep, src.episode_meta(i), human_from)
        ct = correct_trajectory(b["ee_pose"], h["ee_pose"], n_points=n_points)
        k = ct.k_star
        X = np.asarray(ct.poses)
        rows = {key: np.concatenate([b[key][: k + 1], h[key][1:]]) for key in (*LOWDIM_OBS_KEYS, ROW)}
        n = len(rows["ee_pose"])
        assert n == len(X), (n, len(X))
        rows["action"] = np.concatenate([X[1:], X[-1:]])
        if action_target == "command":
            rows["action"][:, :3] += np.concatenate([_command_lead(b)[: k + 1], _command_lead(h)[1:]])
        rows.update(
            intervention=np.zeros(n, bool),
            phase=np.full(n, PHASE_INSERT, np.int8),
            source=np.concatenate([np.zeros(k + 1), np.ones(n - k - 1)]).astype(np.int8),
        )
        _add_derived(out_store, src, rows, {"correction": i, "k_star": int(k), "start": int(ct.start)})
    return out_store


def _command_lead(part: dict) -> np.ndarray:
    """``(n, 3)`` how far each step's command leads the pose it produced, ``c_i - x_{i+1}`` [m] (the last step:
    ``c_i - x_i``)."""
    x = part["ee_pose"][:, :3]
    return part["action"][:, :3] - np.concatenate([x[1:], x[-1:]])


TAKEOVER_FROM = ("start", "insert")  # build_takeover_store's takeover_from


def build_takeover_store(corrections: str | Path, out: str | Path, takeover_from: str = "start") -> EpisodeStore:
    """HG-DAgger's aggregated data: the human takeover of every correction (observation, hand waypoint).
    ``takeover_from``: "start", all of it (the retreat from the failure included); "insert", from the human
    demonstration's first insertion step, where TER-DAgger's X_h starts (``_split``)."""
    if takeover_from not in TAKEOVER_FROM:
        raise ValueError(f"takeover_from must be one of {TAKEOVER_FROM}, got {takeover_from!r}")
    src = EpisodeStore.open(corrections)
    meta = {"task": src.meta["task"], "fps": 50, "kind": "takeover", "corrections": str(corrections)}
    if takeover_from != "start":
        meta["takeover_from"] = takeover_from
    out_store = _derived_store(out, src, meta)
    keep = (*LOWDIM_OBS_KEYS, ROW, "action", "intervention", "phase", "source")
    for i in range(len(out_store), len(src)):
        ep = _source_episode(src, i)
        n_b = src.episode_meta(i)["n_rollout"]
        if takeover_from == "insert":
            n_b = len(ep["action"]) - len(_split(ep, src.episode_meta(i), "insert")[1]["action"])
        rows = {k: ep[k][n_b:] for k in keep}
        rows["phase"] = np.where(rows["phase"] < 0, PHASE_REPOSITION, rows["phase"]).astype(np.int8)
        _add_derived(out_store, src, rows, {"correction": i})
    return out_store


def _source_episode(src: EpisodeStore, i: int) -> dict[str, np.ndarray]:
    """Episode ``i`` of ``src`` without its camera frames, plus ``ROW``: each step's row in ``src``."""
    ep = src.get_episode(i, keys=[k for k in src.keys if k not in IMAGE_KEYS])
    sl = src.episode_slice(i)
    ep[ROW] = np.arange(sl.start, sl.stop, dtype=np.int64)
    return ep


def _derived_store(out: str | Path, src: EpisodeStore, meta: dict, extra_keys: dict | None = None) -> EpisodeStore:
    """The store at ``out`` (resumed if it exists) that indexes ``src``'s frames, or holds copies of them: from a
    schema version 1 source, or when the store being resumed holds copies."""
    index = src.schema_version >= 2
    if Path(out).exists():
        with EpisodeStore.open(out, verify=False) as old:
            index = old.frames_source is not None
    return EpisodeStore.create(
        out, meta=meta, image_hw=src.image_hw, extra_keys=extra_keys, exist_ok=True, frames_from=src if index else None
    )


def _add_derived(out_store: EpisodeStore, src: EpisodeStore, rows: dict, episode_meta: dict) -> None:
    """Append one derived episode: ``rows`` holds every non-image key and ``ROW`` (the source row of each step)."""
    rows = dict(rows)
    frame_rows = rows.pop(ROW)
    if out_store.frames_source is not None:
        out_store.add_episode(rows, episode_meta, frame_rows=frame_rows)
    else:
        out_store.add_episode({**rows, **{k: src.array(k)[frame_rows] for k in IMAGE_KEYS}}, episode_meta)


def residual_tag(regions, n_points: int, human_from: str = DEFAULT_HUMAN_FROM) -> str:
    """Name of a residual variant's store / run: ``n20_pre-transition-human-post`` (``..._from-approach`` when the
    human demonstration starts at the approach pose, not the default)."""
    return f"n{n_points}_" + "-".join(regions) + ("" if human_from == DEFAULT_HUMAN_FROM else f"_from-{human_from}")


def region_subsets() -> list[tuple[str, ...]]:
    """Table 5's eight subsets: 'pre' always, plus every subset of transition / human / post."""
    others = REGIONS[1:]
    subsets = []
    for mask in range(8):
        subsets.append(("pre", *[r for b, r in enumerate(others) if mask >> b & 1]))
    return subsets


def train_or_resume(
    profile: str,
    policy_type: str,
    data: list[str],
    out: str | Path,
    *,
    init: str | None = None,
    epochs: int | None = None,
    overrides: dict | None = None,
    threads: int = 0,
    progress: bool = True,
    seed: int = 0,
    lr: float | None = None,
    checkpoint_every: int | None = None,
) -> Path:
    """Train into ``out``; continue an interrupted run (with the architecture saved in its checkpoint);
    skip a finished one. Returns ``out/last.pt``. ``lr``, ``checkpoint_every``: None, the profile's."""
    from terdagger.policies import read_checkpoint
    from terdagger.policies.checkpoint import checkpoint_config
    from terdagger.policies.config import PolicyConfig
    from terdagger.training.config import make_train_config
    from terdagger.training.loop import train

    out = Path(out)
    last = out / "last.pt"
    ckpt = read_checkpoint(last) if last.is_file() else None
    policy: PolicyConfig | None = None
    if ckpt is not None:
        policy = checkpoint_config(ckpt, last)  # continue: the run's own architecture
    elif init:
        policy = checkpoint_config(read_checkpoint(init), init)  # fine-tune: the init's architecture
    cfg = make_train_config(
        profile,
        policy_type,
        data,
        str(out),
        epochs=epochs,
        init=init,
        overrides=None if (init or ckpt is not None) else overrides,
        threads=threads,
        progress=progress,
        seed=seed,
        policy=policy,
        lr=lr,
        checkpoint_every=checkpoint_every,
    )
    if ckpt is None:
        return train(cfg)
    if int(ckpt.get("train_state", {}).get("epoch", 0)) >= cfg.epochs:
        return last
    return train(replace(cfg, resume=True, init=None))


@dataclass(frozen=True, kw_only=True)
class RoundConfig(RoundOptions):
    """TER-DAgger rounds: corrections -> residual samples -> residual training -> evaluation, ``rounds`` times.

    The options of ``terdagger dagger`` (:class:`~terdagger.experiments.config.RoundOptions`, where each field is
    documented) and what a program also sets: the simulated human, a round 1 collected elsewhere, the rollouts'
    backend, the training's threads and progress bar.
    """

    human: HumanModel = field(default_factory=HumanModel)
    # round 1's corrections collected elsewhere with this config's threshold and human (a reproduction's
    # ``ter/corrections`` stage): round 1 reads (and completes) that store instead of collecting into ``out``
    round1_corrections: str | None = None
    backend: str = "process"  # of the evaluation rollouts (terdagger.experiments.parallel)
    threads: int = 0  # torch threads of the residual training (0: torch's default)
    train_progress: bool = True  # the training's progress bar (off in a reproduction's log)


def config_from_summary(summary: dict, out: str | Path, rounds: int, residual_seeds: int = 1) -> RoundConfig:
    """The config that made a finished round (its summary's recorded ``inputs``), to run rounds up to ``rounds``
    in ``out`` with the same threshold, simulated human, residual overrides and schedule. A summary written
    before the inputs were recorded is refused: the loop's defaults would silently change the variant."""
    inputs = summary.get("inputs")
    if not isinstance(inputs, dict):
        raise ValueError(
            f"round {summary.get('round')} of {summary.get('task')} records no inputs: "
            "its config cannot be reconstructed; pass a RoundConfig yourself"
        )
    human = dict(inputs["human"])
    human["expert"] = ScriptedExpert(**human["expert"])
    return RoundConfig(
        task=inputs["task"],
        policy=inputs["policy"],
        out=str(out),
        corrections=inputs["corrections"],
        profile=inputs["profile"],
        threshold=inputs["threshold"],
        detector=inputs.get("detector", "force"),  # (recorded when not the paper's)
        n_points=inputs["n_points"],
        regions=tuple(inputs["regions"]),
        residual_epochs=inputs["residual_epochs"],
        residual_overrides=inputs["residual_overrides"] or {},
        eval_episodes=inputs["eval_episodes"],
        eval_max_steps=inputs["eval_max_steps"],
        human=HumanModel(**human),
        rounds=rounds,
        human_from=inputs["human_from"],
        residual_seeds=residual_seeds,
    )


def round_dir(out: str | Path, r: int) -> Path:
    """Folder of round ``r`` (1-based): ``out`` itself for round 1, ``out/round_r`` after."""
    return Path(out) if r == 1 else Path(out) / f"round_{r}"


def run_round(cfg: RoundConfig, console=None) -> dict:
    """Run (or resume) every round of ``cfg``; each writes ``round_<tag>.json`` in its folder. Returns the
    last round's summary, with ``rounds`` listing every round's success rate."""
    residual, stores, first = None, [], 1
    if cfg.round1 is not None:
        residual, store = cfg.round1
        stores, first = [store], 2
    return continue_rounds(cfg, first, residual, stores, console)


def continue_rounds(cfg: RoundConfig, first: int, residual, stores: list[str], console=None) -> dict:
    """Rounds ``first..cfg.rounds`` after rounds finished elsewhere: round ``first`` rolls out ``residual`` (a
    checkpoint, a list of them for their mean, or None for the base alone) and trains on ``stores`` (the residual
    stores of the earlier rounds) plus its own. Rounds already evaluated with the same inputs are read back."""
    if not 1 <= first <= cfg.rounds:
        raise ValueError(f"first round must be in 1..{cfg.rounds}, got {first}")
    stores, history, summary = list(stores), [], {}
    for r in range(first, cfg.rounds + 1):
        summary = _finished_round(cfg, r, residual, stores) or _one_round(cfg, r, residual, stores, console)
        residual = summary["residual"]
        stores.append(summary["residual_store"])
        history.append(
            {
                "round": r,
                "success_rate": summary["success_rate"],
                "ci95": summary["ci95"],
                "interventions": summary["interventions"]["interventions"],
            }
        )
    summary["rounds"] = history
    return summary


def _round_inputs(cfg: RoundConfig, residual, stores: list[str]) -> dict:
    """What a round's result depends on (JSON-comparable): a summary with other inputs is not read back."""
    keys: tuple[str, ...] = (
        "task",
        "policy",
        "corrections",
        "profile",
        "threshold",
        "n_points",
        "regions",
        "residual_epochs",
        "residual_overrides",
        "eval_episodes",
        "eval_max_steps",
        "human_from",
        "residual_seeds",
    )
    from terdagger.sim.scene import SIMULATOR  # the collider: a round run on another is not read back

    if cfg.detector != "force":  # (recorded only when not the paper's: older rounds stay readable)
        keys = (*keys, "detector")
    inputs = {k: getattr(cfg, k) for k in keys} | {
        "human": asdict(cfg.human),
        "rollout_residual": residual,
        "previous_stores": list(stores),
        "simulator": SIMULATOR,
    }
    inputs["residual_overrides"] = cfg.residual_overrides or None  # (none: null, as summaries have recorded it)
    if cfg.round1_corrections is not None:  # (absent otherwise: summaries from before it existed stay valid)
        inputs["round1_corrections"] = cfg.round1_corrections
    return json.loads(json.dumps(inputs, default=str))


def summary_name(regions=REGIONS, n_points: int = 20, human_from: str = DEFAULT_HUMAN_FROM) -> str:
    """The file name of a round's summary in its folder, ``round_<tag>.json`` (the defaults: the paper's variant)."""
    return f"round_{residual_tag(regions, n_points, human_from)}.json"


def _summary_path(cfg: RoundConfig, r: int) -> Path:
    """Round ``r``'s summary."""
    return round_dir(cfg.out, r) / summary_name(cfg.regions, cfg.n_points, cfg.human_from)


def _finished_round(cfg: RoundConfig, r: int, residual, stores: list[str]) -> dict | None:
    """Round ``r``'s summary when it was already run to its evaluation with the same inputs, else None."""
    path = _summary_path(cfg, r)
    if not path.exists():
        return None
    summary = json.loads(path.read_text())
    return summary if summary.get("inputs") == _round_inputs(cfg, residual, stores) else None


def _one_round(cfg: RoundConfig, r: int, residual: str | list[str] | None, stores: list[str], console=None) -> dict:
    import time

    from rich.console import Console

    from terdagger.experiments.evaluate import evaluate_policy
    from terdagger.progress import progress_bar

    console = console or Console()
    out = round_dir(cfg.out, r)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    corr_path = Path(cfg.round1_corrections) if r == 1 and cfg.round1_corrections else out / "corrections.zarr"
    existing = answered_interventions(read_jsonl(corr_path.with_suffix(".rollouts.jsonl")))
    with progress_bar(console, f"round {r} interventions {cfg.task}", cfg.corrections, existing) as advance:
        collect_corrections(
            CollectConfig(
                cfg.task,
                cfg.policy,
                str(corr_path),
                cfg.corrections,
                "force",
                cfg.threshold,
                detector=cfg.detector,
                seed0=DAGGER_SEED0 + ROUND_SEED_STRIDE * (r - 1),
                human=cfg.human,
                residual=residual,
            ),
            progress=advance,
        )
    times["corrections_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    tag = residual_tag(cfg.regions, cfg.n_points, cfg.human_from)
    res_store = out / f"residual_{tag}.zarr"
    if not (res_store.exists() and len(EpisodeStore.open(res_store)) == len(EpisodeStore.open(corr_path))):
        build_residual_store(corr_path, res_store, cfg.n_points, cfg.regions, cfg.human_from)
    times["residual_data_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = [*stores, str(res_store)]
    ckpts = [
        str(
            train_or_resume(
                cfg.profile,
                "residual",
                data,
                out / (f"residual_{tag}" + (f"_seed{k}" if k else "")),
                epochs=cfg.residual_epochs,
                overrides=cfg.residual_overrides,
                seed=k,
                threads=cfg.threads,
                progress=cfg.train_progress,
            )
        )
        for k in range(cfg.residual_seeds)
    ]
    res_ckpt = ckpts[0] if len(ckpts) == 1 else ckpts
    times["residual_train_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with progress_bar(console, f"round {r}: evaluate base + residual ({cfg.task})", cfg.eval_episodes) as advance:
        ev = evaluate_policy(
            cfg.task,
            cfg.policy,
            res_ckpt,
            cfg.eval_episodes,
            workers=cfg.workers,
            progress=advance,
            max_steps=cfg.eval_max_steps,
            backend=cfg.backend,
        )
    times["eval_s"] = time.perf_counter() - t0
    summary = {
        "task": cfg.task,
        "round": r,
        "policy": cfg.policy,
        "rollout_residual": residual,
        "residual": res_ckpt,
        "residual_store": str(res_store),
        "residual_data": data,
        "n_points": cfg.n_points,
        "regions": list(cfg.regions),
        "success_rate": ev.rate,
        "ci95": list(ev.ci95),
        "interventions": rollout_stats(corr_path),
        "eval": ev.to_json(),
        "stage_seconds": times,
        "inputs": _round_inputs(cfg, residual, stores),
    }
    _summary_path(cfg, r).write_text(json.dumps(summary, indent=1))
    lo, hi = ev.ci95
    console.print(
        f"TER-DAgger {cfg.task} round {r}: base + residual success {100 * ev.rate:.0f} % "
        f"[{100 * lo:.0f}, {100 * hi:.0f}] over {cfg.eval_episodes} trials; interventions "
        f"{summary['interventions']}"
    )
    return summary
