"""Success rate by DAgger round: each residual training seed, and the ensembles, with 95 % Wilson intervals.

    python scripts/plot_rounds.py results/cpu/rerun/experiments results/cpu/rerun/rounds.png

Reads the rerun's evaluation JSONs (``EvalResult.to_json``, or a round summary with its ``eval``) named in
``RUNS`` below and draws one panel per task: x = the round, a marker per training seed, a star per ensemble
(its members listed in the legend). Prints the plotted numbers as JSON.
"""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

# (task, round, label, file under the experiments folder); round 1 = the reproduction's
RUNS = [
    ("usb", 1, "seed 0", "../summary.json"),
    ("usb", 1, "seed 1", "usb_residual_seed1_eval.json"),
    ("usb", 1, "seed 2", "usb_residual_seed2_eval.json"),
    ("usb", 1, "ensemble r1 s0-2", "usb_residual_ensemble_seeds012_eval.json"),
    ("usb", 2, "seed 0", "usb_ter_dagger_round2.json"),
    ("usb", 2, "seed 1", "usb_ter_dagger_round2_seed1_eval.json"),
    ("usb", 2, "ensemble r2 s0-1", "usb_ter_dagger_round2_ensemble_seeds01_eval.json"),
    ("usb", 3, "seed 0", "usb_ter_dagger_round3.json"),
    ("usb", 3, "seed 1", "usb_ter_dagger_round3_seed1_eval.json"),
    ("usb", 3, "ensemble r2 s0-1 + r3 s0", "usb_ter_dagger_ensemble_r2s0_r2s1_r3s0_eval.json"),
    ("usb", 3, "ensemble r2-3 s0-1", "usb_ter_dagger_ensemble_rounds23_seeds01_eval.json"),
    ("usb", 4, "seed 0", "usb_ter_dagger_round4.json"),
    ("usb", 4, "seed 1", "usb_ter_dagger_round4_seed1_eval.json"),
    ("usb", 4, "ensemble r4 s0-1", "usb_ter_dagger_round4_ensemble_seeds01_eval.json"),
    ("usb", 5, "seed 0", "usb_ter_dagger_round5_seed0_eval.json"),
    ("usb", 5, "seed 1", "usb_ter_dagger_round5_seed1_eval.json"),
    ("usb", 5, "ensemble r5 s0-1 (rolled out by r4 s0-1)", "usb_ter_dagger_round5.json"),
    ("usb", 5, "ensemble r4-5 s0-1", "usb_ter_dagger_ensemble_rounds45_seeds01_eval.json"),
    ("usb", 6, "seed 0", "usb_ter_dagger_round6_seed0_eval.json"),
    ("usb", 6, "seed 1", "usb_ter_dagger_round6_seed1_eval.json"),
    ("usb", 6, "ensemble r6 s0-1 (rolled out by r5 s0-1)", "usb_ter_dagger_round6.json"),
    ("two_pin", 1, "seed 0", "../summary.json"),
    ("two_pin", 1, "seed 1", "two_pin_residual_seed1_eval.json"),
    ("two_pin", 1, "seed 2", "two_pin_residual_seed2_eval.json"),
    ("two_pin", 1, "ensemble r1 s0-2", "two_pin_residual_ensemble_seeds012_eval.json"),
    ("two_pin", 2, "seed 0", "two_pin_ter_dagger_round2.json"),
    ("two_pin", 2, "seed 1", "two_pin_ter_dagger_round2_seed1_eval.json"),
    ("two_pin", 2, "ensemble r2 s0-1", "two_pin_ter_dagger_round2_ensemble_seeds01_eval.json"),
    ("two_pin", 3, "seed 0", "two_pin_ter_dagger_round3.json"),
    ("two_pin", 3, "seed 1", "two_pin_ter_dagger_round3_seed1_eval.json"),
    ("two_pin", 3, "ensemble r2-3 s0-1", "two_pin_ter_dagger_ensemble_rounds23_seeds01_eval.json"),
    ("two_pin", 4, "seed 0", "two_pin_ter_dagger_round4.json"),
    ("two_pin", 4, "seed 1", "two_pin_ter_dagger_round4_seed1_eval.json"),
    ("two_pin", 4, "ensemble r4 s0-1", "two_pin_ter_dagger_round4_ensemble_seeds01_eval.json"),
    ("two_pin", 5, "seed 0", "two_pin_ter_dagger_round5_seed0_eval.json"),
    ("two_pin", 5, "seed 1", "two_pin_ter_dagger_round5_seed1_eval.json"),
    ("two_pin", 5, "ensemble r5 s0-1 (rolled out by r4 s0-1)", "two_pin_ter_dagger_round5.json"),
    ("two_pin", 6, "seed 0", "two_pin_ter_dagger_round6_seed0_eval.json"),
    ("two_pin", 6, "seed 1", "two_pin_ter_dagger_round6_seed1_eval.json"),
    ("two_pin", 6, "ensemble r6 s0-1 (rolled out by r5 s0-1)", "two_pin_ter_dagger_round6.json"),
]
PAPER = {"usb": 0.90, "two_pin": 0.96}  # TER-DAgger, Table 1 (simulation)


def _rate(path: Path, task: str) -> tuple[float, float, float] | None:
    if not path.exists():
        return None
    d = json.loads(path.read_text())
    if path.name == "summary.json":  # the reproduction's round 1 (the rerun's partial report)
        rate = d["table1"][task].get("TER-DAgger")
        ci = d.get("ci95", {}).get(task, {}).get("TER-DAgger")
        return None if rate is None or ci is None else (rate, *ci)
    d = d.get("eval", d)
    return d["rate"], *d["ci95"]


def main() -> None:
    exp, out = Path(sys.argv[1]), Path(sys.argv[2])
    tasks = sorted({t for t, *_ in RUNS}, reverse=True)
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 5), sharey=True)
    plotted = []
    for ax, task in zip(axes, tasks):
        n_ens: dict[int, int] = {}
        for task_, r, label, name in RUNS:
            if task_ != task or (v := _rate(exp / name, task)) is None:
                continue
            rate, lo, hi = v
            ens = label.startswith("ensemble")
            if ens:
                n_ens[r] = n_ens.get(r, 0) + 1
            dx = 0.05 + 0.12 * n_ens[r] if ens else -0.15 + 0.08 * int(label.split()[-1])
            ax.errorbar(r + dx, 100 * rate, yerr=[[100 * (rate - lo)], [100 * (hi - rate)]], fmt="*" if ens else "o",
                        ms=11 if ens else 6, capsize=3, color=f"C{2 + n_ens[r]}" if ens else f"C{int(label.split()[-1])}",
                        label=label if ens or r == 1 else None)
            plotted.append({"task": task, "round": r, "label": label, "rate": rate, "ci95": [lo, hi]})
        ax.axhline(100 * PAPER[task], color="k", ls="--", lw=1, label="paper (one round)")
        ax.set(title=task, xlabel="DAgger round", xticks=sorted({r for t, r, *_ in RUNS if t == task}))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3)
    axes[0].set_ylabel("success over 50 trials [%] (95 % Wilson)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(json.dumps(plotted, indent=1))


if __name__ == "__main__":
    main()
