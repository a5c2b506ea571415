"""Equal tuning on dev seeds (terdagger.experiments.tuning): the candidates, the choice, and how the stage graph
of ``terdagger reproduce`` uses it."""

from __future__ import annotations

import pytest
import torch

from terdagger.experiments import reproduce as rp
from terdagger.experiments import tuning
from terdagger.experiments.config import HG_AGGREGATED, TER_PAPER_HEAD, ReproduceConfig


def test_every_tuned_method_gets_four_candidates_its_default_first():
    for method in tuning.TUNED:
        cands = tuning.candidates(method, "gated_offset", 500, 50)
        assert len(cands) == 4 and cands[0]["variant"] == 0 and cands[0]["epochs"] == 500
        assert [c["epochs"] for c in cands] == [500, 150, 500, 150]
    assert tuning.candidates("TER-DAgger", "gated_offset", 40, 5)[0]["head"] == "gated_offset"
    assert tuning.candidates("TER-DAgger", "paper", 40, 5)[2]["head"] == "gated_offset"
    assert [c["epochs"] for c in tuning.candidates("TER-DAgger", "paper", 40, 5)] == [40, 10, 40, 10]
    assert [c["epochs"] for c in tuning.candidates("Finetune", "paper", 50, 50)] == [50, 15, 50, 15]
    assert tuning.candidates("Finetune", "paper", 50, 50)[2]["lr_scale"] == tuning.LR_DOWN
    assert tuning.candidates("HG-DAgger", "paper", 50, 50)[2]["takeover_from"] == "insert"
    # checkpoints at every candidate length, never rarer than the profile's
    assert (tuning.checkpoint_every(500, 50), tuning.checkpoint_every(40, 5), tuning.checkpoint_every(50, 50)) == (
        50, 5, 5,
    )  # fmt: skip
    assert tuning.label({"variant": 1, "lr_scale": 3.0, "epochs": 150}) == "lr_scale=3,epochs=150"
    with pytest.raises(ValueError, match="not tuned"):
        tuning.variants("FILIC (aggregated)", "paper")


def _evals(rates):
    return [{"rate": r, "success": [True] * 2} for r in rates]


def test_the_select_stage_keeps_the_best_and_the_default_wins_a_tie():
    cands = tuning.candidates("TER-DAgger", "gated_offset", 40, 5)
    pick = tuning.select_candidate(None, {"candidates": cands, "among": {}}, {"candidate": _evals([0.6, 0.8, 0.8, 0.7])},
                                   [])  # fmt: skip
    assert pick["choice"] == cands[1] and [t["dev_rate"] for t in pick["tried"]] == [0.6, 0.8, 0.8, 0.7]
    tie = tuning.select_candidate(None, {"candidates": cands, "among": {}}, {"candidate": _evals([0.5] * 4)}, [])
    assert tie["choice"] == cands[0]
    paper = tuning.select_candidate(None, {"candidates": cands, "among": {"head": "paper"}},
                                    {"candidate": _evals([0.9, 0.8, 0.2, 0.3])}, [])  # fmt: skip
    assert paper["choice"] == cands[3]  # the best paper-head candidate, though gated ones did better


def test_the_chosen_checkpoint_is_copied_from_its_run(tmp_path):
    runs = []
    for v in (0, 1):
        (tmp_path / f"r{v}" / "checkpoints").mkdir(parents=True)
        for e in (10, 40):
            torch.save({"v": v, "e": e}, tmp_path / f"r{v}" / "checkpoints" / f"epoch_{e:04d}.pt")
        runs.append({"path": str(tmp_path / f"r{v}" / "last.pt")})
    out = tmp_path / "chosen" / "chosen.pt"
    choice = {"choice": {"variant": 1, "head": "paper", "epochs": 10}}
    got = tuning.copy_chosen(None, {}, {"choice": [choice], "run": runs}, [out])
    assert got == {"path": str(out)} and torch.load(out) == {"v": 1, "e": 10}
    with pytest.raises(FileNotFoundError, match="no checkpoint after epoch 20"):
        tuning.copy_chosen(None, {}, {"choice": [{"choice": {"variant": 0, "epochs": 20}}], "run": runs}, [out])


def test_the_graph_tunes_on_one_task_and_every_other_training_takes_the_choice():
    g = rp.build_graph(ReproduceConfig(tasks=("two_pin", "usb"), tune_task="usb", ablation_tasks=("two_pin",),
                                       videos=False))  # fmt: skip
    names = list(g.stages)
    assert names.index("usb/demos") < names.index("two_pin/demos")  # the tuning task is declared first
    tune = [s for s in g if s.part == "tune"]
    assert {s.task for s in tune} == {"usb"} and {s.seed for s in tune} == {0}
    for method in tuning.TUNED:
        evals = [s for s in tune if s.fn is rp._evaluate and s.method == method]
        assert len(evals) == 4 and all(not s.params["sealed"] and s.params["trials"] == 50 for s in evals)
    # the tuning task's seed-0 cells are the chosen checkpoints
    assert g["usb/s0/test/Base"].needs == ("usb/s0/tune/Base/chosen",)
    assert g["usb/s0/test/TER-DAgger"].needs == ("usb/s0/tune/Base/chosen", "usb/s0/tune/TER-DAgger/chosen")
    assert g[f"usb/s0/test/{TER_PAPER_HEAD}"].needs[1] == f"usb/s0/tune/{TER_PAPER_HEAD}/chosen"
    assert {"usb/s0/tune/TER-DAgger/head=gated_offset,epochs=40", "usb/s0/tune/TER-DAgger/head=paper,epochs=10"} <= set(
        g.stages
    )
    # everywhere else a training reads its method's choice (aggregated HG-DAgger: HG-DAgger's)
    for name, row in (("usb/s1/train/base", "Base"), ("two_pin/s0/train/act", "ACT"), ("two_pin/s1/train/retrain",
                      "Retrain"), ("usb/s1/train/hg_aggregated", "HG-DAgger"), ("usb/s0/train/finetune@100",
                      "Finetune")):  # fmt: skip
        assert dict(g[name].inputs)["choice"] == f"usb/s0/tune/{row}/select", name
    assert dict(g["two_pin/s0/hg/data"].inputs)["choice"] == "usb/s0/tune/HG-DAgger/select"
    assert dict(g["two_pin/s0/ter/train/n20_pre-transition-human-post-tuned"].inputs)["choice"] == (
        "usb/s0/tune/TER-DAgger/select"
    )
    # Tables 5 / 6 vary the paper-head row's recipe: its choice
    ablations = [s for s in g if s.part == "ablation" and s.fn is rp._train]
    assert ablations and all(dict(s.inputs)["choice"] == f"usb/s0/tune/{TER_PAPER_HEAD}/select" for s in ablations)
    assert HG_AGGREGATED not in {s.method for s in tune}
    outputs = [o for s in g for o in s.outputs]
    assert len(outputs) == len(set(outputs))


def test_no_tuning_keeps_the_defaults():
    g = rp.build_graph(ReproduceConfig(tasks=("usb",), ablation_tasks=(), videos=False, tune=False))
    assert not [s for s in g if s.part == "tune"] and g["usb/s0/test/Base"].needs == ("usb/s0/train/base",)
    assert not any("choice" in dict(s.inputs) for s in g)
    with pytest.raises(ValueError, match="tune_task 'two_pin' is not one of the tasks"):
        ReproduceConfig(tasks=("usb",), tune_task="two_pin")


def test_a_training_with_a_choice_gets_its_epochs_learning_rate_and_head(monkeypatch, tmp_path):
    import terdagger.experiments.dagger as dagger
    from terdagger.experiments.stages import StageContext
    from terdagger.training.profiles import train_defaults

    seen = {}

    def fake(profile, kind, data, out, **kw):
        seen.update(kw)
        return tmp_path / "last.pt"

    monkeypatch.setattr(dagger, "train_or_resume", fake)
    ctx = StageContext(work=tmp_path, ledger=tmp_path / "stages.json", results=tmp_path)
    p = {"profile": "cpu", "kind": "residual", "epochs": None, "overrides": {"head": "gated_offset"}, "seed": 1}
    choice = {"choice": {"variant": 1, "head": "paper", "epochs": 10}}
    rp._train(ctx, p, {"data": [{"path": "d"}], "choice": [choice]}, [tmp_path / "last.pt"])
    assert (seen["epochs"], seen["overrides"], seen["lr"], seen["seed"]) == (10, {"head": "paper"}, None, 1)
    choice = {"choice": {"variant": 1, "lr_scale": 3.0, "epochs": 150}}
    rp._train(ctx, {**p, "kind": "base", "overrides": {}}, {"data": [{"path": "d"}], "choice": [choice]},
              [tmp_path / "last.pt"])  # fmt: skip
    assert seen["epochs"] == 150 and seen["lr"] == pytest.approx(3.0 * train_defaults("cpu", "base").lr)


def test_the_summary_and_report_list_what_each_method_tried_and_kept(tmp_path):
    import numpy as np

    from terdagger.experiments.report import report_markdown
    from terdagger.experiments.stages import stage_key

    cfg = ReproduceConfig(tasks=("usb",), ablation_tasks=(), trials=4, budget_rounds=1, videos=False,
                          results=str(tmp_path), tune_trials=4, eval_on="dev")  # fmt: skip
    graph = rp.build_graph(cfg)
    rng = np.random.default_rng(0)
    stages: dict = {}
    for st in graph:
        inputs: dict = {}
        for role, n in st.inputs:
            inputs.setdefault(role, []).append(stages[n]["output"])
        if st.fn is rp._evaluate:
            success = [bool(x) for x in rng.random(st.params["trials"]) < 0.5]
            out = {"seeds": list(range(len(success))), "success": success, "rate": float(np.mean(success)),
                   "ci95": [0.0, 1.0], "terminations": ["success" if s else "jam" for s in success],
                   "steps": [1] * len(success), "final_lateral_mm": [0.1] * len(success),
                   "final_offset_mm": [[0.0, 0.0]] * len(success), "residual_clips": 0}  # fmt: skip
        elif st.fn is tuning.select_candidate:
            out = tuning.select_candidate(None, dict(st.params), inputs, [])
        elif st.fn is rp._detect:
            out = {"summary": {"episodes": 1, "failures": 1, "detectors": {}}, "force_threshold": 1.0, "note": None}
        elif st.fn is rp._test_detection:
            out = {"outcomes": ["jam"], "thresholds": {"force": 1.0}, "by_outcome": {"jam": 1}, "detectors": {}}
        elif st.fn is rp._corrections:
            out = {"path": st.outputs[0], "interventions": {"rollouts": 1, "interventions": 1, "corrections": 1,
                                                            "oracle_false_alarms": 0, "human_s": 1.0}}  # fmt: skip
        else:
            out = {"path": st.outputs[0] if st.outputs else None}
        stages[st.name] = {"key": stage_key(st, stages), "output": out, "seconds": 1.0, "inputs": list(st.needs),
                           "machine": None}  # fmt: skip
    ledger = {"version": 2, "stages": stages, "attempts": {}, "test_evaluations": []}
    s = rp.build_summary(cfg, graph, ledger, None)
    assert s["protocol"]["tuning"]["task"] == "usb" and s["protocol"]["tuning"]["configurations_per_method"] == 4
    assert s["protocol"]["tuning"]["dev_seeds"] == [100_000, 100_003]
    assert set(s["tuning"]) == {*tuning.TUNED, TER_PAPER_HEAD}
    for row, t in s["tuning"].items():
        assert len(t["tried"]) == 4 and t["choice"] in [{k: v for k, v in c.items() if k not in ("dev_rate",
                                                         "dev_trials")} for c in t["tried"]]  # fmt: skip
        allowed = [c for c in t["tried"] if all(c.get(k) == v for k, v in t["among"].items())]
        assert max(c["dev_rate"] for c in allowed) == next(
            c["dev_rate"] for c in t["tried"] if c["variant"] == t["choice"]["variant"] and c["epochs"] ==
            t["choice"]["epochs"]  # fmt: skip
        )
    assert s["tuning"][TER_PAPER_HEAD]["choice"]["head"] == "paper"
    stages_of_cells = [v["stage"] for c in s["cells"]["usb"].values() for v in c["per_seed"].values()]
    assert stages_of_cells and all("/test/" in n for n in stages_of_cells)  # tuning evaluations are not cells
    report = report_markdown(s, tmp_path)
    assert "## Tuning (dev seeds)" in report and "lr_scale 3" in report and "takeover_from insert" in report
