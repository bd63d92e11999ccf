"""The sim robot and its teleoperators for `lerobot-record`; importing this package registers
`--robot.type=mobilevla_sim`, `--teleop.type=mobilevla_keyboard`, `--teleop.type=mobilevla_scripted` and `--robot.type=unitree_go2`
(a real Unitree Go2 over DDS; its SDK is imported on connect).

Action of all three: `x.vel` (m/s), `y.vel` (m/s), `theta.vel` (rad/s, unlike LeKiwi's deg/s) and
`action_id.pos` (index in `cot.DEFAULT_ACTIONS`). LeRobot's factories find each device class next to its
config by name (`MobileVLASimRobotConfig` -> `MobileVLASimRobot`), so both are exported here.
"""

from .configs import (
    MobileVLAKeyboardTeleopConfig,
    MobileVLAScriptedTeleopConfig,
    MobileVLASimRobotConfig,
    UnitreeGo2Config,
)
from .sim_robot import MobileVLASimRobot, connected_sim_robot
from .teleop_keyboard import MobileVLAKeyboardTeleop, keys_to_action
from .teleop_scripted import MobileVLAScriptedTeleop
from .unitree_go2 import UnitreeGo2

__all__ = [
    "MobileVLAKeyboardTeleop", "MobileVLAKeyboardTeleopConfig", "MobileVLAScriptedTeleop",
    "MobileVLAScriptedTeleopConfig", "MobileVLASimRobot", "MobileVLASimRobotConfig", "connected_sim_robot",
    "keys_to_action", "UnitreeGo2", "UnitreeGo2Config",
]
