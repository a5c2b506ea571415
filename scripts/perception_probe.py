"""Perception probe: can the residual's image encoder read the plug's lateral offset from the socket?

Builds a residual-format store from demonstration / corrections stores in which the label is the lateral offset
``dA = (0, y_socket - y_tcp, 0, 0, 0, 0)`` [m] of every ``--stride``-th step (the socket's y from the
episode's seed, the TCP's y from ``ee_pose``), then trains the cpu-profile residual on it with
``terdagger train`` like any residual. ``x_t`` is one of the residual's inputs and its other one,
``A_hat``, is set to ``x_t`` (a demonstration's action heads for the socket and would leak it), so the only
way to the label is the socket's position in the images: the validation error of this run is how well this encoder at
this resolution localises the socket, the same information the base and the residual need to insert.

    python scripts/perception_probe.py build runs/exp/usb_probe.zarr runs/cpu/usb/demos.zarr \
        runs/cpu/usb/ter/corrections.zarr --stride 4
    terdagger train --policy residual --profile cpu --data runs/exp/usb_probe.zarr --out runs/exp/usb_probe --epochs 20
    python scripts/perception_probe.py eval runs/exp/usb_probe.zarr runs/exp/usb_probe/last.pt
(the validation episodes of the training split: the lateral offset's error [mm] by height above the socket
and by misalignment. In the demonstrations the plug is aligned whenever it is near the socket; the
corrections' base rollouts add the misaligned states near the socket that the residual must correct.)
"""
import argparse

import numpy as np
from tqdm import tqdm

from terdagger.data import EpisodeStore, float_key, pose_key
from terdagger.sim import make_env


def build(sources: list[str], out: str, stride: int) -> None:
    """Every ``stride``-th step of every episode of ``sources`` (demonstrations and / or a corrections store,
    whose base rollouts reach the socket misaligned: the states the residual has to correct)."""
    srcs = [EpisodeStore.open(p, "r") for p in sources]
    tasks = {s.meta["task"] for s in srcs}
    if len(tasks) != 1:
        raise SystemExit(f"the sources hold different tasks: {sorted(tasks)}")
    task = tasks.pop()
    env = make_env(task)
    extra = {"base_action": pose_key("here: x_t (carries nothing)"), "residual": float_key(6, "float64", "label")}
    meta = {"task": task, "fps": 50, "kind": "perception_probe", "sources": list(sources), "stride": stride}
    dst = EpisodeStore.create(out, meta=meta, image_hw=srcs[0].image_hw, extra_keys=extra)
    for j, src in enumerate(srcs):
        for i in tqdm(range(len(src)), desc=f"probe store <- {sources[j]}"):
            seed = src.episode_meta(i)["seed"]
            env.reset(seed=seed)
            y_socket = float(env.socket_pose[1])
            ep = src.get_episode(i)
            steps = {k: v[::stride] for k, v in ep.items() if k in dst.specs}
            label = np.zeros((len(steps["ee_pose"]), 6))
            label[:, 1] = y_socket - steps["ee_pose"][:, 1]
            steps["base_action"] = steps["ee_pose"]  # no information: a source's action may lead to the socket
            steps["residual"] = label
            steps["phase"] = np.zeros(len(label), np.int8)
            dst.add_episode(steps, {"seed": seed, "y_socket_m": y_socket, "source": j, "episode": i,
                                    "z_socket_m": float(env.socket_pose[2])})
    dst.close()


def evaluate(store: str, checkpoint: str, val_frac: float = 0.1, seed: int = 0) -> dict:
    """Validation error of the lateral offset [mm], by the TCP's height above the socket and by whether the
    plug is misaligned by more than the 1.05 mm capture range."""
    import sys
    from pathlib import Path

    import torch

    from terdagger.policies.checkpoint import load_model
    from terdagger.training.datasets import ResidualDataset, all_episodes, split_episodes

    sys.path.insert(0, str(Path(__file__).parent))
    from residual_fit_by_region import predict

    torch.set_num_threads(1)
    model, _ = load_model(checkpoint, expect_type="residual")
    src = EpisodeStore.open(store, "r")
    _, val_eps = split_episodes(all_episodes([src]), val_frac, seed)
    ds = ResidualDataset([src], val_eps, model.config.cameras, model.config.image_hw)
    pred, target, items, _, _ = predict(model, ds, 1)
    z_socket = np.array([src.episode_meta(val_eps[k][1])["z_socket_m"] for k, _ in items])
    height_cm = 100 * (np.array([ds.lowdim[k]["ee_pose"][s, 2] for k, s in items]) - z_socket)
    label_mm = 1e3 * target[:, 1].astype(np.float64)
    err_mm = 1e3 * (pred[:, 1] - target[:, 1]).astype(np.float64)
    out = {"store": store, "checkpoint": checkpoint, "val_episodes": len(val_eps),
           "sources_of_val": sorted({int(src.episode_meta(i)["source"]) for _, i in val_eps})}
    for name, hmask in (("above 10 cm", height_cm > 10), ("2-10 cm", (height_cm > 2) & (height_cm <= 10)),
                        ("below 2 cm", height_cm <= 2)):
        for aname, amask in (("aligned (|offset| <= 1.05 mm)", np.abs(label_mm) <= 1.05),
                             ("misaligned (|offset| > 1.05 mm)", np.abs(label_mm) > 1.05)):
            m = hmask & amask
            if m.any():
                out[f"{name}, {aname}"] = {
                    "n": int(m.sum()), "label_abs_mean_mm": round(float(np.abs(label_mm[m]).mean()), 2),
                    "mae_mm": round(float(np.abs(err_mm[m]).mean()), 2),
                    "p90_abs_err_mm": round(float(np.quantile(np.abs(err_mm[m]), 0.9)), 2)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build")
    b.add_argument("out")
    b.add_argument("sources", nargs="+", help="demonstration / corrections stores of one task")
    b.add_argument("--stride", type=int, default=4)
    e = sub.add_parser("eval")
    e.add_argument("store")
    e.add_argument("checkpoint")
    args = ap.parse_args()
    if args.cmd == "build":
        build(args.sources, args.out, args.stride)
    else:
        import json
        print(json.dumps(evaluate(args.store, args.checkpoint), indent=1))


if __name__ == "__main__":
    main()
