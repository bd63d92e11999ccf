"""The sim robot and its teleoperators for `lerobot-record`; importing this package registers
`--robot.type=mobilevla_sim`, `--teleop.type=mobilevla_keyboard` and `--teleop.type=mobilevla_scripted`.

Action of all three: `x.vel` (m/s), `y.vel` (m/s), `theta.vel` (rad/s, unlike LeKiwi's deg/s) and
`action_id.pos` (index in `cot.DEFAULT_ACTIONS`). LeRobot's factories find each device class next to its
config by name (`MobileVLASimRobotConfig` -> `MobileVLASimRobot`), so both are exported here.
"""

from .configs import MobileVLAKeyboardTeleopConfig, MobileVLAScriptedTeleopConfig, MobileVLASimRobotConfig
from .sim_robot import MobileVLASimRobot, connected_sim_robot
from .teleop_keyboard import MobileVLAKeyboardTeleop, keys_to_action
from .teleop_scripted import MobileVLAScriptedTeleop

__all__ = [
    "MobileVLAKeyboardTeleop", "MobileVLAKeyboardTeleopConfig", "MobileVLAScriptedTeleop",
    "MobileVLAScriptedTeleopConfig", "MobileVLASimRobot", "MobileVLASimRobotConfig", "connected_sim_robot",
    "keys_to_action",
]
