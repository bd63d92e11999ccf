"""What the mobilevla teleoperators share: the sim robot's action keys, no feedback, no calibration."""

from __future__ import annotations

from lerobot.teleoperators.teleoperator import Teleoperator

from .sim_robot import ACTION_NAMES


class MobileVLATeleopBase(Teleoperator):
    """Actions `{x.vel m/s, y.vel m/s, theta.vel rad/s, action_id.pos}`; subclasses implement connect,
    is_connected, get_action and disconnect."""

    def __init__(self, config):
        super().__init__(config)
        self.config = config

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(ACTION_NAMES, float)

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""

    def send_feedback(self, feedback: dict) -> None:
        """No feedback channel."""
