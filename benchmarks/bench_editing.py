"""Cost of the trajectory editing maths (runs once per intervention, offline, before a DAgger round).

Usage: ``PYTHONPATH=src python benchmarks/bench_editing.py [--repeats 7]``.
Trajectories are realistic: a 500-step base descent (0.5 mm/step in z, a few mm of lateral drift)
with a small orientation wobble (~3°), and a 200-step human correction that starts 8 mm to the side
and 2° off the base at step 300. Prints one JSON object as its last line, times in ms per call
(median over ``--repeats`` runs of a batch of calls):

* ``edit_segment_ms_n10`` .. ``edit_segment_ms_n40``: :func:`edit_segment` at k* = 300 with N = 10..40
  (target: ``edit_segment_ms_n20`` <= 5 ms);
* ``residual_samples_ms``: :func:`residual_samples` on the 500-step rollout and 200-step demo, all four
  regions (target <= 50 ms).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from _timing import per_call_ms  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from terdagger.editing import edit_segment, residual_samples
from terdagger.geometry import quat_exp, quat_mul

TARGETS_MS = {"edit_segment_ms_n20": 5.0, "residual_samples_ms": 50.0}


def descent(rng: np.random.Generator, n: int, start: np.ndarray, dz_m: float, wobble_rad: float) -> np.ndarray:
    """``(n, 7)``: straight descent from ``start`` with smooth lateral drift and orientation wobble."""
    t = np.arange(n)
    drift = np.cumsum(rng.normal(0.0, 2e-4, (n, 2)), axis=0)  # [m]
    p = np.stack([start[0] + drift[:, 0], start[1] + drift[:, 1], start[2] + dz_m * t], axis=-1)
    phase = rng.uniform(0, 2 * np.pi, 3)
    wobble = wobble_rad * np.sin(2 * np.pi * t[:, None] / 80.0 + phase)  # (n, 3) [rad]
    q = quat_mul(quat_exp(wobble), start[3:])
    return np.concatenate([p, q], axis=-1)


def make_rollouts(seed: int = 0, n_b: int = 500, n_h: int = 200, k: int = 300):
    rng = np.random.default_rng(seed)
    down = np.array([0.0, 1.0, 0.0, 0.0])  # gripper pointing down: 180° about x
    base = descent(rng, n_b, np.r_[0.5, 0.0, 0.40, down], -5e-4, 0.05)
    h0 = base[k].copy()
    h0[:3] += [0.008, -0.003, 0.0]
    h0[3:] = quat_mul(quat_exp([0.0, 0.03, 0.02]), h0[3:])
    human = descent(rng, n_h, h0, -4e-4, 0.03)
    # base policy actions: the next pose plus a little prediction noise (1 mm, 0.5°)
    noise = np.concatenate([rng.normal(0, 1e-3, (n_b, 3)), np.zeros((n_b, 4))], axis=-1)
    base_actions = np.concatenate([base[1:], base[-1:]]) + noise
    base_actions[:, 3:] = quat_mul(quat_exp(rng.normal(0, 0.01, (n_b, 3))), base_actions[:, 3:])
    human_actions = np.concatenate([human[1:], human[-1:]]).copy()
    human_actions[:, :3] += rng.normal(0, 2e-3, (n_h, 3))
    return base, base_actions, human, human_actions, k


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    base, base_actions, human, human_actions, k = make_rollouts()
    out: dict[str, float] = {}
    for n_points in (10, 20, 30, 40):
        key = f"edit_segment_ms_n{n_points}"
        out[key] = per_call_ms(lambda: edit_segment(base, k, human[0], n_points=n_points), 20, args.repeats)
        print(f"{key:24s} {out[key]:8.3f}")
    samples = residual_samples(base, base_actions, human, human_actions)
    out["residual_samples_ms"] = per_call_ms(
        lambda: residual_samples(base, base_actions, human, human_actions), 5, args.repeats
    )
    print(f"{'residual_samples_ms':24s} {out['residual_samples_ms']:8.3f}  ({len(samples)} samples, k*={samples.k_star})")
    for key, target in TARGETS_MS.items():
        print(f"{key}: {out[key]:.3f} ms (target <= {target} ms) {'ok' if out[key] <= target else 'OVER'}")
    print(json.dumps({key: round(value, 4) for key, value in out.items()}))


if __name__ == "__main__":
    main()
