"""Size on disk and speed of the episode store for synthetic 250-step episodes at 120x160.

Usage: ``PYTHONPATH=src python benchmarks/bench_store.py [--episodes 4] [--steps 250]``.
Prints one JSON object as its last line: bytes per episode for noise-free ("rendered") frames and
for frames with +/-3 grey levels of noise (a rough stand-in for camera noise), the median time of
``add_episode``, ``get_episode`` and of reading one random step of one camera.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from terdagger.data import EpisodeStore
from terdagger.data.synthetic import synthetic_episode

META = {"task": "bench", "fps": 50}


def measure(root: Path, n_episodes: int, T: int, hw: tuple[int, int], noise: int) -> dict[str, float]:
    path = root / f"noise{noise}.zarr"
    add, get = [], []
    with EpisodeStore.create(path, meta=META, image_hw=hw) as store:
        for i in range(n_episodes):
            ep = synthetic_episode(T, hw, seed=i, image_noise=noise)
            t0 = time.perf_counter()
            store.add_episode(ep)
            add.append(time.perf_counter() - t0)
        for i in range(n_episodes):
            t0 = time.perf_counter()
            store.get_episode(i)
            get.append(time.perf_counter() - t0)
        front = store.array("front")
        rng = np.random.default_rng(0)
        reads = []
        for j in rng.integers(0, len(front), 50):
            t0 = time.perf_counter()
            front[int(j)]
            reads.append(time.perf_counter() - t0)
        by_key = store.nbytes_by_key()
        images = by_key["front"] + by_key["wrist"]
        return {
            "bytes_per_episode": store.bytes_per_episode(),
            "image_bytes_per_episode": images / n_episodes,
            "lowdim_bytes_per_episode": (sum(by_key.values()) - images) / n_episodes,
            "image_compression_ratio": 2 * n_episodes * T * hw[0] * hw[1] * 3 / images,
            "add_episode_ms": 1e3 * float(np.median(add)),
            "get_episode_ms": 1e3 * float(np.median(get)),
            "read_one_frame_ms": 1e3 * float(np.median(reads)),
        }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--width", type=int, default=160)
    args = parser.parse_args()
    hw = (args.height, args.width)
    with tempfile.TemporaryDirectory() as tmp:
        out = {
            "steps": args.steps,
            "image_hw": list(hw),
            "rendered": measure(Path(tmp), args.episodes, args.steps, hw, noise=0),
            "noise3": measure(Path(tmp), args.episodes, args.steps, hw, noise=3),
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
