"""What the residual does in closed loop: its lateral output against the two parts of the ideal correction.

    python scripts/residual_rollout_trace.py TASK BASE.pt RESIDUAL.pt[,RESIDUAL2.pt ...] SEED [SEED ...] > trace.json

Runs base + residual from each seed (as ``terdagger eval`` does) and, at every step where the TCP is below
``--below-mm`` above its aligned pose at the socket top (privileged, ``env.target_tcp_pose``), splits the
correction a perfect residual would make, ``p_aligned - A_hat``, into

    hold = x_t - A_hat_{t+1}           what the proprioceptive inputs alone give ("stay where you are")
    e    = p_aligned - x_t              the plug's remaining lateral error, which only the images show

and fits the residual's y output as ``dA_y ~ a * hold_y + b * e_y`` (least squares over the steps). The ideal
residual has a = b = 1; a residual that holds the pose it has reached has b ~ 0, and then a rollout the residual
has moved part of the way stays misaligned. Also per seed: termination, the final |e_y| [mm], and the median
|e_y| and |dA_y - (hold_y + e_y)| over the steps below the height, the final height of the TCP above its aligned
pose [mm] (negative: inserted), and the mean z of dA and of hold over the last 50 steps [mm] (a residual that
cancels the base's downward push has dA_z ~ hold_z > 0).
``--aux`` (a residual with an auxiliary offset head, one checkpoint): the rollouts record their images, and the
recorded steps are replayed through the model to fit its auxiliary y output the same way (``aux_y ~ a * hold_y +
b * e_y``; its target is hold + e) and, with ``gated_offset``, the gate's median below and above the height.
``--axis x`` does all of this for the x axis instead (keys ``..._x``; the socket's x is fixed, so there the
ideal correction is the base's own x and any image-driven output is noise). One JSON object on stdout.
"""
import argparse
import json
import sys

import numpy as np
import torch

from terdagger.experiments.evaluate import make_env_for, make_runner
from terdagger.runtime import run_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task")
    ap.add_argument("policy")
    ap.add_argument("residual", help="residual checkpoint; several, comma-separated: their mean (an ensemble)")
    ap.add_argument("seeds", type=int, nargs="+")
    ap.add_argument("--below-mm", type=float, default=60.0, help="steps with the TCP under this height [mm]")
    ap.add_argument("--aux", action="store_true", help="also replay the auxiliary offset head (and gate)")
    ap.add_argument("--axis", choices=("x", "y"), default="y", help="the lateral axis to split and fit")
    args = ap.parse_args()
    torch.set_num_threads(1)
    residual = args.residual.split(",") if "," in args.residual else args.residual
    runner = make_runner(args.policy, residual)
    env = make_env_for(args.task, runner)
    rows, hold_all, e_all, res_all = [], [], [], []
    i, ax = "xy".index(args.axis), args.axis
    replay = _Replay(residual, i) if args.aux else None
    for seed in args.seeds:
        r = run_policy(env, runner, seed, record_images=args.aux)
        aligned = env.target_tcp_pose(0.0)  # (7,), fixed for the episode
        x, a_hat, res = (r.arrays[k][:, :3] for k in ("ee_pose", "base_action", "residual"))
        below = (x[:, 2] - aligned[2]) < 1e-3 * args.below_mm
        hold, e = x - a_hat, aligned[None, :3] - x  # (T, 3)
        row = {"seed": seed, "termination": r.termination, "steps_below": int(below.sum()),
               f"final_abs_e_{ax}_mm": round(1e3 * abs(float(e[-1, i])), 2),
               "final_height_mm": round(1e3 * float(x[-1, 2] - aligned[2]), 2),  # TCP above its aligned pose
               "last50_dA_z_mm": round(1e3 * float(res[-50:, 2].mean()), 2),
               "last50_hold_z_mm": round(1e3 * float(hold[-50:, 2].mean()), 2),
               f"median_abs_e_{ax}_mm": None, f"median_abs_miss_{ax}_mm": None}
        if below.any():
            hold_all.append(hold[below, i])
            e_all.append(e[below, i])
            res_all.append(res[below, i])
            row[f"median_abs_e_{ax}_mm"] = round(1e3 * float(np.median(np.abs(e_all[-1]))), 2)
            row[f"median_abs_miss_{ax}_mm"] = round(1e3 * float(np.median(np.abs(res_all[-1] - hold_all[-1] - e_all[-1]))), 2)
        if replay is not None:
            replay.add(r.arrays, below, hold, e)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    h, e, d = (np.concatenate(v) for v in (hold_all, e_all, res_all))
    out = {"task": args.task, "policy": args.policy, "residual": residual, "below_mm": args.below_mm,
           "steps": int(len(d)), f"fit_dA_{ax}": _fit(h, e, d),
           "std_mm": {f"hold_{ax}": round(1e3 * float(h.std()), 2), f"e_{ax}": round(1e3 * float(e.std()), 2)},
           "trials": rows}
    if replay is not None:
        out["aux"] = replay.summary()
    print(json.dumps(out, indent=1))


def _fit(hold: np.ndarray, e: np.ndarray, y: np.ndarray) -> dict:
    """Least squares ``y ~ a * hold + b * e`` over the steps. Where the base is exact on the axis (x: the
    socket's x is fixed) hold = -e and only a - b is defined: then ``y ~ c * hold`` (``c_hold_collinear``)."""
    if abs(np.corrcoef(hold, e)[0, 1]) > 0.999:
        c = float(hold @ y / (hold @ hold))
        return {"c_hold_collinear": round(c, 3)}
    coef, *_ = np.linalg.lstsq(np.stack([hold, e], axis=1), y, rcond=None)
    return {"a_hold": round(float(coef[0]), 3), "b_image_error": round(float(coef[1]), 3)}


class _Replay:
    """The auxiliary head's lateral output (and the gate) on the recorded steps of the rollouts."""

    def __init__(self, residual, axis: int) -> None:
        from terdagger.policies import load_policy

        if not isinstance(residual, str):
            raise SystemExit("--aux takes one residual checkpoint, not an ensemble")
        self.model = load_policy(residual).model.eval()
        if getattr(self.model, "aux_head", None) is None:
            raise SystemExit(f"{residual} has no auxiliary offset head (trained with aux_offset_weight = 0)")
        self.i = axis
        self.aux, self.hold, self.e, self.gate, self.below, self.raw_gap = [], [], [], [], [], []

    def add(self, arrays, below, hold, e) -> None:
        m = self.model
        images = torch.stack([torch.from_numpy(np.ascontiguousarray(arrays[c])) for c in m.config.cameras], dim=1)
        pose = torch.tensor(arrays["ee_pose"], dtype=torch.float32)
        base = torch.tensor(arrays["base_action"], dtype=torch.float32)
        with torch.inference_mode():
            cls = torch.cat([m._encode(images[i:i + 64], pose[i:i + 64], base[i:i + 64]) for i in range(0, len(pose), 64)])
            out, aux, logit = m._heads(cls, pose, base)
            res = m._residual(out, pose, base).numpy()
        scale = m.normalizer.residual_scale[:2].numpy()
        self.aux.append((aux.numpy() * scale)[below, self.i])
        self.hold.append(hold[below, self.i])
        self.e.append(e[below, self.i])
        self.below.append(below)
        if logit is not None:
            self.gate.append(torch.sigmoid(logit[:, 0]).numpy())
        recorded = arrays["residual"][:, :3]  # bounded at run time: compare where the bound did not act
        unclipped = np.linalg.norm(res[:, :3], axis=1) < m.config.max_dp_m
        self.raw_gap.append(np.abs(res[unclipped, :3] - recorded[unclipped]).max(initial=0.0))

    def summary(self) -> dict:
        aux, h, e = (np.concatenate(v) for v in (self.aux, self.hold, self.e))
        ax = "xy"[self.i]
        out = {f"fit_aux_{ax}": _fit(h, e, aux),
               f"median_abs_aux_miss_{ax}_mm": round(1e3 * float(np.median(np.abs(aux - h - e))), 2),
               "replay_max_abs_diff_m": float(max(self.raw_gap))}  # the replay reproduces the rollout's residual
        if self.gate:
            g, below = np.concatenate(self.gate), np.concatenate(self.below)
            out["gate_median"] = {"below": round(float(np.median(g[below])), 3),
                                  "above": round(float(np.median(g[~below])), 3)}
        return out


if __name__ == "__main__":
    main()
