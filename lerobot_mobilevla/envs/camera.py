"""The egocentric RGB-D camera: one offscreen MuJoCo render per frame, RGB and depth read together.

`mujoco.Renderer` renders the scene once for RGB and once more for depth; reading both buffers after a
single `mjr_render` halves the cost, which is what makes 150+ env steps/s possible on a CPU. The GL
context is created lazily on the first frame and reused; only the small `MjrContext` is rebuilt when the
world loads a new scene (a new `MjModel`). Shadows and reflections are off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_mobilevla.pointcloud import camera_to_robot


@dataclass(frozen=True)
class CameraSpec:
    """Image size (pixels), vertical field of view (degrees) and the depth range kept (metres)."""

    width: int = 128
    height: int = 128
    fovy_deg: float = 90.0
    max_depth_m: float = 10.0  # LeRobot's depth quantiser default (DEFAULT_DEPTH_MAX)

    def __post_init__(self) -> None:
        if not (8 <= self.width <= 2048 and 8 <= self.height <= 2048):
            raise ValueError(f"camera size {self.width}x{self.height} must be within 8..2048 pixels")
        if not 10.0 <= self.fovy_deg <= 170.0:
            raise ValueError(f"camera fovy_deg={self.fovy_deg} must be within 10..170 degrees")

    def intrinsics(self) -> dict[str, float]:
        """Pinhole intrinsics in pixels: fx, fy, cx, cy, width, height (square pixels, as MuJoCo renders)."""
        fy = self.height / (2.0 * math.tan(math.radians(self.fovy_deg) / 2.0))
        return {
            "fx": fy,
            "fy": fy,
            "cx": (self.width - 1) / 2.0,
            "cy": (self.height - 1) / 2.0,
            "width": float(self.width),
            "height": float(self.height),
        }


class RGBDRenderer:
    """Renders a named MuJoCo camera to `(rgb uint8 (H, W, 3), depth float32 (H, W) metres)`."""

    def __init__(self, spec: CameraSpec):
        self.spec = spec
        self._gl: mujoco.GLContext | None = None
        self._mjr: mujoco.MjrContext | None = None
        self._model: mujoco.MjModel | None = None
        self._scene: mujoco.MjvScene | None = None
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, spec.width, spec.height)
        self._rgb = np.empty((spec.height, spec.width, 3), dtype=np.uint8)
        self._depth_raw = np.empty((spec.height, spec.width), dtype=np.float32)

    def _bind(self, model: mujoco.MjModel) -> None:
        if self._gl is None:
            self._gl = mujoco.GLContext(self.spec.width, self.spec.height)
        self._gl.make_current()
        if self._mjr is not None:
            self._mjr.free()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.spec.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.spec.height)
        self._mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
        self._mjr.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self._model = model

    def render(self, model: mujoco.MjModel, data: mujoco.MjData, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """One render of `camera`; returns fresh arrays (rgb (H, W, 3) uint8, depth (H, W) float32 m)."""
        if model is not self._model:
            self._bind(model)
        assert self._gl is not None and self._mjr is not None and self._scene is not None
        self._gl.make_current()
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"camera {camera!r} is not in the model")
        self._camera.fixedcamid = cam_id
        mujoco.mjv_updateScene(model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._mjr)
        mujoco.mjr_readPixels(self._rgb, self._depth_raw, self._rect, self._mjr)
        rgb = np.ascontiguousarray(self._rgb[::-1])
        depth = self._linear_depth(model, self._depth_raw[::-1])
        return rgb, depth

    def _linear_depth(self, model: mujoco.MjModel, raw: np.ndarray) -> np.ndarray:
        """Reverse-Z depth buffer -> planar depth in metres, clipped to `max_depth_m` (as mujoco.Renderer)."""
        extent = model.stat.extent
        znear = np.float32(model.vis.map.znear * extent)
        zfar = np.float32(model.vis.map.zfar * extent)
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        depth = (d_coef / (raw.astype(np.float64) + c_coef)).astype(np.float32)
        np.clip(depth, 0.0, self.spec.max_depth_m, out=depth)
        return depth

    def close(self) -> None:
        """Free the GL resources (safe to call twice)."""
        if self._mjr is not None and self._gl is not None:
            self._gl.make_current()
            self._mjr.free()
        self._mjr = None
        if self._gl is not None:
            self._gl.free()
        self._gl = None
        self._model = None


def depth_to_points(
    depth: np.ndarray,
    intrinsics: dict[str, float],
    camera_in_robot: tuple[float, float, float],
    num_points: int,
    max_depth_m: float,
) -> np.ndarray:
    """Back-project a depth image into a fixed-size point cloud in the robot frame.

    depth: (H, W) float32 metres, planar (along the optical axis). The camera looks along the robot's +x
    with image right = robot -y and image down = robot -z. `camera_in_robot` is the optical centre in the
    robot frame (x forward, y left, z up from the ground). Pixels at or beyond `max_depth_m` (sky) are
    dropped; `num_points` are taken evenly over the valid pixels in raster order (deterministic), zeros
    when none is valid. Returns (num_points, 3) float32 metres.
    """
    h, w = depth.shape
    flat = depth.reshape(-1)
    valid = np.flatnonzero(flat < max_depth_m - 1e-3)
    points = np.zeros((num_points, 3), dtype=np.float32)
    if valid.size == 0:
        return points
    pick = valid[np.linspace(0, valid.size - 1, num_points).astype(np.int64)]
    v, u = np.divmod(pick, w)
    z = flat[pick]
    x_cam = (u - intrinsics["cx"]) / intrinsics["fx"] * z
    y_cam = (v - intrinsics["cy"]) / intrinsics["fy"] * z
    return camera_to_robot(np.stack([x_cam, y_cam, z], axis=1), camera_in_robot)
