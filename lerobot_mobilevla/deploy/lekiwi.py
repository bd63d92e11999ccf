"""LeKiwi's base driven by `mobilevla_r1`: a LeRobot robot action processor step from our command to LeKiwi's.

`MobileVLAToLeKiwiBaseStep` (registered as `mobilevla_to_lekiwi_base`) maps the policy's robot action
`{x.vel m/s, y.vel m/s, theta.vel rad/s, action_id.pos}` (`ACTION_NAMES`) to the base keys of LeRobot's
`LeKiwi` / `LeKiwiClient`: `x.vel`, `y.vel` (m/s) and `theta.vel` (**deg/s**). The command first passes
`cot.safe_command` with the project's velocity limits (`limits`; non-finite -> stop, out-of-limit -> clamped);
then `stop` sends zeros; `crawl` drives its velocities as `move` (a wheeled base has no low posture); `unload`
and the Go2 gestures (hello, stretch, jump, dance) stop the base. Each ignored label is warned about once. The
arm keys are not sent (the host keeps the arm where it is). Use it as the `robot_action_processor` of a
control loop (`make_lekiwi_action_processor()`), between the policy's action and `LeKiwiClient.send_action`.

Inputs on LeKiwi: its cameras give RGB only (LeRobot's LeKiwi client refuses depth cameras), so it needs a
checkpoint trained without depth: the policy then reads the RGB frame(s) named by `--policy.rgb_key` (map
LeKiwi's `front` camera with `--rename_map`) and the instruction; no depth tokens and no point cloud
(`use_depth` and `use_points` are off when the checkpoint's input features have neither). A depth checkpoint
on LeKiwi stops at its first decision with an error naming the missing `observation.images.depth`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from lerobot.lerobot_types import RobotAction, RobotObservation
from lerobot.processor import (
    ProcessorStepRegistry,
    RobotActionProcessorStep,
    RobotProcessorPipeline,
    robot_action_observation_to_transition,
    transition_to_robot_action,
)

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, VelocityLimits, safe_command
from lerobot_mobilevla.robots.sim_robot import action_to_vector

logger = logging.getLogger(__name__)
LEKIWI_BASE_KEYS = ("x.vel", "y.vel", "theta.vel")  # m/s, m/s, deg/s (LeRobot's lekiwi.py)
DRIVEN_ACTIONS = ("move", "crawl")  # labels whose velocities the base drives; any other label stops it


@ProcessorStepRegistry.register(name="mobilevla_to_lekiwi_base")
@dataclass
class MobileVLAToLeKiwiBaseStep(RobotActionProcessorStep):
    """See the module docstring. `max_vx`, `max_vy` (m/s) and `max_wz` (rad/s) are the limits applied before
    anything is sent (defaults: the project's `cot.VelocityLimits`); `actions` is the policy's vocabulary."""

    max_vx: float = VelocityLimits.vx
    max_vy: float = VelocityLimits.vy
    max_wz: float = VelocityLimits.wz
    actions: list[str] = field(default_factory=lambda: list(DEFAULT_ACTIONS))

    def __post_init__(self) -> None:
        self._warned: set[str] = set()

    def action(self, action: RobotAction) -> RobotAction:
        limits = VelocityLimits(self.max_vx, self.max_vy, self.max_wz)
        vx, vy, wz, action_id = safe_command(action_to_vector(action), self.actions, limits)
        label = self.actions[int(action_id)]
        if label not in DRIVEN_ACTIONS and label != "stop":
            self._warn_once(label, f"LeKiwi has no '{label}': its base stops for it")
            vx = vy = wz = 0.0
        elif label == "crawl":
            self._warn_once(label, "LeKiwi has no crawl posture: 'crawl' drives its velocities as 'move'")
        return {"x.vel": float(vx), "y.vel": float(vy), "theta.vel": math.degrees(float(wz))}

    def _warn_once(self, label: str, message: str) -> None:
        if label not in self._warned:
            self._warned.add(label)
            logger.warning(message)

    def get_config(self) -> dict:
        return {"max_vx": self.max_vx, "max_vy": self.max_vy, "max_wz": self.max_wz, "actions": list(self.actions)}

    def transform_features(self, features):
        return features


def make_lekiwi_action_processor(step: MobileVLAToLeKiwiBaseStep | None = None) -> RobotProcessorPipeline[
    tuple[RobotAction, RobotObservation], RobotAction
]:
    """A `robot_action_processor` pipeline (LeRobot's shape: `(action, observation) -> action`) with our step."""
    return RobotProcessorPipeline[tuple[RobotAction, RobotObservation], RobotAction](
        steps=[step or MobileVLAToLeKiwiBaseStep()],
        to_transition=robot_action_observation_to_transition,
        to_output=transition_to_robot_action,
    )
