"""How well a trained residual fits its own samples, per region: target spread, error and R^2 in mm.

    python scripts/residual_fit_by_region.py STORE CHECKPOINT [--stride 3] > fit.json

The episodes are split as training split them (``--val-frac``, ``--seed``: the training defaults), so
"val" rows are episodes the residual never saw and "train" rows as many episodes it trained on.
R^2 = 1 - mean(err^2) / var(target) per axis (x, y, z of dp); near 0 means the residual predicts about a
constant there. ``hold`` compares label and prediction with ``x_t - A_hat_{t+1}`` (the residual that would
command the current pose, computable from the inputs alone): correlation and least-squares slope per axis.
A residual trained with ``aux_offset_weight > 0`` also gets ``aux_r2_y``: R^2 in y of its auxiliary head
(the demonstration end's lateral offset from A_hat) against its target and against the residual label.
One JSON object on stdout.
"""
import argparse
import json

import numpy as np
import torch

from terdagger.data import EpisodeStore
from terdagger.editing import REGIONS
from terdagger.policies.checkpoint import load_model
from terdagger.training.datasets import REGION_KEY, ResidualDataset, all_episodes, split_episodes


def predict(model, ds, stride: int, batch: int = 32):
    """Residual predictions and labels ``(n, 6)`` of every ``stride``-th step, the items, and for a model with
    an auxiliary head its predictions and targets ``(n, 2)`` [m] (else None, None)."""
    pred, target, items, aux, aux_target = [], [], [], [], []
    for k in range(len(ds)):
        items += [(k, s) for s in range(0, int(ds.lengths[k]), stride)]
    for i in range(0, len(items), batch):
        rows = [ds[it] for it in items[i:i + batch]]
        b = {key: torch.stack([r[key] for r in rows]) for key in rows[0]}
        with torch.no_grad():
            res, off = model.predict_with_aux_offset(b["images"], b["ee_pose"], b["base_action"])
        pred.append(res.numpy())
        if off is not None:
            aux.append(off.numpy())
            aux_target.append(b["aux_offset"].numpy())
        target.append(b["residual"].numpy())
    if aux:
        return np.concatenate(pred), np.concatenate(target), items, np.concatenate(aux), np.concatenate(aux_target)
    return np.concatenate(pred), np.concatenate(target), items, None, None


def _r2(pred: np.ndarray, target: np.ndarray) -> float | None:
    """R^2 of ``pred`` on ``target`` [m], None where the target is constant (spread under 0.01 mm)."""
    var = float(np.var(target))
    return None if var < 1e-10 else round(float(1.0 - np.mean((pred - target) ** 2) / var), 2)


def _fit(x: np.ndarray, y: np.ndarray) -> dict | None:
    """Correlation and slope of ``y`` on ``x`` per axis, or None where ``x`` or ``y`` is constant."""
    out = {"corr": [], "slope": []}
    for a in range(x.shape[1]):
        if x[:, a].std() < 1e-6 or y[:, a].std() < 1e-6:
            return None
        out["corr"].append(round(float(np.corrcoef(x[:, a], y[:, a])[0, 1]), 2))
        out["slope"].append(round(float(np.polyfit(x[:, a], y[:, a], 1)[0]), 2))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("checkpoint")
    ap.add_argument("--stride", type=int, default=3, help="every n-th step of each episode")
    ap.add_argument("--val-frac", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_model(args.checkpoint, expect_type="residual")
    src = [EpisodeStore.open(args.store, "r")]
    train_eps, val_eps = split_episodes(all_episodes(src), args.val_frac, args.seed)
    region = np.asarray(src[0].array(REGION_KEY)[:]).reshape(-1)
    out = {"store": args.store, "checkpoint": args.checkpoint, "stride": args.stride}
    for name, eps in (("val", val_eps), ("train", train_eps[:len(val_eps)])):
        ds = ResidualDataset(src, eps, model.config.cameras, model.config.image_hw,
                             aux_offset=getattr(model, "aux_head", None) is not None)
        pred, target, items, aux, aux_target = predict(model, ds, args.stride)
        codes = np.array([region[ds.offsets[k] + s] for k, s in items])
        hold_mm = 1e3 * np.array([ds.lowdim[k]["ee_pose"][s, :3] - ds.lowdim[k]["base_action"][s, :3]
                                  for k, s in items])  # x_t - A_hat_{t+1}
        for code, rname in enumerate(REGIONS):
            m = codes == code
            if not m.any():
                continue
            err_mm = 1e3 * (pred[m, :3] - target[m, :3]).astype(np.float64)
            t_mm = 1e3 * target[m, :3].astype(np.float64)
            r2 = 1.0 - (err_mm ** 2).mean(0) / np.maximum(t_mm.var(0), 1e-6)
            out[f"{name}/{rname}"] = {"n": int(m.sum()), "target_std_mm": np.round(t_mm.std(0), 2).tolist(),
                                      "mae_mm": np.round(np.abs(err_mm).mean(0), 2).tolist(),
                                      "r2": np.round(r2, 2).tolist() if t_mm.std() > 1e-3 else None,
                                      "hold_std_mm": np.round(hold_mm[m].std(0), 2).tolist(),
                                      "label_vs_hold": _fit(hold_mm[m], t_mm),
                                      "pred_vs_hold": _fit(hold_mm[m], 1e3 * pred[m, :3].astype(np.float64))}
            if aux is not None:
                out[f"{name}/{rname}"]["aux_r2_y"] = {"vs_aux_target": _r2(aux[m, 1], aux_target[m, 1]),
                                                      "vs_label": _r2(aux[m, 1], target[m, 1]),
                                                      "residual_vs_label": _r2(pred[m, 1], target[m, 1])}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
