"""Per-update cost of the online failure detectors (they run at 50 Hz: 20 ms per step in all).

Usage: ``PYTHONPATH=src python benchmarks/bench_detect.py [--steps 5000]``.
Prints one JSON object as its last line, times in ms per update (median over ``--repeats`` runs):

* ``force_update_ms``, ``position_update_ms``: ``Detector.update`` on a prebuilt :class:`DetectorStep`
  (target: force <= 1 ms); ``detector_step_ms``: building that step from numpy arrays (validation).
* ``kl_update_ms``, ``recon_update_ms``: only when ``terdagger.policies`` can build a small untrained
  base policy; the score function then runs the policy's CVAE posterior (kl) or posterior + decoder
  (recon) on one observation each update. Otherwise they are left out and the reason goes to stderr.
  The small profile's numbers are a floor: the paper-size policy costs far more (see ``policy``).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from _timing import per_call_ms  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from terdagger.detect import DetectorStep, kl_to_standard_normal, make_detector
from terdagger.detect.detectors import ScoreFn


def make_steps(n: int, rng: np.random.Generator) -> list[DetectorStep]:
    pose = np.array([0.4, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0])
    out = []
    for _ in range(n):
        pred_pose = pose + np.r_[rng.normal(0, 1e-3, 3), 0, 0, 0, 0]  # (7,) a few mm off
        out.append(DetectorStep(rng.normal(0, 5, 6), rng.normal(0, 5, 6), pred_pose, pose))
    return out


def policy_score_fns() -> tuple[dict[str, ScoreFn], str]:
    """KL and reconstruction score functions on a small untrained base policy, and its description.

    Raises whatever ``terdagger.policies`` raises when it cannot build one (the caller reports it).
    """
    from terdagger.policies import BasePolicyConfig, build_policy

    cfg = BasePolicyConfig(
        chunk_size=100, image_hw=(96, 128), backbone="small_cnn", cnn_channels=(16, 32, 32), d_model=64,
        n_heads=4, dim_feedforward=128, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1,
        latent_dim=8, dropout=0.0,
    )
    policy = build_policy(cfg, device="cpu")
    rng = np.random.default_rng(0)
    obs = {
        "front": rng.integers(0, 256, (96, 128, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (96, 128, 3), dtype=np.uint8),
        "ee_pose": np.array([0.4, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0]),
        "ee_wrench": np.zeros(6),
    }
    chunk = policy.predict_chunk(obs)  # the chunk being executed: poses (n, 7), wrenches (n, 6)

    def kl(step: DetectorStep) -> float:
        mu, logvar = policy.posterior(obs, chunk.poses, chunk.wrenches)
        return kl_to_standard_normal(mu, logvar)

    def recon(step: DetectorStep) -> float:
        poses = policy.reconstruct(obs, chunk.poses, chunk.wrenches)  # (n, 7)
        return float(np.abs(poses[:, :3] - chunk.poses[:, :3]).mean())

    desc = (f"untrained base policy, small_cnn {cfg.cnn_channels}, d={cfg.d_model}, 1+1 layers, "
            f"chunk {cfg.chunk_size}, {cfg.image_hw[0]}x{cfg.image_hw[1]}, cpu")
    return {"kl": kl, "recon": recon}, desc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="updates per timing run (force, position)")
    parser.add_argument("--policy-steps", type=int, default=20, help="updates per timing run (kl, recon)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="torch intra-op threads for kl/recon (more oversubscribe a loaded 2-core box)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    steps = make_steps(args.steps, rng)
    out: dict[str, object] = {}
    arrays = (steps[0].pred_wrench, steps[0].wrench, steps[0].pred_pose, steps[0].pose)
    out["detector_step_ms"] = per_call_ms(lambda: DetectorStep(*arrays), args.steps, args.repeats)
    for name in ("force", "position"):
        det = make_detector(name, threshold=np.inf)
        it = iter(steps * (args.repeats + 1))
        out[f"{name}_update_ms"] = per_call_ms(lambda: det.update(next(it)), args.steps, args.repeats)
    try:
        import torch

        torch.set_num_threads(args.torch_threads)
        fns, desc = policy_score_fns()
    except Exception as exc:  # noqa: BLE001 - any failure means: no policy to measure, say why
        print(f"kl_update_ms / recon_update_ms omitted: cannot build a small base policy with "
              f"terdagger.policies ({type(exc).__name__}: {exc})", file=sys.stderr)
    else:
        for name, fn in fns.items():
            det = make_detector(name, threshold=np.inf, score_fn=fn)
            det.update(steps[0])  # warm-up (first torch call)
            out[f"{name}_update_ms"] = per_call_ms(lambda: det.update(steps[0]), args.policy_steps,
                                                   args.repeats)
        out["policy"] = desc
        out["torch_threads"] = args.torch_threads
    out["force_target_met"] = out["force_update_ms"] <= 1.0  # type: ignore[operator]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
