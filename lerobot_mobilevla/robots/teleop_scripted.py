"""`MobileVLAScriptedTeleop` (`--teleop.type=mobilevla_scripted`): the privileged scripted expert of
`lerobot_mobilevla.envs` as a LeRobot teleoperator, for headless recordings, tests and demos.

It drives a `mobilevla_sim` robot connected in the same process (lerobot-record builds both): each
`get_action` reads the robot's current scene and true pose and returns the expert's command as
`{x.vel m/s, y.vel m/s, theta.vel rad/s, action_id.pos}`; it replans when the robot starts a new scene.
"""

from __future__ import annotations

from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from lerobot_mobilevla.envs.expert import ScriptedExpert

from .configs import MobileVLAScriptedTeleopConfig
from .sim_robot import connected_sim_robot, vector_to_action
from .teleop_base import MobileVLATeleopBase


class MobileVLAScriptedTeleop(MobileVLATeleopBase):
    """See the module docstring. `expert` is the planner of the current scene (None before the first action)."""

    config_class = MobileVLAScriptedTeleopConfig
    name = "mobilevla_scripted"

    def __init__(self, config: MobileVLAScriptedTeleopConfig):
        super().__init__(config)
        self.expert: ScriptedExpert | None = None
        self._scene: tuple[int, int] | None = None  # (id of the robot, its scene_index) the expert plans for
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        """Nothing to open: the robot is looked up at each action (lerobot-record connects it after us)."""
        self._connected = True

    @check_if_not_connected
    def get_action(self) -> dict[str, float]:
        robot = connected_sim_robot(self.config.robot_id)
        scene = (id(robot), robot.scene_index)
        if self.expert is None or scene != self._scene:
            self.expert = ScriptedExpert(robot.episode, robot.world)
            self._scene = scene
        return vector_to_action(self.expert.act())

    @check_if_not_connected
    def disconnect(self) -> None:
        self._connected = False
        self.expert = None
