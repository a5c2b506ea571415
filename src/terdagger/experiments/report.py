"""The reproduction's report: ``report.md`` and its figures, rendered from ``summary.json`` alone (version 2,
``experiments.reproduce.build_summary``), so it can be written again on any machine."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from terdagger.experiments.config import HG_AGGREGATED, METHODS, TER_PAPER_HEAD


def _pct(rate) -> str:
    return "–" if rate is None else f"{100 * rate:.0f} %"


def _ci(ci) -> str:
    return "" if ci is None else f" [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def _paper(summary: dict, table: str, task: str, row) -> str:
    paper = summary["paper"][table].get(task)
    if isinstance(paper, str):  # e.g. three_pin: "paper: real only"
        return f" ({paper})"
    rate = (paper or {}).get(row)
    return "" if rate is None else f" (paper {100 * rate:.0f} %)"


def _cell(summary: dict, task: str, method: str) -> str:
    """``mean [pooled 95 % interval] (seed 0 %, seed 1 %)``, – while unfinished."""
    cell = summary["cells"].get(task, {}).get(method)
    if not cell:
        return "–"
    per = [_pct(v["rate"]) for _, v in sorted(cell["per_seed"].items(), key=lambda kv: int(kv[0]))]
    seeds = f" ({', '.join(per)})" if len(per) > 1 else ""
    return _pct(cell.get("rate")) + _ci(cell.get("ci95")) + seeds


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *["| " + " | ".join(r) + " |" for r in rows]]


def _tuning_section(summary: dict) -> list[str]:
    """The configurations each method tried on dev seeds, with their rates, and the one it kept."""
    from terdagger.experiments.tuning import among, describe

    tune = summary["protocol"].get("tuning")
    if not tune:
        return ["Tuning: none; every method ran its defaults.", ""]
    d = tune["dev_seeds"]
    L = [
        "## Tuning (dev seeds)",
        "",
        f"Each method tried {tune['configurations_per_method']} configurations (its default first) on {tune['task']}, "
        f"training seed 0, dev seeds {d[0]}-{d[1]}, and kept the best (the earlier of equals) for every task and "
        "training seed (`experiments.tuning`). Rows that follow another's choice: "
        + "; ".join(f"{a}: {b}" for a, b in tune["follow"].items())
        + ". Nobody ensembles.",
        "",
    ]
    rows = []
    for row, out in summary.get("tuning", {}).items():
        if out is None:
            rows.append([row, "–", "–"])
            continue
        tried = "; ".join(f"{describe(c)}: {_pct(c['dev_rate'])}" for c in out["tried"] if among(c, out["among"]))
        rows.append([row, tried, describe(out["choice"])])
    L += _table(["row", "tried (dev success)", "kept"], rows)
    return [*L, ""]


def _test_detection_section(summary: dict) -> list[str]:
    """The detectors on the base's test-seed rollouts at the dev thresholds (``detection.detection_at``)."""
    rows = [
        [t, k, name, *_detection_cells(v)]
        for t, by_seed in summary.get("detection_test", {}).items()
        for k, d in by_seed.items()
        for name, v in d["detectors"].items()
    ]
    if not rows:
        return []
    counts = "; ".join(
        f"{t} s{k}: " + ", ".join(f"{n} {o}" for o, n in d["by_outcome"].items())
        for t, by_seed in summary["detection_test"].items()
        for k, d in by_seed.items()
    )
    return [
        "",
        "## Detection on test seeds (thresholds from dev episodes)",
        "",
        "The base policy's own rollouts of the sealed test seeds, no intervention (one environment at a time), each "
        "detector at the threshold its dev episodes gave. An episode is alarmed when its score passed the threshold "
        "before it ended; precision = alarmed failures / alarmed episodes; recall of the failures the detector is "
        "for (force and force_stalled: jams; stall: timeouts that never touched anything; the combined: both); a "
        "false alarm is an alarmed episode that succeeded, counted per episode. Target (issue 33): the force "
        f"detector at >= 95 % precision and 100 % recall on jams. Episodes: {counts}.",
        "",
        *_table(
            [
                "task",
                "seed",
                "detector",
                "threshold",
                "precision",
                "recall (its failures)",
                "recall (all failures)",
                "false alarms / success",
            ],  # fmt: skip
            rows,
        ),
    ]


def _detection_cells(v: dict) -> list[str]:
    return [
        "–" if v.get("threshold") is None else f"{v['threshold']:.4g}",
        _pct(v.get("precision")) + f" ({v.get('alarmed', 0)} alarmed)",
        _pct(v.get("recall")) + f" ({'/'.join(v.get('catches', []))})",
        _pct(v.get("failure_recall")),
        "–" if v.get("false_alarms_per_success") is None else f"{v['false_alarms_per_success']:.2f}",
    ]


def report_markdown(summary: dict, res_dir: Path) -> str:
    tasks = summary["tasks"]
    proto = summary["protocol"]
    seeds = proto["seeds"]
    n_seeds = len(proto["training_seeds"])
    L = [f"# TER-DAgger reproduction ({summary['profile']} profile)", ""]
    if not summary["complete"]:
        L += ["**Partial report**: cells marked – are stages not finished yet (rerun `terdagger reproduce`).", ""]
    where = (
        f"the sealed test range {seeds['test_range']} (seeds {seeds['test'][0]}-{seeds['test'][1]}), each cell's "
        "frozen configuration evaluated once"
        if proto["evaluated_on"] == "test"
        else f"dev seeds {seeds['evaluation'][0]}-{seeds['evaluation'][1]} (a quick look: nothing sealed)"
    )
    L += [
        "## Protocol",
        "",
        f"- Evaluation: {proto['trials_per_cell_and_seed']} trials per cell and training seed on {where}. A cell is "
        f"the mean over {n_seeds} training seed(s) (two bases trained from the same {proto['demonstrations']} "
        "demonstrations with different seeds; every method built on each base with its own corrections), the "
        "95 % Wilson interval over the pooled trials, the per-seed rates in parentheses.",
        f"- Budget: {proto['corrections_per_round']} answered interventions per method (false alarms included; "
        "HG-DAgger's oracle takeovers counted the same way), one round, for Table 1. The budget table adds rounds "
        f"up to {proto['budget_rounds']}.",
        f"- Seeds by role: demonstrations {seeds['demo'][0]}.., dev {seeds['dev'][0]}.. (detector thresholds on "
        f"{seeds['detector_thresholds'][0]}-{seeds['detector_thresholds'][1]}, never on test seeds), correction "
        f"rollouts {seeds['rollout'][0]}.. (round r from {seeds['correction_rollouts'][0][0]} + 10000 (r - 1)), "
        f"test {seeds['rollout'][1] + 1}..; sockets stratified along y by the seed (`terdagger.seeds`).",
        f"- One training seed (0): {', '.join(proto['one_seed'])}.",
        f"- Online detector of TER-DAgger's corrections: `{proto['detector']}`.",
        "",
        "Deviations from the paper's protocol (100 demonstrations, 50 corrections, one round): "
        f"{proto['trials_per_cell_and_seed']} trials per cell instead of 50; {n_seeds} training seeds; sockets "
        "stratified along y; detector thresholds from dev episodes; "
        + (
            f"TER-DAgger's residual head `{summary['ter_head']}` (the paper's head is the row "
            f"'{TER_PAPER_HEAD}' and the reference of Tables 5 and 6)."
            if summary["ter_head"] != "paper"
            else "the paper's residual head."
        ),
        "",
    ]
    L += _tuning_section(summary)
    L += ["## Table 1", ""]
    L += _table(
        ["method", *tasks],
        [[m, *[_cell(summary, t, m) + _paper(summary, "table1", t, m) for t in tasks]] for m in METHODS],
    )
    L += ["", "![Table 1](table1.png)", "", "## Supplementary rows", ""]
    extra = list(dict.fromkeys(m for t in tasks for m in summary["supplementary"].get(t, {})))
    L += [
        f"{HG_AGGREGATED}: the takeovers added to the demonstrations (Kelly et al.'s aggregation), the base "
        "fine-tuned on both; Table 1's HG-DAgger fine-tunes on the takeovers alone, as the paper describes it.",
        "",
    ]
    L += _table(["method", *tasks], [[m, *[_cell(summary, t, m) for t in tasks]] for m in ["Base", *extra]])
    L += ["", "## Significance", "", "Exact two-sided McNemar test of TER-DAgger against each row on the pooled"]
    L[-1] += " paired trials (the same test seeds, every training seed): p, and the trials only one of the two won."
    L += [""]
    rows = list(dict.fromkeys(m for t in tasks for m in summary["mcnemar"].get(t, {})))
    L += _table(
        ["TER-DAgger vs", *tasks],
        [
            [
                m,
                *[
                    (
                        f"p = {v['p']:.2g} ({v['only_ter']} / {v['only_baseline']} of {v['pairs']})"
                        if (v := summary["mcnemar"].get(t, {}).get(m))
                        else "–"
                    )
                    for t in tasks
                ],
            ]
            for m in rows
        ],
    )
    L += ["", "## Test evaluations per cell", "", "How often each cell's frozen configuration (weights and options)"]
    L[-1] += (
        " was evaluated on its test range, from the sealed-evaluation log (the maximum over training seeds; goal 1)."
    )
    L += [""]
    methods = list(dict.fromkeys(m for t in tasks for m in summary["protocol"]["test_evaluations"].get(t, {})))
    L += _table(
        ["method", *tasks],
        [[m, *[str(summary["protocol"]["test_evaluations"].get(t, {}).get(m, "–")) for t in tasks]] for m in methods],
    )
    L += [
        "",
        f"The ledger records {summary['test_evaluations_in_ledger']} evaluation(s) on test seeds in all.",
        "",
        "## Budget table (training seed 0)",
        "",
        "Success at each number of corrections: TER-DAgger's DAgger rounds, HG-DAgger aggregated over its rounds, "
        "Finetune and Retrain on every correction so far (TER-DAgger's collections); beside it the answered "
        "interventions and the human's seconds of takeover behind it.",
        "",
    ]
    for t in tasks:
        table = summary["budget_table"].get(t, {})
        budgets = sorted({int(b) for rows in table.values() for b in rows})
        L += [f"**{t}**", ""]
        L += _table(
            ["method", *[f"{b} corrections" for b in budgets]],
            [
                [
                    m,
                    *[
                        (
                            _pct(c["rate"])
                            + _ci(c["ci95"])
                            + (
                                f"; {c['interventions']} interventions, {c['human_s']:.0f} s"
                                if c["human_s"] is not None
                                else ""
                            )
                        )
                        if (c := rows.get(str(b)))
                        else "–"
                        for b in budgets
                    ],
                ]
                for m, rows in table.items()
            ],
        )
        L += [""]
    L += ["## Table 4", ""]
    L += _table(
        ["method", *tasks],
        [[m, *[_cell(summary, t, m) + _paper(summary, "table4", t, m) for t in tasks]] for m in ("ACT", "Base")],
    )
    for name, title in (("table5", "Table 5: residual training samples"), ("table6", "Table 6: n_points")):
        for t, rows in summary[name].items():
            L += ["", f"## {title} ({t}, training seed 0)", ""]
            L += _table(
                ["variant", "success"], [[str(k), _pct(v) + _paper(summary, name, t, k)] for k, v in rows.items()]
            )
    L += ["", "## Detection (dev episodes: the thresholds)", ""]
    L += [
        "Precision / recall at the 100 %-recall threshold on the dev-seed base rollouts of each training seed "
        "(`terdagger detect-eval`); the force threshold is the one TER-DAgger's corrections ran with.",
        "",
    ]
    for t, by_seed in summary["detection"].items():
        for k, d in by_seed.items():
            dets = ", ".join(
                f"{n} {100 * v['precision']:.0f}/{100 * v['recall']:.0f}"
                for n, v in d["detectors"].items()
                if v.get("precision") is not None
            )
            L.append(
                f"- {t}, seed {k}: {d['failures']} failures in {d['episodes']} episodes; {dets or 'no table'}; "
                f"force threshold {d['force_threshold']:.4g}" + (f" ({d['note']})" if d.get("note") else "")
            )
    L += _test_detection_section(summary)
    L += [
        "",
        "## Interventions (the collections of Table 1's corrections)",
        "",
        "False alarms are judged from the privileged state at the alarm (plug still laterally inside the capture "
        "range and not inserted): a proxy, not a counterfactual replay. Human seconds: steps under human control.",
        "",
    ]
    rows = []
    for t, by_seed in summary["interventions"].items():
        for k, d in by_seed.items():
            for m, st in d.items():
                rows.append(
                    [t, k, m, str(st["rollouts"]), str(st["interventions"]), str(st["corrections"]),
                     str(st["oracle_false_alarms"]), f"{st['human_s']:.0f}"]
                )  # fmt: skip
    L += _table(["task", "seed", "method", "rollouts", "interventions", "corrections", "false alarms", "human s"], rows)
    L += ["", "## How the evaluation rollouts ended (pooled over training seeds)", ""]
    term_keys = None
    rows = []
    for t, d in summary["outcomes"].items():
        for m, o in d.items():
            term_keys = term_keys or [k for k in o if k not in _OUTCOME_EXTRA]
            rows.append(
                [t, m, *[str(o[k]) for k in term_keys], f"{o['mean_steps']:.0f}", str(o.get("residual_clips", "")),
                 f"{o['failure_lateral_mm_median']:.1f}" if "failure_lateral_mm_median" in o else ""]
            )  # fmt: skip
    if term_keys:
        L += _table(["task", "method", *term_keys, "mean steps", "residual clips", "failures' median lateral mm"], rows)
    if any(summary["by_socket_y"].values()):
        from terdagger.experiments.positions import markdown_table

        L += ["", "## Success by socket position", "", "Successes / trials per socket-y bin [mm]; the first row: the"]
        L[-1] += " training demonstrations. Figure: [by_socket_y.png](by_socket_y.png)."
        L += [""]
        for t, by_method in summary["by_socket_y"].items():
            L += [f"**{t}**", "", *markdown_table(by_method, summary["demos_by_socket_y"].get(t)), ""]
    videos = sorted((res_dir / "videos").glob("*.mp4")) if (res_dir / "videos").is_dir() else []
    if videos:
        L += ["", "## Videos (front | wrist camera, dev seeds)", ""]
        L += [f"- [{v.stem}](videos/{v.name})" for v in videos]
    L += ["", "## Time", "", "Each task's wall time summed over every run that worked on it (each stage's finishing"]
    L[-1] += " run, its remakes, runs that raised, and training epochs of killed runs):"
    L += [""]
    L += [f"- {t}: {s / 3600:.2f} h" for t, s in summary["task_wall_s"].items()]
    cp = summary["critical_path"]
    L += [
        "",
        f"Critical path ({cp['seconds'] / 3600:.2f} h, what more cores cannot shorten): "
        + " → ".join(f"{n} ({summary['stages'][n]['total_s']:.0f} s)" for n in cp["stages"] if n in summary["stages"]),
        "",
    ]
    L += _table(
        ["stage", "seconds (finishing run)", "seconds (all runs)"],
        [[n, f"{v['seconds']:.0f}", f"{v['total_s']:.0f}"] for n, v in summary["stages"].items()],
    )
    if summary.get("machines"):
        L += ["", "Machines the stages ran on:", ""]
        for g in summary["machines"]:
            m = g["machine"]
            what = (
                f"{m['cpu']} ({', '.join(m['simd'])}), {m['cores']} cores, {m['torch_threads']} torch thread(s); "
                f"torch {m['torch']}, numpy {m['numpy']}, mujoco {m['mujoco']}"
                if m
                else "not recorded"
            )
            L.append(f"- {what}: {len(g['stages'])} stage(s)")
    return "\n".join(L) + "\n"


_OUTCOME_EXTRA = ("mean_steps", "residual_clips", "failure_lateral_mm_median", "failure_abs_offset_mm_median")


def plot_table1(summary: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = summary["tasks"]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    w = 0.8 / max(1, len(tasks))
    x = np.arange(len(METHODS))
    for i, t in enumerate(tasks):
        cells = summary["cells"].get(t, {})
        done = [m for m in METHODS if cells.get(m, {}).get("rate") is not None]
        if done:
            xs = np.array([METHODS.index(m) for m in done])
            rates = np.array([cells[m]["rate"] for m in done])
            ci = np.array([cells[m]["ci95"] for m in done])
            ax.bar(xs + i * w, 100 * rates, w, label=f"{t} (ours)", capsize=2,
                   yerr=[np.maximum(0, 100 * (rates - ci[:, 0])), np.maximum(0, 100 * (ci[:, 1] - rates))])  # fmt: skip
        paper = summary["paper"]["table1"].get(t)
        if isinstance(paper, dict):
            ax.scatter(x + i * w, [100 * paper[m] for m in METHODS], color="k", marker="_", s=120, zorder=3,
                       label="paper" if i == 0 else None)  # fmt: skip
    ax.set_xticks(x + w * (len(tasks) - 1) / 2, METHODS, fontsize=8)
    ax.set_ylabel("success [%]")
    ax.set_ylim(0, 105)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    ax.set_title(
        f"Table 1 (simulation), {summary['profile']} profile, mean over training seeds, 95 % Wilson intervals"
        + ("" if summary["complete"] else " (partial)"),
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(summary: dict, res_dir: Path) -> Path:
    """``summary.json``, ``report.md`` and the figures into ``res_dir``, each written whole."""
    import json

    from terdagger.data._fs import write_json_atomic
    from terdagger.experiments.positions import plot_success_by_socket_y

    res_dir = Path(res_dir)
    res_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(res_dir / "summary.json", json.loads(json.dumps(summary, default=float)), indent=1)
    plot_table1(summary, res_dir / "table1.png")
    plot_success_by_socket_y(summary["by_socket_y"], res_dir / "by_socket_y.png")
    text = report_markdown(summary, res_dir)
    tmp = res_dir / "report.md.tmp"
    tmp.write_text(text)
    tmp.replace(res_dir / "report.md")
    return res_dir / "report.md"
