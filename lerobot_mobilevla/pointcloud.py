"""Depth map -> fixed-size point cloud in the robot frame, with Open3D.

Pinhole back-projection (`PointCloud.create_from_depth_image`), voxel down-sampling, then farthest point
sampling to exactly N points. Open3D's camera frame is x right, y down, z forward; the robot frame is
x forward, y left, z up, with the camera's optical centre at `camera_in_robot` looking along +x.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def intrinsics_from_fov(width: int, height: int, fovy_deg: float) -> dict[str, float]:
    """Square-pixel pinhole intrinsics (pixels) of a camera with vertical field of view `fovy_deg`."""
    fy = height / (2.0 * np.tan(np.radians(fovy_deg) / 2.0))
    return {"fx": float(fy), "fy": float(fy), "cx": (width - 1) / 2.0, "cy": (height - 1) / 2.0}


def camera_to_robot(points_cam: np.ndarray, camera_in_robot: Sequence[float]) -> np.ndarray:
    """(N, 3) camera-frame points (x right, y down, z forward) -> robot frame (x forward, y left, z up)."""
    out = np.empty_like(points_cam, dtype=np.float32)
    out[:, 0] = points_cam[:, 2] + camera_in_robot[0]
    out[:, 1] = -points_cam[:, 0] + camera_in_robot[1]
    out[:, 2] = -points_cam[:, 1] + camera_in_robot[2]
    return out


def depth_to_points(
    depth_m: np.ndarray,
    intrinsics: Mapping[str, float],
    num_points: int,
    voxel_size_m: float = 0.05,
    max_depth_m: float = 10.0,
    camera_in_robot: Sequence[float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """Back-project `depth_m` (H, W) metres into `num_points` points (num_points, 3) float32, robot frame.

    Pixels that are 0, non-finite or at/beyond `max_depth_m` are no return. With fewer valid points than
    `num_points` after down-sampling, points repeat (deterministically); with none, all zeros.
    """
    import open3d as o3d

    depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    depth[(depth <= 0) | (depth >= max_depth_m - 1e-3)] = 0.0
    h, w = depth.shape
    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, intrinsics["fx"], intrinsics["fy"], intrinsics["cx"], intrinsics["cy"])
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(np.ascontiguousarray(depth)), intrinsic, depth_scale=1.0, depth_trunc=max_depth_m
    )
    if len(cloud.points) == 0:
        return np.zeros((num_points, 3), dtype=np.float32)
    if voxel_size_m > 0:
        cloud = cloud.voxel_down_sample(voxel_size_m)
    if len(cloud.points) > num_points:
        cloud = cloud.farthest_point_down_sample(num_points)
    points = np.asarray(cloud.points, dtype=np.float32)
    if points.shape[0] < num_points:
        points = points[np.arange(num_points) % points.shape[0]]
    return camera_to_robot(points, camera_in_robot)
