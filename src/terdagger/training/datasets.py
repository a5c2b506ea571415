"""Torch datasets over episode stores, for the chunk policies and the residual policy.

A *source* is anything with the read interface of :class:`terdagger.data.EpisodeStore`
(:class:`EpisodeSource`): ``len``, ``keys``, ``episode_slice(i)`` and ``array(key)`` indexable by step.
Several sources (``--data a.zarr b.zarr``) are used as one list of episodes ``(source, episode)``.

Items are addressed by ``(episode, start)`` pairs produced by the plans below, so that what an
epoch samples depends only on ``(seed, epoch)`` (resuming reproduces it) and works with workers.

Chunk sample at start step ``s`` of an episode of ``T`` steps (``n`` = chunk size)::

    images       (K, H, W, 3) uint8   cameras at s
    ee_pose      (7,)                 x_s;    ee_wrench (6,) F_s
    action       (n, 7)               A_s .. A_{s+n-1}     (action[t] is the target sent at step t)
    wrench_chunk (n, 6)               F_{s+1} .. F_{s+n}   (the wrench measured after each action)
    *_pad        (n,) bool            True past the episode end (values repeat the last step)

Residual sample at step ``s`` (stores from ``terdagger.editing.residual_samples``)::

    images (K, H, W, 3) uint8, ee_pose (7,) x_s, base_action (7,) A_hat_{s+1}, residual (6,) dA_{s+1}
    aux_offset (2,)  p^h_end,xy - A_hat_{s+1},xy [m]   (only with aux_offset=True; p^h_end = the pose of the
                     episode's last human-region sample, the plug in the socket)
    region (,) int64 the sample's region code (only with region=True; terdagger.editing.REGIONS index)
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cached_property
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

CHUNK_KEYS = ("ee_pose", "ee_wrench", "action")
RESIDUAL_KEYS = ("ee_pose", "base_action", "residual")
SAMPLINGS = ("episode", "step", "region")
REGION_KEY = "phase"  # residual stores: the sample's region code (terdagger.editing.REGIONS index)
HUMAN_REGION = 2  # terdagger.editing.REGIONS.index("human")


class EpisodeSource(Protocol):
    """The part of ``EpisodeStore`` the datasets read."""

    @property
    def keys(self) -> tuple[str, ...]: ...

    def __len__(self) -> int: ...

    def episode_slice(self, i: int) -> slice: ...

    def array(self, key: str) -> Any: ...


class DatasetError(ValueError):
    """A store that lacks what a policy type needs (the message names the store and the keys)."""


def _require_keys(sources: Sequence[EpisodeSource], keys: Sequence[str], what: str) -> None:
    for j, src in enumerate(sources):
        missing = [k for k in keys if k not in tuple(src.keys)]
        if missing:
            raise DatasetError(
                f"data source {j} ({getattr(src, 'path', src)!r}) lacks keys {missing} needed "
                f"for {what}; it has {list(src.keys)}"
            )
        if len(src) == 0:
            raise DatasetError(f"data source {j} ({getattr(src, 'path', src)!r}) holds no episodes")


def all_episodes(sources: Sequence[EpisodeSource]) -> list[tuple[int, int]]:
    return [(j, i) for j, src in enumerate(sources) for i in range(len(src))]


def split_episodes(
    episodes: Sequence[tuple[int, int]], val_frac: float, seed: int
) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Seeded split by episode; with ``val_frac > 0`` and >= 2 episodes at least one goes to validation."""
    if not 0.0 <= val_frac < 1.0:
        raise ValueError(f"val_frac must be in [0, 1), got {val_frac}")
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = int(round(val_frac * len(episodes)))
    if val_frac > 0 and len(episodes) >= 2:
        n_val = min(max(n_val, 1), len(episodes) - 1)
    val = sorted(episodes[i] for i in order[:n_val])
    train = sorted(episodes[i] for i in order[n_val:])
    return train, val


def _resize_uint8(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """``(H, W, 3)`` uint8 -> ``(h, w, 3)`` uint8 (bilinear, antialiased)."""
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()  # (1, 3, H, W)
    y = F.interpolate(x, size=hw, mode="bilinear", align_corners=False, antialias=True)
    return y[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


class _EpisodeDataset(Dataset):
    """Shared part: low-dimensional arrays of the chosen episodes in memory, images read lazily."""

    lowdim_keys: tuple[str, ...] = ()

    def __init__(
        self,
        sources: Sequence[EpisodeSource],
        episodes: Sequence[tuple[int, int]],
        cameras: Sequence[str],
        image_hw: tuple[int, int],
    ) -> None:
        _require_keys(sources, (*cameras, *self.lowdim_keys), type(self).__name__)
        if not episodes:
            raise DatasetError("no episodes to build a dataset from")
        self.sources = list(sources)
        self.episodes = list(episodes)
        self.cameras = tuple(cameras)
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self._images = [{cam: src.array(cam) for cam in self.cameras} for src in self.sources]
        flat = [{k: np.asarray(src.array(k)[:], dtype=np.float64) for k in self.lowdim_keys} for src in self.sources]
        self.offsets: list[int] = []
        self.lowdim: list[dict[str, np.ndarray]] = []  # per episode: key -> (T, dim)
        for j, i in self.episodes:
            sl = self.sources[j].episode_slice(i)
            self.offsets.append(sl.start)
            self.lowdim.append({k: flat[j][k][sl] for k in self.lowdim_keys})
        self.lengths = np.array([len(d[self.lowdim_keys[0]]) for d in self.lowdim], dtype=np.int64)

    def __len__(self) -> int:
        """Number of episodes (an epoch's plan decides how many items are drawn)."""
        return len(self.episodes)

    def stat_arrays(self) -> dict[str, np.ndarray]:
        """All steps of the dataset's episodes, key -> ``(N, dim)``, for ``fit_stats``."""
        return {k: np.concatenate([d[k] for d in self.lowdim]) for k in self.lowdim_keys}

    def _read_images(self, k: int, s: int) -> torch.Tensor:
        j, _ = self.episodes[k]
        g = self.offsets[k] + s
        imgs = []
        for cam in self.cameras:
            img = np.asarray(self._images[j][cam][g])  # (H, W, 3) uint8
            if img.shape[:2] != self.image_hw:
                img = _resize_uint8(img, self.image_hw)
            imgs.append(img)
        return torch.from_numpy(np.stack(imgs))  # (K, H, W, 3); numpy: no torch thread pool for a copy

    def _read_image_batch(self, items: Sequence[tuple[int, int]]) -> list[torch.Tensor]:
        """:meth:`_read_images` of many items: one indexed read per source and camera, so each stored chunk
        is decoded once for the batch, not once per item."""
        rows: dict[int, list[int]] = {}  # source -> global rows, in item order
        where: list[tuple[int, int]] = []  # item -> (source, position in rows[source])
        for k, s in items:
            j = self.episodes[k][0]
            where.append((j, len(rows.setdefault(j, []))))
            rows[j].append(self.offsets[k] + s)
        frames = {
            (j, cam): np.asarray(self._images[j][cam][np.asarray(r, dtype=np.int64)])  # (n, H, W, 3) uint8
            for j, r in rows.items()
            for cam in self.cameras
        }
        out = []
        for j, i in where:
            imgs = [frames[j, cam][i] for cam in self.cameras]
            imgs = [img if img.shape[:2] == self.image_hw else _resize_uint8(img, self.image_hw) for img in imgs]
            out.append(torch.from_numpy(np.stack(imgs)))  # (K, H, W, 3)
        return out

    def __getitems__(self, items: Sequence[tuple[int, int]]) -> list[dict[str, torch.Tensor]]:
        """A batch of samples (``DataLoader`` calls this with a batch's items): images read batched."""
        return [self._sample(item, images) for item, images in zip(items, self._read_image_batch(items))]

    def __getitem__(self, item: tuple[int, int]) -> dict[str, torch.Tensor]:
        return self._sample(item, self._read_images(*item))

    def _sample(self, item: tuple[int, int], images: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def plan(self, sampling: str, rng: np.random.Generator) -> list[tuple[int, int]]:
        """Items of one epoch: ``episode`` = one random start per episode (ACT's epoch), ``step`` =
        every step of every episode once, ``region`` = as many items as ``step``, drawn with replacement
        in equal shares from each region present (residual stores only); shuffled."""
        if sampling == "episode":
            items = [(k, int(rng.integers(0, t))) for k, t in enumerate(self.lengths)]
        elif sampling == "step":
            items = [(k, s) for k, t in enumerate(self.lengths) for s in range(int(t))]
        elif sampling == "region":
            return self._region_plan(rng)
        else:
            raise ValueError(f"sampling must be one of {SAMPLINGS}, got {sampling!r}")
        return [items[i] for i in rng.permutation(len(items))]

    def _region_plan(self, rng: np.random.Generator) -> list[tuple[int, int]]:
        raise DatasetError(
            f"sampling 'region' needs region labels: {type(self).__name__} has none "
            f"(residual stores carry them in {REGION_KEY!r})"
        )

    def fixed_plan(self, per_episode: int) -> list[tuple[int, int]]:
        """Deterministic items (for validation): ``per_episode`` evenly spaced starts per episode."""
        out = []
        for k, t in enumerate(self.lengths):
            starts = np.unique(np.linspace(0, t - 1, num=min(per_episode, int(t))).round().astype(int))
            out += [(k, int(s)) for s in starts]
        return out


class ChunkDataset(_EpisodeDataset):
    """Samples for act / filic / base (see the module docstring for the layout)."""

    lowdim_keys = CHUNK_KEYS

    def __init__(
        self,
        sources: Sequence[EpisodeSource],
        episodes: Sequence[tuple[int, int]],
        cameras: Sequence[str],
        image_hw: tuple[int, int],
        chunk_size: int,
    ) -> None:
        super().__init__(sources, episodes, cameras, image_hw)
        self.chunk_size = int(chunk_size)

    def _window(self, x: np.ndarray, start: int) -> tuple[np.ndarray, np.ndarray]:
        """``x[start:start+n]`` padded with its last row, and the padding mask ``(n,)``."""
        n, t = self.chunk_size, len(x)
        idx = np.arange(start, start + n)
        pad = idx >= t
        return x[np.minimum(idx, t - 1)], pad

    def _sample(self, item: tuple[int, int], images: torch.Tensor) -> dict[str, torch.Tensor]:
        k, s = item
        d = self.lowdim[k]
        action, action_pad = self._window(d["action"], s)  # (n, 7), (n,)
        wrench, wrench_pad = self._window(d["ee_wrench"], s + 1)  # (n, 6), (n,)
        return {
            "images": images,
            "ee_pose": torch.tensor(d["ee_pose"][s], dtype=torch.float32),
            "ee_wrench": torch.tensor(d["ee_wrench"][s], dtype=torch.float32),
            "action": torch.tensor(action, dtype=torch.float32),
            "action_pad": torch.from_numpy(action_pad),
            "wrench_chunk": torch.tensor(wrench, dtype=torch.float32),
            "wrench_pad": torch.from_numpy(wrench_pad),
        }


class ResidualDataset(_EpisodeDataset):
    """Samples for the residual policy from stores with ``front, wrist, ee_pose, base_action, residual``."""

    lowdim_keys = RESIDUAL_KEYS

    def __init__(
        self,
        sources: Sequence[EpisodeSource],
        episodes: Sequence[tuple[int, int]],
        cameras: Sequence[str],
        image_hw: tuple[int, int],
        aux_offset: bool = False,
        region: bool = False,
    ) -> None:
        super().__init__(sources, episodes, cameras, image_hw)
        self._codes: list[np.ndarray] | None = None  # per episode: (T,) region codes, read on first use
        self.codes = self._episode_codes("per-sample region codes") if region else None  # (region only)
        self.end_xy: list[np.ndarray] | None = None  # per episode: p^h_end,xy (aux_offset only)
        if aux_offset:
            self.end_xy = []
            for k, codes in enumerate(self._episode_codes("the auxiliary offset target")):
                human = np.flatnonzero(codes == HUMAN_REGION)
                if human.size == 0:
                    j, i = self.episodes[k]
                    raise DatasetError(
                        f"episode {i} of data source {j} has no human-region samples: the auxiliary "
                        "offset target needs the demonstration's end pose"
                    )
                self.end_xy.append(self.lowdim[k]["ee_pose"][human[-1], :2].copy())

    def _episode_codes(self, what: str) -> list[np.ndarray]:
        """Region codes ``(T,)`` of every episode, read once; ``what`` names the need in the error for stores
        without them."""
        if self._codes is None:
            _require_keys(self.sources, (REGION_KEY,), what)
            self._codes = [
                np.asarray(self.sources[j].array(REGION_KEY)[self.sources[j].episode_slice(i)]).reshape(-1)
                for j, i in self.episodes
            ]
        return self._codes

    @cached_property
    def _region_items(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every step's ``(episode, step, region code)`` (only ``region`` sampling needs them)."""
        codes = self._episode_codes("sampling 'region'")  # per episode: (T,) region code
        return (
            np.concatenate([np.full(len(c), k) for k, c in enumerate(codes)]),
            np.concatenate([np.arange(len(c)) for c in codes]),
            np.concatenate(codes),
        )

    def _region_plan(self, rng: np.random.Generator) -> list[tuple[int, int]]:
        """Region-balanced epoch: the regions differ in size by ~10x (the cpu reproduction's stores: 53-56 %
        human demonstration, 5-6 % transition samples), so with ``step`` sampling the small ones weigh little."""
        k_all, s_all, c_all = self._region_items
        regions = np.unique(c_all)
        total = len(c_all)
        share = [total // len(regions) + (1 if r < total % len(regions) else 0) for r in range(len(regions))]
        picks = np.concatenate(
            [rng.choice(np.flatnonzero(c_all == code), size=n, replace=True) for code, n in zip(regions, share)]
        )
        picks = picks[rng.permutation(len(picks))]
        return [(int(k_all[i]), int(s_all[i])) for i in picks]

    def stat_arrays(self) -> dict[str, np.ndarray]:
        arrays = super().stat_arrays()
        arrays["action"] = arrays.pop("base_action")  # the residual model normalises A_hat as an action
        return arrays

    def _sample(self, item: tuple[int, int], images: torch.Tensor) -> dict[str, torch.Tensor]:
        k, s = item
        d = self.lowdim[k]
        return {
            "images": images,
            "ee_pose": torch.tensor(d["ee_pose"][s], dtype=torch.float32),
            "base_action": torch.tensor(d["base_action"][s], dtype=torch.float32),
            "residual": torch.tensor(d["residual"][s], dtype=torch.float32),
            **(
                {}
                if self.end_xy is None
                else {"aux_offset": torch.tensor(self.end_xy[k] - d["base_action"][s, :2], dtype=torch.float32)}
            ),
            **({} if self.codes is None else {"region": torch.tensor(int(self.codes[k][s]), dtype=torch.int64)}),
        }
