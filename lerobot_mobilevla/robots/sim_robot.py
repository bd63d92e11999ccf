"""`MobileVLASimRobot` (`--robot.type=mobilevla_sim`): the MuJoCo quadruped of `lerobot_mobilevla.envs`
behind LeRobot's `Robot` interface, for `lerobot-record`.

Observation (flat dict, what `hw_to_dataset_features` turns into dataset features):
- `vx`, `vy` (m/s), `wz` (rad/s), `body_height` (m), `carrying` (0/1): floats -> `observation.state` (in
  `lerobot-record`; `lerobot-rollout` keeps only `.pos` / `.vel` scalars and drops it, which the policy, whose
  network reads no state, does not miss)
- `rgb`: (H, W, 3) uint8 -> `observation.images.rgb`
- `depth`: (H, W, 1) uint16 millimetres (0 = no return) -> `observation.images.depth` (`is_depth_map`; the
  unit LeRobot's RealSense camera gives and decodes datasets in by default, and the policy's `depth_unit`)
Action (`ACTION_NAMES`): `x.vel` (m/s forward), `y.vel` (m/s left), `theta.vel` (rad/s counter-clockwise, not
LeKiwi's deg/s), `action_id.pos` (index in `cot.DEFAULT_ACTIONS`). Every command passes `cot.safe_command`
before the physics (non-finite -> stop, velocities clamped); a missing key is a `KeyError` naming the
expected keys.

Episodes: `lerobot-record` has no reset hook, so the robot keeps the recording's clock. The first
observation after `episode_time_s` wall-clock seconds of a scene starts the next scene (the same one
again, or seed + k with `new_scene_each_episode`); set `--robot.episode_time_s` to
`--dataset.episode_time_s` and `--dataset.reset_time_s=0`. A scene ends earlier when the command is
`stop` or the task's time limit passes: the robot then stands still and the frames repeat until the next
scene. Each `send_action` advances the sim by 1 / fps s; `lerobot-record` paces the loop in real time.
"""

from __future__ import annotations

import json
import logging
import time

import numpy as np
from lerobot.datasets.depth_utils import MM_PER_METRE
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from lerobot_mobilevla.cot import safe_command
from lerobot_mobilevla.envs.camera import CameraSpec
from lerobot_mobilevla.envs.episode import Episode
from lerobot_mobilevla.envs.gym_env import MobileVLAEnv
from lerobot_mobilevla.envs.world import STATE_NAMES, MobileVLAWorld

from .calibration_free import CalibrationFreeRobot
from .configs import MobileVLASimRobotConfig

logger = logging.getLogger(__name__)

#: The action keys of every robot, teleoperator, env dataset and converter of this project, in the order of
#: the command vector `[vx m/s, vy m/s, wz rad/s, action id]`. Each ends in `.vel` or `.pos` because
#: `lerobot-rollout` keeps only robot action features with those endings (LeRobot 0.6.1, rollout/context.py);
#: the action id is a discrete selector's position, hence `.pos`.
ACTION_NAMES = ("x.vel", "y.vel", "theta.vel", "action_id.pos")
#: The action keys of datasets recorded before `action_id` became `action_id.pos` (rollout dropped it);
#: `python -m lerobot_mobilevla.data.migrate_action_names --root <dataset>` renames them.
LEGACY_ACTION_NAMES = ("x.vel", "y.vel", "theta.vel", "action_id")
#: Connected sim robots of this process by `--robot.id`: how the scripted teleoperator finds its robot.
_CONNECTED: dict[str | None, MobileVLASimRobot] = {}


def connected_sim_robot(robot_id: str | None = None) -> MobileVLASimRobot:
    """The connected `mobilevla_sim` robot with `robot_id` (None: the only one); a clear error otherwise."""
    if robot_id is not None:
        if robot_id not in _CONNECTED:
            raise RuntimeError(f"no connected mobilevla_sim robot with --robot.id={robot_id!r}; connected: {sorted(map(str, _CONNECTED))}")
        return _CONNECTED[robot_id]
    if len(_CONNECTED) != 1:
        raise RuntimeError(
            f"mobilevla_scripted drives a --robot.type=mobilevla_sim robot of the same process; {len(_CONNECTED)} are "
            f"connected ({sorted(map(str, _CONNECTED))}): connect one, or name it with --teleop.robot_id"
        )
    return next(iter(_CONNECTED.values()))


def action_to_vector(action: dict) -> np.ndarray:
    """`{x.vel, y.vel, theta.vel, action_id.pos}` -> float64 (4,) in `ACTION_NAMES` order (values unchecked).

    Raises KeyError naming the expected keys when one is missing."""
    missing = [k for k in ACTION_NAMES if k not in action]
    if missing:
        raise KeyError(f"mobilevla_sim action misses {missing}; expected keys {list(ACTION_NAMES)} "
                       f"(x.vel, y.vel m/s; theta.vel rad/s; action_id.pos), got {sorted(action)}")
    values = []
    for k in ACTION_NAMES:
        try:
            values.append(float(action[k]))
        except (TypeError, ValueError):
            values.append(float("nan"))  # safe_command turns it into stop
    return np.array(values, dtype=np.float64)


def vector_to_action(vector: np.ndarray) -> dict[str, float]:
    """float (4,) `[vx, vy, wz, action_id]` -> the action dict with `ACTION_NAMES` keys."""
    return {k: float(v) for k, v in zip(ACTION_NAMES, vector, strict=True)}


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Depth (H, W, 1) float metres -> uint16 millimetres (non-finite or <= 0 -> 0, "no return")."""
    depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(depth * MM_PER_METRE), 0, np.iinfo(np.uint16).max).astype(np.uint16)


def _plain(value):
    """A received action value as JSON data (numbers as floats, anything else as its repr)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return repr(value)


class MobileVLASimRobot(CalibrationFreeRobot):
    """See the module docstring. `episode`, `world`, `instruction`, `scene_index` and `last_info`
    (the env's final info: `is_success`, ...) describe the current scene."""

    config_class = MobileVLASimRobotConfig
    name = "mobilevla_sim"

    def __init__(self, config: MobileVLASimRobotConfig):
        super().__init__(config)
        self.config = config
        s = config.image_size
        #: one egocentric RGB-D camera (lerobot-record sizes its image writer by `len(robot.cameras)`)
        self.cameras = {"ego": CameraSpec(width=s, height=s, fovy_deg=config.fovy_deg)}
        self.env: MobileVLAEnv | None = None
        self.scene_index = -1
        self.scene_ended = False
        self.last_info: dict = {}
        self._obs: dict | None = None
        self._deadline: float | None = None

    # ----- features -----
    @property
    def observation_features(self) -> dict:
        s = self.config.image_size
        return {**dict.fromkeys(STATE_NAMES, float), "rgb": (s, s, 3), "depth": (s, s, 1)}

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(ACTION_NAMES, float)

    # ----- connection -----
    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        """Build the world and load the first scene (its instruction is logged for --dataset.single_task)."""
        cfg = self.config
        if cfg.id in _CONNECTED:
            raise RuntimeError(f"a mobilevla_sim robot with --robot.id={cfg.id!r} is already connected in this process")
        self.env = MobileVLAEnv(
            suite="vln" if cfg.task == "vln" else "quard", task=cfg.task, image_size=cfg.image_size,
            fovy_deg=cfg.fovy_deg, num_points=1, fps=cfg.fps,
        )
        _CONNECTED[cfg.id] = self
        self.scene_index = -1
        self.start_next_scene()
        self._deadline = None  # the recording's clock starts at the first observation

    @check_if_not_connected
    def disconnect(self) -> None:
        assert self.env is not None
        self.env.close()
        self.env = None
        _CONNECTED.pop(self.config.id, None)

    # ----- the scene -----
    @property
    def episode(self) -> Episode:
        return self._require().episode

    @property
    def world(self) -> MobileVLAWorld:
        return self._require().world

    @property
    def instruction(self) -> str:
        """The current scene's instruction (what `--dataset.single_task` should say)."""
        return self._require().task_description

    def start_next_scene(self) -> None:
        """Load the next scene now (what the recording clock does after episode_time_s)."""
        env = self._require()
        self.scene_index += 1
        cfg = self.config
        seed = cfg.seed + (self.scene_index if cfg.new_scene_each_episode else 0)
        obs, _ = env.reset(seed=seed)
        self._obs = obs
        self.scene_ended = False
        self.last_info = {}
        logger.info("mobilevla_sim scene %d (task %s, seed %d): instruction for --dataset.single_task: %r",
                    self.scene_index, cfg.task, seed, env.task_description)

    # ----- I/O -----
    @check_if_not_connected
    def get_observation(self) -> dict:
        now = time.perf_counter()
        if self._deadline is None:
            self._deadline = now + self.config.resolved_episode_time_s
        elif now >= self._deadline:
            self.start_next_scene()
            self._deadline = now + self.config.resolved_episode_time_s
        assert self._obs is not None
        state = self._obs["agent_pos"]
        return {
            **{name: float(value) for name, value in zip(STATE_NAMES, state, strict=True)},
            "rgb": self._obs["pixels"]["rgb"],
            "depth": depth_to_mm(self._obs["depth"]),
        }

    @check_if_not_connected
    def send_action(self, action: dict) -> dict:
        """Step the sim one control period with the sanitised command; returns the command sent (a stop
        while the scene has ended)."""
        env = self._require()
        command = safe_command(action_to_vector(action), env.config.actions, env.config.limits)
        if self.scene_ended:
            command = safe_command([0.0, 0.0, 0.0, env.config.actions.index("stop")])
            self._log_command(action, command)
            return vector_to_action(command)
        obs, _, terminated, truncated, info = env.step(command)
        self._log_command(action, command)
        self._obs = obs
        if terminated or truncated:
            self.scene_ended = True
            self.last_info = info
            logger.info("mobilevla_sim scene %d ended (%s): success=%s", self.scene_index,
                        "stop" if terminated else "time limit", info.get("is_success"))
        return vector_to_action(command)

    def _log_command(self, received: dict, command: np.ndarray) -> None:
        """One line of `command_log` (see the config) for the command just handled."""
        if not self.config.command_log:
            return
        env = self._require()
        record = {"scene": self.scene_index, "received": {k: _plain(v) for k, v in received.items()},
                  "command": [float(v) for v in command], "pose": [round(float(v), 4) for v in env.world.pose],
                  "goal_distance_m": round(env.goal_distance(), 4)}
        with open(self.config.command_log, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")

    def _require(self) -> MobileVLAEnv:
        if self.env is None:
            raise RuntimeError("mobilevla_sim is not connected: call connect() first")
        return self.env
