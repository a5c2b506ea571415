"""The ledger's file fingerprints and lazy remaking: a finished stage whose files are gone is made again only
when a stage that needs them runs, and only if it comes out as recorded."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from terdagger.experiments.ledger import (
    Ledger,
    Redo,
    StagesInvalidated,
    check_simulator,
    fingerprint,
    import_stages,
    machine,
    need,
    recorded,
)
from terdagger.training.synthetic import write_synthetic_store


def test_a_store_fingerprint_is_its_content_not_its_files(tmp_path):
    a = write_synthetic_store(tmp_path / "a.zarr", 2, 7, (8, 8), seed=3)
    b = write_synthetic_store(tmp_path / "b.zarr", 2, 7, (8, 8), seed=3)  # the same episodes, written later
    c = write_synthetic_store(tmp_path / "c.zarr", 2, 7, (8, 8), seed=4)
    assert fingerprint(a) == fingerprint(b) != fingerprint(c)


def test_a_checkpoint_fingerprint_is_its_weights_and_statistics_not_its_meta(tmp_path):
    def save(name, w, meta):
        torch.save({"model": {"w": w}, "normalizer": {"mean": torch.zeros(3)}, "meta": meta}, tmp_path / name)
        return tmp_path / name

    w = torch.arange(6.0).reshape(2, 3)
    first, later = save("a.pt", w, {"seconds": 1.0}), save("b.pt", w.clone(), {"seconds": 9.0})
    nudged = save("c.pt", w + torch.tensor(1e-6), {"seconds": 1.0})
    assert fingerprint(first) == fingerprint(later) != fingerprint(nudged)


def _writer(path, text, calls):
    def make():
        calls.append(text)
        path.write_text(text)
        return str(path)

    return make


def test_a_stage_whose_file_is_gone_is_made_again_only_when_needed(tmp_path):
    ledger, calls = Ledger(tmp_path / "stages.json"), []
    demos = tmp_path / "demos.txt"
    out = ledger.run("demos", _writer(demos, "episodes", calls))
    cell = ledger.run("eval", lambda: {"rate": len(open(need(out)).read()) / 10})
    assert json.loads((tmp_path / "stages.json").read_text())["demos"]["files"] == {str(demos): fingerprint(demos)}
    demos.unlink()  # a new machine: only the ledger is left
    again = Ledger(tmp_path / "stages.json")
    d = again.run("demos", _writer(demos, "episodes", calls))
    assert isinstance(d, Redo) and recorded(d) == str(demos)
    assert again.run("eval", lambda: pytest.fail("a finished stage ran again")) == cell
    assert calls == ["episodes"] and not demos.exists()  # nothing needed the demonstrations
    assert again.run("train", lambda: need(d) + need(d)) == 2 * str(demos)  # needed: made again, once
    assert calls == ["episodes", "episodes"] and demos.read_text() == "episodes"
    entry = json.loads((tmp_path / "stages.json").read_text())["demos"]
    assert len(entry["redone_seconds"]) == 1 and entry["files"] == {str(demos): fingerprint(demos)}
    assert Ledger(tmp_path / "stages.json").run("demos", pytest.fail) == str(demos)  # here again: no Redo


def test_a_stage_made_again_differently_drops_just_the_stages_that_needed_it(tmp_path):
    """demos -> base -> corrections -> eval; act needs demos only. The base remade on "another machine" comes
    out different: corrections and eval (made from the first base) are dropped, act and demos stay."""
    ledger = Ledger(tmp_path / "stages.json")
    f = {k: tmp_path / f"{k}.txt" for k in ("demos", "base", "corrections", "act")}
    demos = ledger.run("demos", _writer(f["demos"], "episodes", []))
    base = ledger.run("base", lambda: need(demos) and _writer(f["base"], "weights", [])())
    corr = ledger.run("corrections", lambda: need(base) and _writer(f["corrections"], "takeovers", [])())
    ledger.run("eval", lambda: {"rate": len(open(need(corr)).read())})
    ledger.run("act", lambda: need(demos) and _writer(f["act"], "act weights", [])())
    assert [ledger.data[k].get("needs") for k in ("demos", "base", "corrections", "eval", "act")] == \
        [None, ["demos"], ["base"], ["corrections"], ["demos"]]
    assert ledger.dependents("base") == ["corrections", "eval"]
    first = ledger.data["base"]
    f["base"].unlink()
    again = Ledger(tmp_path / "stages.json")
    r = again.run("base", lambda: need(demos) and _writer(f["base"], "other weights", [])())
    with pytest.raises(StagesInvalidated, match=r"base was made again .* differs .*base.txt \(recorded [0-9a-f]{12}"
                                                r".*2 stage\(s\) that needed it were dropped.*corrections, eval") as e:
        again.run("train", lambda: need(r))
    assert e.value.dropped == ["corrections", "eval"]
    data = Ledger(tmp_path / "stages.json").data
    assert sorted(data) == ["act", "base", "demos"]  # "train" did not finish either
    assert data["base"]["files"] == {str(f["base"]): fingerprint(f["base"])} != first["files"]
    assert data["base"]["replaced"] == first and data["base"]["needs"] == ["demos"]


def test_each_stage_records_its_machine_and_a_differing_remake_names_what_changed(tmp_path):
    ledger = Ledger(tmp_path / "stages.json")
    base_file = tmp_path / "base.txt"
    ledger.run("base", _writer(base_file, "weights", []))
    here = machine()
    assert ledger.data["base"]["machine"] == here and here["cores"] >= 1 and here["torch"] == torch.__version__
    data = json.loads((tmp_path / "stages.json").read_text())
    data["base"]["machine"] = {**here, "cpu": "Another CPU", "simd": ["avx", "avx2", "avx512f"]}
    (tmp_path / "stages.json").write_text(json.dumps(data))
    base_file.unlink()
    again = Ledger(tmp_path / "stages.json")
    r = again.run("base", _writer(base_file, "other weights", []))
    with pytest.raises(StagesInvalidated, match=r"machine changed: cpu Another CPU -> .*simd \['avx', 'avx2', "
                                                r"'avx512f'\] -> "):
        again.run("train", lambda: need(r))
    assert Ledger(tmp_path / "stages.json").data["base"]["machine"] == here  # the remade one's


def test_a_ledger_copy_goes_on_in_a_fresh_work_folder(tmp_path):
    old, fresh, copy = tmp_path / "old", tmp_path / "fresh", tmp_path / "results" / "ledger"
    old.mkdir()
    check_simulator(old, ["usb"])
    ledger = Ledger(old / "stages.json")
    ledger.run("usb/demos", _writer(old / "demos.txt", "episodes", []))
    ledger.run("two_pin/demos", _writer(old / "pins.txt", "pins", []))
    ledger.save_copy(copy, ["usb"])
    assert set(json.loads((copy / "stages.json").read_text())) == {"usb/demos"}
    for f in old.iterdir():
        f.unlink()
    old.rmdir()  # the machine is gone; the results folder (in git) kept the copy
    assert import_stages(copy, fresh, "usb") == ["usb/demos"]
    moved = fresh / "demos.txt"  # the stage now writes into the fresh folder: compared by content, not path
    r = Ledger(fresh / "stages.json").run("usb/demos", _writer(moved, "episodes", []))
    assert need(r) == str(moved)
    assert Ledger(fresh / "stages.json").data["usb/demos"]["files"] == {str(moved): fingerprint(moved)}


def test_a_stage_recorded_before_fingerprints_gets_them_while_its_files_are_here(tmp_path):
    (tmp_path / "base.txt").write_text("weights")
    (tmp_path / "stages.json").write_text(json.dumps({"base": {"output": str(tmp_path / "base.txt"), "seconds": 3.0}}))
    assert Ledger(tmp_path / "stages.json").run("base", pytest.fail) == str(tmp_path / "base.txt")
    entry = json.loads((tmp_path / "stages.json").read_text())["base"]
    assert entry == {"output": str(tmp_path / "base.txt"), "seconds": 3.0,
                     "files": {str(tmp_path / "base.txt"): fingerprint(tmp_path / "base.txt")}}


def test_the_copy_beside_the_report_follows_every_finished_stage(tmp_path):
    copy = tmp_path / "res" / "ledger"
    ledger = Ledger(tmp_path / "stages.json", copy_to=(copy, ("usb",)))
    ledger.run("usb/demos", lambda: "d")
    ledger.run("two_pin/demos", lambda: "p")
    usb_only = {"usb/demos": {"output": "d", "seconds": pytest.approx(0, abs=1), "machine": machine()}}
    assert json.loads((copy / "stages.json").read_text()) == usb_only


def test_another_parts_stage_is_its_output_none_while_unfinished_and_a_redo_once_its_files_are_gone(tmp_path):
    """``--part ablations`` reads the main part's stages with ``Ledger.finished``: on a new machine (files gone)
    it must be able to make the corrections again for a Table 5 / 6 residual, not fail on a missing store."""
    ledger, calls = Ledger(tmp_path / "stages.json"), []
    demos = tmp_path / "demos.txt"
    assert ledger.finished("demos", _writer(demos, "episodes", calls)) is None  # the other part is not done
    ledger.run("demos", _writer(demos, "episodes", calls))
    assert Ledger(tmp_path / "stages.json").finished("demos", pytest.fail) == str(demos)
    demos.unlink()
    r = Ledger(tmp_path / "stages.json").finished("demos", _writer(demos, "episodes", calls))
    assert isinstance(r, Redo) and calls == ["episodes"]  # nothing made until a stage needs it
    assert Ledger(tmp_path / "stages.json").run("train", lambda: need(r)) == str(demos)
    assert calls == ["episodes", "episodes"] and demos.read_text() == "episodes"
    assert Ledger(tmp_path / "stages.json").data["train"]["needs"] == ["demos"]


def _need_demos(path, start, out_q):
    import time

    ledger = Ledger(path / "stages.json")
    demos = path / "demos.txt"

    def make():
        out_q.put("made")
        time.sleep(1.0)  # long enough for the other process to ask for it meanwhile
        demos.write_text("episodes")
        return str(demos)

    r = ledger.finished("demos", make)
    start.wait(30)
    out_q.put(need(r))


def test_two_processes_needing_one_gone_stage_make_it_once(tmp_path):
    """``--part main`` and ``--part ablations`` on a new machine both need the base policy: one makes it, the
    other waits for it and takes what it made (rather than both writing one checkpoint at once)."""
    import multiprocessing as mp

    demos = tmp_path / "demos.txt"
    Ledger(tmp_path / "stages.json").run("demos", _writer(demos, "episodes", []))
    demos.unlink()
    ctx = mp.get_context("spawn")
    start, out_q = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_need_demos, args=(tmp_path, start, out_q)) for _ in range(2)]
    for p in procs:
        p.start()
    start.set()
    for p in procs:
        p.join(60)
    said = [out_q.get(timeout=5) for _ in range(3)]
    assert all(p.exitcode == 0 for p in procs)
    assert sorted(said) == sorted(["made", str(demos), str(demos)])  # made once, both got it
    assert len(Ledger(tmp_path / "stages.json").data["demos"]["redone_seconds"]) == 1


def test_a_fact_read_from_a_stages_files_is_kept_for_when_they_are_gone(tmp_path):
    ledger, f = Ledger(tmp_path / "stages.json"), tmp_path / "metrics.csv"
    ledger.run("train", _writer(f, "12.5", []))

    def read():
        return float(f.read_text()) if f.exists() else None

    assert ledger.kept("train", "epoch_seconds", read) == 12.5
    f.write_text("20.0")  # resumed, more epochs: the files win
    assert ledger.kept("train", "epoch_seconds", read) == 20.0
    f.unlink()
    again = Ledger(tmp_path / "stages.json")
    assert again.kept("train", "epoch_seconds", read) == 20.0
    assert again.kept("never ran", "epoch_seconds", read) is None and "never ran" not in again.data
    assert again.kept("never ran", "epoch_seconds", lambda: 3.0) == 3.0  # read, not kept: nothing to keep it in
    assert "never ran" not in Ledger(tmp_path / "stages.json").data


def test_each_stage_made_again_counts_its_own_time_not_its_inputs(tmp_path):
    """demos -> base -> train, the first two's files gone: train's wall time holds remaking both, but each
    stage's recorded seconds are its own (the remakes are the enclosing stage's remade_inputs_seconds)."""
    import time

    def slow(path, seconds, *inputs):
        def make():
            for x in inputs:
                need(x)
            time.sleep(seconds)
            path.write_text(path.name)
            return str(path)

        return make

    ledger = Ledger(tmp_path / "stages.json")
    demos = ledger.run("demos", slow(tmp_path / "demos.txt", 0.0))
    base = ledger.run("base", slow(tmp_path / "base.txt", 0.0, demos))
    for f in ("demos.txt", "base.txt"):
        (tmp_path / f).unlink()
    again = Ledger(tmp_path / "stages.json")
    d = again.run("demos", slow(tmp_path / "demos.txt", 0.6))
    b = again.run("base", slow(tmp_path / "base.txt", 0.3, d))
    assert isinstance(b, Redo) and base == recorded(b)
    again.run("train", slow(tmp_path / "train.txt", 0.1, b))
    data = Ledger(tmp_path / "stages.json").data
    assert data["demos"]["redone_seconds"][0] == pytest.approx(0.6, abs=0.15)
    assert data["base"]["redone_seconds"][0] == pytest.approx(0.3, abs=0.15)
    assert data["train"]["seconds"] == pytest.approx(0.1, abs=0.15)
    assert data["train"]["remade_inputs_seconds"] == pytest.approx(0.9, abs=0.2)
    assert "remade_inputs_seconds" not in data["base"]  # a first run that remade nothing
