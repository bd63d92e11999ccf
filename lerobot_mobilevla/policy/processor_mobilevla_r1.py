"""Pre/post-processors of `mobilevla_r1`: LeRobot's standard steps plus one depth step of ours.

Pre:  rename -> add batch dim -> normalize (state; images and action stay as they are) ->
      depth to metres + point cloud (`MobileVLADepthToPointsStep`) -> device.
Post: unnormalize (identity for the command) -> cpu.

Text (prompt and CoT target) is built by the policy itself: the CoT target of a training frame is looked
up by its dataset index (see `lerobot_mobilevla/data/cot_targets.py` for why).
"""

from __future__ import annotations

from dataclasses import InitVar, dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.configs.types import FeatureType
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from lerobot_mobilevla.keys import OBS_POINTS
from lerobot_mobilevla.pointcloud import depth_to_points, intrinsics_from_fov

from .configuration_mobilevla_r1 import MobileVLAR1Config

MM_PER_M = 1000.0


@ProcessorStepRegistry.register(name="mobilevla_r1_depth_to_points")
@dataclass
class MobileVLADepthToPointsStep(ProcessorStep):
    """Depth in metres, and `observation.points` from it whenever the input has none.

    Whatever the checkpoint was trained with (a dataset's stored cloud or none), a batch without
    `points_key` gets the cloud computed here: robots and `lerobot-rollout` give depth, never points.
    Depth `(B, 1, H, W)` (or `(B, T, 1, H, W)`) in `depth_unit` becomes metres; non-finite values and
    values <= 0 become 0 ("no return", documented behaviour for NaN depth), values beyond `max_depth_m`
    are clipped. Points `(B, num_points, 3)` (metres, robot frame) come from the latest depth frame via
    Open3D (voxel down-sampling + farthest point sampling) with `intrinsics` scaled to the map's size.
    """

    depth_key: str | None = None
    points_key: str = OBS_POINTS
    depth_unit: str = "mm"
    max_depth_m: float = 10.0
    num_points: int = 256
    voxel_size_m: float = 0.05
    intrinsics: dict | None = None  # {fx, fy, cx, cy, width?, height?} pixels
    fovy_deg: float = 90.0
    camera_in_robot_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # Read from processors saved before the cloud was always made (False there for checkpoints trained on a
    # dataset's cloud) and ignored: such a checkpoint deployed on a robot has no cloud but from depth.
    make_points: InitVar[bool | None] = None

    def __post_init__(self, make_points: bool | None) -> None:
        del make_points

    def _intrinsics_for(self, height: int, width: int) -> dict[str, float]:
        if not self.intrinsics:
            return intrinsics_from_fov(width, height, self.fovy_deg)
        sx = width / float(self.intrinsics.get("width", width))
        sy = height / float(self.intrinsics.get("height", height))
        return {"fx": self.intrinsics["fx"] * sx, "fy": self.intrinsics["fy"] * sy,
                "cx": self.intrinsics["cx"] * sx, "cy": self.intrinsics["cy"] * sy}

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION)
        if not observation or self.depth_key is None or self.depth_key not in observation:
            return transition
        depth = observation[self.depth_key]
        if not isinstance(depth, torch.Tensor) or depth.dim() not in (4, 5) or depth.shape[-3] != 1:
            shape = tuple(depth.shape) if isinstance(depth, torch.Tensor) else type(depth).__name__
            raise ValueError(
                f"'{self.depth_key}': expected a depth map (B, 1, H, W) or (B, T, 1, H, W) in {self.depth_unit}, got {shape}"
            )
        depth = depth.float()
        if self.depth_unit == "mm":
            depth = depth / MM_PER_M
        depth = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0).clamp_(0.0, self.max_depth_m)
        observation = dict(observation)
        observation[self.depth_key] = depth
        if self.points_key not in observation:
            latest = depth[:, -1, 0] if depth.dim() == 5 else depth[:, 0]
            h, w = latest.shape[-2:]
            intrinsics = self._intrinsics_for(h, w)
            clouds = [
                depth_to_points(d.cpu().numpy(), intrinsics, self.num_points, self.voxel_size_m, self.max_depth_m, self.camera_in_robot_m)
                for d in latest
            ]
            observation[self.points_key] = torch.from_numpy(np.stack(clouds)).to(depth.device)
        transition = transition.copy()
        transition[TransitionKey.OBSERVATION] = observation
        return transition

    def get_config(self) -> dict[str, Any]:
        return {
            "depth_key": self.depth_key, "points_key": self.points_key, "depth_unit": self.depth_unit,
            "max_depth_m": self.max_depth_m, "num_points": self.num_points, "voxel_size_m": self.voxel_size_m,
            "intrinsics": self.intrinsics, "fovy_deg": self.fovy_deg, "camera_in_robot_m": list(self.camera_in_robot_m),
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        if self.depth_key in obs and self.points_key not in obs:
            obs[self.points_key] = PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, 3))
        return features


def make_mobilevla_r1_pre_post_processors(
    config: MobileVLAR1Config,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's standard steps (their names are what lerobot-train / lerobot-eval override) + our depth step."""
    steps = make_default_policy_processor_steps(config, dataset_stats)
    depth_step = MobileVLADepthToPointsStep(
        depth_key=config.resolved_depth_key,
        points_key=config.points_key,
        depth_unit=config.depth_unit,
        max_depth_m=config.max_depth_m,
        num_points=int(config.model["num_points"]),
        voxel_size_m=config.voxel_size_m,
        intrinsics=config.camera_intrinsics,
        fovy_deg=config.camera_fovy_deg,
        camera_in_robot_m=list(config.camera_in_robot_m),
    )
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        steps.normalize,
        depth_step,
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [steps.unnormalize, steps.to_cpu]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
