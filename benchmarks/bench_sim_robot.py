"""Sim robot loop rate: `mobilevla_sim` get_observation + `mobilevla_scripted` get_action + send_action
per second (one frame of a lerobot-record loop, without the dataset writer and the pacing), against the
gym env's step rate of the same task in the same run. lerobot-record needs >= its fps (10 Hz here).

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/bench_sim_robot.py [--frames 300] [--image-size 128] [--task go_to]

Prints one JSON object.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.envs import MobileVLAEnv
from lerobot_mobilevla.robots import (
    MobileVLAScriptedTeleop,
    MobileVLAScriptedTeleopConfig,
    MobileVLASimRobot,
    MobileVLASimRobotConfig,
)


def robot_rate(task: str, image_size: int, frames: int, calib: str) -> float:
    """Frames/s of observation -> scripted action -> send_action; scenes restart when one ends."""
    robot = MobileVLASimRobot(MobileVLASimRobotConfig(task=task, image_size=image_size, calibration_dir=Path(calib),
                                                      new_scene_each_episode=True, episode_time_s=1e9))
    teleop = MobileVLAScriptedTeleop(MobileVLAScriptedTeleopConfig(calibration_dir=Path(calib)))
    teleop.connect()
    robot.connect()
    start = time.perf_counter()
    for _ in range(frames):
        if robot.scene_ended:
            robot.start_next_scene()
        robot.get_observation()
        robot.send_action(teleop.get_action())
    rate = frames / (time.perf_counter() - start)
    robot.disconnect()
    teleop.disconnect()
    return rate


def env_rate(task: str, image_size: int, frames: int) -> float:
    env = MobileVLAEnv(suite="vln" if task == "vln" else "quard", task=task, image_size=image_size, num_points=1)
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(frames):
        _, _, terminated, truncated, _ = env.step([0.3, 0.0, 0.2, 0])
        if terminated or truncated:
            env.reset(seed=0)
    rate = frames / (time.perf_counter() - start)
    env.close()
    return rate


def main() -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--task", default="go_to")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as calib:
        robot = robot_rate(args.task, args.image_size, args.frames, calib)
    env = env_rate(args.task, args.image_size, args.frames)
    print(json.dumps({
        "task": args.task, "image_size": args.image_size, "frames": args.frames,
        "robot_frames_per_s": round(robot, 1), "env_steps_per_s": round(env, 1),
        "robot_vs_env": round(robot / env, 3),
        "machine": f"{platform.machine()} {os.cpu_count()} cpus, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}",
    }))


if __name__ == "__main__":
    main()
