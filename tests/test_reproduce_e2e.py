"""``terdagger reproduce`` end to end through the CLI on a tiny configuration: the protocol in the summary (per-trial
outcomes on sealed test seeds, McNemar against an independent reference, one evaluation per frozen configuration),
a second run that evaluates nothing again, a partial report, and a new machine going on from the ledger copy."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from terdagger.experiments.sealed import read_log
from terdagger.experiments.stats import mcnemar_exact
from terdagger.seeds import sealed_seeds

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(3600)]

CLI = [sys.executable, "-m", "terdagger.cli"]
TINY = ["image_hw=48,64", "cnn_channels=8,8,8", "d_model=32", "n_heads=2", "dim_feedforward=32"]  # tests/test_e2e.py's
TINY_CHUNK = [*TINY, "chunk_size=10", "n_encoder_layers=1", "n_decoder_layers=1", "n_vae_encoder_layers=1", "latent_dim=4"]


def run(*args, timeout: float = 3000):
    res = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, (res.stdout[-3000:], res.stderr[-5000:])
    return res


def _args(tmp_path, work="work"):
    sets = [f"{k}.{x}" for k in ("act", "filic", "base") for x in TINY_CHUNK] + [f"residual.{x}" for x in TINY]
    args = ["reproduce", "--tasks", "usb", "--ablation-tasks", "--demos", "2", "--corrections", "1", "--trials", "2",
            "--training-seeds", "2", "--budget-rounds", "2", "--detect-episodes", "2", "--detector", "force",  # no jams
            "--work", str(tmp_path / work),
            "--results", str(tmp_path / "res"), "--image-size", "48x64", "--max-steps", "12", "--no-videos",
            "--jobs", "2", "--threads", "1", "--workers", "1",  # tiny stages: two at once, one thread each
            "--tune-trials", "2", *[v for t in sets for v in ("--set", t)]]  # fmt: skip
    for kind in ("act", "filic", "base", "residual", "finetune"):
        args += ["--epochs", f"{kind}=2"]  # (the tuning's two lengths: 2 epochs and 1)
    return args


def _wilson(k, n):
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    return [ci.low, ci.high]


def test_reproduce_tiny_runs_the_protocol_and_records_it(tmp_path):
    from scipy.stats import binomtest

    args = _args(tmp_path)
    run(*args)
    res = tmp_path / "res" / "cpu"
    summary = json.loads((res / "summary.json").read_text())
    ledger = json.loads((tmp_path / "work" / "cpu" / "stages.json").read_text())
    assert summary["version"] == 2 and ledger["version"] == 2 and summary["complete"]
    test = sealed_seeds(2)
    proto = summary["protocol"]
    assert proto["seeds"]["test"] == [test[0], test[-1]] == [1_000_000, 1_000_001]
    assert proto["training_seeds"] == [0, 1] and proto["seeds"]["detector_thresholds"] == [100_000, 100_001]
    methods = ["Base", "ACT", "FILIC", "HG-DAgger", "Retrain", "Finetune", "TER-DAgger", "HG-DAgger (aggregated)",
               "TER-DAgger (paper head)"]  # fmt: skip
    assert proto["test_evaluations"]["usb"] == {m: 1 for m in methods}  # every cell met its test range once
    assert proto["budget"]["usb"]["TER-DAgger"]["corrections"] == 1 and proto["budget"]["usb"]["ACT"]["corrections"] == 0
    # every cell: its per-trial outcomes per training seed, as the ledger's evaluation recorded them, on test seeds
    for m in methods:
        cell = summary["cells"]["usb"][m]
        assert sorted(cell["per_seed"]) == ["0", "1"]
        pooled = []
        for k, v in cell["per_seed"].items():
            ev = ledger["stages"][f"usb/s{k}/test/{m}"]["output"]
            assert v["seeds"] == ev["seeds"] == test and v["success"] == ev["success"]
            assert v["success"] == [t == "success" for t in v["terminations"]] and v["rate"] == np.mean(v["success"])
            pooled += v["success"]
        assert cell["rate"] == pytest.approx(np.mean([v["rate"] for v in cell["per_seed"].values()]))
        np.testing.assert_allclose(cell["ci95"], _wilson(sum(pooled), len(pooled)), atol=1e-12)
    assert summary["table1"]["usb"]["Retrain"] == summary["cells"]["usb"]["Retrain"]["rate"]
    # the tuning: every tuned row tried four configurations on 2 dev seeds and kept one; seed 0's cell is its policy
    assert summary["protocol"]["tuning"]["dev_seeds"] == [100_000, 100_001]
    for row, t in summary["tuning"].items():
        assert len(t["tried"]) == 4 and all(c["dev_trials"] == 2 for c in t["tried"]), row
        assert [c["epochs"] for c in t["tried"]] == [2, 1, 2, 1]
    chosen = ledger["stages"]["usb/s0/tune/Retrain/chosen"]
    assert ledger["stages"]["usb/s0/test/Retrain"]["output"]["policy"] == chosen["output"]["path"]
    # McNemar: TER-DAgger against each baseline over the pooled paired trials, against scipy's binomial test
    ter = [x for k in ("0", "1") for x in summary["cells"]["usb"]["TER-DAgger"]["per_seed"][k]["success"]]
    assert set(summary["mcnemar"]["usb"]) == set(methods) - {"TER-DAgger"}
    for m, got in summary["mcnemar"]["usb"].items():
        theirs = [x for k in ("0", "1") for x in summary["cells"]["usb"][m]["per_seed"][k]["success"]]
        n10 = sum(a and not b for a, b in zip(ter, theirs))
        n01 = sum(b and not a for a, b in zip(ter, theirs))
        ref = binomtest(min(n01, n10), n01 + n10, 0.5).pvalue if n01 + n10 else 1.0
        assert (got["only_ter"], got["only_baseline"], got["pairs"]) == (n10, n01, 4)
        assert got["p"] == pytest.approx(ref, abs=1e-12) and got["p"] == mcnemar_exact(ter, theirs)["p"]
    # the sealed log and the ledger hold each test evaluation once: one line per evaluation stage
    evals = [n for n in ledger["stages"] if "/test/" in n or n.endswith("/detection/test")]
    log = read_log(tmp_path / "res" / "sealed_evals.jsonl")
    assert len(log) == len(ledger["test_evaluations"]) == len(evals) == 2 * len(methods) + 4 + 2  # budget @2, detection
    # the detectors on the base's test-seed rollouts, at the dev episodes' thresholds
    for k in ("0", "1"):
        det = summary["detection_test"]["usb"][k]
        assert det["thresholds"]["force"] == summary["detection"]["usb"][k]["force_threshold"]
        assert len(det["outcomes"]) == 2 and det["detectors"]["force"]["catches"] == ["jam"]
    assert all(e["first_seed"] == 1_000_000 and e["trials"] == 2 and e["by"] == "terdagger reproduce" for e in log)
    # the budget table: 1 and 2 corrections, the interventions and the human's seconds behind them
    bt = summary["budget_table"]["usb"]
    assert set(bt) == {"TER-DAgger", "HG-DAgger (aggregated)", "Finetune", "Retrain"}
    for m, rows in bt.items():
        assert set(rows) == {"1", "2"} and rows["2"]["corrections"] == 2 and rows["2"]["human_s"] > rows["1"]["human_s"] > 0
        assert rows["1"]["rate"] == summary["cells"]["usb"][m]["per_seed"]["0"]["rate"]
    assert bt["TER-DAgger"]["2"]["rate"] == ledger["stages"]["usb/s0/test/TER-DAgger@2"]["output"]["rate"]
    # times: each stage, the task over every run, the critical path through the graph
    assert summary["task_wall_s"]["usb"] == pytest.approx(sum(v["total_s"] for v in summary["stages"].values()))
    cp = summary["critical_path"]["stages"]
    assert cp[0] == "usb/demos" and all(a in summary["stages"][b]["inputs"] for a, b in zip(cp, cp[1:]))
    report = (res / "report.md").read_text()
    for heading in ("## Protocol", "## Table 1", "## Significance", "## Test evaluations per cell", "## Budget table",
                    "Critical path", "## Detection (dev episodes", "## Detection on test seeds"):  # fmt: skip
        assert heading in report
    assert len(json.loads((res / "graph.json").read_text())) == len(ledger["stages"])
    # a second run: every stage done, no test seed evaluated again
    run(*args)
    assert len(read_log(tmp_path / "res" / "sealed_evals.jsonl")) == len(log)
    again = json.loads((tmp_path / "work" / "cpu" / "stages.json").read_text())
    assert {n: e["seconds"] for n, e in again["stages"].items()} == {n: e["seconds"] for n, e in ledger["stages"].items()}
    assert json.loads((res / "summary.json").read_text())["protocol"]["test_evaluations"]["usb"] == {m: 1 for m in methods}
    # --report-only on an empty work folder: every cell unfinished
    run(*_args(tmp_path, "empty"), "--report-only")
    partial = json.loads((res / "summary.json").read_text())
    assert not partial["complete"] and set(partial["table1"]["usb"].values()) == {None}
    assert "Partial report" in (res / "report.md").read_text()
    # a new machine with only the ledger copy, Retrain's training and evaluation dropped from it: --methods Retrain
    # makes again the files Retrain needs (checked against their fingerprints) and nothing else; its configuration
    # (the same weights) meets the test range a second time, and the count says so
    copy = res / "ledger"
    data = json.loads((copy / "stages.json").read_text())
    for name in ("usb/s1/train/retrain", "usb/s1/test/Retrain"):
        del data["stages"][name]
    (copy / "stages.json").write_text(json.dumps(data))
    (tmp_path / "work").rename(tmp_path / "gone")
    out = run(*_args(tmp_path, "fresh"), "--methods", "Retrain", "--resume-from", str(copy))
    assert f"usb: {len(data['stages'])} finished stage(s) taken from" in out.stdout
    fresh = json.loads((tmp_path / "fresh" / "cpu" / "stages.json").read_text())["stages"]
    remade = {n for n, e in fresh.items() if "redone_seconds" in e}
    assert remade == {"usb/demos", "usb/s1/train/base", "usb/s1/ter/corrections", "usb/s1/xcorrect/data"}
    assert not any("replaced" in e for e in fresh.values())  # each came out as recorded
    moved = json.loads((res / "summary.json").read_text())
    assert moved["protocol"]["test_evaluations"]["usb"]["Retrain"] == 2
    assert moved["cells"]["usb"]["Retrain"]["per_seed"]["1"]["success"] == \
        summary["cells"]["usb"]["Retrain"]["per_seed"]["1"]["success"]  # fmt: skip
    assert moved["cells"]["usb"]["ACT"] == summary["cells"]["usb"]["ACT"]
    # the published checkpoints (training seed 0's base and TER-DAgger residual): weights only, the same
    # configuration as the checkpoints they came from, so evaluating the folder on the test seeds gives the
    # recorded per-trial outcomes, and the sealed log counts it as that cell's configuration meeting its range again
    pub = tmp_path / "res" / "checkpoints" / "cpu" / "usb"
    manifest = json.loads((pub / "manifest.json").read_text())
    assert manifest["base"]["file"] == "base.safetensors" and [r["file"] for r in manifest["residuals"]] == [
        "residual.safetensors"
    ]
    recorded = json.loads((pub / "test_eval_TER-DAgger.json").read_text())
    assert recorded["success"] == summary["cells"]["usb"]["TER-DAgger"]["per_seed"]["0"]["success"]
    run("eval", "--task", "usb", "--policy", str(pub), "--episodes", "2", "--seed0", str(test[0]), "--max-steps", "12",
        "--sealed", "--sealed-log", str(tmp_path / "res" / "sealed_evals.jsonl"), "--out", str(tmp_path / "pub.json"))  # fmt: skip
    again = json.loads((tmp_path / "pub.json").read_text())
    assert (again["seeds"], again["success"], again["terminations"], again["steps"]) == (
        recorded["seeds"], recorded["success"], recorded["terminations"], recorded["steps"],
    )  # fmt: skip
    run(*_args(tmp_path, "fresh"), "--report-only")
    counts = json.loads((res / "summary.json").read_text())["protocol"]["test_evaluations"]["usb"]
    assert counts["TER-DAgger"] == 2 and counts["Base"] == 1
