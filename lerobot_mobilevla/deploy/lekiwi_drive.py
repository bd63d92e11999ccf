"""Drive LeKiwi's base with `mobilevla_r1` (run it on the computer beside the robot; `lekiwi_host` runs on the robot):

    python -m lerobot_mobilevla.deploy.lekiwi_drive --robot.type=lekiwi_client --robot.remote_ip=192.168.1.20 \
      --policy.path=<an RGB-only checkpoint> --task="go to the red chair" --fps=10 --duration=60 \
      --rename_map='{"observation.images.front": "observation.images.rgb"}'

Why not `lerobot-rollout`: rollout sends the policy's action to the robot's own action keys (LeKiwi: six arm
`.pos` and three base `.vel`), which a 4-value `[vx, vy, wz, action id]` cannot fill. This loop is rollout's base
strategy for that case: LeKiwi's cameras -> the policy with its processors (`--rename_map` maps a camera to the
checkpoint's RGB key) -> `MobileVLAToLeKiwiBaseStep` (limits, deg/s, stop -> zeros) -> `LeKiwiClient.send_action`,
at `--fps` for `--duration` s (0: until Ctrl-C); the base gets zeros before the client disconnects. LeKiwi gives
RGB only: a checkpoint trained with depth stops at its first decision, before any command, with an error naming
the missing depth key and the features it expects.
"""


# No `from __future__ import annotations` here: LeRobot's parser.wrap reads `main`'s real annotation.
import logging
import time
from dataclasses import dataclass, field

import torch
from lerobot.configs import PreTrainedConfig, parser
from lerobot.robots import RobotConfig

from .lekiwi import MobileVLAToLeKiwiBaseStep, make_lekiwi_action_processor

logger = logging.getLogger(__name__)


@dataclass
class LeKiwiDriveConfig:
    robot: RobotConfig | None = None
    policy: PreTrainedConfig | None = None
    task: str = ""
    fps: float = 10.0
    # Seconds to drive (0: until Ctrl-C).
    duration: float = 0.0
    device: str = "cpu"
    # Robot camera -> checkpoint key, e.g. {"observation.images.front": "observation.images.rgb"}.
    rename_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            self.policy = PreTrainedConfig.from_pretrained(policy_path, cli_overrides=parser.get_cli_overrides("policy") or [])
            self.policy.pretrained_path = policy_path
        if self.robot is None or self.policy is None:
            raise ValueError("--robot.type=lekiwi_client (with --robot.remote_ip) and --policy.path are required")
        if not self.task.strip():
            raise ValueError("--task: the instruction to follow is required")
        if self.fps <= 0 or self.duration < 0:
            raise ValueError(f"--fps={self.fps} must be > 0 and --duration={self.duration} >= 0")

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def drive(cfg: LeKiwiDriveConfig) -> int:
    """The loop of the module docstring -> the number of commands sent."""
    from lerobot.policies import get_policy_class, make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.robots import make_robot_from_config
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    import lerobot_mobilevla  # noqa: F401  (registers the policy and its processor steps)
    from lerobot_mobilevla.robots.sim_robot import vector_to_action

    policy = get_policy_class(cfg.policy.type).from_pretrained(cfg.policy.pretrained_path, config=cfg.policy)
    policy.to(cfg.device).eval()
    pre, post = make_pre_post_processors(
        policy.config, pretrained_path=cfg.policy.pretrained_path,
        preprocessor_overrides={"device_processor": {"device": cfg.device},
                                "rename_observations_processor": {"rename_map": cfg.rename_map}},
    )
    step = MobileVLAToLeKiwiBaseStep(max_vx=policy.config.max_vx, max_vy=policy.config.max_vy,
                                     max_wz=policy.config.max_wz, actions=list(policy.config.actions))
    to_base = make_lekiwi_action_processor(step)
    robot = make_robot_from_config(cfg.robot)
    cameras = {k: v for k, v in robot.observation_features.items() if isinstance(v, tuple)}
    features = hw_to_dataset_features(cameras, "observation")
    robot.connect()
    sent, start = 0, time.perf_counter()
    observation: dict = {}
    try:
        while cfg.duration == 0 or time.perf_counter() - start < cfg.duration:
            tick = time.perf_counter()
            observation = robot.get_observation()
            frame = build_dataset_frame(features, observation, "observation")
            with torch.inference_mode():
                batch = pre(prepare_observation_for_inference(frame, torch.device(cfg.device), cfg.task, robot.name))
                command = post(policy.select_action(batch))[0]
            robot.send_action(to_base((vector_to_action(command.tolist()), observation)))
            sent += 1
            time.sleep(max(0.0, 1.0 / cfg.fps - (time.perf_counter() - tick)))
    except KeyboardInterrupt:
        logger.info("stopped by Ctrl-C")
    finally:
        if robot.is_connected:
            if sent:  # the base stops when our commands stop
                robot.send_action({"x.vel": 0.0, "y.vel": 0.0, "theta.vel": 0.0})
            robot.disconnect()
    logger.info("lekiwi_drive: %d commands sent in %.1f s", sent, time.perf_counter() - start)
    return sent


@parser.wrap()
def main(cfg: LeKiwiDriveConfig) -> None:
    drive(cfg)


if __name__ == "__main__":
    from lerobot.utils.utils import init_logging

    init_logging()
    main()
