"""Offscreen rendering of the front and wrist cameras.

``quality="fast"`` (default on CPU) draws the FR3's 2.1k-triangle collision meshes instead of its 232k-triangle
visual meshes, with shadows, reflections and multisampling off: 460-760 fps at 120x160 on llvmpipe (NOTES.md).
``quality="full"`` draws the visual meshes (the paper's look; slow on CPU).

All cameras of one step are drawn side by side into one offscreen buffer and read back with a single
``mjr_readPixels``: on a software rasteriser the read-back is where the frame is actually finished, so one
read instead of one per camera saves a synchronisation per step.
"""

from __future__ import annotations

import importlib.util
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# llvmpipe rasterises in the calling thread: its worker threads cost more than they give on 120x160 frames (a
# scripted usb episode with both cameras: real-time factor 10.6 against 8.8 with its default threads, idle 2-core
# machine; the pixels are the same, tests/test_env.py). A user's LP_NUM_THREADS wins.
os.environ.setdefault("LP_NUM_THREADS", "0")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

QUALITIES = ("fast", "full")


def load_triton_before_gl() -> None:
    """Import Triton (when installed) before the first GL context. Triton >= 3.7 exports the symbols of the
    LLVM it links; imported after Mesa's llvmpipe has loaded the system libLLVM (which the first EGL / OSMesa
    context does), its initialisers bind to that LLVM and the process segfaults. torchvision imports it
    through ``torch._dynamo``, so without this, making an environment and then loading a policy crashed.
    Loaded first, both LLVMs coexist (tests/test_env.py checks the order env -> torchvision)."""
    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


class CameraRenderer:
    """Renders named cameras of one model/data pair into uint8 ``(H, W, 3)`` arrays."""

    def __init__(
        self,
        model: mujoco.MjModel,
        height: int,
        width: int,
        quality: str = "fast",
        cameras: tuple[str, ...] = ("front", "wrist"),
    ) -> None:
        if quality not in QUALITIES:
            raise ValueError(f"unknown render quality {quality!r}; valid: {', '.join(QUALITIES)}")
        cameras = tuple(cameras) or ("front",)
        if quality == "fast":
            model.vis.quality.offsamples = 0
        total_w = width * len(cameras)
        if height > model.vis.global_.offheight or total_w > model.vis.global_.offwidth:
            raise ValueError(
                f"{len(cameras)} images of {height}x{width} exceed the model's offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}"
            )
        self.model = model
        self.height, self.width, self.quality = height, width, quality
        self.cameras = cameras
        load_triton_before_gl()
        self._gl = mujoco.GLContext(total_w, height)
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = quality == "full"
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 0
        self.option.geomgroup[0] = 1
        self.option.geomgroup[1] = 1
        self.option.geomgroup[2 if quality == "full" else 3] = 1
        self._pert = mujoco.MjvPerturb()
        self._cams = {}
        for name in cameras:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = model.camera(name).id
            self._cams[name] = cam
        self._rects = {name: mujoco.MjrRect(i * width, 0, width, height) for i, name in enumerate(cameras)}
        self._full = mujoco.MjrRect(0, 0, total_w, height)
        self._buf = np.empty((height, total_w, 3), dtype=np.uint8)

    def render_all(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """One image per camera (new arrays)."""
        self._gl.make_current()
        for name, cam in self._cams.items():
            mujoco.mjv_updateScene(
                self.model, data, self.option, self._pert, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
            )
            mujoco.mjr_render(self._rects[name], self._scene, self._con)
        mujoco.mjr_readPixels(self._buf, None, self._full, self._con)
        img = self._buf[::-1]  # OpenGL rows start at the bottom
        W = self.width
        return {name: np.ascontiguousarray(img[:, i * W : (i + 1) * W]) for i, name in enumerate(self.cameras)}

    def __del__(self) -> None:  # a garbage-collected renderer frees its GL objects in its own context
        try:
            self.close()
        except Exception:  # interpreter shutdown: the GL library may be gone already
            pass

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        if camera not in self._cams:
            raise ValueError(f"camera {camera!r} is not rendered here; cameras: {', '.join(self.cameras)}")
        return self.render_all(data)[camera]

    def close(self) -> None:
        # mjr_freeContext deletes GL objects by id in the *current* context: make it ours first, or freeing
        # one renderer after another was created deletes the other's framebuffer (its images go dark)
        if self._con is not None:
            self._gl.make_current()
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None
