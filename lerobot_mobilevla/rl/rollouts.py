"""The MuJoCo world of the episodes mode (`episodes.py`) and of `scripts/trace_episode.py`: envs made for a policy
(`env_for_policy`, `EnvPool`), a policy's past frames along an env episode (`EpisodeFrames`), and env observations
turned into the batch the policy's preprocessor reads (`env_observations_to_batch`)."""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from lerobot_mobilevla.policy.frame_history import FrameHistory

if TYPE_CHECKING:  # the envs (MuJoCo) load only when an env is made
    from lerobot_mobilevla.envs.gym_env import MobileVLAEnv


class EpisodeFrames:
    """One env episode's past RGB frames as `select_action` keeps them, for a policy with `num_frames > 1`
    (every control step's frame; the stride's picks at a decision). With `num_frames == 1` it keeps nothing."""

    def __init__(self, policy_config: Any) -> None:
        with_past = policy_config.num_frames > 1
        self.history = FrameHistory(policy_config.num_frames, policy_config.frame_stride) if with_past else None

    def seen(self, observation: dict) -> None:
        """A control step's observation: its RGB frame (H, W, 3) joins the history."""
        if self.history is not None:
            self.history.push(torch.from_numpy(observation["pixels"]["rgb"][None]))

    def past(self) -> np.ndarray | None:
        """The frames the policy reads now -> (T, H, W, 3) uint8, oldest first; None without past frames."""
        return None if self.history is None else self.history.stacked()[0].numpy()


def env_for_policy(config: Any, suite: str, task: str, image_size: int | None = None) -> MobileVLAEnv:
    """A `MobileVLAEnv` of `suite` / `task` ("vln" for the VLN suite) that renders what the policy with
    `config` reads: its RGB size (unless `image_size`), its point count, its control rate."""
    from lerobot_mobilevla.envs import MobileVLAEnv

    features = config.input_features or {}
    rgb = features.get(config.resolved_rgb_key)
    points = features.get(config.points_key)
    return MobileVLAEnv(suite=suite, task=task, image_size=image_size or (int(rgb.shape[-1]) if rgb is not None else 128),
                        num_points=int(points.shape[0]) if points is not None else 256, fps=int(config.control_fps))


class EnvPool:
    """The envs of a closed-loop world, made on first use (`env_for_policy`) and kept for the world's life.

    `take(tasks)` -> one env per entry of `tasks`, all distinct: the j-th entry naming a task gets that task's
    j-th env, so a call that names one task several times (several starts or slots of it) gives each its own,
    and the same call gives the same envs every time."""

    def __init__(self, config: Any, suite: str, image_size: int | None = None) -> None:
        self.config, self.suite, self.image_size = config, suite, image_size
        self.envs: dict[tuple[str, int], MobileVLAEnv] = {}

    def take(self, tasks: list[str]) -> list[MobileVLAEnv]:
        taken, seen = [], Counter()
        for task in tasks:
            key = (task, seen[task])
            seen[task] += 1
            if key not in self.envs:
                self.envs[key] = env_for_policy(self.config, self.suite, task, self.image_size)
            taken.append(self.envs[key])
        return taken

    def close(self) -> None:
        for env in self.envs.values():
            env.close()


def env_observations_to_batch(observations: list[dict], instructions: list[str], depth_unit: str, use_points: bool,
                              past_rgb: list[np.ndarray | None] | None = None) -> dict:
    """B `MobileVLAEnv` observations + instructions -> the batch `lerobot-eval` would hand the policy's
    preprocessor (LeRobot's `preprocess_observation`, then our env processor's depth step).

    `past_rgb`: per observation its (T, H, W, 3) uint8 frames, oldest first, the current one last (a policy
    with `num_frames = T`): the batch's RGB is then (B, T, 3, H, W) in [0, 1], as training reads it. Entries
    that are None (`EpisodeFrames.past()` of a policy without past frames), or no list, give the current frame
    alone; a mix of rows with and without past frames is refused."""
    from lerobot.envs.utils import preprocess_observation
    from lerobot.utils.constants import OBS_IMAGES

    from lerobot_mobilevla.envs.configs import MobileVLADepthProcessorStep

    given = [] if past_rgb is None else [p is not None for p in past_rgb]
    if any(given) and not all(given):
        raise ValueError(f"past_rgb: {given.count(False)} of {len(given)} rows have no past frames; expected all or none")
    past_rgb = past_rgb if any(given) else None
    # (B, T, H, W, 3): T = 1 without past frames; converted as one batch of B * T images
    frames = np.stack(past_rgb) if past_rgb is not None else np.stack([o["pixels"]["rgb"] for o in observations])[:, None]
    stacked = {
        "pixels": {"rgb": frames.reshape(-1, *frames.shape[2:])},
        "depth": np.stack([o["depth"] for o in observations]).astype(np.float32),
        "agent_pos": np.stack([o["agent_pos"] for o in observations]).astype(np.float32),
    }
    if use_points:
        stacked["points"] = np.stack([o["points"] for o in observations]).astype(np.float32)
    batch = MobileVLADepthProcessorStep(unit=depth_unit).observation(preprocess_observation(stacked))
    if past_rgb is not None:
        key = f"{OBS_IMAGES}.rgb"  # LeRobot's name for pixels["rgb"]
        batch[key] = batch[key].view(*frames.shape[:2], *batch[key].shape[1:])
    batch["task"] = list(instructions)
    return batch
