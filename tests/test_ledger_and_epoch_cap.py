"""The reproduction's stage ledger (shared by several processes) and the per-epoch sample cap."""

from __future__ import annotations

import json
import multiprocessing as mp

import numpy as np
import pytest

from terdagger.errors import UsageError
from terdagger.experiments.ledger import Ledger, check_simulator, import_stages, read_ledger


def _finish_stages(path, prefix, n):
    ledger = Ledger(path)
    for i in range(n):
        ledger.record(f"{prefix}/{i}", {"key": str(i), "output": {"path": f"{prefix}-{i}"}, "seconds": 0.0})


def test_two_processes_sharing_a_ledger_keep_each_others_stages(tmp_path):
    path = tmp_path / "stages.json"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_finish_stages, args=(path, p, 25)) for p in ("usb", "two_pin")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(300)  # (spawned interpreters start slowly on a loaded 2-core machine)
        assert p.exitcode == 0
    data = read_ledger(path)["stages"]
    assert sorted(data) == sorted([f"usb/{i}" for i in range(25)] + [f"two_pin/{i}" for i in range(25)])
    assert data["two_pin/3"]["output"] == {"path": "two_pin-3"}


def test_a_work_folder_from_another_simulator_is_refused(tmp_path):
    """A fresh folder records the simulator. A folder with stages and no record is refused; one that differs only
    in the pin collider is refused for a task with round pins, while usb (boxes only, bit-identical under either
    collider) goes on."""
    from terdagger.sim.scene import SIMULATOR

    fresh = tmp_path / "fresh"
    fresh.mkdir()
    check_simulator(fresh, ["two_pin"])
    assert json.loads((fresh / "simulator.json").read_text()) == SIMULATOR
    Ledger(fresh / "stages.json").record("a", {"key": "k", "output": {}, "seconds": 0.0})
    check_simulator(fresh, ["usb", "two_pin"])  # the same simulator: goes on
    unrecorded = tmp_path / "unrecorded"
    unrecorded.mkdir()
    Ledger(unrecorded / "stages.json").record("a", {"key": "k", "output": {}, "seconds": 0.0})
    with pytest.raises(UsageError, match="no simulator.json"):
        check_simulator(unrecorded, ["usb"])
    other = tmp_path / "other"
    other.mkdir()
    (other / "simulator.json").write_text(json.dumps({**SIMULATOR, "pin_collider": "native_ccd"}))
    check_simulator(other, ["usb"])
    with pytest.raises(UsageError, match="two_pin stages run on simulator .*native_ccd"):
        check_simulator(other, ["usb", "two_pin"])
    (fresh / "simulator.json").write_text(json.dumps({**SIMULATOR, "pin_collider": "other"}))
    with pytest.raises(UsageError, match="new --work"):
        check_simulator(fresh, ["three_pin"])


class _Plan:
    def __init__(self, n):
        self.n = n

    def plan(self, sampling, rng):
        return [(0, int(i)) for i in rng.permutation(self.n)]


def test_items_per_epoch_caps_an_epoch_with_fresh_samples_each_epoch():
    from terdagger.training.config import make_train_config
    from terdagger.training.loop import _epoch_plan

    cfg = make_train_config("cpu", "residual", ["x.zarr"], "out")
    assert cfg.items_per_epoch == 2048  # the cpu profile's residual cap
    ds = _Plan(10_000)
    e0, e1 = _epoch_plan(ds, cfg, 0), _epoch_plan(ds, cfg, 1)
    assert len(e0) == len(e1) == 2048
    assert len(set(e0)) == 2048  # without replacement
    assert set(e0) != set(e1)  # a different subset each epoch
    assert _epoch_plan(ds, cfg, 0) == e0  # seeded
    full = make_train_config("cpu", "base", ["x.zarr"], "out")
    assert full.items_per_epoch is None and len(_epoch_plan(ds, full, 0)) == 10_000
    assert len(_epoch_plan(_Plan(100), cfg, 0)) == 100  # a small store: the whole plan
    assert make_train_config("paper", "residual", ["x.zarr"], "out").items_per_epoch is None


@pytest.mark.parametrize("bad", [0, -3, 2.5, True])
def test_items_per_epoch_rejects_nonsense(bad):
    from terdagger.training.config import make_train_config

    with pytest.raises(ValueError, match="items_per_epoch"):
        make_train_config("cpu", "residual", ["x.zarr"], "out", items_per_epoch=bad)




def test_the_reproduce_config_checks_its_values():
    from terdagger.experiments.config import ReproduceConfig

    with pytest.raises(ValueError, match="unknown method.*'DAgger'.*valid: Base, ACT"):
        ReproduceConfig(methods=("Retrain", "DAgger"))
    assert ReproduceConfig(methods=("Retrain", "HG-DAgger (aggregated)")).methods == ("Retrain", "HG-DAgger (aggregated)")
    with pytest.raises(ValueError, match="ter_head"):
        ReproduceConfig(ter_head="wide")
    with pytest.raises(ValueError, match="--ter-head"):
        ReproduceConfig(overrides={"residual.head": "paper"})
    with pytest.raises(ValueError, match="training_seeds must be an int >= 1"):
        ReproduceConfig(training_seeds=0)
    cfg = ReproduceConfig()  # the trusted protocol by default
    assert (cfg.trials, cfg.training_seeds, cfg.corrections, cfg.budget_rounds, cfg.eval_on) == (100, 2, 50, 3, "test")
    assert cfg.tasks == ("usb", "two_pin", "three_pin") and cfg.detector == "force_stalled+stall"


def test_the_stage_graph_follows_the_protocol():
    """Two training seeds per Table 1 cell, each method on each base with its own corrections; the budget table
    and Tables 5 / 6 on seed 0; every cell evaluated on the sealed test range; inputs declared before readers."""
    from terdagger.experiments.config import ReproduceConfig
    from terdagger.experiments.reproduce import _evaluate, build_graph

    g = build_graph(ReproduceConfig(tasks=("usb",), ablation_tasks=("usb",), videos=False))
    evals = [s for s in g if s.fn is _evaluate and s.part != "tune"]
    assert all(s.params["sealed"] and s.params["trials"] == 100 for s in evals)
    assert all(not s.params["sealed"] for s in g if s.fn is _evaluate and s.part == "tune")  # tuning: dev seeds
    table1 = {(s.params["method"], s.seed) for s in evals if s.part == "main"}
    assert table1 == {(m, k) for m in ("Base", "ACT", "FILIC", "HG-DAgger", "Retrain", "Finetune", "TER-DAgger",
                                       "HG-DAgger (aggregated)", "TER-DAgger (paper head)") for k in (0, 1)}
    assert g["usb/s1/ter/corrections"].needs == ("usb/s1/train/base", "usb/s1/detect")  # seed 1's own
    assert g["usb/s1/train/base"].params["seed"] == 1
    assert g["usb/s1/train/base"].needs == ("usb/demos", "usb/s0/tune/Base/select")  # seed 0's tuning's choice
    assert g["usb/s0/detect"].params["seed0"] == 100_000  # thresholds from dev seeds
    budget = sorted(s.name for s in evals if s.part == "budget")
    assert budget == sorted(f"usb/s0/test/{m}@{b}" for m in ("TER-DAgger", "HG-DAgger (aggregated)", "Finetune",
                                                               "Retrain") for b in (100, 150))
    assert {s.seed for s in g if s.part in ("budget", "ablation")} == {0}
    assert len([s for s in evals if s.part == "ablation"]) == 9  # 6 region subsets + 3 other n_points
    assert g["usb/s0/train/finetune@150"].needs == ("usb/s0/xcorrect/data", "usb/s0/xcorrect/round2/data",
                                                    "usb/s0/xcorrect/round3/data", "usb/s0/tune/Base/chosen",
                                                    "usb/s0/tune/Finetune/select")  # fmt: skip
    assert g["usb/s0/ter/round3/corrections"].params["seed0"] == 220_000
    outputs = [o for s in g for o in s.outputs]
    assert len(outputs) == len(set(outputs))  # no two stages write one file
    for st in g:  # nor does one clean (its scratch, removed before a run under a new key) what another made
        others = [o for s in g if s is not st for o in s.outputs]
        assert not any(o == a or o.startswith(a + "/") for a in (st.scratch or st.outputs) for o in others), st.name


def test_import_stages_moves_usb_but_not_two_pin_across_colliders(tmp_path):
    from terdagger.sim.scene import SIMULATOR

    legacy, fresh = tmp_path / "legacy", tmp_path / "fresh"
    legacy.mkdir(), fresh.mkdir()
    for name in ("usb/demos", "usb/s0/train/base", "two_pin/demos"):
        Ledger(legacy / "stages.json").record(name, {"key": "k", "output": {"path": f"{name}.out"}, "seconds": 1.0})
    (legacy / "simulator.json").write_text(json.dumps({**SIMULATOR, "pin_collider": "native_ccd"}))
    check_simulator(fresh, [])  # records this code's simulator
    Ledger(fresh / "stages.json").record("usb/demos", {"key": "k", "output": {"path": "mine"}, "seconds": 2.0})
    assert import_stages(legacy, fresh, "usb") == ["usb/s0/train/base"]  # what fresh has stays its own
    data = read_ledger(fresh / "stages.json")["stages"]
    assert data["usb/demos"]["output"] == {"path": "mine"}
    assert data["usb/s0/train/base"]["output"] == {"path": "usb/s0/train/base.out"}
    with pytest.raises(ValueError, match="two_pin's stages .* must run again"):
        import_stages(legacy, fresh, "two_pin")
    assert "two_pin/demos" not in read_ledger(fresh / "stages.json")["stages"]


def test_reproduce_options_from_the_command_line():
    from terdagger.cli import parse

    opts = parse(["reproduce", "--training-seeds", "1", "--trials", "50", "--eval-on", "dev", "--ter-head", "paper",
                  "--detector", "force", "--jobs", "1", "--budget-rounds", "1"])  # fmt: skip
    cfg = opts.config
    assert (cfg.training_seeds, cfg.trials, cfg.eval_on, cfg.ter_head) == (1, 50, "dev", "paper")
    assert (cfg.detector, cfg.jobs, cfg.budget_rounds) == ("force", 1, 1)
