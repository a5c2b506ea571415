"""Audit of the paper's residual labels against the privileged socket position (no model involved).

For every correction of a corrections store, the four-region samples are built exactly as
``terdagger.experiments.dagger.build_residual_store`` does (``_split`` + ``residual_samples``); the socket's
aligned TCP position comes from the episode's seed (``env.target_tcp_pose``). Per region it reports the label's
spread and how well the label's lateral part agrees with the *aligning* correction ``p_aligned - p(A_hat)``
(x, y): the correction a perfect residual would need to put the base's next pose over the socket. The post
region also reports where in X_h its nearest human pose lies (height above the socket) and the label's z.
By height of x_t above the socket top it reports the median z of the label and of ``x_t - A_hat`` (how far the
base commands ahead of / below the measured pose: the impedance lead, or the push in contact).

    python scripts/residual_label_audit.py runs/cpu/usb/ter/corrections.zarr --out results/.../audit.json
"""
import argparse
import json

import numpy as np
from tqdm import tqdm

from terdagger.data import EpisodeStore
from terdagger.editing import REGIONS, residual_samples
from terdagger.editing.distance import W_P, W_Q, _distance
from terdagger.experiments.dagger import DEFAULT_HUMAN_FROM, _split
from terdagger.sim import make_env


HEIGHT_BINS_MM = ((-1e9, 0), (0, 5), (5, 20), (20, 60), (60, 100), (100, 1e9))  # x_t above the socket top


def _fit(label: np.ndarray, ideal: np.ndarray) -> dict:
    """corr, slope (label on ideal), and the std of label - ideal [mm]."""
    if label.size < 3 or np.std(ideal) == 0:
        return {"n": int(label.size)}
    c = float(np.corrcoef(label, ideal)[0, 1])
    slope = float(np.polyfit(ideal, label, 1)[0])
    return {"n": int(label.size), "corr": round(c, 3), "slope": round(slope, 3),
            "std_label_mm": round(1e3 * float(np.std(label)), 3), "std_ideal_mm": round(1e3 * float(np.std(ideal)), 3),
            "rms_label_minus_ideal_mm": round(1e3 * float(np.sqrt(np.mean((label - ideal) ** 2))), 3)}


def audit(path: str, n_points: int = 20, human_from: str = DEFAULT_HUMAN_FROM, human_target: str = "pose") -> dict:
    src = EpisodeStore.open(path, "r")
    env = make_env(src.meta["task"])
    per = {r: {"label": [], "ideal": [], "height_mm": [], "nearest_height_mm": [], "lead": []} for r in REGIONS}
    for i in tqdm(range(len(src)), desc="audit"):
        env.reset(seed=src.episode_meta(i)["seed"])
        aligned = env.target_tcp_pose(0.0)  # TCP pose with the plug tip at the socket top, aligned
        ep = src.get_episode(i)
        b, h = _split(ep, src.episode_meta(i), human_from)
        targets = h["action"] if human_target == "command" else None  # the commanded poses, or the paper's x^h
        smp = residual_samples(b["ee_pose"], b["base_action"], h["ee_pose"], h["base_action"], n_points=n_points,
                               human_targets=targets)
        for code, name in enumerate(REGIONS):
            m = np.asarray(smp.region) == code
            if not m.any():
                continue
            a = np.asarray(smp.base_action)[m]
            per[name]["label"].append(np.asarray(smp.residual)[m, :3])
            per[name]["ideal"].append(aligned[None, :2] - a[:, :2])
            per[name]["height_mm"].append(1e3 * (np.asarray(smp.state)[m, 2] - aligned[2]))
            per[name]["lead"].append(np.asarray(smp.state)[m, :3] - a[:, :3])  # x_t - A_hat
            if name == "post":
                hs = h["ee_pose"] if targets is None else targets  # the set residual_samples searched
                d = _distance(a[:, None, :], hs[None, :, :], W_P, W_Q)
                near = h["ee_pose"][np.argmin(d, axis=1)]  # (heights of the measured pose either way)
                per[name]["nearest_height_mm"].append(1e3 * (near[:, 2] - aligned[2]))
    out = {"store": path, "n_corrections": len(src), "n_points": n_points, "human_from": human_from,
           "human_target": human_target, "regions": {}}
    for name, v in per.items():
        if not v["label"]:
            continue
        lab, ideal, hgt = (np.concatenate(v[k]) for k in ("label", "ideal", "height_mm"))  # (n, 3), (n, 2), (n,)
        r = {"n": int(lab.shape[0]),
             "label_std_mm": [round(1e3 * float(s), 3) for s in lab.std(axis=0)],
             "label_mean_mm": [round(1e3 * float(s), 3) for s in lab.mean(axis=0)],
             "height_above_socket_mm_p10_p50_p90": [round(float(q), 1) for q in np.percentile(hgt, [10, 50, 90])],
             "x_vs_aligning": _fit(lab[:, 0], ideal[:, 0]), "y_vs_aligning": _fit(lab[:, 1], ideal[:, 1]),
             "aligning_norm_mm_p50_p90": [round(1e3 * float(q), 2)
                                          for q in np.percentile(np.linalg.norm(ideal, axis=1), [50, 90])]}
        lead = np.concatenate(v["lead"])
        r["z_by_height_mm"] = {}
        for lo, hi in HEIGHT_BINS_MM:
            m = (hgt >= lo) & (hgt < hi)
            if m.any():
                r["z_by_height_mm"][f"[{lo}, {hi})"] = {
                    "n": int(m.sum()), "label_z_median": round(1e3 * float(np.median(lab[m, 2])), 3),
                    "x_minus_Ahat_z_median": round(1e3 * float(np.median(lead[m, 2])), 3),
                    "label_xy_abs_median": round(1e3 * float(np.median(np.linalg.norm(lab[m, :2], axis=1))), 3)}
        if v["nearest_height_mm"]:
            nh = np.concatenate(v["nearest_height_mm"])
            r["nearest_human_height_mm_p10_p50_p90"] = [round(float(q), 1) for q in np.percentile(nh, [10, 50, 90])]
            r["label_z_abs_over_5mm_frac"] = round(float(np.mean(np.abs(lab[:, 2]) > 0.005)), 3)
        out["regions"][name] = r
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("corrections")
    ap.add_argument("--n-points", type=int, default=20)
    ap.add_argument("--human-from", default=DEFAULT_HUMAN_FROM)
    ap.add_argument("--human-target", choices=("pose", "command"), default="pose")
    ap.add_argument("--out")
    a = ap.parse_args()
    res = audit(a.corrections, a.n_points, a.human_from, a.human_target)
    txt = json.dumps(res, indent=1)
    print(txt)
    if a.out:
        with open(a.out, "w") as f:
            f.write(txt + "\n")


if __name__ == "__main__":
    main()
