"""The `terdagger` command's user errors and --help (fast: nothing trains or rolls out).

Every user error is one line on stderr and exit status 2: each subcommand once with a missing (or wrong) file and
once with a bad value, as a user would type it (subprocesses). An internal error keeps its traceback. Every
command's --help shows the defaults of its dataclass, field by field.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import subprocess
import sys
import typing

import pytest

from terdagger.cli import COMMANDS, main, parse
from terdagger.errors import UsageError

CLI = [sys.executable, "-m", "terdagger.cli"]
NOPE = "/nonexistent/terdagger"


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    """A file that is not a checkpoint; a 'checkpoint' whose thresholds.json lacks usb; a two_pin store."""
    from terdagger.data import EpisodeStore

    d = tmp_path_factory.mktemp("cli_errors")
    (d / "afile").write_text("not a checkpoint")
    (d / "policy").mkdir()
    (d / "policy" / "last.pt").write_text("")
    (d / "policy" / "thresholds.json").write_text(json.dumps({"two_pin": {"force": 3.0}}))
    EpisodeStore.create(d / "two_pin.zarr", meta={"task": "two_pin", "fps": 50}, image_hw=(48, 64))
    return {"file": str(d / "afile"), "policy": str(d / "policy" / "last.pt"), "store": str(d / "two_pin.zarr"),
            "dir": str(d)}


# (command, arguments, a fragment of the one line): every command with a missing or wrong file and with a bad
# value, run as a user would (a subprocess). `tasks` reads no file and takes no option: an unknown option it is.
TYPED = [
    ("demo", ["--tasks", "usb", "--out", "{file}"], "is a file"),
    ("demo", ["--tasks", "hdmi"], "valid tasks: three_pin, two_pin, usb"),
    ("tasks", ["--bogus"], "--bogus"),
    ("collect", ["--task", "usb", "--out", "{file}"], "is a file"),
    ("collect", ["--task", "usb", "--out", "{dir}/x.zarr", "--image-size", "48by64"], "120x160"),
    ("train", ["--policy", "base", "--data", NOPE, "--out", "{dir}/run"], "does not exist"),
    ("train", ["--policy", "diffusion", "--data", "{dir}", "--out", "{dir}/run"], "'act', 'filic'"),
    ("eval", ["--task", "usb", "--policy", NOPE], "does not exist"),
    ("eval", ["--task", "usb", "--policy", "{file}", "--episodes", "-1"], "episodes must be"),
    ("publish", ["--policy", NOPE, "--out", "{dir}/pub"], "does not exist"),
    ("publish", ["--policy", "{file}", "--out", "{dir}/pub", "--dtype", "bfloat16"], "float16"),
    ("detect-eval", ["--task", "usb", "--policy", NOPE], "does not exist"),
    ("detect-eval", ["--task", "hdmi", "--policy", "{file}"], "valid tasks"),
    ("dagger", ["--task", "usb", "--policy", "{file}", "--out", "{dir}/r"], "no thresholds beside"),
    ("dagger", ["--task", "usb", "--policy", "{file}", "--out", "{dir}/r", "--human-from", "hand"], "insert"),
    ("reproduce", ["--resume-from", NOPE], "no ledger copy"),
    ("reproduce", ["--eval-on", "half"], "test"),
    ("robot", ["check", "--cell", NOPE], "cell config /nonexistent/terdagger does not exist"),
    ("robot", ["eval", "--cell", "{file}"], "robot eval needs --policy"),
    ("diagnose", ["detector", "--task", "usb", "--policy", NOPE], "does not exist"),
    ("diagnose", ["residual", "--task", "usb", "--policy", "{file}"], "detector"),
    ("export", [NOPE, "--out", "{dir}/ds"], "does not exist"),
    ("export", ["{store}", "--out", "{dir}/ds", "--codec", "vp9"], "h264"),
    ("import", ["{dir}", "--out", "{dir}/back.zarr"], "meta/info.json"),
    ("import", ["{dir}", "--out", "{dir}/back.zarr", "--format", "rlds"], "lerobot"),
    ("fleet", ["--policy", NOPE, "--robots", "2"], "does not exist"),
    ("fleet", ["--policy", "{file}", "--robots", "0"], "robots must be"),
    ("compare", [NOPE, NOPE], "does not exist"),
    ("compare", ["{file}", "{file}"], "is not JSON"),
    ("store", ["convert", NOPE, "--out", "{dir}/c.zarr"], "does not exist"),
    ("store", ["convert", "{store}", "--out", "{dir}/c.zarr", "--quality", "101"], "quality"),
    ("view", [NOPE, "--episode", "0"], "does not exist"),
    ("view", ["{store}", "--crf", "60"], "crf"),
]
# more of them, in this process (the same code path, without a Python start each)
MORE = [
    ("tasks", ["usb"], "usb"),
    ("collect", ["--task", "usb", "--episodes", "1", "--out", "{store}"], "two_pin"),  # another task's store
    ("collect", ["--task", "usb", "--out", "{dir}/x.zarr", "--episodes", "-2"], "episodes must be"),
    ("collect", ["--task", "hdmi", "--out", "{dir}/x.zarr"], "valid tasks"),
    ("collect", ["--task", "usb", "--out", "{dir}/x.zarr", "--kind", "human"], "corrective"),
    ("collect", ["--out", "{dir}/x.zarr"], "missing required option(s): --task"),
    ("train", ["--policy", "base", "--data", "{dir}", "--out", "{dir}/run", "--init", NOPE], "does not exist"),
    ("train", ["--policy", "base", "--data", "{dir}", "--out", "{dir}/run", "--epochs", "0"], "epochs must be"),
    ("eval", ["--task", "usb", "--policy", "{file}", "--residual", NOPE], "does not exist"),
    ("eval", ["--task", "usb", "--policy", "{file}", "--seed0", "many"], "--seed0"),
    ("eval", ["--task", "usb", "--policy", "{dir}"], "no manifest.json (not a published folder"),
    ("publish", ["--policy", "{file}", "--out", "{dir}/pub"], "not a readable torch checkpoint"),
    ("publish", ["--policy", "{file}", "--out", "{file}"], "is a file, not a folder"),
    ("detect-eval", ["--task", "usb", "--policy", "{file}", "--stride", "0"], "stride must be"),
    ("dagger", ["--task", "usb", "--policy", NOPE, "--out", "{dir}/r"], "does not exist"),
    ("dagger", ["--task", "usb", "--policy", "{file}", "--out", "{dir}/r", "--detector", "kl"], "force_stalled"),
    ("dagger", ["--task", "usb", "--policy", "{file}", "--out", "{dir}/r", "--detector", "stall",
                "--threshold", "3"], "reads its thresholds"),
    ("dagger", ["--task", "usb", "--policy", "{policy}", "--out", "{dir}/r"], "no 'force_stalled' threshold for task 'usb'"),
    ("dagger", ["--task", "usb", "--policy", "{file}", "--out", "{dir}/r", "--rounds", "2", "--round1", NOPE,
                "{store}"], "does not exist"),
    ("dagger", ["--task", "usb", "--policy", "{file}", "--out", "{dir}/r", "--set", "head"], "KEY=VALUE"),
    ("reproduce", ["--methods", "DAgger"], "valid: Base, ACT"),
    ("reproduce", ["--epochs", "base=many"], "KIND=N"),
    ("reproduce", ["--epochs", "bse=1"], "valid: act, filic, base, residual, finetune"),
    ("reproduce", ["--set", "d_model=3"], "TYPE.KEY=VALUE"),
    ("reproduce", ["--tasks", "usb", "hdmi"], "valid tasks"),
    ("reproduce", ["--set", "residual.head=paper"], "--ter-head"),
    ("view", ["{store}", "--episode", "0"], "episode 0 out of range: "),  # an empty store
    ("view", ["{file}"], "no episode store at"),
    ("view", ["{store}", "--policy", NOPE], "does not exist"),
    ("view", ["{store}", "--n-exec", "0"], "n_exec must be an int >= 1"),
    ("view", ["{store}", "--no-html"], "--no-html needs --rrd"),
    ("store", ["convert", "{store}", "--out", "{store}"], "already exists; pass overwrite"),
    ("store", ["convert", "{store}", "--out", "{dir}", "--overwrite"], "not an episode store (no zarr.json)"),
    ("store", ["convert", "{dir}", "--out", "{dir}/c.zarr"], "is not a terdagger episode store: no zarr.json"),
    ("store", ["convert", "{store}", "--out", "{dir}/c.zarr", "--codec", "avif"], "lossless"),
    ("store", ["convert", "{store}", "--out", "{dir}/c.zarr", "--quality", "0"], "quality must be"),
    ("store", ["compress", "{store}", "--out", "{dir}/c.zarr"], "convert"),
    ("collect", ["--task", "usb", "--out", "{dir}/x.zarr", "--image-codec", "png"], "lossless"),
    ("collect", ["--task", "usb", "--out", "{dir}/x.zarr", "--image-quality", "101"], "image_quality must be"),
]


def test_every_command_has_a_file_case_and_a_value_case():
    for name in COMMANDS:
        assert len([c for c, _, _ in TYPED if c == name]) == (1 if name == "tasks" else 2), name


@pytest.mark.parametrize("command,args,says", TYPED, ids=[f"{c}-{i}" for i, (c, _, _) in enumerate(TYPED)])
def test_a_user_error_is_one_line_and_exit_2(files, command, args, says):
    argv = [command, *(a.format(**files) for a in args)]
    res = subprocess.run([*CLI, *argv], capture_output=True, text=True, timeout=300)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, f"{argv}: exit {res.returncode}\n{res.stderr[-3000:]}"
    assert lines[0].startswith(f"terdagger {command}: error: ") and says in lines[0], lines[0]
    assert not res.stdout.strip()


@pytest.mark.parametrize("command,args,says", MORE, ids=[f"{c}-{i}" for i, (c, _, _) in enumerate(MORE)])
def test_more_user_errors_in_process(files, capsys, command, args, says):
    argv = [command, *(a.format(**files) for a in args)]
    assert main(argv) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"terdagger {command}: error: "), err
    assert says in lines[0], lines[0]


def test_no_command_or_an_unknown_one(capsys):
    for argv, says in (([], "demo, tasks"), (["hdmi"], "valid commands: demo, tasks")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("terdagger: error: ") and says in err[0], err


def test_internal_errors_keep_their_traceback(monkeypatch, capsys):
    """Only the user-error classes become one line: a bug (here a RuntimeError, and a plain ValueError from inside a
    command) propagates with its traceback; a StoreError raised by a command is a user error."""
    from terdagger.data.schema import StoreError

    def fails(exc):
        def run(opts):
            raise exc
        return run

    command = COMMANDS["tasks"]
    for exc in (RuntimeError("a bug"), ValueError("operands could not be broadcast")):
        monkeypatch.setitem(COMMANDS, "tasks", dataclasses.replace(command, run=fails(exc)))
        with pytest.raises(type(exc)):
            main(["tasks"])
    monkeypatch.setitem(COMMANDS, "tasks", dataclasses.replace(command, run=fails(StoreError("x.zarr: another task"))))
    assert main(["tasks"]) == 2
    assert capsys.readouterr().err == "terdagger tasks: error: x.zarr: another task\n"


def test_parse_raises_usage_errors_and_builds_the_dataclasses():
    from terdagger.experiments.config import ReproduceOptions, RoundOptions

    opts = parse(["dagger", "--task", "usb", "--policy", "p.pt", "--out", "o", "--set", "a=1", "--set", "b=2"])
    assert isinstance(opts, RoundOptions) and opts.residual_overrides == {"a": "1", "b": "2"}
    rep = parse(["reproduce", "--set", "base.d_model=32", "--set", "base.n_heads=2", "--set", "residual.d_model=64",
                 "--epochs", "base=1", "--epochs", "act=2", "--image-size", "48x64", "--ablation-tasks", "--no-videos"])
    assert isinstance(rep, ReproduceOptions)
    cfg = rep.config  # (its recipe comes from experiments.reproduce: tests/test_ledger_and_epoch_cap.py)
    assert cfg.overrides == {"base": {"d_model": "32", "n_heads": "2"}, "residual": {"d_model": "64"}}
    assert cfg.epochs == {"base": 1, "act": 2} and cfg.image_hw == (48, 64) and cfg.ablation_tasks == ()
    assert not cfg.videos
    with pytest.raises(UsageError, match="480x640"):
        parse(["collect", "--task", "usb", "--out", "o", "--image-size", "481x64"])


def test_a_list_flag_given_twice_is_refused_not_cut_to_its_last_use():
    """tyro keeps only the last of ``--residual A --residual B``; the CLI refuses it (``--set`` and ``--epochs``
    stay repeatable), and ``--residual A B`` keeps both."""
    with pytest.raises(UsageError, match=r"--residual was given 2 times; give all its values after one --residual"):
        parse(["eval", "--task", "usb", "--policy", "p.pt", "--residual", "a.pt", "--residual=b.pt"])
    with pytest.raises(UsageError, match="--tasks was given 2 times"):
        parse(["reproduce", "--tasks", "usb", "--tasks", "two_pin"])
    both = parse(["eval", "--task", "usb", "--policy", "p.pt", "--residual", "a.pt", "b.pt"])
    assert [p.name for p in both.residual] == ["a.pt", "b.pt"]


# flags that are not their field's name
FLAG = {"residual_overrides": "set", "overrides": "set", "image_hw": "image-size"}


def _flag_entries(text: str) -> dict[str, str]:
    """--help's boxes -> {flag: its entry, on one line}. An entry starts at the box's left edge ('│ --flag'; a
    positional argument: '│ NAME', its field's name in capitals)."""
    entries: dict[str, str] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("│ --") or re.match(r"│ [A-Z]+ ", line):
            current = re.match(r"│ (--[\w-]+|[A-Z]+)", line).group(1)
            entries[current] = ""
        elif not line.startswith("│"):
            current = None
        if current is not None:
            entries[current] += " " + line.strip("│ \n")
    return {k: " ".join(v.split()) for k, v in entries.items()}


def _fields(cls) -> list[tuple[str, dataclasses.Field]]:
    """The fields that are options: nested dataclasses (reproduce's config) flattened, suppressed ones left out."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        if "Suppress" in repr(hints[f.name]):
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            out += _fields(type(default))
        else:
            out.append((f.name, f))
    return out


def _shown(name: str, value) -> str:
    if name in ("image_size", "image_hw") and isinstance(value, tuple):
        return f"{value[0]}x{value[1]}"
    if isinstance(value, (tuple, list)):
        return " ".join(map(str, value))
    return str(value)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_help_shows_the_dataclass_defaults(name, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # (fewer wrapped lines)
    out = io.TextIOWrapper(io.BytesIO(), encoding="utf-8")  # a UTF-8 stdout: tyro draws its boxes
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc:
        parse([name, "--help"])
    assert exc.value.code in (0, None)
    out.flush()
    entries = _flag_entries(out.buffer.getvalue().decode())
    options = _fields(COMMANDS[name].options)
    assert len(entries) == len(options), sorted(entries)  # (-h, --help is not an entry here)
    for field_name, f in options:
        positional = "Positional" in str(f.type)
        flag = field_name.upper() if positional else "--" + FLAG.get(field_name, field_name).replace("_", "-")
        entry = entries[flag]
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            assert entry.endswith("(required)"), entry
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if isinstance(default, dict):  # repeatable KEY=VALUE, empty by default
            assert default == {} and entry.endswith("(repeatable)"), entry
            continue
        shown = re.findall(r"\(default: ([^()]*)\)", entry)
        assert shown and shown[-1] == _shown(field_name, default), (field_name, entry)
        assert "(default: " not in entry.removesuffix(f"(default: {shown[-1]})"), entry  # one default, at the end

