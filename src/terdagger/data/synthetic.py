"""Deterministic synthetic episodes for tests and benchmarks (no simulator needed).

Frames imitate noise-free renders: a colour gradient with a block that moves a little each step, so
their compression is representative of simulator images, not of camera noise (see ``image_noise``).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .schema import StepKey, resolve_specs


def synthetic_episode(
    T: int,
    image_hw: tuple[int, int],
    seed: int,
    extra_keys: Mapping[str, StepKey | tuple[int, ...] | int] | None = None,
    image_noise: int = 0,
) -> dict[str, np.ndarray]:
    """One valid episode of ``T`` steps, the same for the same arguments.

    Args:
        T: steps.
        image_hw: ``(H, W)`` of both cameras [px].
        seed: selects the signals and the block's start.
        extra_keys: extra keys to fill as a store created with these ``extra_keys`` expects
            (pose keys get the measured pose, float keys normal noise).
        image_noise: add uniform integer noise in ``[-image_noise, image_noise]`` to the frames.

    Returns:
        key -> array ``(T, ...)``: frames uint8, ``ee_pose``/``action`` (T, 7) with unit quaternions,
        the second half flagged as an intervention with ``source`` 1, ``phase`` 0/1/2 by thirds.
    """
    rng = np.random.default_rng(seed)
    h, w = image_hw
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 // w, yy * 255 // h, np.full_like(xx, 40 + seed % 50)], -1).astype(np.uint8)
    front = np.repeat(base[None], T, axis=0)  # (T, H, W, 3)
    for t in range(T):
        cx = int((t * 0.5 + seed) % w)
        front[t, h // 3 : h // 2, max(cx - 3, 0) : cx + 3] = (200, 30, 30)
    wrist = front[:, ::-1].copy()
    if image_noise:
        for img in (front, wrist):
            noise = rng.integers(-image_noise, image_noise + 1, img.shape)
            img[...] = np.clip(img.astype(np.int16) + noise, 0, 255)
    pos = 0.4 + np.cumsum(rng.normal(0, 1e-4, (T, 3)), axis=0)  # [m]
    quat = rng.normal(size=(T, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    pose = np.concatenate([pos, quat], axis=1)  # (T, 7)
    steps = np.arange(T)
    ep = {
        "front": front,
        "wrist": wrist,
        "ee_pose": pose,
        "ee_wrench": rng.normal(0, 5, (T, 6)),  # [N, Nm]
        "joint_pos": rng.normal(size=(T, 7)),
        "joint_vel": rng.normal(size=(T, 7)),
        "joint_torque": rng.normal(size=(T, 7)),
        "action": pose + np.r_[1e-3, 0, 0, 0, 0, 0, 0],
        "intervention": steps >= T // 2,
        "phase": (steps * 3 // T).astype(np.int8),
        "source": (steps >= T // 2).astype(np.int8),
    }
    specs = resolve_specs(image_hw, extra_keys)
    for name, spec in specs.items():
        if name in ep:
            continue
        ep[name] = pose.copy() if spec.kind == "pose" else rng.normal(size=(T, *spec.shape))
    return ep
