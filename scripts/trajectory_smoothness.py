"""How smooth the commanded and measured trajectories of episode stores are, per part of an episode.

    python scripts/trajectory_smoothness.py runs/cpu_libccd/cpu/usb/demos.zarr \
        runs/cpu_libccd/cpu/usb/ter/corrections.zarr runs/cpu_libccd/cpu/usb/xcorrect.zarr > smoothness.json

Retrain and Finetune learn from X_correct, whose first part is the base policy's rollout; the demonstrations they
share with the base are the scripted expert's. This compares the two as training targets. Per part (a
demonstration store: ``demonstration``; a corrections store: ``rollout``, the first ``n_rollout`` steps, and ``human``, the
corrective demonstration from its first insertion step, as ``build_residual_store`` takes it; an X_correct store:
``rollout`` / ``human`` by its ``source`` key) it reports, as the mean over episodes of each episode's median [mm,
position only]:

* ``action_step_mm`` / ``pose_step_mm``: |a_{t+1} - a_t|, how far the commanded / measured pose moves per 20 ms
  step;
* ``action_jerk_mm``: |a_{t+1} - 2 a_t + a_{t-1}|, the commanded pose's second difference, within chunks (the
  steps next to a base re-plan every ``--n-exec`` steps left out) and ``action_jerk_at_seams_mm`` at them
  (rollout parts only);
* ``pose_jerk_mm``: the same for the measured TCP pose;
* ``lead_mm``: |a_t - x_{t+1}|, how far the command leads the pose it produced.
"""
import argparse
import json

import numpy as np

from terdagger.data import EpisodeStore
from terdagger.experiments.dagger import _split


def _jerk(x: np.ndarray) -> np.ndarray:
    """|x_{t+1} - 2 x_t + x_{t-1}| [mm] for t = 1 .. n-2 (``x`` in m, positions)."""
    return 1e3 * np.linalg.norm(np.diff(x, 2, axis=0), axis=1)


def part_stats(action: np.ndarray, pose: np.ndarray, n_exec: int | None) -> dict:
    """One episode part's medians [mm]. ``n_exec``: the base's re-plan period (seams at t % n_exec == 0), or None."""
    a, x = action[:, :3], pose[:, :3]
    ja, jx = _jerk(a), _jerk(x)
    out = {"action_step_mm": float(np.median(1e3 * np.linalg.norm(np.diff(a, axis=0), axis=1))),
           "pose_step_mm": float(np.median(1e3 * np.linalg.norm(np.diff(x, axis=0), axis=1))),
           "pose_jerk_mm": float(np.median(jx)), "lead_mm": float(np.median(1e3 * np.linalg.norm(a[:-1] - x[1:], axis=1)))}
    if n_exec:
        t = np.arange(1, len(a) - 1)  # the centre step of each second difference
        seam = (t % n_exec == 0) | ((t + 1) % n_exec == 0)  # a_t or a_{t+1} starts a new chunk
        out["action_jerk_mm"] = float(np.median(ja[~seam]))
        out["action_jerk_at_seams_mm"] = float(np.median(ja[seam])) if seam.any() else None
    else:
        out["action_jerk_mm"] = float(np.median(ja))
    return out


def store_parts(store: EpisodeStore):
    """``(part name, action, ee_pose, is a base rollout)`` of every episode of a store."""
    kind = store.meta.get("kind")
    for i in range(len(store)):
        ep, meta = store.get_episode(i), store.episode_meta(i)
        if "n_rollout" in meta:  # a corrections store
            b, h = _split(ep, meta)
            yield "rollout", b["action"], b["ee_pose"], True
            yield "human", h["action"], h["ee_pose"], False
        elif kind == "corrected":
            for name, v in (("rollout", 0), ("human", 1)):
                m = ep["source"] == v
                yield name, ep["action"][m], ep["ee_pose"][m], v == 0
        else:
            yield "demonstration", ep["action"], ep["ee_pose"], False


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", nargs="+")
    ap.add_argument("--n-exec", type=int, default=50, help="the base policy's executed steps per chunk")
    args = ap.parse_args()
    report = {}
    for path in args.stores:
        store = EpisodeStore.open(path)
        rows: dict[str, list[dict]] = {}
        for name, action, pose, rollout in store_parts(store):
            if len(action) >= 3:
                rows.setdefault(name, []).append(part_stats(action, pose, args.n_exec if rollout else None))
        report[path] = {name: {"episodes": len(r), **{k: round(float(np.mean([x[k] for x in r if x[k] is not None])), 3)
                                                     for k in r[0]}} for name, r in rows.items()}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
