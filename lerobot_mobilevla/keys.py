"""The feature and batch keys of mobilevla_r1 in one place: LeRobot's (`lerobot.utils.constants`, re-exported)
and the ones LeRobot has no constant for (our cameras and point cloud).

Shapes (docs/CONTRACTS.md section 3): `OBS_RGB` (3, H, W) in [0, 1]; `OBS_DEPTH` (1, H, W) depth map
(LeRobot's convention, `is_depth_map`); `OBS_POINTS` (N, 3) metres, robot frame; `OBS_STATE` (5,);
`ACTION` (4,) [vx m/s, vy m/s, wz rad/s, action_id].
"""

from __future__ import annotations

from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE, OBS_STR

OBS_RGB = f"{OBS_IMAGES}.rgb"  # the RGB camera (our sim, datasets, the Go2 front camera renamed to it)
OBS_DEPTH = f"{OBS_IMAGES}.depth"  # the depth camera, a LeRobot depth-map image
OBS_POINTS = f"{OBS_STR}.points"  # the point cloud (ours; made from depth by the preprocessor when absent)
ENV_DEPTH = f"{OBS_STR}.depth"  # the gym env's raw (B, H, W, 1) metres, before `MobileVLADepthProcessorStep`
EXPERT_GOAL = "expert.goal"  # (2,) [goal distance m, bearing rad, + = left]: the generator's training target only

__all__ = ["ACTION", "ENV_DEPTH", "EXPERT_GOAL", "OBS_DEPTH", "OBS_IMAGES", "OBS_POINTS", "OBS_RGB", "OBS_STATE", "OBS_STR"]
