"""Equal tuning on dev seeds: every method of Table 1 gets the same number of candidate configurations.

The trusted protocol (docs/reproduce.md) lets each method try the same number of configurations on dev seeds,
the default first, and keeps the best; nothing is chosen on test seeds. Here each method gets four: two variants
(its default, and one change of a generic setting or of its own) times two training lengths (the full epochs and
30 % of them, read from the same run's checkpoints: the learning rate is constant, so the earlier checkpoint is
the shorter run). The variants:

=========================  ============================================  =============================================
method                     variant 0 (default)                           variant 1
=========================  ============================================  =============================================
Base, ACT, FILIC, Retrain  the profile's learning rate                   3 x the learning rate
Finetune                   the profile's learning rate                   0.1 x the learning rate
HG-DAgger                  the whole takeover (retreat included)         the takeover from its first insertion step, as
                                                                         TER-DAgger's X_h (``human_from="insert"``)
TER-DAgger                 ``ReproduceConfig.ter_head``                  the other residual head
=========================  ============================================  =============================================

The tuning runs on one task (``ReproduceConfig.tune_task``), training seed 0, ``tune_trials`` dev seeds from
``DEV_SEED0``; the choice holds for every task and training seed. Rows that are not tuned themselves follow one
that is: "HG-DAgger (aggregated)" takes HG-DAgger's choice, "TER-DAgger (paper head)" the best of the paper-head
candidates (the same evaluations), and the budget table's trainings their method's.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

from terdagger.experiments.stages import StageContext

# the full training first (the default); 0.3: the usb cpu base's validation loss was lowest near epoch 150 of 500
# and rose after it (dev runs, docs/reproduce.md)
EPOCH_FRACTIONS = (1.0, 0.3)
LR_UP, LR_DOWN = 3.0, 0.1
TUNED = ("Base", "ACT", "FILIC", "Retrain", "Finetune", "HG-DAgger", "TER-DAgger")
HEADS = ("paper", "gated_offset")


def variants(method: str, ter_head: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The two variants of ``method`` (module docstring), the default first."""
    if method in ("Base", "ACT", "FILIC", "Retrain"):
        return {"lr_scale": 1.0}, {"lr_scale": LR_UP}
    if method == "Finetune":
        return {"lr_scale": 1.0}, {"lr_scale": LR_DOWN}
    if method == "HG-DAgger":
        return {"takeover_from": "start"}, {"takeover_from": "insert"}
    if method == "TER-DAgger":
        other = next(h for h in HEADS if h != ter_head)
        return {"head": ter_head}, {"head": other}
    raise ValueError(f"{method!r} is not tuned; tuned: {', '.join(TUNED)}")


def epochs_of(fraction: float, epochs: int, every: int) -> int:
    """``fraction`` of ``epochs``, rounded to a multiple of the profile's checkpoint interval ``every`` where that
    leaves at least one interval, else to a whole epoch."""
    multiple = round(fraction * epochs / every) * every
    return multiple if multiple >= every else max(1, round(fraction * epochs))


def candidates(method: str, ter_head: str, epochs: int, every: int) -> list[dict[str, Any]]:
    """The candidate configurations, the default first: each variant at each training length."""
    return [
        {"variant": i, **v, "epochs": epochs_of(f, epochs, every)}
        for i, v in enumerate(variants(method, ter_head))
        for f in EPOCH_FRACTIONS
    ]


def checkpoint_every(epochs: int, every: int) -> int:
    """Checkpoints at every candidate's length, and at least as often as the profile's ``every``."""
    return math.gcd(every, *(epochs_of(f, epochs, every) for f in EPOCH_FRACTIONS))


def label(candidate: dict[str, Any]) -> str:
    """A candidate as a stage-name suffix, e.g. ``lr_scale=3,epochs=250``."""
    return ",".join(f"{k}={_fmt(v)}" for k, v in candidate.items() if k != "variant")


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def epoch_checkpoint(last: str | Path, epoch: int) -> Path:
    """The weights-only checkpoint a run saved after ``epoch`` (``training.loop``: every ``checkpoint_every``
    epochs and the last)."""
    path = Path(last).parent / "checkpoints" / f"epoch_{epoch:04d}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the run saved no checkpoint after epoch {epoch}")
    return path


def among(candidate: dict[str, Any], restrict: dict[str, Any]) -> bool:
    """Whether ``candidate`` has every value of ``restrict`` (a select stage's restriction, e.g. the paper head)."""
    return all(candidate.get(k) == v for k, v in restrict.items())


def select_candidate(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    """The best candidate on dev seeds (the earliest of equals, so the default wins a tie), among those with the
    values ``p["among"]``. Its output, the choice, is what the trainings of the method read."""
    rates = [e["rate"] for e in inputs["candidate"]]
    allowed = [i for i, c in enumerate(p["candidates"]) if among(c, p["among"])]
    best = max(allowed, key=lambda i: (rates[i], -i))
    return {
        "choice": p["candidates"][best],
        "tried": [
            {**c, "dev_rate": r, "dev_trials": len(e["success"])}
            for c, r, e in zip(p["candidates"], rates, inputs["candidate"], strict=True)
        ],
        "among": p["among"],
    }


def copy_chosen(ctx: StageContext, p: dict, inputs: dict, outputs: list[Path]) -> dict:
    """The chosen candidate's checkpoint (from its variant's run), copied to the stage's output: the policy that
    stands for the method on the tuning task and training seed 0."""
    chosen = inputs["choice"][0]["choice"]
    runs = [r["path"] for r in inputs["run"]]  # by variant
    outputs[0].parent.mkdir(parents=True, exist_ok=True)
    tmp = outputs[0].with_suffix(".tmp")
    shutil.copyfile(epoch_checkpoint(runs[chosen["variant"]], chosen["epochs"]), tmp)
    tmp.replace(outputs[0])
    return {"path": str(outputs[0])}


def describe(candidate: dict[str, Any]) -> str:
    """A candidate for the report."""
    parts = []
    for k, v in candidate.items():
        if k in ("variant", "dev_rate", "dev_trials"):
            continue
        parts.append(f"{k} {_fmt(v)}")
    return ", ".join(parts)


__all__ = [
    "EPOCH_FRACTIONS",
    "TUNED",
    "among",
    "candidates",
    "checkpoint_every",
    "copy_chosen",
    "describe",
    "epoch_checkpoint",
    "epochs_of",
    "label",
    "select_candidate",
    "variants",
]
