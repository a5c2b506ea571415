"""The stage executor and the scheduler (terdagger.experiments.stages / .schedule) on small file-writing stages."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import pytest

from terdagger.experiments.ledger import Ledger, fingerprint, read_ledger
from terdagger.experiments.schedule import critical_path, priorities, progress, run_graph
from terdagger.experiments.stages import Graph, Stage, StageContext, Status, migrate, run_stage, stage_key


def _calls(ctx: StageContext) -> list[str]:
    path = ctx.work / "calls.log"
    return path.read_text().split() if path.exists() else []


def _log_call(ctx, name):
    with open(ctx.work / "calls.log", "a") as f:
        f.write(name + "\n")


def _write(ctx, p, inputs, outputs):
    """outputs[0] = params' text + every input file's text (+ the work folder's "numerics": another machine)."""
    _log_call(ctx, p["name"])
    numerics = ctx.work / "numerics"
    text = p["text"] + (numerics.read_text() if numerics.exists() else "") + "".join(Path(i["path"]).read_text() for role in sorted(inputs) for i in inputs[role])
    outputs[0].parent.mkdir(parents=True, exist_ok=True)
    outputs[0].write_text(text)
    return {"path": str(outputs[0])}


def _count(ctx, p, inputs, outputs):
    """A cell: the length of its input's text (no file)."""
    _log_call(ctx, p["name"])
    return {"n": len(Path(inputs["data"][0]["path"]).read_text())}


def _resumable(ctx, p, inputs, outputs):
    """Writes p["n"] chunks into its folder, one per call step; dies (os._exit) after p["die_after"] chunks on its
    first run, as a kill would; a rerun continues from the chunks that are there."""
    _log_call(ctx, p["name"])
    folder = outputs[0].parent
    folder.mkdir(parents=True, exist_ok=True)
    done = sorted(folder.glob("chunk*"))
    for i in range(len(done), p["n"]):
        (folder / f"chunk{i}").write_text(str(i))
        if i + 1 == p["die_after"] and not (ctx.work / "died").exists():
            (ctx.work / "died").write_text("")
            os._exit(1)
    outputs[0].write_text(",".join(f.read_text() for f in sorted(folder.glob("chunk*"))))
    return {"path": str(outputs[0]), "resumed_from": len(done)}


def _sleep(ctx, p, inputs, outputs):
    """Records when it ran (into the work folder), sleeping in between. With ``meet``: first says it started and
    waits (at most 60 s) for that stage to have started too, and records whether it did (no timing assumption:
    under load a worker process can take seconds to start)."""
    t0 = time.time()
    met = None
    if p.get("meet"):
        (ctx.work / f"{p['name']}.started").touch()
        deadline = time.time() + 60.0
        while not (ctx.work / f"{p['meet']}.started").exists() and time.time() < deadline:
            time.sleep(0.01)
        met = (ctx.work / f"{p['meet']}.started").exists()
    time.sleep(p["s"])
    (ctx.work / f"{p['name']}.times").write_text(json.dumps([t0, time.time(), met]))
    _log_call(ctx, p["name"])
    return {"slept": p["s"]}


def _ctx(tmp_path) -> StageContext:
    work = tmp_path / "work"
    work.mkdir(exist_ok=True)
    return StageContext(work=work, ledger=work / "stages.json", results=tmp_path / "res")


def _w(name, text, *inputs, fn=_write, out=None, **kw):
    return Stage(
        name=name,
        fn=fn,
        params={"name": name, "text": text, **kw.pop("params", {})},
        inputs=tuple(("data", i) for i in inputs),
        outputs=(out or f"{name}.txt",) if fn is not _count else (),
        task="t",
        **kw,
    )


def _chain(demos="episodes", base="weights"):
    """demos -> base -> eval; act reads demos."""
    return Graph([_w("demos", demos), _w("base", base, "demos"), _w("eval", "", "base", fn=_count),
                  _w("act", "act", "demos")])  # fmt: skip


def test_a_stage_runs_once_and_its_record_says_what_it_made(tmp_path):
    ctx, graph = _ctx(tmp_path), _chain()
    assert run_graph(graph, ctx, log=lambda m: None) == {n: "ran" for n in ("demos", "base", "act", "eval")}
    assert run_graph(graph, ctx, log=lambda m: None) == {}  # everything done: nothing runs
    assert sorted(_calls(ctx)) == ["act", "base", "demos", "eval"]
    stages = read_ledger(ctx.ledger)["stages"]
    assert stages["eval"]["output"] == {"n": len("weightsepisodes")}
    base = ctx.work / "base.txt"
    assert stages["base"]["files"] == {str(base): fingerprint(base)} and stages["base"]["inputs"] == ["demos"]
    assert stages["base"]["key"] == stage_key(graph["base"], stages)
    assert run_stage(graph["base"], ctx) == "skipped"  # (another process's view: done meanwhile)


def test_the_key_changes_with_an_input_or_a_parameter_and_only_the_readers_run_again(tmp_path):
    ctx = _ctx(tmp_path)
    run_graph(_chain(), ctx, log=lambda m: None)
    first = read_ledger(ctx.ledger)["stages"]
    changed = _chain(base="other weights")  # a parameter of base: base, then eval (its reader), run again
    assert stage_key(changed["base"], first) != first["base"]["key"]
    assert stage_key(changed["act"], first) == first["act"]["key"]
    assert set(run_graph(changed, ctx, log=lambda m: None)) == {"base", "eval"}
    second = read_ledger(ctx.ledger)["stages"]
    assert second["eval"]["output"] == {"n": len("other weightsepisodes")}
    assert second["eval"]["key"] != first["eval"]["key"] and second["act"] == first["act"]
    # the demonstrations change: everything that reads them, directly or not
    assert set(run_graph(_chain(demos="more episodes", base="other weights"), ctx, log=lambda m: None)) == {
        "demos", "base", "eval", "act"}  # fmt: skip


def _run_in_child(graph, ctx):
    run_graph(graph, ctx, log=lambda m: None)


def test_a_stage_killed_mid_way_resumes_from_what_it_left(tmp_path):
    ctx = _ctx(tmp_path)
    stage = Stage(name="train", fn=_resumable, params={"name": "train", "n": 5, "die_after": 3},
                  outputs=("train/last.txt",), scratch=("train",), task="t")  # fmt: skip
    graph = Graph([stage])
    p = mp.get_context("spawn").Process(target=_run_in_child, args=(graph, ctx))
    p.start()
    p.join(120)
    assert p.exitcode == 1 and "train" not in read_ledger(ctx.ledger)["stages"]  # killed: nothing recorded
    assert len(list((ctx.work / "train").glob("chunk*"))) == 3
    assert run_graph(graph, ctx, log=lambda m: None) == {"train": "ran"}
    entry = read_ledger(ctx.ledger)["stages"]["train"]
    assert entry["output"]["resumed_from"] == 3 and (ctx.work / "train/last.txt").read_text() == "0,1,2,3,4"
    # under another key (another parameter) what the old run left is removed first: a fresh run
    other = Graph([Stage(**{**stage.__dict__, "params": {**stage.params, "n": 2}})])
    run_graph(other, ctx, log=lambda m: None)
    entry = read_ledger(ctx.ledger)["stages"]["train"]
    assert entry["output"]["resumed_from"] == 0 and (ctx.work / "train/last.txt").read_text() == "0,1"


def test_a_stage_that_raises_is_not_recorded_and_its_time_is_kept(tmp_path):
    def boom(ctx, p, inputs, outputs):
        raise RuntimeError("no")

    ctx = _ctx(tmp_path)
    with pytest.raises(RuntimeError, match="no"):
        run_graph(Graph([Stage(name="x", fn=boom, task="t")]), ctx, log=lambda m: None)
    data = read_ledger(ctx.ledger)
    assert "x" not in data["stages"] and data["attempts"]["x"][0]["error"] == "RuntimeError: no"


def test_files_gone_are_made_again_only_for_a_stage_that_needs_them(tmp_path):
    ctx = _ctx(tmp_path)
    graph = _chain()
    run_graph(graph, ctx, log=lambda m: None)
    for f in ("demos.txt", "base.txt"):
        (ctx.work / f).unlink()  # a new machine: only the ledger is left
    assert run_graph(graph, ctx, log=lambda m: None) == {}  # every stage done: nothing needs the files
    assert not (ctx.work / "demos.txt").exists()
    graph2 = Graph([*graph, _w("retrain", "r", "demos", "base")])  # a new stage reads both
    assert run_graph(graph2, ctx, log=lambda m: None) == {"demos": "remade", "base": "remade", "retrain": "ran"}
    stages = read_ledger(ctx.ledger)["stages"]
    assert len(stages["base"]["redone_seconds"]) == 1 and "replaced" not in stages["base"]
    assert Status(graph2, stages).done("eval")  # its input came out as recorded: still done


def test_a_remade_stage_that_differs_replaces_its_record_and_its_readers_run_again(tmp_path):
    ctx = _ctx(tmp_path)
    run_graph(_chain(), ctx, log=lambda m: None)
    first = read_ledger(ctx.ledger)["stages"]
    (ctx.work / "base.txt").unlink()
    (ctx.work / "numerics").write_text("~")  # this machine's floats differ
    graph = Graph([*_chain(), _w("retrain", "r", "base")])
    happened = run_graph(graph, ctx, log=lambda m: None)
    assert happened == {"base": "replaced", "retrain": "ran", "eval": "ran"}  # eval was made from the old base
    now = read_ledger(ctx.ledger)["stages"]
    assert now["base"]["replaced"]["files"] == first["base"]["files"] != now["base"]["files"]
    assert "differs" in now["base"]["note"] and "same machine type" in now["base"]["note"]
    assert now["eval"]["output"] == {"n": len("weights~episodes")} and now["act"] == first["act"]


def _graph_run(tmp_path_str, jobs):
    ctx = _ctx(Path(tmp_path_str))
    run_graph(_sleepy(), ctx, jobs=jobs, log=lambda m: None)


def _sleepy(meet: bool = False):
    def s(name, *inputs, secs=1.5, other=None):
        params = {"name": name, "s": secs, **({"meet": other} if meet and other else {})}
        return Stage(name=name, fn=_sleep, params=params, inputs=tuple(("x", i) for i in inputs), task=name[0])

    return Graph([s("a", other="b"), s("b", other="a"), s("c", "a", "b", secs=0.1)])


def test_the_scheduler_overlaps_independent_stages_and_a_dependent_one_waits(tmp_path):
    ctx = _ctx(tmp_path)
    assert set(run_graph(_sleepy(meet=True), ctx, jobs=2, log=lambda m: None)) == {"a", "b", "c"}
    t = {n: json.loads((ctx.work / f"{n}.times").read_text()) for n in "abc"}
    assert t["a"][2] and t["b"][2]  # a and b ran at the same time: each saw the other start
    assert t["c"][0] >= max(t["a"][1], t["b"][1])  # c waited for both
    assert sorted(_calls(ctx)) == ["a", "b", "c"]


def test_two_processes_on_one_ledger_do_not_run_a_stage_twice(tmp_path):
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_graph_run, args=(str(tmp_path), 1)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    calls = _calls(_ctx(tmp_path))
    assert sorted(calls) == ["a", "b", "c"]  # each stage once, whichever process made it
    stages = read_ledger(tmp_path / "work" / "stages.json")["stages"]
    assert set(stages) == {"a", "b", "c"}


def test_priorities_and_the_critical_path_follow_the_longest_chain():
    g = Graph([Stage(name="d", fn=_write, task="t", cost=1), Stage(name="b", fn=_write, task="t", cost=20,
               inputs=(("x", "d"),)), Stage(name="a", fn=_write, task="t", cost=2, inputs=(("x", "d"),)),
               Stage(name="e", fn=_write, task="t", cost=3, inputs=(("x", "b"), ("y", "a")))])  # fmt: skip
    prio = priorities(g, set(g.stages))
    assert prio == {"e": 3, "b": 23, "a": 5, "d": 24}
    cp = critical_path(g, {"d": 10.0, "b": 5.0, "a": 30.0, "e": 1.0})
    assert cp == {"stages": ["d", "a", "e"], "seconds": 41.0}


def test_progress_counts_the_stages_done_and_estimates_what_is_left_from_their_seconds_per_cost():
    g = Graph([Stage(name="d", fn=_write, task="t", cost=1), Stage(name="b", fn=_write, task="t", cost=20,
               inputs=(("x", "d"),)), Stage(name="a", fn=_write, task="t", cost=3, inputs=(("x", "d"),))])  # fmt: skip
    recorded = {"d": {"key": stage_key(g["d"], {}), "seconds": 120.0}}
    status = Status(g, recorded)
    # 120 s for 1 unit of cost; 23 units left -> 46 min on 1 job, 23 on 2
    assert progress(g, status, set(g.stages)) == "1/3 stages done, ~46 min left"
    assert progress(g, status, set(g.stages), jobs=2) == "1/3 stages done, ~23 min left"
    recorded["d"]["seconds"] = 600.0
    assert progress(g, Status(g, recorded), set(g.stages)) == "1/3 stages done, ~3.8 h left"
    assert progress(g, Status(g, {}), {"d", "a"}) == "0/2 stages done"  # nothing timed yet: no estimate


def test_a_version_1_ledger_is_migrated_once(tmp_path):
    ctx = _ctx(tmp_path)
    (ctx.work / "demos.txt").write_text("episodes")
    v1 = {
        "t/demos": {"output": str(ctx.work / "demos.txt"), "seconds": 3.0,
                    "files": {str(ctx.work / "demos.txt"): fingerprint(ctx.work / "demos.txt")}},
        "t/eval/Base": {"output": {"rate": 0.5}, "seconds": 1.0},
    }  # fmt: skip
    ctx.ledger.write_text(json.dumps(v1))
    with pytest.raises(ValueError, match="version 1.*migrate"):
        read_ledger(ctx.ledger)
    graph = Graph([_w("demos", "episodes", out="demos.txt"), _w("base", "w", "demos")])

    def rename(name, entry):
        return ("demos", {"path": entry["output"]}) if name == "t/demos" else None

    assert migrate(ctx.ledger, graph, rename) == ["demos"]
    assert migrate(ctx.ledger, graph, rename) is None  # once
    data = read_ledger(ctx.ledger)
    assert data["version"] == 2 and set(data["stages"]) == {"demos"}
    assert data["stages"]["demos"]["key"] == stage_key(graph["demos"], {}) and data["stages"]["demos"]["seconds"] == 3
    assert json.loads((ctx.work / "stages.v1.json").read_text()) == v1
    assert run_graph(graph, ctx, log=lambda m: None) == {"base": "ran"}  # the migrated stage is done


def test_the_ledger_copy_and_import_keep_a_tasks_stages_and_test_evaluations(tmp_path):
    from terdagger.experiments.ledger import check_simulator, import_stages

    ctx = _ctx(tmp_path)
    check_simulator(ctx.work, ["usb"])
    ledger = Ledger(ctx.ledger, copy_to=(tmp_path / "copy", ("usb",)))
    ledger.record("usb/demos", {"key": "k", "output": {"path": "x"}, "seconds": 1.0})
    ledger.record("two_pin/demos", {"key": "k2", "output": {"path": "y"}, "seconds": 1.0})
    ledger.record_test_evaluation({"task": "usb", "stage": "usb/s0/test/Base", "configuration": "c"})
    copy = read_ledger(tmp_path / "copy" / "stages.json")
    assert set(copy["stages"]) == {"usb/demos"} and len(copy["test_evaluations"]) == 1
    fresh = tmp_path / "fresh"
    assert import_stages(tmp_path / "copy", fresh, "usb") == ["usb/demos"]
    assert import_stages(tmp_path / "copy", fresh, "usb") == []  # what it has stays its own
    assert len(read_ledger(fresh / "stages.json")["test_evaluations"]) == 1


def test_a_cells_evaluation_takes_one_torch_thread_whatever_the_stages_threads(tmp_path, monkeypatch):
    """As `terdagger eval` does, so a published checkpoint's evaluation gives the cell's outcomes (floats differ
    between thread counts)."""
    from terdagger.experiments import evaluate, reproduce

    seen = {}

    def fake_evaluate(*args, **kw):
        seen.update(kw)
        raise RuntimeError("stop here")

    monkeypatch.setattr(evaluate, "evaluate_policy", fake_evaluate)
    ctx = StageContext(work=tmp_path, ledger=tmp_path / "stages.json", results=tmp_path / "res", threads=2)
    p = {"task": "usb", "trials": 2, "sealed": False, "max_steps": 5, "batch": 8, "test_range": 0}
    with pytest.raises(RuntimeError, match="stop here"):
        reproduce._evaluate(ctx, p, {"policy": [{"path": "base.pt"}]}, [])
    assert seen["threads"] == 1 and seen["batch"] == 8
