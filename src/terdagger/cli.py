"""The ``terdagger`` command, generated (tyro) from its option dataclasses; every subcommand calls into the packages.

    terdagger demo          scripted insertion per task (video of both cameras) and the expert's success rate
    terdagger tasks         list the registered tasks and their geometry
    terdagger collect       record scripted demonstrations into an episode store
    terdagger train         train a policy (act, filic, base, residual)
    terdagger eval          success rate of a base (+ residual) policy over seeded trials
    terdagger publish       a base (+ residuals) as a published folder: safetensors weights and a manifest
    terdagger detect-eval   evaluate the failure detectors (Tables 2 and 3), save the thresholds
    terdagger dagger        TER-DAgger rounds: corrections, residual data, residual, evaluation
    terdagger reproduce     the paper's simulation experiments end to end (resumable)
    terdagger diagnose      detector: the detector's diagnosis on base rollouts (dev seeds)
    terdagger compare       two evaluations of the same trials: rates, intervals, paired exact McNemar p
    terdagger export        an episode store as a LeRobot v3.0 dataset
    terdagger import        a LeRobot v3.0 dataset into an episode store
    terdagger store convert an episode store rewritten with another image codec (jpeg, webp, lossless)
    terdagger view          one episode as a self-contained HTML page (video, wrench, detector, poses)
    terdagger robot ACTION  on a real cell (--cell CONFIG): check, collect, eval, detect-eval, dagger
    terdagger fleet         N cells supervised by M humans, allocation policies, web dashboard, fleet metrics

Each option's name, default and help is written once, in its dataclass: ``terdagger.options`` (demo, tasks,
collect, train, eval, publish, detect-eval, ...) and ``terdagger.experiments.config`` (dagger: ``RoundOptions``,
reproduce: ``ReproduceOptions``). A user error (``terdagger.errors``) is one line on stderr and exit status 2; an
internal error keeps its traceback. Importing this module imports neither torch nor MuJoCo.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Any, Union, cast

from terdagger.errors import UsageError, one_line, options_checked, user_errors
from terdagger.experiments.config import ReproduceOptions, RoundOptions
from terdagger.experiments.parallel import stacks_on_signal
from terdagger.options import (
    CollectOptions,
    CompareOptions,
    DemoOptions,
    DetectEvalOptions,
    DiagnoseOptions,
    EvalOptions,
    ExportOptions,
    FleetOptions,
    ImportOptions,
    PublishOptions,
    RobotOptions,
    StoreOptions,
    TasksOptions,
    TrainOptions,
    ViewOptions,
)

DESCRIPTION = (
    "TER-DAgger: force-aware residual DAgger for precision insertion on a Franka FR3 (MuJoCo or real). "
    "`terdagger COMMAND --help` lists a command's options."
)


def _tasks(names: Sequence[str]) -> list[str]:
    """The named tasks, checked against the registry (none named: every registered task)."""
    from terdagger.sim.tasks import get_task, task_names

    names = list(names) or list(task_names())
    with options_checked():  # an unknown task lists the valid ones
        for name in names:
            get_task(name)
    return names


def _need_file(path: str | Path, what: str) -> None:
    if not Path(path).exists():
        raise UsageError(f"{what} {path} does not exist")


def _cmd_tasks(opts: TasksOptions) -> int:
    from rich.console import Console
    from rich.table import Table

    from terdagger.sim.tasks import get_task, task_names

    table = Table(title="registered tasks")
    for col in ("name", "holes", "clearance [mm]", "chamfer [mm]", "capture [mm]", "depth [mm]", "success at [mm]"):
        table.add_column(col)
    for name in task_names():
        t = get_task(name)
        holes = ", ".join(f"{h.shape} {1e3 * h.size_m[0]:.1f}x{1e3 * h.size_m[1]:.1f}" for h in t.holes)
        table.add_row(
            name,
            holes,
            f"{1e3 * t.clearance_m:.2f}",
            f"{1e3 * t.chamfer_m:.2f}",
            f"{1e3 * t.capture_range_m:.2f}",
            f"{1e3 * t.hole_depth_m:.1f}",
            f"{1e3 * t.success_depth_m:.1f}",
        )
    Console().print(table)
    return 0


def _cmd_demo(opts: DemoOptions) -> int:
    from terdagger.demo import run_demo

    tasks = _tasks(opts.tasks)
    if opts.out.exists() and not opts.out.is_dir():
        raise UsageError(f"--out {opts.out} is a file, not a folder")
    summary = run_demo(tasks, opts.out, opts.image_size, opts.quality, opts.success_seeds, opts.workers, opts.seed)
    return 0 if all(e["success"] for e in summary["episodes"].values()) else 1


def _cmd_collect(opts: CollectOptions) -> int:
    from terdagger.collect import collect

    _tasks([opts.task])
    if opts.out.exists() and not opts.out.is_dir():
        raise UsageError(f"--out {opts.out} is a file, not an episode store")
    from terdagger.data.image_codec import ImageCodec

    codec = ImageCodec.parse(opts.image_codec, None if opts.image_codec == "lossless" else opts.image_quality)
    store = collect(
        opts.task, opts.episodes, opts.out, opts.kind, opts.image_size, opts.quality, opts.seed, image_codec=codec
    )
    store.close()  # give up the writer's lock
    return 0


def _cmd_train(opts: TrainOptions) -> int:
    for store in opts.data:
        _need_file(store, "episode store")
    for what, path in (("--init checkpoint", opts.init), ("--backbone-weights file", opts.backbone_weights)):
        if path is not None:
            _need_file(path, what)
    from terdagger.training.cli import run_train  # (imports torch)

    return run_train(opts)


def _cmd_eval(opts: EvalOptions) -> int:
    import json

    _tasks([opts.task])
    _need_file(opts.policy, "checkpoint")
    for path in opts.residual:
        _need_file(path, "residual checkpoint")
    from rich.console import Console

    from terdagger.experiments.evaluate import evaluate_policy
    from terdagger.policies.published import resolve_eval_inputs
    from terdagger.progress import progress_bar

    # a published folder: the base, residual(s) and eval options its manifest names (sha256-checked)
    inputs = resolve_eval_inputs(opts.policy, opts.residual, opts.seam_blend_steps)
    residual = [str(p) for p in inputs.residual] or None
    with progress_bar(None, f"eval {opts.task}", opts.episodes) as advance:
        res = evaluate_policy(
            opts.task,
            inputs.policy,
            residual,
            opts.episodes,
            opts.seed0,
            opts.workers,
            progress=advance,
            max_steps=opts.max_steps,
            seam_blend_steps=inputs.seam_blend_steps,
            sealed=opts.sealed,
            batch=opts.batch,
        )
    if inputs.manifest is not None:
        res.extra["published"] = str(inputs.manifest)
    if opts.sealed:
        from terdagger.experiments.evaluate import _residual_paths
        from terdagger.experiments.sealed import configuration_id, log_sealed

        conf = configuration_id(
            inputs.policy,
            _residual_paths(residual),
            {"max_steps": opts.max_steps, "seam_blend_steps": inputs.seam_blend_steps},
        )
        entry = log_sealed(
            opts.sealed_log,
            task=opts.task,
            configuration=conf,
            seeds=res.seeds,
            success=res.success,
            by="terdagger eval --sealed",
        )
        print(
            f"sealed evaluation logged to {opts.sealed_log}: configuration {conf}, test range(s) "
            f"{entry['test_ranges']}",
            file=sys.stderr,
        )
    lo, hi = res.ci95
    Console().print(
        f"{opts.task}: success {100 * res.rate:.1f} % ({sum(res.success)}/{len(res.success)}), "
        f"95 % CI [{100 * lo:.1f}, {100 * hi:.1f}] %; terminations "
        f"{ {t: res.terminations.count(t) for t in sorted(set(res.terminations))} }"
    )
    if opts.out:
        opts.out.parent.mkdir(parents=True, exist_ok=True)
        opts.out.write_text(json.dumps(res.to_json(), indent=1))
    return 0


def _cmd_publish(opts: PublishOptions) -> int:
    _need_file(opts.policy, "checkpoint")
    for path in opts.residual:
        _need_file(path, "residual checkpoint")
    if opts.out.exists() and not opts.out.is_dir():
        raise UsageError(f"--out {opts.out} is a file, not a folder")
    from terdagger.policies.published import MANIFEST, publish

    if (opts.out / MANIFEST).exists() and not opts.overwrite:
        raise UsageError(
            f"--out {opts.out} already holds a published folder ({MANIFEST}); pass --overwrite to replace it"
        )
    with options_checked():  # a --seam-blend-steps the base's chunk has no room for, weights beyond float16
        pub = publish(opts.out, opts.policy, opts.residual, opts.dtype, opts.seam_blend_steps, opts.overwrite)
    files = [pub.base, *pub.residuals]
    mb = sum(f.stat().st_size for f in files) / 1e6
    print(
        f"{pub.manifest}: base {pub.base.name}, {len(pub.residuals)} residual(s), {pub.dtype}, {mb:.1f} MB; "
        f"evaluate with: terdagger eval --task TASK --policy {opts.out}"
    )
    return 0


def _cmd_detect_eval(opts: DetectEvalOptions) -> int:
    _tasks([opts.task])
    _need_file(opts.policy, "checkpoint")
    from terdagger.experiments.detection import detect_eval

    detect_eval(
        opts.task, opts.policy, opts.episodes, opts.out, opts.seed0, opts.stride, opts.workers, max_steps=opts.max_steps
    )
    return 0


def _check_overrides(profile: str, policy_type: str, overrides: dict[str, str]) -> None:
    """``--set`` names fields of the policy type's config, with valid values (else a one-line error listing the
    valid fields), before hours of rollouts come to the stage that trains with them."""
    from terdagger.policies.config import with_overrides
    from terdagger.training.profiles import policy_config

    if overrides:
        with options_checked():
            with_overrides(policy_config(profile, policy_type), overrides)


def _cmd_dagger(opts: RoundOptions) -> int:
    _tasks([opts.task])
    _need_file(opts.policy, "checkpoint")
    from terdagger.experiments.detection import resolve_thresholds

    resolve_thresholds(opts.policy, opts.task, opts.detector, opts.threshold)
    _check_overrides(opts.profile, "residual", opts.residual_overrides or {})
    from terdagger.experiments.dagger import RoundConfig, run_round

    with options_checked():
        cfg = RoundConfig(**{f.name: getattr(opts, f.name) for f in fields(RoundOptions)})
    run_round(cfg)
    return 0


def _cmd_reproduce(opts: ReproduceOptions) -> int:
    cfg = opts.config
    _tasks([*cfg.tasks, *cfg.ablation_tasks])
    if opts.resume_from is not None and not opts.resume_from.is_dir():
        raise UsageError(f"--resume-from: no ledger copy at {opts.resume_from}")
    # ReproduceConfig.__post_init__ nests the --set pairs: {TYPE: {KEY: VALUE}}
    nested = cast(dict[str, dict[str, str]], cfg.overrides)
    for policy_type, overrides in nested.items():
        _check_overrides(cfg.profile, policy_type, overrides)
    _check_overrides(cfg.profile, "residual", {**nested.get("residual", {}), "head": cfg.ter_head})
    from terdagger.experiments.reproduce import reproduce

    reproduce(cfg, resume_from=opts.resume_from)
    return 0


def _cmd_diagnose(opts: DiagnoseOptions) -> int:
    _tasks([opts.task])
    _need_file(opts.policy, "checkpoint")
    from rich.console import Console

    from terdagger.experiments.diagnose import detector_diagnosis

    calibration = None
    if opts.calibration is not None:
        _need_file(opts.calibration, "calibration diagnosis")
        calibration = json.loads(opts.calibration.read_text())
    console = Console(stderr=True)
    summary = detector_diagnosis(
        opts.task,
        opts.policy,
        opts.episodes,
        opts.out,
        opts.seed0,
        opts.workers,
        max_steps=opts.max_steps,
        console=console,
        calibration=calibration,
    )
    print(
        f"{opts.task}: outcomes {summary['outcomes']}; best force score {summary['best_force_score']}; "
        f"written to {opts.out}"
    )
    return 0


def _cmd_compare(opts: CompareOptions) -> int:
    from terdagger.experiments.stats import compare_evaluations

    docs = []
    for path in (opts.a, opts.b):
        _need_file(path, "evaluation result")
        try:
            docs.append(json.loads(Path(path).read_text()))
        except json.JSONDecodeError as exc:
            raise UsageError(f"{path} is not JSON ({exc})") from None
    try:
        cmp = compare_evaluations(*docs)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    for name, path in (("a", opts.a), ("b", opts.b)):
        r = cmp[name]
        lo, hi = r["ci95"]
        rate = f"{100 * r['rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"
        print(f"{name.upper()} {path}: {r['successes']}/{cmp['trials']} = {rate}")
    m = cmp["mcnemar"]
    print(
        f"only A won {m['only_a']}, only B won {m['only_b']}; exact McNemar p = {m['p']:.3g} ({cmp['task']}, seeds "
        f"{cmp['seeds'][0]}..{cmp['seeds'][1]})"
    )
    if opts.out is not None:
        opts.out.parent.mkdir(parents=True, exist_ok=True)
        opts.out.write_text(json.dumps(cmp, indent=1))
    return 0


def _cmd_export(opts: ExportOptions) -> int:
    _need_file(opts.store, "episode store")
    from terdagger.data.lerobot import export_lerobot

    out = export_lerobot(
        opts.store,
        opts.out,
        task_text=opts.task_text,
        video_codec=opts.codec,
        crf=opts.crf,
        float_dtype=opts.float_dtype,
        overwrite=opts.overwrite,
    )
    info = json.loads((out / "meta" / "info.json").read_text())
    print(
        f"{out}: LeRobot {info['codebase_version']} dataset, {info['total_episodes']} episodes, "
        f"{info['total_frames']} frames at {info['fps']} Hz"
    )
    return 0


def _cmd_import(opts: ImportOptions) -> int:
    _need_file(opts.dataset, "dataset")
    from terdagger.data.lerobot import import_lerobot

    with import_lerobot(opts.dataset, opts.out, overwrite=opts.overwrite) as store:
        print(f"{opts.out}: {len(store)} episodes of task {store.meta['task']!r}, {store.num_steps} steps")
    return 0


def _cmd_view(opts: ViewOptions) -> int:
    _need_file(opts.store, "episode store")
    if opts.policy is not None:
        _need_file(opts.policy, "policy checkpoint")
    from terdagger.viewer import view_episode

    for path in view_episode(
        opts.store, opts.episode, opts.out, opts.threshold, opts.rrd, opts.html, opts.crf, opts.policy, opts.n_exec
    ):
        print(path)
    return 0


def _cmd_store(opts: StoreOptions) -> int:
    _need_file(opts.src, "episode store")
    from terdagger.data.image_codec import ImageCodec
    from terdagger.data.store import convert_store

    codec = ImageCodec.parse(opts.codec, None if opts.codec == "lossless" else opts.quality)
    with convert_store(opts.src, opts.out, codec, overwrite=opts.overwrite) as store:
        mb = store.nbytes_on_disk() / 1e6
        print(f"{opts.out}: {len(store)} episodes, {store.num_steps} steps, images {codec.to_json()}, {mb:.1f} MB")
    return 0


def _cmd_fleet(opts: FleetOptions) -> int:
    _tasks([opts.task])
    _need_file(opts.policy, "checkpoint")
    for path in opts.residual:
        _need_file(path, "residual checkpoint")
    from terdagger.fleet.run import run_fleet

    run_fleet(opts)
    return 0


def _cmd_robot(opts: RobotOptions) -> int:
    from terdagger.cell import commands as cell
    from terdagger.seeds import DEMO_SEED0, DEV_SEED0, ROLLOUT_SEED0

    cfg = cell.load_cell_config(opts.cell)
    for path in (opts.policy, *opts.residual):
        if path is not None:
            _need_file(path, "checkpoint")
    residual: str | list[str] | None = [str(p) for p in opts.residual] or None
    residual = residual[0] if residual and len(residual) == 1 else residual
    if opts.action == "check":
        print(json.dumps(cell.robot_check(cfg, opts.seconds, opts.image_size), indent=1))
        return 0
    cell.require_estop(cfg, opts.estop_in_hand)
    if opts.action == "collect":
        assert opts.out is not None  # (RobotOptions checks that collect and dagger have --out)
        seed = DEMO_SEED0 if opts.seed0 is None else opts.seed0
        store = cell.robot_collect(cfg, opts.out, opts.episodes, opts.input, opts.image_size, seed)
        print(f"{opts.out}: {len(store)} demonstrations, {store.num_steps} steps")
        return 0
    if opts.action == "detect-eval":
        assert opts.out is not None  # (RobotOptions checks that detect-eval has --out)
        seed = DEV_SEED0 if opts.seed0 is None else opts.seed0
        summary = cell.robot_detect_eval(cfg, str(opts.policy), opts.episodes, opts.out, seed, opts.stride,
                                         opts.max_steps)  # fmt: skip
        saved = "thresholds saved beside the policy" if summary.get("detectors") else "no thresholds saved"
        print(f"{cfg.task} on {cfg.path}: {summary['episodes']} episodes, {summary['failures']} failures; {saved}")
        return 0
    if opts.action == "eval":
        seed = DEV_SEED0 if opts.seed0 is None else opts.seed0
        res = cell.robot_eval(cfg, str(opts.policy), residual, opts.episodes, seed, opts.max_steps)
        lo, hi = res["ci95"]
        print(
            f"{cfg.task} on {cfg.path}: success {100 * res['success_rate']:.0f} % over {opts.episodes} trials, "
            f"95 % CI [{100 * lo:.0f}, {100 * hi:.0f}] %"
        )
        if opts.out:
            opts.out.parent.mkdir(parents=True, exist_ok=True)
            opts.out.write_text(json.dumps(res, indent=1))
        return 0
    assert opts.out is not None  # (RobotOptions checks that collect and dagger have --out)
    seed = ROLLOUT_SEED0 if opts.seed0 is None else opts.seed0
    summary = cell.robot_dagger(
        cfg, str(opts.policy), opts.out, opts.corrections, opts.threshold, opts.input, residual, opts.n_points, seed,
        opts.max_rollouts,
    )  # fmt: skip
    print(
        f"{summary['corrections']}: {summary['interventions']['successful_corrections']} corrections; residual "
        f"samples in {summary['residual_store']} (train: terdagger train --policy residual --data "
        f"{summary['residual_store']} --out RUN)"
    )
    return 0


@dataclass(frozen=True)
class Command:
    options: type  # the dataclass of its options
    summary: str  # its line in `terdagger --help`
    run: Callable[[Any], int]  # options -> exit status


COMMANDS: dict[str, Command] = {
    "demo": Command(DemoOptions, "scripted insertion per task with video, and the expert's success rate", _cmd_demo),
    "tasks": Command(TasksOptions, "list the registered tasks", _cmd_tasks),
    "collect": Command(
        CollectOptions, "record scripted demonstrations into an episode store (resumable)", _cmd_collect
    ),
    "train": Command(TrainOptions, "train a policy (act, filic, base, residual)", _cmd_train),
    "eval": Command(EvalOptions, "success rate of a base (+ residual) policy over seeded trials", _cmd_eval),
    "publish": Command(
        PublishOptions, "a base (+ residuals) as a published folder: safetensors weights, a manifest", _cmd_publish
    ),
    "detect-eval": Command(
        DetectEvalOptions, "evaluate the failure detectors (paper Tables 2 and 3)", _cmd_detect_eval
    ),
    "dagger": Command(
        RoundOptions, "TER-DAgger rounds (default 1): corrections, residual data, residual, evaluation", _cmd_dagger
    ),
    "reproduce": Command(ReproduceOptions, "the paper's simulation experiments end to end (resumable)", _cmd_reproduce),
    "diagnose": Command(DiagnoseOptions, "diagnose the failure detector on base rollouts (dev seeds)", _cmd_diagnose),
    "compare": Command(CompareOptions, "paired exact McNemar test of two evaluations on the same seeds", _cmd_compare),
    "export": Command(ExportOptions, "write an episode store as a LeRobot v3.0 dataset", _cmd_export),
    "import": Command(ImportOptions, "read a LeRobot v3.0 dataset into an episode store", _cmd_import),
    "store": Command(StoreOptions, "store convert: rewrite an episode store with another image codec", _cmd_store),
    "view": Command(
        ViewOptions, "one episode as a self-contained HTML page (video, wrench, detector, poses)", _cmd_view
    ),
    "fleet": Command(
        FleetOptions, "N cells supervised by M humans: help queue, allocation, dashboard, metrics", _cmd_fleet
    ),
    "robot": Command(
        RobotOptions, "on a real cell (--cell CONFIG): check, collect, eval, detect-eval, dagger", _cmd_robot
    ),
}

_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _tyro_error(text: str) -> str:
    """tyro's error box on stderr -> its message on one line (without the help that follows it). The box is drawn
    in UTF-8 (a title in its top edge) or in ASCII (the title on the first line, then a rule of dashes)."""
    title = ""
    body: list[str] = []
    for line in _ANSI.sub("", text).splitlines():
        s = line.strip()
        if s.startswith("╭"):
            title = s.strip("╭╮─ ")
            continue
        if s.startswith("╰"):
            break
        s = s.strip("│").strip()
        if not s:
            continue
        if set(s) <= {"─", "-"}:  # a rule: after the message come the argument's help and "For full helptext"
            if body:
                break
            continue
        if not title and not body:
            title = s
            continue
        body.append(s)
    message = " ".join(body)
    if title == "Required options":  # "Missing from PROG: --task STR help (required) ..."
        missing = [word for word in message.split() if word.startswith("--")]
        return f"missing required option(s): {' '.join(missing)}"
    # a value tyro could not parse ("Error parsing --flag: why") or a config that refused it ("Error parsing Cls: why")
    message = re.sub(r"^Error parsing (--[\w-]+): ", r"\1: ", message)
    message = re.sub(r"^Error parsing [^:]*: ", "", message)
    if title and title != "Value error" and not message.lower().startswith(title.lower()):
        message = f"{title.lower()}: {message}" if message else title
    return message or " ".join(text.split())


def _list_flags(cls: type) -> set[str]:
    """The flags of ``cls`` (and of the dataclasses it nests, whose flags tyro flattens) that take several
    values after one flag (``--residual A B``): a tuple or list field."""
    import typing

    flags: set[str] = set()
    hints = typing.get_type_hints(cls, include_extras=True)
    for f in fields(cls):
        hint = hints[f.name]
        extras: tuple = ()
        if typing.get_origin(hint) is Annotated:
            hint, *rest = typing.get_args(hint)
            extras = tuple(rest)
        if isinstance(hint, type) and hasattr(hint, "__dataclass_fields__"):
            flags |= _list_flags(hint)
        elif {typing.get_origin(a) for a in (hint, *typing.get_args(hint))} & {tuple, list}:
            name = next((e.name for e in extras if getattr(e, "name", None)), f.name)
            flags.add("--" + name.replace("_", "-"))
    return flags


def _refuse_repeated_lists(options: type, args: Sequence[str]) -> None:
    """tyro keeps only the last of ``--residual A --residual B``: refuse it rather than drop A silently."""
    given = [a.split("=", 1)[0] for a in args if a.startswith("--")]
    for flag in sorted(_list_flags(options)):
        if (n := given.count(flag)) > 1:
            raise UsageError(f"{flag} was given {n} times; give all its values after one {flag} (e.g. {flag} A B)")


def parse(argv: Sequence[str]) -> Any:
    """``[COMMAND, *options]`` -> that command's options dataclass. A usage error (an unknown option or command,
    a bad value) raises :class:`UsageError` with tyro's message on one line; ``--help`` prints and exits 0."""
    import tyro

    argv = list(argv)
    if argv and not argv[0].startswith("-") and argv[0] not in COMMANDS:
        raise UsageError(f"unknown command {argv[0]!r}; valid commands: {', '.join(COMMANDS)}")
    if argv and argv[0] in COMMANDS:
        target: Any = COMMANDS[argv[0]].options
        prog, args, description = f"terdagger {argv[0]}", argv[1:], None
    else:  # `terdagger --help`, no command, or an unknown one: the list of commands
        target = Union[  # noqa: UP007  (a union built from a tuple at run time)
            tuple(
                Annotated[c.options, tyro.conf.subcommand(name, description=c.summary)] for name, c in COMMANDS.items()
            )
        ]
        prog, args, description = "terdagger", argv, DESCRIPTION
    if argv and argv[0] in COMMANDS:
        _refuse_repeated_lists(target, args)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            opts = tyro.cli(target, prog=prog, args=args, description=description)
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise UsageError(_tyro_error(captured.getvalue())) from None
        sys.stderr.write(captured.getvalue())
        raise
    sys.stderr.write(captured.getvalue())  # tyro's warnings, if any
    return opts


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = f"terdagger {argv[0]}" if argv and argv[0] in COMMANDS else "terdagger"
    try:
        opts = parse(argv)
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
        logging.getLogger("terdagger").setLevel(logging.INFO)  # ours at INFO; other libraries' only from WARNING
        stacks_on_signal()  # kill -USR1 PID: where this process waits
        command = next(c for c in COMMANDS.values() if type(opts) is c.options)
        return int(command.run(opts) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except user_errors() as exc:  # evaluated once raised: the classes of the modules imported by then
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
