"""Episode storage: one flat zarr array per key plus committed ``episode_ends``, appended episode by episode.

>>> store = EpisodeStore.create("demos.zarr", meta={"task": "usb", "fps": 50}, image_hw=(120, 160))
>>> i = store.add_episode(steps, episode_meta={"seed": 3, "success": True})   # steps: key -> (T, ...)
>>> store.get_episode(i)["ee_wrench"].shape                                    # (T, 6)

See :mod:`terdagger.data.schema` for the keys and :mod:`terdagger.data.store` for the layout on disk
and how an interrupted append leaves the store intact.
"""

from .schema import (
    REQUIRED_META,
    SCHEMA_VERSION,
    STEP_KEYS,
    InvalidEpisodeError,
    Source,
    StepKey,
    StoreError,
    float_key,
    pose_key,
    resolve_specs,
    validate_episode,
)
from .store import EpisodeStore, StepArray

__all__ = [
    "EpisodeStore",
    "StepArray",
    "STEP_KEYS",
    "SCHEMA_VERSION",
    "REQUIRED_META",
    "StoreError",
    "InvalidEpisodeError",
    "Source",
    "StepKey",
    "float_key",
    "pose_key",
    "resolve_specs",
    "validate_episode",
]
