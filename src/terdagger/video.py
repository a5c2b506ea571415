"""Writing camera frames to an mp4 (imageio + its bundled ffmpeg), atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def write_video(path: str | Path, frames: list[np.ndarray], fps: int = 50) -> Path:
    """Write ``frames`` (uint8 HxWx3, same size) to ``path``; the file appears only when complete."""
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not frames:
        raise ValueError("no frames to write")
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    iio.imwrite(tmp, np.stack(frames), fps=fps, codec="libx264", macro_block_size=8)
    os.replace(tmp, path)
    return path


def side_by_side(obs: dict, cameras=("front", "wrist")) -> np.ndarray:
    return np.concatenate([obs[c] for c in cameras], axis=1)
