"""The options of the ``terdagger`` commands: one keyword-only dataclass per command, torch-free.

Each field is an option: its name the flag (``seed0`` -> ``--seed0``, ``max_steps`` -> ``--max-steps``), its
default the only place that default is written, its docstring the option's ``--help`` (tyro reads them;
``terdagger.cli`` generates the parser). ``dagger`` and ``reproduce`` take the experiment configs themselves
(``terdagger.experiments.config``). Also here: the option value types those configs share (an image size
``HxW``, repeatable ``KEY=VALUE`` overrides, the choices of policy type, profile, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro
from tyro.constructors import PrimitiveConstructorSpec

from terdagger.experiments.sealed import DEFAULT_LOG as SEALED_LOG
from terdagger.seeds import DEMO_SEED0, DEV_SEED0, ROLLOUT_SEED0

# The choices of the options below; each equals its module's tuple (tests/test_cli.py checks them), spelled out
# here because those modules import torch or MuJoCo and `terdagger --help` must not.
PolicyType = Literal["act", "filic", "base", "residual"]  # terdagger.policies.POLICY_TYPES
Profile = Literal["cpu", "paper"]  # terdagger.training.profiles.PROFILES
Sampling = Literal["episode", "step", "region"]  # terdagger.training.datasets.SAMPLINGS
Backend = Literal["process", "ray"]  # terdagger.experiments.parallel.BACKENDS
OnlineDetector = Literal["force", "force_stalled", "stall", "force_stalled+stall"]  # terdagger.detect ONLINE_DETECTORS
Quality = Literal["fast", "full"]  # terdagger.sim.render.QUALITIES
DemoKind = Literal["base", "corrective"]  # terdagger.collect.KINDS
DatasetFormat = Literal["lerobot"]  # the formats `terdagger export` / `import` speak
VideoCodec = Literal["auto", "av1", "h264"]  # terdagger.data.lerobot: "auto" and CODEC_ALIASES
FloatDtype = Literal["exact", "float32"]  # terdagger.data.lerobot.FloatDtype
StoreAction = Literal["convert"]  # what `terdagger store` does
ImageCodecType = Literal["jpeg", "webp", "lossless"]  # terdagger.data.image_codec.IMAGE_CODEC_TYPES
RobotAction = Literal["check", "collect", "eval", "detect-eval", "dagger"]  # what `terdagger robot` does
HumanInput = Literal["kinesthetic", "teleop"]  # terdagger.teleop.MODES
AllocationName = Literal["fifo", "score", "cur", "random"]  # terdagger.fleet.allocation.ALLOCATIONS
Pace = Literal["auto", "realtime", "fast"]  # how the fleet's sim clock runs against the wall clock

DEFAULT_IMAGE_HW = (120, 160)  # the cameras' default resolution (the cpu profile's); the paper's is 480x640
MAX_IMAGE_HW = (480, 640)


def key_value(text: str) -> tuple[str, str]:
    """``"KEY=VALUE"`` -> ``("KEY", "VALUE")``, both stripped (``"="`` alone: ``("", "")``)."""
    if "=" not in text:
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    return key.strip(), value.strip()


def _key_values(metavar: str, value_type: type = str) -> PrimitiveConstructorSpec:
    """A repeatable ``--flag KEY=VALUE`` collected into a dict (later occurrences win)."""

    def parse(args: list[str]) -> dict:
        key, text = key_value(args[0])
        try:
            return {key: value_type(text)}
        except ValueError:
            raise ValueError(f"expected {metavar}, got {args[0]!r}") from None

    return PrimitiveConstructorSpec(
        nargs=1,
        metavar=metavar,
        instance_from_str=parse,
        is_instance=lambda x: isinstance(x, dict),
        str_from_instance=lambda d: [f"{k}={v}" for k, v in d.items()],
        _action="append",  # tyro's UseAppendAction for this spec: every occurrence adds its pair
    )


KeyValues = Annotated[dict[str, str], _key_values("KEY=VALUE")]
"""Repeatable ``--set KEY=VALUE`` (values stay strings: the target config parses them)."""
TypedKeyValues = Annotated[dict[str, str], _key_values("TYPE.KEY=VALUE")]
KindEpochs = Annotated[dict[str, int], _key_values("KIND=N", int)]


def image_hw(text: str) -> tuple[int, int]:
    """``"120x160"`` -> ``(120, 160)``: a camera image's height x width, within 480x640."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"image size must look like 120x160 (HxW), got {text!r}") from None
    if not (0 < h <= MAX_IMAGE_HW[0] and 0 < w <= MAX_IMAGE_HW[1]):
        raise ValueError(f"image size must be within {MAX_IMAGE_HW[0]}x{MAX_IMAGE_HW[1]}, got {text!r}")
    return h, w


ImageHW = Annotated[
    tuple[int, int],
    PrimitiveConstructorSpec(
        nargs=1,
        metavar="HxW",
        instance_from_str=lambda args: image_hw(args[0]),
        is_instance=lambda x: isinstance(x, tuple) and len(x) == 2 and all(isinstance(v, int) for v in x),
        str_from_instance=lambda hw: [f"{hw[0]}x{hw[1]}"],
    ),
]
"""A camera image size ``HxW`` on the command line, e.g. ``--image-size 120x160``."""


def check_at_least(obj, minimum: int, *names: str) -> None:
    """Raise ``ValueError`` unless each named field of ``obj`` (those not None) is an int >= ``minimum``."""
    for name in names:
        v = getattr(obj, name)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < minimum):
            raise ValueError(f"{name} must be an int >= {minimum}, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class TasksOptions:
    """List the registered tasks and their geometry."""


@dataclass(frozen=True, kw_only=True)
class DemoOptions:
    """Run one scripted insertion per task with both cameras, print success and insertion depth, write an mp4
    per task (front | wrist), then measure the scripted expert's success rate over many seeds and plot it."""

    tasks: tuple[str, ...] = ()
    """tasks to run (none given: every registered task, see `terdagger tasks`)"""
    out: Path = Path("videos/demo")
    """output folder (videos, figure, summary.json)"""
    image_size: ImageHW = DEFAULT_IMAGE_HW
    """camera image HxW (paper: 480x640)"""
    quality: Quality = "fast"
    """fast: collision meshes, no shadows"""
    success_seeds: int = 50
    """seeds per task for the success rate (0: skip)"""
    workers: int = 2
    """worker processes for the success rate"""
    seed: int = DEMO_SEED0
    """seed of the recorded episode"""

    def __post_init__(self) -> None:
        check_at_least(self, 0, "success_seeds")
        check_at_least(self, 1, "workers")


@dataclass(frozen=True, kw_only=True)
class CollectOptions:
    """Record scripted demonstrations (kind 'base': the paper's rule-based demos; 'corrective': a failed attempt
    and the expert's correction) into a zarr episode store. Re-running continues where it stopped; Ctrl-C loses at
    most the episode in progress."""

    task: str
    """task name (see `terdagger tasks`)"""
    episodes: int = 100
    """successful demonstrations wanted in the store"""
    out: Path
    """store path, e.g. data/usb_base.zarr"""
    kind: DemoKind = "base"
    """base: scripted insertions; corrective: a failed attempt and the expert's takeover"""
    image_size: ImageHW = DEFAULT_IMAGE_HW
    """camera image HxW (paper: 480x640)"""
    quality: Quality = "fast"
    """fast: collision meshes, no shadows"""
    seed: int = DEMO_SEED0
    """seed of the first episode (episode seeds follow)"""
    image_codec: ImageCodecType = "jpeg"
    """how a new store keeps camera frames: jpeg (4:4:4), webp or lossless (a resumed store keeps its own)"""
    image_quality: int = 90
    """quality of jpeg / webp, 1-100"""

    def __post_init__(self) -> None:
        check_at_least(self, 1, "episodes")
        check_at_least(self, 1, "image_quality")
        if self.image_quality > 100:
            raise ValueError(f"image_quality must be an int in [1, 100], got {self.image_quality}")


@dataclass(frozen=True, kw_only=True)
class TrainOptions:
    """Train a policy on one or more episode stores.

    - act: the ACT baseline, images + ee_pose -> 100 future poses
    - filic: the FILIC baseline, act + the current wrench as an input token
    - base: ours, a force-aware CVAE that predicts 100 poses and 100 wrenches
    - residual: a pose correction from (pose, next base action, images); data from editing.residual_samples

    Profiles: 'paper' = the paper's architecture and epochs (480x640, ResNet-18, d=512; needs a GPU), 'cpu' = a
    small model that trains on a 2-core CPU (120x160, small CNN, d=256). An epoch draws one random start from
    every episode (ACT); the residual's epoch visits every step (--sampling). Options left unset take the
    profile's values (terdagger.training.make_train_config). Writes OUT/last.pt (the resume point),
    OUT/checkpoints/, OUT/metrics.csv and OUT/train_config.json.

    For instance:

        terdagger train --policy base --data demos.zarr --out runs/base
        terdagger train --policy base --data demos.zarr --out runs/base --resume
        terdagger train --policy residual --data residual.zarr --out runs/res --epochs 50
        terdagger train --policy base --data corrections.zarr --init runs/base/last.pt --out runs/finetune
        terdagger train --policy act --profile paper --device auto --data demos.zarr --out runs/act
        terdagger train --policy base --data demos.zarr --out runs/small --set d_model=128 --set n_heads=4
    """

    policy: PolicyType
    """policy type to train"""
    data: Annotated[tuple[Path, ...], tyro.conf.arg(metavar="STORE [STORE ...]")]
    """one or more episode stores (zarr)"""
    out: Annotated[Path, tyro.conf.arg(metavar="DIR")]
    """run directory (checkpoints, metrics)"""
    profile: Profile = "cpu"
    """architecture and schedule"""
    epochs: int | None = None
    """epochs (None: the profile's; paper: 2000 / 200)"""
    batch_size: int | None = None
    """batch size (None: the profile's, 8)"""
    lr: float | None = None
    """learning rate, also of the image encoder (None: the profile's)"""
    device: str = "auto"
    """auto (GPU when present), cpu, cuda, cuda:N"""
    resume: bool = False
    """continue the run in --out from its last.pt"""
    init: Annotated[Path | None, tyro.conf.arg(metavar="CKPT")] = None
    """fine-tune from this checkpoint (its architecture and statistics)"""
    seed: int = 0
    """seed of the split, sampling and initialisation"""
    val_frac: float = 0.1
    """fraction of episodes for validation"""
    sampling: Sampling | None = None
    """an epoch: one start per episode, every step, or the four regions in equal shares (residual stores);
    None: episode (residual: step)"""
    items_per_epoch: int | None = None
    """cap an epoch at N random samples, fresh each epoch (None: the profile's; cpu residual 2048)"""
    checkpoint_every: int | None = None
    """checkpoint period in epochs (None: the profile's)"""
    backbone_weights: Path | None = None
    """torchvision ResNet-18 state dict for the image encoders"""
    num_workers: int = 0
    """DataLoader worker processes"""
    threads: int = 0
    """torch CPU threads (0: torch's choice)"""
    overrides: Annotated[KeyValues, tyro.conf.arg(name="set")] = field(default_factory=dict)
    """override a policy config field, e.g. --set d_model=256 --set cnn_channels=16,32,64"""
    progress: bool = True
    """progress bar"""

    def __post_init__(self) -> None:
        if not self.data:
            raise ValueError("data must name at least one episode store")
        check_at_least(self, 1, "epochs", "batch_size", "items_per_epoch", "checkpoint_every")
        check_at_least(self, 0, "num_workers", "threads")


@dataclass(frozen=True, kw_only=True)
class RolloutOptions:
    """Options shared by the commands that roll a policy out on seeded trials."""

    task: str
    """task name (see `terdagger tasks`)"""
    policy: Path
    """policy checkpoint"""
    episodes: int = 50
    """trials"""
    seed0: int = DEV_SEED0
    """first evaluation seed (demos use seeds from 0)"""
    workers: int = 1
    """worker processes"""
    max_steps: int | None = None
    """cap episodes at this many steps (tests)"""

    def __post_init__(self) -> None:
        check_at_least(self, 1, "episodes", "workers", "max_steps")


@dataclass(frozen=True, kw_only=True)
class EvalOptions(RolloutOptions):
    """Roll out a trained policy (optionally with a residual) on N seeds and report the success rate with a 95 %
    Wilson interval."""

    policy: Path
    """policy checkpoint (.pt), published file (.safetensors), or published folder (DIR or DIR/manifest.json, from
    `terdagger publish`: its base, residual(s) and eval options)"""
    residual: tuple[Path, ...] = ()
    """residual checkpoint(s) (.pt or .safetensors; optional); several: their mean output (an ensemble, not in the
    paper); not with a published folder, which names its own"""
    out: Path | None = None
    """write the result JSON here"""
    sealed: bool = False
    """allow sealed test seeds (>= 1000000, terdagger.seeds) and log the evaluation;
    choose nothing on its result"""
    sealed_log: Path = SEALED_LOG
    """where --sealed logs the evaluation"""
    seam_blend_steps: Annotated[int | None, tyro.conf.arg(metavar="B")] = None
    """blend each new base chunk's first B poses into what the old chunk predicted for them (0: off);
    smooths the target's jump at a re-plan (not in the paper); None: a published folder's, else 0"""
    batch: Annotated[int, tyro.conf.arg(metavar="K")] = 8
    """environments each worker steps in lock-step, one policy call per step on the batch (1: one at a time);
    equals terdagger.experiments.evaluate.DEFAULT_BATCH"""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_at_least(self, 0, "seam_blend_steps")
        check_at_least(self, 1, "batch")


PublishDtype = Literal["float32", "float16"]  # terdagger.policies.published.DTYPES


@dataclass(frozen=True, kw_only=True)
class PublishOptions:
    """Write a base policy and its residual(s) as a published folder (docs/policies.md): weights only, one
    safetensors file per policy with its type, config and normalisation statistics (no optimiser state), and
    DIR/manifest.json naming the files, their sha256 and the eval options they need. `terdagger eval --policy DIR`
    evaluates it. Every file is written atomically, the manifest last.

        terdagger publish --policy runs/usb_base/last.pt --residual runs/usb_round1/residual_TAG/last.pt --out DIR
        terdagger publish --policy base.pt --residual r0.pt r1.pt --out DIR --dtype float16
    """

    policy: Path
    """base policy checkpoint (act, filic or base)"""
    residual: tuple[Path, ...] = ()
    """residual checkpoint(s); several: an ensemble, evaluated as their mean"""
    out: Annotated[Path, tyro.conf.arg(metavar="DIR")]
    """the published folder (must not hold a manifest.json, unless --overwrite)"""
    dtype: PublishDtype = "float32"
    """how the weights are stored: float32 (bit-exact), float16 (half the size; loading casts back to float32;
    the normalisation statistics stay float32)"""
    seam_blend_steps: Annotated[int, tyro.conf.arg(metavar="B")] = 0
    """the eval option --seam-blend-steps the policies are evaluated with, recorded in the manifest"""
    overwrite: bool = False
    """replace a published folder already at --out"""

    def __post_init__(self) -> None:
        check_at_least(self, 0, "seam_blend_steps")


@dataclass(frozen=True, kw_only=True)
class DetectEvalOptions(RolloutOptions):
    """Roll out a base policy, score the force, position, KL and reconstruction detectors, choose each threshold
    at 100 % recall of failures, write the tables (markdown, JSON), a figure of the score traces, and save the
    thresholds beside the checkpoint (thresholds.json). The paper's Tables 2 and 3."""

    out: Path = Path("results/detection")
    """output folder (tables, figure)"""
    stride: int = 5
    """steps between KL / reconstruction evaluations"""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_at_least(self, 1, "stride")


Diagnosis = Literal["detector"]  # what `terdagger diagnose` looks at


@dataclass(frozen=True, kw_only=True)
class DiagnoseOptions(RolloutOptions):
    """Diagnose on dev seeds (never sealed test seeds). detector: roll the base policy out without intervention
    and report each episode's outcome (success, jam, timeout with / without contact), the force score's
    distribution per outcome and where it peaks, how well the base predicts the measured wrench on successes
    (R^2 by lag, error by chunk step), and candidate scores with their 100 %-jam-recall thresholds and what they
    flag; writes OUT/detector_diagnosis_TASK.json, .png and the per-step traces.

        terdagger diagnose detector --task usb --policy runs/usb_base/last.pt --episodes 100
    """

    what: tyro.conf.Positional[Annotated[Diagnosis, tyro.conf.arg(metavar="WHAT")]]
    """what to diagnose"""
    episodes: int = 100
    """rollouts"""
    out: Path = Path("results/diagnosis")
    """output folder"""
    calibration: Path | None = None
    """a detector_diagnosis_TASK.json of other dev episodes (another --seed0): its thresholds, and 0.9 and 0.75 of them,
    are also applied to these episodes (a held-out check)"""


@dataclass(frozen=True, kw_only=True)
class CompareOptions:
    """Compare two evaluations of the same trials (`terdagger eval --out` JSON files, same task and seeds): each
    success rate with its 95 % Wilson interval, the pairs only one of them won, and the exact two-sided McNemar
    p-value of the paired outcomes.

        terdagger compare runs/eval_base.json runs/eval_round1.json --out runs/compare.json
    """

    a: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="A")]]
    """the first evaluation result (JSON)"""
    b: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="B")]]
    """the second evaluation result (JSON), on the same seeds"""
    out: Path | None = None
    """also write the comparison here (JSON)"""


@dataclass(frozen=True, kw_only=True)
class ExportOptions:
    """Write an episode store as a LeRobot v3.0 dataset (meta/info.json, parquet data and episodes, one mp4 per
    camera; docs/lerobot.md): the state (pose, wrench, joints), the action (absolute target pose), both cameras
    as video, the intervention flag as complementary_info.is_intervention, source and phase. Built under a
    temporary name and renamed into place: an interrupted export leaves nothing at --out.

        terdagger export data/usb_base.zarr --out datasets/usb_base
    """

    store: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="STORE")]]
    """the episode store (zarr)"""
    out: Path
    """the dataset's root folder (must not exist, unless --overwrite)"""
    format: DatasetFormat = "lerobot"
    """the dataset format"""
    codec: VideoCodec = "auto"
    """video encoder: auto (AV1 where PyAV's ffmpeg has it, else H.264)"""
    crf: int | None = None
    """encoder quality, lower is better and larger (None: the codec's default, AV1 25 / H.264 18)"""
    float_dtype: FloatDtype = "exact"
    """exact: keep float64 poses (bit-exact round trip); float32: LeRobot's usual dtype"""
    task_text: str | None = None
    """the natural-language task of every episode (None: the store's task name)"""
    overwrite: bool = False
    """replace a LeRobot dataset already at --out"""

    def __post_init__(self) -> None:
        check_at_least(self, 0, "crf")


@dataclass(frozen=True, kw_only=True)
class ImportOptions:
    """Read a LeRobot v3.0 dataset into a new episode store. It needs action (the absolute target pose),
    observation.state (or observation.ee_pose and observation.ee_wrench), the observation.images.front and
    .wrist videos, and fps 50; anything missing is named in a one-line error and nothing is written.

        terdagger import datasets/usb_base --out data/usb_back.zarr
    """

    dataset: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="DATASET")]]
    """the dataset's root folder (with meta/info.json)"""
    out: Path
    """the new episode store (must not exist, unless --overwrite)"""
    format: DatasetFormat = "lerobot"
    """the dataset format"""
    overwrite: bool = False
    """replace an episode store already at --out"""


@dataclass(frozen=True, kw_only=True)
class StoreOptions:
    """Rewrite an episode store with another image codec (docs/store.md): same meta, episodes and keys, every
    non-image array bit-exact, the camera frames re-encoded. Built under a temporary name and renamed into place:
    an interrupted conversion leaves nothing at --out.

        terdagger store convert data/usb_base.zarr --out data/usb_base_jpeg.zarr
        terdagger store convert data/usb_base.zarr --out data/usb_base_raw.zarr --codec lossless
    """

    action: tyro.conf.Positional[Annotated[StoreAction, tyro.conf.arg(metavar="ACTION")]]
    """what to do: convert"""
    src: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SRC")]]
    """the episode store to read (any readable schema version)"""
    out: Path
    """the new episode store (must not exist, unless --overwrite; may be SRC with --overwrite)"""
    codec: ImageCodecType = "jpeg"
    """image codec: jpeg (4:4:4), webp (smaller, ~10x slower to encode) or lossless (blosc/zstd)"""
    quality: int = 90
    """quality of jpeg / webp, 1-100 (higher: larger and closer to the source)"""
    overwrite: bool = False
    """replace an episode store already at --out"""

    def __post_init__(self) -> None:
        check_at_least(self, 1, "quality")
        if self.quality > 100:
            raise ValueError(f"quality must be an int in [1, 100], got {self.quality}")


@dataclass(frozen=True, kw_only=True)
class ViewOptions:
    """Write one episode of a store as a self-contained HTML page (one file, no network; docs/viewer.md): both
    cameras as video, with a time cursor that follows it through plots of the measured and predicted wrench, the
    force detector's score, threshold and alarm, the intervention segments, and the target and measured poses. The
    predicted wrench is the store's pred_wrench, or the base policy replayed on the recorded observations.

        terdagger view data/corrections.zarr --episode 3
        terdagger view data/corrections.zarr --episode 3 --threshold 13 --rrd runs/ep3.rrd
        terdagger view data/demos.zarr --episode 0 --policy runs/base/last.pt
    """

    store: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="STORE")]]
    """the episode store (zarr)"""
    episode: Annotated[int, tyro.conf.arg(metavar="K")] = 0
    """the episode's index (negative: from the end)"""
    out: Path | None = None
    """the HTML file (None: beside the store, STORE_epK.html)"""
    threshold: float | None = None
    """the force detector's threshold c [N+Nm] (None: the one the store or its rollout log recorded)"""
    policy: Path | None = None
    """base policy checkpoint to replay for the predicted wrench (None: the store's pred_wrench, else the policy
    its metadata names)"""
    n_exec: int | None = None
    """steps executed per chunk in the replay (None: half the chunk, as eval and dagger run it)"""
    rrd: Path | None = None
    """also write a rerun recording here (needs rerun-sdk: pip install 'terdagger[rerun]')"""
    html: bool = True
    """write the HTML page (--no-html: only the --rrd file)"""
    crf: int = 23
    """H.264 quality of the embedded video, lower is better and larger"""

    def __post_init__(self) -> None:
        check_at_least(self, 0, "crf")
        if self.crf > 51:
            raise ValueError(f"crf must be an int in [0, 51], got {self.crf}")
        if self.threshold is not None and not math.isfinite(self.threshold):
            raise ValueError(f"threshold must be a finite number, got {self.threshold}")
        check_at_least(self, 1, "n_exec")


@dataclass(frozen=True, kw_only=True)
class FleetOptions:
    """Supervise a fleet of simulated cells (base + residual + force detector) with M humans (docs/fleet.md). On
    an alarm a robot holds where it is and queues a help request; a free human takes the request the allocation
    policy picks (fifo, score: highest detector score, cur: constraint / uncertainty / risk as Fleet-DAgger,
    random). Simulated humans correct as the DAgger round's (reaction delay, then at least min-intervention-s);
    with --no-sim-human the humans are people at the dashboard, who take over a robot and drive its target pose
    from the keyboard, a gamepad or a SpaceMouse on the server (--spacemouse). Corrections go into
    OUT/corrections.zarr as `terdagger dagger` writes them; OUT/fleet.json holds the metrics in simulated time
    (idle fraction, human s per robot-hour, ROHE, ...).

        terdagger fleet --policy runs/usb_base/last.pt --robots 10 --humans 1 --sim-human
        terdagger fleet --policy runs/usb_base/last.pt --robots 4 --humans 1 --no-sim-human --token s3cret
    """

    task: str = "usb"
    """task name (see `terdagger tasks`)"""
    policy: Path
    """base policy checkpoint"""
    residual: tuple[Path, ...] = ()
    """residual checkpoint(s); several: their mean (an ensemble, whose disagreement is C.U.R.'s uncertainty)"""
    robots: int = 10
    """cells in the fleet"""
    humans: int = 1
    """humans supervising it"""
    sim_human: bool = True
    """simulated humans (--no-sim-human: people at the dashboard)"""
    allocation: AllocationName = "fifo"
    """which waiting robot a free human helps next"""
    episodes: int = 20
    """episodes per robot"""
    seed0: int = ROLLOUT_SEED0
    """seed of robot 0's first episode (robot i's k-th: seed0 + k * robots + i)"""
    threshold: float | None = None
    """the force detector's threshold c [N+Nm] (--detector force only; None: thresholds.json beside the base
    checkpoint, from detect-eval)"""
    detector: OnlineDetector = "force_stalled+stall"
    """the online detector (terdagger.detect): force (the paper's), force_stalled, stall, force_stalled+stall
    (either: the default, docs/detection.md); a combined detector's score is its members' largest score /
    threshold, so its threshold (and the allocation's risk baseline) is 1"""
    reaction_delay_s: float = 1.0
    """a simulated human's delay between taking a request and starting to correct [s]"""
    min_intervention_s: float = 5.0
    """the least time a simulated human spends on an intervention [s]"""
    max_steps: int | None = None
    """cap the policy's steps per episode (tests)"""
    out: Path = Path("runs/fleet")
    """output folder: corrections.zarr, its rollout log, fleet.json (must not hold a fleet run)"""
    dashboard: bool = True
    """serve the web dashboard"""
    host: str = "127.0.0.1"
    """the dashboard's address (localhost by default)"""
    port: int = 8765
    """the dashboard's port (0: any free one)"""
    token: str | None = None
    """the token every control request must carry (None: a random one, printed)"""
    pace: Pace = "auto"
    """realtime: never run ahead of the wall clock; fast: as fast as it goes; auto: realtime with people"""
    linger_s: float = 0.0
    """keep the dashboard up this long after the last episode [s]"""
    teleop_speed_m_s: float = 0.025
    """how fast a taken-over robot's target follows the person's goal [m/s]"""
    spacemouse: bool = False
    """a SpaceMouse on the server drives the goal of the robot most recently taken over at the dashboard (its
    left button hands it back); needs --no-sim-human and the dashboard"""
    spacemouse_speed_m_s: float = 0.025
    """the SpaceMouse's goal speed at full deflection [m/s] (above --teleop-speed-m-s the goal runs ahead of the
    target)"""
    spacemouse_rot_speed_rad_s: float = 0.3
    """the SpaceMouse's goal turn rate at full deflection [rad/s], as the real cell's teleoperation"""
    rohe_lambda: float = 0.01
    """ROHE's weight of one human action (one 20 ms step), as ifl_benchmark's"""
    seed: int = 0
    """seed of the allocation's random choices"""
    threads: int = 0
    """torch CPU threads (0: torch's choice)"""
    batch: bool = True
    """step the running cells' policies in one batched call per tick (--no-batch: one call per cell)"""
    backend: Backend = "process"
    """process: every cell in this process; ray: groups of cells in Ray actors, on the cluster in RAY_ADDRESS or a
    local one (the queue, the humans, the dashboard and the corrections store stay here)"""
    cells_per_actor: int = 4
    """--backend ray: at most this many cells per actor (the robots are split into ceil(robots / cells-per-actor)
    actors of near-equal size, each stepping its cells in lock-step with one batched policy call; 1 CPU each)"""

    def __post_init__(self) -> None:
        check_at_least(self, 1, "robots", "humans", "episodes", "max_steps", "cells_per_actor")
        check_at_least(self, 0, "port", "threads")
        for name in ("reaction_delay_s", "min_intervention_s", "linger_s", "rohe_lambda"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")
        if not (math.isfinite(self.teleop_speed_m_s) and 0 < self.teleop_speed_m_s <= 0.3):
            raise ValueError(f"teleop_speed_m_s must be in (0, 0.3] m/s, got {self.teleop_speed_m_s}")
        if self.token is not None and len(self.token) < 4:
            raise ValueError("token must have at least 4 characters")
        if not (math.isfinite(self.spacemouse_speed_m_s) and 0 < self.spacemouse_speed_m_s <= 0.3):
            raise ValueError(f"spacemouse_speed_m_s must be in (0, 0.3] m/s, got {self.spacemouse_speed_m_s}")
        if not (math.isfinite(self.spacemouse_rot_speed_rad_s) and 0 < self.spacemouse_rot_speed_rad_s <= 1.0):
            raise ValueError(
                f"spacemouse_rot_speed_rad_s must be in (0, 1] rad/s, got {self.spacemouse_rot_speed_rad_s}"
            )
        if self.spacemouse and (self.sim_human or not self.dashboard):
            raise ValueError(
                "spacemouse drives a robot taken over at the dashboard: it needs --no-sim-human and the dashboard"
            )


@dataclass(frozen=True, kw_only=True)
class RobotOptions:
    """On a real cell (a Franka FR3 through franky, or franky-sim for a dry run), described by a cell config file
    (docs/real_robot.md). check: connect, read the robot state and the cameras without moving, print latencies,
    frame ages and the wrench bias. collect: a person records demonstrations (teach mode at zero stiffness, then
    replayed under impedance control; or teleoperated) into an episode store. eval: roll a policy out, the person
    marks success or failure. detect-eval: `terdagger detect-eval` on the cell (the person marks the outcomes;
    thresholds.json beside the policy). dagger: base rollouts with the force detector, a person corrects at each alarm,
    then the residual samples (train them with `terdagger train --policy residual`). Nothing moves until the
    user stop is confirmed in hand (--estop-in-hand, or estop_in_hand = true in the config).

        terdagger robot check --cell configs/cells/franky_sim.toml
        terdagger robot dagger --cell configs/cells/franky_sim.toml --policy runs/base/last.pt --out runs/cell
    """

    action: tyro.conf.Positional[Annotated[RobotAction, tyro.conf.arg(metavar="ACTION")]]
    """what to do: check, collect, eval, detect-eval or dagger"""
    cell: Path
    """the cell config (TOML: robot address, gains, socket pose, workspace, cameras, inputs)"""
    estop_in_hand: bool = False
    """confirm that the user stop is in hand (needed before collect, eval, dagger move the arm)"""
    policy: Path | None = None
    """base policy checkpoint (eval, detect-eval, dagger)"""
    residual: tuple[Path, ...] = ()
    """residual checkpoint(s) rolled out with the base (eval, dagger)"""
    out: Path | None = None
    """collect: the episode store; eval: the result JSON (optional); detect-eval: the folder of its tables and
    figure; dagger: the output folder"""
    episodes: int = 10
    """demonstrations (collect) or trials (eval, detect-eval)"""
    corrections: int = 10
    """corrections to collect (dagger)"""
    threshold: float | None = None
    """force detector threshold c [N+Nm] (dagger; None: thresholds.json beside the policy)"""
    input: HumanInput = "kinesthetic"
    """how the person demonstrates and corrects: kinesthetic (zero stiffness, by hand) or teleop (the cell's
    SpaceMouse or keyboard moves the target)"""
    image_size: ImageHW = DEFAULT_IMAGE_HW
    """camera image HxW (collect, check; eval and dagger use the policy's)"""
    seed0: int | None = None
    """first episode seed (None: the role's range, terdagger.seeds); with randomise_y_m it picks the socket offset
    the person is asked to set"""
    max_steps: int | None = None
    """cap episodes at this many steps (None: the cell config's max_steps)"""
    seconds: float = 1.0
    """how long check reads [s]"""
    n_points: int = 20
    """alignment points of the residual samples (dagger)"""
    stride: int = 5
    """steps between KL / reconstruction evaluations (detect-eval)"""
    max_rollouts: int = 400
    """stop a dagger collection after this many rollouts"""

    def __post_init__(self) -> None:
        check_at_least(self, 1, "episodes", "corrections", "max_steps", "n_points", "max_rollouts", "stride")
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"seconds must be a finite number > 0, got {self.seconds}")
        if self.action in ("eval", "detect-eval", "dagger") and self.policy is None:
            raise ValueError(f"robot {self.action} needs --policy")
        if self.action in ("collect", "detect-eval", "dagger") and self.out is None:
            raise ValueError(f"robot {self.action} needs --out")
        if self.threshold is not None and not math.isfinite(self.threshold):
            raise ValueError(f"threshold must be a finite number, got {self.threshold}")


__all__ = [
    "PolicyType",
    "Profile",
    "Sampling",
    "Backend",
    "Quality",
    "DemoKind",
    "DEFAULT_IMAGE_HW",
    "key_value",
    "KeyValues",
    "TypedKeyValues",
    "KindEpochs",
    "image_hw",
    "ImageHW",
    "check_at_least",
    "TasksOptions",
    "DemoOptions",
    "CollectOptions",
    "TrainOptions",
    "RolloutOptions",
    "EvalOptions",
    "PublishDtype",
    "PublishOptions",
    "DetectEvalOptions",
    "DatasetFormat",
    "VideoCodec",
    "FloatDtype",
    "CompareOptions",
    "ExportOptions",
    "ImportOptions",
    "ImageCodecType",
    "StoreAction",
    "StoreOptions",
    "ViewOptions",
    "AllocationName",
    "Pace",
    "FleetOptions",
    "RobotAction",
    "HumanInput",
    "RobotOptions",
]
