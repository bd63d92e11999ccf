"""LeRobotDataset feature specs shared by the converters (docs/CONTRACTS.md sections 2 and 3).

Only the contract's keys are built here; source-specific extras (QUARD's full command, VLN poses)
are declared by their converter under their own names with :func:`vector_feature`.
"""

from __future__ import annotations

from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES  # m/s, m/s, rad/s, index in the vocabulary

ACTION_KEY = "action"
RGB_KEY = "observation.images.rgb"
DEPTH_KEY = "observation.images.depth"
STATE_KEY = "observation.state"


def vector_feature(names: list[str], dtype: str = "float32") -> dict:
    """A 1-D numeric feature of ``len(names)`` values."""
    return {"dtype": dtype, "shape": (len(names),), "names": list(names)}


def action_feature() -> dict:
    """``action`` = [vx (m/s), vy (m/s), wz (rad/s), action id], float32 (4,), named ``ACTION_NAMES``."""
    return vector_feature(ACTION_NAMES)


MIN_VIDEO_WIDTH = 32  # LeRobot's default RGB codec (SVT-AV1) kills the process (SIGFPE) on narrower frames


def rgb_feature(height: int, width: int) -> dict:
    """The RGB camera as a video feature of uint8 (H, W, 3) frames."""
    if width < MIN_VIDEO_WIDTH:
        raise ValueError(f"frames {width}x{height} are narrower than the {MIN_VIDEO_WIDTH} px the AV1 video encoder "
                         "accepts; pass --image-size to resize them")
    return {"dtype": "video", "shape": (height, width, 3), "names": ["height", "width", "channels"]}


def depth_feature(height: int, width: int, intrinsics: dict[str, float] | None = None) -> dict:
    """The depth camera: (H, W, 1) float32 metres, LeRobot's depth video encoding.

    ``intrinsics`` holds ``fx, fy, cx, cy`` in pixels at the stored size (stored as ``camera.fx`` ...).
    """
    info: dict = {"is_depth_map": True}
    for key, value in (intrinsics or {}).items():
        info[f"camera.{key}"] = float(value)
    return {
        "dtype": "video",
        "shape": (height, width, 1),
        "names": ["height", "width", "channels"],
        "info": info,
    }


def pinhole_intrinsics(height: int, width: int, vfov_deg: float) -> dict[str, float]:
    """fx = fy = H / (2 tan(vfov/2)), principal point at the image centre (pixels)."""
    import math

    f = height / (2.0 * math.tan(math.radians(vfov_deg) / 2.0))
    return {"fx": f, "fy": f, "cx": width / 2.0, "cy": height / 2.0}
