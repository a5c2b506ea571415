"""Offscreen rendering of the front and wrist cameras.

``quality="fast"`` (default on CPU) draws the FR3's 2.1k-triangle collision meshes instead of its 232k-triangle
visual meshes, with shadows, reflections and multisampling off: 460-760 fps at 120x160 on llvmpipe (NOTES.md).
``quality="full"`` draws the visual meshes (the paper's look; slow on CPU).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

QUALITIES = ("fast", "full")


class CameraRenderer:
    """Renders named cameras of one model/data pair into uint8 ``(H, W, 3)`` arrays."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, quality: str = "fast") -> None:
        if quality not in QUALITIES:
            raise ValueError(f"unknown render quality {quality!r}; valid: {', '.join(QUALITIES)}")
        if quality == "fast":
            model.vis.quality.offsamples = 0
        if height > model.vis.global_.offheight or width > model.vis.global_.offwidth:
            raise ValueError(f"image {height}x{width} exceeds the model's offscreen buffer "
                             f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}")
        self.renderer = mujoco.Renderer(model, height, width)
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 0
        self.option.geomgroup[0] = 1
        self.option.geomgroup[1] = 1
        self.option.geomgroup[2 if quality == "full" else 3] = 1
        self.quality = quality
        self.height, self.width = height, width
        scene = self.renderer.scene
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = quality == "full"
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        self.renderer.update_scene(data, camera=camera, scene_option=self.option)
        scene = self.renderer.scene
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.quality == "full"
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()
