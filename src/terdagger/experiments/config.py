"""The configs of the TER-DAgger rounds and of the reproduction: keyword-only dataclasses, torch-free.

``terdagger dagger`` parses :class:`RoundOptions` and runs ``experiments.dagger.RoundConfig`` (the same fields and
what a program also sets); ``terdagger reproduce`` parses :class:`ReproduceOptions`, which holds a
:class:`ReproduceConfig`. Each field's docstring is its ``--help`` (tyro), its default written only here.
``terdagger.experiments.dagger`` and ``.reproduce`` re-export these names.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, get_args

import tyro

from terdagger.detect import check_detector_threshold
from terdagger.options import (
    Backend,
    ImageHW,
    KeyValues,
    KindEpochs,
    OnlineDetector,
    PolicyType,
    Profile,
    TypedKeyValues,
    check_at_least,
)

Region = Literal["pre", "transition", "human", "post"]  # terdagger.editing.REGIONS (the paper's four; tested)
HumanFrom = Literal["insert", "approach"]
# The paper's simulated corrective demonstration "interpolates from 8 cm above the correct target to the final
# pose": X_h starts at the first insertion step. "approach" also keeps the simulated human's 0.3 s settle hold at
# the approach pose, where the hand is still braking (labelled mm up and sideways against the base; docs/dagger.md).
HUMAN_FROM: tuple[str, ...] = get_args(HumanFrom)
DEFAULT_HUMAN_FROM: HumanFrom = "insert"


# ``--set TYPE.KEY=VALUE`` is parsed as TypedKeyValues's flat pairs ({"base.d_model": "128"}); ReproduceConfig holds
# them nested ({"base": {"d_model": "128"}}), so its field has the nested type and TypedKeyValues's parser.
NestedKeyValues = Annotated[dict[str, dict[str, str]], get_args(TypedKeyValues)[1]]


def _check_human_from(human_from: str) -> None:
    if human_from not in HUMAN_FROM:
        raise ValueError(f"human_from must be one of {HUMAN_FROM}, got {human_from!r}")


@dataclass(frozen=True, kw_only=True)
class RoundOptions:
    """Roll out the base policy with the force detector until N corrections are collected (the simulated human
    corrects at zero stiffness), edit the trajectories into four-region residual samples, train the residual
    policy and evaluate base + residual; --rounds times. Every stage resumes where it stopped.

    Round 1 rolls out the base policy (the paper's single round) and lives in OUT; round r >= 2 rolls out
    base + round r-1's residual, lives in OUT/round_r, and trains its residual from scratch on the samples of
    rounds 1..r (DAgger's aggregation).
    """

    task: str
    """task name (see `terdagger tasks`)"""
    policy: str
    """base policy checkpoint"""
    out: str
    """round folder"""
    corrections: int = 50
    """corrections to collect per round"""
    profile: Profile = "cpu"
    """the residual's architecture and schedule"""
    threshold: float | None = None
    """force threshold [N+Nm] (None: thresholds.json beside the policy, from detect-eval)"""
    detector: OnlineDetector = "force_stalled+stall"
    """the online detector that calls for help: force (the paper's e_t > c; --threshold sets c), force_stalled
    (e_t averaged over 0.1 s while the depth stalls), stall (no depth progress out of contact), force_stalled+stall
    (either: the default, docs/detection.md); thresholds from thresholds.json (detect-eval)"""
    n_points: int = 20
    """N, the edited segment length"""
    regions: tuple[Region, ...] = get_args(Region)
    """the regions whose samples train the residual"""
    residual_epochs: int | None = None
    """the residual's epochs (None: the profile's)"""
    residual_overrides: Annotated[KeyValues, tyro.conf.arg(name="set")] = field(default_factory=dict)
    """override a residual config field, e.g. --set head=gated_offset"""
    eval_episodes: int = 50
    """evaluation trials of base + residual"""
    eval_max_steps: int | None = None
    """cap evaluation episodes at this many steps (tests)"""
    workers: int = 1
    """worker processes of the evaluation"""
    rounds: int = 1
    """DAgger rounds (the paper: 1);
    round r >= 2 rolls out base + the previous residual in OUT/round_r and trains on all rounds' samples"""
    human_from: HumanFrom = DEFAULT_HUMAN_FROM
    """where the human demonstration X_h starts: its first insertion step (the paper's 8 cm interpolation)
    or the approach pose, the simulated human's settle hold included (docs/dagger.md)"""
    round1: Annotated[tuple[str, str] | None, tyro.conf.arg(metavar="RESIDUAL STORE")] = None
    """a first round finished elsewhere (e.g. a reproduction's WORK/TASK/ter): its residual and sample store;
    OUT then holds rounds 2..R (needs --rounds >= 2)"""
    residual_seeds: int = 1
    """residuals per round, trained with seeds 0..K-1 on the same samples (not in the paper);
    K > 1 evaluates their mean (a ResidualEnsemble) and rolls out the next round with it"""

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds}")
        _check_human_from(self.human_from)
        if not (isinstance(self.residual_seeds, int) and self.residual_seeds >= 1):
            raise ValueError(f"residual_seeds must be an int >= 1, got {self.residual_seeds!r}")
        check_at_least(self, 1, "corrections", "n_points", "eval_episodes", "workers", "residual_epochs")
        check_detector_threshold(self.detector, self.threshold)
        if self.round1 is not None:
            if self.rounds < 2:
                raise ValueError("round1 is a finished first round: ask for rounds >= 2 on top of it")
            for path in self.round1:
                if not Path(path).exists():
                    raise FileNotFoundError(f"round 1 artifact {path} does not exist")


METHODS = ("ACT", "FILIC", "HG-DAgger", "Retrain", "Finetune", "TER-DAgger")
HG_AGGREGATED = "HG-DAgger (aggregated)"
TER_PAPER_HEAD = "TER-DAgger (paper head)"  # the paper's residual head, when Table 1's uses another
SUPPLEMENTARY = (HG_AGGREGATED, TER_PAPER_HEAD)
RUNNABLE = ("Base", *METHODS, *SUPPLEMENTARY)  # what ReproduceConfig.methods may name
EPOCH_KINDS = (*get_args(PolicyType), "finetune")  # what ReproduceConfig.epochs may set
ResidualHead = Literal["paper", "gated_offset"]  # terdagger.policies.config.RESIDUAL_HEADS (tested)
EvalOn = Literal["test", "dev"]


@dataclass(frozen=True, kw_only=True)
class ReproduceConfig:
    """What a reproduction runs (``terdagger.experiments.reproduce``; the protocol: docs/reproduce.md)."""

    tasks: tuple[str, ...] = ("usb", "two_pin", "three_pin")
    """tasks (see `terdagger tasks`)"""
    profile: Profile = "cpu"
    """architectures and schedules of every policy"""
    work: str = "runs"
    """checkpoints and stores (large; ignored by git)"""
    results: str = "results"
    """report, JSON, figures; RESULTS/sealed_evals.jsonl logs every evaluation on test seeds"""
    demos: int = 100
    """demonstrations per task"""
    corrections: int = 50
    """answered interventions (false alarms included) per method and round: the human budget of a cell"""
    trials: int = 100
    """evaluation trials per cell and training seed"""
    training_seeds: int = 2
    """independent training seeds per Table 1 cell (bases from the same demonstrations; each method built
    on each base with its own corrections); the budget table and Tables 5 / 6 use seed 0 (the paper: 1)"""
    budget_rounds: int = 3
    """the budget table's rounds: each method at CORRECTIONS x 1..R (1: Table 1 only)"""
    eval_on: EvalOn = "test"
    """test: the sealed test range, each cell once, logged; dev: dev seeds (quick looks, nothing sealed)"""
    test_range: int = 0
    """the sealed test range (terdagger.seeds): a fresh one after a change that alters numbers"""
    detect_episodes: int = 50
    """dev-seed rollouts of the detector evaluation (the thresholds)"""
    detector: OnlineDetector = "force_stalled+stall"
    """the online detector of TER-DAgger's corrections: force (the paper's), force_stalled, stall,
    force_stalled+stall (the default, docs/detection.md); thresholds from the dev episodes"""
    ter_head: ResidualHead = "gated_offset"
    """Table 1's TER-DAgger residual head (not the paper's: a listed deviation; the paper's head keeps its
    row and is the Table 5 / 6 reference)"""
    tune: bool = True
    """equal tuning on dev seeds (experiments.tuning): every Table 1 method tries the same 4 configurations (its
    default first) on the tuning task, training seed 0, and keeps the best for every task and seed"""
    tune_task: str | None = None
    """the task whose dev seeds choose the configurations (None: the first of --tasks)"""
    tune_trials: int = 50
    """dev-seed trials per candidate configuration"""
    ablation_tasks: tuple[str, ...] = ("two_pin",)
    """tasks with Tables 5 and 6"""
    n_points: tuple[int, ...] = (10, 20, 30, 40)
    """Table 6's edited segment lengths N"""
    jobs: int = 1
    """stages run at once, each in its own process (independent ones: tasks, training seeds, methods); on 2
    cores `--jobs 2 --threads 1` does 1.28x the work of one 2-thread stage on some hosts and less on others
    (benchmarks/bench_train.py tells which; docs/speed.md)"""
    workers: int = 1
    """rollout worker processes inside a stage"""
    backend: Backend = "process"
    """process: worker processes here; ray: a Ray cluster (RAY_ADDRESS) or a local one"""
    threads: int = 2
    """torch threads per stage (and per rollout worker); a cell's evaluation always takes one, as `terdagger
    eval` does, so a published checkpoint's evaluation gives the cell's per-trial outcomes"""
    batch: int = 8
    """environments stepped in lock-step per evaluation worker (terdagger eval --batch)"""
    image_hw: Annotated[ImageHW | None, tyro.conf.arg(name="image-size")] = None
    """camera image HxW (None: the profile's)"""
    epochs: KindEpochs = field(default_factory=dict)
    """override the epochs of act, filic, base, residual or finetune, e.g. --epochs base=300"""
    overrides: Annotated[NestedKeyValues, tyro.conf.arg(name="set")] = field(default_factory=dict)
    """override a policy config field, e.g. --set base.d_model=128 (held as {TYPE: {KEY: VALUE}})"""
    max_steps: int | None = None
    """cap evaluation rollouts at this many steps (tests)"""
    videos: bool = True
    """film one success and one failure of every method on dev seeds"""
    report_only: bool = False
    """run nothing: write the report from the stages finished so far (e.g. while a run goes on)"""
    methods: tuple[str, ...] | None = None
    """run only these methods' stages and the shared ones they need, read every other cell from the ledger
    (e.g. --methods Retrain reruns one baseline; None: every method);
    names: Base, ACT, FILIC, HG-DAgger, Retrain, Finetune, TER-DAgger, 'HG-DAgger (aggregated)',
    'TER-DAgger (paper head)'"""

    def __post_init__(self) -> None:
        unknown = sorted(set(self.methods or ()) - set(RUNNABLE))
        if unknown:
            raise ValueError(f"unknown method(s) {', '.join(map(repr, unknown))}; valid: {', '.join(RUNNABLE)}")
        bad = sorted(set(self.epochs) - set(EPOCH_KINDS))
        if bad:
            raise ValueError(f"unknown epochs kind(s) {', '.join(map(repr, bad))}; valid: {', '.join(EPOCH_KINDS)}")
        if any(not isinstance(n, int) or n < 1 for n in self.epochs.values()):
            raise ValueError(f"epochs must be ints >= 1, got {self.epochs}")
        check_at_least(
            self, 1, "demos", "corrections", "trials", "training_seeds", "budget_rounds", "detect_episodes", "jobs",
            "workers", "threads", "batch", "tune_trials",
        )  # fmt: skip
        if self.tune_task is not None and self.tune_task not in self.tasks:
            raise ValueError(f"tune_task {self.tune_task!r} is not one of the tasks {self.tasks}")
        if self.test_range < 0:
            raise ValueError(f"test_range must be >= 0, got {self.test_range}")
        if self.ter_head not in get_args(ResidualHead):
            raise ValueError(f"ter_head must be one of {get_args(ResidualHead)}, got {self.ter_head!r}")
        given: Mapping[str, str | dict[str, str]] = self.overrides  # flat TYPE.KEY pairs (the CLI's) or nested
        nested: dict[str, dict[str, str]] = {}
        for key, value in given.items():
            if isinstance(value, dict):
                kind, fields = key, value
            else:
                kind, _, name = key.partition(".")
                if not name:
                    raise ValueError(
                        f"overrides need TYPE.KEY=VALUE (TYPE in {', '.join(get_args(PolicyType))}), got {key!r}"
                    )
                fields = {name: value}
            if kind not in get_args(PolicyType):
                raise ValueError(f"unknown policy type {kind!r} in overrides; valid: {', '.join(get_args(PolicyType))}")
            nested.setdefault(kind, {}).update(fields)
        if "head" in nested.get("residual", {}):
            raise ValueError("the residual head is --ter-head (Table 1's; Tables 5 / 6 use the paper's), not --set")
        object.__setattr__(self, "overrides", nested)

    def epochs_given(self, kind: str, init: bool) -> int | None:
        """The ``--epochs`` given for a training of ``kind`` (``finetune`` when it starts from ``init``), or None
        (then the profile's default, ``TrainDefaults.epochs_for``)."""
        return self.epochs.get("finetune" if init else kind)


@dataclass(frozen=True, kw_only=True)
class ReproduceOptions:
    """The paper's simulation experiments under the trusted protocol (docs/reproduce.md): demonstrations; per
    training seed ACT / FILIC / base training, dev-seed detector thresholds, TER-DAgger corrections and
    residual, HG-DAgger, Retrain, Finetune; the budget table and Tables 5 / 6 on seed 0; every cell evaluated
    once on sealed test seeds; a report with summary.json under RESULTS/PROFILE. Stages run on --jobs
    processes; rerun to continue."""

    config: tyro.conf.OmitArgPrefixes[ReproduceConfig] = field(default_factory=ReproduceConfig)
    """what to reproduce"""
    resume_from: Annotated[Path | None, tyro.conf.arg(metavar="LEDGER_DIR")] = None
    """first take the finished stages the work folder lacks from a ledger copy (RESULTS/PROFILE/ledger);
    on a new machine the run goes on, making again only the files that the stages still to run need"""


__all__ = [
    "Region",
    "HumanFrom",
    "HUMAN_FROM",
    "DEFAULT_HUMAN_FROM",
    "RoundOptions",
    "METHODS",
    "HG_AGGREGATED",
    "SUPPLEMENTARY",
    "RUNNABLE",
    "TER_PAPER_HEAD",
    "EPOCH_KINDS",
    "ResidualHead",
    "EvalOn",
    "ReproduceConfig",
    "ReproduceOptions",
]
