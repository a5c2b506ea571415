"""Synthetic insertion-like episodes for tests and benchmarks (no simulator needed).

The socket's ``y`` is drawn in [-5, 5] cm; the tool descends from 30 cm above it along a straight
line, a contact force ``Fz`` grows once the tip is below the socket top, and both cameras show the
socket (and, in ``front``, the tool) as bright squares, so images, poses and wrenches carry the
information the policies must learn. Episodes use every required key of ``terdagger.data``.
"""

from __future__ import annotations

from pathlib import Path
from typing import cast

import numpy as np

Q_DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # tool pointing down (180 deg about x)
SOCKET_Z = 0.10  # [m] socket top
CONTACT_K = 2000.0  # [N/m] synthetic contact stiffness


def _square(img: np.ndarray, cy: float, cx: float, half: int, color: tuple[int, int, int]) -> None:
    h, w = img.shape[:2]
    y, x = int(round(cy * (h - 1))), int(round(cx * (w - 1)))
    img[max(0, y - half) : y + half + 1, max(0, x - half) : x + half + 1] = color


def synthetic_episode(
    rng: np.random.Generator, n_steps: int, image_hw: tuple[int, int], residual: bool = False
) -> dict[str, np.ndarray]:
    """One episode ``key -> (T, ...)``; with ``residual`` also ``base_action`` (T, 7) and ``residual`` (T, 6)."""
    h, w = image_hw
    t = np.linspace(0.0, 1.0, n_steps)
    socket_y = rng.uniform(-0.05, 0.05)
    start = np.array([0.5, 0.0, SOCKET_Z + 0.30])
    goal = np.array([0.5, socket_y, SOCKET_Z - 0.01])  # 1 cm inserted
    path = start + (goal - start) * t[:, None]  # (T, 3)
    pos = path + rng.normal(0.0, 2e-4, size=path.shape)  # measured, a little noisy
    quat = np.tile(Q_DOWN, (n_steps, 1))
    ee_pose = np.concatenate([pos, quat], axis=1)
    action = np.concatenate([np.vstack([path[1:], path[-1:]]), quat], axis=1)  # target = next point
    depth = np.clip(SOCKET_Z - pos[:, 2], 0.0, None)
    wrench = np.zeros((n_steps, 6))
    wrench[:, 2] = CONTACT_K * depth + rng.normal(0.0, 0.2, n_steps)
    wrench[:, 3:] = rng.normal(0.0, 0.002, (n_steps, 3))  # below the statistics' std floor
    front = np.full((n_steps, h, w, 3), 40, np.uint8)
    wrist = np.full((n_steps, h, w, 3), 60, np.uint8)
    half = max(1, min(h, w) // 20)
    for i in range(n_steps):
        _square(front[i], 0.8, 0.5 + socket_y * 8.0, half, (250, 250, 250))  # socket
        _square(front[i], 0.8 - (pos[i, 2] - SOCKET_Z) * 2.0, 0.5 + pos[i, 1] * 8.0, half, (250, 40, 40))
        _square(wrist[i], 0.5, 0.5 + (socket_y - pos[i, 1]) * 4.0, 2 * half, (250, 250, 250))
    steps = {
        "front": front,
        "wrist": wrist,
        "ee_pose": ee_pose,
        "ee_wrench": wrench.astype(np.float32),
        "joint_pos": np.zeros((n_steps, 7), np.float32),
        "joint_vel": np.zeros((n_steps, 7), np.float32),
        "joint_torque": np.zeros((n_steps, 7), np.float32),
        "action": action,
        "intervention": np.zeros(n_steps, bool),
        "phase": np.zeros(n_steps, np.int8),
        "source": np.zeros(n_steps, np.int8),
    }
    if residual:
        base = action.copy()
        base[:, 1] = 0.0  # a base policy that ignores the socket's y ...
        res = np.zeros((n_steps, 6))
        res[:, 1] = np.clip(action[:, 1] - base[:, 1], -0.005, 0.005)  # ... corrected by the residual
        steps["base_action"] = base
        steps["residual"] = res
    return steps


def write_synthetic_store(
    path: str | Path,
    n_episodes: int,
    n_steps: int,
    image_hw: tuple[int, int],
    seed: int = 0,
    residual: bool = False,
    image_codec: str | None = None,
) -> Path:
    """Write ``n_episodes`` synthetic episodes into a new ``EpisodeStore`` at ``path`` (its frames stored with
    ``image_codec``, as :meth:`EpisodeStore.create` takes it; None: lossless)."""
    from terdagger.data import EpisodeStore, float_key, pose_key

    extra = (
        {"base_action": pose_key("base action A_hat_{t+1}"), "residual": float_key(6, "float64", "dA")}
        if residual
        else None
    )
    rng = np.random.default_rng(seed)
    with EpisodeStore.create(
        path,
        meta={"task": "synthetic", "fps": 50},
        image_hw=cast(tuple[int, int], tuple(image_hw)),
        extra_keys=extra,
        image_codec=image_codec,
    ) as store:
        for e in range(n_episodes):
            store.add_episode(synthetic_episode(rng, n_steps, image_hw, residual), episode_meta={"seed": seed, "i": e})
    return Path(path)
