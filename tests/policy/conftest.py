"""Tiny LeRobotDatasets written for real with `LeRobotDataset.create` (RGB video, depth video, state,
action, task) and, optionally, CoT rows in the language columns."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lerobot_mobilevla.cot import format_completion
from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES

H = W = 32
TASK = "go to the red cube"


def features(rgb: bool = True, depth: bool = True) -> dict:
    feats = {
        "observation.state": {"dtype": "float32", "shape": (5,), "names": ["vx", "vy", "wz", "body_height", "carrying"]},
        "action": {"dtype": "float32", "shape": (4,), "names": list(ACTION_NAMES)},
    }
    if rgb:
        feats["observation.images.rgb"] = {"dtype": "video", "shape": (H, W, 3), "names": ["height", "width", "channels"]}
    if depth:
        feats["observation.images.depth"] = {
            "dtype": "video", "shape": (H, W, 1), "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True, "camera.fx": 16.0, "camera.fy": 16.0, "camera.cx": 15.5, "camera.cy": 15.5},
        }
    return feats


def step_command(episode: int, frame: int) -> tuple[float, float, float, str]:
    """A simple, learnable ground truth: forward, then turning, then stop at the last frame."""
    if frame == 5:
        return 0.0, 0.0, 0.0, "stop"
    return 0.5, 0.0, (0.3 if episode % 2 else -0.3) * (frame // 3), "move"


def write_dataset(root: Path, with_cot: bool, episodes: int = 2, frames: int = 6, rgb: bool = True, depth: bool = True) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla.cot import action_id
    from lerobot_mobilevla.data.language import write_cot_rows

    rng = np.random.default_rng(0)
    ds = LeRobotDataset.create("local/tiny", fps=10, features=features(rgb, depth), root=root, use_videos=True)
    rows: dict[int, list[dict]] = {}
    for ep in range(episodes):
        rows[ep] = [{"style": "cot_episode", "timestamp": 0.0,
                     "content": format_completion("Plan: drive to the cube, then stop in front of it.", 0.5, 0, 0, "move")}]
        for i in range(frames):
            vx, vy, wz, label = step_command(ep, i)
            frame = {"observation.state": np.array([vx, vy, wz, 0.3, 0.0], np.float32),
                     "action": np.array([vx, vy, wz, action_id(label)], np.float32), "task": TASK}
            if rgb:
                frame["observation.images.rgb"] = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            if depth:
                frame["observation.images.depth"] = np.full((H, W, 1), 2.0 - 0.2 * i, np.float32)
            ds.add_frame(frame)
            rows[ep].append({"style": "cot_step", "timestamp": i / 10,
                             "content": format_completion(f"The cube is {2.0 - 0.2 * i:.1f} m ahead.", vx, vy, wz, label)})
        ds.save_episode()
    ds.finalize()
    if with_cot:
        write_cot_rows(root, rows)
    return root


@pytest.fixture(scope="session")
def cot_dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("ds") / "cot", with_cot=True)


@pytest.fixture(scope="session")
def plain_dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("ds") / "plain", with_cot=False)


@pytest.fixture
def make_dataset():
    """The dataset writer itself, for tests that need a variant."""
    return write_dataset
