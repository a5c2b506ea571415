"""Can a better read-out of a trained residual's encoder fit the labels? Heads refitted on frozen features.

    python scripts/residual_head_probe.py STORE CHECKPOINT [--stride 2] [--epochs 300] > probe.json

Encodes every ``--stride``-th step of the store's episodes once with the checkpoint's encoder (the CLS
output, ``ResidualModel._encode``), split into training / validation episodes as training split them, then
fits read-outs of the frozen features to the normalised residual label with the training loss (L1) for
``--epochs`` full passes (Adam, batch 256):

    trained      the checkpoint's own head (no refit): the reference
    linear       a fresh linear layer on the CLS output
    mlp          Linear(D, 256) -> GELU -> Linear(256, 6) on the CLS output
    mlp+pose     the same MLP on [CLS output, normalised x_t, normalised A_hat] (the state skips the encoder)

Per head and region (validation episodes): R^2 and MAE [mm] of dp in y (the socket's axis). A refitted head
that fits where the trained one does not means the encoder has the information and the end-to-end schedule
did not get it into the read-out; one that fails as well means the features lack it.
One JSON object on stdout.
"""
import argparse
import json

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from terdagger.data import EpisodeStore
from terdagger.editing import REGIONS
from terdagger.policies.checkpoint import load_model
from terdagger.training.datasets import REGION_KEY, ResidualDataset, all_episodes, split_episodes


def encode(model, ds: ResidualDataset, stride: int, batch: int = 64) -> dict[str, np.ndarray]:
    """CLS features ``(n, D)``, normalised pose / action ``(n, 7)``, normalised label ``(n, 6)``, label [m]."""
    nz = model.normalizer
    items = [(k, s) for k in range(len(ds)) for s in range(0, int(ds.lengths[k]), stride)]
    out: dict[str, list] = {"cls": [], "pose": [], "action": [], "target": [], "label_m": [], "trained": []}
    for i in tqdm(range(0, len(items), batch), desc="encode", leave=False):
        rows = [ds[it] for it in items[i:i + batch]]
        b = {key: torch.stack([r[key] for r in rows]) for key in rows[0]}
        with torch.no_grad():
            cls = model._encode(b["images"], b["ee_pose"], b["base_action"])
            out["cls"].append(cls.numpy())
            out["trained"].append(model._heads(cls, b["ee_pose"], b["base_action"])[0].numpy())  # gated, if so
            out["pose"].append(nz.normalize("ee_pose", b["ee_pose"]).numpy())
            out["action"].append(nz.normalize("action", b["base_action"]).numpy())
            out["target"].append(nz.normalize_residual(b["residual"]).numpy())
        out["label_m"].append(b["residual"].numpy())
    arrays = {k: np.concatenate(v) for k, v in out.items()}
    arrays["items"] = np.array(items)
    return arrays


def fit_head(head: nn.Module, x: np.ndarray, y: np.ndarray, epochs: int, seed: int) -> nn.Module:
    """Full-batch-pass L1 regression of ``y`` on ``x`` (Adam, lr 1e-3, batch 256)."""
    torch.manual_seed(seed)
    xt, yt = torch.as_tensor(x), torch.as_tensor(y)
    opt = torch.optim.Adam(head.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in tqdm(range(epochs), desc="fit", leave=False):
        for idx in torch.randperm(len(xt), generator=gen).split(256):
            loss = (head(xt[idx]) - yt[idx]).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return head


def region_scores(pred_n: np.ndarray, data: dict, codes: np.ndarray, scale: np.ndarray) -> dict:
    """R^2 and MAE [mm] in y of the unnormalised prediction, per region."""
    pred_m = pred_n * scale
    out = {}
    for code, name in enumerate(REGIONS):
        m = codes == code
        if not m.any():
            continue
        err = 1e3 * (pred_m[m, 1] - data["label_m"][m, 1])
        var = float(np.var(1e3 * data["label_m"][m, 1]))
        out[name] = {"n": int(m.sum()), "mae_y_mm": round(float(np.abs(err).mean()), 2),
                     "r2_y": round(1.0 - float(np.mean(err ** 2)) / var, 2) if var > 1e-4 else None}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("checkpoint")
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--val-frac", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0, help="the training split's seed")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_model(args.checkpoint, expect_type="residual")
    model.eval()
    src = [EpisodeStore.open(args.store, "r")]
    region = np.asarray(src[0].array(REGION_KEY)[:]).reshape(-1)
    train_eps, val_eps = split_episodes(all_episodes(src), args.val_frac, args.seed)
    data = {}
    for name, eps in (("train", train_eps), ("val", val_eps)):
        ds = ResidualDataset(src, eps, model.config.cameras, model.config.image_hw)
        data[name] = encode(model, ds, args.stride)
        data[name]["codes"] = np.array([region[ds.offsets[k] + s] for k, s in data[name]["items"]])
    scale = model.normalizer.residual_scale.numpy()
    d = data["train"]["cls"].shape[1]
    heads = {"linear": (nn.Linear(d, 6), ("cls",)),
             "mlp": (nn.Sequential(nn.Linear(d, 256), nn.GELU(), nn.Linear(256, 6)), ("cls",)),
             "mlp+pose": (nn.Sequential(nn.Linear(d + 14, 256), nn.GELU(), nn.Linear(256, 6)),
                          ("cls", "pose", "action"))}
    out = {"store": args.store, "checkpoint": args.checkpoint, "stride": args.stride, "epochs": args.epochs,
           "n_train": len(data["train"]["cls"]), "n_val": len(data["val"]["cls"])}
    for split in ("train", "val"):
        out[f"trained/{split}"] = region_scores(data[split]["trained"], data[split], data[split]["codes"], scale)
    for name, (head, keys) in heads.items():
        x = {s: np.concatenate([data[s][k] for k in keys], axis=1).astype(np.float32) for s in data}
        fit_head(head, x["train"], data["train"]["target"].astype(np.float32), args.epochs, args.seed)
        with torch.no_grad():
            for split in ("train", "val"):
                pred = head(torch.as_tensor(x[split])).numpy()
                out[f"{name}/{split}"] = region_scores(pred, data[split], data[split]["codes"], scale)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
