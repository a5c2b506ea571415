"""The summary built from a ledger (terdagger.experiments.reproduce.build_summary) and the report rendered from it,
on the real stage graph of a small configuration whose stages are recorded with made-up outputs."""

from __future__ import annotations

import numpy as np
import pytest

from terdagger.experiments import reproduce as rp
from terdagger.experiments.config import ReproduceConfig
from terdagger.experiments.sealed import log_sealed
from terdagger.experiments.stages import stage_key
from terdagger.seeds import sealed_seeds


def _fake_output(stage, rng, trials):
    fn = stage.fn
    if fn is rp._evaluate:
        success = [bool(x) for x in rng.random(trials) < 0.5]
        return {
            "seeds": sealed_seeds(trials), "success": success, "rate": float(np.mean(success)), "ci95": [0.0, 1.0],
            "terminations": ["success" if s else "jam" for s in success], "steps": [10] * trials,
            "residual": "r.pt" if "residual" in dict(stage.inputs) else None, "residual_clips": 0,
            "final_lateral_mm": [0.1] * trials, "final_offset_mm": [[0.1, 0.1]] * trials,
            "configuration": f"conf-{stage.name}",
        }  # fmt: skip
    if fn is rp._detect:
        det = {"threshold": 1.0, "precision": 0.5, "recall": 1.0, "tp": 1, "fp": 1, "fn": 0, "tn": 0}
        return {"summary": {"episodes": 2, "failures": 1, "detectors": {"force": det}}, "force_threshold": 1.0,
                "note": None}  # fmt: skip
    if fn is rp._test_detection:
        from terdagger.experiments.detection import detection_at

        outcomes = ["success" if x else "jam" for x in rng.random(trials) < 0.5]
        eps = [{"outcome": o, "traces": {"force": [2.0 if o == "jam" else 0.5]}} for o in outcomes]
        rep = detection_at(eps, {"force": 1.0, "force_stalled": None, "stall": None})
        return {"outcomes": outcomes, "thresholds": {"force": 1.0, "force_stalled": None, "stall": None},
                "detectors": {"force": rep["force"]}, "by_outcome": rep["by_outcome"],
                "configuration": f"conf-{stage.name}"}  # fmt: skip
    if fn is rp._corrections:
        return {"path": stage.outputs[0], "interventions": {"rollouts": 3, "interventions": 2, "corrections": 1,
                "successful_corrections": 1, "oracle_false_alarms": 1, "no_alarm_success": 1, "no_alarm_failure": 0,
                "threshold": 1.0, "human_s": 2.5}}  # fmt: skip
    if fn is rp._train:
        return {"path": stage.outputs[0], "epoch_seconds": 7.0}
    return {"path": stage.outputs[0] if stage.outputs else None}


@pytest.fixture
def summary(tmp_path):
    cfg = ReproduceConfig(tasks=("usb",), ablation_tasks=(), trials=20, budget_rounds=2, videos=False,
                          results=str(tmp_path), tune=False)  # (tests/test_tuning.py: the tuned graph's summary)  # fmt: skip
    graph = rp.build_graph(cfg)
    rng = np.random.default_rng(3)
    stages: dict = {}
    log = tmp_path / "sealed_evals.jsonl"
    for st in graph:
        out = _fake_output(st, rng, cfg.trials)
        stages[st.name] = {"key": stage_key(st, stages), "output": out, "seconds": 5.0, "inputs": list(st.needs),
                           "machine": None}  # fmt: skip
        if st.fn is rp._evaluate:
            log_sealed(log, task="usb", configuration=out["configuration"], seeds=out["seeds"], success=out["success"],
                       by="test")  # fmt: skip
    log_sealed(log, task="usb", configuration="conf-usb/s1/test/ACT", seeds=sealed_seeds(5), success=[True] * 5,
               by="terdagger eval --sealed")  # someone evaluated seed 1's ACT again  # fmt: skip
    ledger = {"version": 2, "stages": stages, "attempts": {"usb/s0/train/base": [{"seconds": 4.0, "error": "x"}]},
              "test_evaluations": []}  # fmt: skip
    return cfg, graph, ledger, rp.build_summary(cfg, graph, ledger, log)


def test_the_summary_holds_the_protocol_the_cells_and_their_significance(summary):
    from scipy.stats import binomtest

    cfg, graph, ledger, s = summary
    assert s["version"] == 2 and s["complete"]
    proto = s["protocol"]
    assert proto["seeds"]["test"] == [1_000_000, 1_000_019] and proto["training_seeds"] == [0, 1]
    counts = proto["test_evaluations"]["usb"]
    assert counts.pop("ACT") == 2 and set(counts.values()) == {1}  # the cell whose configuration met it twice
    assert s["cells"]["usb"]["ACT"]["per_seed"]["1"]["test_evaluations"] == 2
    for method, cell in s["cells"]["usb"].items():
        per = cell["per_seed"]
        assert sorted(per) == ["0", "1"]
        for k, v in per.items():
            out = ledger["stages"][f"usb/s{k}/test/{method}"]["output"]
            assert v["success"] == out["success"] and v["seeds"] == sealed_seeds(20)
        assert cell["rate"] == pytest.approx((per["0"]["rate"] + per["1"]["rate"]) / 2)
        k = sum(per["0"]["success"]) + sum(per["1"]["success"])
        ref = binomtest(k, 40).proportion_ci(confidence_level=0.95, method="wilson")
        np.testing.assert_allclose(cell["ci95"], [ref.low, ref.high], atol=1e-12)
    ter = s["cells"]["usb"]["TER-DAgger"]["per_seed"]
    for other, m in s["mcnemar"]["usb"].items():
        theirs = s["cells"]["usb"][other]["per_seed"]
        a = ter["0"]["success"] + ter["1"]["success"]
        b = theirs["0"]["success"] + theirs["1"]["success"]
        n10 = sum(x and not y for x, y in zip(a, b))
        n01 = sum(y and not x for x, y in zip(a, b))
        assert (m["only_ter"], m["only_baseline"], m["pairs"]) == (n10, n01, 40)
        ref = binomtest(min(n01, n10), n01 + n10, 0.5).pvalue if n01 + n10 else 1.0
        assert m["p"] == pytest.approx(ref, abs=1e-12)
    assert set(s["mcnemar"]["usb"]) == {"Base", "ACT", "FILIC", "HG-DAgger", "Retrain", "Finetune",
                                        "HG-DAgger (aggregated)", "TER-DAgger (paper head)"}  # fmt: skip
    assert s["table1"]["usb"]["HG-DAgger"] == s["cells"]["usb"]["HG-DAgger"]["rate"]
    bt = s["budget_table"]["usb"]
    assert bt["TER-DAgger"]["100"] == {
        "rate": ledger["stages"]["usb/s0/test/TER-DAgger@100"]["output"]["rate"], "ci95": [0.0, 1.0],
        "corrections": 2, "interventions": 4, "human_s": 5.0}  # two rounds' collections  # fmt: skip
    assert bt["Finetune"]["50"]["rate"] == s["cells"]["usb"]["Finetune"]["per_seed"]["0"]["rate"]
    assert proto["budget"]["usb"]["HG-DAgger"]["interventions"] == [2, 2]
    # times: the stage that raised once counts that run; a training's epochs beyond its finishing run count
    assert s["stages"]["usb/s0/train/base"]["total_s"] == 5.0 + 4.0 + 2.0
    assert s["task_wall_s"]["usb"] == pytest.approx(sum(v["total_s"] for v in s["stages"].values()))
    assert s["critical_path"]["stages"][0] == "usb/demos"


def test_an_unfinished_cell_is_none_and_the_report_renders(summary, tmp_path):
    from terdagger.experiments.report import report_markdown, write_report

    cfg, graph, ledger, s = summary
    report = report_markdown(s, tmp_path)
    assert "## Significance" in report and "Critical path" in report and "(paper: real only)" not in report
    force = s["detection_test"]["usb"]["0"]["detectors"]["force"]  # the fake jams score 2.0, the successes 0.5
    assert force["recall"] == 1.0 and force["precision"] == 1.0 and force["false_alarms"] == 0
    assert "## Detection on test seeds" in report and "| usb | 0 | force | 1 | 100 % (" in report
    del ledger["stages"]["usb/s1/test/Retrain"]
    partial = rp.build_summary(cfg, graph, ledger, None)
    assert not partial["complete"] and partial["table1"]["usb"]["Retrain"] is None
    assert "Retrain" not in partial["mcnemar"]["usb"]  # one seed alone is not the cell
    assert write_report(partial, tmp_path / "r").exists()
    assert "Partial report" in (tmp_path / "r" / "report.md").read_text()
